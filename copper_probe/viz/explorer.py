"""The 3D explorer (``copper-probe explore``): representation trajectories in a browser, served by viser.

Each export is one variant. A representation (z by default) is flattened as the
metrics flatten it (PROTOCOL.md section 1) and projected on the first three
principal axes of a PCA fitted on that export's clean rows (float64 SVD; each axis's
sign is fixed so that its largest-magnitude loading is positive, so two runs draw
the same picture). Each chosen episode is a curve coloured by time (viridis, start
dark); perturbed states are points coloured by kind, each joined to its clean state
by a grey segment. A frame slider moves a marker along the focused episode and shows
the frame with its m^Z and m^V overlays (T canvas) when the export holds attention
for that frame and the dataset can be opened; otherwise the plain frame, or a note.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import os
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from copper_probe.data.lerobot import open_dataset
from copper_probe.errors import UserInputError
from copper_probe.extractors.attention import AttentionExport, load_attention_export
from copper_probe.io.episode_ids import split_episode_id
from copper_probe.io.export import load_export
from copper_probe.io.table import RepresentationTable, flatten_rep
from copper_probe.viz.attention import (
    CMAP_V,
    CMAP_Z,
    colormap_table,
    compose_canvas,
    render_maps,
)
from copper_probe.viz.recording import check_port_free

logger = logging.getLogger(__name__)

# Colours of the perturbation kinds (matplotlib's tab10, as uint8).
_KIND_COLOURS = np.array(
    [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
     [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]], dtype=np.uint8,
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Variant:
    """One export as the explorer shows it."""

    name: str  # the variant (or directory) name shown in the GUI
    table: RepresentationTable  # the export's clean and perturbed rows
    attention: AttentionExport  # the export's attention and layout
    datasets: tuple[Path, ...]  # datasets the frames come from, in the extraction's order


# Up to this many rows (or columns, whichever is fewer) the PCA is an exact float64 SVD;
# above it (tens of thousands of 13,824-wide rows) a seeded randomized SVD in float32.
EXACT_PCA_MAX = 4096
PCA_SEED = 0  # seed of the randomized SVD's Gaussian test matrix


@dataclasses.dataclass(frozen=True)
class Projection:
    """A 3D PCA of one representation of one variant."""

    mean: torch.Tensor  # float64 [D]
    axes: torch.Tensor  # float64 [3, D], orthonormal rows, sign-fixed
    scale: float  # divides projected points so the clean cloud fits in [-1, 1]^3
    explained: tuple[float, ...]  # share of the variance on each axis
    method: str  # "exact" (float64 SVD) or "randomized" (torch.svd_lowrank, seeded)
    seed: int | None  # the randomized SVD's seed; None for the exact one


def fit_pca(x: torch.Tensor, dims: int = 3, *, exact_max: int = EXACT_PCA_MAX, seed: int = PCA_SEED) -> Projection:
    """PCA of the rows of ``x`` [n, D] onto ``dims`` axes (missing axes, when n or D is smaller, are zero).

    The sign of each axis is fixed (its largest-magnitude loading is positive) and
    the randomized SVD is seeded, so the projection is a deterministic function of ``x``.
    """
    if x.ndim != 2 or x.shape[0] < 2:
        raise UserInputError(f"a PCA needs at least 2 rows of features [n, D], got shape {tuple(x.shape)}")
    exact = min(x.shape) <= exact_max
    x = x.to(torch.float64 if exact else torch.float32)
    mean = x.mean(dim=0, dtype=torch.float64)
    xc = x - mean.to(x.dtype)
    total = float(torch.sum(xc * xc, dtype=torch.float64))
    if exact:
        _, s, vh = torch.linalg.svd(xc, full_matrices=False)
    else:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            _, s, v = torch.svd_lowrank(xc, q=min(dims + 7, *x.shape), niter=4)
        s, vh = s.to(torch.float64), v.T.to(torch.float64)
    axes = torch.zeros(dims, x.shape[1], dtype=torch.float64)
    k = min(dims, vh.shape[0])
    axes[:k] = vh[:k]
    for i in range(k):
        j = int(axes[i].abs().argmax())
        if axes[i, j] < 0:
            axes[i] = -axes[i]
    var = (s[:dims] ** 2).tolist()
    explained = tuple(v / total if total > 0 else 0.0 for v in var) + (0.0,) * (dims - len(var))
    extent = float(((xc.to(torch.float64) @ axes.T) if exact else (xc @ axes.T.to(xc.dtype))).abs().max())
    return Projection(mean, axes, extent if extent > 0 else 1.0, explained, "exact" if exact else "randomized",
                      None if exact else seed)  # fmt: skip


def project(p: Projection, x: torch.Tensor) -> np.ndarray:
    """Rows of ``x`` [n, D] in the PCA's scaled 3D space: float32 [n, 3]."""
    return (((x.to(torch.float64) - p.mean) @ p.axes.T) / p.scale).to(torch.float32).numpy()


def time_colours(n: int) -> np.ndarray:
    """Viridis from the first to the last of ``n`` frames: uint8 [n, 3]."""

    idx = np.round(np.linspace(0, 255, n)).astype(np.intp) if n > 1 else np.zeros(n, dtype=np.intp)
    return colormap_table("viridis")[idx]


def load_variants(paths: Sequence[str | os.PathLike[str]],
                  datasets: Sequence[str | os.PathLike[str]] | None = None) -> list[Variant]:  # fmt: skip
    """Open each export directory as a variant; names are made unique in order."""

    if not paths:
        raise UserInputError("the explorer needs at least one export directory")
    out: list[Variant] = []
    seen: dict[str, int] = {}
    for path in paths:
        p = Path(path)
        if not p.is_dir():
            raise UserInputError(f"{p} is not a directory; pass export directories written by 'copper-probe extract'")
        table = load_export(p)
        att = load_attention_export(p, verify=False)
        name = att.name
        seen[name] = seen.get(name, 0) + 1
        if seen[name] > 1:
            name = f"{name}_{seen[name]}"
        roots = tuple(Path(d) for d in datasets) if datasets else att.datasets
        out.append(Variant(name=name, table=table, attention=att, datasets=roots))
    return out


class Explorer:
    """A running viser server showing ``variants``; GUI handles are attributes for scripting and tests.

    Args:
        variants: from :func:`load_variants`.
        host: address to listen on (127.0.0.1 keeps it on this machine).
        port: port to listen on; 0 picks a free one (see ``port``).
    """

    def __init__(self, variants: Sequence[Variant], host: str = "127.0.0.1", port: int = 8080) -> None:
        import viser

        if not variants:
            raise UserInputError("the explorer needs at least one export")
        if port != 0:
            # viser silently moves to the next free port; a user who named one must get it or an error.
            check_port_free(host, port)
        self.variants = {v.name: v for v in variants}
        self._lock = threading.Lock()
        self._projections: dict[tuple[str, str], Projection] = {}
        self._datasets: dict[tuple[str, int], Any] = {}
        self._nodes: list[Any] = []
        self._marker: Any = None
        # viser prints its address table to stdout; library code logs instead.
        banner = io.StringIO()
        with contextlib.redirect_stdout(banner):
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        logger.debug("viser: %s", banner.getvalue().strip())
        self.server.scene.set_up_direction("+z")
        # Projected points lie in [-1, 1]^3; start the camera where the whole cloud is in view.
        self.server.initial_camera.position = (2.2, -2.2, 1.6)
        self.server.initial_camera.look_at = (0.0, 0.0, 0.0)
        gui = self.server.gui
        first = variants[0]
        self.variant = gui.add_dropdown("variant", tuple(self.variants), initial_value=first.name)
        self.rep = gui.add_dropdown("representation", self._reps(first), initial_value=self._reps(first)[0])
        self.show_perturbed = gui.add_checkbox("perturbed states", initial_value=True)
        self.focus = gui.add_dropdown("episode", self._episode_names(first))
        self.frame = gui.add_slider("frame", min=0, max=1, step=1, initial_value=0)
        self.info = gui.add_markdown("")
        self.image = gui.add_image(np.zeros((8, 8, 3), dtype=np.uint8), label="frame and attention")
        self._episode_boxes: dict[int, Any] = {}
        self._episode_folder: Any = None
        self._build_episode_boxes(first)
        self.variant.on_update(lambda _: self._on_variant())
        self.rep.on_update(lambda _: self.redraw())
        self.show_perturbed.on_update(lambda _: self.redraw())
        self.focus.on_update(lambda _: self._on_focus())
        self.frame.on_update(lambda _: self.show_frame())
        self._on_focus()
        logger.info("explorer on http://%s:%d", host, self.port)

    # ------------------------------------------------------------------ state
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def current(self) -> Variant:
        return self.variants[self.variant.value]

    @staticmethod
    def _reps(v: Variant) -> tuple[str, ...]:
        order = ("z", "v", "f", "f_k")
        return tuple(r for r in order if r in v.table.reps) + tuple(sorted(set(v.table.reps) - set(order)))

    @staticmethod
    def _episode_names(v: Variant) -> tuple[str, ...]:
        return tuple(str(e) for e in v.table.episodes())

    def _build_episode_boxes(self, v: Variant) -> None:
        # A new folder (not new boxes in the old one) keeps the list at the bottom of the panel.
        if self._episode_folder is not None:
            self._episode_folder.remove()
        self._episode_boxes = {}
        self._episode_folder = self.server.gui.add_folder("shown episodes")
        with self._episode_folder:
            for e in v.table.episodes():
                box = self.server.gui.add_checkbox(f"episode {e}", initial_value=True)
                box.on_update(lambda _: self.redraw())
                self._episode_boxes[e] = box

    def shown_episodes(self) -> list[int]:
        """Episodes whose checkbox is ticked."""
        return [e for e, box in self._episode_boxes.items() if box.value]

    def _on_variant(self) -> None:
        v = self.current
        reps = self._reps(v)
        self.rep.options = reps
        if self.rep.value not in reps:
            self.rep.value = reps[0]
        self.focus.options = self._episode_names(v)
        self._build_episode_boxes(v)
        self._on_focus()

    def _on_focus(self) -> None:
        frames = self._focus_frames()
        self.frame.max = max(1, len(frames) - 1)
        if self.frame.value > len(frames) - 1:
            self.frame.value = 0
        self.redraw()

    def _focus_frames(self) -> list[int]:
        v, e = self.current, int(self.focus.value)
        return sorted(v.table.frame[v.table.episode == e].tolist())

    def projection(self, variant: str, rep: str) -> Projection:
        """The PCA of ``rep`` fitted on variant ``variant``'s clean rows (cached)."""

        key = (variant, rep)
        if key not in self._projections:
            table = self.variants[variant].table
            self._projections[key] = fit_pca(flatten_rep(rep, table.require_rep(rep)))
        return self._projections[key]

    # ------------------------------------------------------------------ drawing
    def redraw(self) -> None:
        """Draw the shown episodes' curves and perturbed states of the chosen variant and representation."""

        with self._lock:
            for node in self._nodes:
                node.remove()
            self._nodes = []
            v, rep = self.current, self.rep.value
            table = v.table
            proj = self.projection(v.name, rep)
            clean = project(proj, flatten_rep(rep, table.reps[rep]))
            scene = self.server.scene
            for e in self.shown_episodes():
                rows = torch.nonzero(table.episode == e).flatten()
                rows = rows[torch.argsort(table.frame[rows])]
                pts = clean[rows.numpy()]
                if len(pts) >= 2:
                    colours = time_colours(len(pts))
                    segs = np.stack([pts[:-1], pts[1:]], axis=1)  # (n-1, 2, 3)
                    cols = np.stack([colours[:-1], colours[1:]], axis=1)  # (n-1, 2, 3)
                    self._nodes.append(scene.add_line_segments(f"/{v.name}/episode_{e}/curve", segs, cols,
                                                               thickness=3.0, thickness_units="screen"))  # fmt: skip
                self._nodes.append(scene.add_point_cloud(f"/{v.name}/episode_{e}/states", pts,
                                                         time_colours(len(pts)), point_size=0.02,
                                                         point_shape="circle"))  # fmt: skip
            pert = table.perturbed
            if self.show_perturbed.value and pert is not None and rep in pert.reps and pert.count:
                keep = torch.isin(table.episode[pert.row], torch.tensor(self.shown_episodes(), dtype=torch.int64))
                if bool(keep.any()):
                    p_pts = project(proj, flatten_rep(rep, pert.reps[rep][keep]))
                    anchors = clean[pert.row[keep].numpy()]
                    kinds = pert.kind[keep].numpy() % len(_KIND_COLOURS)
                    self._nodes.append(scene.add_point_cloud(f"/{v.name}/perturbed/points", p_pts,
                                                             _KIND_COLOURS[kinds], point_size=0.03,
                                                             point_shape="diamond"))  # fmt: skip
                    segs = np.stack([anchors, p_pts], axis=1)  # (M, 2, 3): clean -> perturbed
                    self._nodes.append(scene.add_line_segments(f"/{v.name}/perturbed/links", segs,
                                                               np.array([160, 160, 160], dtype=np.uint8),
                                                               thickness=1.0, thickness_units="screen"))  # fmt: skip
        self.show_frame()

    def show_frame(self) -> None:
        """Move the marker to the slider's frame and show that frame (with its attention when stored)."""

        v, e = self.current, int(self.focus.value)
        frames = self._focus_frames()
        if not frames:
            return
        f = frames[min(int(self.frame.value), len(frames) - 1)]
        table = v.table
        row = int(torch.nonzero((table.episode == e) & (table.frame == f)).flatten()[0])
        proj = self.projection(v.name, self.rep.value)
        pos = project(proj, flatten_rep(self.rep.value, table.reps[self.rep.value][row : row + 1]))[0]
        with self._lock:
            if self._marker is not None:
                self._marker.remove()
            self._marker = self.server.scene.add_icosphere(
                "/marker", radius=0.04, color=(255, 60, 60), position=tuple(float(c) for c in pos)
            )
        image, note = self.frame_image(v.name, e, f)
        if image is not None:
            self.image.image = image
        shares = " / ".join(f"{x:.2f}" for x in proj.explained)
        seed = f", seed {proj.seed}" if proj.seed is not None else ""
        self.info.content = (
            f"**{v.name}** · {self.rep.value} · episode {e} · frame {f}\n\n{note}\n\n"
            f"PCA on this export ({proj.method}{seed}): variance shares {shares}"
        )

    def _dataset(self, v: Variant, d: int) -> Any:
        key = (v.name, d)
        if key not in self._datasets:
            if d >= len(v.datasets):
                raise UserInputError(f"the export names no dataset {d}; pass --dataset")
            self._datasets[key] = open_dataset(v.datasets[d])
        return self._datasets[key]

    def frame_image(self, variant: str, episode: int, frame: int) -> tuple[np.ndarray | None, str]:
        """The T-canvas image of one frame: m^Z and m^V overlays side by side when stored, else the plain views.

        Returns:
            (uint8 [H, W, 3] or None, a one-line note on what is shown).
        """
        v = self.variants[variant]
        layout = v.attention.layout
        if layout is None:
            return None, "the export's provenance has no camera layout: no frames to show"
        d, index = split_episode_id(episode)
        try:
            ds = self._dataset(v, d)
            decoded = ds.frames(index, [frame], ds.resolve_cameras(list(layout.camera_keys)))
        except UserInputError as exc:
            return None, f"the dataset cannot be read ({exc})"
        rgb = [decoded[k][0] for k in ds.resolve_cameras(list(layout.camera_keys))]
        att = v.attention.attention.get(episode, {}).get(frame)
        if att is None:
            return compose_canvas(rgb, layout.view_layout), "no attention stored for this frame: the plain frame"
        panels, shown = [], []
        for name, patch_map, cmap in (("m^Z", att.mz, CMAP_Z), ("m^V", att.mv, CMAP_V)):
            if patch_map is not None:
                views = render_maps(patch_map, rgb, layout, cmap, smooth=True)
                panels.append(compose_canvas([vm.overlay for vm in views], layout.view_layout))
                shown.append(name)
        if not panels:
            return compose_canvas(rgb, layout.view_layout), "no attention stored for this frame: the plain frame"
        return np.concatenate(panels, axis=1), f"{' and '.join(shown)} overlays (left to right)"

    # ------------------------------------------------------------------ lifetime
    def wait(self) -> None:
        """Block until interrupted."""
        self.server.sleep_forever()

    def stop(self) -> None:
        """Shut the server down."""
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()
