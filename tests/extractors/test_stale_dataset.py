"""A dataset re-simulated in the same folder is a new dataset: no stale export is reused or resumed."""

from __future__ import annotations

import json

import pytest

from copper_probe.cli import main
from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset
from copper_probe.extractors.copper import dataset_files_sha256

SIZES = (("cam_high", 32, 48), ("cam_left_wrist", 16, 32), ("cam_right_wrist", 16, 32))


def _simulate(ds, seed):
    write_simulated_dataset(ds, SimulateConfig(("lift_cube", "touch_green"), 2, seed=seed, frames=36, image_sizes=SIZES),
                            video=False, progress=False, overwrite=True)  # fmt: skip


def test_resimulated_data_gives_fresh_numbers(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("COPPER_PROBE_CACHE", str(tmp_path / "cache"))
    ds = tmp_path / "ds"
    _simulate(ds, 1)
    first_id = dataset_files_sha256(ds)
    ckpt = tmp_path / "ckpt"
    assert main(["init", "--preset", "tiny-robotwin", str(ckpt), "--dataset", str(ds)]) == 0
    assert main(["temporal", str(ckpt), "--dataset", str(ds), "--json", str(tmp_path / "a.json")]) == 0
    _simulate(ds, 2)  # same info.json, other episodes
    assert dataset_files_sha256(ds) != first_id
    assert main(["temporal", str(ckpt), "--dataset", str(ds), "--json", str(tmp_path / "b.json")]) == 0
    a, b = (json.loads((tmp_path / n).read_text()) for n in ("a.json", "b.json"))
    assert a["results"] != b["results"]
    # An export of the old data is not resumed with the new data.
    export = tmp_path / "export"
    _simulate(ds, 1)
    assert main(["extract", str(ckpt), "--dataset", str(ds), "--out", str(export)]) == 0
    _simulate(ds, 2)
    capsys.readouterr()
    assert main(["extract", str(ckpt), "--dataset", str(ds), "--out", str(export)]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_the_identity_ignores_mtimes_and_masks(tmp_path):
    import os
    import shutil

    ds = tmp_path / "ds"
    _simulate(ds, 3)
    before = dataset_files_sha256(ds)
    copy = tmp_path / "copy"
    shutil.copytree(ds, copy)
    for p in copy.rglob("*"):
        if p.is_file():
            os.utime(p, (1, 1))
    assert dataset_files_sha256(copy) == before
    (ds / "data" / "extra.txt").write_text("x")
    assert dataset_files_sha256(ds) != before


@pytest.mark.parametrize("size", [10, 3 << 20])
def test_video_files_are_hashed_at_both_ends(tmp_path, size):
    root = tmp_path / "ds"
    (root / "videos").mkdir(parents=True)
    f = root / "videos" / "v.mp4"
    f.write_bytes(b"\0" * size)
    before = dataset_files_sha256(root)
    data = bytearray(f.read_bytes())
    data[-1] = 1
    f.write_bytes(bytes(data))
    assert dataset_files_sha256(root) != before
