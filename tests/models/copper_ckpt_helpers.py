"""Helpers for the model tests: tiny synthetic checkpoints in the released payload layout."""

from __future__ import annotations

from pathlib import Path

import torch

from copper_probe.models.checkpoint import write_released
from copper_probe.models.config import PolicyConfig, get_preset
from copper_probe.models.policy import CopperPolicy

# A released-style model_config for the tiny presets: the released field names with
# the tiny values, plus training switches the reader must ignore.
TINY_RELEASED_CONFIG = {
    "tiny-robotwin": {
        "action_per_frame": 8,
        "future_blocks": 4,
        "future_pool_size": 1,
        "future_semantic_steps": 4,
        "view_rope_layout": "robotwin_tshape",
        "grid_sampler_global_canvas": True,
        "current_spatial_mode": "sampled",
        "enable_compact_future": True,
        "use_gradient_checkpointing": False,
        "dataset_path": "",
    },
    "tiny-libero": {
        "action_per_frame": 2,
        "future_blocks": 16,
        "future_pool_size": 2,
        "view_rope_layout": "horizontal",
        "grid_sampler_global_canvas": False,
        "current_spatial_mode": "sampled",
        "enable_compact_future": True,
    },
}


def seeded_policy(cfg: PolicyConfig, seed: int, spread: bool = True) -> CopperPolicy:
    """A policy with seeded weights; ``spread`` also randomises norm gains/biases and embeddings.

    Default inits leave LayerNorm/RMSNorm at (1, 0) and zero embeddings, which would
    hide a wrong norm or a missing embedding term; the spread makes every tensor count.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = CopperPolicy(cfg)
        if spread:
            gen = torch.Generator().manual_seed(seed + 1)
            with torch.no_grad():
                for name, p in model.named_parameters():
                    if p.ndim <= 1 or "embed" in name or "query_content" in name:
                        p.add_(0.1 * torch.randn(p.shape, generator=gen))
    return model.eval()


def write_tiny_released(path: Path, preset: str = "tiny-robotwin", seed: int = 0, dtype: torch.dtype = torch.float32,
                        dit_aliases: bool = True, normalization: dict | None = None,
                        state: dict[str, torch.Tensor] | None = None) -> tuple[Path, CopperPolicy]:  # fmt: skip
    """Write ``policy.pt`` with the released payload keys (state_dict, model_config, config_overrides, step)."""
    cfg = get_preset(preset)
    model = seeded_policy(cfg, seed)
    tensors = state if state is not None else {k: v.to(dtype) for k, v in model.state_dict().items()}
    model_config = dict(TINY_RELEASED_CONFIG[preset])
    overrides = {"checkpoint_normalization": normalization} if normalization is not None else {}
    write_released(path, tensors, model_config, overrides, step=1234, dit_aliases=dit_aliases)
    return path, model


def tiny_inputs(cfg: PolicyConfig, batch: int = 2, seed: int = 0) -> dict[str, object]:
    """Seeded views in [-1, 1], world tokens, text embeddings and a mask with padding."""
    gen = torch.Generator().manual_seed(seed)
    views = [torch.rand(batch, 3, v.height, v.width, generator=gen) * 2 - 1 for v in cfg.views]
    world = torch.randn(batch, cfg.num_patches, cfg.world_dim, generator=gen)
    text = torch.randn(batch, cfg.text_max_tokens, cfg.text_dim, generator=gen)
    lengths = torch.tensor([cfg.text_max_tokens - (i % cfg.text_max_tokens) for i in range(batch)])
    mask = torch.arange(cfg.text_max_tokens)[None] < lengths[:, None]
    return {"views": views, "world_tokens": world, "text": text * mask[..., None], "text_mask": mask}
