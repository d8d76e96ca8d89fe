"""copper-probe evaluate: held-out chunk error against independent references, closed-loop rollouts."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from copper_probe.cli import main
from copper_probe.errors import UserInputError
from copper_probe.training.evaluate import (
    EvalConfig,
    PolicyRunner,
    chunk_error,
    closed_loop,
    evaluate_many,
)
from copper_probe.training.trainer import TrainConfig, train

SIZES = (("cam_high", 64, 80), ("cam_left_wrist", 32, 48), ("cam_right_wrist", 32, 48))


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, Path]:
    from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset

    root = tmp_path_factory.mktemp("eval")
    ds = root / "ds"
    write_simulated_dataset(ds, SimulateConfig(("lift_cube", "touch_green"), 2, seed=9, frames=20, image_sizes=SIZES),
                            video=False, progress=False)  # fmt: skip
    train(ds, root / "ckpt", TrainConfig(steps=2, batch_size=4, holdout_per_task=1, log_every=1))
    return root / "ckpt", ds


def test_chunk_error_and_its_references(trained):
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.training.data import chunk_indices

    ckpt, ds_root = trained
    runner = PolicyRunner(ckpt)
    res = chunk_error(runner, None, EvalConfig(chunk_stride=5))
    held = runner.record["heldout_episodes"]
    assert res["episodes"] == held and res["policy"]["n"] == len(held) == 2
    # The mean reference recomputed independently from the dataset and the stored statistics.
    ds = open_dataset(ds_root)
    norm = json.loads((ckpt / "config.json").read_text())["normalization"]["action"]
    c, s = np.array(norm["center"]), np.array(norm["scale"])
    for e, got in zip(held, res["mean"]["per_episode"], strict=True):
        a = (ds.table(e, ["action"])["action"] - c) / s
        truth = a[chunk_indices(20, 32)[0:20:5]]
        assert got == pytest.approx(float(np.mean(truth**2)), rel=1e-6)
    assert all(v > 0 for v in res["policy"]["per_episode"])
    # Same seed, same numbers.
    assert chunk_error(runner, None, EvalConfig(chunk_stride=5)) == res


def test_closed_loop_runs_fixed_scenes(trained):
    from copper_probe.data.sim.generate import episode_seed

    runner = PolicyRunner(trained[0])
    cfg = EvalConfig(rollouts=1, max_frames=10, execute=4, scene_seed=123)
    res = closed_loop(runner, cfg)
    assert res["layout"] == "robotwin" and res["rollouts"] == 2
    for task, entry in res["tasks"].items():
        (run,) = entry["runs"]
        assert run["seed"] == episode_seed(123, task, 0)
        assert 1 <= run["frames"] <= 10 and run["chunks"] == -(-run["frames"] // 4)
        assert entry["rate"] == float(run["success"])
    assert closed_loop(runner, cfg) == res


@pytest.mark.parametrize("task", ["push_red_left", "lift_cube", "stack_red_on_blue", "touch_green"])
def test_the_harness_lets_the_scripted_expert_succeed(task):
    """A known answer for the rollout loop: the expert, replanning every frame through it, succeeds."""
    from copper_probe.data.sim.env import make_env
    from copper_probe.data.sim.expert import expert
    from copper_probe.training.evaluate import rollout

    sizes = {c: (h, w) for c, h, w in SIZES}
    with make_env(task, "robotwin", 77, image_sizes=sizes) as env:
        policy = expert(env)
        run = rollout(env, lambda images, state, instruction, seed: (policy.act()[None, None], None),
                      EvalConfig(execute=1, max_frames=96))  # fmt: skip
    assert run["success"] and run["frames"] == run["chunks"] <= 96


def test_cli_prints_the_table_and_writes_json(trained, tmp_path, capsys):
    out = tmp_path / "e.json"
    assert main(["evaluate", str(trained[0]), "--rollouts", "1", "--max-frames", "6", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "chunk MSE (held-out)" in printed and "lift_cube" in printed and printed.count("full") == 1
    doc = json.loads(out.read_text())
    assert set(doc["variants"]["full"]) == {"checkpoint", "steps", "chunk_error", "closed_loop"}
    assert doc["config"]["rollouts"] == 1


def test_bad_inputs(trained, tmp_path, capsys):
    from copper_probe.training.init import init_checkpoint

    plain = init_checkpoint("tiny-robotwin", tmp_path / "plain", seed=0)
    with pytest.raises(UserInputError, match="has no training.json; evaluate takes checkpoints written by"):
        PolicyRunner(plain)
    (plain / "training.json").write_text('{"train_config": {"variant": "full"}}')
    with pytest.raises(UserInputError, match=r"training.json lacks steps_done, instructions; evaluate reads the record"):
        PolicyRunner(plain)
    (plain / "training.json").write_text("{not json")
    with pytest.raises(UserInputError, match=r"training.json is not JSON \("):
        PolicyRunner(plain)
    with pytest.raises(UserInputError, match="--execute must be >= 1"):
        EvalConfig(execute=0)
    assert main(["evaluate", str(tmp_path / "missing")]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    assert evaluate_many([trained[0]], EvalConfig(rollouts=0))["variants"]["full"].get("closed_loop") is None


def test_rollouts_need_a_simulated_task_and_layout(trained):
    from types import SimpleNamespace

    runner = PolicyRunner(trained[0])
    real_data = SimpleNamespace(path=runner.path, variant="full", cfg=runner.cfg,
                                record={**runner.record, "instructions": ["fold the towel"]})  # fmt: skip
    with pytest.raises(UserInputError, match="was not trained on simulated tasks"):
        closed_loop(real_data, EvalConfig(rollouts=1))
    other_cams = SimpleNamespace(path=runner.path, variant="full", record=runner.record,
                                 cfg=runner.cfg.replace(views=runner.cfg.views[:2]))  # fmt: skip
    with pytest.raises(UserInputError, match=r"views \['cam_high', 'cam_left_wrist'\] match no simulated camera layout"):
        closed_loop(other_cams, EvalConfig(rollouts=1))
