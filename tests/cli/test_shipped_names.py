"""A shipped variant is accepted by name wherever a checkpoint is; init -> temporal works."""

from __future__ import annotations

import os

import pytest

from copper_probe.cli import main
from copper_probe.errors import UserInputError
from copper_probe.models.shipped import (
    resolve_checkpoint,
    shipped_name,
    shipped_names,
    variants_root,
)


def test_names_resolve_and_a_path_wins(tmp_path, monkeypatch):
    assert "full" in shipped_names()
    assert resolve_checkpoint("full") == variants_root() / "full"
    assert shipped_name(variants_root() / "full") == "full" and shipped_name(tmp_path) is None
    monkeypatch.chdir(tmp_path)
    (tmp_path / "full").mkdir()
    assert resolve_checkpoint("full") == tmp_path.joinpath("full").relative_to(tmp_path)
    with pytest.raises(UserInputError, match="neither a path nor a shipped variant; expected a checkpoint folder or one of full"):
        resolve_checkpoint("fulll")


def test_inspect_takes_a_name(capsys):
    assert main(["inspect", "full"]) == 0
    assert "full" in capsys.readouterr().out


def test_init_then_temporal_needs_no_hand_made_file(tmp_path, capsys):
    from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset

    ds = tmp_path / "ds"
    sizes = (("cam_high", 32, 48), ("cam_left_wrist", 16, 32), ("cam_right_wrist", 16, 32))
    write_simulated_dataset(ds, SimulateConfig(("lift_cube", "touch_green"), 2, frames=36, image_sizes=sizes),
                            video=False, progress=False)  # fmt: skip
    ckpt = tmp_path / "ckpt"
    assert main(["init", "--preset", "tiny-robotwin", str(ckpt), "--dataset", str(ds)]) == 0
    assert (ckpt / "text_embeddings.safetensors").is_file()
    os.environ.setdefault("MUJOCO_GL", "egl")
    assert main(["temporal", str(ckpt), "--dataset", str(ds), "--horizons", "1,2"]) == 0
    assert "cosine" in capsys.readouterr().out


def test_evaluate_a_shipped_variant_by_name_with_no_dataset(tmp_path, capsys):
    """On a machine that never saw the training dataset: closed loop only, and the held-out chunks remade."""
    import json

    out = tmp_path / "e.json"
    assert main(["evaluate", "full", "--closed-loop-only", "--rollouts", "1", "--max-frames", "8",
                 "--json", str(out)]) == 0  # fmt: skip
    doc = json.loads(out.read_text())
    assert doc["variants"]["full"]["checkpoint"] == "full" and "chunk_error" not in doc["variants"]["full"]
    assert main(["evaluate", "full", "--rollouts", "0", "--json", str(out)]) == 0
    ce = json.loads(out.read_text())["variants"]["full"]["chunk_error"]
    assert ce["source"] == "remade from the recorded recipe" and ce["policy"]["n"] == len(ce["episodes"])
