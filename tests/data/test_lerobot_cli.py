"""``copper-probe dataset DS [--json]``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from copper_probe.cli import main

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot"


@pytest.mark.parametrize(
    "name,version,storage", [("v21_mixed", "v2.1", ["video", "image"]), ("v30_av1", "v3.0", ["video", "video"])]
)
def test_json_summary(capsys, name, version, storage):
    assert main(["dataset", str(FIXTURES / name), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"version", "fps", "tasks", "cameras", "episodes"} <= set(out)
    assert out["version"] == version and out["fps"] == 10
    assert out["tasks"] == [
        {"task_index": 0, "task": "push the red block to the left"},
        {"task_index": 1, "task": "lift the cube"},
    ]
    assert [c["key"] for c in out["cameras"]] == ["observation.images.image", "observation.images.wrist_image"]
    assert [c["storage"] for c in out["cameras"]] == storage
    assert [(c["height"], c["width"], c["channels"]) for c in out["cameras"]] == [(32, 40, 3), (24, 32, 3)]
    assert [(e["episode_index"], e["length"], e["task"]) for e in out["episodes"]] == [
        (0, 10, "push the red block to the left"),
        (1, 8, "lift the cube"),
        (2, 12, "push the red block to the left"),
    ]
    assert out["state"] == {"key": "observation.state", "shape": [4]}
    assert out["action"] == {"key": "action", "shape": [3]}
    assert out["total_frames"] == 30


def test_text_summary(capsys):
    assert main(["dataset", str(FIXTURES / "written_h264")]) == 0
    out = capsys.readouterr().out
    assert "LeRobot v3.0, 10 fps, robot synthetic" in out
    assert "episodes  3 (30 frames)" in out
    assert "observation.images.image  32x40x3  video h264" in out
    assert "state     observation.state (4,)" in out
    assert "action    action (3,)" in out
    assert "[1] lift the cube" in out


def test_missing_dataset(capsys, tmp_path):
    assert main(["dataset", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "does not exist or is not a folder" in err


def test_unknown_version(capsys, tmp_path):
    root = Path(shutil.copytree(FIXTURES / "v30_image", tmp_path / "ds"))
    info = json.loads((root / "meta" / "info.json").read_text())
    info["codebase_version"] = "v2.0"
    (root / "meta" / "info.json").write_text(json.dumps(info))
    assert main(["dataset", str(root), "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "found 'v2.0'" in captured.err and captured.err.count("\n") == 1
