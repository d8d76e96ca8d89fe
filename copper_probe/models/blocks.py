"""Building blocks shared by the compactor and the two-expert transformer."""

from __future__ import annotations

import torch
from torch import nn


class RMSNorm(nn.Module):
    """Root-mean-square norm over the last axis with a learned gain; the statistic in at least float32.

    bf16 inputs get a float32 statistic (bf16 sums of hundreds of squares lose the low bits
    the release keeps); float64 inputs keep float64 (parity checks). The two release
    modules differ in where the gain is applied, and both are kept: ``gain_in_input_dtype``
    (the MoT's norms) multiplies in the input's dtype; otherwise (the compactor's) the
    normalised input, in its own dtype, is multiplied by the gain as stored.
    """

    def __init__(self, dim: int, eps: float = 1e-6, *, gain_in_input_dtype: bool = True) -> None:
        super().__init__()
        self.eps = float(eps)
        self.gain_in_input_dtype = bool(gain_in_input_dtype)
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x [..., dim]`` -> ``[..., dim]``."""
        xw = x.to(torch.promote_types(x.dtype, torch.float32))
        normed = (xw * torch.rsqrt(xw.pow(2).mean(dim=-1, keepdim=True) + self.eps)).to(x.dtype)
        return normed * (self.weight.to(x.dtype) if self.gain_in_input_dtype else self.weight)


class FeedForward(nn.Module):
    """Linear -> exact GELU -> (the training dropout's slot, an identity) -> Linear."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        # The identity in slot 2 keeps the released key names net.0 / net.3.
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Identity(), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[..., dim]`` -> ``[..., dim]``."""
        return self.net(x)
