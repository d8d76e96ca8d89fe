"""Data aggregation: the replanning expert labels any state, `simulate --policy` lets a checkpoint
drive while it labels, and `train --init` goes on from a checkpoint on the grown dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from copper_probe.cli import main
from copper_probe.data.sim.env import make_env
from copper_probe.data.sim.expert import ReplanningExpert
from copper_probe.data.sim.generate import (
    SimulateConfig,
    driven_episode,
    episode_seed,
    write_simulated_dataset,
)
from copper_probe.data.sim.recipe import dataset_fingerprint, regenerate
from copper_probe.errors import UserInputError
from copper_probe.io.features import file_sha256
from copper_probe.training.evaluate import PolicyDriver
from copper_probe.training.trainer import TrainConfig, init_settings, train

TASKS = ("push_red_left", "lift_cube", "stack_red_on_blue", "touch_green")
SIZES = (("cam_high", 64, 80), ("cam_left_wrist", 32, 48), ("cam_right_wrist", 32, 48))


def _drive(task: str, seed: int, jump: float = 0.0, frames: int = 96) -> bool:
    """The replanning expert drives the loop from its own labels; every 8th command is knocked by
    a seeded offset of sd ``jump`` (m), as a policy's errors would leave the arm."""
    with make_env(task, "robotwin", seed) as env:
        labeller = ReplanningExpert(env)
        rng = np.random.default_rng(seed)
        command = env.state().astype(np.float64)
        for t in range(frames):
            command = labeller.act(command).astype(np.float64)
            if jump and t % 8 == 0 and rng.random() < 0.5:
                command[:3] += rng.normal(0.0, jump, 3) * (1.0, 1.0, 0.5)
            env.step(command)
            if env.success():
                return True
    return False


@pytest.mark.parametrize("task", TASKS)
def test_the_replanning_expert_completes_every_task_and_recovers_from_knocks(task):
    assert all(_drive(task, episode_seed(1000, task, i)) for i in range(3))
    # Knocked 2 cm (sd) off its command every 16 frames on average, it still gets there.
    assert sum(_drive(task, episode_seed(1000, task, i), jump=0.02) for i in range(4)) >= 3


def test_the_replanning_expert_steps_at_the_experts_speed_toward_the_phase_goal():
    with make_env("lift_cube", "robotwin", 3) as env:
        labeller = ReplanningExpert(env)
        start = env.state().astype(np.float64)
        assert labeller.phase(start) == "above object"
        label = labeller.act(start).astype(np.float64)
        cube = env.body_position("cube")
        step = label[:3] - start[:3]
        goal = np.array([cube[0], cube[1], 0.10]) - start[:3]
        assert np.linalg.norm(step) == pytest.approx(labeller._speed, rel=1e-5)
        np.testing.assert_allclose(step / np.linalg.norm(step), goal / np.linalg.norm(goal), atol=1e-5)
        # At the grasp pose with open fingers and the yaw aligned it closes; once it holds the cube it lifts.
        at = np.array([cube[0], cube[1], 0.018, label[3], 0.04])
        from copper_probe.data.sim.expert import _grasp_yaw

        at[3] = _grasp_yaw(env, "cube")
        assert labeller.phase(at) == "close"
        assert labeller.act(at)[4] == pytest.approx(0.04 - 0.008, abs=1e-6)


class _Hold:
    """A fake policy: every chunk holds the state it is given; records what it was asked."""

    def __init__(self) -> None:
        self.calls: list[tuple[int, str, tuple[int, ...]]] = []

    def __call__(self, images, state, instruction, seed):
        self.calls.append((seed, instruction, tuple(images["observation.images.cam_high"].shape)))
        return np.repeat(state[:, None, :], 5, axis=1)


def test_a_driven_episode_records_the_replanning_experts_labels_of_the_states_the_driver_reached():
    hold = _Hold()
    sizes = {c: (h, w) for c, h, w in SIZES}
    ep = driven_episode("touch_green", "robotwin", 11, hold, frames=12, image_sizes=sizes, execute=4)
    assert [c[0] for c in hold.calls] == [11, 12, 13]  # one decode per 4 frames, seeds = episode seed + chunk
    assert hold.calls[0][2] == (1, 64, 80, 3) and ep.driver == "policy" and not ep.success
    # The arm held still, so every label is the expert's first step from (about) the start state.
    with make_env("touch_green", "robotwin", 11, image_sizes=sizes) as env:
        first = ReplanningExpert(env).act(env.state().astype(np.float64))
    states, actions = ep.episode["observation.state"], ep.episode["action"]
    np.testing.assert_allclose(actions[0], first, atol=1e-6)
    assert np.abs(states - states[0]).max() < 2e-3
    assert np.abs(actions - first).max() < 2e-3 and actions.shape == (12, 5)


def test_a_driven_episode_refuses_a_chunk_of_the_wrong_shape():
    with pytest.raises(UserInputError, match=r"returned actions of shape \[1, 4\], expected \[1, H, 5\]"):
        driven_episode("touch_green", "robotwin", 1, lambda images, state, instruction, seed: np.zeros((1, 4)),
                       frames=2)  # fmt: skip


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("dagger")
    ds = root / "ds"
    write_simulated_dataset(ds, SimulateConfig(("lift_cube", "touch_green"), 2, seed=9, frames=16, image_sizes=SIZES),
                            video=False, progress=False)  # fmt: skip
    train(ds, root / "ckpt", TrainConfig(steps=2, batch_size=4, holdout_per_task=1, log_every=1))
    return root / "ckpt", ds


def _policy_cfg(ckpt: Path, m: int = 1) -> SimulateConfig:
    return SimulateConfig(("lift_cube", "touch_green"), 2, seed=9, frames=16, image_sizes=SIZES, policy=str(ckpt),
                          policy_sha256=file_sha256(ckpt / "model.safetensors"), policy_episodes_per_task=m)  # fmt: skip


def test_simulate_with_a_policy_appends_its_episodes_on_new_scenes_the_same_for_any_workers(trained, tmp_path):
    ckpt, plain = trained
    cfg = _policy_cfg(ckpt)
    one = write_simulated_dataset(tmp_path / "a", cfg, video=False, progress=False, driver=PolicyDriver(ckpt))
    two = write_simulated_dataset(tmp_path / "b", cfg, video=False, progress=False, driver=PolicyDriver(ckpt),
                                  workers=2)  # fmt: skip
    assert dataset_fingerprint(tmp_path / "a") == dataset_fingerprint(tmp_path / "b") and one == two
    eps = one["episodes"]
    assert [e["driver"] for e in eps] == ["expert"] * 4 + ["policy"] * 2
    assert [e["seed"] for e in eps[4:]] == [episode_seed(9, "lift_cube", 2), episode_seed(9, "touch_green", 2)]
    assert all("policy_success" in e and "expert_success" not in e for e in eps[4:])
    assert one["config"]["policy_sha256"] == file_sha256(ckpt / "model.safetensors")
    # The expert's episodes are those of the dataset made without the policy, byte for byte.
    from copper_probe.data.lerobot import open_dataset

    a, p = open_dataset(tmp_path / "a"), open_dataset(plain)
    for e in range(4):
        np.testing.assert_array_equal(a.table(e, ["action"])["action"], p.table(e, ["action"])["action"])
    # The recipe names the policy; remaking it without one says what to do instead.
    with pytest.raises(UserInputError, match=r"policy-driven episodes per task .* but no policy was given; make the "):
        regenerate({"recipe": {"simulate": json.loads((tmp_path / "a" / "simulation.json").read_text())["config"],
                               "storage": {"video": False}, "command": "x"}, "fingerprint": "0"}, tmp_path / "c")  # fmt: skip


def test_policy_settings_are_checked_in_one_line():
    with pytest.raises(UserInputError, match=r"policy episodes per task: expected an integer >= 0, got -1; pass e.g."):
        SimulateConfig(("touch_green",), 1, policy="x", policy_episodes_per_task=-1)
    with pytest.raises(UserInputError, match=r"policy execute: expected an integer from 1 to 64, got 65"):
        SimulateConfig(("touch_green",), 1, policy="x", policy_episodes_per_task=1, policy_execute=65)


def test_simulate_cli_with_a_policy_and_its_errors(trained, tmp_path, capsys):
    ckpt, _ = trained
    sizes = [a for c, h, w in SIZES for a in ("--image-size", f"{c}={h}x{w}")]
    common = ["--tasks", "touch_green", "--episodes-per-task", "1", "--frames", "8", "--image", *sizes]
    assert main(["simulate", str(tmp_path / "d"), *common, "--policy", str(ckpt), "--policy-episodes-per-task", "1"]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["episodes"] == 2 and line["expert_successes"] in (0, 1) and line["policy_successes"] == 0
    cases = [
        (["--policy", str(ckpt)], "--policy and --policy-episodes-per-task go together"),
        (["--policy-episodes-per-task", "2"], "--policy and --policy-episodes-per-task go together"),
        (["--policy", str(tmp_path / "nothing"), "--policy-episodes-per-task", "1"], "has no training.json"),
        (["--policy", str(ckpt), "--policy-episodes-per-task", "1", "--image-size", "cam_high=48x64"],
         r"sees observation.images.cam_high=64x80, .* but the dataset asked for has observation.images.cam_high=48x64"),
        (["--policy", str(ckpt), "--policy-episodes-per-task", "1", "--policy-execute", "0"],
         "policy execute: expected an integer from 1 to 64, got 0"),
    ]
    for extra, message in cases:
        out = tmp_path / "bad"
        assert main(["simulate", str(out), *common, *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and __import__("re").search(message, err), err
        assert not out.exists()


def test_train_init_starts_from_the_checkpoints_weights_and_checks_it_is_the_same_model(trained, tmp_path):
    from safetensors.torch import load_file

    ckpt, ds = trained
    # A near-zero learning rate: after one step the weights are still the checkpoint's, whatever the seed.
    cfg = TrainConfig(steps=1, batch_size=4, holdout_per_task=1, log_every=1, lr=1e-12, seed=5, **init_settings(ckpt))
    record = train(ds, tmp_path / "go_on", cfg, init=ckpt)
    assert record["train_config"]["init_sha256"] == file_sha256(ckpt / "model.safetensors")
    theirs, ours = load_file(str(ckpt / "model.safetensors")), load_file(str(tmp_path / "go_on" / "model.safetensors"))
    assert set(theirs) == set(ours)
    assert max(float((theirs[k].double() - ours[k].double()).abs().max()) for k in theirs if theirs[k].numel()) < 1e-6
    fresh = train(ds, tmp_path / "fresh", TrainConfig(steps=1, batch_size=4, holdout_per_task=1, log_every=1, lr=1e-12,
                                                      seed=5))  # fmt: skip
    plain = load_file(str(tmp_path / "fresh" / "model.safetensors"))  # the seeded start is another one
    assert max(float((theirs[k].double() - plain[k].double()).abs().max()) for k in theirs if theirs[k].numel()) > 1e-3
    assert fresh["train_config"]["init_sha256"] is None
    with pytest.raises(UserInputError, match=r"--init .* is another model \(.*\); start from a checkpoint trained with"):
        train(ds, tmp_path / "other", TrainConfig(steps=1, batch_size=4, holdout_per_task=1, variant="no_world",
                                                  **init_settings(ckpt)), init=ckpt)  # fmt: skip
    with pytest.raises(UserInputError, match=r"--init .*: its model.safetensors has SHA-256 .*, the settings say"):
        train(ds, tmp_path / "sha", TrainConfig(steps=1, batch_size=4, holdout_per_task=1, init_sha256="0" * 64),
              init=ckpt)  # fmt: skip
    with pytest.raises(UserInputError, match=r"--init .*: expected a checkpoint folder written by `copper-probe train`"):
        init_settings(tmp_path / "nothing")
