"""The attention maps of PROTOCOL.md section 7 as pure tensor functions.

m^Z is the mean, over heads and compact queries, of the final read block's attention
probabilities; m^V is the mean, over the current-frame tokens v_t, of a cosine
softmax (temperature τ = 0.10) against the sampler's projected source patches k_p,
taken over the patches of all views at once. Both are patch-sequence maps [N] that
:func:`split_views` cuts into one h_m × w_m grid per camera (model order); each grid
is resized to its image (bicubic), optionally smoothed (Gaussian, σ = 6 px) and
min–max normalised per view (a constant map becomes 0). Colouring and blending are
drawing, in :mod:`copper_probe.viz.attention`.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from copper_probe.errors import UserInputError
from copper_probe.io.layout import ViewLayout

if TYPE_CHECKING:
    pass

TAU = 0.10  # temperature of the m^V cosine softmax (supplement "Attention-Map Generation")
SIGMA_PX = 6.0  # Gaussian smoothing of the resized maps, in image pixels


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


def peak_over_uniform(grid: torch.Tensor) -> float | None:
    """How far one view's raw map is from flat: its largest patch value over its mean (1 = uniform).

    A min–max normalised figure always shows a bright spot; this number says whether the
    spot means anything (a map with all its mass on one of n patches gives n). None when
    the view holds no mass (its patches sum to zero or less), which has no shape to measure.
    """
    x = grid.to(torch.float64).reshape(-1)
    if x.numel() == 0:
        raise UserInputError("peak_over_uniform needs a view with at least one patch, got an empty grid")
    total = x.sum()
    if not bool(torch.isfinite(total)):
        raise UserInputError("an attention map holds NaN or inf values; the export is damaged, extract it again")
    if total <= 0:
        return None
    return float(x.max() * x.numel() / total)


# A map whose range is below this fraction of its magnitude is constant up to rounding
# (bicubic weights sum to 1 only up to float error), so min–max must not blow it up.
_CONSTANT_RTOL = 1e-9
