"""A dataset written by ``copper-probe simulate`` opens in real LeRobot.

``tests/fixtures/lerobot/simulated_h264`` was made with::

    copper-probe simulate tests/fixtures/lerobot/simulated_h264 --tasks lift_cube push_red_left \\
        --episodes-per-task 1 --frames 12 --seed 0

and ``simulated_h264_lerobot_read.{npz,json}`` is what LeRobot 0.4.4 returned for it
(``tools/make_lerobot_fixtures.py read``). The native reader must agree with LeRobot,
and simulating again must reproduce the committed dataset.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from copper_probe.cli import main
from copper_probe.data.lerobot import open_dataset

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot" / "simulated_h264"


def _evidence() -> tuple[dict[str, np.ndarray], dict]:
    with np.load(FIXTURE.parent / "simulated_h264_lerobot_read.npz") as data:
        arrays = {k: data[k] for k in data.files}
    return arrays, json.loads((FIXTURE.parent / "simulated_h264_lerobot_read.json").read_text())


def test_lerobot_read_the_simulated_dataset_as_the_native_reader_does():
    ds = open_dataset(FIXTURE)
    arrays, record = _evidence()
    assert record["codebase_version"] == ds.version == "v3.0"
    assert record["num_episodes"] == len(ds.episodes) == 2 and record["num_frames"] == 24
    assert sorted(record["camera_keys"]) == sorted(ds.cameras)
    assert record["tasks_per_frame"] == [e.task for e in ds.episodes for _ in range(e.length)]
    for key in ("observation.state", "action", "frame_index", "episode_index", "index", "task_index"):
        got = np.concatenate([ds.table(e.episode_index)[key] for e in ds.episodes])
        np.testing.assert_array_equal(got, arrays[key], err_msg=key)
    for key in ds.cameras:
        frames = np.concatenate([ds.frames(e.episode_index, range(e.length), [key])[key] for e in ds.episodes])
        diff = np.abs(frames[record["video_rows"]].astype(int) - arrays[key].astype(int))
        assert diff.max() <= 2, (key, diff.max())


def test_simulating_again_reproduces_the_committed_fixture(tmp_path):
    out = tmp_path / "sim"
    assert main(["simulate", str(out), "--tasks", "lift_cube", "push_red_left", "--episodes-per-task", "1",
                 "--frames", "12", "--seed", "0"]) == 0
    committed = sorted(p.relative_to(FIXTURE) for p in FIXTURE.rglob("*") if p.is_file())
    fresh = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert committed == fresh
    for rel in committed:
        if rel.name == "simulation.json":
            a, b = json.loads((FIXTURE / rel).read_text()), json.loads((out / rel).read_text())
            a.pop("out", None), b.pop("out", None)
            assert a == b
        elif rel.suffix == ".parquet" and _parquet_writer(FIXTURE / rel) != _parquet_writer(out / rel):
            # Another pyarrow writes the same table in other bytes (its version is in the file): compare what it holds.
            assert _parquet_content(FIXTURE / rel) == _parquet_content(out / rel), rel
        else:
            assert hashlib.sha256((FIXTURE / rel).read_bytes()).digest() == hashlib.sha256((out / rel).read_bytes()).digest(), rel


def _parquet_writer(path: Path) -> str:
    import pyarrow.parquet as pq

    return pq.ParquetFile(path).metadata.created_by


def _parquet_content(path: Path) -> tuple:
    """A parquet file's schema, key-value metadata (less the writing libraries' versions), row-group sizes and every
    column's values."""
    import pyarrow.parquet as pq

    f = pq.ParquetFile(path)
    table = f.read()
    meta = dict(table.schema.metadata or {})
    if b"pandas" in meta:
        pandas = json.loads(meta[b"pandas"])
        pandas.pop("creator", None), pandas.pop("pandas_version", None)
        meta[b"pandas"] = pandas
    groups = [f.metadata.row_group(i).num_rows for i in range(f.metadata.num_row_groups)]
    return str(table.schema.remove_metadata()), meta, groups, table.to_pydict()
