"""Attention focus: how much of an attention map falls on labelled image regions.

Inputs are one view's attention map at image resolution, as the figures of
PROTOCOL.md section 7 compute it (the view's patch grid cut out by
:func:`copper_probe.metrics.maps.split_views`, resized bicubically by
:func:`copper_probe.metrics.maps.resize_bicubic`, optionally smoothed), and that
view's segmentation mask (integer class ids, [H, W]). A *region* is a named set
of class ids: one per class, plus the task-relevant union (manipulated object,
target and gripper, :data:`RELEVANT_CLASSES`).

Definitions, for a view with P pixels, a map a ≥ 0 and a region M of m pixels:

- **mass** on M = Σ_{x ∈ M} a(x) / Σ_x a(x): the map is renormalised per view, so
  the mass says where the view's own share of the attention goes (the view's share
  of all views' attention is :func:`view_shares`). Bicubic interpolation overshoots
  below zero beside sharp peaks; those values are clamped to 0 before the sums
  (:func:`view_image_maps`), so a is a non-negative density.
- **top-q% region** T: the k = max(1, ⌈q·P/100⌉) pixels of largest a, ties broken
  by raster order (the lower row-major index first), so equal inputs give one region.
- **IoU** = |T ∩ M| / |T ∪ M|.
- **random-map baseline**: a uniform map puts mass m / P (the area share) on M;
  a uniformly random k-pixel region has an intersection X ~ Hypergeometric(P, m, k)
  with M, so its expected IoU is the finite sum

      E[IoU] = Σ_x C(m, x) C(P − m, k − x) / C(P, k) · x / (k + m − x),

  x from max(0, k + m − P) to min(k, m) (:func:`random_iou`); it is 0 for m = 0,
  k / P for m = P and close to (km/P) / (k + m − km/P) for large P.

A region that is empty in a frame has no focus there: such (frame, view, region)
triples are left out (``present`` is False) rather than counted as 0. Episode
values are means over the episode's frames where the region is present; across
episodes :func:`copper_probe.metrics.stats.mean_ci` gives mean, sd, n and the Student-t 95% half-width of
:mod:`copper_probe.metrics.stats`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from functools import lru_cache

import torch

from copper_probe.errors import UserInputError
from copper_probe.io.layout import ViewLayout
from copper_probe.metrics.maps import (
    SIGMA_PX,
    gaussian_smooth,
    resize_bicubic,
    split_views,
)

DEFAULT_Q = 10.0  # percent of a view's pixels in the top attention region
TASK_RELEVANT = "task_relevant"  # name of the union region
# Classes of the task-relevant union (the names copper_probe.data.sim.env.MASK_CLASSES uses).
RELEVANT_CLASSES: tuple[str, ...] = ("manipulated_object", "target", "gripper")


# ---------------------------------------------------------------------- regions
def mask_regions(classes: Sequence[str], relevant: Sequence[str] | None = None) -> dict[str, tuple[int, ...]]:
    """Region name -> class ids: each class by its name, then the task-relevant union.

    Args:
        classes: class names, index = class id (e.g. ``MASK_CLASSES``).
        relevant: classes of the union; None takes those of :data:`RELEVANT_CLASSES`
            that ``classes`` has (no union when it has none of them).

    Raises:
        UserInputError: a relevant class that is not in ``classes``, or a class named
            like the union.
    """
    names = [str(c) for c in classes]
    if TASK_RELEVANT in names:
        raise UserInputError(
            f"a mask class is named {TASK_RELEVANT!r}, the name of the union region; rename it in the masks' info.json"
        )
    regions: dict[str, tuple[int, ...]] = {name: (i,) for i, name in enumerate(names)}
    if relevant is None:
        chosen = [c for c in RELEVANT_CLASSES if c in names]
    else:
        unknown = [c for c in relevant if c not in names]
        if unknown:
            raise UserInputError(
                f"unknown mask class {unknown[0]!r} in the task-relevant classes: expected names among "
                f"{', '.join(names)}; pass --relevant with those names"
            )
        chosen = list(dict.fromkeys(relevant))
    if chosen:
        regions[TASK_RELEVANT] = tuple(sorted(names.index(c) for c in chosen))
    return regions


def region_masks(mask: torch.Tensor, regions: Mapping[str, Sequence[int]]) -> torch.Tensor:
    """Boolean masks of each region: ``mask`` int [H, W] -> bool [R, H, W] (regions in order)."""
    if mask.ndim != 2 or mask.is_floating_point() or mask.is_complex():
        raise UserInputError(
            f"a segmentation mask must be integer class ids [H, W], got {mask.dtype} {tuple(mask.shape)}"
        )
    m = mask.to(torch.int64)
    return torch.stack([torch.isin(m, torch.tensor(list(ids), dtype=torch.int64)) for ids in regions.values()])


# ---------------------------------------------------------------------- maps
def view_image_maps(patch_map: torch.Tensor, layout: ViewLayout, sizes: Sequence[tuple[int, int]],
                    smooth: bool = False, sigma: float = SIGMA_PX) -> list[torch.Tensor]:  # fmt: skip
    """Each view's map at image resolution, before any min–max normalisation or colour.

    Args:
        patch_map: m^Z or m^V over the patches of all views [N].
        layout: the camera grids.
        sizes: (H, W) of each view's image, model order.
        smooth: apply the figures' Gaussian smoothing (σ = ``sigma`` px) after resizing.

    Returns:
        per view, float64 [H, W] ≥ 0 (bicubic undershoot clamped to 0).
    """
    if len(sizes) != layout.num_views:
        raise UserInputError(f"expected {layout.num_views} image sizes (one per camera), got {len(sizes)}")
    out = []
    for grid, size in zip(split_views(patch_map, layout), sizes, strict=True):
        big = resize_bicubic(grid, (int(size[0]), int(size[1])))  # (H, W)
        if smooth:
            big = gaussian_smooth(big, sigma)
        out.append(big.clamp_min(0.0))
    return out


def view_shares(patch_map: torch.Tensor, layout: ViewLayout) -> torch.Tensor:
    """Each view's share of the map's total mass (patch level): float64 [V], summing to 1."""
    sums = torch.stack([g.to(torch.float64).sum() for g in split_views(patch_map, layout)])
    total = sums.sum()
    if not bool(total > 0):
        raise UserInputError("an attention map has no positive mass over the patches; the export is damaged")
    return sums / total


def _check_map(att: torch.Tensor, what: str = "attention map") -> torch.Tensor:
    if att.ndim != 2 or not att.is_floating_point():
        raise UserInputError(f"an {what} must be float [H, W], got {att.dtype} {tuple(att.shape)}")
    a = att.to(torch.float64)
    if not bool(torch.isfinite(a).all()):
        raise UserInputError(f"an {what} holds NaN or inf values; the export is damaged, extract it again")
    if bool((a < 0).any()):
        raise UserInputError(f"an {what} must be non-negative, got a minimum of {float(a.min())}")
    return a


# ---------------------------------------------------------------------- the measures
def mass_shares(att: torch.Tensor, regions: torch.Tensor) -> torch.Tensor:
    """Share of the map's mass on each region.

    Args:
        att: non-negative map [H, W] with a positive sum.
        regions: bool [R, H, W].

    Returns:
        float64 [R] in [0, 1].
    """
    a = _check_map(att)
    total = a.sum()
    if not bool(total > 0):
        raise UserInputError("an attention map with no mass has no focus; the view received no attention")
    return (regions.to(torch.float64) * a).sum(dim=(-2, -1)) / total


def top_count(pixels: int, q: float) -> int:
    """k = max(1, ⌈q·P/100⌉) pixels in the top-q% region of P pixels (0 < q ≤ 100)."""
    check_q(q)
    # Rounded first so that float noise (q·P/100 = 3.0000000000000004) does not add a pixel.
    return max(1, math.ceil(round(q * pixels / 100.0, 9)))


def check_q(q: float) -> None:
    if not (isinstance(q, (int, float)) and 0.0 < float(q) <= 100.0):
        raise UserInputError.setting("FocusConfig", "q", q, "a percentage of the view's pixels in (0, 100] (the top-q% region)", "e.g. 10")


def top_region(att: torch.Tensor, q: float = DEFAULT_Q) -> torch.Tensor:
    """The top-q% pixels of ``att`` [H, W] as bool [H, W]; ties go to the lower row-major index."""
    a = _check_map(att)
    flat = a.reshape(-1)
    k = top_count(int(flat.numel()), q)
    order = torch.sort(flat, descending=True, stable=True).indices  # equal values keep raster order
    top = torch.zeros(flat.numel(), dtype=torch.bool)
    top[order[:k]] = True
    return top.reshape(a.shape)


def region_iou(top: torch.Tensor, regions: torch.Tensor) -> torch.Tensor:
    """|T ∩ M| / |T ∪ M| of a region ``top`` bool [H, W] with each of ``regions`` bool [R, H, W]; float64 [R]."""
    inter = (regions & top).sum(dim=(-2, -1)).to(torch.float64)
    union = (regions | top).sum(dim=(-2, -1)).to(torch.float64)
    return torch.where(union > 0, inter / union.clamp_min(1.0), torch.zeros_like(union))


@lru_cache(maxsize=65536)
def random_iou(pixels: int, area: int, k: int) -> float:
    """Expected IoU of a uniformly random k-pixel region with a fixed region of ``area`` of ``pixels`` pixels.

    The intersection X is hypergeometric (``pixels``, ``area``, ``k``); the result is
    the exact Σ_x P(X = x) · x / (k + area − x), in float64 from log-binomials.
    """
    if not (0 <= area <= pixels and 1 <= k <= pixels):
        raise ValueError(f"random_iou needs 0 <= area <= pixels and 1 <= k <= pixels, got {pixels}, {area}, {k}")
    if area == 0:
        return 0.0
    lo, hi = max(0, k + area - pixels), min(k, area)
    x = torch.arange(lo, hi + 1, dtype=torch.float64)

    def lchoose(n: int, r: torch.Tensor) -> torch.Tensor:
        return math.lgamma(n + 1.0) - torch.lgamma(r + 1.0) - torch.lgamma(n - r + 1.0)

    log_norm = math.lgamma(pixels + 1.0) - math.lgamma(k + 1.0) - math.lgamma(pixels - k + 1.0)
    log_p = lchoose(area, x) + lchoose(pixels - area, k - x) - log_norm
    return float((log_p.exp() * x / (k + area - x)).sum())


@dataclasses.dataclass(frozen=True)
class FrameFocus:
    """The focus of one view's map in one frame, per region (regions in the order given)."""

    mass: torch.Tensor  # float64 [R]: share of the view's mass on the region
    iou: torch.Tensor  # float64 [R]: IoU of the top-q% region with the region
    area: torch.Tensor  # float64 [R]: the region's share of the pixels (the uniform map's mass)
    random_iou: torch.Tensor  # float64 [R]: expected IoU of a random top-q% region
    present: torch.Tensor  # bool [R]: the region has at least one pixel


def frame_focus(att: torch.Tensor, mask: torch.Tensor, regions: Mapping[str, Sequence[int]],
                q: float = DEFAULT_Q) -> FrameFocus:  # fmt: skip
    """Mass, IoU and both baselines of one view's map ``att`` float [H, W] on ``mask`` int [H, W]."""
    if tuple(att.shape) != tuple(mask.shape):
        raise UserInputError(
            f"an attention map of {tuple(att.shape)} pixels cannot be compared with a mask of {tuple(mask.shape)}; "
            "resize the map to the mask (view_image_maps with the mask's size)"
        )
    reg = region_masks(mask, regions)  # (R, H, W)
    pixels = int(mask.numel())
    counts = reg.sum(dim=(-2, -1))  # (R,)
    k = top_count(pixels, q)
    return FrameFocus(
        mass=mass_shares(att, reg),
        iou=region_iou(top_region(att, q), reg),
        area=counts.to(torch.float64) / pixels,
        random_iou=torch.tensor([random_iou(pixels, int(c), k) for c in counts.tolist()], dtype=torch.float64),
        present=counts > 0,
    )


# ---------------------------------------------------------------------- aggregation
FOCUS_MEASURES = ("mass", "iou", "area", "random_iou")  # FrameFocus fields averaged per episode


def episode_focus(frames: Sequence[FrameFocus]) -> dict[str, torch.Tensor]:
    """Per-episode means over the frames where each region is present.

    Returns:
        ``mass``, ``iou``, ``area``, ``random_iou``: float64 [R], NaN where the region is
        present in no frame; ``frames``: int64 [R], the frames averaged.
    """
    if not frames:
        raise ValueError("episode_focus needs at least one frame")
    present = torch.stack([f.present for f in frames])  # (F, R)
    n = present.sum(dim=0)
    out: dict[str, torch.Tensor] = {"frames": n.to(torch.int64)}
    for name in FOCUS_MEASURES:
        values = torch.stack([getattr(f, name) for f in frames])  # (F, R)
        total = torch.where(present, values, torch.zeros_like(values)).sum(dim=0)
        out[name] = torch.where(n > 0, total / n.clamp_min(1), torch.full_like(total, math.nan))
    return out


