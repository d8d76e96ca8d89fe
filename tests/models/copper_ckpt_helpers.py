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


# A stand-in for the released package: the toolkit's own modules behind the released
# constructor keywords and call signatures. It checks verify's plumbing (keywords,
# strict weight transfer, the attention capture), not parity: with offset 0 the
# differences must be 0. It saves the inputs it receives under ``root/dump``.
STAND_IN_CCL = '''
import torch
from torch import nn
from copper_probe.models.compactor import Compactor, ReadBlock
from copper_probe.models.config import ViewSpec, get_preset

DUMP = @DUMP@
OFFSET = @OFFSET@


def _cfg(kw):
    views = tuple(ViewSpec(f"v{i}", 16 * h, 16 * w) for i, (h, w) in enumerate(kw["per_view_grid_sizes"]))
    return get_preset("tiny-robotwin").replace(
        views=views, world_dim=kw["input_dim"], compact_dim=kw["output_dim"], compact_depth=kw["depth"],
        compact_heads=kw["num_heads"], compact_head_dim=kw["head_dim"], compact_mlp_ratio=int(kw["mlp_ratio"]),
        text_dim=kw["conditioning_dim"], band_rows=kw["spatial_band_rows"], band_cols=kw["spatial_band_cols"],
        view_layout={"horizontal": "horizontal", "robotwin_tshape": "tshape"}[kw["view_rope_layout"]])


class _Block(ReadBlock):
    def forward(self, query_tokens, *, key_tokens, value_tokens, attn_bias=None, return_attn=False):
        q, attn = super().forward(query_tokens, key_tokens, value_tokens, attn_bias, return_attn)
        return (q, attn) if return_attn else q


class CompactControlLatent(Compactor):
    def __init__(self, **kw):
        cfg = _cfg(kw)
        assert kw["num_tokens"] == cfg.num_queries
        super().__init__(cfg)
        self.conditioning_read_blocks = nn.ModuleList(
            _Block(cfg.compact_dim, cfg.compact_heads, cfg.compact_head_dim, cfg.compact_mlp_ratio, cfg.eps)
            for _ in range(cfg.compact_depth))

    def forward(self, tokens, conditioning_context=None, conditioning_mask=None):
        torch.save({"tokens": tokens, "context": conditioning_context, "mask": conditioning_mask},
                   DUMP + "/compactor.pt")
        x = self.conditioning_patch_proj(tokens)
        m = self.conditioning_motivation_proj(conditioning_context)
        bias = torch.zeros(conditioning_mask.shape, dtype=x.dtype).masked_fill(~conditioning_mask, float("-inf"))
        c, _ = self.conditioning_patch_to_motivation(x, m, m, bias[:, None, None])
        keys = self.conditioning_key_mlp(torch.cat([x, c, x * c], dim=-1))
        values = self.conditioning_value_proj(x)
        q = self.queries(x.dtype, x.device).expand(x.shape[0], -1, -1)
        for block in self.conditioning_read_blocks:
            q = block(q, key_tokens=keys, value_tokens=values, attn_bias=self.band_bias(x.dtype, x.device))
        return self.norm_output(q) + OFFSET
'''
STAND_IN_CSM = '''
import torch
from copper_probe.models.config import ViewSpec, get_preset
from copper_probe.models.sampler import GridSampler

DUMP = @DUMP@
DROP_LAST = @DROP_LAST@


class AbstractConditionedGridSampler(GridSampler):
    def __init__(self, **kw):
        views = tuple(ViewSpec(f"v{i}", 16 * h, 16 * w) for i, (h, w) in enumerate(kw["per_view_grid_sizes"]))
        base = get_preset("tiny-robotwin")
        super().__init__(base.replace(views=views, hidden_dim=kw["hidden_dim"], sampler_tokens=kw["num_tokens"],
                                      sampler_global_canvas=kw["global_canvas"]))

    def forward(self, spatial_tokens):
        torch.save({"patches": spatial_tokens}, DUMP + "/sampler.pt")
        out = super().forward(spatial_tokens)
        tokens = out.tokens[:, :-1] if DROP_LAST else out.tokens
        return tokens, out.coords
'''


def write_reference(root: Path, offset: float = 0.0, drop_last: bool = False) -> Path:
    """A stand-in released checkout at ``root``; it saves its inputs under ``root/dump``."""
    modules = root / "wan_va" / "modules"
    modules.mkdir(parents=True)
    (root / "dump").mkdir()
    (root / "wan_va" / "__init__.py").write_text("")
    (modules / "__init__.py").write_text("")
    dump = repr(str(root / "dump"))
    (modules / "compact_control_latent.py").write_text(
        STAND_IN_CCL.replace("@DUMP@", dump).replace("@OFFSET@", repr(offset))
    )
    (modules / "compact_semantic_mot_model.py").write_text(
        STAND_IN_CSM.replace("@DUMP@", dump).replace("@DROP_LAST@", repr(drop_last))
    )
    return root


def forget_reference() -> None:
    """Drop the stand-in ``wan_va`` package from ``sys.modules`` so later tests do not see it."""
    import sys

    for name in [m for m in sys.modules if m == "wan_va" or m.startswith("wan_va.")]:
        del sys.modules[name]
