"""Two torchrun ranks (gloo, CPU) write the same export as one process."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from extract_helpers import tiny_setup

from copper_probe.cli import main


@pytest.mark.slow
def test_two_gloo_ranks_equal_one_process(tmp_path):
    threads = torch.get_num_threads()
    ckpt, ds, text = tiny_setup(tmp_path)
    args = [str(ckpt), "--dataset", str(ds), "--text-embeddings", str(text), "--threads", "1",
            "--frames-per-episode", "4"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "COPPER_PROBE_CACHE": str(tmp_path / "cache")}
    run = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "copper_probe",
         "extract", *args, "--out", str(tmp_path / "two")],
        env=env, capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    try:
        assert main(["extract", *args, "--out", str(tmp_path / "one")]) == 0
    finally:
        torch.set_num_threads(threads)
    one = {p.relative_to(tmp_path / "one"): p.read_bytes() for p in (tmp_path / "one").rglob("*") if p.is_file()}
    two = {p.relative_to(tmp_path / "two"): p.read_bytes() for p in (tmp_path / "two").rglob("*") if p.is_file()}
    assert sorted(one) == sorted(two)
    # Same batches per shard on every rank: equal bytes, not only equal to float rounding.
    assert [k for k in one if one[k] != two[k]] == []
