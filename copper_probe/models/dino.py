"""The current-frame encoder: the policy's fine-tuned DINOv2 with registers.

It wraps ``transformers``' own ``Dinov2WithRegistersModel``, built from a fixed
config (never downloaded: the fine-tuned weights are in the policy checkpoint).
The release saved its state dict with an older ``transformers`` whose attention
keys were ``attention.attention.{query,key,value}`` and ``attention.output.dense``;
the hooks below translate to and from today's ``attention.{q,k,v,o}_proj`` so
``state_dict()`` speaks the release's names.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from copper_probe.errors import UserInputError
from copper_probe.models.config import PolicyConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# (released sub-key, transformers >= 5 sub-key) inside encoder.layer.{i}.
_KEY_RENAMES = (
    ("attention.attention.query.", "attention.q_proj."),
    ("attention.attention.key.", "attention.k_proj."),
    ("attention.attention.value.", "attention.v_proj."),
    ("attention.output.dense.", "attention.o_proj."),
)


def _rename(key: str, to_released: bool) -> str:
    for released, current in _KEY_RENAMES:
        src, dst = (current, released) if to_released else (released, current)
        if re.search(rf"encoder\.layer\.\d+\.{re.escape(src)}", key):
            return key.replace(src, dst, 1)
    return key


def _to_released_names(module: nn.Module, state_dict: dict[str, Any], prefix: str, local_metadata: Any) -> None:
    for key in [k for k in state_dict if k.startswith(prefix)]:
        new = _rename(key, to_released=True)
        if new != key:
            state_dict[new] = state_dict.pop(key)


def _from_released_names(module: nn.Module, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
    for key in [k for k in state_dict if k.startswith(prefix)]:
        new = _rename(key, to_released=False)
        if new != key:
            state_dict[new] = state_dict.pop(key)


def build_dino_model(cfg: PolicyConfig) -> nn.Module:
    """A randomly initialised ``Dinov2WithRegistersModel`` of ``cfg.dino``'s architecture."""
    from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    d = cfg.dino
    config = Dinov2WithRegistersConfig(
        hidden_size=d.hidden_size,
        num_hidden_layers=d.num_layers,
        num_attention_heads=d.num_heads,
        image_size=d.image_size,
        patch_size=d.patch_size,
        num_register_tokens=d.num_registers,
        mlp_ratio=d.mlp_ratio,
        qkv_bias=True,
        layer_norm_eps=d.layer_norm_eps,
        layerscale_value=1.0,
        interpolate_antialias=True,
        interpolate_offset=0.0,
        use_swiglu_ffn=False,
    )
    return Dinov2WithRegistersModel(config)


class CurrentFrameEncoder(nn.Module):
    """``current_spatial_dino_encoder``: views in [-1, 1] -> DINO patch tokens of every view."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.model = build_dino_model(cfg)
        self.model._register_state_dict_hook(_to_released_names)
        self.model.register_load_state_dict_pre_hook(_from_released_names)
        self.register_buffer("imagenet_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("imagenet_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

    def _encode(self, pixels: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """pixels [B,3,H,W] in [-1,1] -> patch tokens [B, gh*gw, C] (CLS and registers dropped)."""
        x = pixels.to(device=self.imagenet_mean.device, dtype=self.imagenet_mean.dtype)
        if tuple(x.shape[-2:]) != size:
            # CPU has no bf16/fp16 antialiased resize: resample the already-rounded pixels
            # in fp32 and round back, the closest match to the release's CUDA bf16 resize.
            low_cpu = x.device.type == "cpu" and x.dtype in (torch.bfloat16, torch.float16)
            y = F.interpolate(x.float() if low_cpu else x, size=size, mode="bilinear", align_corners=False,
                              antialias=True)  # fmt: skip
            x = y.to(x.dtype)
        x = (x * 0.5 + 0.5 - self.imagenet_mean) / self.imagenet_std
        seq = self.model(pixel_values=x).last_hidden_state  # (B, 1 + registers + gh*gw, C)
        return seq[:, 1 + self.cfg.dino.num_registers :]

    def forward(self, views: Sequence[torch.Tensor]) -> torch.Tensor:
        """views: one [B,3,H_v,W_v] tensor per camera, values in [-1, 1] -> [B, N, C].

        Each view is resized (bilinear, antialias) to (gh*14, gw*14) so its DINO grid
        equals its world-patch grid; N = sum of gh*gw in camera order.
        """
        cfg = self.cfg
        if len(views) != cfg.num_views:
            raise UserInputError(
                f"got {len(views)} camera views; the model expects {cfg.num_views} "
                f"({', '.join(v.key for v in cfg.views)}) in that order"
            )
        b = views[0].shape[0]
        for spec, v in zip(cfg.views, views, strict=True):
            if v.ndim != 4 or v.shape[0] != b or v.shape[1] != 3:
                raise UserInputError(
                    f"view {spec.key!r} has shape {tuple(v.shape)}; expected [{b}, 3, H, W] with values in [-1, 1]"
                )
        sizes = cfg.dino_image_sizes
        if cfg.dino_batched_views and len({tuple(v.shape[-2:]) for v in views}) == 1:
            # One stacked batch, as the LIBERO release runs it (it changes bf16 reductions).
            flat = torch.stack(list(views), dim=1).flatten(0, 1)  # (B*V, 3, H, W)
            tokens = self._encode(flat, sizes[0])  # (B*V, gh*gw, C)
            return tokens.reshape(b, -1, tokens.shape[-1])  # (B, V*gh*gw, C)
        return torch.cat([self._encode(v, s) for v, s in zip(views, sizes, strict=True)], dim=1)
