"""The current-frame DINOv2-with-registers encoder: released key names, preprocessing, token drop."""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F

from copper_probe.errors import UserInputError
from copper_probe.models.config import tiny_preset
from copper_probe.models.dino import IMAGENET_MEAN, IMAGENET_STD, CurrentFrameEncoder


@pytest.fixture(scope="module")
def encoder():
    torch.manual_seed(0)
    return CurrentFrameEncoder(tiny_preset("robotwin")).eval()


def test_state_dict_uses_the_released_names(encoder):
    keys = set(encoder.state_dict())
    assert "model.encoder.layer.0.attention.attention.query.weight" in keys
    assert "model.encoder.layer.1.attention.attention.value.bias" in keys
    assert "model.encoder.layer.1.attention.output.dense.weight" in keys
    assert "model.embeddings.register_tokens" in keys and "model.layernorm.bias" in keys
    assert not [k for k in keys if "q_proj" in k or "o_proj" in k]
    assert encoder.state_dict()["imagenet_mean"].shape == (1, 3, 1, 1)


def test_released_names_load_back_exactly(encoder):
    torch.manual_seed(1)
    other = CurrentFrameEncoder(tiny_preset("robotwin")).eval()
    other.load_state_dict(encoder.state_dict(), strict=True)
    for (k, a), (_, b) in zip(encoder.state_dict().items(), other.state_dict().items(), strict=True):
        assert torch.equal(a, b), k


def test_preprocessing_and_token_drop(encoder):
    cfg = encoder.cfg
    gen = torch.Generator().manual_seed(4)
    views = [torch.rand(2, 3, v.height, v.width, generator=gen) * 2 - 1 for v in cfg.views]
    with torch.no_grad():
        out = encoder(views)
        expected = []
        for v, (h, w) in zip(views, cfg.dino_image_sizes, strict=True):
            x = F.interpolate(v, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
            mean, std = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
            x = ((x + 1) / 2 - mean) / std
            seq = encoder.model(pixel_values=x).last_hidden_state
            assert seq.shape[1] == 1 + 4 + (h // 14) * (w // 14)
            expected.append(seq[:, 5:])
    assert out.shape == (2, cfg.num_patches, cfg.dino.hidden_size)
    assert torch.allclose(out, torch.cat(expected, dim=1), atol=1e-6)


def test_batched_views_equal_per_view_path():
    cfg = tiny_preset("libero")
    torch.manual_seed(2)
    enc = CurrentFrameEncoder(cfg).eval()
    views = [torch.rand(3, 3, 64, 64) * 2 - 1 for _ in cfg.views]
    with torch.no_grad():
        batched = enc(views)
        enc.cfg = cfg.replace(dino_batched_views=False)
        separate = enc(views)
    assert cfg.dino_batched_views
    assert (batched - separate).abs().max() < 1e-5


def test_bf16_encoder_runs_on_cpu(encoder):
    enc = copy.deepcopy(encoder).to(torch.bfloat16)
    views = [torch.rand(1, 3, v.height + 16, v.width + 16) * 2 - 1 for v in enc.cfg.views]  # forces a resize
    with torch.no_grad():
        out = enc(views)
        ref = encoder(views)
    assert out.dtype == torch.bfloat16
    assert (out.float() - ref).abs().max() < 0.1 * ref.abs().max()


def test_bad_views_are_errors(encoder):
    with pytest.raises(UserInputError, match="got 1 camera views"):
        encoder([torch.zeros(1, 3, 64, 64)])
    with pytest.raises(UserInputError, match="expected \\[1, 3, H, W\\]"):
        encoder([torch.zeros(1, 3, 64, 64), torch.zeros(1, 4, 32, 32), torch.zeros(1, 3, 32, 32)])
