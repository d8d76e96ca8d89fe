"""The policy's key tree (REFERENCE.md section 3) and the extraction function."""

from __future__ import annotations

import pytest
import torch
from copper_ckpt_helpers import seeded_policy, tiny_inputs

from copper_probe.errors import UserInputError
from copper_probe.models.config import get_preset, tiny_preset
from copper_probe.models.policy import TASK_PARTS, CopperPolicy, build_on_meta

# Released file sizes (bytes) and the unique parameter counts of the section 3 tree.
FILE_BYTES = {"libero": 4_056_018_675, "robotwin": 4_056_161_265}
PARAMS = {"libero": 2_027_519_389, "robotwin": 2_027_590_852}
TENSORS = {"libero": 2324, "robotwin": 2322}

# Representative keys and shapes, written out from REFERENCE.md section 3 (A, P, V, K, T filled in).
COMMON = {
    "compactor.resampler.layers.0.0.weight": (384,),
    "compactor.resampler.layers.3.1.q.weight": (384, 384),
    "compactor.resampler.layers.3.1.k.weight": (384, 1024),
    "compactor.resampler.layers.3.1.v.weight": (384, 1024),
    "compactor.resampler.layers.3.1.o.weight": (384, 384),
    "compactor.resampler.layers.2.1.norm_q.weight": (384,),
    "compactor.resampler.layers.1.3.net.0.weight": (1536, 384),
    "compactor.resampler.layers.1.3.net.3.weight": (384, 1536),
    "compactor.query_type_embed.weight": (3, 384),
    "compactor.norm_output.weight": (384,),
    "compactor.conditioning_patch_proj.weight": (384, 1024),
    "compactor.conditioning_motivation_proj.weight": (384, 4096),
    "compactor.conditioning_patch_to_motivation.k.weight": (384, 384),
    "compactor.conditioning_patch_to_motivation.norm_k.weight": (384,),
    "compactor.conditioning_key_mlp.0.weight": (1536, 1152),
    "compactor.conditioning_key_mlp.2.weight": (384, 1536),
    "compactor.conditioning_value_proj.weight": (384, 384),
    "compactor.conditioning_read_blocks.3.norm_q.bias": (384,),
    "compactor.conditioning_read_blocks.3.read_attn.q.weight": (384, 384),
    "compactor.conditioning_read_blocks.3.read_attn.norm_k.weight": (384,),
    "compactor.conditioning_read_blocks.0.norm_ffn.weight": (384,),
    "compactor.conditioning_read_blocks.0.ffn.net.0.weight": (1536, 384),
    "compactor.conditioning_read_blocks.0.ffn.net.3.weight": (384, 1536),
    "compactor_ema.conditioning_read_blocks.3.ffn.net.3.bias": (384,),
    "compact_anchor_proj.weight": (1280, 384),
    "compact_future_in.weight": (1280, 384),
    "compact_future_head.weight": (384, 1280),
    "current_spatial_dino_encoder.imagenet_mean": (1, 3, 1, 1),
    "current_spatial_dino_encoder.imagenet_std": (1, 3, 1, 1),
    "current_spatial_dino_encoder.model.embeddings.cls_token": (1, 1, 1024),
    "current_spatial_dino_encoder.model.embeddings.mask_token": (1, 1024),
    "current_spatial_dino_encoder.model.embeddings.register_tokens": (1, 4, 1024),
    "current_spatial_dino_encoder.model.embeddings.position_embeddings": (1, 1370, 1024),
    "current_spatial_dino_encoder.model.embeddings.patch_embeddings.projection.weight": (1024, 3, 14, 14),
    "current_spatial_dino_encoder.model.encoder.layer.23.attention.attention.query.weight": (1024, 1024),
    "current_spatial_dino_encoder.model.encoder.layer.0.attention.attention.key.bias": (1024,),
    "current_spatial_dino_encoder.model.encoder.layer.5.attention.attention.value.weight": (1024, 1024),
    "current_spatial_dino_encoder.model.encoder.layer.5.attention.output.dense.weight": (1024, 1024),
    "current_spatial_dino_encoder.model.encoder.layer.5.layer_scale1.lambda1": (1024,),
    "current_spatial_dino_encoder.model.encoder.layer.5.mlp.fc1.weight": (4096, 1024),
    "current_spatial_dino_encoder.model.encoder.layer.5.mlp.fc2.weight": (1024, 4096),
    "current_spatial_dino_encoder.model.layernorm.weight": (1024,),
    "abstract_grid_sampler.coord_head.0.weight": (512, 1024),
    "abstract_grid_sampler.sampled_visual_proj.weight": (1280, 1024),
    "abstract_grid_sampler.coord_encoder.0.weight": (256, 2),
    "abstract_grid_sampler.coord_encoder.2.weight": (1280, 256),
    "mot.experts.video.blocks.29.self_attn.q.weight": (1280, 1280),
    "mot.experts.video.blocks.0.cross_attn.norm_k.weight": (1280,),
    "mot.experts.video.blocks.0.ffn.net.0.weight": (5973, 1280),
    "mot.experts.action.blocks.0.ffn.net.0.weight": (5120, 1280),
    "mot.experts.action.blocks.7.modulation": (1, 6, 1280),
    "video_context_proj.0.weight": (1280, 4096),
    "action_context_proj.2.weight": (1280, 1280),
    "video_time_mlp.2.weight": (7680, 1280),
    "action_time_mlp.0.weight": (1280, 1280),
    "action_type_embed": (1, 1, 1280),
    "_dino_spatial_mean": (0,),
    "_dino_spatial_scale": (),
}
PER_PRESET = {
    "libero": {
        "compactor.query_content": (1, 28, 384),
        "compactor.query_view_embed.weight": (2, 384),
        "compact_hidden_query_embed": (1, 28, 1280),
        "abstract_grid_sampler.coord_head.2.weight": (32, 512),
        "abstract_grid_sampler.view_type_embed_for_coord.weight": (2, 1024),
        "abstract_grid_sampler.view_type_embed_for_token.weight": (2, 1280),
        "action_in.weight": (1280, 7),
        "action_head.weight": (7, 1280),
        "context_proprio_in.weight": (4096, 8),
    },
    "robotwin": {
        "compactor.query_content": (1, 36, 384),
        "compactor.query_view_embed.weight": (3, 384),
        "compact_hidden_query_embed": (1, 36, 1280),
        "abstract_grid_sampler.coord_head.2.weight": (64, 512),
        "action_in.weight": (1280, 14),
        "action_head.weight": (14, 1280),
        "context_proprio_in.weight": (4096, 14),
    },
}
ABSENT = ("frozen_anchor_proj", "token_type_embed", "register_slot_embed", "view_embed", "vjepa_encoder",
          "compact_dino_encoder", "full_spatial_token_encoder", "action_proprio_in", "dit.",
          "compactor.view_embed", "compactor.pos_embed", "compactor.resampler.queries",
          "compactor.conditioning_patch_score", "abstract_grid_sampler.coord_heads")  # fmt: skip


@pytest.mark.parametrize("name", ["libero", "robotwin"])
def test_full_preset_key_tree_on_meta(name):
    model = build_on_meta(get_preset(name))
    sd = model.state_dict()
    shapes = {k: tuple(v.shape) for k, v in sd.items()}
    expected = {**COMMON, **PER_PRESET[name]}
    wrong = {k: (shapes.get(k), v) for k, v in expected.items() if shapes.get(k) != v}
    assert not wrong
    assert not [k for k in shapes for a in ABSENT if k.startswith(a)]
    assert len(sd) == TENSORS[name]
    assert all(v.device.type == "meta" for v in sd.values())
    assert sum(1 for k in sd if k.startswith("mot.")) == 1500
    assert sum(1 for k in sd if k.startswith("compactor.")) == sum(1 for k in sd if k.startswith("compactor_ema."))
    has_view_embeds = "abstract_grid_sampler.view_type_embed_for_coord.weight" in sd
    assert has_view_embeds == (name == "libero")


@pytest.mark.parametrize("name", ["libero", "robotwin"])
def test_unique_parameter_count_fits_the_released_file(name):
    model = build_on_meta(get_preset(name))
    params = sum(p.numel() for p in model.parameters())
    buffers = sum(b.numel() for b in model.buffers())
    print(f"{name}: {params:,} parameters + {buffers} buffer elements; x2 bytes = {2 * (params + buffers):,} "
          f"vs file {FILE_BYTES[name]:,}")  # fmt: skip
    assert params == PARAMS[name]
    assert buffers == 7
    gap = FILE_BYTES[name] - 2 * (params + buffers)
    assert 0 < gap < 1_000_000  # the zip container and pickled config


def test_dino_parameter_count_is_dinov2_large():
    model = build_on_meta(get_preset("robotwin"), ["current_spatial_dino_encoder"])
    assert sum(p.numel() for p in model.current_spatial_dino_encoder.parameters()) == 304_372_736
    assert model.built_parts == ("current_spatial_dino_encoder",)
    assert model.mot is None and model.compactor is None


def test_variants_drop_their_modules():
    cfg = get_preset("tiny-robotwin")
    keys = {v: {k.split(".")[0] for k in build_on_meta(cfg.with_variant(v)).state_dict()}
            for v in ("no_future", "no_vision", "no_world")}  # fmt: skip
    assert not keys["no_future"] & {"compactor_ema", "compact_future_in", "compact_future_head"}
    assert "compactor" in keys["no_future"]
    assert not keys["no_vision"] & {"current_spatial_dino_encoder", "abstract_grid_sampler"}
    assert not keys["no_world"] & {"compactor", "compactor_ema", "compact_anchor_proj"}
    assert "mot" in keys["no_world"]


@pytest.fixture(scope="module")
def tiny():
    cfg = tiny_preset("robotwin")
    return cfg, seeded_policy(cfg, seed=7), tiny_inputs(cfg, batch=2, seed=1)


def test_encode_returns_the_documented_shapes(tiny):
    cfg, model, inputs = tiny
    enc = model.encode(**inputs)
    b, k, n = 2, cfg.num_queries, cfg.num_patches
    assert enc.z.shape == (b, k, cfg.compact_dim)
    assert enc.v.shape == (b, cfg.num_current_tokens, cfg.hidden_dim)
    assert enc.attn.shape == (b, cfg.compact_heads, k, n)
    assert enc.source_keys.shape == (b, n, cfg.hidden_dim)
    assert enc.coords.shape == (b, cfg.sampler_tokens, 2)
    assert enc.anchor.shape == (b, k + cfg.num_current_tokens, cfg.hidden_dim)


def test_encode_composes_the_modules(tiny):
    _cfg, model, inputs = tiny
    enc = model.encode(**inputs)
    with torch.no_grad():
        z, _ = model.compactor(inputs["world_tokens"], inputs["text"], inputs["text_mask"], return_attn=True)
        patches = model.current_spatial_dino_encoder(inputs["views"])
        sampled = model.abstract_grid_sampler(patches)
        z_proj = model.compact_anchor_proj(z) + model.compact_hidden_query_embed
    assert torch.equal(enc.z, z)
    assert torch.equal(enc.v, sampled.tokens)
    assert torch.equal(enc.anchor, torch.cat([z_proj, sampled.tokens], dim=1))
    enc_no_attn = model.encode(**inputs, return_attn=False)
    assert enc_no_attn.attn is None
    assert (enc_no_attn.z - enc.z).abs().max() < 1e-6


def test_world_tokens_are_normalised_when_the_checkpoint_has_a_mean():
    cfg = tiny_preset("robotwin").replace(dino_spatial_mean_dim=32)
    model = seeded_policy(cfg, seed=2)
    inputs = tiny_inputs(cfg, seed=3)
    with torch.no_grad():
        model._dino_spatial_mean.copy_(torch.linspace(-1, 1, 32))
        model._dino_spatial_scale.fill_(2.5)
        enc = model.encode(**inputs)
        s = (inputs["world_tokens"] - model._dino_spatial_mean) / 2.5
        z, _ = model.compactor(s, inputs["text"], inputs["text_mask"], return_attn=True)
    assert torch.equal(enc.z, z)


def test_variant_without_vision_gives_no_v():
    cfg = tiny_preset("libero").with_variant("no_vision")
    model = seeded_policy(cfg, seed=1)
    enc = model.encode(**{**tiny_inputs(cfg), "views": None})
    assert enc.v is None and enc.z is not None and enc.anchor.shape[1] == cfg.num_queries


def test_encode_errors(tiny):
    cfg, model, inputs = tiny
    with pytest.raises(UserInputError, match="needs the world-encoder tokens"):
        model.encode(**{**inputs, "world_tokens": None})
    with pytest.raises(UserInputError, match="needs the camera views"):
        model.encode(**{**inputs, "views": None})
    with pytest.raises(UserInputError, match="got 2 camera views"):
        model.encode(**{**inputs, "views": inputs["views"][:2]})
    with pytest.raises(UserInputError, match="needs the task text"):
        model.encode(**{**inputs, "text": None})
    partial = CopperPolicy(cfg, parts=["compactor"])
    with pytest.raises(UserInputError, match="were not loaded"):
        partial.encode(**inputs)
    with pytest.raises(UserInputError, match="unknown policy parts"):
        CopperPolicy(cfg, parts=["decoder"])
    assert "mot" not in TASK_PARTS["extract"]


def test_z_rope_positions_follow_the_view_origins():
    from copper_probe.models.policy import z_rope_positions

    pos = z_rope_positions(get_preset("robotwin"))
    assert len(pos) == 36
    assert pos[:8] == tuple((2 * s, 0) for s in range(8))  # top view H slots
    assert pos[8:18] == tuple((0, 2 * s) for s in range(10))  # top view V slots
    assert pos[18:22] == ((16, 0), (18, 0), (20, 0), (22, 0))  # left wrist H slots
    assert pos[-5:] == tuple((16, 10 + 2 * s) for s in range(5))  # right wrist V slots


def test_encoded_tokens_drive_the_action_decoder(tiny):
    from copper_probe.models.flow import (
        ActionDecoderParts,
        FlowActionDecoder,
        FlowConfig,
    )
    from copper_probe.models.policy import decoder_layout

    cfg, model, inputs = tiny
    enc = model.encode(**inputs)
    decoder = FlowActionDecoder(ActionDecoderParts.from_policy(model), decoder_layout(cfg),
                                FlowConfig(num_steps=cfg.flow_steps))  # fmt: skip
    state = torch.zeros(2, cfg.proprio_dim)
    a = decoder.sample(enc.z, enc.v, inputs["text"], inputs["text_mask"], state, seed=0)
    b = decoder.sample(enc.z, enc.v, inputs["text"], inputs["text_mask"], state, seed=0)
    assert a.actions.shape == (2, cfg.action_horizon, cfg.action_dim)
    assert torch.equal(a.actions, b.actions) and torch.isfinite(a.actions).all()
