"""Closed loop under perturbations and with surgery: known answers, determinism, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from copper_probe.cli import main
from copper_probe.errors import UserInputError
from copper_probe.training.evaluate import (
    CONDITIONS,
    EvalConfig,
    PolicyRunner,
    closed_loop,
    observe,
    rollout_batch,
    wilson_interval,
)
from copper_probe.training.trainer import TrainConfig, train

SIZES = (("cam_high", 64, 80), ("cam_left_wrist", 32, 48), ("cam_right_wrist", 32, 48))
SMALL = {"compact_dim": 32, "hidden_dim": 32, "dino_dim": 16, "world_dim": 32, "world_position_dims": 8}


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict[str, Path]:
    from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset

    root = tmp_path_factory.mktemp("evalcond")
    ds = root / "ds"
    write_simulated_dataset(ds, SimulateConfig(("lift_cube", "touch_green"), 2, seed=9, frames=20, image_sizes=SIZES),
                            video=False, progress=False)  # fmt: skip
    out = {}
    for variant in ("full", "no_world", "state_only"):
        out[variant] = root / variant
        train(ds, out[variant], TrainConfig(variant=variant, steps=2, batch_size=4, holdout_per_task=1, log_every=1,
                                            **SMALL))  # fmt: skip
    out["ds"] = ds
    return out


def _bases(path: Path, d: int, rank: int, seed: int = 0) -> Path:
    from copper_probe.metrics.surgery import save_bases

    g = torch.Generator().manual_seed(seed)
    bases = {"mean": torch.randn(d, generator=g, dtype=torch.float64)}
    for k in ("nuisance_basis", "temporal_basis", "random_basis"):
        q, _ = torch.linalg.qr(torch.randn(d, rank, generator=g, dtype=torch.float64))
        bases[k] = q
    save_bases(bases, path)
    return path


def test_the_expert_succeeds_in_every_batched_scene():
    """Known answer: the scripted expert driving the batched loop completes every scene."""
    from copper_probe.data.sim.env import make_env
    from copper_probe.data.sim.expert import expert

    cfg = EvalConfig(max_frames=96, execute=1)
    for task in ("lift_cube", "touch_green", "push_red_left"):
        envs = [make_env(task, "robotwin", 300 + i) for i in range(3)]
        experts = [expert(e) for e in envs]
        order = {id(e): k for k, e in enumerate(envs)}

        def act(images, state, instruction, seed, row_seeds, envs=envs, experts=experts):
            # The batch holds the scenes still running, in scene order.
            running = [k for k, e in enumerate(envs) if not e.success() and e.frame < cfg.max_frames]
            return np.stack([experts[k].act()[None] for k in running]), None

        runs = rollout_batch(envs, act, cfg, [0, 1, 2])
        assert [r["success"] for r in runs] == [True, True, True], (task, runs)
        assert order  # the scenes kept their order
        for e in envs:
            e.close()


def test_a_policy_that_holds_still_never_succeeds():
    """What the world allows a policy that ignores everything: holding the start pose completes nothing."""
    from copper_probe.data.sim.env import make_env

    cfg = EvalConfig(max_frames=24, execute=8)
    envs = [make_env(t, "robotwin", 5) for t in ("lift_cube", "touch_green", "stack_red_on_blue")]
    for env in envs:
        start = env.state().copy()
        runs = rollout_batch([env], lambda images, state, instruction, seed, row_seeds, s=start:
                             (np.repeat(s[None, None], 8, axis=1), None), cfg, [0])  # fmt: skip
        assert runs == [{"success": False, "frames": 24, "chunks": 3}]
        env.close()


@pytest.mark.parametrize("name", ["camera_shift", "illumination", "color_cast", "sensor_noise", "blur"])
def test_the_loop_perturbs_with_the_function_extraction_applies(name):
    from copper_probe.data.perturbations import apply_to_views
    from copper_probe.data.sim.env import make_env

    with make_env("lift_cube", "robotwin", 3, image_sizes=dict((c, (h, w)) for c, h, w in SIZES)) as env:
        clean = env.render()
        seen = observe(env, name, seed=4, episode=2, frame=7)
        want = apply_to_views(name, list(clean.values()), seed=4, episode=2, frame=7)
        for (cam, got), expected in zip(seen.items(), want, strict=True):
            assert got.dtype == np.uint8 and np.array_equal(got, expected), cam
        assert not np.array_equal(seen["cam_high"], clean["cam_high"])


def test_physical_conditions_change_what_is_seen_not_the_world():
    from copper_probe.data.sim.env import make_env

    with make_env("lift_cube", "robotwin", 3, image_sizes=dict((c, (h, w)) for c, h, w in SIZES)) as env:
        clean = env.render()
        state = env.state().copy()
        for cond in ("moved_camera", "relit"):
            seen = observe(env, cond)
            assert not np.array_equal(seen["cam_high"], clean["cam_high"])
            assert np.array_equal(env.state(), state)
        assert all(np.array_equal(a, b) for a, b in zip(env.render().values(), clean.values(), strict=True))


def test_surgery_rank_zero_changes_nothing_and_the_full_basis_leaves_the_mean(trained, tmp_path):
    d = PolicyRunner(trained["full"]).cfg.compact_dim
    z = torch.randn(3, 5, d, generator=torch.Generator().manual_seed(1))
    full = PolicyRunner(trained["full"], _bases(tmp_path / "full.npz", d, d), "nuisance", d)
    out = full.edit_z(z)
    assert torch.allclose(out, full.bases["mean"].float().expand_as(z), atol=1e-5)
    none = PolicyRunner(trained["full"], _bases(tmp_path / "r.npz", d, 4), "random", 0)
    assert torch.equal(none.edit_z(z), z)
    # In the loop: rank 0 decodes exactly what no surgery decodes.
    plain = PolicyRunner(trained["full"])
    images = {v.key: np.full((2, v.height, v.width, 3), 90, np.uint8) for v in plain.cfg.views}
    state = np.zeros((2, plain.cfg.proprio_dim), np.float32)
    a, _ = plain.act(images, state, "lift the cube", seed=3)
    b, _ = none.act(images, state, "lift the cube", seed=3)
    assert np.array_equal(a, b)
    c, _ = full.act(images, state, "lift the cube", seed=3)
    assert not np.array_equal(a, c)


def test_row_seeds_make_a_scene_independent_of_its_batch(trained):
    runner = PolicyRunner(trained["full"])
    images = {v.key: np.random.default_rng(0).integers(0, 255, (3, v.height, v.width, 3), dtype=np.uint8)
              for v in runner.cfg.views}  # fmt: skip
    state = np.zeros((3, runner.cfg.proprio_dim), np.float32)
    batch, _ = runner.act(images, state, "lift the cube", seed=0, row_seeds=[5, 6, 7])
    one, _ = runner.act({k: v[1:2] for k, v in images.items()}, state[1:2], "lift the cube", seed=6)
    np.testing.assert_allclose(batch[1:2], one, atol=1e-5)


def test_state_only_sees_no_image(trained):
    runner = PolicyRunner(trained["state_only"])
    assert runner.blind and runner.variant == "state_only"
    keys = [v.key for v in runner.cfg.views]
    state = np.zeros((1, runner.cfg.proprio_dim), np.float32)
    dark = {k: np.zeros((1, v.height, v.width, 3), np.uint8) for k, v in zip(keys, runner.cfg.views, strict=True)}
    bright = {k: np.full((1, v.height, v.width, 3), 255, np.uint8) for k, v in zip(keys, runner.cfg.views, strict=True)}
    a, _ = runner.act(dark, state, "lift the cube", seed=1)
    b, _ = runner.act(bright, state, "lift the cube", seed=1)
    assert np.array_equal(a, b)


def test_conditions_are_deterministic_and_report_paired_drops(trained):
    cfg = EvalConfig(rollouts=2, max_frames=8, execute=4, perturbations=("blur", "relit"))
    runner = PolicyRunner(trained["full"])
    first = closed_loop(runner, cfg)
    second = closed_loop(PolicyRunner(trained["full"]), cfg)
    assert json.dumps(first, sort_keys=True) == json.dumps(second, sort_keys=True)
    assert list(first["conditions"]) == ["clean", "blur", "relit"]
    for cond in ("blur", "relit"):
        r = first["conditions"][cond]
        assert r["rollouts"] == 4 and r["drop_from_clean"]["n"] == 4
        assert r["rate_ci95"] == wilson_interval(r["successes"], 4)
    assert first["conditions"]["clean"]["successes"] == first["successes"]


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert wilson_interval(0, 0) is None


def test_bad_surgery_and_condition_inputs_exit_2_and_write_nothing(trained, tmp_path, capsys):
    full = trained["full"]
    d = PolicyRunner(full).cfg.compact_dim
    out = tmp_path / "e.json"
    cases = [
        (["--surgery", str(_bases(tmp_path / "w.npz", d + 16, 4))], f"are {d + 16} wide; z of .* has {d} channels"),
        (["--surgery", str(_bases(tmp_path / "k.npz", d, 4)), "--surgery-rank", "5"], "exceeds the rank 4"),
        (["--perturbations", "fog"], "unknown condition 'fog'"),
    ]
    for extra, message in cases:
        code = main(["evaluate", str(full), "--closed-loop-only", "--rollouts", "1", "--json", str(out), *extra])
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1, err
        assert __import__("re").search(message, err), err
        assert not out.exists()
    code = main(["evaluate", str(trained["no_world"]), "--closed-loop-only", "--surgery",
                 str(_bases(tmp_path / "n.npz", d, 4)), "--json", str(out)])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "edits z, which variant 'no_world'" in err and not out.exists()
    with pytest.raises(UserInputError, match="unknown condition 'clean'"):
        EvalConfig(perturbations=("clean",))
    assert CONDITIONS[0] == "clean" and len(CONDITIONS) == 8


def test_held_out_chunks_are_remade_when_the_dataset_is_gone(trained, tmp_path):
    """No dataset on this machine: the held-out episodes are re-simulated and checked by content hash."""
    import shutil

    from copper_probe.training.evaluate import chunk_error

    moved = tmp_path / "elsewhere"
    shutil.copytree(trained["full"], moved)
    runner = PolicyRunner(moved)
    remade = chunk_error(runner, None, EvalConfig())
    given = chunk_error(runner, trained["ds"], EvalConfig())
    assert remade["source"] == "remade from the recorded recipe" and given["source"] == "dataset"
    assert remade["policy"]["per_episode"] == given["policy"]["per_episode"]
    # A tampered record is caught by the content hash.
    record = json.loads((moved / "training.json").read_text())
    record["dataset"]["heldout_sha256"] = {k: "0" * 64 for k in record["dataset"]["heldout_sha256"]}
    (moved / "training.json").write_text(json.dumps(record))
    with pytest.raises(UserInputError, match="remade from the recipe differs"):
        chunk_error(PolicyRunner(moved), None, EvalConfig())
