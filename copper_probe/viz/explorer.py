"""The 3D explorer (``copper-probe explore``): representation trajectories in a browser, served by viser.

Each export is one variant. A representation (z by default) is flattened as the
metrics flatten it (PROTOCOL.md section 1) and projected on the first three
principal axes of a PCA fitted on that export's clean rows (float64 SVD; each axis's
sign is fixed so that its largest-magnitude loading is positive, so two runs draw
the same picture). Each chosen episode is a curve coloured by time (viridis, start
dark); perturbed states are points coloured by kind, each joined to its clean state
by a grey segment, faded by default so that the trajectories stay readable. A legend
names the time colouring and each perturbation kind; the principal axes are drawn
through the clean mean and labelled PC1–PC3 with their variance shares. The camera
frames the drawn curves whenever the variant or representation changes (and on
"frame the data"); points have a size control, since their size is in scene units. A
frame slider, whose marks name the frames that hold attention maps, moves a marker
along the focused episode and shows the frame with its m^Z and m^V overlays (T canvas)
when the export holds attention for that frame and the dataset can be opened;
otherwise the plain frame, or a note. "enlarge frame" opens it large; "all" / "none"
tick or clear every episode.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import os
import threading
from collections.abc import Iterable, Sequence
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

FADE = 0.7  # share of white mixed into faded perturbed states (the page's background is white)
POINT_SIZE = 0.015  # point size as a share of the drawn cloud's radius, before the size control
CAMERA_DIRECTION = (1.0, -1.0, 0.7)  # where the camera sits, seen from the cloud's centre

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


def faded(colours: np.ndarray, share: float = FADE) -> np.ndarray:
    """``colours`` (uint8 [..., 3]) mixed with ``share`` of white."""
    out = colours.astype(np.float64) * (1.0 - share) + 255.0 * share
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def camera_framing(points: np.ndarray, fov: float, direction: Sequence[float] = CAMERA_DIRECTION,
                   margin: float = 1.05) -> tuple[np.ndarray, np.ndarray, float]:  # fmt: skip
    """Where a camera with vertical field of view ``fov`` (radians) sees all of ``points`` [n, 3].

    Returns:
        (look_at [3], position [3], radius): the centre of the points' bounding box, a
        position along ``direction`` at the distance at which the sphere about that centre
        through the farthest point fills the view (times ``margin``), and that sphere's
        radius (0.05 at least, so one point still gets a usable view).
    """
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
        raise UserInputError(f"camera framing needs points [n >= 1, 3], got shape {tuple(points.shape)}")
    pts = points.astype(np.float64)
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2.0
    radius = max(float(np.linalg.norm(pts - centre, axis=1).max()), 0.05)
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    distance = margin * radius / np.sin(fov / 2.0)
    return centre, centre + distance * d, radius


PAGE_ASPECT = 1.6  # width / height of a page the server has not seen yet
PANEL_SHARE = 0.3  # of the page's width that the control panel covers, on the right


def _clear_of_panel(look_at: np.ndarray, position: np.ndarray, fov: float, aspect: float,
                    up: Sequence[float] = (0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Slide the camera sideways so that what it framed sits in the middle of the page left of the panel."""
    forward = look_at - position
    distance = float(np.linalg.norm(forward))
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    norm = float(np.linalg.norm(right))
    if distance == 0 or norm == 0:
        return look_at, position
    half_width = distance * np.tan(fov / 2.0) * aspect  # half the page's width at the framed centre
    step = (right / norm) * half_width * PANEL_SHARE  # the page's centre moves right by half the panel
    return look_at + step, position + step


def _hex(rgb: Sequence[int]) -> str:
    return "#" + "".join(f"{int(c):02x}" for c in rgb)


def legend_html(kinds: Sequence[str], fade: bool) -> str:
    """The legend: the time colouring of the curves and the colour of each perturbation kind."""

    stops = ", ".join(_hex(colormap_table("viridis")[i]) for i in (0, 64, 128, 192, 255))
    parts = [
        '<div style="font-size: 0.8em; line-height: 1.6">',
        '<div><b>clean states</b>: a curve per episode, coloured by time</div>',
        '<div>first frame <span style="display: inline-block; width: 110px; height: 9px; vertical-align: middle; '
        f'background: linear-gradient(to right, {stops})"></span> last frame</div>',
    ]
    if kinds:
        parts.append("<div><b>perturbed states</b> (&#9670;, joined to their clean state)"
                     + (", faded" if fade else "") + ":</div><div>")  # fmt: skip
        for k, name in enumerate(kinds):
            colour = _KIND_COLOURS[k % len(_KIND_COLOURS)]
            parts.append(f'<span style="white-space: nowrap; margin-right: 10px"><span style="color: {_hex(colour)}">'
                         f"&#9670;</span> {name}</span> ")  # fmt: skip
        parts.append("</div>")
    parts.append('<div><span style="color: #ff3c3c">&#9679;</span> the slider\'s frame</div></div>')
    return "".join(parts)


MAX_LABELLED_MARKS = 12  # above this many frames with maps, the slider's marks go unlabelled (they would overlap)


def attention_marks(frames: Sequence[int], with_maps: set[int]) -> tuple[Any, ...] | None:
    """Slider marks at the frames that hold attention maps: (index into the episode's frames, frame label),
    or bare indices when there are more than MAX_LABELLED_MARKS; None when no frame has maps."""
    marks = [(i, str(f)) for i, f in enumerate(frames) if f in with_maps]
    if len(marks) > MAX_LABELLED_MARKS:
        return tuple(i for i, _ in marks)
    return tuple(marks) or None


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
        self._nodes: list[Any] = []  # the drawn curves and points
        self._axis_nodes: list[Any] = []  # the principal axes and their labels
        self._marker: Any = None
        # viser prints its address table to stdout; library code logs instead.
        banner = io.StringIO()
        with contextlib.redirect_stdout(banner):
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        logger.debug("viser: %s", banner.getvalue().strip())
        self.server.scene.set_up_direction("+z")
        self.server.gui.configure_theme(control_width="large", show_share_button=False)
        # Projected points lie in [-1, 1]^3; the camera is framed on the drawn curves below.
        self.server.initial_camera.position = (2.2, -2.2, 1.6)
        self.server.initial_camera.look_at = (0.0, 0.0, 0.0)
        self._radius = 1.0  # of the drawn clean cloud: sets point and marker sizes
        self._batch = False  # set while many episode boxes change at once: one redraw at the end
        gui = self.server.gui
        first = variants[0]
        self.variant = gui.add_dropdown("variant", tuple(self.variants), initial_value=first.name, order=1)
        self.rep = gui.add_dropdown("representation", self._reps(first), initial_value=self._reps(first)[0], order=2)
        self.show_perturbed = gui.add_checkbox("perturbed states", initial_value=True, order=3)
        self.fade_perturbed = gui.add_checkbox("fade perturbed", initial_value=True, order=4,
                                               hint="draw perturbed states pale, behind the trajectories")  # fmt: skip
        self.point_size = gui.add_slider("point size", min=0.25, max=4.0, step=0.25, initial_value=1.0, order=5,
                                         hint="times the default; points are sized in scene units")  # fmt: skip
        self.reframe = gui.add_button("frame the data", hint="point the camera at the drawn curves", order=6)
        self.legend = gui.add_html("", order=7)
        self.focus = gui.add_dropdown("episode", self._episode_names(first), order=8)
        self.frame = self._make_slider([0, 1])
        self.info = gui.add_markdown("", order=self._SLIDER_ORDER + 0.1)
        self.image = gui.add_image(np.zeros((8, 8, 3), dtype=np.uint8), label="frame and attention",
                                   order=self._SLIDER_ORDER + 0.2)  # fmt: skip
        self.enlarge = gui.add_button("enlarge frame", order=self._SLIDER_ORDER + 0.3)
        self._episode_boxes: dict[int, Any] = {}
        self._episode_folder: Any = None
        self.toggle_all: Any = None
        self._build_episode_boxes(first)
        self.variant.on_update(lambda _: self._on_variant())
        self.rep.on_update(lambda _: self.redraw(frame_camera=True))
        self.show_perturbed.on_update(lambda _: self.redraw())
        self.fade_perturbed.on_update(lambda _: self.redraw())
        self.point_size.on_update(lambda _: self.redraw())
        self.reframe.on_click(lambda _: self.frame_camera())
        self.focus.on_update(lambda _: self._on_focus())
        self.enlarge.on_click(lambda event: self.open_enlarged(event.client))
        self._on_focus(frame_camera=True)
        logger.info("explorer on http://%s:%d", host, self.port)

    _SLIDER_ORDER = 10.0  # the frame slider, then what it shows, then the episode list (orders are explicit)

    def _make_slider(self, frames: Sequence[int], with_maps: Iterable[int] = ()) -> Any:
        """The frame slider for ``frames``, its marks at ``with_maps``, the frames with attention maps (made anew
        per episode: viser's slider marks are fixed when it is made)."""
        old = getattr(self, "frame", None)
        value = 0 if old is None else int(old.value)
        if old is not None:
            old.remove()
        with_maps = set(with_maps)
        top = max(1, len(frames) - 1)
        slider = self.server.gui.add_slider(
            "frame", min=0, max=top, step=1, initial_value=min(value, top) if value <= len(frames) - 1 else 0,
            marks=attention_marks(frames, with_maps), order=self._SLIDER_ORDER,
            hint="marks: frames whose attention maps are stored",
        )  # fmt: skip
        slider.on_update(lambda _: self.show_frame())
        return slider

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
        self._episode_folder = self.server.gui.add_folder("shown episodes", order=self._SLIDER_ORDER + 1.0)
        with self._episode_folder:
            self.toggle_all = self.server.gui.add_button_group("show", ("all", "none"))
            self.toggle_all.on_click(lambda event: self.show_all(event.target.value == "all"))
            for e in v.table.episodes():
                box = self.server.gui.add_checkbox(f"episode {e}", initial_value=True)
                box.on_update(lambda _: None if self._batch else self.redraw())
                self._episode_boxes[e] = box

    def show_all(self, shown: bool) -> None:
        """Tick (``shown``) or clear every episode's box, then redraw once."""
        self._batch = True
        try:
            for box in self._episode_boxes.values():
                box.value = shown
        finally:
            self._batch = False
        self.redraw()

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
        self._on_focus(frame_camera=True)

    def _on_focus(self, frame_camera: bool = False) -> None:
        self.frame = self._make_slider(self._focus_frames(),
                                       self.current.attention.attention.get(int(self.focus.value), {}))
        self.redraw(frame_camera=frame_camera)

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
    def frame_camera(self, points: np.ndarray | None = None) -> None:
        """Point the initial and every connected client's camera at ``points`` (default: the drawn clean states)."""

        if points is None:
            points = self._drawn_points()
        if points.shape[0] == 0:
            return
        fov = float(self.server.initial_camera.fov)
        look_at, position, self._radius = camera_framing(points, fov)
        cam = self.server.initial_camera
        shifted = _clear_of_panel(look_at, position, fov, PAGE_ASPECT)
        cam.look_at, cam.position = (tuple(x.tolist()) for x in shifted)
        for client in self.server.get_clients().values():
            try:
                aspect = float(client.camera.aspect)
            except (AssertionError, ZeroDivisionError):  # the page has not reported its canvas yet
                aspect = PAGE_ASPECT
            at, pos = _clear_of_panel(look_at, position, fov, aspect)
            with client.atomic():
                # viser moves look_at with the position: the position first, then the point to look at.
                client.camera.position = tuple(pos.tolist())
                client.camera.look_at = tuple(at.tolist())

    def _drawn_points(self) -> np.ndarray:
        v, rep = self.current, self.rep.value
        table = v.table
        clean = project(self.projection(v.name, rep), flatten_rep(rep, table.reps[rep]))
        keep = torch.isin(table.episode, torch.tensor(self.shown_episodes(), dtype=torch.int64)).numpy()
        return clean[keep] if keep.any() else clean

    def redraw(self, frame_camera: bool = False) -> None:
        """Draw the shown episodes' curves and perturbed states of the chosen variant and representation."""

        if frame_camera:
            self.frame_camera()
        with self._lock:
            for node in self._nodes + self._axis_nodes:
                node.remove()
            self._nodes = []
            v, rep = self.current, self.rep.value
            table = v.table
            proj = self.projection(v.name, rep)
            clean = project(proj, flatten_rep(rep, table.reps[rep]))
            scene = self.server.scene
            size = POINT_SIZE * self._radius * float(self.point_size.value)
            shown = torch.isin(table.episode, torch.tensor(self.shown_episodes(), dtype=torch.int64)).numpy()
            self._axis_nodes = self._axes(proj, clean[shown])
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
                                                         time_colours(len(pts)), point_size=size,
                                                         point_shape="circle"))  # fmt: skip
            pert = table.perturbed
            kinds_shown: tuple[str, ...] = ()
            fade = bool(self.fade_perturbed.value)
            if self.show_perturbed.value and pert is not None and rep in pert.reps and pert.count:
                keep = torch.isin(table.episode[pert.row], torch.tensor(self.shown_episodes(), dtype=torch.int64))
                if bool(keep.any()):
                    kinds_shown = tuple(pert.names)
                    p_pts = project(proj, flatten_rep(rep, pert.reps[rep][keep]))
                    anchors = clean[pert.row[keep].numpy()]
                    kinds = pert.kind[keep].numpy() % len(_KIND_COLOURS)
                    colours = _KIND_COLOURS[kinds]
                    link = np.array([160, 160, 160], dtype=np.uint8)
                    if fade:
                        colours, link = faded(colours), faded(link)
                    self._nodes.append(scene.add_point_cloud(f"/{v.name}/perturbed/points", p_pts, colours,
                                                             point_size=size * (0.8 if fade else 1.2),
                                                             point_shape="diamond"))  # fmt: skip
                    segs = np.stack([anchors, p_pts], axis=1)  # (M, 2, 3): clean -> perturbed
                    self._nodes.append(scene.add_line_segments(f"/{v.name}/perturbed/links", segs, link,
                                                               thickness=1.0, thickness_units="screen"))  # fmt: skip
            self.legend.content = legend_html(kinds_shown, fade)
        self.show_frame()

    def _axes(self, proj: Projection, points: np.ndarray) -> list[Any]:
        """The three principal axes through the clean mean (the origin), as long as the drawn ``points`` reach
        along each, labelled with their variance shares at the positive end."""
        scene = self.server.scene
        lo = np.minimum(points.min(axis=0), 0.0) if len(points) else -np.ones(3)
        hi = np.maximum(points.max(axis=0), 0.0) if len(points) else np.ones(3)
        eye = np.eye(3)
        segs = np.stack([eye * lo[:, None], eye * hi[:, None]], axis=1).astype(np.float32)  # (3, 2, 3)
        nodes = [scene.add_line_segments("/axes/lines", segs, np.array([150, 150, 150], dtype=np.uint8),
                                         thickness=1.0, thickness_units="screen")]  # fmt: skip
        for i in range(3):
            end = eye[i] * (hi[i] + 0.05 * self._radius)
            nodes.append(scene.add_label(f"/axes/pc{i + 1}", f"PC{i + 1} ({100 * proj.explained[i]:.0f}%)",
                                         position=tuple(float(c) for c in end), anchor="center-left"))  # fmt: skip
        return nodes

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
                "/marker", radius=2.5 * POINT_SIZE * self._radius * float(self.point_size.value),
                color=(255, 60, 60), position=tuple(float(c) for c in pos),
            )  # fmt: skip
        image, note = self.frame_image(v.name, e, f)
        if image is not None:
            self.image.image = image
        shares = " / ".join(f"{x:.2f}" for x in proj.explained)
        seed = f", seed {proj.seed}" if proj.seed is not None else ""
        with_maps = sorted(v.attention.attention.get(e, {}))
        maps = (f"attention maps at frames {', '.join(map(str, with_maps))} (the slider's marks)" if with_maps
                else "no attention maps stored for this episode")  # fmt: skip
        self.info.content = (
            f"**{v.name}** · {self.rep.value} · episode {e} · frame {f}\n\n{note}\n\n{maps}\n\n"
            f"PCA on this export ({proj.method}{seed}): variance shares {shares}"
        )

    def enlarged_image(self, scale: int = 3) -> tuple[np.ndarray | None, str]:
        """The slider's frame for the enlarged view: its canvases stacked (m^Z above m^V), each ``scale`` times
        larger (nearest neighbour), so that they fill a narrow dialog at full height."""
        e, f = int(self.focus.value), self._frame_number()
        panels, note = self.frame_panels(self.current.name, e, f)
        if not panels:
            return None, note
        width = max(p.shape[1] for p in panels)
        gap = np.full((4, width, 3), 255, dtype=np.uint8)
        rows: list[np.ndarray] = []
        for panel in panels:
            pad = np.full((panel.shape[0], width - panel.shape[1], 3), 255, dtype=np.uint8)
            rows += [np.concatenate([panel, pad], axis=1), gap]
        stacked = np.concatenate(rows[:-1], axis=0)
        return np.repeat(np.repeat(stacked, scale, axis=0), scale, axis=1), note.replace("left to right", "top to bottom")

    def open_enlarged(self, client: Any, scale: int = 3) -> Any:
        """Open the slider's frame large (:meth:`enlarged_image`) in a dialog on ``client``; returns the dialog."""
        image, note = self.enlarged_image(scale)
        modal = client.gui.add_modal(f"{self.current.name} · episode {self.focus.value} · frame {self._frame_number()}")
        with modal:
            if image is None:
                client.gui.add_markdown(note)
            else:
                client.gui.add_image(image, label=note)
            client.gui.add_button("close").on_click(lambda _: modal.close())
        return modal

    def _frame_number(self) -> int:
        frames = self._focus_frames()
        return frames[min(int(self.frame.value), len(frames) - 1)] if frames else 0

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
        panels, note = self.frame_panels(variant, episode, frame)
        return (None if not panels else np.concatenate(panels, axis=1)), note

    def frame_panels(self, variant: str, episode: int, frame: int) -> tuple[list[np.ndarray], str]:
        """The T canvases of one frame: [m^Z overlay, m^V overlay] (those stored), or [the plain views], or [].

        Returns:
            (the canvases, uint8 [H, W, 3] each, and a one-line note on what is shown).
        """
        v = self.variants[variant]
        layout = v.attention.layout
        if layout is None:
            return [], "the export's provenance has no camera layout: no frames to show"
        d, index = split_episode_id(episode)
        try:
            ds = self._dataset(v, d)
            decoded = ds.frames(index, [frame], ds.resolve_cameras(list(layout.camera_keys)))
        except UserInputError as exc:
            return [], f"the dataset cannot be read ({exc})"
        rgb = [decoded[k][0] for k in ds.resolve_cameras(list(layout.camera_keys))]
        att = v.attention.attention.get(episode, {}).get(frame)
        if att is None:
            return [compose_canvas(rgb, layout.view_layout)], "no attention stored for this frame: the plain frame"
        panels, shown = [], []
        for name, patch_map, cmap in (("m^Z", att.mz, CMAP_Z), ("m^V", att.mv, CMAP_V)):
            if patch_map is not None:
                views = render_maps(patch_map, rgb, layout, cmap, smooth=True)
                panels.append(compose_canvas([vm.overlay for vm in views], layout.view_layout))
                shown.append(name)
        if not panels:
            return [compose_canvas(rgb, layout.view_layout)], "no attention stored for this frame: the plain frame"
        return panels, f"{' and '.join(shown)} overlays (left to right)"

    # ------------------------------------------------------------------ lifetime
    def wait(self) -> None:
        """Block until interrupted."""
        self.server.sleep_forever()

    def stop(self) -> None:
        """Shut the server down."""
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()
