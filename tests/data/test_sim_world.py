"""The world's start region, push mark and finger pads (``simulate --arm-start``, ``--push-mark``,
``--finger-width``): the expert still does every task, the default world is unchanged, the arm starts where the
region says with the objects where they were, the mark lies under the red block's start and shows once the block
has moved, wider pads hold a cube grasped off its centre that the default pads drop, and the recipe and closed
loop carry the settings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from copper_probe.data.sim.env import ARM_STARTS, make_env
from copper_probe.data.sim.expert import expert
from copper_probe.data.sim.generate import (
    SimulateConfig,
    world_settings,
    write_simulated_dataset,
)
from copper_probe.data.sim.recipe import dataset_record
from copper_probe.data.sim.scene import (
    BLOCK_HALF,
    CUBE_HALF,
    TASKS,
    build_mjcf,
    make_layout,
)
from copper_probe.errors import UserInputError

SIZES = {"cam_high": (48, 56), "cam_left_wrist": (16, 20), "cam_right_wrist": (16, 20)}
BODIES = ("red_block", "blue_block", "cube", "target_pad")


def _expert_succeeds(task: str, seed: int) -> bool:
    with make_env(task, "robotwin", seed, arm_start="behind", push_mark=True) as env:
        policy = expert(env)
        for _ in range(64):  # the datasets' episode length
            env.step(policy.act())
            if env.success():
                return True
    return False


@pytest.mark.parametrize("task", list(TASKS))
def test_the_expert_does_every_task_from_behind(task):
    assert all(_expert_succeeds(task, 5000 + i) for i in range(3))


def test_the_default_world_is_unchanged():
    layout = make_layout("robotwin")
    assert build_mjcf(layout) == build_mjcf(layout, BLOCK_HALF, push_mark=False)
    assert "push_mark" not in build_mjcf(layout) and 'name="push_mark"' in build_mjcf(layout, push_mark=True)
    for seed in range(5):  # the defaults given or left out: the same scene, state for state
        with make_env("push_red_left", "robotwin", seed) as a, \
                make_env("push_red_left", "robotwin", seed, arm_start="over", push_mark=False) as b:  # fmt: skip
            assert np.array_equal(a.data.qpos, b.data.qpos) and a.model.nbody == b.model.nbody


def test_the_arm_starts_in_its_region_and_the_objects_stay_where_they_were():
    for seed in range(30):
        with make_env("lift_cube", "robotwin", seed) as over, \
                make_env("lift_cube", "robotwin", seed, arm_start="behind") as behind:  # fmt: skip
            for body in BODIES:
                assert np.array_equal(over.body_position(body), behind.body_position(body))
            s = behind.state()
            for value, (lo, hi) in zip(s[:3], ARM_STARTS["behind"], strict=True):
                assert lo <= value <= hi
            # behind the objects' area (back edge y = 0.10): every object at least 7 cm away in y
            assert all(s[1] - behind.body_position(b)[1] >= 0.07 - 1e-9 for b in BODIES)
            assert s[3] == 0.0 and np.isclose(s[4], 0.04)


def test_the_push_mark_lies_under_the_block_and_shows_once_it_moved():
    with make_env("push_red_left", "robotwin", 3, image_sizes=SIZES, push_mark=True) as env:
        red = env.body_position("red_block")
        mark = env.model.body_pos[env._mark]
        assert np.allclose(mark[:2], red[:2]) and np.isclose(env.body_yaw("red_block"), _mark_yaw(env))
        before = env.render()["cam_high"]
        with make_env("push_red_left", "robotwin", 3, image_sizes=SIZES) as plain:
            assert np.array_equal(plain.render()["cam_high"], before)  # hidden under the block at the start
            policy, ref = expert(env), expert(plain)
            for _ in range(40):
                env.step(policy.act())
                plain.step(ref.act())
            assert env.success() and plain.success()
            assert np.array_equal(env.body_position("red_block"), plain.body_position("red_block"))  # visual only
            after, without = env.render()["cam_high"], plain.render()["cam_high"]
            changed = np.abs(after.astype(int) - without.astype(int)).sum(-1) > 30
            assert changed.sum() >= 4  # the pale square, where the block was
            assert after[changed].mean() > without[changed].mean()
            assert env.render_masks()["cam_high"][changed].max() == 0  # background in the masks
    for task in ("lift_cube", "stack_red_on_blue", "touch_green"):  # drawn only where it says something
        with make_env(task, "robotwin", 3, push_mark=True) as env:
            assert env.push_mark is False and env._mark == -1


def _mark_yaw(env) -> float:
    w, _, _, z = env.model.body_quat[env._mark]
    return float(2 * np.arctan2(z, w))


def test_the_settings_are_recorded_only_where_they_are_not_the_default(tmp_path):
    sizes = tuple((c, h, w) for c, (h, w) in SIZES.items())
    for name, kw in (("plain", {}), ("world", {"arm_start": "behind", "push_mark": True, "finger_width": 0.05})):
        cfg = SimulateConfig(("push_red_left",), 1, frames=4, image_sizes=sizes, **kw)
        write_simulated_dataset(tmp_path / name, cfg, video=False, progress=False)
    plain = json.loads((tmp_path / "plain" / "simulation.json").read_text())["config"]
    world = json.loads((tmp_path / "world" / "simulation.json").read_text())["config"]
    assert "arm_start" not in plain and "push_mark" not in plain
    assert world["arm_start"] == "behind" and world["push_mark"] is True
    assert world_settings(plain) == {"blue_size": 0.04, "arm_start": "over", "push_mark": False, "finger_width": 0.024}
    assert "finger_width" not in plain and world["finger_width"] == 0.05
    assert world_settings(world) == {"blue_size": 0.04, "arm_start": "behind", "push_mark": True, "finger_width": 0.05}
    cmd = dataset_record(tmp_path / "world")["recipe"]["command"]
    assert "--arm-start behind" in cmd and "--push-mark" in cmd and "--finger-width 0.05" in cmd
    plain_cmd = dataset_record(tmp_path / "plain")["recipe"]["command"]
    assert "--arm-start" not in plain_cmd and "--finger-width" not in plain_cmd


@pytest.mark.parametrize("bad", ["above", "", None, 1])
def test_bad_arm_start(bad):
    with pytest.raises(UserInputError, match=r"arm start: expected one of over, behind, got"):
        make_env("lift_cube", "robotwin", 0, arm_start=bad)
    with pytest.raises(UserInputError, match="arm start: expected one of over, behind"):
        SimulateConfig(("lift_cube",), 1, arm_start=bad)


def _grasp_holds(finger_width: float, dy: float) -> bool:
    """Whether the fingers, closed dy m off the cube's centre across their closing direction, lift it 6 cm."""
    with make_env("lift_cube", "robotwin", 0, finger_width=finger_width) as env:
        adr = env._free_qpos["cube"]
        env.data.qpos[adr + 3 : adr + 7] = (1.0, 0.0, 0.0, 0.0)  # square to the fingers
        env.mujoco.mj_forward(env.model, env.data)
        cube = env.body_position("cube").copy()
        above = np.array([cube[0], cube[1] + dy, 0.10, 0.0, 0.04], np.float32)
        for target in (above, [*above[:2], CUBE_HALF, 0.0, 0.04], [*above[:2], CUBE_HALF, 0.0, 0.0],
                       [*above[:2], 0.16, 0.0, 0.0]):  # fmt: skip
            for _ in range(12):
                env.step(np.asarray(target, np.float32))
        return bool(env.success())


def test_wider_pads_hold_a_grasp_off_the_centre():
    layout = make_layout("robotwin")
    assert build_mjcf(layout) == build_mjcf(layout, finger_width=0.024)
    assert 'size="0.005 0.025 0.028"' in build_mjcf(layout, finger_width=0.05)
    assert _grasp_holds(0.024, 0.0) and _grasp_holds(0.05, 0.0)  # centred: both lift it
    assert not _grasp_holds(0.024, 0.025) and _grasp_holds(0.05, 0.025)  # 2.5 cm off: only the wide pads


@pytest.mark.parametrize("bad", [0.02, 0.07, True, "0.05"])
def test_bad_finger_width(bad):
    with pytest.raises(UserInputError, match=r"finger width: expected the width of each finger pad from 0.024 to 0.06 m"):
        make_env("lift_cube", "robotwin", 0, finger_width=bad)
    with pytest.raises(UserInputError, match="finger width: expected"):
        SimulateConfig(("lift_cube",), 1, finger_width=bad)


def test_bad_push_mark():
    with pytest.raises(UserInputError, match=r"push mark: expected true or false, got 'yes'"):
        SimulateConfig(("push_red_left",), 1, push_mark="yes")
    with pytest.raises(UserInputError, match=r"push mark: expected true or false, got 1"):
        make_env("push_red_left", "robotwin", 0, push_mark=1)


def test_closed_loop_runs_in_the_world_the_checkpoint_was_trained_in():
    from copper_probe.training.evaluate import PolicyRunner

    runner = PolicyRunner.__new__(PolicyRunner)  # the property reads the training record only
    runner.record = {"dataset": {"recipe": {"simulate": {"arm_start": "behind", "push_mark": True}}}}
    assert runner.sim_world == {"blue_size": 0.04, "arm_start": "behind", "push_mark": True, "finger_width": 0.024}
    runner.record = {"dataset": {"recipe": None}}  # a dataset that was not simulated
    assert runner.sim_world == {"blue_size": 0.04, "arm_start": "over", "push_mark": False, "finger_width": 0.024}
