"""The wider blue block (``simulate --blue-size``): the expert still does every task, the stack's goal and the
scene sampling scale with it, the default world is unchanged, and the recipe and closed loop carry the setting."""

from __future__ import annotations

import json

import numpy as np
import pytest

from copper_probe.data.sim.env import make_env
from copper_probe.data.sim.expert import expert
from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset
from copper_probe.data.sim.recipe import dataset_record
from copper_probe.data.sim.scene import BLOCK_HALF, TASKS, build_mjcf, make_layout
from copper_probe.errors import UserInputError

WIDE = 0.08


def _expert_succeeds(task: str, seed: int, blue_size: float) -> bool:
    with make_env(task, "robotwin", seed, blue_size=blue_size) as env:
        policy = expert(env)
        for _ in range(96):
            env.step(policy.act())
            if env.success():
                return True
    return False


@pytest.mark.parametrize("task", list(TASKS))
def test_the_expert_does_every_task_beside_the_wide_block(task):
    assert all(_expert_succeeds(task, 5000 + i, WIDE) for i in range(3))


def test_the_default_world_is_the_cube_world():
    layout = make_layout("robotwin")
    assert build_mjcf(layout) == build_mjcf(layout, BLOCK_HALF)
    assert 'name="blue_block" class="object" size="0.02 0.02 0.02"' in build_mjcf(layout)
    assert 'name="blue_block" class="object" size="0.04 0.04 0.02"' in build_mjcf(layout, WIDE / 2)
    for seed in range(5):  # same scenes with the default given or left out
        with make_env("stack_red_on_blue", "robotwin", seed) as a, \
                make_env("stack_red_on_blue", "robotwin", seed, blue_size=0.04) as b:  # fmt: skip
            assert np.array_equal(a.data.qpos, b.data.qpos)


def test_the_wide_block_keeps_its_distance_and_the_stack_goal_widens():
    for seed in range(40):
        with make_env("stack_red_on_blue", "robotwin", seed, blue_size=WIDE) as env:
            blue = env.body_position("blue_block")[:2]
            for other in ("red_block", "cube", "target_pad"):
                # the default 9.5 cm gap plus what the wider block's half-diagonal adds
                assert np.linalg.norm(env.body_position(other)[:2] - blue) >= 0.095 + (WIDE / 2 - BLOCK_HALF) * np.sqrt(2)
    with make_env("stack_red_on_blue", "robotwin", 0, blue_size=WIDE) as env:
        blue = env.body_position("blue_block")
        adr = env._free_qpos["red_block"]
        for dx, on in ((0.03, True), (0.045, False)):  # 3 cm off the centre lies on the 8 cm slab; 4.5 cm does not
            env.data.qpos[adr : adr + 3] = (blue[0] + dx, blue[1], blue[2] + 2 * BLOCK_HALF)
            env.data.qpos[adr + 3 : adr + 7] = (1.0, 0.0, 0.0, 0.0)
            env.mujoco.mj_forward(env.model, env.data)
            assert env.success() is on
    with make_env("stack_red_on_blue", "robotwin", 0) as env:  # the cube: 3 cm off is off
        blue = env.body_position("blue_block")
        adr = env._free_qpos["red_block"]
        env.data.qpos[adr : adr + 3] = (blue[0] + 0.03, blue[1], blue[2] + 2 * BLOCK_HALF)
        env.mujoco.mj_forward(env.model, env.data)
        assert env.success() is False


def test_the_setting_is_recorded_only_where_it_is_not_the_default(tmp_path):
    sizes = (("cam_high", 16, 20), ("cam_left_wrist", 8, 10), ("cam_right_wrist", 8, 10))
    for name, blue in (("cube", 0.04), ("slab", WIDE)):
        cfg = SimulateConfig(("stack_red_on_blue",), 1, frames=4, image_sizes=sizes, blue_size=blue)
        write_simulated_dataset(tmp_path / name, cfg, video=False, progress=False)
    cube = json.loads((tmp_path / "cube" / "simulation.json").read_text())["config"]
    slab = json.loads((tmp_path / "slab" / "simulation.json").read_text())["config"]
    assert "blue_size" not in cube and slab["blue_size"] == WIDE
    assert "--blue-size" not in dataset_record(tmp_path / "cube")["recipe"]["command"]
    assert "--blue-size 0.08" in dataset_record(tmp_path / "slab")["recipe"]["command"]
    assert dataset_record(tmp_path / "cube")["fingerprint"] != dataset_record(tmp_path / "slab")["fingerprint"]


@pytest.mark.parametrize("bad", [0.03, 0.11, True, "8"])
def test_bad_blue_size(bad):
    with pytest.raises(UserInputError, match=r"blue size: expected the side of the blue block's base from 0.04 to 0.1 m"):
        make_env("stack_red_on_blue", "robotwin", 0, blue_size=bad)
    with pytest.raises(UserInputError, match="blue size: expected"):
        SimulateConfig(("stack_red_on_blue",), 1, blue_size=bad)


def test_closed_loop_runs_in_the_world_the_checkpoint_was_trained_in():
    from copper_probe.training.evaluate import PolicyRunner

    runner = PolicyRunner.__new__(PolicyRunner)  # the property reads the training record only
    runner.record = {"dataset": {"recipe": {"simulate": {"blue_size": WIDE}}}}
    assert runner.blue_size == WIDE
    runner.record = {"dataset": {"recipe": {"simulate": {"tasks": ["lift_cube"]}}}}  # made before the setting
    assert runner.blue_size == 0.04
    runner.record = {"dataset": {"recipe": None}}  # a dataset that was not simulated
    assert runner.blue_size == 0.04
