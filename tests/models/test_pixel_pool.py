"""The pooled pixel world source: each patch as the means of its pixel cells, plus the position code."""

from __future__ import annotations

import pytest
import torch

from copper_probe.cli.train import world_pool_settings
from copper_probe.errors import UserInputError
from copper_probe.models.config import PolicyConfig, tiny_preset
from copper_probe.models.world_encoder import (
    PixelPatchEncoder,
    WorldEncoderConfig,
    build_world_encoder,
    pixel_world_encoder,
)
from copper_probe.training.trainer import TrainConfig, model_config, world_record


def test_pooled_patch_is_its_cell_means_in_channel_row_col_order():
    # Pixel value = 1000 c + 100 r + col, so every cell mean is known in closed form.
    c, r, w = torch.meshgrid(torch.arange(3.0), torch.arange(16.0), torch.arange(32.0), indexing="ij")
    frame = 1000 * c + 100 * r + w
    enc = PixelPatchEncoder(16, "pool", out_dim=3 * 4 * 4 + 8, position_dims=8, pool=4)
    out = enc(frame[None, :, None])  # (1, 2 patches, 56)
    assert out.shape == (1, 2, 56)
    for patch in range(2):
        for ch in range(3):
            for cr in range(4):
                for cc in range(4):
                    want = 1000 * ch + 100 * (4 * cr + 1.5) + (16 * patch + 4 * cc + 1.5)
                    assert out[0, patch, ch * 16 + cr * 4 + cc].item() == pytest.approx(want, abs=1e-3)
    assert torch.equal(out[0, :, 48:], enc.position_code(1, 2))


def test_pool_1_is_the_raw_patch_and_an_object_moves_linearly_inside_its_patch():
    x = torch.rand(2, 3, 1, 16, 32) * 2 - 1
    raw = PixelPatchEncoder(16, "none")(x)
    pooled = PixelPatchEncoder(16, "pool", out_dim=768, pool=1)(x)
    assert torch.equal(pooled, raw)
    # A one-pixel dot at column k of the patch: the pooled cells' column-weighted sum recovers k's cell exactly.
    enc = PixelPatchEncoder(16, "pool", out_dim=3 * 8 * 8, pool=2)
    centres = torch.arange(8.0) * 2 + 0.5
    for k in range(16):
        img = torch.zeros(1, 3, 1, 16, 16)
        img[0, 0, 0, 5, k] = 4.0
        cells = enc(img)[0, 0, :64].reshape(8, 8)  # red channel, (cell row, cell col)
        assert float((cells.sum(0) * centres).sum() / cells.sum()) == pytest.approx(2 * (k // 2) + 0.5)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"pixel_pool": 0}, r"pixel_pool \(> 0\) goes with pixel_projection='pool'"),
        ({"pixel_pool": 3}, r"pixel_pool=3 must divide patch_size=16"),
        ({"out_dim": 100}, r"out_dim must be 200 for pixel_pool=2 .*192 cell means \+ 8 position channels\), got 100"),
        ({"pixel_pool": -1}, r"pixel_pool must be an int >= 0, got -1"),
    ],
)
def test_pool_config_errors(kwargs, message):
    base = {"kind": "pixels", "pixel_projection": "pool", "pixel_pool": 2, "out_dim": 200, "pixel_position_dims": 8}
    with pytest.raises(UserInputError, match=message):
        WorldEncoderConfig(**{**base, **kwargs})
    with pytest.raises(UserInputError, match=r"goes with pixel_projection='pool' and only with it"):
        WorldEncoderConfig(kind="pixels", pixel_projection="orthogonal", out_dim=32, pixel_pool=2)


def test_policy_config_pool_round_trips_and_is_left_out_at_zero():
    cfg = tiny_preset("robotwin")
    assert "world_pixel_pool" not in cfg.to_dict()
    pooled = cfg.replace(world_encoder="pixels", world_dim=3 * 8 * 8 + 32, world_position_dims=32, world_pixel_pool=2)
    assert PolicyConfig.from_dict(pooled.to_dict()) == pooled
    wcfg, record = pixel_world_encoder(pooled, seed=0)
    assert (wcfg.pixel_projection, wcfg.pixel_pool, wcfg.token_dim) == ("pool", 2, 224)
    assert record["projection"] == "pool" and record["pool"] == 2
    assert build_world_encoder(wcfg)(torch.zeros(1, 3, 1, 16, 32)).shape == (1, 2, 224)
    with pytest.raises(UserInputError, match=r"world_dim = 3·\(patch/pool\)² \+ position dims = 224, got .*world_dim=128"):
        pooled.replace(world_dim=128)
    with pytest.raises(UserInputError, match=r"world_pixel_pool=-2 must be an integer >= 0"):
        cfg.replace(world_pixel_pool=-2)


def test_train_config_pool_and_the_cli_width():
    assert world_pool_settings(0) == {}
    assert world_pool_settings(2) == {"world_pool": 2, "world_dim": 224}
    assert world_pool_settings(4) == {"world_pool": 4, "world_dim": 80}
    tcfg = TrainConfig(**world_pool_settings(2))
    with pytest.raises(UserInputError, match=r"--world-pool 2 makes tokens of 3·8² cell means \+ 32 position channels = 224; set world_dim=224 \(got 128; the CLI sets it\)"):
        TrainConfig(world_pool=2)
    with pytest.raises(UserInputError, match=r"--world-pool must be 0 or a divisor of the 16-pixel patch \(2, 4, 8\), got 3"):
        TrainConfig(world_pool=3)

    class _DS:
        action_shape, state_shape = (5,), (5,)

    cams = [("observation.images.cam_high", 32, 48), ("observation.images.cam_left_wrist", 16, 32),
            ("observation.images.cam_right_wrist", 16, 32)]
    cfg = model_config(_DS(), cams, tcfg)
    assert (cfg.world_pixel_pool, cfg.world_dim) == (2, 224)
    assert world_record(cfg)["projection"] == "pool" and world_record(cfg)["pool"] == 2
    assert world_record(model_config(_DS(), cams, TrainConfig()))["projection"] == "orthogonal"


def test_train_cli_rejects_a_bad_pool_in_one_line(tmp_path, capsys):
    from copper_probe.cli import main

    code = main(["train", str(tmp_path), "--out", str(tmp_path / "o"), "--world-pool", "3"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--world-pool must be 0 or a divisor" in err[0]
