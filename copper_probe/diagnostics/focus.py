"""Attention focus of exported frames on segmentation masks (``copper-probe focus``).

For each frame of an export that carries attention (``extra.attn_rows``), each map
(m^Z from the final read block, m^V from the sampler's source patches; PROTOCOL.md
section 7) and each view, the view's patch grid is resized to the frame as stored in
the dataset, exactly as the figures do (bicubic; the figures' σ = 6 px smoothing only
with ``smooth``), and compared with that frame's mask by
:func:`copper_probe.metrics.focus.frame_focus`: the share of the view's attention
mass on each mask class and on the task-relevant union, the IoU of the top-q% pixels
with it, and the random-map baselines (area share; expected IoU of a random top-q%
region). Episode values are means over the episode's attention frames; the document
gives mean, sd, n and the Student-t 95% CI over episodes, per variant, view, map and
region, and the per-episode values for paired comparisons.

Where the model saw a centred crop of the frame (an export made with
``--resize center_crop``), the masks are cut to the same crop and the map is resized
to it. Masks are found in ``--masks DIR`` (one folder per dataset, in the extraction's
order) or, by default, in ``<dataset>/masks`` as ``simulate --masks`` writes them
(:mod:`copper_probe.data.masks`).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from copper_probe import __version__
from copper_probe.data.lerobot import open_dataset
from copper_probe.data.masks import MaskSet, open_masks
from copper_probe.diagnostics.base import option, provenance_of
from copper_probe.errors import UserInputError
from copper_probe.extractors.attention import (
    MAP_KINDS,
    AttentionExport,
    _datasets_from_provenance,
    load_attention_export,
)
from copper_probe.formatting import markdown_table, pm, signed_interval, text_table
from copper_probe.io.episode_ids import split_episode_id
from copper_probe.io.export import read_manifest
from copper_probe.io.layout import ViewLayout
from copper_probe.io.table import RepresentationTable
from copper_probe.metrics.focus import (
    DEFAULT_Q,
    RELEVANT_CLASSES,
    TASK_RELEVANT,
    FrameFocus,
    check_q,
    episode_focus,
    frame_focus,
    mask_regions,
    view_image_maps,
    view_shares,
)
from copper_probe.metrics.maps import SIGMA_PX
from copper_probe.metrics.stats import ATTENTION_KEYS, mean_ci
from copper_probe.parsing import episode_list, str_list

logger = logging.getLogger(__name__)

FOCUS_COMMAND = "focus"

NAME = FOCUS_COMMAND
HELP = "attention focus: share of m^Z / m^V mass and top-q% IoU on segmentation-mask classes"


@dataclasses.dataclass(frozen=True)
class FocusConfig:
    """What ``copper-probe focus`` measures."""

    # percent of a view's pixels in the top attention region, in (0, 100]
    q: float = option(DEFAULT_Q, "--q", show=lambda v: f"{v:g}",
                      help="top-q% of each view's pixels form the region (default {default})")
    # measure the figures' smoothed map (Gaussian, σ = 6 px) instead of the resized one
    smooth: bool = option(False, "--smooth",
                          help="measure the figures' smoothed map (Gaussian, sigma = 6 px), not the resized one")
    # classes of the task-relevant union; None: RELEVANT_CLASSES present
    relevant: tuple[str, ...] | None = option(None, "--relevant", parse=str_list, metavar="A,B",
                                              help="classes of the task-relevant union (default: "
                                              "manipulated_object,target,gripper)")
    # export episode ids to measure; None: every episode with attention
    episodes: tuple[int, ...] | None = option(None, "--episodes", parse=episode_list, action="extend",
                                              help="export episode ids, e.g. '0,3' (default: every episode with attention)")

    def __post_init__(self) -> None:
        check_q(self.q)
        if self.episodes is not None and len(set(self.episodes)) != len(self.episodes):
            raise UserInputError(f"FocusConfig.episodes: {list(self.episodes)} names an episode twice; name each once")


# ---------------------------------------------------------------------- frames and masks
@dataclasses.dataclass(frozen=True)
class ViewFrame:
    """How one view's frames, masks and maps line up."""

    camera_key: str  # dataset camera key
    frame_size: tuple[int, int]  # (H, W) of the camera's frames and masks
    crop: tuple[int, int, int, int]  # (top, left, height, width) of the part the model saw


def center_crop_box(height: int, width: int, h: int, w: int) -> tuple[int, int, int, int]:
    """(top, left, crop height, crop width): the largest centred crop of aspect h:w, as
    :func:`copper_probe.models.processor.resize_views` cuts it in ``center_crop`` mode."""
    crop_h, crop_w = (height, round(height * w / h)) if height * w <= width * h else (round(width * h / w), width)
    return (height - crop_h) // 2, (width - crop_w) // 2, crop_h, crop_w


@dataclasses.dataclass(frozen=True)
class DatasetFrames:
    """One dataset of an export, as the masks need it."""

    root: Path | None  # the dataset root, None when none is known
    views: tuple[ViewFrame, ...]  # model order
    lengths: Mapping[int, int] | None  # dataset episode index -> frames; None when the dataset is not here
    from_dataset: bool  # frame sizes read from the dataset (True) or from the export's layout (False)


def _provenance_layout(source: AttentionExport) -> tuple[list[dict[str, Any]], str]:
    prov = read_manifest(source.path).get("provenance") or {}
    lay = prov.get("layout") or {}
    resize = str(lay.get("resize") or (prov.get("extraction") or {}).get("resize") or "direct")
    return list(lay.get("views") or []), resize


def dataset_frames(source: AttentionExport, root: Path | None) -> DatasetFrames:
    """Frame sizes and episode lengths of ``root`` for ``source``'s views.

    Sizes come from the dataset when it is here, else from the export's layout (the
    model's view sizes, which are the frame sizes unless the extraction resized frames).
    """

    layout = source.require_layout()
    views_prov, resize = _provenance_layout(source)
    model_sizes = [(int(v["height"]), int(v["width"])) if "height" in v and "width" in v else None for v in views_prov]
    if len(model_sizes) != layout.num_views:
        model_sizes = [None] * layout.num_views
    here = root is not None and (Path(root) / "meta" / "info.json").is_file()
    if here:
        ds = open_dataset(root)
        keys = ds.resolve_cameras(list(layout.camera_keys))
        sizes = [(ds.cameras[k].height, ds.cameras[k].width) for k in keys]
        lengths: Mapping[int, int] | None = {e.episode_index: e.length for e in ds.episodes}
    else:
        if any(s is None for s in model_sizes):
            raise UserInputError(
                f"dataset {root or '(none named)'} is not here and {source.path} records no view sizes: expected "
                "the dataset to read the frame size from; pass --dataset DS"
            )
        logger.warning("dataset %s is not here: masks are checked against the model's view sizes", root)
        keys, sizes, lengths = list(layout.camera_keys), [s for s in model_sizes if s is not None], None
    views = []
    for key, (fh, fw), model in zip(keys, sizes, model_sizes, strict=True):
        if resize == "center_crop" and model is not None:
            crop = center_crop_box(fh, fw, *model)
        elif resize in ("direct", "center_crop"):
            crop = (0, 0, fh, fw)
        else:
            raise UserInputError(f"{source.path}: unknown resize mode {resize!r} in the provenance; extract it again")
        views.append(ViewFrame(camera_key=key, frame_size=(fh, fw), crop=crop))
    return DatasetFrames(root=None if root is None else Path(root), views=tuple(views), lengths=lengths,
                         from_dataset=here)


def episode_masks(masks: MaskSet, frames: DatasetFrames, index: int, needed: Sequence[int]) -> list[torch.Tensor]:
    """Each view's masks of dataset episode ``index``, uint8 [T, H, W] (model order), checked against the frames.

    Raises:
        UserInputError: a missing file, a wrong size, too few frames, an unknown class id.
    """
    length = frames.lengths.get(index) if frames.lengths is not None else None
    out = []
    for view in frames.views:
        m = masks.load(index, view.camera_key, size=view.frame_size, length=length)
        late = [f for f in needed if f >= m.shape[0]]
        if late:
            raise UserInputError(
                f"the masks of episode {index} camera {view.camera_key} in {masks.root} have {m.shape[0]} frames, "
                f"but frame {late[0]} has attention: expected one mask per frame; write masks for every frame"
            )
        out.append(m)
    return out


def crop(mask: torch.Tensor, box: tuple[int, int, int, int]) -> torch.Tensor:
    """The part [..., h, w] of ``mask`` [..., H, W] inside ``box`` (top, left, h, w)."""
    top, left, h, w = box
    return mask[..., top : top + h, left : left + w]


def frame_views_focus(patch_map: torch.Tensor, layout: ViewLayout, masks: Sequence[torch.Tensor],
                      views: Sequence[ViewFrame], regions: Mapping[str, Sequence[int]],
                      cfg: FocusConfig) -> list[FrameFocus | None]:  # fmt: skip
    """The focus of one frame's map [N] on each view's mask [H, W] (model order); None for a view without mass."""
    cropped = [crop(m, v.crop) for m, v in zip(masks, views, strict=True)]
    maps = view_image_maps(patch_map, layout, [tuple(m.shape) for m in cropped], smooth=cfg.smooth)
    return [
        frame_focus(a, m, regions, cfg.q) if bool(a.sum() > 0) else None for a, m in zip(maps, cropped, strict=True)
    ]


# ---------------------------------------------------------------------- the document
def default_masks(roots: Sequence[Path]) -> list[MaskSet]:
    """``<dataset>/masks`` of each dataset, in order."""
    if not roots:
        raise UserInputError(
            "no dataset is known for the masks: expected --masks DIR (one per dataset) or an export whose provenance "
            "names its datasets; pass --masks"
        )
    return [open_masks(Path(r) / "masks") for r in roots]


def _unique_names(sources: Sequence[AttentionExport]) -> list[str]:
    names = [s.name for s in sources]
    if len(set(names)) == len(names):
        return names
    return [f"{n}_{i + 1}" for i, n in enumerate(names)]


class _Accumulator:
    """Frames of one (source, view, map): per episode the FrameFocus list and the view shares."""

    def __init__(self) -> None:
        self.frames: dict[int, list[FrameFocus]] = {}
        self.shares: dict[int, list[float]] = {}
        self.without_mass = 0


def _region_entry(per_episode: Mapping[int, dict[str, torch.Tensor]], r: int) -> dict[str, Any]:
    rows = [(e, v) for e, v in sorted(per_episode.items()) if int(v["frames"][r]) > 0]
    col = {k: [float(v[k][r]) for _, v in rows] for k in ("mass", "iou", "area", "random_iou")}
    diff_mass = [m - a for m, a in zip(col["mass"], col["area"], strict=True)]
    diff_iou = [i - b for i, b in zip(col["iou"], col["random_iou"], strict=True)]
    return {
        "mass": mean_ci(col["mass"], allow_empty=True, keys=ATTENTION_KEYS),
        "iou": mean_ci(col["iou"], allow_empty=True, keys=ATTENTION_KEYS),
        "baseline": {"mass": mean_ci(col["area"], allow_empty=True, keys=ATTENTION_KEYS), "iou": mean_ci(col["random_iou"], allow_empty=True, keys=ATTENTION_KEYS)},
        "mass_minus_baseline": mean_ci(diff_mass, allow_empty=True, keys=ATTENTION_KEYS),
        "iou_minus_baseline": mean_ci(diff_iou, allow_empty=True, keys=ATTENTION_KEYS),
        "frames": sum(int(v["frames"][r]) for _, v in rows),
        "per_episode": {
            "episode": [e for e, _ in rows],
            "frames": [int(v["frames"][r]) for _, v in rows],
            "mass": col["mass"],
            "iou": col["iou"],
            "baseline_mass": col["area"],
            "baseline_iou": col["random_iou"],
        },
    }


def _chosen_episodes(src: AttentionExport, cfg: FocusConfig) -> list[int]:
    """The episodes to measure: ``cfg.episodes`` (each must have attention) or every one with attention."""
    with_attention = [e for e in src.episodes if src.attention_frames(e)]
    chosen = list(cfg.episodes) if cfg.episodes is not None else with_attention
    missing = [e for e in chosen if e not in with_attention]
    if missing:
        raise UserInputError(
            f"episode {missing[0]} has no attention in {src.path} (episodes with attention: "
            f"{', '.join(map(str, with_attention[:10])) or 'none'}); pick episodes the export holds attention for"
        )
    if not chosen:
        raise UserInputError(
            f"{src.path} holds no attention (no extra.attn_rows in any shard); extract with --attention-frames"
        )
    return chosen


def _source_focus(src: AttentionExport, name: str, chosen: Sequence[int], roots: Sequence[Path],
                  mask_sets: Sequence[MaskSet], regions: Mapping[str, tuple[int, ...]],
                  cfg: FocusConfig) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:  # fmt: skip
    """(results, view shares, frame counts) of one export: view -> map -> region entry / statistic / counts."""
    layout = src.require_layout()
    frames_by_dataset: dict[int, DatasetFrames] = {}
    acc = {(view, kind): _Accumulator() for view in layout.view_names for kind in MAP_KINDS}
    kinds_seen: set[str] = set()
    for e in tqdm(chosen, desc=f"focus {name}", unit="episode", disable=None):
        d, index = split_episode_id(e)
        if d >= len(mask_sets):
            raise UserInputError(
                f"episode {e} comes from dataset {d} of the extraction, but {len(mask_sets)} mask folder(s) are "
                "given; pass --masks once per dataset, in the extraction's order"
            )
        if d not in frames_by_dataset:
            frames_by_dataset[d] = dataset_frames(src, roots[d] if d < len(roots) else None)
        geo = frames_by_dataset[d]
        steps = src.attention_frames(e)
        view_masks = episode_masks(mask_sets[d], geo, index, steps)
        for f in steps:
            att = src.attention[e][f]
            for kind, patch_map in zip(MAP_KINDS, (att.mz, att.mv), strict=True):
                if patch_map is None:
                    continue
                kinds_seen.add(kind)
                shares = view_shares(patch_map, layout)
                focus = frame_views_focus(patch_map, layout, [m[f] for m in view_masks], geo.views, regions, cfg)
                for v, (view, ff) in enumerate(zip(layout.view_names, focus, strict=True)):
                    a = acc[(view, kind)]
                    a.shares.setdefault(e, []).append(float(shares[v]))
                    if ff is None:
                        a.without_mass += 1
                        continue
                    a.frames.setdefault(e, []).append(ff)
    if not kinds_seen:
        raise UserInputError(f"{src.path} holds attention rows but neither m^Z nor m^V; extract it again")
    region_names = list(regions)
    res: dict[str, Any] = {}
    shares_out: dict[str, Any] = {}
    counts: dict[str, Any] = {}
    for view in layout.view_names:
        res[view], shares_out[view], counts[view] = {}, {}, {}
        for kind in MAP_KINDS:
            if kind not in kinds_seen:
                continue
            a = acc[(view, kind)]
            per_episode = {ep: episode_focus(ff) for ep, ff in a.frames.items()}
            res[view][kind] = {r: _region_entry(per_episode, i) for i, r in enumerate(region_names)}
            shares_out[view][kind] = mean_ci([sum(s) / len(s) for _, s in sorted(a.shares.items())], allow_empty=True, keys=ATTENTION_KEYS)
            counts[view][kind] = {"frames": sum(len(x) for x in a.frames.values()),
                                  "frames_without_mass": a.without_mass}  # fmt: skip
    return res, shares_out, counts


def focus_document(sources: Sequence[AttentionExport], cfg: FocusConfig = FocusConfig(),
                   masks: Sequence[MaskSet] | None = None,
                   datasets: Sequence[str | os.PathLike[str]] | None = None) -> dict[str, Any]:  # fmt: skip
    """The ``focus`` result of one or more exports (variants) on segmentation masks.

    Args:
        sources: exports with attention (``copper_probe.viz.recording.load_attention_export``).
        cfg: q, smoothing, the task-relevant classes and the episodes.
        masks: one mask folder per dataset of the extraction, in its order (default:
            ``<dataset>/masks`` of each dataset).
        datasets: the datasets, in the extraction's order (default: the provenance's).

    Returns:
        the JSON-ready document (see the README's "Attention focus").

    Raises:
        UserInputError: no attention, missing or mismatched masks, unknown classes.
    """
    if not sources:
        raise UserInputError("focus needs at least one export with attention")
    names = _unique_names(sources)
    used_masks: dict[str, MaskSet] = {}
    results: dict[str, Any] = {}
    shares_doc: dict[str, Any] = {}
    episodes_doc: dict[str, list[int]] = {}
    frames_doc: dict[str, Any] = {}
    regions: dict[str, tuple[int, ...]] | None = None
    classes: tuple[str, ...] | None = None
    for src, name in zip(sources, names, strict=True):
        src.require_layout()
        roots = tuple(Path(d) for d in datasets) if datasets else src.datasets
        mask_sets = list(masks) if masks else default_masks(roots)
        for ms in mask_sets:
            if classes is None:
                classes = ms.classes
                regions = mask_regions(classes, cfg.relevant)
            elif ms.classes != classes:
                raise UserInputError(
                    f"mask folder {ms.root} names classes {list(ms.classes)}, another {list(classes)}: expected one "
                    "class list for every folder; make the info.json files agree"
                )
            used_masks.setdefault(str(ms.root), ms)
        assert regions is not None and classes is not None
        chosen = _chosen_episodes(src, cfg)
        res, shares_out, counts = _source_focus(src, name, chosen, roots, mask_sets, regions, cfg)
        results[name], shares_doc[name], frames_doc[name] = res, shares_out, counts
        episodes_doc[name] = chosen
    assert regions is not None and classes is not None
    return {
        "command": FOCUS_COMMAND,
        "toolkit": {"name": "copper-probe", "version": __version__},
        "inputs": [_input_record(s, n) for s, n in zip(sources, names, strict=True)],
        "masks": [ms.record() for _, ms in sorted(used_masks.items())],
        "q": float(cfg.q),
        "seed": None,
        "settings": {
            "q": float(cfg.q),
            "smooth": cfg.smooth,
            "sigma_px": SIGMA_PX if cfg.smooth else None,
            "maps": list(MAP_KINDS),
            "classes": list(classes),
            "regions": {r: [classes[i] for i in ids] for r, ids in regions.items()},
            "episodes": episodes_doc,
        },
        "readings": FOCUS_READINGS,
        "frames": frames_doc,
        "results": results,
        "view_share": shares_doc,
    }


FOCUS_READINGS: dict[str, str] = {
    "map": "each view's patch grid of m^Z (final read block, mean over heads and queries) or m^V, resized "
    "bicubically to the frame as stored (the figures' map before min-max normalisation and colour); "
    "bicubic undershoot clamped to 0",
    "mass": "share of the view's map mass on the region (the map renormalised per view; the view's share of all "
    "views' attention is view_share)",
    "top_region": "the k = max(1, ceil(q * P / 100)) pixels of largest map value, ties to the lower row-major index",
    "iou": "|top region ∩ region| / |top region ∪ region|",
    "baseline_mass": "uniform map: the region's share of the view's pixels",
    "baseline_iou": "expected IoU of a uniformly random k-pixel region: sum over x of the hypergeometric "
    "P(X = x | P, m, k) * x / (k + m - x)",
    "task_relevant": f"union of the classes {', '.join(RELEVANT_CLASSES)} (those the masks have, or --relevant)",
    "absent_regions": "a (frame, view, region) whose region has no pixel is left out; an episode without any "
    "counts for no region value",
    "aggregation": "mean over an episode's attention frames, then mean, sd (ddof 1), n and the Student-t 95% "
    "half-width ci95 across episodes",
    "crop": "with --resize center_crop exports, masks are cut to the model's centred crop",
    "seed": "no random draws: the baselines are exact expectations",
}


def _input_record(src: AttentionExport, name: str) -> dict[str, Any]:
    manifest = read_manifest(src.path)
    prov = manifest.get("provenance") or {}
    return {
        "name": name,
        "path": str(src.path),
        "sha256": src.sha256,
        "variant": manifest.get("variant"),
        "checkpoint": prov.get("checkpoint"),
        "dataset": [str(p) for p in src.datasets],
    }


# ---------------------------------------------------------------------- tables
def _rows(doc: Mapping[str, Any]) -> list[list[str]]:
    rows = []
    for name, views in doc["results"].items():
        for view, kinds in views.items():
            for kind, regions in kinds.items():
                for region, e in regions.items():
                    rows.append([name, kind, view, region, str(e["mass"]["n"]), pm(e["mass"], spread="ci95"),
                                 pm(e["baseline"]["mass"], spread="none"), pm(e["iou"], spread="ci95"), pm(e["baseline"]["iou"], spread="none")])  # fmt: skip
    return rows


FOCUS_HEADERS = ("variant", "map", "view", "region", "episodes", "mass (95% CI)", "uniform mass", "IoU (95% CI)",
                 "random IoU")  # fmt: skip


def text(doc: Mapping[str, Any]) -> str:
    """The focus document as a plain-text table (one row per variant, map, view and region)."""
    regions = doc["settings"]["regions"]
    union = f"; {TASK_RELEVANT} = {' + '.join(regions[TASK_RELEVANT])}" if TASK_RELEVANT in regions else ""
    head = (f"Attention focus — top {doc['q']:g}% region, mean ± 95% CI over episodes (random-map baselines "
            f"beside){union}")  # fmt: skip
    return "\n".join([head, "", text_table(FOCUS_HEADERS, _rows(doc))])


def markdown(doc: Mapping[str, Any]) -> list[str]:
    """The focus document as Markdown lines: a heading, a note and one table (for reports)."""
    regions = doc["settings"]["regions"]
    union = f" `{TASK_RELEVANT}` = {' + '.join(regions[TASK_RELEVANT])}." if TASK_RELEVANT in regions else ""
    note = ("Mass: share of a view's attention on the region; IoU of the top-q% pixels with it; beside each, the "
            f"random-map baseline (uniform map: the area share; random region: the expected IoU).{union}")  # fmt: skip
    out = [f"## Attention focus (top {doc['q']:g}% region; mean ± 95% CI over episodes)", "", note, ""]

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"

    out += [line(FOCUS_HEADERS), "|" + "|".join("---" for _ in FOCUS_HEADERS) + "|", *(line(r) for r in _rows(doc))]
    return [*out, ""]


MAP_NAMES = {"attention_z": "m^Z", "attention_v": "m^V"}


def focus_differences(doc: Mapping[str, Any], baseline: str, region: str = TASK_RELEVANT) -> list[dict[str, Any]]:
    """Per variant ≠ ``baseline``, view and map: the paired difference of the region's mass (variant − baseline,
    over the episodes both hold), each side's mass and the uniform map's, and whether both sit at or below it."""
    res = doc.get("results", {})
    if baseline not in res:
        return []
    out = []
    for name, views in res.items():
        if name == baseline:
            continue
        for view, kinds in views.items():
            for kind, regions in kinds.items():
                mine, theirs = regions.get(region), res[baseline].get(view, {}).get(kind, {}).get(region)
                if mine is None or theirs is None:
                    continue
                a = dict(zip(mine["per_episode"]["episode"], mine["per_episode"]["mass"], strict=True))
                b = dict(zip(theirs["per_episode"]["episode"], theirs["per_episode"]["mass"], strict=True))
                both = sorted(set(a) & set(b))
                stats = mean_ci([a[e] - b[e] for e in both], difference=True, unit="episodes") if both else None
                uniform = float(theirs["baseline"]["mass"]["mean"])
                out.append({"comparison": f"{name} − {baseline}", "view": view, "map": MAP_NAMES.get(kind, kind),
                            "difference": stats, "mass": float(mine["mass"]["mean"]),
                            "baseline_mass": float(theirs["mass"]["mean"]), "uniform": uniform,
                            "both_unfocused": float(mine["mass"]["mean"]) <= uniform
                            and float(theirs["mass"]["mean"]) <= uniform})  # fmt: skip
    return out


def differences_markdown(doc: Mapping[str, Any], baseline: str) -> list[str]:
    """The focus-differences table of a report: variant − baseline mass on the task-relevant pixels."""
    rows = focus_differences(doc, baseline)
    if not rows:
        return []
    out = [f"## Attention-focus differences ({TASK_RELEVANT} mass, variant − {baseline})", "",
           "Paired over the episodes both variants hold; beside each, both variants' mass and the uniform map's "
           "(the region's share of the view's pixels). **Both unfocused**: neither map puts more mass on the region "
           "than a uniform map would, so their difference says nothing about focus.", ""]  # fmt: skip
    table = [[r["comparison"], r["map"], r["view"], signed_interval(r["difference"]).split(" (n")[0] if r["difference"]
              else "n/a", str(r["difference"]["n"]) if r["difference"] else "0", f"{r['mass']:.4f}",
              f"{r['baseline_mass']:.4f}", f"{r['uniform']:.4f}", "both unfocused" if r["both_unfocused"] else ""]
             for r in rows]  # fmt: skip
    return out + markdown_table(["comparison", "map", "view", "difference [95% CI]", "episodes", "variant mass",
                                 f"{baseline} mass", "uniform mass", "note"], table) + [""]  # fmt: skip


# ---------------------------------------------------------------------- the report's inputs
def _export_path(table: RepresentationTable) -> Path | None:
    path = table.source.get("path")
    if not path or not Path(path).is_dir() or not (Path(path) / "manifest.json").is_file():
        return None
    return Path(path)



def focus_of_inputs(variants: Sequence[Any], masks: Sequence[str] | None, notes: list[str]) -> dict[str, Any] | None:
    """The focus document of every input that is an export with attention (None when none is).

    Raises:
        UserInputError: ``masks`` given but unreadable, or masks that do not fit the frames.
    """

    sources = []
    for v in variants:
        path = _export_path(v.table)
        if path is None:
            continue
        if not masks:  # look for the masks before reading any attention map
            roots = _datasets_from_provenance(provenance_of(v.table))
            missing = [str(Path(d) / "masks") for d in roots if not (Path(d) / "masks" / "info.json").is_file()]
            if not roots or missing:
                where = missing[0] if missing else "(the provenance names no dataset)"
                notes.append(f"{v.label}: no mask folder at {where}: no attention focus (pass --masks DIR)")
                continue
        src = load_attention_export(path)
        if src.layout is None or not any(src.attention_frames(e) for e in src.episodes):
            notes.append(f"{v.label}: the export holds no attention maps: no attention focus")
            continue
        sources.append(dataclasses.replace(src, name=v.label))
    if not sources:
        return None
    mask_sets = [open_masks(m) for m in masks] if masks else None
    return focus_document(sources, FocusConfig(), masks=mask_sets)
