"""train --relative-actions: chunks stored as offsets from the state they start from, and evaluation's inverse."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from copper_probe.cli import main
from copper_probe.errors import UserInputError
from copper_probe.models.processor import (
    check_normalization,
    chunk_from_relative,
    chunk_to_relative,
    relative_dims,
)
from copper_probe.training.trainer import TrainConfig, train

SIZES = (("cam_high", 64, 80), ("cam_left_wrist", 32, 48), ("cam_right_wrist", 32, 48))
ARM = (0, 1, 2, 3)


@pytest.fixture(scope="module")
def sim_ds(tmp_path_factory) -> Path:
    from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset

    root = tmp_path_factory.mktemp("relative") / "ds"
    cfg = SimulateConfig(("lift_cube", "touch_green"), 2, seed=5, frames=24, image_sizes=SIZES)
    write_simulated_dataset(root, cfg, video=False, progress=False)
    return root


def _cfg(**kw) -> TrainConfig:
    base = {"steps": 4, "batch_size": 4, "checkpoint_every": 2, "log_every": 2, "holdout_per_task": 1, "warmup": 1,
            "relative_actions": ARM}  # fmt: skip
    base.update(kw)
    return TrainConfig(**base)


def test_offsets_in_closed_form_and_the_round_trip():
    chunk = np.array([[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]])  # one chunk of two actions, three channels
    state = np.array([[10.0, 20.0, 30.0]])
    rel = chunk_to_relative(chunk, state, (0, 2))
    np.testing.assert_array_equal(rel, [[[-9.0, 2.0, -27.0], [-6.0, 5.0, -24.0]]])  # channel 1 stays absolute
    np.testing.assert_array_equal(chunk_from_relative(rel, state, (0, 2)), chunk)
    np.testing.assert_array_equal(chunk_to_relative(chunk, state, ()), chunk)  # absolute: a copy, unchanged
    assert chunk_to_relative(chunk, state, ()) is not chunk
    f32 = chunk.astype(np.float32)
    assert chunk_from_relative(f32, state, (0,)).dtype == np.float32
    assert relative_dims({"relative_to_state": [0, 2]}) == (0, 2) and relative_dims({}) == () == relative_dims(None)


def test_training_data_holds_offsets_from_each_chunk_s_first_state(sim_ds):
    from copper_probe.data.cameras import map_cameras
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.training.data import chunk_indices, load_training_data
    from copper_probe.training.trainer import dataset_cameras, model_config

    ds = open_dataset(sim_ds)
    cfg = model_config(ds, dataset_cameras(ds), TrainConfig()).with_variant("no_world")
    keys = map_cameras(list(ds.cameras), [v.key for v in cfg.views])
    data = load_training_data(ds, cfg, keys, [0, 1], None, relative=ARM)
    entry = data.normalization["action"]
    assert entry["relative_to_state"] == list(ARM)
    # Recomputed independently: a_{t+k} - s_t on the arm channels, the gripper absolute, z-scored over every entry.
    offsets = []
    for e in (0, 1):
        table = ds.table(e, ["observation.state", "action"])
        a, s = table["action"], table["observation.state"]
        c = a[chunk_indices(len(a), cfg.action_horizon)].astype(np.float64)  # (T, H, A)
        c[..., :4] -= s[:, None, :4]
        offsets.append(c)
    offsets = np.concatenate(offsets)
    np.testing.assert_allclose(entry["center"], offsets.reshape(-1, 5).mean(0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(entry["scale"], offsets.reshape(-1, 5).std(0), rtol=1e-12)
    physical = data.chunks.double().numpy() * np.array(entry["scale"]) + np.array(entry["center"])
    np.testing.assert_allclose(physical, offsets, rtol=0, atol=1e-6)
    # Held-out episodes take the training statistics, relative channels included.
    held = load_training_data(ds, cfg, keys, [2], None, normalization=data.normalization)
    assert held.normalization is data.normalization
    table = ds.table(2, ["observation.state", "action"])
    first = (table["action"][:cfg.action_horizon] - np.r_[table["observation.state"][0, :4], 0.0])
    first = np.concatenate([first, np.repeat(first[-1:], cfg.action_horizon - len(first), 0)])
    np.testing.assert_allclose(held.chunks[0].double().numpy() * entry["scale"] + entry["center"], first,
                               rtol=0, atol=1e-6)  # fmt: skip
    with pytest.raises(UserInputError, match=r"channels \[5\] are outside the 5 action and 5 state channels"):
        load_training_data(ds, cfg, keys, [0], None, relative=(0, 5))


def test_relative_runs_are_recorded_resume_exactly_and_act_in_absolute_targets(sim_ds, tmp_path):
    from copper_probe.data.sim.env import make_env
    from copper_probe.training.evaluate import EvalConfig, PolicyRunner, chunk_error

    whole = train(sim_ds, tmp_path / "whole", _cfg())
    assert tuple(whole["train_config"]["relative_actions"]) == ARM
    recorded = json.loads((tmp_path / "whole" / "training.json").read_text())
    assert recorded["train_config"]["relative_actions"] == list(ARM)
    norm = json.loads((tmp_path / "whole" / "config.json").read_text())["normalization"]
    assert norm["action"]["relative_to_state"] == list(ARM) and "relative_to_state" not in norm["proprio"]
    train(sim_ds, tmp_path / "parts", _cfg(), stop_after=3)
    train(sim_ds, tmp_path / "parts", _cfg())
    for name in ("model.safetensors", "config.json", "training.json"):
        assert (tmp_path / "whole" / name).read_bytes() == (tmp_path / "parts" / name).read_bytes()
    # The same run trained on absolute targets differs: the flag changes what is learnt.
    train(sim_ds, tmp_path / "absolute", _cfg(relative_actions=()))
    assert (tmp_path / "absolute" / "model.safetensors").read_bytes() != (tmp_path / "whole" / "model.safetensors").read_bytes()

    runner = PolicyRunner(tmp_path / "whole")
    assert runner.relative == ARM
    env = make_env("lift_cube", "robotwin", 3, image_sizes=dict((c, (h, w)) for c, h, w in SIZES))
    try:
        obs = env.render()
        state = env.state()[None].astype(np.float32)
        images = {f"observation.images.{c}": obs[c][None] for c in obs}
        actions, normalised = runner.act(images, state, env.instruction, seed=0)
    finally:
        env.close()
    entry = norm["action"]
    stored = normalised.astype(np.float64) * entry["scale"] + entry["center"]  # what the decoder wrote, offsets
    np.testing.assert_allclose(actions[..., :4], stored[..., :4] + state[:, None, :4], rtol=0, atol=1e-5)
    np.testing.assert_allclose(actions[..., 4], stored[..., 4], rtol=0, atol=1e-6)  # the gripper stays absolute
    # The held-out error compares in the stored form: its mean reference recomputed from the offsets.
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.training.data import chunk_indices

    res = chunk_error(runner, sim_ds, EvalConfig(chunk_stride=6))
    ds = open_dataset(sim_ds)
    for e, got, hold in zip(res["episodes"], res["mean"]["per_episode"], res["hold_state"]["per_episode"], strict=True):
        table = ds.table(e, ["observation.state", "action"])
        a, s = table["action"].astype(np.float64), table["observation.state"].astype(np.float64)
        ids = np.arange(0, len(a), 6)
        c = a[chunk_indices(len(a), 32)[ids]]
        c[..., :4] -= s[ids, None, :4]
        truth = (c - entry["center"]) / entry["scale"]
        assert got == pytest.approx(float(np.mean(truth**2)), rel=1e-5)
        held = np.repeat(s[ids, None, :], 32, axis=1)
        held[..., :4] = 0.0  # holding the state is a zero offset
        assert hold == pytest.approx(float(np.mean(((held - entry["center"]) / entry["scale"] - truth) ** 2)), rel=1e-5)


def test_bad_relative_channels_are_refused_in_one_line(sim_ds, tmp_path, capsys):
    with pytest.raises(UserInputError, match=r"--relative-actions must name distinct channel indices >= 0"):
        TrainConfig(relative_actions=(0, 0))
    with pytest.raises(UserInputError, match=r"--relative-actions must name distinct channel indices >= 0"):
        TrainConfig(relative_actions=(-1,))
    assert TrainConfig(relative_actions=[1, 0]).relative_actions == (1, 0)
    for flag, expected in (("x", "expected comma-separated integers, got 'x'"),
                           ("0,9", "channels [9] are outside the 5 action and 5 state channels")):  # fmt: skip
        out = tmp_path / f"c{flag}"
        assert main(["train", str(sim_ds), "--out", str(out), "--relative-actions", flag, "--steps", "1"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and expected in err, err
        assert not out.exists()


@pytest.mark.parametrize(
    ("norm", "expected"),
    [
        ({"proprio": {"mode": "z-score", "center": [0.0], "scale": [1.0], "relative_to_state": [0]}}, "on the action entry only"),
        ({"action": {"mode": "z-score", "center": [0.0, 0.0], "scale": [1.0, 1.0], "relative_to_state": [2]}}, r"in 0\.\.1"),
        ({"action": {"mode": "z-score", "center": [0.0, 0.0], "scale": [1.0, 1.0], "relative_to_state": [1, 1]}}, "distinct"),
        ({"action": {"mode": "z-score", "center": [0.0], "scale": [1.0], "relative_to_state": "0"}}, "is '0'"),
    ],
)
def test_stored_relative_channels_are_checked(norm, expected):
    with pytest.raises(UserInputError, match=expected):
        check_normalization(norm)
    good = {"action": {"mode": "z-score", "center": [0.0, 0.0], "scale": [1.0, 1.0], "relative_to_state": [1]}}
    assert check_normalization(good) == good


def test_a_run_from_before_the_setting_existed_resumes_unless_it_is_used(sim_ds, tmp_path):
    """state.json written before ``relative_actions`` was a setting: the run resumes at the default and gives the
    uninterrupted run's files; asking it for relative actions is refused as other settings."""
    plain = {"relative_actions": ()}
    train(sim_ds, tmp_path / "whole", _cfg(**plain))
    train(sim_ds, tmp_path / "old", _cfg(**plain), stop_after=3)
    state = tmp_path / "old" / "resume" / "state.json"
    meta = json.loads(state.read_text())
    del meta["identity"]["train_config"]["relative_actions"]
    state.write_text(json.dumps(meta))
    with pytest.raises(UserInputError, match=r"holds a run with other settings \(train_config differ\)"):
        train(sim_ds, tmp_path / "old", _cfg())
    train(sim_ds, tmp_path / "old", _cfg(**plain))
    for name in ("model.safetensors", "config.json", "training.json"):
        assert (tmp_path / "whole" / name).read_bytes() == (tmp_path / "old" / name).read_bytes()
