"""``copper-probe simulate``: the written dataset, masks, determinism and every bad argument."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from copper_probe.cli import main
from copper_probe.data.lerobot import open_dataset
from copper_probe.data.sim.generate import (
    SimulateConfig,
    episode_seed,
    simulate_episode,
    write_simulated_dataset,
)
from copper_probe.errors import UserInputError

SIZES = ["--image-size", "cam_high=24x32", "--image-size", "cam_left_wrist=16x20", "--image-size", "cam_right_wrist=16x20"]
SIZE_DICT = {"cam_high": (24, 32), "cam_left_wrist": (16, 20), "cam_right_wrist": (16, 20)}
TASKS = ["lift_cube", "touch_green"]


def _simulate(out: Path, *extra: str) -> int:
    return main(["simulate", str(out), "--tasks", *TASKS, "--episodes-per-task", "1", "--frames", "6", *SIZES, *extra])


def test_image_mode_dataset_reads_back_exactly_with_aligned_masks(tmp_path, capsys):
    out = tmp_path / "ds"
    assert _simulate(out, "--image", "--masks", "--seed", "7") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary == {"out": str(out), "episodes": 2, "expert_successes": summary["expert_successes"], "seed": 7}
    ds = open_dataset(out)
    assert ds.version == "v3.0" and ds.fps == 10
    assert [e.length for e in ds.episodes] == [6, 6]
    assert [ds.tasks[e.task_index] for e in ds.episodes] == ["lift the cube", "touch the green target"]
    info = json.loads((out / "simulation.json").read_text())
    assert [e["seed"] for e in info["episodes"]] == [episode_seed(7, t, 0) for t in TASKS]
    mask_info = json.loads((out / "masks" / "info.json").read_text())
    assert mask_info["classes"] == ["background", "manipulated_object", "target", "gripper"]
    for index, task in enumerate(TASKS):
        expected = simulate_episode(task, "robotwin", episode_seed(7, task, 0), frames=6, image_sizes=SIZE_DICT, masks=True)
        table = ds.table(index, ["observation.state", "action"])
        np.testing.assert_array_equal(table["observation.state"], expected.episode["observation.state"])
        np.testing.assert_array_equal(table["action"], expected.episode["action"])
        frames = ds.frames(index, list(range(6)))
        for cam, (h, w) in SIZE_DICT.items():
            key = f"observation.images.{cam}"
            np.testing.assert_array_equal(frames[key], expected.episode[key])
            with np.load(out / "masks" / f"episode_{index:06d}" / f"{cam}.npz") as npz:
                mask = npz["mask"]
            assert mask.shape == (6, h, w) and mask.dtype == np.uint8
            np.testing.assert_array_equal(mask, expected.masks[cam])
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir()), "no staging folder left behind"


def test_same_seed_gives_identical_files(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert _simulate(a, "--image", "--masks") == 0
    assert _simulate(b, "--image", "--masks") == 0
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files_a == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert any(p.suffix == ".npz" for p in files_a) and any(p.suffix == ".parquet" for p in files_a)
    for rel in files_a:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


def test_video_mode_within_codec_error(tmp_path, capsys):
    out = tmp_path / "video"
    assert main(["simulate", str(out), "--tasks", "push_red_left", "--episodes-per-task", "1", "--frames", "6",
                 "--layout", "libero", "--image-size", "image=32x32", "--image-size", "wrist_image=32x32"]) == 0
    capsys.readouterr()
    ds = open_dataset(out)
    assert ds.cameras["observation.images.image"].storage == "video"
    expected = simulate_episode("push_red_left", "libero", episode_seed(0, "push_red_left", 0), frames=6,
                                image_sizes={"image": (32, 32), "wrist_image": (32, 32)})
    frames = ds.frames(0, list(range(6)))
    for key in ("observation.images.image", "observation.images.wrist_image"):
        err = np.abs(frames[key].astype(float) - expected.episode[key].astype(float)).mean()
        assert err < 8.0, (key, err)


def test_overwrite_replaces_a_dataset(tmp_path, capsys):
    out = tmp_path / "ds"
    assert _simulate(out, "--image") == 0
    assert _simulate(out, "--image", "--seed", "3") == 2
    assert "exists and is not empty" in capsys.readouterr().err
    assert _simulate(out, "--image", "--seed", "3", "--overwrite") == 0
    assert json.loads((out / "simulation.json").read_text())["config"]["seed"] == 3


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--tasks", "fly", "--episodes-per-task", "1"],
         "unknown task 'fly': expected one of push_red_left, lift_cube, stack_red_on_blue, touch_green"),
        (["--tasks", "lift_cube", "--episodes-per-task", "1", "--layout", "aloha"],
         "unknown layout 'aloha': expected one of robotwin, libero"),
        (["--tasks", "lift_cube", "--episodes-per-task", "0"], "episodes per task: expected an integer >= 1, got 0"),
        (["--tasks", "lift_cube", "lift_cube", "--episodes-per-task", "1"], "tasks: expected each task once"),
        (["--tasks", "lift_cube", "--episodes-per-task", "1", "--frames", "1"], "frames: expected an integer from 2"),
        (["--tasks", "lift_cube", "--episodes-per-task", "1", "--seed", "-2"], "seed: expected an integer from 0"),
        (["--tasks", "lift_cube", "--episodes-per-task", "1", "--image-size", "cam_high:64x80"],
         "--image-size: expected CAMERA=HEIGHTxWIDTH"),
        (["--tasks", "lift_cube", "--episodes-per-task", "1", "--image-size", "image=64x64"],
         r"image size for unknown camera\(s\) \['image'\] in layout robotwin"),
        (["--tasks", "lift_cube", "--episodes-per-task", "1", "--image-size", "cam_high=63x80"],
         "video storage needs even image sizes"),
        (["--tasks", "lift_cube", "--episodes-per-task", "1", "--codec", "vp9"], "invalid choice: 'vp9'"),
        (["--tasks", "lift_cube", "--episodes-per-task", "1", "--blue-size", "0.2"],
         r"blue size: expected the side of the blue block's base from 0.04 to 0.1 m, got 0.2; pass e.g. --blue-size"),
        (["--tasks", "lift_cube", "--episodes-per-task", "1", "--arm-start", "above"],
         r"arm start: expected one of over, behind, got 'above'; pass e.g. --arm-start behind \(default over\)"),
        (["--tasks", "lift_cube", "--episodes-per-task", "1", "--finger-width", "0.1"],
         r"finger width: expected the width of each finger pad from 0.024 to 0.06 m, got 0.1; pass e.g. --finger-width"),
    ],
)
def test_bad_arguments_exit_2_and_write_nothing(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    assert main(["simulate", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("copper-probe: error:") and err.count("\n") == 1
    assert re.search(message, err), err
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_output_folder_checks(tmp_path, capsys):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    assert main(["simulate", str(busy), "--tasks", "lift_cube", "--episodes-per-task", "1"]) == 2
    err = capsys.readouterr().err
    assert "exists and is not empty" in err and "pass --overwrite" in err
    assert main(["simulate", str(busy), "--tasks", "lift_cube", "--episodes-per-task", "1", "--overwrite"]) == 2
    assert "is not a LeRobot dataset (no meta/info.json)" in capsys.readouterr().err
    assert (busy / "notes.txt").read_text() == "mine"
    afile = tmp_path / "file"
    afile.write_text("x")
    assert main(["simulate", str(afile), "--tasks", "lift_cube", "--episodes-per-task", "1"]) == 2
    assert "expected a folder, got a file" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["simulate", str(empty), "--tasks", "touch_green", "--episodes-per-task", "1", "--frames", "3", "--image", *SIZES]) == 0
    assert (empty / "meta" / "info.json").is_file()


def test_config_validation_from_python(tmp_path):
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("x")
    config = SimulateConfig(tasks=("lift_cube",), episodes_per_task=1, frames=2)
    with pytest.raises(UserInputError, match="exists and is not empty: expected a new or empty folder; pass --overwrite"):
        write_simulated_dataset(tmp_path / "busy", config)
    with pytest.raises(UserInputError, match="video storage needs even image sizes"):
        write_simulated_dataset(tmp_path / "new", SimulateConfig(("lift_cube",), 1, image_sizes=(("cam_high", 9, 10),)))
    with pytest.raises(UserInputError, match="episodes per task: expected an integer >= 1, got 0"):
        SimulateConfig(tasks=("lift_cube",), episodes_per_task=0)
    with pytest.raises(UserInputError, match="tasks: expected at least one of push_red_left"):
        SimulateConfig(tasks=(), episodes_per_task=1)
    with pytest.raises(UserInputError, match="fps: expected an integer from 1 to 50, got 0"):
        SimulateConfig(tasks=("lift_cube",), episodes_per_task=1, fps=0)
    with pytest.raises(UserInputError, match="unknown layout 'x'"):
        SimulateConfig(tasks=("lift_cube",), episodes_per_task=1, layout="x")
    with pytest.raises(UserInputError, match="unknown task 'y'"):
        episode_seed(0, "y", 0)
    assert episode_seed(0, "lift_cube", 0) != episode_seed(0, "lift_cube", 1) != episode_seed(1, "lift_cube", 1)


def test_help_lists_simulate(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    assert "--episodes-per-task" in capsys.readouterr().out
