"""The scripts in tools/: their arithmetic in closed form, and a short run on a shipped variant."""

import importlib.util
import os
import sys
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest

from copper_probe.training.evaluate import PolicyRunner

os.environ.setdefault("MUJOCO_GL", "egl")

TOOLS = Path(__file__).resolve().parents[2] / "tools"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"tools_{name}", TOOLS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def localisation():
    return _load("localisation_check")


def test_r2_affine_is_one_for_an_affine_map_and_known_for_an_orthogonal_residual(localisation):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 2))
    y = x @ np.array([[2.0, -1.0], [0.5, 3.0]]) + np.array([4.0, -2.0])
    np.testing.assert_allclose(localisation.r2_affine(y, x), [1.0, 1.0], atol=1e-12)
    # y = signal + e, with e orthogonal to [x, 1]: the fit recovers the signal exactly, so
    # R² = ||signal − mean||² / (||signal − mean||² + ||e||²).
    design = np.c_[x, np.ones(len(x))]
    e = rng.normal(size=50)
    e -= design @ np.linalg.lstsq(design, e, rcond=None)[0]
    signal = 3.0 * x[:, 0]
    yy = (signal + e)[:, None]
    ss_signal = ((signal - signal.mean()) ** 2).sum()
    expected = ss_signal / (ss_signal + (e**2).sum())
    np.testing.assert_allclose(localisation.r2_affine(yy, x), [expected], rtol=1e-12)


@pytest.mark.slow
def test_the_expert_localises_exactly_and_a_shipped_policy_is_measured(localisation):
    runner = PolicyRunner(Path(str(files("copper_probe") / "assets" / "variants" / "no_world")))
    row = localisation.check(runner, "touch_green", 1000, 6)
    # The expert's chunk-end command is the target pad's position plus a fixed offset: R² 1 on x and y.
    assert min(row["r2_expert_xy"]) > 0.99
    assert len(row["r2_policy_xy"]) == 2 and row["median_cm_to_expert"] >= 0


def test_the_ridge_probe_recovers_a_linear_place_and_finds_none_in_noise(localisation):
    g = np.random.default_rng(0)
    place = g.uniform(-0.1, 0.1, size=(260, 2))
    mix = g.normal(size=(2, 40))
    feats = place @ mix + 1e-4 * g.normal(size=(260, 40))
    pr = localisation.ridge_probe(feats[:200], place[:200], feats[200:], place[200:])
    assert min(pr["r2_new_xy"]) > 0.99 and pr["features"] == 40 and pr["train_scenes"] == 200
    noise = g.normal(size=(260, 40))
    pn = localisation.ridge_probe(noise[:200], place[:200], noise[200:], place[200:])
    assert max(pn["r2_new_xy"]) < 0.1  # nothing to find: about 0 or below on new rows


def test_first_frame_features_of_a_shipped_variant(localisation):
    runner = PolicyRunner(Path(str(files("copper_probe") / "assets" / "variants" / "full")))
    f = localisation.first_frame_features(runner, "touch_green", 1000, 3)
    cfg = runner.cfg
    assert f["z"].shape == (3, cfg.num_queries * cfg.compact_dim) and f["object"].shape == (3, 2)
    assert f["v"].shape[0] == 3 and np.isfinite(f["z"]).all()


def test_build_md_names_the_recipe_flags_that_differ_from_the_defaults():
    build = _load("variants_build_md")
    assert build.recipe_flags({"world_pool": 0, "state_dropout": 0.0, "early_frames": 0, "early_weight": 1.0}) == ""
    assert build.recipe_flags({"world_pool": 2, "state_dropout": 0.5}) == " --world-pool 2 --state-dropout 0.5"
    assert build.recipe_flags({"relative_actions": [], "weights_ema": 0.0}) == ""
    assert build.recipe_flags({"relative_actions": [0, 1, 2, 3]}) == " --relative-actions 0,1,2,3"
    assert build.recipe_flags({"future_weight": 1.0}) == ""
    assert build.recipe_flags({"world_pool": 2, "future_weight": 0.1}) == " --world-pool 2 --future-weight 0.1"
    assert "2×2 pixel cells (192 channels" in build.world_source({"world_pool": 2, "world_dim": 224, "world_position_dims": 32})
    assert "orthogonal projection to 96 dims" in build.world_source({"world_pool": 0, "world_dim": 128, "world_position_dims": 32})


def test_build_md_is_not_written_without_every_runs_speed(tmp_path, monkeypatch):
    build = _load("variants_build_md")
    before = (build.ROOT / "BUILD.md").read_bytes()
    for argv, message in ((["x"], "usage: python tools/variants_build_md.py BUILD_DIR"),
                          (["x", str(tmp_path)], f"{tmp_path} lacks speed.json for full, no_future")):  # fmt: skip
        monkeypatch.setattr(sys, "argv", argv)
        with pytest.raises(SystemExit, match=message):
            build.main()
    assert (build.ROOT / "BUILD.md").read_bytes() == before


def test_build_md_states_how_the_runs_shared_the_machine(tmp_path, monkeypatch):
    import json
    import shutil

    build = _load("variants_build_md")
    root, runs = tmp_path / "variants", tmp_path / "runs"
    for v in build.VARIANTS:
        if (build.ROOT / v / "training.json").is_file():
            shutil.copytree(build.ROOT / v, root / v)
            (runs / v).mkdir(parents=True)
            (runs / v / "speed.json").write_text(json.dumps({"steps_per_second": 2.5}))
    monkeypatch.setattr(build, "ROOT", root)
    for argv, tail in ((["x", str(runs)], "beside whatever the run trained.\n"),
                       (["x", str(runs), "--speeds", "two at a time"], "beside whatever the run trained; two at a time.\n")):  # fmt: skip
        monkeypatch.setattr(sys, "argv", argv)
        build.main()
        text = (root / "BUILD.md").read_text()
        assert text.endswith(tail) and "| `full` | " in text and " | 2.50 | " in text
    monkeypatch.setattr(sys, "argv", ["x", str(runs), "--speeds"])
    with pytest.raises(SystemExit, match="usage: python tools/variants_build_md.py BUILD_DIR \\[--speeds"):
        build.main()


@pytest.fixture(scope="module")
def supervised():
    return _load("supervised_localisation")


def test_supervised_r2_is_one_for_the_truth_zero_for_the_mean_and_known_for_a_scaled_error(supervised):
    import torch

    y = torch.tensor([[0.0, 1.0], [1.0, 3.0], [2.0, 5.0], [3.0, 7.0]])
    assert supervised.r2(y, y) == [1.0, 1.0]
    assert supervised.r2(y.mean(0).expand_as(y), y) == [0.0, 0.0]
    # pred = y + c (y − mean): R² = 1 − c².
    got = supervised.r2(y + 0.5 * (y - y.mean(0)), y)
    np.testing.assert_allclose(got, [0.75, 0.75], atol=1e-6)


def test_supervised_scenes_carry_the_target_objects_start_and_each_path_builds(supervised):
    from copper_probe.data.sim.env import make_env
    from copper_probe.data.sim.generate import episode_seed

    scenes = supervised.render_scenes(1000, 1)
    assert scenes["task"].tolist() == [0, 1, 2]
    for t, name in enumerate(supervised.TARGET):
        env = make_env(name, "robotwin", episode_seed(1000, name, 0), image_sizes=supervised.SIZES)
        want = env.body_position(supervised.TARGET[name])[:2]
        env.close()
        np.testing.assert_allclose(scenes["xy"][t].numpy(), want, atol=1e-6)
    assert scenes["images"]["observation.images.cam_high"].shape == (3, 112, 128, 3)
    assert supervised.policy_for("pool", 2).world_pixel_pool == 2 and supervised.policy_for("pool", 2).world_dim == 224
    assert supervised.policy_for("orthogonal", 2).world_pixel_pool == 0
    assert not supervised.policy_for("dino", 2).use_world
    rows = supervised.run("pool", scenes, scenes, steps=2, pool=4, seed=0)
    again = supervised.run("pool", scenes, scenes, steps=2, pool=4, seed=0)
    assert rows == again and rows[-1]["step"] == 2 and all(np.isfinite(rows[-1]["new_r2_xy"]))


@pytest.fixture(scope="module")
def stack_tool():
    return _load("stack_failures")


def test_stack_outcomes_name_the_phase_reached(stack_tool):
    log = {"grasped": False, "max_red_z": 0.02, "min_xy_lifted": None}
    assert stack_tool.outcome(log, True, 0.06, 0.02) == "stacked"
    assert stack_tool.outcome(log, False, 0.02, 0.02) == "no grasp"
    log["grasped"] = True
    assert stack_tool.outcome(log, False, 0.02, 0.02) == "not lifted"
    log["max_red_z"] = 0.13
    assert stack_tool.outcome(log, False, 0.13, 0.02) == "not brought over"
    log["min_xy_lifted"] = 0.039
    assert stack_tool.outcome(log, False, 0.02, 0.02) == "not brought over"
    assert stack_tool.outcome(log, False, 0.02, 0.04) == "set down off the block"  # within an 8 cm slab's half-width
    log["min_xy_lifted"] = 0.015
    assert stack_tool.outcome(log, False, 0.02, 0.02) == "set down off the block"
    assert stack_tool.outcome(log, False, 0.06, 0.02) == "other"  # on the block, still held


def test_the_expert_driving_the_followed_loop_stacks(stack_tool):
    from copper_probe.data.sim.env import make_env
    from copper_probe.data.sim.expert import expert

    with make_env("stack_red_on_blue", "robotwin", 3) as env:
        log = stack_tool.follow(env)
        policy = expert(env)
        for _ in range(96):
            env.step(policy.act())
            if env.success():
                break
        assert env.success() and log["grasped"] and log["max_red_z"] > 0.1 and log["min_xy_lifted"] < 0.02
        assert stack_tool.outcome(log, True, float(env.body_position("red_block")[2]), env.blue_half) == "stacked"


def test_the_study_s_second_runs_use_the_shipped_recipe_and_are_checked_against_it(tmp_path):
    import json
    import shutil

    study = _load("closed_loop_study")
    cmd = study.train_command("full", 1, "DS", "OUT")
    shipped = json.loads((study.ASSETS / "full" / "training.json").read_text())["train_config"]
    assert cmd[:8] == ["copper-probe", "train", "DS", "--out", "OUT", "--variant", "full", "--steps"]
    assert cmd[cmd.index("--steps") + 1] == str(shipped["steps"]) and cmd[cmd.index("--seed") + 1] == "1"
    assert "--world-pool" in cmd and cmd[-1] == "--hold-world"
    assert study.train_command("full", 1, "DS", "OUT", "CACHE")[-3:] == ["--hold-world", "--feature-cache", "CACHE"]
    # The bases' dataset comes from the shipped full's training world, each setting only where it is not the default.
    world = json.loads((study.ASSETS / "full" / "training.json").read_text())["dataset"]["recipe"]["simulate"]
    flags = study.bases_world("full")
    assert ("--push-mark" in flags) == bool(world.get("push_mark"))
    assert ("--blue-size" in flags) == (world.get("blue_size", 0.04) != 0.04)
    assert cmd[cmd.index("--state-dropout") + 1] == f"{shipped['state_dropout']:g}"
    # The shipped record at another seed passes; one other setting, an unfinished run or another dataset do not.
    run = tmp_path / "full"
    run.mkdir()
    record = json.loads((study.ASSETS / "full" / "training.json").read_text())
    record["train_config"]["seed"] = 1
    (run / "training.json").write_text(json.dumps(record))
    assert study.same_recipe("full", run, 1)["train_config"]["seed"] == 1
    with pytest.raises(SystemExit, match="not the shipped full recipe at seed 2"):
        study.same_recipe("full", run, 2)
    for change, expected in ((("train_config", "lr"), "settings that differ: lr"), (("complete",), "complete: False"),
                             (("dataset", "fingerprint"), "trained on another dataset")):  # fmt: skip
        other = json.loads(json.dumps(record))
        target = other
        for key in change[:-1]:
            target = target[key]
        target[change[-1]] = False if change == ("complete",) else ("0" * 64 if "fingerprint" in change else 0.5)
        shutil.rmtree(run)
        run.mkdir()
        (run / "training.json").write_text(json.dumps(other))
        with pytest.raises(SystemExit, match=expected):
            study.same_recipe("full", run, 1)


def test_the_study_merges_the_steps_outputs_with_replicates_of_some_variants(tmp_path, monkeypatch, capsys):
    import json

    study = _load("closed_loop_study")
    shipped = json.loads((study.ASSETS / "evaluation.json").read_text())
    work = tmp_path / "work"
    work.mkdir()
    (work / "bases_full.npz").write_bytes(b"")  # every step's output exists, so the study only merges

    def write(name: str, doc: dict) -> None:
        (work / name).write_text(json.dumps(doc))

    for v in ("full", "no_future"):
        write(f"evaluate_{v}.json", {"config": shipped["config"], "conditions": shipped["conditions"],
                                     "variants": {v: shipped["variants"][v]}})  # fmt: skip
        write(f"clean_{v}.json", {"variants": {v: {"closed_loop": shipped["clean"]["variants"][v]}}})
    write("geometry_full.json", {"bases": shipped["surgery"]["bases"]})
    for m in study.MODES:
        write(f"surgery_{m}.json", {"variants": {"full": {"closed_loop": shipped["surgery"][m]}}})
    write("replicate1_clean_full.json", {"variants": {"seed1/full": {"closed_loop": shipped["clean"]["variants"]["no_future"]}}})
    out = tmp_path / "evaluation.json"
    monkeypatch.setattr(sys, "argv", ["closed_loop_study.py", str(work), "--variants", "full", "no_future",
                                      "--replicate-seed", "1", "--replicate-variants", "full", "--out", str(out)])  # fmt: skip
    assert study.main() == 0
    merged = json.loads(out.read_text())
    assert list(merged["variants"]) == ["full", "no_future"] and list(merged["clean"]["variants"]) == ["full", "no_future"]
    assert list(merged["replicates"]["variants"]) == ["full"] and list(merged["replicates"]["train"]) == ["full"]
    assert merged["replicates"]["variants"]["full"] == shipped["clean"]["variants"]["no_future"]
    assert merged["regenerate"].endswith("--replicate-seed 1 --train-ds TRAIN_DS --replicate-variants full")
    assert (tmp_path / "closed_loop.png").is_file()
    first = out.read_bytes()
    assert study.main() == 0 and out.read_bytes() == first  # deterministic
    monkeypatch.setattr(sys, "argv", ["closed_loop_study.py", str(work), "--replicate-seed", "1",
                                      "--replicate-variants", "state_only"])  # fmt: skip
    with pytest.raises(SystemExit, match="2"):
        study.main()
    assert "--replicate-variants: invalid choice: 'state_only'" in capsys.readouterr().err


PLAIN = {"blue_size": 0.04, "arm_start": "over", "push_mark": False, "finger_width": 0.024}


def test_scene_difficulty_bins_in_closed_form_and_on_real_scenes():
    sd = _load("scene_difficulty")
    rows = sd.binned(np.array([0.05, 0.1, 0.3, 0.31]), np.array([0, 1, 2, 2]), 2, (0.0, 0.08, 0.2, np.inf))
    assert [(r["scenes"], r["successes"], r["of"]) for r in rows] == [(1, 0, 2), (1, 1, 2), (2, 4, 4)]
    assert rows[2]["rate"] == 1.0 and sd.binned(np.array([0.5]), np.array([1]), 1, (0.0, 0.1))[0]["rate"] is None
    assert sd.phi(np.array([1, 1, 0, 0]), np.array([1, 1, 0, 0])) == pytest.approx(1.0)
    assert sd.phi(np.array([1, 0, 1, 0]), np.array([1, 1, 0, 0])) == pytest.approx(0.0)
    assert sd.phi(np.array([1, 1]), np.array([1, 0])) is None
    # Runs that succeed exactly where the arm starts at least 12 cm from the cube: every bin below is 0, above full.
    seeds = list(range(1000, 1012))
    near = {s: sd.scene_geometry("lift_cube", s, PLAIN)[0] for s in seeds}
    assert min(near.values()) < 0.12 <= max(near.values())  # both sides of the split occur

    def doc(flip: bool) -> dict:
        runs = [{"seed": s, "success": (near[s] >= 0.12) != (flip and s == seeds[0])} for s in seeds]
        return {"variants": {"full": {"closed_loop": {"tasks": {"lift_cube": {"runs": runs}}}}}}

    res = sd.analyse([doc(False), doc(False)], ["lift_cube"], PLAIN)["lift_cube"]
    for r in res["by_start_distance_m"]:
        assert r["successes"] == (r["of"] if r["low"] >= 0.12 else 0)
    assert sum(r["scenes"] for r in res["by_start_distance_m"]) == 12 == sum(r["scenes"] for r in res["by_abs_yaw_deg"])
    assert res["every_run_fails"] + res["every_run_succeeds"] == 12 and res["phi_first_two"] == pytest.approx(1.0)
    assert sd.analyse([doc(False), doc(True)], ["lift_cube"], PLAIN)["lift_cube"]["phi_first_two"] < 1.0
    with pytest.raises(SystemExit, match="expected one variant per evaluation document"):
        sd.outcomes({"variants": {}})
    study = {"clean": {"variants": {"full": doc(False)["variants"]["full"]["closed_loop"]}},
             "replicates": {"variants": {"full": doc(True)["variants"]["full"]["closed_loop"]}}}
    runs = sd.study_runs(study, "full")
    assert [sd.outcomes(r) for r in runs] == [sd.outcomes(doc(False)), sd.outcomes(doc(True))]
    with pytest.raises(SystemExit, match=r"no clean runs of 'no_world'; it has \['full'\]"):
        sd.study_runs(study, "no_world")
    short = doc(False)
    short["variants"]["full"]["closed_loop"]["tasks"]["lift_cube"]["runs"].pop()
    with pytest.raises(SystemExit, match="evaluation 2 lacks some of the first one's lift_cube scenes"):
        sd.analyse([doc(False), short], ["lift_cube"], PLAIN)
    # The world comes from the document: the arm's start region moves the start distance, the objects stay.
    assert sd.world_of(doc(False)) == PLAIN
    behind = doc(False)
    behind["variants"]["full"]["closed_loop"].update({"arm_start": "behind", "push_mark": True})
    assert sd.world_of(behind) == {**PLAIN, "arm_start": "behind", "push_mark": True}
    far = {s: sd.scene_geometry("lift_cube", s, sd.world_of(behind))[0] for s in seeds}
    assert all(far[s] != near[s] for s in seeds) and min(far.values()) >= 0.07
