"""Patch masking: remove a labelled image region and measure how far a representation moves.

Inputs are one view's frame as stored in the dataset (uint8 [H, W, 3], before the
model's resizing, like the perturbations of PROTOCOL.md section 3) and that view's
segmentation mask (integer class ids [H, W]). A *region* is a named set of class ids
(:func:`copper_probe.metrics.focus.mask_regions`: each class by its name, plus the
task-relevant union).

Removal, for a region M of a view:

- **dilation**: M is grown by ``dilate`` pixels in every direction (a square
  (2·dilate + 1)² structuring element: every pixel within Chebyshev distance
  ``dilate`` of M), so the anti-aliased rim of an object does not leak its colour
  into the filled frame (:func:`dilate`). The dilated region M⁺ is what is removed.
- **fill** ``median`` (the default): every pixel of M⁺ takes one colour, the
  per-channel median (the lower median for an even count) of the frame's
  background-class pixels outside M⁺ — the table and walls the object stood on. Where
  no such pixel exists (removing the background itself, or a view with no background
  class) the median is taken over the background-class pixels inside M⁺, then over
  every pixel outside M⁺, then over the whole frame (:func:`fill_colour`).
- **fill** ``blur``: M⁺ takes the frame blurred by a Gaussian of σ = ``blur_sigma`` ×
  the shorter image side (separable, edges replicated, rounded to uint8). A blurred
  object is still a blob of its colour: a weaker removal than ``median``.

Outside M⁺ the frame is untouched, so removing an empty region returns the frame
bit for bit, and a region already of the fill colour changes nothing.

Random-region control: a block of exactly |M⁺| pixels of the view at a uniformly
random position (:func:`random_patch`): ``cols = round(√(|M⁺|·W/H))`` columns (at most
W), ``rows = ⌈|M⁺| / cols⌉`` rows (at most H, widening the block when needed), the
first |M⁺| pixels of the block in raster order; top-left uniform over the positions
where the block fits. Each draw comes from its own generator seeded by (seed,
episode, frame, view, region) (:func:`control_rng`), so it does not depend on the
order of the work. The control is filled like the region.

Measures per frame (PROTOCOL.md section 6's paired distances, masked against clean):
normalised L2 ||r_masked − r_clean|| / ||r_clean|| and cosine(r_masked, r_clean),
with z flattened token-major and v mean-pooled over its tokens
(:func:`representation_shift`); for the decoded action chunk the mean squared
difference over its H × A entries in the checkpoint's normalised units
(:func:`chunk_mse`). Episode values are means over its frames where the region is
present; across episodes :func:`copper_probe.metrics.stats.mean_ci` (mean, sd,
n, Student-t 95% half-width; with ``difference=True`` for region − control).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from copper_probe.errors import UserInputError
from copper_probe.io.table import flatten_rep
from copper_probe.metrics.maps import gaussian_smooth
from copper_probe.metrics.paired import pair_distances

FILL_MODES = ("median", "blur")
DEFAULT_FILL = "median"
DEFAULT_DILATE_PX = 2  # pixels the region grows by before removal
DEFAULT_BLUR_SIGMA = 0.05  # σ of the blur fill, as a share of the shorter image side
BACKGROUND_CLASS = "background"
# Regions measured by default (those the masks have), the three: what the policy acts on, with, and around.
DEFAULT_REGIONS: tuple[str, ...] = ("manipulated_object", "gripper", "background")


# ---------------------------------------------------------------------- validation
def check_image(image: torch.Tensor) -> None:
    if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != torch.uint8:
        raise UserInputError(f"a frame must be uint8 [H, W, 3] as stored, got {image.dtype} {tuple(image.shape)}")


def check_region(region: torch.Tensor, size: tuple[int, int], what: str = "region") -> None:
    if region.dtype != torch.bool or tuple(region.shape) != tuple(size):
        raise UserInputError(
            f"a {what} mask must be bool [H, W] at the frame size {tuple(size)}, got {region.dtype} "
            f"{tuple(region.shape)}; resize the masks to the frames (nearest neighbour)"
        )


def check_fill(fill: str, dilate_px: int, blur_sigma: float) -> None:
    """Validate the removal settings (one-line errors that name the option)."""
    if fill not in FILL_MODES:
        raise UserInputError.setting("MaskingConfig", "fill", fill, f"one of {', '.join(FILL_MODES)}")
    if isinstance(dilate_px, bool) or not isinstance(dilate_px, int) or dilate_px < 0:
        raise UserInputError.setting("MaskingConfig", "dilate", dilate_px, "an integer number of pixels >= 0")
    if not (isinstance(blur_sigma, (int, float)) and 0.0 < float(blur_sigma) <= 1.0):
        raise UserInputError.setting("MaskingConfig", "blur_sigma", blur_sigma, "a share of the shorter image side in (0, 1]")


# ---------------------------------------------------------------------- regions
def dilate(region: torch.Tensor, pixels: int) -> torch.Tensor:
    """Pixels within Chebyshev distance ``pixels`` of ``region`` bool [H, W] (a square element); bool [H, W]."""
    if pixels < 0:
        raise UserInputError(f"dilation must be >= 0 pixels, got {pixels}")
    if pixels == 0 or not bool(region.any()):
        return region.clone()
    x = region.to(torch.float32)[None, None]  # (1, 1, H, W)
    grown = torch.nn.functional.max_pool2d(x, kernel_size=2 * pixels + 1, stride=1, padding=pixels)
    return grown[0, 0] > 0


def fill_colour(image: torch.Tensor, region: torch.Tensor, background: torch.Tensor | None) -> torch.Tensor:
    """The median fill colour uint8 [3] of ``region`` in ``image`` (see the module docstring for the fallbacks).

    Args:
        image: uint8 [H, W, 3].
        region: bool [H, W], the (dilated) pixels to be filled.
        background: bool [H, W], the background class, or None when the masks have none.
    """
    flat = image.reshape(-1, 3)
    candidates = []
    if background is not None:
        candidates += [background & ~region, background]
    candidates += [~region, torch.ones_like(region)]
    for pixels in candidates:
        chosen = pixels.reshape(-1)
        if bool(chosen.any()):
            # torch.median gives the lower of the two middle values: a colour that occurs in the frame.
            return flat[chosen].median(dim=0).values
    raise AssertionError("unreachable: the whole frame is a candidate")


def blur_image(image: torch.Tensor, sigma_px: float) -> torch.Tensor:
    """Gaussian blur of uint8 [H, W, 3] per channel (σ in pixels, edges replicated), rounded: uint8 [H, W, 3]."""
    channels = [gaussian_smooth(image[..., c].to(torch.float64), sigma_px) for c in range(3)]
    return torch.stack(channels, dim=-1).round().clamp(0, 255).to(torch.uint8)


def inpaint(image: torch.Tensor, region: torch.Tensor, fill: str = DEFAULT_FILL,
            background: torch.Tensor | None = None, blur_sigma: float = DEFAULT_BLUR_SIGMA) -> torch.Tensor:  # fmt: skip
    """``image`` uint8 [H, W, 3] with ``region`` bool [H, W] removed (already dilated); uint8 [H, W, 3].

    ``fill`` ``median`` paints the region with :func:`fill_colour`; ``blur`` with the
    frame blurred by σ = ``blur_sigma`` × the shorter side. Pixels outside the region
    are returned unchanged; an empty region returns an identical copy.
    """
    check_image(image)
    check_region(region, (int(image.shape[0]), int(image.shape[1])))
    if background is not None:
        check_region(background, tuple(region.shape), "background")
    if fill not in FILL_MODES:
        raise UserInputError.setting("MaskingConfig", "fill", fill, f"one of {', '.join(FILL_MODES)}")
    out = image.clone()
    if not bool(region.any()):
        return out
    if fill == "median":
        out[region] = fill_colour(image, region, background)
    else:
        sigma_px = float(blur_sigma) * min(int(image.shape[0]), int(image.shape[1]))
        out[region] = blur_image(image, sigma_px)[region]
    return out


# ---------------------------------------------------------------------- the random control
def control_rng(seed: int, episode: int, frame: int, view: int, region: int) -> np.random.Generator:
    """The generator of one control draw, seeded by (seed, episode, frame, view, region index)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(episode), int(frame), int(view), int(region)]))


def patch_shape(height: int, width: int, area: int) -> tuple[int, int]:
    """(rows, cols) of the block that holds a random patch of ``area`` pixels in an H × W view."""
    if not 0 <= area <= height * width:
        raise ValueError(f"a patch of {area} pixels does not fit a {height}x{width} view")
    if area == 0:
        return 0, 0
    cols = min(width, max(1, round(math.sqrt(area * width / height))))
    rows = math.ceil(area / cols)
    if rows > height:  # rounding made the block too tall: widen it
        rows, cols = height, math.ceil(area / height)
    return rows, cols


def random_patch(height: int, width: int, area: int, rng: np.random.Generator
                 ) -> tuple[torch.Tensor, tuple[int, int, int, int]]:  # fmt: skip
    """A random region of exactly ``area`` pixels: (bool [H, W], (top, left, rows, cols) of its block)."""
    rows, cols = patch_shape(height, width, area)
    mask = torch.zeros(height, width, dtype=torch.bool)
    if area == 0:
        return mask, (0, 0, 0, 0)
    top = int(rng.integers(0, height - rows + 1))
    left = int(rng.integers(0, width - cols + 1))
    block = torch.zeros(rows * cols, dtype=torch.bool)
    block[:area] = True  # raster order: full rows, then a partial last row
    mask[top : top + rows, left : left + cols] = block.reshape(rows, cols)
    return mask, (top, left, rows, cols)


# ---------------------------------------------------------------------- the measures
def representation_shift(clean: torch.Tensor, masked: torch.Tensor, rep: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised L2 and cosine of each masked row against its clean row.

    Args:
        clean: float [M, ...] (z [M, K, d] is flattened token-major, v [M, L, d_v] mean-pooled).
        masked: float [M, ...], same shape.
        rep: the representation's name (``z``, ``v``, ...), which sets the flattening.

    Returns:
        (normalised L2 float64 [M], cosine float64 [M]); 0 and 1 where the rows are equal.

    Raises:
        UserInputError: a zero vector (no direction to compare).
    """
    if clean.shape != masked.shape:
        raise UserInputError(f"clean and masked '{rep}' differ in shape: {tuple(clean.shape)} vs {tuple(masked.shape)}")
    try:
        return pair_distances(flatten_rep(rep, clean), flatten_rep(rep, masked))
    except ValueError as exc:
        raise UserInputError(f"'{rep}' of a clean or masked frame is a zero vector ({exc}); it has no direction") from None


def chunk_mse(clean: torch.Tensor, masked: torch.Tensor) -> torch.Tensor:
    """Mean squared difference over the H × A entries of each chunk: [M, H, A] twice -> float64 [M]."""
    if clean.shape != masked.shape or clean.ndim != 3:
        raise UserInputError(f"action chunks must both be [M, H, A], got {tuple(clean.shape)} and {tuple(masked.shape)}")
    return ((masked.to(torch.float64) - clean.to(torch.float64)) ** 2).mean(dim=(1, 2))


def episode_means(values: torch.Tensor, present: torch.Tensor) -> float | None:
    """Mean of ``values`` [F] over the frames where ``present`` [F] holds; None when none does."""
    if not bool(present.any()):
        return None
    return float(values.to(torch.float64)[present].mean())


