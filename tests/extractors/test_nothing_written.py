"""A failure found after planning leaves the output place as it was; damaged weights are refused before it."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from copper_probe.cli import main

sys.path.insert(0, str(Path(__file__).resolve().parent))
import extract_helpers as helpers  # noqa: E402


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return helpers.tiny_setup(tmp_path_factory.mktemp("nothing"))


@pytest.fixture(scope="module")
def video_dataset(tmp_path_factory):
    """Two episodes per task stored as H.264 videos, with one camera's video file missing."""
    from copper_probe.data.lerobot_write import write_dataset

    rng = np.random.default_rng(0)
    episodes = []
    for task in helpers.TASKS:
        for _ in range(2):
            ep = {"task": task}
            for name, h, w in helpers.CAMERAS:
                ep[f"observation.images.{name}"] = helpers._frames(rng, 40, h, w)
            t = np.arange(40, dtype=np.float32)[:, None]
            ep["observation.state"] = np.sin(t / 7 + rng.uniform(0, 3, (1, 14))).astype(np.float32)
            ep["action"] = np.cos(t / 5 + rng.uniform(0, 3, (1, 14))).astype(np.float32)
            episodes.append(ep)
    root = write_dataset(tmp_path_factory.mktemp("video") / "ds", episodes, fps=10, video=True)
    (root / "videos" / "observation.images.cam_left_wrist" / "chunk-000" / "file-000.mp4").unlink()
    return root


def _extract(ckpt, ds, text, out):
    return main(["extract", str(ckpt), "--dataset", str(ds), "--text-embeddings", str(text), "--out", str(out)])


@pytest.mark.parametrize("existing", [False, True])
def test_a_missing_video_leaves_nothing_behind(setup, video_dataset, tmp_path, capsys, existing):
    ckpt, _, text = setup
    out = tmp_path / "new" / "exp"
    if existing:
        out.mkdir(parents=True)
    assert _extract(ckpt, video_dataset, text, out) == 2
    err = capsys.readouterr().err
    assert "expected the video" in err and "cam_left_wrist/chunk-000/file-000.mp4" in err and "found nothing" in err
    if existing:
        assert out.is_dir() and list(out.iterdir()) == []  # the user's folder stays, empty as it was
    else:
        assert list(tmp_path.iterdir()) == []  # every folder this run made is gone


def test_a_failure_after_a_finished_shard_keeps_it_for_resuming(setup, tmp_path, monkeypatch):
    """Finished shards are what a rerun resumes from: a later failure must not remove them."""
    from copper_probe.extractors import pipeline

    ckpt, ds, text = setup
    calls = {"n": 0}
    real = pipeline.compute_shard

    def fail_second(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("simulated crash in the second shard")
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline, "compute_shard", fail_second)
    out = tmp_path / "exp"
    argv = ["extract", str(ckpt), "--dataset", str(ds), "--text-embeddings", str(text), "--out", str(out),
            "--episodes-per-shard", "1"]  # fmt: skip
    assert main(argv) == 1
    assert (out / "extraction.json").is_file()
    assert len(list((out / "shards").glob("shard-*.safetensors"))) == 1
    monkeypatch.setattr(pipeline, "compute_shard", real)
    assert main(argv) == 0 and (out / "manifest.json").is_file()


def test_nan_weights_are_refused_by_name_before_planning(setup, tmp_path, capsys):
    ckpt, ds, text = setup
    damaged = tmp_path / "ckpt"
    damaged.mkdir()
    (damaged / "config.json").write_bytes((ckpt / "config.json").read_bytes())
    tensors = load_file(ckpt / "model.safetensors")
    key = sorted(k for k, v in tensors.items() if v.is_floating_point())[3]
    tensors[key] = tensors[key].clone()
    tensors[key].view(-1)[:2] = torch.tensor([float("nan"), float("inf")])
    save_file(tensors, damaged / "model.safetensors")
    out = tmp_path / "exp"
    assert _extract(damaged, ds, text, out) == 2
    err = capsys.readouterr().err
    assert f"weight '{key}' holds 2 NaN or inf values of {tensors[key].numel()}; the checkpoint is damaged" in err
    assert err.count("\n") == 1 and not out.exists()
