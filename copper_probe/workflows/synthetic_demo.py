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
from copper_probe.diagnostics import geometry, paired, probes, temporal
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
    steps = [(v, c) for v in SYNTHETIC_VARIANTS for c in ("temporal", "geometry", "paired", "probe_action", "probe_perturbation")]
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
        if command == "temporal":
            doc = temporal.run(table, temporal.TemporalOptions(DEFAULT_HORIZONS))
        elif command == "geometry":
            doc = geometry.document(table, GeometryConfig(seed=seed))
        elif command == "paired":
            doc = paired.run(table)
        elif command == "probe_action":
            doc = probes.document(table, "action", ProbeConfig(seed=seed))
        else:
            doc = probes.document(table, "perturbation", ProbeConfig(seed=seed), reps=["z", "v"])
        doc["synthetic"] = dataclasses.asdict(specs[variant])
        dest = root / variant / f"{command}.json"
        write_json(doc, dest)
        docs.setdefault(variant, {})[command] = doc
        paths.setdefault(variant, {})[command] = str(dest)
    report = root / "report.md"
    atomic_write_text(report, comparison_report("copper-probe demo", docs, PREFACE))
    return {"report": str(report), "documents": paths, "features": features}
