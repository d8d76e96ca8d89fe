"""Checkpoint I/O: the released payload layout, the toolkit format, convert, hashes and bad files."""

from __future__ import annotations

import json
import os
import pickle

import pytest
import torch
from copper_ckpt_helpers import tiny_inputs, write_tiny_released

from copper_probe.errors import UserInputError
from copper_probe.models.checkpoint import (
    checkpoint_hash,
    convert,
    infer_preset,
    load_policy,
    read_released,
    read_toolkit,
)
from copper_probe.models.config import get_preset

PRESET = "tiny-robotwin"


def _bits_equal(a: torch.Tensor, b: torch.Tensor) -> bool:
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    return torch.equal(a.reshape(-1).view(torch.uint8), b.reshape(-1).view(torch.uint8)) if a.numel() else True


@pytest.fixture(scope="module")
def released(tmp_path_factory):
    path = tmp_path_factory.mktemp("released") / "policy.pt"
    norm = {"action": {"mode": "z-score", "center": [0.0] * 14, "scale": [1.0] * 14},
            "proprio": {"mode": "z-score", "center": [0.1] * 14, "scale": [2.0] * 14, "clip": 5.0}}  # fmt: skip
    return write_tiny_released(path, PRESET, seed=3, normalization=norm)


def test_payload_has_the_released_structure(released):
    path, model = released
    payload = torch.load(path, weights_only=True)
    assert set(payload) == {"state_dict", "model_config", "config_overrides", "step"}
    sd = payload["state_dict"]
    mot = [k for k in sd if k.startswith("mot.")]
    assert len([k for k in sd if k.startswith("dit.")]) == len(mot) > 0
    raw = read_released(path)
    assert raw.dit_aliases and not any(k.startswith("dit.") for k in raw.tensors)
    assert set(raw.tensors) == set(model.state_dict())


def test_load_for_extraction_skips_the_mot_and_encodes_like_the_original(released):
    path, model = released
    loaded = load_policy(path, task="extract", preset=PRESET, need=("z", "v", "attn"))
    assert loaded.policy.mot is None and loaded.policy.compactor_ema is None
    assert loaded.policy.compactor is not None
    assert loaded.step == 1234
    assert loaded.normalization["proprio"]["clip"] == 5.0
    inputs = tiny_inputs(loaded.config, batch=2, seed=9)
    ours, ref = loaded.policy.encode(**inputs), model.encode(**inputs)
    for name in ("z", "v", "attn", "source_keys", "coords"):
        assert torch.equal(getattr(ours, name), getattr(ref, name)), name


def test_load_all_materialises_every_part(released):
    path, model = released
    loaded = load_policy(path, task="all", preset=PRESET)
    got = loaded.policy.state_dict()
    assert set(got) == set(model.state_dict())
    assert all(torch.equal(got[k], v) for k, v in model.state_dict().items())


def test_convert_round_trip_is_bit_exact_and_hashes_agree(released, tmp_path):
    path, _ = released
    folder = convert(path, tmp_path / "tk", preset=PRESET)
    back = convert(folder, tmp_path / "back.pt")
    a, b = torch.load(path, weights_only=True), torch.load(back, weights_only=True)
    assert set(a["state_dict"]) == set(b["state_dict"])
    assert all(_bits_equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    for entry in ("model_config", "config_overrides", "step"):
        assert a[entry] == b[entry]
    h = checkpoint_hash(path, PRESET)
    assert h == checkpoint_hash(folder) == checkpoint_hash(back, PRESET)
    assert json.loads((folder / "config.json").read_text())["content_hash"] == h
    again = convert(back, tmp_path / "tk2", preset=PRESET)
    assert (again / "model.safetensors").read_bytes() == (folder / "model.safetensors").read_bytes()
    assert (again / "config.json").read_text() == (folder / "config.json").read_text()


def test_bf16_payload_round_trips_exactly(tmp_path):
    path, _ = write_tiny_released(tmp_path / "bf16.pt", "tiny-libero", seed=1, dtype=torch.bfloat16)
    folder = convert(path, tmp_path / "tk", preset="tiny-libero")
    tk = read_toolkit(folder)
    raw = read_released(path)
    assert all(_bits_equal(raw.tensors[k], tk.tensors[k]) for k in raw.tensors)
    assert tk.tensors["compactor.query_content"].dtype == torch.bfloat16
    loaded = load_policy(folder, task="extract")
    assert loaded.policy.compactor.query_content.dtype == torch.bfloat16


def test_hash_changes_with_one_weight(released, tmp_path):
    path, model = released
    state = {k: v.clone() for k, v in model.state_dict().items()}
    state["compactor.norm_output.bias"][0] += 1.0
    other, _ = write_tiny_released(tmp_path / "other.pt", PRESET, seed=3, state=state,
                                   normalization=read_released(path).normalization)  # fmt: skip
    assert checkpoint_hash(other, PRESET) != checkpoint_hash(path, PRESET)


def test_released_config_preset_inference():
    assert infer_preset({"view_rope_layout": "robotwin_tshape"}) == "robotwin"
    assert infer_preset({"obs_cam_keys": ["observation.images.front", "observation.images.cam_high"]}) == "realrobot"
    assert infer_preset({}) == "libero"


class _Trap:
    """Unpickling this would create the file named in ``marker``."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_pickle_with_arbitrary_globals_does_not_execute(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"state_dict": {"a": torch.zeros(1)}, "model_config": _Trap(str(marker))}, evil)
    with pytest.raises(UserInputError, match="needs the Python global io.open, which safe loading refuses"):
        read_released(evil)
    assert not marker.exists()
    legacy = tmp_path / "legacy.pt"
    legacy.write_bytes(pickle.dumps({"state_dict": _Trap(str(marker))}, protocol=2))
    with pytest.raises(UserInputError, match="could not be read as a torch checkpoint"):
        read_released(legacy)
    assert not marker.exists()


def test_truncated_file_is_an_error(released, tmp_path):
    path, _ = released
    cut = tmp_path / "cut.pt"
    cut.write_bytes(path.read_bytes()[: os.path.getsize(path) // 2])
    with pytest.raises(UserInputError, match="truncated"):
        load_policy(cut, preset=PRESET)
    with pytest.raises(UserInputError, match="does not exist"):
        load_policy(tmp_path / "nothing.pt")


def test_wrong_preset_is_an_error(released):
    path, _ = released
    with pytest.raises(UserInputError, match="does not match a 'tiny-libero' model.*shape mismatches"):
        load_policy(path, preset="tiny-libero")
    with pytest.raises(UserInputError, match="unknown preset 'robotwin2'"):
        load_policy(path, preset="robotwin2")


def test_missing_unexpected_and_mismatched_keys_are_named(released, tmp_path):
    _, model = released
    base = model.state_dict()
    missing = {k: v for k, v in base.items() if k != "compactor.norm_output.weight"}
    p1, _ = write_tiny_released(tmp_path / "m.pt", PRESET, state=missing)
    with pytest.raises(UserInputError, match="1 missing \\(compactor.norm_output.weight\\)"):
        load_policy(p1, preset=PRESET)
    extra = {**base, "compactor.extra_head.weight": torch.zeros(2)}
    p2, _ = write_tiny_released(tmp_path / "u.pt", PRESET, state=extra)
    with pytest.raises(UserInputError, match="1 unexpected \\(compactor.extra_head.weight\\)"):
        load_policy(p2, preset=PRESET)
    shaped = {**base, "action_head.bias": torch.zeros(3)}
    p3, _ = write_tiny_released(tmp_path / "s.pt", PRESET, state=shaped)
    with pytest.raises(UserInputError, match="action_head.bias: file \\[3\\] vs model \\[14\\]"):
        load_policy(p3, preset=PRESET)


def test_dit_alias_that_differs_from_mot_is_an_error(released, tmp_path):
    _, model = released
    state = dict(model.state_dict())
    key = next(k for k in state if k.startswith("mot."))
    state["dit." + key[4:]] = state[key] + 1
    path, _ = write_tiny_released(tmp_path / "d.pt", PRESET, state=state, dit_aliases=False)
    with pytest.raises(UserInputError, match="different values"):
        read_released(path)


def test_checkpoint_without_the_needed_modules_is_an_error(tmp_path):
    from copper_probe.training.init import init_checkpoint

    folder = init_checkpoint("tiny-libero", tmp_path / "nv", seed=0, variant="no_vision")
    with pytest.raises(UserInputError, match="no current_spatial_dino_encoder, abstract_grid_sampler, which 'v' needs"):
        load_policy(folder, need=("v",))
    loaded = load_policy(folder, need=("z",))
    assert loaded.policy.current_spatial_dino_encoder is None
    with pytest.raises(UserInputError, match="'actions' needs the MoT"):
        load_policy(folder, need=("actions",))
    with pytest.raises(UserInputError, match="unknown task 'train'"):
        load_policy(folder, task="train")


def test_bad_normalization_and_toolkit_folders(tmp_path):
    bad = {"action": {"mode": "minmax", "center": [0], "scale": [1]}}
    path, _ = write_tiny_released(tmp_path / "n.pt", PRESET, normalization=bad)
    with pytest.raises(UserInputError, match="mode is 'minmax'"):
        read_released(path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserInputError, match="is not a toolkit checkpoint"):
        read_toolkit(tmp_path / "empty")
    folder = convert(write_tiny_released(tmp_path / "ok.pt", PRESET)[0], tmp_path / "tk", preset=PRESET)
    meta = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**meta, "format_version": 99}))
    with pytest.raises(UserInputError, match="format_version 99"):
        read_toolkit(folder)
    (folder / "config.json").write_text(json.dumps(meta))
    (folder / "model.safetensors").write_bytes(b"\x10\x00")
    with pytest.raises(UserInputError, match="not a readable safetensors file"):
        read_toolkit(folder)


def test_full_size_presets_resolve_from_released_config():
    from copper_probe.models.checkpoint import RawCheckpoint, resolve_config

    raw = RawCheckpoint(path=None, format="released", tensors={"_dino_spatial_mean": torch.zeros(1024)},
                        model_config={"view_rope_layout": "robotwin_tshape"}, config_overrides={}, step=None,
                        dit_aliases=True)  # fmt: skip
    cfg = resolve_config(raw)
    assert cfg == get_preset("robotwin").replace(dino_spatial_mean_dim=1024)


def test_integer_weights_are_refused_by_name(tmp_path):
    from safetensors.torch import load_file, save_file

    from copper_probe.models.checkpoint import load_policy
    from copper_probe.training.init import init_checkpoint

    ck = init_checkpoint("tiny-robotwin", tmp_path / "ck", seed=0)
    weights = load_file(str(ck / "model.safetensors"))
    save_file({k: (v.to(torch.int32) if v.is_floating_point() else v) for k, v in weights.items()},
              str(ck / "model.safetensors"))  # fmt: skip
    with pytest.raises(UserInputError, match=r"tensor '[\w.]+' is int32 where the model holds float32 \(and \d+ "
                                             r"more tensors\); weights must be floating point"):  # fmt: skip
        load_policy(ck)
