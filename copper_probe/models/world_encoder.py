"""The frozen world encoder f(o_t): V-JEPA 2.1 ViT-L as released, pixel patches, or yours.

Every kind takes camera views in [-1, 1], shape [B, 3, T, H, W], and returns one token
per 16 x 16 patch, [B, (H/16)(W/16), C] (times T/2 for longer clips), without a CLS
token. Several views are encoded one by one and their tokens concatenated in camera
order: that is the world source S [B, N, C] the compactor reads (C = 1024 for the
released policy).

Why copper_probe has its own V-JEPA 2.1 module instead of ``transformers``'
``VJEPA2Model`` with a key mapping: ``VJEPA2Model`` implements V-JEPA 2, and V-JEPA 2.1
computes a different function, so no renaming of keys can make them agree:

1. RoPE frequency layout. Both rotate adjacent channel pairs (2i, 2i+1), but
   ``transformers`` (like the V-JEPA 2 code, which keeps it for compatibility with its
   weights) tiles the sin/cos table as [w0..wk, w0..wk], so a pair mixes two
   frequencies; 2.1 gives both channels of pair i the frequency w_i.
2. RoPE positions. 2.1 rescales row and column indices onto its 16 x 16 pre-training
   grid, pos * 15 / (g - 1), from the true (H/16, W/16) grid; ``transformers`` uses
   integer indices on a square ``crop_size`` grid, which also mislabels rows and
   columns of non-square views (RoboTwin's 16 x 20 and 8 x 10).
3. Single frames. 2.1 sends T = 1 through a separate tubelet-1 patch embedding
   (``patch_embed_img``); ``transformers`` repeats the frame into the tubelet-2 kernel.
4. 2.1 adds a learned modality embedding (``img_mod_embed`` / ``video_mod_embed``)
   to every patch token, and normalises its output with the last of four
   ``norms_block`` LayerNorms.

The module below is written from those facts and keeps the checkpoint's key names, so
the public ``vjepa2_1_vitl_dist_vitG_384.pt`` loads after removing the ``module.`` and
``backbone.`` prefixes, strictly. Its numerics are pinned to the public code by
``tests/fixtures/vjepa_golden`` (see ``tools/make_vjepa_golden.py``).

Precision follows the released evaluation: float32 weights and compute; or
``bfloat16_autocast`` (float32 weights under bf16 autocast, as LIBERO's evaluation runs
it); or ``bfloat16`` (weights cast to bf16, under the same autocast, as RoboTwin's
deployment runs it). The returned tokens are float32 in every case, as there.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
import torch.nn.functional as F
from torch import nn

from copper_probe.errors import UserInputError
from copper_probe.io.torch_files import safe_torch_load

logger = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

WORLD_ENCODER_KINDS = ("vjepa2_1", "pixels", "module")
PRECISIONS = ("float32", "bfloat16_autocast", "bfloat16")
PIXEL_PROJECTIONS = ("none", "orthogonal", "pool")
VJEPA_CHECKPOINT_NAME = "vjepa2_1_vitl_dist_vitG_384.pt"
# Pixel values may overshoot [-1, 1] by resampling before they reach us; more than this
# means another convention (0..1 or 0..255).
_RANGE_SLACK = 1e-3


@dataclass(frozen=True)
class VJEPA21Architecture:
    """Widths of a V-JEPA 2.1 vision transformer; the defaults are ViT-L as released."""

    embed_dim: int = 1024  # token width D
    depth: int = 24  # transformer blocks
    num_heads: int = 16  # attention heads; head width = embed_dim / num_heads
    mlp_ratio: float = 4.0  # MLP hidden width = int(embed_dim * mlp_ratio)
    patch_size: int = 16  # square patch side in pixels
    tubelet_size: int = 2  # frames per token of the video patch embedding
    rope_grid: int = 16  # RoPE rows/cols are rescaled onto this grid (256 px pre-training / 16)
    num_output_norms: int = 4  # norms_block LayerNorms in the checkpoint; the last one is the output norm
    layer_norm_eps: float = 1e-6  # epsilon of every LayerNorm

    def __post_init__(self) -> None:
        for name in ("embed_dim", "depth", "num_heads", "patch_size", "tubelet_size", "num_output_norms"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise UserInputError(f"VJEPA21Architecture.{name} must be a positive int, got {value!r}")
        if self.rope_grid < 2:
            raise UserInputError(f"VJEPA21Architecture.rope_grid must be >= 2, got {self.rope_grid!r}")
        if self.embed_dim % self.num_heads:
            raise UserInputError(
                f"VJEPA21Architecture.embed_dim={self.embed_dim} is not divisible by num_heads={self.num_heads}; "
                "choose widths from the checkpoint's config"
            )
        if self.head_dim % 2:
            raise UserInputError(f"VJEPA21Architecture head width {self.head_dim} must be even for RoPE pairs")
        if not (self.mlp_ratio > 0 and math.isfinite(self.mlp_ratio)):
            raise UserInputError(f"VJEPA21Architecture.mlp_ratio must be a positive number, got {self.mlp_ratio!r}")
        if not (0 < self.layer_norm_eps < 1):
            raise UserInputError(f"VJEPA21Architecture.layer_norm_eps must be in (0, 1), got {self.layer_norm_eps!r}")

    @property
    def head_dim(self) -> int:
        """Width of one attention head."""
        return self.embed_dim // self.num_heads

    @property
    def rope_axis_dim(self) -> int:
        """Channels of a head rotated per axis (frame, row, col); the rest pass unrotated."""
        return 2 * ((self.head_dim // 3) // 2)


VIT_LARGE = VJEPA21Architecture()


@dataclass(frozen=True)
class WorldEncoderConfig:
    """Which frozen encoder makes the world source S, and how it is loaded."""

    kind: str = "vjepa2_1"  # "vjepa2_1" (as released), "pixels" (the pixels themselves) or "module" (yours)
    weights: str | None = None  # vjepa2_1: the .pt file; module: optional safetensors state dict; pixels: unused
    vjepa: VJEPA21Architecture = field(default_factory=VJEPA21Architecture)  # vjepa2_1 widths (ViT-L)
    checkpoint_key: str = "ema_encoder"  # vjepa2_1: payload key of the encoder weights, as the release loads it
    precision: str = "float32"  # "float32", "bfloat16_autocast" (LIBERO eval) or "bfloat16" (RoboTwin deploy)
    patch_size: int = 16  # pixels/module: token grid patch side; the policy's grid is 16 pixels
    pixel_projection: str = "none"  # pixels: "none" (raw 3*p*p values), "orthogonal" (fixed seeded map) or "pool"
    out_dim: int | None = None  # pixels+orthogonal/pool: token width, position code included; module: its width
    seed: int = 0  # pixels+orthogonal: seed of the fixed projection (recorded with the output)
    pixel_position_dims: int = 0  # pixels+orthogonal/pool: last channels hold a fixed 2-D sin-cos code of the patch
    pixel_pool: int = 0  # pixels+pool: side of the square pixel cells averaged inside each patch (divides patch_size)
    module: str | None = None  # module: "package.module:factory", called with no arguments

    def __post_init__(self) -> None:
        if self.kind not in WORLD_ENCODER_KINDS:
            raise UserInputError(f"WorldEncoderConfig.kind must be one of {WORLD_ENCODER_KINDS}, got {self.kind!r}")
        if self.precision not in PRECISIONS:
            raise UserInputError(f"WorldEncoderConfig.precision must be one of {PRECISIONS}, got {self.precision!r}")
        if not isinstance(self.vjepa, VJEPA21Architecture):
            raise UserInputError(
                f"WorldEncoderConfig.vjepa must be a VJEPA21Architecture, got {type(self.vjepa).__name__}"
            )
        if not isinstance(self.patch_size, int) or isinstance(self.patch_size, bool) or self.patch_size < 1:
            raise UserInputError(f"WorldEncoderConfig.patch_size must be a positive int, got {self.patch_size!r}")
        if self.pixel_projection not in PIXEL_PROJECTIONS:
            raise UserInputError(
                f"WorldEncoderConfig.pixel_projection must be one of {PIXEL_PROJECTIONS}, got {self.pixel_projection!r}"
            )
        if self.out_dim is not None and (
            not isinstance(self.out_dim, int) or isinstance(self.out_dim, bool) or self.out_dim < 1
        ):
            raise UserInputError(f"WorldEncoderConfig.out_dim must be a positive int or None, got {self.out_dim!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise UserInputError(f"WorldEncoderConfig.seed must be a non-negative int, got {self.seed!r}")
        pos = self.pixel_position_dims
        if not isinstance(pos, int) or isinstance(pos, bool) or pos < 0 or pos % 4:
            raise UserInputError(f"WorldEncoderConfig.pixel_position_dims must be a multiple of 4 >= 0, got {pos!r}")
        if pos and (self.kind != "pixels" or self.pixel_projection == "none" or (self.out_dim or 0) <= pos):
            raise UserInputError(
                "WorldEncoderConfig.pixel_position_dims needs kind='pixels', pixel_projection='orthogonal' or 'pool' "
                f"and out_dim > pixel_position_dims, got kind={self.kind!r}, out_dim={self.out_dim}, dims={pos}"
            )
        pool = self.pixel_pool
        if not isinstance(pool, int) or isinstance(pool, bool) or pool < 0:
            raise UserInputError(f"WorldEncoderConfig.pixel_pool must be an int >= 0, got {pool!r}")
        if (self.pixel_projection == "pool") != bool(pool):
            raise UserInputError(
                "WorldEncoderConfig.pixel_pool (> 0) goes with pixel_projection='pool' and only with it, got "
                f"pixel_projection={self.pixel_projection!r}, pixel_pool={pool}"
            )
        if pool and self.patch_size % pool:
            raise UserInputError(
                f"WorldEncoderConfig.pixel_pool={pool} must divide patch_size={self.patch_size} (e.g. 2, 4 or 8)"
            )
        # A field that only another kind reads is most likely a typo of the kind.
        if self.kind != "module" and self.module is not None:
            raise UserInputError(
                f"WorldEncoderConfig.module is only read by kind='module', got kind={self.kind!r}; "
                "set kind='module' or drop module"
            )
        if self.kind != "pixels" and self.pixel_projection != "none":
            raise UserInputError(
                f"WorldEncoderConfig.pixel_projection is only read by kind='pixels', got kind={self.kind!r}"
            )
        if self.kind == "vjepa2_1":
            if self.out_dim is not None:
                raise UserInputError(
                    "WorldEncoderConfig.out_dim is fixed by the V-JEPA architecture (vjepa.embed_dim) for "
                    f"kind='vjepa2_1', got out_dim={self.out_dim}; drop out_dim"
                )
            if self.patch_size != self.vjepa.patch_size:
                raise UserInputError(
                    f"WorldEncoderConfig.patch_size={self.patch_size} differs from vjepa.patch_size="
                    f"{self.vjepa.patch_size}; set only vjepa.patch_size"
                )
            if not self.checkpoint_key:
                raise UserInputError("WorldEncoderConfig.checkpoint_key must name the payload key, e.g. 'ema_encoder'")
        if self.kind == "pixels":
            if self.weights is not None:
                raise UserInputError("WorldEncoderConfig.weights is unused by kind='pixels' (it has no weights)")
            if self.pixel_projection == "orthogonal" and self.out_dim is None:
                raise UserInputError(
                    "WorldEncoderConfig.pixel_projection='orthogonal' needs out_dim (e.g. 1024 for the released compactor)"
                )
            if self.pixel_projection == "pool" and self.out_dim != self.pooled_dim + pos:
                raise UserInputError(
                    f"WorldEncoderConfig.out_dim must be {self.pooled_dim + pos} for pixel_pool={pool} on "
                    f"{self.patch_size}x{self.patch_size} patches ({self.pooled_dim} cell means + {pos} position "
                    f"channels), got {self.out_dim}"
                )
            if self.pixel_projection == "none" and self.out_dim not in (None, self.pixel_dim):
                raise UserInputError(
                    f"WorldEncoderConfig.out_dim={self.out_dim} cannot hold raw {self.patch_size}x{self.patch_size} "
                    f"patches ({self.pixel_dim} values); use pixel_projection='orthogonal' or drop out_dim"
                )
        if self.kind == "module":
            if not self.module or ":" not in self.module:
                raise UserInputError(f"WorldEncoderConfig.module must be 'package.module:factory', got {self.module!r}")
            if self.out_dim is None:
                raise UserInputError("WorldEncoderConfig.out_dim must declare the width of your module's tokens")

    @property
    def pixel_dim(self) -> int:
        """Values in one raw pixel patch: 3 * patch_size**2."""
        return 3 * self.patch_size * self.patch_size

    @property
    def pooled_dim(self) -> int:
        """Cell means in one pooled patch: 3 * (patch_size / pixel_pool)**2 (0 without pooling)."""
        return 3 * (self.patch_size // self.pixel_pool) ** 2 if self.pixel_pool else 0

    @property
    def token_dim(self) -> int:
        """Width C of the tokens this encoder returns."""
        if self.kind == "vjepa2_1":
            return self.vjepa.embed_dim
        if self.kind == "pixels" and self.pixel_projection == "none":
            return self.pixel_dim
        assert self.out_dim is not None  # guaranteed by __post_init__
        return self.out_dim

    @property
    def grid_patch(self) -> int:
        """Pixel side of one token's patch."""
        return self.vjepa.patch_size if self.kind == "vjepa2_1" else self.patch_size


# --------------------------------------------------------------------------------------
# V-JEPA 2.1 vision transformer
# --------------------------------------------------------------------------------------


class _PatchEmbed3D(nn.Module):
    """Conv3d patchifier: [B, 3, T, H, W] -> [B, (T/t)(H/p)(W/p), D], time-major then row-major."""

    def __init__(self, embed_dim: int, patch_size: int, tubelet_size: int) -> None:
        super().__init__()
        kernel = (tubelet_size, patch_size, patch_size)
        self.proj = nn.Conv3d(3, embed_dim, kernel_size=kernel, stride=kernel)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # (B, D, t, gh, gw) -> (B, N, D)


def _rope_positions(frames: int, gh: int, gw: int, rope_grid: int, device: torch.device) -> torch.Tensor:
    """Frame, row and column position of each token, [3, N] float32.

    Rows and columns are stretched so the last one lands on rope_grid - 1: the
    encoder was pre-trained on a rope_grid x rope_grid grid and evaluated at other
    sizes through this rescaling. Frames are not rescaled.
    """
    ids = torch.arange(frames * gh * gw, device=device)
    per_frame = gh * gw
    frame = ids // per_frame
    row = (ids - frame * per_frame) // gw
    col = ids - frame * per_frame - row * gw
    row = 1.0 * row * (rope_grid - 1) / (gh - 1)
    col = 1.0 * col * (rope_grid - 1) / (gw - 1)
    return torch.stack([1.0 * frame, row, col])


def _rotate(x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Rotate channel pairs (2i, 2i+1) of x [B, h, N, d] by angle pos * w_i, w_i = 1e4^(-2i/d).

    The frequencies are formed in x's dtype (bf16 under autocast), then meet the
    float32 positions, as in the released encoder; the result is float32 there.
    """
    d = x.shape[-1]
    omega = torch.arange(d // 2, dtype=x.dtype, device=x.device)
    omega /= d / 2.0
    omega = 1.0 / 10000**omega
    angle = torch.einsum("n,f->nf", pos, omega)  # (N, d/2)
    sin = angle.sin().repeat_interleave(2, dim=-1)  # (N, d): pair i shares w_i
    cos = angle.cos().repeat_interleave(2, dim=-1)
    pairs = x.unflatten(-1, (-1, 2))  # (B, h, N, d/2, 2)
    rotated = torch.stack((-pairs[..., 1], pairs[..., 0]), dim=-1).flatten(-2)  # (B, h, N, d)
    return x * cos + rotated * sin


class _Attention(nn.Module):
    """Multi-head self-attention with 3-axis RoPE on q and k (SDPA, no map)."""

    def __init__(self, arch: VJEPA21Architecture) -> None:
        super().__init__()
        self.num_heads = arch.num_heads
        self.axis_dim = arch.rope_axis_dim
        self.qkv = nn.Linear(arch.embed_dim, 3 * arch.embed_dim)
        self.proj = nn.Linear(arch.embed_dim, arch.embed_dim)

    def _apply_rope(self, t: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        a = self.axis_dim
        parts = [_rotate(t[..., i * a : (i + 1) * a], positions[i]) for i in range(3)]
        if 3 * a < t.shape[-1]:
            parts.append(t[..., 3 * a :])
        return torch.cat(parts, dim=-1)

    def forward(self, x: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).unflatten(-1, (3, self.num_heads, -1)).permute(2, 0, 3, 1, 4)  # (3, B, h, N, d)
        q, k, v = qkv[0], qkv[1], qkv[2]
        q = self._apply_rope(q, positions)
        k = self._apply_rope(k, positions)
        out = F.scaled_dot_product_attention(q, k, v)  # (B, h, N, d)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class _MLP(nn.Module):
    def __init__(self, arch: VJEPA21Architecture) -> None:
        super().__init__()
        hidden = int(arch.embed_dim * arch.mlp_ratio)
        self.fc1 = nn.Linear(arch.embed_dim, hidden)
        self.fc2 = nn.Linear(hidden, arch.embed_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class _Block(nn.Module):
    """Pre-norm transformer block: x + attn(LN(x)), then x + mlp(LN(x))."""

    def __init__(self, arch: VJEPA21Architecture) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(arch.embed_dim, eps=arch.layer_norm_eps)
        self.attn = _Attention(arch)
        self.norm2 = nn.LayerNorm(arch.embed_dim, eps=arch.layer_norm_eps)
        self.mlp = _MLP(arch)

    def forward(self, x: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), positions)
        return x + self.mlp(self.norm2(x))


class VJEPA21ViT(nn.Module):
    """V-JEPA 2.1 encoder on ImageNet-normalised clips; parameter names match the checkpoint."""

    def __init__(self, arch: VJEPA21Architecture = VIT_LARGE) -> None:
        super().__init__()
        self.arch = arch
        d = arch.embed_dim
        self.patch_embed = _PatchEmbed3D(d, arch.patch_size, arch.tubelet_size)
        self.patch_embed_img = _PatchEmbed3D(d, arch.patch_size, 1)
        self.img_mod_embed = nn.Parameter(torch.zeros(1, 1, d))
        self.video_mod_embed = nn.Parameter(torch.zeros(1, 1, d))
        self.blocks = nn.ModuleList(_Block(arch) for _ in range(arch.depth))
        self.norms_block = nn.ModuleList(nn.LayerNorm(d, eps=arch.layer_norm_eps) for _ in range(arch.num_output_norms))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Encode a normalised clip.

        Args:
            x: [B, 3, T, H, W], ImageNet-normalised; T = 1 (image) or a multiple of the
                tubelet size; H and W multiples of the patch size with >= 2 patches each.

        Returns:
            [B, T' * (H/p) * (W/p), D] with T' = 1 for images and T / tubelet for clips.
        """
        _, _, t, h, w = x.shape
        gh, gw = h // self.arch.patch_size, w // self.arch.patch_size
        if t == 1:
            tokens, modality, frames = self.patch_embed_img(x), self.img_mod_embed, 1
        else:
            tokens, modality, frames = self.patch_embed(x), self.video_mod_embed, t // self.arch.tubelet_size
        # The sum keeps the patch embedding's dtype (bf16 under autocast), as the
        # released encoder's in-place add does.
        tokens = (tokens + modality).to(tokens.dtype)
        positions = _rope_positions(frames, gh, gw, self.arch.rope_grid, x.device)
        for block in self.blocks:
            tokens = block(tokens, positions)
        return self.norms_block[-1](tokens)


# --------------------------------------------------------------------------------------
# Checkpoint reading
# --------------------------------------------------------------------------------------


def _strip_prefixes(state: Mapping[str, object], path: Path) -> dict[str, torch.Tensor]:
    """Remove a leading ``module.`` then ``backbone.``, as the release does; refuse non-tensors."""
    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        if not isinstance(key, str) or not isinstance(value, torch.Tensor):
            raise UserInputError(
                f"V-JEPA weights in {path} must map names to tensors; entry {key!r} is a {type(value).__name__}"
            )
        name = key.removeprefix("module.").removeprefix("backbone.")
        if name in out:
            raise UserInputError(f"V-JEPA weights in {path} hold {name!r} twice once prefixes are removed")
        out[name] = value
    return out


def _preview(names: Sequence[str], limit: int = 4) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f", +{len(names) - limit} more" if len(names) > limit else "")


def state_dict_diff(expected: Mapping[str, torch.Size], found: Mapping[str, torch.Tensor]) -> str:
    """One-line description of missing / unexpected / shape-mismatched keys ('' if none)."""
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    mismatched = sorted(
        f"{k} file {list(found[k].shape)} vs model {list(expected[k])}"
        for k in set(expected) & set(found)
        if tuple(found[k].shape) != tuple(expected[k])
    )
    parts = []
    if missing:
        parts.append(f"missing {len(missing)} ({_preview(missing)})")
    if unexpected:
        parts.append(f"unexpected {len(unexpected)} ({_preview(unexpected)})")
    if mismatched:
        parts.append(f"shape mismatch {len(mismatched)} ({_preview(mismatched)})")
    return "; ".join(parts)


def load_vjepa2_1(
    path: str | os.PathLike[str],
    arch: VJEPA21Architecture = VIT_LARGE,
    checkpoint_key: str = "ema_encoder",
) -> VJEPA21ViT:
    """Build the V-JEPA 2.1 encoder from a public-layout checkpoint, strictly, in float32.

    Args:
        path: e.g. ``vjepa2_1_vitl_dist_vitG_384.pt``: a dict whose ``checkpoint_key``
            entry maps (``module.``/``backbone.``-prefixed) names to tensors.
        arch: the widths the file must match.
        checkpoint_key: the payload entry to read (``ema_encoder`` in the release).

    Returns:
        The frozen encoder (eval mode, no gradients), float32 parameters.

    Raises:
        UserInputError: unreadable file, missing entry, or keys/shapes that differ from
            ``arch`` (with a one-line diff).
    """
    file = Path(path)
    payload = safe_torch_load(file, "V-JEPA 2.1 checkpoint", resave="torch.save({'ema_encoder': payload['ema_encoder']}, new_path)")
    if not isinstance(payload, Mapping) or checkpoint_key not in payload:
        keys = sorted(str(k) for k in payload) if isinstance(payload, Mapping) else type(payload).__name__
        raise UserInputError(
            f"V-JEPA 2.1 checkpoint {file} has no {checkpoint_key!r} entry (found {keys}); "
            f"pass the public {VJEPA_CHECKPOINT_NAME} or set checkpoint_key"
        )
    entry = payload[checkpoint_key]
    if not isinstance(entry, Mapping):
        raise UserInputError(
            f"V-JEPA 2.1 checkpoint {file}: entry {checkpoint_key!r} is a {type(entry).__name__}, expected a state dict"
        )
    state = _strip_prefixes(entry, file)
    with torch.device("meta"):
        model = VJEPA21ViT(arch)
    expected = {k: v.shape for k, v in model.state_dict().items()}
    diff = state_dict_diff(expected, state)
    if diff:
        raise UserInputError(
            f"V-JEPA 2.1 weights in {file} do not fit the architecture (embed_dim={arch.embed_dim}, "
            f"depth={arch.depth}, heads={arch.num_heads}): {diff}; pass the matching VJEPA21Architecture or file"
        )
    for name, tensor in state.items():
        if not tensor.is_floating_point():
            raise UserInputError(
                f"V-JEPA 2.1 weights in {file}: {name} has dtype {tensor.dtype}, expected floating point"
            )
    model.load_state_dict(state, strict=True, assign=True)
    model = model.float().eval().requires_grad_(False)
    for name, param in model.named_parameters():
        if not torch.isfinite(param).all():
            raise UserInputError(f"V-JEPA 2.1 weights in {file}: {name} holds NaN or inf values")
    logger.info("loaded V-JEPA 2.1 (%d blocks, width %d) from %s", arch.depth, arch.embed_dim, file)
    return model


# --------------------------------------------------------------------------------------
# Pixel patches and user encoders
# --------------------------------------------------------------------------------------


def _semi_orthogonal(rows: int, cols: int, seed: int) -> torch.Tensor:
    """[rows, cols] float32 matrix with orthonormal columns (rows >= cols) or rows (rows < cols).

    Drawn as the Q factor of a seeded float64 Gaussian, sign-fixed by R's diagonal so
    the same seed gives the same matrix.
    """
    generator = torch.Generator().manual_seed(seed)
    tall = max(rows, cols), min(rows, cols)
    gauss = torch.randn(tall, generator=generator, dtype=torch.float64)
    q, r = torch.linalg.qr(gauss)  # q: (max, min) with orthonormal columns
    signs = torch.sign(torch.diagonal(r))
    signs[signs == 0] = 1
    q = q * signs
    return (q if rows >= cols else q.T).to(torch.float32).contiguous()


class PixelPatchEncoder(nn.Module):
    """The pixels as the source space: each p x p patch of the current frame, flattened.

    A patch's values are the ImageNet-normalised pixels of the clip's last frame (the
    current observation; earlier frames of a clip are not used), in (channel, row,
    col) order: 3 * p * p numbers. With ``projection='orthogonal'`` they are mapped to
    ``out_dim`` by a fixed semi-orthogonal matrix drawn from ``seed``: an isometry
    when out_dim >= 3 p^2 (distances between patches are kept exactly), else a
    projection onto a random out_dim-dimensional subspace.

    With ``position_dims`` > 0 the projection keeps ``out_dim - position_dims``
    channels and the last ``position_dims`` hold where the patch lies in its view,
    as a pretrained ViT's tokens carry it: for the patch centre u = (row + 1/2) / rows
    and w = (col + 1/2) / cols, the values sin(pi 2^k u), cos(pi 2^k u), sin(pi 2^k w),
    cos(pi 2^k w) for k = 0 .. position_dims / 4 - 1. Without it a compactor reading
    raw patches (which carry no position) could tell which band, not where in it.

    With ``projection='pool'`` a patch is instead the means of its ``pool`` x ``pool``
    pixel cells, (channel, cell row, cell col): 3 (p / pool)^2 numbers that keep the
    patch's colour layout, so where an object lies inside its patch stays a linear
    function of the token (a random projection to fewer channels mixes it with
    everything else the patch holds).
    """

    def __init__(self, patch_size: int, projection: str = "none", out_dim: int | None = None, seed: int = 0,
                 position_dims: int = 0, pool: int = 0) -> None:  # fmt: skip
        super().__init__()
        self.patch_size = patch_size
        self.pool = int(pool) if projection == "pool" else 0
        raw = 3 * patch_size * patch_size
        self.out_dim = raw if projection == "none" else int(out_dim)  # type: ignore[arg-type]
        self.position_dims = int(position_dims)
        width = self.out_dim - self.position_dims
        matrix = _semi_orthogonal(width, raw, seed) if projection == "orthogonal" else None
        # Rebuilt from the seed, never loaded: non-persistent.
        self.register_buffer("projection", matrix, persistent=False)

    def position_code(self, gh: int, gw: int) -> torch.Tensor:
        """[gh * gw, position_dims] float32, row-major over the patch grid."""
        k = torch.arange(self.position_dims // 4, dtype=torch.float64)
        freqs = math.pi * 2.0**k  # (F,)
        u = (torch.arange(gh, dtype=torch.float64) + 0.5) / gh
        w = (torch.arange(gw, dtype=torch.float64) + 0.5) / gw
        rows = torch.cat([torch.sin(u[:, None] * freqs), torch.cos(u[:, None] * freqs)], dim=1)  # (gh, 2F)
        cols = torch.cat([torch.sin(w[:, None] * freqs), torch.cos(w[:, None] * freqs)], dim=1)  # (gw, 2F)
        code = torch.cat([rows[:, None, :].expand(gh, gw, -1), cols[None, :, :].expand(gh, gw, -1)], dim=-1)
        return code.reshape(gh * gw, self.position_dims).to(torch.float32)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, 3, T, H, W] normalised -> [B, (H/p)(W/p), out_dim]."""
        p = self.patch_size
        frame = x[:, :, -1]  # (B, 3, H, W)
        b, c, h, w = frame.shape
        if self.pool:
            q = self.pool
            cells = frame.reshape(b, c, h // p, p // q, q, w // p, p // q, q).mean(dim=(4, 7))  # (B,3,gh,k,gw,k)
            out = cells.permute(0, 2, 4, 1, 3, 5).reshape(b, (h // p) * (w // p), c * (p // q) ** 2)
        else:
            patches = frame.reshape(b, c, h // p, p, w // p, p).permute(0, 2, 4, 1, 3, 5)  # (B, gh, gw, 3, p, p)
            patches = patches.reshape(b, (h // p) * (w // p), c * p * p)  # (B, N, 3*p*p)
            if self.projection is None:
                return patches
            out = patches @ self.projection.T
        if not self.position_dims:
            return out
        code = self.position_code(h // p, w // p).to(out.dtype).expand(b, -1, -1)
        return torch.cat([out, code], dim=-1)


class FrozenEncoder(Protocol):
    """What a user's encoder must be: a callable module from normalised clips to tokens.

    ``forward(x [B, 3, T, H, W]) -> [B, (H/p)(W/p), out_dim]``, where x is ImageNet-
    normalised and p is ``WorldEncoderConfig.patch_size``. Its width is declared in
    ``WorldEncoderConfig.out_dim`` and checked on every call.
    """

    def __call__(self, x: torch.Tensor) -> torch.Tensor: ...


def _build_user_module(config: WorldEncoderConfig) -> nn.Module:
    """Import the user's factory, call it, and load its optional safetensors weights strictly.

    The result must satisfy ``FrozenEncoder``; its output shape is checked per call.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    assert config.module is not None
    module_name, _, attr = config.module.partition(":")
    try:
        factory = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as err:
        raise UserInputError(
            f"world encoder module {config.module!r} could not be imported ({err}); "
            "give an importable 'package.module:factory'"
        ) from None
    model = factory()
    if not isinstance(model, nn.Module):
        raise UserInputError(
            f"world encoder factory {config.module!r} returned a {type(model).__name__}, expected a torch.nn.Module"
        )
    if config.weights is not None:
        file = Path(config.weights)
        if file.suffix != ".safetensors" or not file.is_file():
            raise UserInputError(
                f"world encoder weights for kind='module' must be an existing .safetensors file, got {file}"
            )
        try:
            state = load_file(str(file))
        except (SafetensorError, OSError) as err:
            raise UserInputError(f"world encoder weights {file} are not a readable safetensors file ({err})") from None
        diff = state_dict_diff({k: v.shape for k, v in model.state_dict().items()}, state)
        if diff:
            raise UserInputError(f"weights {file} do not fit module {config.module!r}: {diff}")
        model.load_state_dict(state, strict=True)
    return model


# --------------------------------------------------------------------------------------
# The wrapper the policy uses
# --------------------------------------------------------------------------------------


class WorldEncoder(nn.Module):
    """A frozen f(o_t) with the released input convention, for one or several views."""

    def __init__(self, config: WorldEncoderConfig, backbone: nn.Module) -> None:
        super().__init__()
        self.config = config
        self.backbone = backbone.eval().requires_grad_(False)
        if config.precision == "bfloat16":
            self.backbone.to(torch.bfloat16)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1, 1), persistent=False)

    def train(self, mode: bool = True) -> WorldEncoder:
        """Stay in eval mode: the encoder is frozen."""
        return super().train(False)

    @property
    def token_dim(self) -> int:
        """Width C of the returned tokens."""
        return self.config.token_dim

    def tokens_per_view(self, height: int, width: int, frames: int = 1) -> int:
        """Tokens one view of this size yields: (H/p)(W/p), times T/2 for V-JEPA clips longer than 2."""
        grid = (height // self.config.grid_patch) * (width // self.config.grid_patch)
        if self.config.kind == "vjepa2_1" and frames > 1:
            return grid * (frames // self.config.vjepa.tubelet_size)
        return grid

    def _check_view(self, x: object, index: int) -> torch.Tensor:
        where = f"view {index}"
        if not isinstance(x, torch.Tensor):
            raise UserInputError(f"world encoder {where}: expected a tensor [B, 3, T, H, W], got {type(x).__name__}")
        if x.ndim != 5 or x.shape[1] != 3:
            hint = "; add the frame axis with x.unsqueeze(2)" if x.ndim == 4 else ""
            raise UserInputError(f"world encoder {where}: expected shape [B, 3, T, H, W], got {list(x.shape)}{hint}")
        if not x.is_floating_point():
            raise UserInputError(
                f"world encoder {where}: expected float pixels in [-1, 1], got dtype {x.dtype}; "
                "convert uint8 with x.float() * 2 / 255 - 1"
            )
        _, _, t, h, w = x.shape
        p = self.config.grid_patch
        if h % p or w % p:
            raise UserInputError(
                f"world encoder {where}: height and width must be multiples of {p}, got {h}x{w}; "
                "resize to the checkpoint's per-view image size"
            )
        if self.config.kind == "vjepa2_1":
            tubelet = self.config.vjepa.tubelet_size
            if h < 2 * p or w < 2 * p:
                raise UserInputError(
                    f"world encoder {where}: V-JEPA 2.1 needs at least 2 patches per side ({2 * p} px), got {h}x{w}"
                )
            if t != 1 and t % tubelet:
                raise UserInputError(
                    f"world encoder {where}: V-JEPA 2.1 takes T=1 or a multiple of {tubelet} frames, got T={t}"
                )
        if x.numel() and not torch.isfinite(x).all():
            raise UserInputError(f"world encoder {where}: pixels hold NaN or inf")
        if x.numel():
            low, high = float(x.min()), float(x.max())
            if low < -1 - _RANGE_SLACK or high > 1 + _RANGE_SLACK:
                raise UserInputError(
                    f"world encoder {where}: expected pixels in [-1, 1], got range [{low:.4g}, {high:.4g}]; "
                    "map uint8 images with x * 2 / 255 - 1"
                )
        return x

    def _precision_context(self, device: torch.device) -> contextlib.AbstractContextManager[None]:
        if self.config.precision == "float32":
            return contextlib.nullcontext()
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)

    @torch.no_grad()
    def encode_view(self, x: torch.Tensor) -> torch.Tensor:
        """Encode one camera view.

        Args:
            x: [B, 3, T, H, W] pixels in [-1, 1] (T = 1, or 2 for LIBERO's [previous,
                current] clip).

        Returns:
            [B, tokens_per_view(H, W, T), C] float32, row-major over the patch grid.
        """
        x = self._check_view(x, 0)
        return self._encode(x)

    def _encode(self, x: torch.Tensor) -> torch.Tensor:
        b, _, t, h, w = x.shape
        normalized = ((x.float() * 0.5 + 0.5) - self.mean) / self.std
        with self._precision_context(x.device):
            tokens = self.backbone(normalized)
        expected = (b, self.tokens_per_view(h, w, t), self.token_dim)
        if not isinstance(tokens, torch.Tensor) or tuple(tokens.shape) != expected:
            got = list(tokens.shape) if isinstance(tokens, torch.Tensor) else type(tokens).__name__
            raise UserInputError(
                f"world encoder ({self.config.kind}) returned {got} for input {list(x.shape)}, expected "
                f"{list(expected)}; the declared out_dim or patch_size does not match the module"
            )
        tokens = tokens.float()
        if not torch.isfinite(tokens).all():
            raise UserInputError(
                f"world encoder ({self.config.kind}) produced NaN or inf tokens for input {list(x.shape)}"
            )
        return tokens

    @torch.no_grad()
    def forward(self, views: torch.Tensor | Sequence[torch.Tensor]) -> torch.Tensor:
        """Encode the camera views of a batch and concatenate their tokens in camera order.

        Args:
            views: one tensor [B, 3, T, H, W] or a sequence of them (one per camera,
                sizes may differ), pixels in [-1, 1].

        Returns:
            S: [B, sum_v tokens_per_view(H_v, W_v, T), C] float32.
        """
        items = [views] if isinstance(views, torch.Tensor) else list(views)
        if not items:
            raise UserInputError("world encoder: expected at least one camera view, got none")
        checked = [self._check_view(x, i) for i, x in enumerate(items)]
        batch = {x.shape[0] for x in checked}
        if len(batch) != 1:
            raise UserInputError(
                f"world encoder: all views need the same batch size, got {[x.shape[0] for x in checked]}"
            )
        return torch.cat([self._encode(x) for x in checked], dim=1)


def two_frame_clip(current: torch.Tensor, previous: torch.Tensor | None = None) -> torch.Tensor:
    """LIBERO's V-JEPA input: [previous, current] frames of one view, [B, 3, 2, H, W].

    Args:
        current: [B, 3, H, W] in [-1, 1].
        previous: the frame of the previous step, same shape; None at an episode's
            start, where the current frame is repeated (as the released evaluation does).
    """
    if previous is None:
        previous = current
    if current.ndim != 4 or previous.shape != current.shape:
        raise UserInputError(
            f"two_frame_clip: expected two frames [B, 3, H, W] of one shape, got {list(current.shape)} and "
            f"{list(previous.shape)}"
        )
    return torch.stack([previous, current], dim=2)  # (B, 3, 2, H, W)


def build_world_encoder(config: WorldEncoderConfig) -> WorldEncoder:
    """Build the frozen world encoder a config describes.

    Raises:
        UserInputError: kind='vjepa2_1' without weights (copper_probe.models.pretrained
            finds the released file), or any loading error of the weights/module.
    """
    if config.kind == "vjepa2_1":
        if config.weights is None:
            raise UserInputError(
                f"world encoder kind='vjepa2_1' needs weights=PATH to {VJEPA_CHECKPOINT_NAME}; "
                "copper_probe.models.pretrained.find_world_encoder locates the release's copy"
            )
        backbone: nn.Module = load_vjepa2_1(config.weights, config.vjepa, config.checkpoint_key)
    elif config.kind == "pixels":
        backbone = PixelPatchEncoder(config.patch_size, config.pixel_projection, config.out_dim, config.seed,
                                     config.pixel_position_dims, config.pixel_pool)
    else:
        backbone = _build_user_module(config)
    return WorldEncoder(config, backbone)


def pixel_world_encoder(cfg: Any, seed: int, reason: str | None = None) -> tuple[WorldEncoderConfig, dict[str, Any]]:
    """The pixel-patch world source for a policy config: a fixed orthogonal projection to its world
    width, or (``cfg.world_pixel_pool`` > 0) the patches' pooled cells.

    Returns the encoder's config and the record extraction and ``verify`` write for it
    (``reason``, when given, says why the pixel source was chosen).
    """
    pool = int(cfg.world_pixel_pool)
    projection = "pool" if pool else "orthogonal"
    wcfg = WorldEncoderConfig(kind="pixels", pixel_projection=projection, out_dim=cfg.world_dim, seed=int(seed),
                              pixel_position_dims=cfg.world_position_dims, patch_size=cfg.image_patch_size,
                              pixel_pool=pool)  # fmt: skip
    record: dict[str, Any] = {"kind": "pixels", "projection": projection, "out_dim": cfg.world_dim, "seed": int(seed),
                              "patch_size": cfg.image_patch_size}  # fmt: skip
    if pool:
        record["pool"] = pool
    if reason is not None:
        record["reason"] = reason
    if cfg.world_position_dims:
        record["position_dims"] = cfg.world_position_dims
    return wcfg, record
