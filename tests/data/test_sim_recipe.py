"""Simulated datasets: noise injection keeps the expert's labels, workers do not change the data,
a dataset is named by its recipe and fingerprint, and the task list is discoverable."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from copper_probe.cli import main
from copper_probe.data.sim.generate import (
    SimulateConfig,
    simulate_episode,
    write_simulated_dataset,
)
from copper_probe.data.sim.recipe import (
    dataset_fingerprint,
    dataset_record,
    simulate_command,
)
from copper_probe.data.sim.scene import TASKS
from copper_probe.errors import UserInputError

SIZES = (("cam_high", 32, 48), ("cam_left_wrist", 16, 16), ("cam_right_wrist", 16, 16))


def test_noise_moves_the_arm_but_not_the_labels():
    """touch_green never touches an object, so the expert's commands do not depend on where the arm is:
    with noise injected the recorded actions are the clean run's exactly while the states differ."""
    sizes = {c: (h, w) for c, h, w in SIZES}
    clean = simulate_episode("touch_green", "robotwin", 11, frames=40, image_sizes=sizes)
    noisy = simulate_episode("touch_green", "robotwin", 11, frames=40, image_sizes=sizes, action_noise=0.02)
    assert np.array_equal(clean.episode["action"], noisy.episode["action"])
    moved = np.abs(clean.episode["observation.state"] - noisy.episode["observation.state"])[:, :2]
    assert moved.max() > 0.005  # centimetres off the expert's path somewhere
    again = simulate_episode("touch_green", "robotwin", 11, frames=40, image_sizes=sizes, action_noise=0.02)
    assert np.array_equal(noisy.episode["observation.state"], again.episode["observation.state"])


def test_yaws_stay_within_thirty_degrees():
    from copper_probe.data.sim.env import YAW_RANGE, make_env

    assert YAW_RANGE == pytest.approx(math.pi / 6)
    for seed in range(20):
        with make_env("stack_red_on_blue", "robotwin", seed, image_sizes={c: (h, w) for c, h, w in SIZES}) as env:
            for body in ("red_block", "blue_block", "cube"):
                assert abs(env.body_yaw(body)) <= math.pi / 6 + 1e-6


def test_workers_give_the_same_dataset_and_the_recipe_names_it(tmp_path):
    cfg = SimulateConfig(("touch_green", "lift_cube"), 2, seed=3, frames=12, image_sizes=SIZES, action_noise=0.01)
    write_simulated_dataset(tmp_path / "one", cfg, video=False, progress=False)
    write_simulated_dataset(tmp_path / "two", cfg, video=False, progress=False, workers=2)
    assert dataset_fingerprint(tmp_path / "one") == dataset_fingerprint(tmp_path / "two")
    record = dataset_record(tmp_path / "one")
    assert str(tmp_path) not in json.dumps(record)
    cmd = record["recipe"]["command"]
    assert cmd.startswith("copper-probe simulate train_ds --tasks touch_green lift_cube --episodes-per-task 2")
    assert "--action-noise 0.01" in cmd and cmd.endswith("--image")
    # The command remakes the same bytes.
    args = cmd.split()[2:]
    args[0] = str(tmp_path / "three")
    assert main(["simulate", *args]) == 0
    assert dataset_fingerprint(tmp_path / "three") == record["fingerprint"]
    # Any change to a data file changes the fingerprint.
    data = sorted((tmp_path / "one" / "data").rglob("*.parquet"))[0]
    data.write_bytes(data.read_bytes() + b"\0")
    assert dataset_fingerprint(tmp_path / "one") != record["fingerprint"]


def test_simulate_command_spells_video_storage():
    cfg = {"tasks": ["lift_cube"], "episodes_per_task": 1, "layout": "libero", "seed": 0, "frames": 8, "fps": 10,
           "image_sizes": [], "masks": True, "action_noise": 0.0}
    assert simulate_command(cfg, {"video": True, "codec": "av1"}, "out") == (
        "copper-probe simulate out --tasks lift_cube --episodes-per-task 1 --layout libero --seed 0 --frames 8 "
        "--fps 10 --masks --video --codec av1"
    )


def test_list_tasks_and_the_default_of_all_four(tmp_path, capsys):
    assert main(["simulate", "--list-tasks"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [line.split()[0] for line in lines] == list(TASKS)
    assert lines[1].split(None, 1)[1] == TASKS["lift_cube"]
    assert main(["simulate", str(tmp_path / "ds"), "--episodes-per-task", "1", "--frames", "4", "--image",
                 "--image-size", "cam_high=16x16", "--image-size", "cam_left_wrist=16x16",
                 "--image-size", "cam_right_wrist=16x16"]) == 0  # fmt: skip
    summary = json.loads((tmp_path / "ds" / "simulation.json").read_text())
    assert summary["config"]["tasks"] == list(TASKS)
    assert main(["simulate"]) == 2
    assert "expected an output folder OUT" in capsys.readouterr().err


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"action_noise": -0.1}, "action noise: expected a standard deviation from 0 to 0.05 m"),
    ({"action_noise": 0.2}, "action noise: expected a standard deviation from 0 to 0.05 m"),
])  # fmt: skip
def test_bad_noise(kwargs, message):
    with pytest.raises(UserInputError, match=message):
        SimulateConfig(("lift_cube",), 1, **kwargs)


def test_bad_workers_is_one_line(tmp_path, capsys):
    assert main(["simulate", str(tmp_path / "x"), "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--workers: expected an integer from 1 to 64, got 0" in err
    assert not (tmp_path / "x").exists()


def test_world_flags_name_only_the_settings_that_differ_from_the_defaults():
    from copper_probe.data.sim.recipe import world_flags

    assert world_flags(None) == [] and world_flags({"blue_size": 0.04, "arm_start": "over", "finger_width": 0.024}) == []
    assert world_flags({"blue_size": 0.08, "push_mark": True, "finger_width": 0.05, "arm_start": "behind"}) == [
        "--blue-size", "0.08", "--arm-start", "behind", "--push-mark", "--finger-width", "0.05"]  # fmt: skip
