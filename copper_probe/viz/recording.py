"""Attention maps of exported frames as a Rerun recording (``copper-probe attention``).

What an export must carry for this, as ``copper-probe extract`` writes it (beside
the feature-file keys, ``extra.*`` arrays in each shard, rows local to the shard):

===================  ==================  =============================================
key                  shape               meaning
===================  ==================  =============================================
extra.attn_rows      int [R]             clean rows that have attention
extra.attn_z         float [R, H, K, N]  final read-block probabilities (m^Z source)
extra.mz             float [R, N]        or m^Z already reduced
extra.mv             float [R, N]        m^V (cosine softmax, τ = 0.10)
extra.source_keys    float [R, N, d_v]   or the k_p from which m^V is computed with v
extra.coords         float [n, T, 2]     sampler points (n = rows or R; [n, V, T, 2]
                                         for a per-view sampler), x = column, y = row
===================  ==================  =============================================

and in the manifest's ``provenance``: ``layout`` (``views`` with ``key``, ``grid``
and ``origin`` each, ``camera_keys``, ``canvas``, ``view_layout``) and ``dataset``
(a list of records with ``path``, in extraction order). An export's episode id is
``dataset index * 1_000_000 + the dataset's episode index``.

The recording holds one entity per episode (``episode_<id>``), with timelines
``frame`` (frame index) and ``time`` (seconds). Under ``episode_<id>/<source>/<view>``
it logs, at each drawn step, ``attention_z/overlay`` and ``attention_v/overlay``
(coloured, blended images), ``attention_z/map`` and ``attention_v/map`` (the
normalised float maps as depth images, so the viewer can recolour them),
``attention_z/patches`` / ``attention_v/patches`` (the raw patch grids),
``attention_z/scale/peak_over_uniform`` / ``attention_v/scale/peak_over_uniform`` (the raw
view map's largest patch over its mean: 1 for a flat map, so a figure whose min–max
normalisation shows a bright spot on a flat map reads as unfocused; no series for a view
without mass) and ``attention_v/points`` (the sampler's points); ``episode_<id>/<source>/attention_z_figure``
and ``attention_v_figure`` are the views' overlays on one canvas (the paper's figure
panel); ``episode_<id>/camera/<view>/rgb`` holds the RGB frame, ``episode_<id>/action`` and ``episode_<id>/state`` the scalars of
every frame (one ``send_columns`` call each) and ``episode_<id>/instruction`` the
task text. The blueprint draws each map kind as the paper does (a T for three
views, wrists above the front view), one column per source, with the series in tabs
under them (each series named in its plot's legend) and the viewer paused on the
``frame`` timeline, which opens it on the first frame.

With segmentation masks (``--masks DIR``, :mod:`copper_probe.data.masks`), each drawn
step also logs ``episode_<id>/camera/<view>/mask`` (a segmentation image, class names
and colours in the static annotation context of ``episode_<id>/camera``, drawn over
the figure views at half opacity) and the attention focus of
:mod:`copper_probe.metrics.focus` as scalar series:
``episode_<id>/<source>/<view>/<attention_z|attention_v>/focus/<region>/mass`` and
``.../iou`` per region present in the frame (each class and ``task_relevant``), and
the random-map baselines ``episode_<id>/camera/<view>/focus/<region>/baseline_mass``
and ``baseline_iou``; the blueprint adds one focus plot per source. The series measure
the unsmoothed maps, as ``copper-probe focus`` does, whatever the figures' smoothing.

The recording id is a hash of the inputs and options, and two runs log the same
rows; the file bytes still differ, since Rerun stamps its own row ids and log times.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from copper_probe._atomic import atomic_path
from copper_probe._atomic import check_writable as check_file
from copper_probe.data.lerobot import open_dataset
from copper_probe.diagnostics.focus import (
    FocusConfig,
    dataset_frames,
    default_masks,
    episode_masks,
    frame_views_focus,
)
from copper_probe.errors import UserInputError
from copper_probe.extractors.attention import MAP_KINDS, AttentionExport
from copper_probe.io.episode_ids import split_episode_id
from copper_probe.io.layout import ViewLayout
from copper_probe.metrics.focus import TASK_RELEVANT, mask_regions
from copper_probe.metrics.maps import peak_over_uniform
from copper_probe.viz.attention import (
    CMAP_V,
    CMAP_Z,
    DEFAULT_STEPS,
    compose_canvas,
    render_maps,
    sampler_points,
    select_steps,
)

logger = logging.getLogger(__name__)


APPLICATION_ID = "copper-probe-attention"
MAP_TITLES = {"attention_z": "m^Z", "attention_v": "m^V"}  # how the viewer's panels name them
MAX_SOURCES = 8  # exports side by side in one recording
_CMAPS = {"attention_z": CMAP_Z, "attention_v": CMAP_V}


# ---------------------------------------------------------------------- the recording
@dataclasses.dataclass(frozen=True)
class AttentionRecordingConfig:
    """What ``copper-probe attention`` draws."""

    episodes: tuple[int, ...]  # episodes to draw (each must be in every source)
    steps: int | None = DEFAULT_STEPS  # evenly spaced steps per episode; None draws every frame with attention
    smooth: bool = True  # Gaussian smoothing (σ = 6 px) of the resized maps

    def __post_init__(self) -> None:
        if not self.episodes:
            raise UserInputError("AttentionRecordingConfig.episodes: expected at least one episode, got none")
        if len(set(self.episodes)) != len(self.episodes):
            raise UserInputError(f"AttentionRecordingConfig.episodes: {list(self.episodes)} names an episode twice; pass each episode once")
        if self.steps is not None and self.steps < 1:
            raise UserInputError(f"AttentionRecordingConfig.steps: expected >= 1 or None, got {self.steps}")


def check_writable(out: Path) -> None:
    """A clear error now, before any work, when ``out`` cannot be written."""

    if out.is_dir():
        raise UserInputError(f"--out {out} is a directory; give a file path ending in .rrd")
    if out.suffix != ".rrd":
        raise UserInputError(f"--out {out}: expected a file ending in .rrd, got suffix {out.suffix!r}")
    check_file(out, "--out")


def _steps_for(sources: Sequence[AttentionExport], episode: int, steps: int | None) -> list[int]:
    for src in sources:
        if episode not in src.frames:
            shown = ", ".join(str(e) for e in src.episodes[:10]) + (" ..." if len(src.episodes) > 10 else "")
            raise UserInputError(
                f"episode {episode} is not in {src.path} (it holds episodes {shown or 'none'}); "
                "pick episodes the export holds"
            )
    common = set(sources[0].attention_frames(episode))
    for src in sources[1:]:
        common &= set(src.attention_frames(episode))
    if not common:
        where = " and ".join(str(s.path) for s in sources)
        raise UserInputError(
            f"{where} holds no attention for episode {episode} (extra.attn_rows lists none of its frames"
            f"{' in common' if len(sources) > 1 else ''}); extract with attention for that episode"
        )
    return select_steps(sorted(common), steps)


def _view_tree(views: Sequence[Any], layout: ViewLayout, name: str) -> Any:
    import rerun.blueprint as rrb

    if layout.view_layout == "tshape" and len(views) == 3:
        return rrb.Vertical(rrb.Horizontal(views[1], views[2]), views[0], name=name)
    return rrb.Horizontal(*views, name=name)


def _short_view(view: str) -> str:
    """A camera name short enough for a tile: cam_left_wrist -> left wrist, cam_high -> high."""
    return view.removeprefix("observation.images.").removeprefix("cam_").replace("_image", "").replace("_", " ")


def _series_colour(kind: str | None, v: int) -> list[int]:
    """A series' colour: m^Z in magma's hues, m^V in viridis', the uniform baselines in greys, by view."""
    table = _SERIES_COLOURS.get(kind, _BASELINE_COLOURS)
    return list(table[v % len(table)])


_SERIES_COLOURS = {"attention_z": ((183, 55, 121), (240, 96, 93), (252, 166, 54)),
                   "attention_v": ((49, 104, 142), (31, 158, 137), (142, 203, 57))}  # fmt: skip
_BASELINE_COLOURS = ((150, 150, 150), (110, 110, 110), (190, 190, 190))


def series_name(kind: str | None, view: str) -> str:
    """The legend name of a view's series: ``m^Z high``, ``m^V left wrist``, ``uniform high`` (baselines)."""
    return f"{MAP_TITLES[kind] if kind else 'uniform'} {_short_view(view)}"


def build_blueprint(layout: ViewLayout, sources: Sequence[str], episodes: Sequence[int], masks: bool = False,
                    focus_regions: Sequence[str] = (TASK_RELEVANT,)) -> Any:  # fmt: skip
    """One tab per episode: per source a column with the m^Z and m^V figures, then the series and text.

    The series sit in tabs under the figures, each as wide as the window, so that their
    legends leave the data readable: per source the peak / uniform ratio of each view's
    raw map (1 = flat, so a bright spot on a flat map reads as flat), then the action and
    the state (legend hidden: their channels are named on hover). With ``masks`` each
    figure view also draws the view's segmentation mask over the overlay, and focus tabs
    come first, one per source and map: the map's mass on ``focus_regions`` (the
    task-relevant union by default) in each view, beside the uniform baseline (the
    region's area share in the view).
    The viewer opens paused on the ``frame`` timeline; see :func:`viewer_url` for the
    first-frame cursor.
    """
    import rerun.blueprint as rrb

    tabs = []
    for e in episodes:
        base = f"episode_{e}"
        columns = []
        for src in sources:
            kinds = []
            for kind in MAP_KINDS:
                views = []
                for view in layout.view_names:
                    origin = f"{base}/{src}/{view}"
                    contents = [f"$origin/{kind}/overlay"]
                    if kind == "attention_v":
                        contents.append("$origin/attention_v/points")
                    if masks:
                        contents.append(f"/{base}/camera/{view}/mask")
                    title = f"{MAP_TITLES[kind]} {_short_view(view)}" + (f" · {src}" if len(sources) > 1 else "")
                    views.append(rrb.Spatial2DView(origin=origin, contents=contents, name=title))
                kinds.append(_view_tree(views, layout, f"{src} {MAP_TITLES[kind]}"))
            columns.append(rrb.Vertical(*kinds, name=src))
        legend = rrb.PlotLegend(corner="LeftTop", visible=True)
        plots = []
        if masks:  # one tab per source and map: few enough series that the legend names them all
            for src in sources:
                for kind in MAP_KINDS:
                    focus = [f"$origin/{src}/{view}/{kind}/focus/{region}/mass" for region in focus_regions
                             for view in layout.view_names]  # fmt: skip
                    focus += [f"$origin/camera/{view}/focus/{region}/baseline_mass" for region in focus_regions
                              for view in layout.view_names]  # fmt: skip
                    plots.append(rrb.TimeSeriesView(origin=base, contents=focus, name=f"{src} {MAP_TITLES[kind]} focus",
                                                    plot_legend=legend))  # fmt: skip
        for src in sources:
            scale = [f"$origin/{view}/{kind}/scale/peak_over_uniform"
                     for kind in MAP_KINDS for view in layout.view_names]  # fmt: skip
            plots.append(rrb.TimeSeriesView(origin=f"{base}/{src}", contents=scale, name=f"{src} peak/uniform",
                                            plot_legend=legend))  # fmt: skip
        hidden = rrb.PlotLegend(visible=False)
        plots += [
            rrb.TimeSeriesView(origin=f"{base}/action", name="action", plot_legend=hidden),
            rrb.TimeSeriesView(origin=f"{base}/state", name="state", plot_legend=hidden),
        ]
        scalars = rrb.Horizontal(rrb.Tabs(*plots, name="series"),
                                 rrb.TextDocumentView(origin=f"{base}/instruction", name="instruction"),
                                 column_shares=[5, 1])  # fmt: skip
        tabs.append(rrb.Vertical(rrb.Horizontal(*columns), scalars, row_shares=[5, 2], name=base))
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(timeline="frame", play_state="paused", state="collapsed"),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         collapse_panels=False)  # fmt: skip


def viewer_url(web_port: int, grpc_port: int, host: str = "127.0.0.1", frame: int | None = 0) -> str:
    """The web viewer's address for a served recording, its time cursor on ``frame`` (``#when=frame@N``).

    A blueprint cannot place the time cursor (Rerun's time panel has no field for it) and a
    recording opens on its last time; the Viewer URL's ``#when`` fragment puts it on the
    first drawn frame instead.
    """
    from urllib.parse import quote

    rec = f"rerun+http://{host}:{grpc_port}/proxy" + ("" if frame is None else f"#when=frame@{int(frame)}")
    return f"http://{host}:{web_port}/?url={quote(rec, safe='')}"


def _recording_id(sources: Sequence[AttentionExport], cfg: AttentionRecordingConfig,
                  focus: Mapping[str, Any] | None = None) -> str:  # fmt: skip
    inputs: dict[str, Any] = {"sources": [s.sha256 for s in sources], "episodes": list(cfg.episodes),
                              "steps": cfg.steps, "smooth": cfg.smooth}  # fmt: skip
    if focus is not None:
        inputs["focus"] = focus
    key = json.dumps(inputs, sort_keys=True)
    return "attention-" + hashlib.sha256(key.encode()).hexdigest()[:16]


@dataclasses.dataclass(frozen=True)
class EpisodeMasks:
    """One episode's segmentation masks and what the focus series need of them."""

    masks: Sequence[torch.Tensor]  # per view (model order) uint8 [T, H, W] at the frame size
    views: Sequence[Any]  # per view a copper_probe.diagnostics.focus.ViewFrame (camera, frame size, model crop)
    classes: Sequence[str]  # class names, index = class id
    regions: Mapping[str, Sequence[int]]  # region name -> class ids (copper_probe.metrics.focus.mask_regions)
    focus: Any  # the copper_probe.diagnostics.focus.FocusConfig of the series
    plotted: Sequence[str] = (TASK_RELEVANT,)  # regions the blueprint's focus plot draws


# Colours of the mask classes in the viewer, by class id (cycled); a class named "background" is transparent.
_MASK_COLORS = ((120, 120, 120, 255), (230, 60, 60, 255), (60, 200, 90, 255), (70, 130, 240, 255),
                (240, 200, 40, 255), (200, 80, 220, 255))  # fmt: skip
MASK_OPACITY = 0.5  # of the segmentation image drawn over the overlays


def _log_masks(rec: Any, base: str, layout: ViewLayout, masks: EpisodeMasks, f: int) -> None:
    import rerun as rr

    for view, m in zip(layout.view_names, masks.masks, strict=True):
        rec.log(f"{base}/camera/{view}/mask", rr.SegmentationImage(m[f].numpy(), opacity=MASK_OPACITY))


def _log_focus(rec: Any, base: str, name: str, kind: str, layout: ViewLayout, patch_map: torch.Tensor,
               masks: EpisodeMasks, f: int, baseline_done: set[str], named: set[str]) -> None:  # fmt: skip
    """Mass and IoU of one map per view and region (present regions only); the baselines once per view."""
    import rerun as rr

    focus = frame_views_focus(patch_map, layout, [m[f] for m in masks.masks], masks.views, masks.regions, masks.focus)
    several = len(masks.plotted) > 1
    for v, (view, ff) in enumerate(zip(layout.view_names, focus, strict=True)):
        if ff is None:
            continue
        for r, region in enumerate(masks.regions):
            if not bool(ff.present[r]):
                continue
            suffix = f" {region}" if several else ""
            mass = f"{base}/{name}/{view}/{kind}/focus/{region}/mass"
            _name_series(rec, named, mass, series_name(kind, view) + suffix, _series_colour(kind, v))
            rec.log(mass, rr.Scalars(float(ff.mass[r])))
            rec.log(f"{base}/{name}/{view}/{kind}/focus/{region}/iou", rr.Scalars(float(ff.iou[r])))
            if view not in baseline_done:
                area = f"{base}/camera/{view}/focus/{region}/baseline_mass"
                _name_series(rec, named, area, series_name(None, view) + suffix, _series_colour(None, v))
                rec.log(area, rr.Scalars(float(ff.area[r])))
                rec.log(f"{base}/camera/{view}/focus/{region}/baseline_iou", rr.Scalars(float(ff.random_iou[r])))
        baseline_done.add(view)


def _name_series(rec: Any, named: set[str], entity: str, name: str, colour: list[int], width: float = 2.0) -> None:
    """Give a scalar series its legend name and colour (static, once per entity)."""
    import rerun as rr

    if entity in named:
        return
    rec.log(entity, rr.SeriesLines(names=[name], colors=[colour], widths=[width]), static=True)
    named.add(entity)


def _log_episode(rec: Any, ds: Any, index: int, sources: Sequence[AttentionExport], layout: ViewLayout,
                 episode: int, steps: list[int], smooth: bool, names: Sequence[str],
                 masks: EpisodeMasks | None = None) -> None:  # fmt: skip
    """Log one episode: ``index`` is the dataset's episode index, ``episode`` the export's id."""
    import rerun as rr

    base = f"episode_{episode}"
    if masks is not None:
        labels = [rr.AnnotationInfo(id=i, label=c, color=(0, 0, 0, 0) if c == "background" else
                                    _MASK_COLORS[i % len(_MASK_COLORS)])
                  for i, c in enumerate(masks.classes)]  # fmt: skip
        rec.log(f"{base}/camera", rr.AnnotationContext(labels), static=True)
    info = ds.episode(index)
    cams = ds.resolve_cameras(list(layout.camera_keys))
    table = ds.table(index)
    frame_ids = np.arange(info.length, dtype=np.int64)
    times = table["timestamp"].astype(np.float64).reshape(-1) if "timestamp" in table else frame_ids / float(ds.fps)
    timelines = [rr.TimeColumn("frame", sequence=frame_ids), rr.TimeColumn("time", duration=times)]
    for key, entity in ((ds.action_key, "action"), (ds.state_key, "state")):
        if key is None or key not in table:
            continue
        values = table[key].astype(np.float64).reshape(info.length, -1)  # (T, channels)
        rec.log(f"{base}/{entity}", rr.SeriesLines(names=[f"{entity}[{i}]" for i in range(values.shape[1])]),
                static=True)  # fmt: skip
        rec.send_columns(
            f"{base}/{entity}", indexes=timelines,
            columns=rr.Scalars.columns(scalars=values.reshape(-1)).partition([values.shape[1]] * info.length),
        )  # fmt: skip
    rec.log(f"{base}/instruction", rr.TextDocument(info.task), static=True)
    decoded = ds.frames(index, steps, cams)
    named: set[str] = set()  # series that have their legend name
    for n, f in enumerate(tqdm(steps, desc=f"episode {episode}", unit="step", disable=None)):
        rec.set_time("frame", sequence=int(f))
        rec.set_time("time", duration=float(times[f]))
        rgb = [decoded[k][n] for k in cams]
        sizes = [(int(im.shape[0]), int(im.shape[1])) for im in rgb]
        for view, image in zip(layout.view_names, rgb, strict=True):
            rec.log(f"{base}/camera/{view}/rgb", rr.Image(image))
        baseline_done: set[str] = set()
        if masks is not None:
            _log_masks(rec, base, layout, masks, f)
        for src, name in zip(sources, names, strict=True):
            att = src.attention[episode][f]
            for kind, patch_map in (("attention_z", att.mz), ("attention_v", att.mv)):
                if patch_map is None:
                    continue
                if masks is not None:
                    _log_focus(rec, base, name, kind, layout, patch_map, masks, f, baseline_done, named)
                rendered = render_maps(patch_map, rgb, layout, _CMAPS[kind], smooth)
                for v, (view, vm) in enumerate(zip(layout.view_names, rendered, strict=True)):
                    path = f"{base}/{name}/{view}/{kind}"
                    ratio = peak_over_uniform(torch.from_numpy(vm.patches))
                    if ratio is not None:  # a view without mass has no shape (and no focus series either)
                        _name_series(rec, named, f"{path}/scale/peak_over_uniform", series_name(kind, view),
                                     _series_colour(kind, v))  # fmt: skip
                        rec.log(f"{path}/scale/peak_over_uniform", rr.Scalars(ratio))
                    rec.log(f"{path}/overlay", rr.Image(vm.overlay))
                    rec.log(
                        f"{path}/map", rr.DepthImage(vm.map01, meter=1.0, colormap=_CMAPS[kind], depth_range=[0.0, 1.0])
                    )
                    rec.log(f"{path}/patches", rr.Tensor(vm.patches, dim_names=["row", "col"]))
                rec.log(f"{base}/{name}/{kind}_figure", rr.Image(compose_canvas([v.overlay for v in rendered],
                                                                               layout.view_layout)))  # fmt: skip
            if att.coords is not None:
                for view, xy in zip(layout.view_names, sampler_points(att.coords, layout, sizes), strict=True):
                    rec.log(
                        f"{base}/{name}/{view}/attention_v/points", rr.Points2D(xy, radii=2.0, colors=[255, 255, 255])
                    )


def write_attention_recording(
    sources: Sequence[AttentionExport],
    out: str | os.PathLike[str],
    cfg: AttentionRecordingConfig,
    datasets: Sequence[str | os.PathLike[str]] | None = None,
    masks: Sequence[Any] | None = None,
    focus: Any = None,
) -> dict[str, Any]:
    """Write ``out`` (.rrd) with the attention maps of ``cfg.episodes`` from one or two exports.

    Args:
        sources: one export, or two to put side by side (``--compare``).
        out: the recording file, written atomically.
        cfg: episodes, steps and smoothing.
        datasets: the LeRobot datasets with the frames, in the export's dataset order
            (default: the paths in the first export's provenance).
        masks: segmentation mask folders (``copper_probe.data.masks.MaskSet``), one per
            dataset in the same order; with them (or with ``focus``, which then reads
            ``<dataset>/masks``) the recording also holds each view's mask and the
            attention-focus series (module docstring).
        focus: the ``copper_probe.diagnostics.focus.FocusConfig`` of the series (default: q = 10,
            unsmoothed maps, as ``copper-probe focus`` measures).

    Returns:
        a summary: recording id, sources, datasets, the steps drawn per episode and,
        with masks, the focus settings.
    """
    import rerun as rr


    if not 1 <= len(sources) <= MAX_SOURCES:
        raise UserInputError(
            f"expected one export and up to {MAX_SOURCES - 1} more with --compare, got {len(sources)}"
        )
    out = Path(out)
    check_writable(out)
    layout = sources[0].require_layout()
    for src in sources[1:]:
        other = src.require_layout()
        if other != layout:
            raise UserInputError(
                f"{src.path} has camera layout {other.to_dict()} but {sources[0].path} has "
                f"{layout.to_dict()}; compare exports of one dataset and model layout"
            )
    names = [s.name for s in sources]
    if len(set(names)) != len(names):
        # Same variant name twice: number every source so each has its own entities.
        names = [f"{n}_{i + 1}" for i, n in enumerate(names)]
    plan = {e: _steps_for(sources, e, cfg.steps) for e in cfg.episodes}
    roots = tuple(Path(d) for d in datasets) if datasets else sources[0].datasets
    opened: dict[int, Any] = {}
    for e in plan:
        d, _ = split_episode_id(e)
        if d >= len(roots):
            raise UserInputError(
                f"episode {e} comes from dataset {d} of the extraction, but {len(roots)} dataset(s) are known "
                f"({', '.join(map(str, roots)) or 'none in the provenance'}); pass --dataset for each, in order"
            )
        if d not in opened:
            opened[d] = open_dataset(roots[d])
    focus_setup = None
    if masks is not None or focus is not None:
        focus_setup = _focus_setup(sources[0], roots, plan, masks, focus)
    focus_key = None if focus_setup is None else focus_setup["key"]
    rec_id = _recording_id(sources, cfg, focus_key)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=rec_id)
    with atomic_path(out) as tmp:
        rec.save(str(tmp))
        try:
            for e, steps in plan.items():
                d, index = split_episode_id(e)
                ep_masks = None if focus_setup is None else focus_setup["episode"](e, steps)
                _log_episode(rec, opened[d], index, sources, layout, e, steps, cfg.smooth, names, ep_masks)
            plotted = (TASK_RELEVANT,) if focus_setup is None else focus_setup["plotted"]
            rec.send_blueprint(build_blueprint(layout, names, list(plan), masks=focus_setup is not None,
                                               focus_regions=plotted))  # fmt: skip
        finally:
            rec.flush()
            rec.disconnect()
    logger.info("wrote %s (%d episodes)", out, len(plan))
    summary: dict[str, Any] = {
        "recording": str(out),
        "recording_id": rec_id,
        "sources": [{"path": str(s.path), "name": n, "sha256": s.sha256} for s, n in zip(sources, names, strict=True)],
        "datasets": [str(roots[d]) for d in sorted(opened)],
        "steps": {str(e): s for e, s in plan.items()},
        "smooth": cfg.smooth,
    }
    if focus_setup is not None:
        summary["focus"] = {**focus_key, "masks": [m.record() for m in focus_setup["masks"]]}
    return summary


def _focus_setup(source: AttentionExport, roots: Sequence[Path], plan: Mapping[int, list[int]],
                 masks: Sequence[Any] | None, focus: Any) -> dict[str, Any]:  # fmt: skip
    """The mask folders, the recording-id key of the focus settings and a loader of each episode's masks."""

    cfg = focus if focus is not None else FocusConfig()
    sets = list(masks) if masks is not None else default_masks(roots)
    classes = sets[0].classes
    for ms in sets[1:]:
        if ms.classes != classes:
            raise UserInputError(
                f"mask folder {ms.root} names classes {list(ms.classes)}, {sets[0].root} {list(classes)}: expected "
                "one class list for every folder; make the info.json files agree"
            )
    regions = mask_regions(classes, cfg.relevant)
    # The focus plot draws the task-relevant union; without one, every class but the background.
    plotted = (TASK_RELEVANT,) if TASK_RELEVANT in regions else tuple(r for r in regions if r != "background")
    for e in plan:
        d, _ = split_episode_id(e)
        if d >= len(sets):
            raise UserInputError(
                f"episode {e} comes from dataset {d} of the extraction, but {len(sets)} mask folder(s) are given; "
                "pass --masks once per dataset, in the extraction's order"
            )
    frames: dict[int, Any] = {}

    def episode(e: int, steps: list[int]) -> EpisodeMasks:
        d, index = split_episode_id(e)
        if d not in frames:
            frames[d] = dataset_frames(source, roots[d] if d < len(roots) else None)
        views = frames[d].views
        return EpisodeMasks(masks=episode_masks(sets[d], frames[d], index, steps), views=views, classes=classes,
                            regions=regions, focus=cfg, plotted=plotted)  # fmt: skip

    key = {"q": float(cfg.q), "smooth": cfg.smooth, "regions": {r: list(ids) for r, ids in regions.items()},
           "mask_folders": [{"path": str(m.root), "info_sha256": m.info_sha256} for m in sets]}  # fmt: skip
    return {"masks": sets, "key": key, "episode": episode, "plotted": plotted}


# ---------------------------------------------------------------------- viewers
def check_port_free(host: str, port: int) -> None:
    """A clear error when ``host:port`` is already taken (the servers would pick another port silently)."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            raise UserInputError(
                f"port {port} on {host} is not available ({exc.strerror or exc}); pass another --port"
            ) from None


def _rerun_cli() -> str:
    exe = shutil.which("rerun")
    if exe is None:
        raise UserInputError("the 'rerun' command is not on PATH; install rerun-sdk (pip install 'copper-probe[viz]')")
    return exe


def viewer_command(recording: Path, *, serve: bool, bind: str = "127.0.0.1", port: int = 9090,
                   grpc_port: int = 9876) -> list[str]:  # fmt: skip
    """The ``rerun`` command line that opens ``recording`` natively or serves it to browsers on ``bind``."""
    if not serve:
        return [_rerun_cli(), str(recording)]
    return [_rerun_cli(), "--serve-web", "--bind", bind, "--web-viewer-port", str(port), "--port", str(grpc_port),
            str(recording)]  # fmt: skip


def open_viewer(
    recording: Path, *, serve: bool, bind: str = "127.0.0.1", port: int = 9090, grpc_port: int = 9876
) -> subprocess.Popen[bytes]:
    """Start the viewer (``--spawn``) or the web server (``--serve``) on ``recording``; returns the process.

    The process leads its own process group: the ``rerun`` on PATH may be a wrapper
    that starts the real binary, and :func:`stop_viewer` must reach both.
    """
    if serve:
        check_port_free(bind, port)
        check_port_free(bind, grpc_port)
    cmd = viewer_command(recording, serve=serve, bind=bind, port=port, grpc_port=grpc_port)
    logger.info("starting %s", " ".join(cmd))
    return subprocess.Popen(cmd, start_new_session=True)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def stop_viewer(proc: subprocess.Popen[bytes], timeout: float = 10.0) -> None:
    """Terminate a process from :func:`open_viewer` and everything it started; returns when all are gone."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout
    # The wrapper may exit before the binary it started: wait for the whole group.
    while (proc.poll() is None or _group_alive(proc.pid)) and time.monotonic() < deadline:
        time.sleep(0.05)
    if proc.poll() is None or _group_alive(proc.pid):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
