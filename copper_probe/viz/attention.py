"""Drawing the attention maps of PROTOCOL.md section 7.

The maps themselves (m^Z, m^V, the per-view split, bicubic resize, Gaussian smoothing,
min–max normalisation) are pure tensor functions in :mod:`copper_probe.metrics.maps`.
Here each normalised view map is coloured (MAGMA for m^Z, VIRIDIS for m^V) and
blended as 0.45 · heat + 0.55 · min–max-normalised RGB.

A three-view T layout is drawn with the two wrist views side by side above the
front view (the paper's figures; the model's own canvas has the front view on top).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from functools import lru_cache

import numpy as np
import torch

from copper_probe.errors import UserInputError
from copper_probe.io.layout import ViewLayout
from copper_probe.metrics.maps import (
    SIGMA_PX,
    gaussian_smooth,
    minmax,
    resize_bicubic,
    split_views,
)

HEAT_WEIGHT = 0.45  # share of the coloured map in the overlay
RGB_WEIGHT = 0.55  # share of the min–max-normalised frame in the overlay
DEFAULT_STEPS = 6  # evenly spaced steps drawn per episode unless all are asked for
CMAP_Z = "magma"  # colormap of m^Z
CMAP_V = "viridis"  # colormap of m^V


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
