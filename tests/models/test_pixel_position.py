"""The pixel world source's fixed position code, the comparator width, and the future tokens' RoPE frames."""

from __future__ import annotations

import math

import pytest
import torch

from copper_probe.errors import UserInputError
from copper_probe.models.config import PolicyConfig, tiny_preset
from copper_probe.models.world_encoder import (
    PixelPatchEncoder,
    WorldEncoderConfig,
    build_world_encoder,
)


def test_position_code_known_values_and_layout():
    enc = PixelPatchEncoder(16, "orthogonal", out_dim=24, seed=0, position_dims=8)
    code = enc.position_code(2, 3)  # 2 rows, 3 cols; 2 frequencies
    assert code.shape == (6, 8)
    u0 = 0.25  # row 0 centre
    w2 = (2 + 0.5) / 3  # col 2 centre
    patch = 0 * 3 + 2  # row 0, col 2
    want = [math.sin(math.pi * u0), math.sin(2 * math.pi * u0), math.cos(math.pi * u0), math.cos(2 * math.pi * u0),
            math.sin(math.pi * w2), math.sin(2 * math.pi * w2), math.cos(math.pi * w2), math.cos(2 * math.pi * w2)]
    assert torch.allclose(code[patch], torch.tensor(want), atol=1e-6)
    x = torch.rand(2, 3, 1, 32, 48) * 2 - 1
    out = enc(x)
    plain = PixelPatchEncoder(16, "orthogonal", out_dim=16, seed=0)
    assert out.shape == (2, 6, 24)
    assert torch.equal(out[..., :16], plain(x))  # the projected part is the same map, 16 channels wide
    assert torch.equal(out[0, :, 16:], code) and torch.equal(out[1, :, 16:], code)


def test_world_encoder_config_checks_position_dims():
    cfg = WorldEncoderConfig(kind="pixels", pixel_projection="orthogonal", out_dim=32, pixel_position_dims=8)
    enc = build_world_encoder(cfg)
    assert enc(torch.zeros(1, 3, 1, 16, 32)).shape == (1, 2, 32)
    for kwargs, message in [({"pixel_position_dims": 6}, "multiple of 4"), ({"pixel_position_dims": 32}, "out_dim >"),
                            ({"pixel_projection": "none", "out_dim": None}, "pixel_projection='orthogonal'")]:
        base = {"kind": "pixels", "pixel_projection": "orthogonal", "out_dim": 32, "pixel_position_dims": 8, **kwargs}
        with pytest.raises(UserInputError, match=message):
            WorldEncoderConfig(**base)


def test_new_fields_are_left_out_at_their_defaults():
    cfg = tiny_preset("robotwin")
    d = cfg.to_dict()
    assert "world_position_dims" not in d and "compact_comparator_dim" not in d
    set_ = cfg.replace(world_position_dims=16, compact_comparator_dim=64)
    assert PolicyConfig.from_dict(set_.to_dict()) == set_
    assert PolicyConfig.from_dict(d) == cfg
    with pytest.raises(ValueError, match="compact_comparator_dim"):
        cfg.replace(compact_comparator_dim=0)


def test_comparator_width():
    from copper_probe.models.compactor import Compactor

    cfg = tiny_preset("robotwin")
    assert Compactor(cfg).conditioning_key_mlp[0].weight.shape[0] == 1536  # the release's max(4d, 1536)
    assert Compactor(cfg.replace(compact_comparator_dim=64)).conditioning_key_mlp[0].weight.shape[0] == 64


def test_future_tokens_sit_at_frames_a_to_n_a():
    from copper_probe.models.flow import TokenLayout
    from copper_probe.models.policy import decoder_layout

    for kind in ("robotwin", "libero"):
        cfg = tiny_preset(kind)
        lay = decoder_layout(cfg)
        a, n = cfg.action_per_frame, cfg.num_future_steps
        assert lay.frames == tuple(a * k for k in range(1, n + 1))
        default = TokenLayout(action_dim=lay.action_dim, z_positions=lay.z_positions, num_future_steps=n,
                              action_per_frame=a, horizon=lay.horizon, num_v=lay.num_v)  # fmt: skip
        assert default.frames == lay.frames
