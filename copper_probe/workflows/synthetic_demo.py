"""Synthetic known-answer demo (``copper-probe demo --synthetic``).

Representations with planted geometry (:mod:`copper_probe.io.synthetic`): a
``shaped`` variant whose perturbation changes are orthogonal to its temporal
changes and an ``unshaped`` one whose perturbation changes lie inside them. The
report therefore has known answers: overlap and energy near 0 versus near 1. The
default demo, on the shipped trained variants, is :mod:`copper_probe.workflows.demo`.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path
from typing import Any

from tqdm import tqdm

from copper_probe._atomic import atomic_write_text
from copper_probe.diagnostics import COMPARED
from copper_probe.diagnostics.base import write_json
from copper_probe.io import load_feature_file, save_feature_file
from copper_probe.io.synthetic import SYNTHETIC_VARIANTS, SyntheticSpec, synthetic_table
from copper_probe.metrics.geometry import GeometryConfig
from copper_probe.metrics.probes import ProbeConfig
from copper_probe.metrics.temporal import DEFAULT_HORIZONS
from copper_probe.reports.markdown import comparison_report

logger = logging.getLogger(__name__)

PREFACE = (
    "These representations are **synthetic**, with planted geometry, not extracted from a trained policy: "
    "`shaped` perturbs z orthogonally to its temporal changes, `unshaped` inside them (and drifts faster). "
    "Every diagnostic below is the toolkit's real computation on feature files written to `features/`; "
    "the expected answers are overlap and energy near 0 for `shaped` and near 1 for `unshaped`, random "
    "baselines at k/D, and perturbation identity decodable from both."
)


@dataclasses.dataclass(frozen=True)
class _Settings:
    """What the demo fixes for every diagnostic (a :class:`~copper_probe.diagnostics.base.ComparisonSettings`)."""

    seed: int
    horizons: tuple[int, ...] = DEFAULT_HORIZONS
    stride: int = 1

    def geometry_config(self) -> GeometryConfig:
        return GeometryConfig(seed=self.seed)

    def probe_config(self) -> ProbeConfig:
        return ProbeConfig(seed=self.seed)


def run_synthetic_demo(
    out: str | os.PathLike[str],
    seed: int = 0,
    episodes_per_task: int = 5,
    frames: int = 48,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Write feature files, result documents and ``report.md`` under ``out``.

    Args:
        out: output folder.
        seed: seed of the synthetic data, the splits and the random baseline.
        episodes_per_task: episodes in each of the four tasks.
        frames: frames per episode.

    Returns:
        ``{"report": path, "documents": {variant: {command: path}}, "features": {variant: path}}``.
    """
    root = Path(out)
    by_key = {c.key: c for c in COMPARED}
    settings = _Settings(seed)
    steps = [(v, c) for v in SYNTHETIC_VARIANTS for c in by_key]
    docs: dict[str, dict[str, dict]] = {}
    paths: dict[str, dict[str, str]] = {}
    features: dict[str, str] = {}
    specs: dict[str, SyntheticSpec] = {}
    bar = tqdm(steps, desc="demo", unit="step", disable=not show_progress)
    for variant, command in bar:
        bar.set_postfix_str(f"{variant}/{command}")
        if variant not in features:
            spec = specs[variant] = SyntheticSpec(
                variant=variant, seed=seed, episodes_per_task=episodes_per_task, frames=frames)
            path = save_feature_file(synthetic_table(spec), root / "features" / f"{variant}.npz")
            features[variant] = str(path)
            logger.info("wrote %s (%s)", path, dataclasses.asdict(spec))
        table = load_feature_file(features[variant])
        compared = by_key[command]
        # The nuisance probe on its comparison representations (z, v); the others on their defaults.
        reps = list(compared.default_reps) if command == "probe_perturbation" else None
        doc = compared.document(table, settings, reps, None)
        doc["synthetic"] = dataclasses.asdict(specs[variant])
        dest = root / variant / f"{command}.json"
        write_json(doc, dest)
        docs.setdefault(variant, {})[command] = doc
        paths.setdefault(variant, {})[command] = str(dest)
    report = root / "report.md"
    atomic_write_text(report, comparison_report("copper-probe demo", docs, PREFACE))
    return {"report": str(report), "documents": paths, "features": features}
