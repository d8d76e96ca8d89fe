"""Attention maps of PROTOCOL.md section 7, as pure functions.

m^Z is the mean, over heads and compact queries, of the final read block's attention
probabilities; m^V is the mean, over the current-frame tokens v_t, of a cosine
softmax (temperature τ = 0.10) against the sampler's projected source patches k_p,
taken over the patches of all views at once. Both are patch-sequence maps [N] that
:func:`split_views` cuts into one h_m × w_m grid per camera (model order). Each grid
is resized to its image (bicubic), optionally smoothed (Gaussian, σ = 6 px),
min–max normalised per view (a constant map becomes 0), coloured (MAGMA for m^Z,
VIRIDIS for m^V) and blended as 0.45 · heat + 0.55 · min–max-normalised RGB.

A three-view T layout is drawn with the two wrist views side by side above the
front view (the paper's figures; the model's own canvas has the front view on top).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from copper_probe.errors import UserInputError

if TYPE_CHECKING:
    from copper_probe.models.config import PolicyConfig

TAU = 0.10  # temperature of the m^V cosine softmax (supplement "Attention-Map Generation")
SIGMA_PX = 6.0  # Gaussian smoothing of the resized maps, in image pixels
HEAT_WEIGHT = 0.45  # share of the coloured map in the overlay
RGB_WEIGHT = 0.55  # share of the min–max-normalised frame in the overlay
DEFAULT_STEPS = 6  # evenly spaced steps drawn per episode unless all are asked for
CMAP_Z = "magma"  # colormap of m^Z
CMAP_V = "viridis"  # colormap of m^V
# A map whose range is below this fraction of its magnitude is constant up to rounding
# (bicubic weights sum to 1 only up to float error), so min–max must not blow it up.
_CONSTANT_RTOL = 1e-9


@dataclasses.dataclass(frozen=True)
class ViewLayout:
    """How the patch sequence and the sampler's points map onto the cameras."""

    camera_keys: tuple[str, ...]  # dataset camera key of each view, model order
    grids: tuple[tuple[int, int], ...]  # patch grid (h_m, w_m) of each view
    view_origins: tuple[tuple[int, int], ...]  # top-left patch (row, col) of each view on the sampler canvas
    canvas: tuple[int, int]  # sampler canvas (rows, cols) in patches
    global_canvas: bool  # sampler points lie on one canvas [T, 2] (True) or per view [V, T, 2] (False)
    view_layout: str  # "horizontal" or "tshape": how the model places the views

    def __post_init__(self) -> None:
        n = len(self.camera_keys)
        if n == 0:
            raise ValueError("ViewLayout.camera_keys: expected at least one camera, got none")
        for name in ("grids", "view_origins"):
            value = getattr(self, name)
            if len(value) != n:
                raise ValueError(f"ViewLayout.{name}: expected {n} entries (one per camera), got {len(value)}")
        for h, w in self.grids:
            if h < 1 or w < 1:
                raise ValueError(f"ViewLayout.grids: expected positive patch grids, got {h}x{w}")
        if self.view_layout not in ("horizontal", "tshape"):
            raise ValueError(f"ViewLayout.view_layout: expected 'horizontal' or 'tshape', got {self.view_layout!r}")
        rows, cols = self.canvas
        for (h, w), (r0, c0) in zip(self.grids, self.view_origins, strict=True):
            if r0 < 0 or c0 < 0 or r0 + h > rows or c0 + w > cols:
                raise ValueError(
                    f"ViewLayout: a {h}x{w} view at {(r0, c0)} does not fit the {rows}x{cols} canvas; fix view_origins"
                )

    @property
    def num_views(self) -> int:
        return len(self.camera_keys)

    @property
    def num_patches(self) -> int:
        """N: patches of all views."""
        return sum(h * w for h, w in self.grids)

    @property
    def offsets(self) -> tuple[int, ...]:
        """Index of each view's first patch in the sequence."""
        out, cursor = [], 0
        for h, w in self.grids:
            out.append(cursor)
            cursor += h * w
        return tuple(out)

    @property
    def view_names(self) -> tuple[str, ...]:
        """Short camera names (the last dotted part of each key), for entity paths and titles."""
        return tuple(k.rsplit(".", 1)[-1] for k in self.camera_keys)

    @classmethod
    def from_config(cls, cfg: PolicyConfig) -> ViewLayout:
        """The layout of a policy config (``copper_probe.models.config.PolicyConfig``)."""
        return cls(
            camera_keys=tuple(v.key for v in cfg.views),
            grids=tuple(cfg.grids),
            view_origins=tuple(cfg.view_origins),
            canvas=tuple(cfg.canvas),
            global_canvas=bool(cfg.sampler_global_canvas),
            view_layout="tshape" if cfg.view_layout != "horizontal" else "horizontal",
        )

    def to_dict(self) -> dict[str, object]:
        """JSON-ready, for messages and summaries."""
        return {
            "camera_keys": list(self.camera_keys),
            "grids": [list(g) for g in self.grids],
            "view_origins": [list(o) for o in self.view_origins],
            "canvas": list(self.canvas),
            "global_canvas": self.global_canvas,
            "view_layout": self.view_layout,
        }


# ---------------------------------------------------------------------- the two maps
def map_z(attn: torch.Tensor) -> torch.Tensor:
    """m^Z_p = (1 / HK) Σ_h Σ_q A_hqp.

    Args:
        attn: final read-block probabilities [..., H, K, N].

    Returns:
        float64 [..., N].
    """
    if attn.ndim < 3:
        raise UserInputError(f"read attention must have shape [..., H, K, N], got {tuple(attn.shape)}")
    return attn.to(torch.float64).mean(dim=(-3, -2))


def map_v(tokens: torch.Tensor, keys: torch.Tensor, tau: float = TAU) -> torch.Tensor:
    """m^V_p = (1 / L) Σ_ℓ softmax_p(norm(q_ℓ)ᵀ norm(k_p) / τ), softmax over all views' patches.

    Args:
        tokens: current-frame tokens v_t [..., L, d].
        keys: projected source patches k_p [..., N, d].
        tau: softmax temperature (> 0).

    Returns:
        float64 [..., N], summing to 1 over N.
    """
    if tokens.ndim < 2 or keys.ndim < 2 or tokens.shape[-1] != keys.shape[-1]:
        raise UserInputError(
            f"m^V needs tokens [..., L, d] and keys [..., N, d] of one width; got {tuple(tokens.shape)} "
            f"and {tuple(keys.shape)}"
        )
    if not tau > 0:
        raise UserInputError(f"m^V temperature must be > 0, got {tau}")
    q = F.normalize(tokens.to(torch.float64), dim=-1)
    k = F.normalize(keys.to(torch.float64), dim=-1)
    logits = q @ k.transpose(-1, -2) / tau  # (..., L, N)
    return logits.softmax(dim=-1).mean(dim=-2)


def split_views(patch_map: torch.Tensor, layout: ViewLayout) -> list[torch.Tensor]:
    """Cut a patch-sequence map [N] into one [h_m, w_m] grid per view (model order)."""
    if patch_map.ndim != 1 or patch_map.shape[0] != layout.num_patches:
        raise UserInputError(
            f"an attention map must have one value per patch ({layout.num_patches} for grids "
            f"{list(layout.grids)}), got shape {tuple(patch_map.shape)}; the export and its layout disagree"
        )
    return [
        patch_map[off : off + h * w].reshape(h, w)  # (h_m, w_m), row-major patches
        for (h, w), off in zip(layout.grids, layout.offsets, strict=True)
    ]


# ---------------------------------------------------------------------- image steps
def resize_bicubic(grid: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bicubic resize (align_corners off) of a map [h, w] to ``size`` = (H, W); float64 [H, W]."""
    x = grid.to(torch.float64)[None, None]  # (1, 1, h, w)
    return F.interpolate(x, size=size, mode="bicubic", align_corners=False)[0, 0]


@lru_cache(maxsize=8)
def _gaussian_kernel(sigma: float) -> torch.Tensor:
    # Cut at 4 σ (as scipy.ndimage does): at 3 σ the kernel's variance falls 2 % short of σ².
    radius = max(1, math.ceil(4.0 * sigma))
    x = torch.arange(-radius, radius + 1, dtype=torch.float64)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


@lru_cache(maxsize=16)
def _blur_matrix(n: int, sigma: float) -> torch.Tensor:
    """[n, n] matrix of a 1-D Gaussian blur with replicated edges (row i: the weights of output i)."""
    k = _gaussian_kernel(sigma)
    r = (k.numel() - 1) // 2
    # Taps past an edge read the edge pixel: clamp their indices and add their weights there.
    idx = (torch.arange(n)[:, None] + torch.arange(-r, r + 1)[None, :]).clamp(0, n - 1)  # (n, 2r + 1)
    return torch.zeros(n, n, dtype=torch.float64).scatter_add_(1, idx, k.expand(n, -1).contiguous())


def gaussian_smooth(image: torch.Tensor, sigma: float = SIGMA_PX) -> torch.Tensor:
    """Separable Gaussian blur of a map [H, W] (σ in pixels, edges replicated); float64 [H, W]."""
    if not sigma > 0:
        raise UserInputError(f"smoothing sigma must be > 0 pixels, got {sigma}")
    if image.ndim != 2:
        raise UserInputError(f"smoothing expects one map [H, W], got shape {tuple(image.shape)}")
    h, w = image.shape
    # As matrices the two 1-D passes are two small products, much faster than a float64 conv2d.
    return _blur_matrix(int(h), float(sigma)) @ image.to(torch.float64) @ _blur_matrix(int(w), float(sigma)).T


def minmax(x: torch.Tensor) -> torch.Tensor:
    """(x − min) / (max − min) over all of ``x``; a constant map (up to rounding) becomes 0."""
    x = x.to(torch.float64)
    lo, hi = x.min(), x.max()
    span = hi - lo
    scale = torch.maximum(hi.abs(), lo.abs())
    if not bool(torch.isfinite(span)):
        raise UserInputError("an attention map holds NaN or inf values; the export is damaged, extract it again")
    if span <= _CONSTANT_RTOL * scale or span == 0:
        return torch.zeros_like(x)
    return (x - lo) / span


@lru_cache(maxsize=4)
def colormap_table(name: str) -> np.ndarray:
    """The matplotlib colormap ``name`` sampled at 256 levels: uint8 [256, 3]."""
    from matplotlib import colormaps

    try:
        cmap = colormaps[name]
    except KeyError:
        raise UserInputError(f"unknown colormap {name!r}; use a matplotlib name such as magma or viridis") from None
    rgba = cmap(np.linspace(0.0, 1.0, 256))
    table = np.round(rgba[:, :3] * 255.0).astype(np.uint8)
    table.setflags(write=False)
    return table


def colorize(map01: torch.Tensor, cmap: str) -> np.ndarray:
    """A map in [0, 1] [H, W] through a colormap: uint8 [H, W, 3]."""
    idx = np.clip(np.round(map01.detach().cpu().numpy() * 255.0), 0, 255).astype(np.intp)
    return colormap_table(cmap)[idx]


def blend(heat: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """0.45 · heat + 0.55 · min–max-normalised RGB, both uint8 [H, W, 3]; uint8 [H, W, 3]."""
    if heat.shape != rgb.shape or heat.ndim != 3 or heat.shape[2] != 3:
        raise UserInputError(f"overlay needs heat and frame of one shape [H, W, 3], got {heat.shape} and {rgb.shape}")
    frame = minmax(torch.from_numpy(np.ascontiguousarray(rgb))).numpy()
    out = HEAT_WEIGHT * heat.astype(np.float64) + RGB_WEIGHT * 255.0 * frame
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


@dataclasses.dataclass(frozen=True)
class ViewMap:
    """One view's rendered map."""

    patches: np.ndarray  # float32 [h_m, w_m]: the raw map of this view's patches
    map01: np.ndarray  # float32 [H, W]: resized, smoothed, min–max normalised
    overlay: np.ndarray  # uint8 [H, W, 3]: colour blended over the frame


def render_view(grid: torch.Tensor, rgb: np.ndarray, cmap: str, smooth: bool = True,
                sigma: float = SIGMA_PX) -> ViewMap:  # fmt: skip
    """Render one view: resize ``grid`` [h_m, w_m] to ``rgb`` [H, W, 3], smooth, normalise, colour, blend."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise UserInputError(f"a frame must be uint8 [H, W, 3], got {rgb.dtype} {rgb.shape}")
    big = resize_bicubic(grid, (int(rgb.shape[0]), int(rgb.shape[1])))
    if smooth:
        big = gaussian_smooth(big, sigma)
    m01 = minmax(big)
    overlay = blend(colorize(m01, cmap), rgb)
    return ViewMap(grid.to(torch.float32).numpy(), m01.to(torch.float32).numpy(), overlay)


def render_maps(patch_map: torch.Tensor, frames: Sequence[np.ndarray], layout: ViewLayout, cmap: str,
                smooth: bool = True) -> list[ViewMap]:  # fmt: skip
    """A patch-sequence map [N] rendered on each view's frame (uint8 [H_m, W_m, 3], model order)."""
    if len(frames) != layout.num_views:
        raise UserInputError(f"expected {layout.num_views} frames (one per camera), got {len(frames)}")
    return [render_view(g, f, cmap, smooth) for g, f in zip(split_views(patch_map, layout), frames, strict=True)]


# ---------------------------------------------------------------------- canvas and steps
def display_placements(
    sizes: Sequence[tuple[int, int]], view_layout: str
) -> tuple[tuple[int, int], list[tuple[int, int]]]:
    """Where each view's image goes on the figure canvas.

    Args:
        sizes: (H, W) of each view's image, model order.
        view_layout: "tshape" draws three views as a T (views 1 and 2 side by side
            above view 0, centred); anything else is one row in model order.

    Returns:
        ((canvas H, canvas W), [(top, left) per view, model order]).
    """
    if view_layout == "tshape" and len(sizes) == 3:
        (h0, w0), (h1, w1), (h2, w2) = sizes
        top_w = w1 + w2
        width = max(w0, top_w)
        top_h = max(h1, h2)
        left = (width - top_w) // 2
        return (top_h + h0, width), [(top_h, (width - w0) // 2), (0, left), (0, left + w1)]
    places, cursor = [], 0
    for _, w in sizes:
        places.append((0, cursor))
        cursor += w
    return (max(h for h, _ in sizes), cursor), places


def compose_canvas(images: Sequence[np.ndarray], view_layout: str) -> np.ndarray:
    """Place the views' uint8 [H_m, W_m, 3] images on one black canvas (see :func:`display_placements`)."""
    (ch, cw), places = display_placements([(int(i.shape[0]), int(i.shape[1])) for i in images], view_layout)
    canvas = np.zeros((ch, cw, 3), dtype=np.uint8)
    for img, (top, left) in zip(images, places, strict=True):
        canvas[top : top + img.shape[0], left : left + img.shape[1]] = img
    return canvas


def select_steps(frames: Sequence[int], steps: int | None = DEFAULT_STEPS) -> list[int]:
    """``steps`` evenly spaced entries of the sorted ``frames`` (first and last included); all when None."""
    ordered = sorted(int(f) for f in frames)
    if steps is None or len(ordered) <= steps:
        return ordered
    if steps < 1:
        raise UserInputError(f"expected at least 1 step per episode, got {steps}")
    idx = np.round(np.linspace(0, len(ordered) - 1, steps)).astype(int)
    return [ordered[i] for i in idx]


def sampler_points(coords: torch.Tensor, layout: ViewLayout,
                   image_sizes: Sequence[tuple[int, int]]) -> list[np.ndarray]:  # fmt: skip
    """The sampler's points in each view's image pixels.

    Args:
        coords: [T, 2] on the canvas (global layout) or [V, T, 2] per view, x = column,
            y = row in [-1, 1] with ±1 the map's outer edges (align_corners off).
        layout: the view layout.
        image_sizes: (H, W) of each view's image.

    Returns:
        per view, float32 [n_m, 2] pixel positions (x, y); a canvas point goes to the
        view whose patches contain it (points on no view are dropped).
    """
    c = coords.to(torch.float64)
    if layout.global_canvas:
        if c.ndim != 2 or c.shape[1] != 2:
            raise UserInputError(f"canvas sampler coordinates must be [T, 2], got {tuple(c.shape)}")
        rows, cols = layout.canvas
        px = (c[:, 0] + 1.0) / 2.0 * cols  # canvas columns, in patches
        py = (c[:, 1] + 1.0) / 2.0 * rows
        out = []
        for (h, w), (r0, c0), (ih, iw) in zip(layout.grids, layout.view_origins, image_sizes, strict=True):
            inside = (px >= c0) & (px < c0 + w) & (py >= r0) & (py < r0 + h)
            xy = torch.stack([(px[inside] - c0) / w * iw, (py[inside] - r0) / h * ih], dim=1)
            out.append(xy.to(torch.float32).numpy())
        return out
    if c.ndim != 3 or c.shape[0] != layout.num_views or c.shape[2] != 2:
        raise UserInputError(f"per-view sampler coordinates must be [{layout.num_views}, T, 2], got {tuple(c.shape)}")
    return [
        torch.stack([(c[v, :, 0] + 1.0) / 2.0 * iw, (c[v, :, 1] + 1.0) / 2.0 * ih], dim=1).to(torch.float32).numpy()
        for v, (ih, iw) in enumerate(image_sizes)
    ]
