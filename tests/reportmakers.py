"""Small synthetic variants with known answers, written as real feature files and exports."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from copper_probe.io import save_feature_file, write_export
from copper_probe.io.synthetic import SyntheticSpec, synthetic_table
from copper_probe.reports.report import ReportConfig, subset_table

# Two tasks of four episodes: the smallest size whose per-task splits and rank 8 are feasible.
SPEC = dict(tasks=2, episodes_per_task=4, frames=24, frames_per_episode=4)
# Few splits and draws keep a report to a few seconds.
FAST = ReportConfig(n_splits=3, random_draws=2, probes=False)


def variant_file(folder: Path, variant: str, name: str | None = None, episodes: list[int] | None = None) -> Path:
    table = synthetic_table(SyntheticSpec(variant=variant, **SPEC))
    if episodes is not None:
        table = subset_table(table, episodes)
    return save_feature_file(table, folder / f"{name or variant}.npz")


def variant_export(folder: Path, variant: str, dataset: object) -> Path:
    table = synthetic_table(SyntheticSpec(variant=variant, **SPEC))
    return write_export(folder / f"{variant}-export", [table], provenance={"dataset": dataset, "checkpoint": {"path": "ck"}})


def listing(folder: Path) -> list[str]:
    """Every path under ``folder`` (hidden ones included), relative and sorted."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Run a module's reports on one torch thread, restoring the setting afterwards.

    On a loaded two-core machine, two threads waiting on each other make the many
    small eigendecompositions of a report tens of times slower than one thread.
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
