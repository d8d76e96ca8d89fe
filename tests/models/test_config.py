"""Presets and derived sizes (REFERENCE.md section 2)."""

from __future__ import annotations

import json

import pytest

from copper_probe.errors import UserInputError
from copper_probe.models.config import (
    PRESETS,
    VARIANT_FLAGS,
    PolicyConfig,
    ViewSpec,
    get_preset,
    merge_released_config,
    tiny_preset,
)


def test_libero_derived_sizes():
    cfg = get_preset("libero")
    assert cfg.grids == ((14, 14), (14, 14))
    assert cfg.num_queries == 28 == 2 * (7 + 7)
    assert cfg.num_current_tokens == 32
    assert cfg.action_horizon == 32
    assert cfg.num_future_steps == 8
    assert cfg.canvas == (14, 28)
    assert cfg.view_origins == ((0, 0), (0, 14))
    assert cfg.num_patches == 392
    assert cfg.dino_image_sizes == ((196, 196), (196, 196))
    assert cfg.token_budget == 28 + 32 + 8 * 28 + 32


def test_robotwin_derived_sizes_and_244_token_budget():
    cfg = get_preset("robotwin")
    assert cfg.grids == ((16, 20), (8, 10), (8, 10))
    assert cfg.num_queries == 36 == 18 + 9 + 9
    assert cfg.num_current_tokens == 32
    assert cfg.num_future_steps == 4
    assert cfg.token_budget == 244 == 68 + 4 * 36 + 32
    assert cfg.canvas == (24, 20)
    assert cfg.view_origins == ((0, 0), (16, 0), (16, 10))
    assert cfg.num_patches == 320 + 80 + 80
    assert cfg.dino_image_sizes == ((224, 280), (112, 140), (112, 140))


def test_realrobot_is_robotwin_layout_with_20_flow_steps():
    cfg = get_preset("realrobot")
    assert [v.key for v in cfg.views] == ["observation.images.front", "observation.images.right",
                                          "observation.images.left"]  # fmt: skip
    assert cfg.flow_steps == 20 and get_preset("robotwin").flow_steps == 10
    assert cfg.token_budget == 244


def test_every_preset_round_trips_through_dict_and_json():
    for name in PRESETS:
        cfg = get_preset(name)
        assert PolicyConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_variants_set_the_flags_and_sizes():
    cfg = get_preset("robotwin")
    assert set(VARIANT_FLAGS) == {"full", "no_future", "no_vision", "no_future_no_vision", "no_world"}
    assert cfg.with_variant("no_world").num_queries == 0
    assert cfg.with_variant("no_vision").num_current_tokens == 0
    assert cfg.with_variant("no_future").num_future_steps == 0
    assert cfg.with_variant("no_future_no_vision").token_budget == 36 + 32
    with pytest.raises(ValueError, match="needs \\(use_world, use_future, use_vision\\)"):
        cfg.replace(variant="no_future")
    with pytest.raises(UserInputError, match="unknown variant"):
        cfg.with_variant("nope")


def test_tiny_presets_take_dataset_cameras():
    cfg = tiny_preset("libero", [("observation.images.front", 96, 128), ("observation.images.hand", 96, 128)],
                      action_dim=6, proprio_dim=9)  # fmt: skip
    assert cfg.preset == "tiny-libero"
    assert [v.key for v in cfg.views] == ["observation.images.front", "observation.images.hand"]
    assert cfg.grids == ((6, 8), (6, 8))
    assert cfg.num_queries == 2 * (3 + 4)
    assert (cfg.action_dim, cfg.proprio_dim) == (6, 9)
    assert cfg.dino_batched_views


def test_tiny_preset_errors():
    with pytest.raises(UserInputError, match="multiples of 16"):
        tiny_preset("libero", [("cam", 100, 64)])
    with pytest.raises(UserInputError, match="kind 'droid' is unknown"):
        tiny_preset("droid")
    with pytest.raises(UserInputError, match="at least 2 cameras"):
        tiny_preset("robotwin", [("cam", 64, 64)])
    with pytest.raises(UserInputError, match="unknown preset 'libero-xl'"):
        get_preset("libero-xl")


def test_invalid_configs_name_the_field():
    cfg = get_preset("tiny-libero")
    with pytest.raises(ValueError, match="compact_heads\\*compact_head_dim"):
        cfg.replace(compact_heads=3)
    with pytest.raises(ValueError, match="not a multiple of image_patch_size"):
        cfg.replace(views=(ViewSpec("a", 40, 64), ViewSpec("b", 64, 64)))
    with pytest.raises(ValueError, match="view_layout='grid'"):
        cfg.replace(view_layout="grid")
    with pytest.raises(ValueError, match="both False"):
        cfg.replace(variant="mine", use_world=False, use_future=False, use_vision=False)
    with pytest.raises(UserInputError, match="unknown fields \\['compact_dimm'\\]"):
        PolicyConfig.from_dict({**cfg.to_dict(), "compact_dimm": 3})


# The released inference/robotwin.json (the fields the reader maps), as published.
ROBOTWIN_JSON = {
    "action_per_frame": 8, "future_blocks": 4, "future_pool_size": 1, "future_semantic_steps": 4,
    "obs_cam_keys": ["observation.images.cam_high", "observation.images.cam_left_wrist",
                     "observation.images.cam_right_wrist"],
    "action_dim": 14, "text_emb_max_tokens": 128,
    "per_view_image_sizes": [[256, 320], [128, 160], [128, 160]], "proprio_dim": 14,
    "view_rope_layout": "robotwin_tshape", "grid_sampler_num_tokens": 32, "grid_sampler_global_canvas": True,
    "num_views": 3, "hidden_dim": None, "compact_dim": 384, "current_spatial_mode": "sampled",
    "enable_compact_future": True, "robotwin_current_view_resize_mode": "direct",
}  # fmt: skip


def test_released_config_merges_to_the_preset():
    preset = get_preset("robotwin")
    assert merge_released_config(preset, ROBOTWIN_JSON, {}) == preset


def test_overrides_merge_after_model_config():
    preset = get_preset("robotwin")
    cfg = merge_released_config(preset, ROBOTWIN_JSON, {"enable_compact_future": False, "action_dim": 12})
    assert cfg.variant == "no_future" and cfg.action_dim == 12
    cfg = merge_released_config(preset, {**ROBOTWIN_JSON, "current_spatial_mode": "off"}, {})
    assert cfg.variant == "no_vision"
    with pytest.raises(UserInputError, match="compact_mlp_ratio=4.5 must be a whole number"):
        merge_released_config(preset, {"compact_mlp_ratio": 4.5}, {})
    with pytest.raises(UserInputError, match="view_rope_layout='vertical'"):
        merge_released_config(preset, {"view_rope_layout": "vertical"}, {})
    with pytest.raises(UserInputError, match="3 camera keys but 2 image sizes"):
        merge_released_config(preset, {**ROBOTWIN_JSON, "per_view_image_sizes": [[256, 320], [128, 160]]}, {})
