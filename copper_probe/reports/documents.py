"""Result documents: one JSON-able dict per diagnostic, with provenance.

Each ``*_document`` function is what the matching CLI command computes; the CLI only
loads the input, calls it, prints the table and writes the JSON. Layout
(PROTOCOL.md sections 8 and 9)::

    {"command", "toolkit": {"name", "version"}, "input": {"path", "format", "sha256"},
     "checkpoint", "dataset", "variant", "episodes", "settings", "readings", "results"}

No timestamps or host names enter a document, so two runs on the same inputs give
byte-identical JSON.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from copper_probe import __version__
from copper_probe._atomic import atomic_write_text
from copper_probe.errors import UserInputError
from copper_probe.io.table import POOLED_REPS, RepresentationTable, flatten_rep
from copper_probe.metrics.geometry import GeometryConfig, geometry
from copper_probe.metrics.paired import paired
from copper_probe.metrics.probes import ProbeConfig, action_probe, nuisance_probe, parse_rep
from copper_probe.metrics.temporal import episode_temporal, frame_spacing, temporal_rows

PROBE_TARGETS = ("action", "perturbation")


def _provenance(table: RepresentationTable, command: str, variant: str | None) -> dict[str, Any]:
    prov = dict(table.source.get("provenance", {}) or {})
    return {
        "command": command,
        "toolkit": {"name": "copper-probe", "version": __version__},
        "input": {k: table.source[k] for k in ("path", "format", "sha256") if k in table.source},
        "checkpoint": prov.get("checkpoint"),
        "dataset": prov.get("dataset"),
        "variant": variant if variant is not None else table.variant,
        "episodes": table.episodes(),
    }


def _pooling(reps: Sequence[str]) -> dict[str, str]:
    return {r: ("mean over tokens" if r in POOLED_REPS else "flattened token-major") for r in reps}


def resolve_reps(
    table: RepresentationTable, requested: Sequence[str] | None, default: Sequence[str], perturbed: bool = False
) -> list[str]:
    """The representations to analyse: explicit ones must exist; defaults keep those present.

    With ``perturbed``, a default representation must also have perturbed views.
    """
    if requested:
        for rep in requested:
            for part in parse_rep(rep):
                table.require_rep(part)
                if perturbed:
                    table.require_perturbed(part)
        return list(requested)
    p_reps = table.perturbed.reps if table.perturbed is not None else {}
    have = [
        r for r in default
        if all(p in table.reps and (not perturbed or p in p_reps) for p in parse_rep(r))
    ]
    if perturbed and not p_reps:
        table.require_perturbed(default[0])
    if not have:
        raise UserInputError(
            f"none of the default representations {', '.join(default)} is in the input "
            f"(it holds {', '.join(sorted(table.reps))}); pass --rep"
        )
    return have


def temporal_document(
    table: RepresentationTable,
    horizons: Sequence[int],
    stride: int = 1,
    reps: Sequence[str] | None = None,
    variant: str | None = None,
) -> dict[str, Any]:
    """The ``temporal`` result: per representation a list of the paper's rows."""
    names = resolve_reps(table, reps, ("z", "v"))
    results = {}
    for rep in names:
        if "+" in rep:
            raise UserInputError(f"temporal takes single representations, got '{rep}'; pass --rep z,v")
        per_ep = episode_temporal(flatten_rep(rep, table.reps[rep]), table.episode, table.frame, horizons, stride)
        results[rep] = temporal_rows(per_ep, horizons)
    spacing = frame_spacing(table.episode, table.frame, stride)
    doc = _provenance(table, "temporal", variant)
    doc["settings"] = {"horizons": sorted(int(h) for h in horizons), "stride": stride, "reps": names}
    doc["readings"] = {
        "horizon_unit": "recorded frames after the stride (frame-id spacing in frame_spacing)",
        "pooling": _pooling(names),
        "normalisation": "unit vectors per frame",
        "ci": "Student t, 95%, sd with ddof 1, across episodes",
    }
    doc["frame_spacing"] = spacing
    doc["results"] = results
    return doc


def geometry_document(
    table: RepresentationTable, cfg: GeometryConfig, reps: Sequence[str] | None = None, variant: str | None = None
) -> dict[str, Any]:
    """The ``geometry`` result: per representation the object of PROTOCOL.md section 5."""
    names = resolve_reps(table, reps, ("z",), perturbed=True)
    doc = _provenance(table, "geometry", variant)
    doc["settings"] = {**dataclasses.asdict(cfg), "reps": names}
    doc["readings"] = {
        "space": cfg.space,
        "space_alternative": "flat" if cfg.space == "channel" else "channel",
        "scale": "unit vectors" if cfg.unit else "raw",
        "bases": "uncentred leading left singular vectors, fitted on training episodes",
        "overlap": "both bases from training episodes; overlap_heldout fits U_N on held-out episodes",
        "temporal_pairs": cfg.temporal_pairs,
        "random_baseline": f"{cfg.random_draws} Haar-random subspaces seeded with {cfg.seed}, shared by all splits",
    }
    doc["results"] = {rep: geometry(table, rep, cfg) for rep in names}
    return doc


def paired_document(table: RepresentationTable, reps: Sequence[str] | None = None, variant: str | None = None) -> dict[str, Any]:
    """The ``paired`` result: per representation ``normalized_l2`` and ``cosine``."""
    names = resolve_reps(table, reps, ("z", "v", "f", "f_k"), perturbed=True)
    doc = _provenance(table, "paired", variant)
    doc["settings"] = {"reps": names}
    doc["readings"] = {"pooling": _pooling(names), "statistic": "mean over clean/perturbed pairs"}
    doc["results"] = {rep: paired(table, rep) for rep in names}
    return doc


def probe_document(
    table: RepresentationTable,
    target: str,
    cfg: ProbeConfig,
    reps: Sequence[str] | None = None,
    variant: str | None = None,
) -> dict[str, Any]:
    """The ``probe`` result: ``r2`` / ``r2_variance_weighted`` or ``balanced_accuracy`` per representation."""
    if target not in PROBE_TARGETS:
        raise UserInputError(f"--target must be one of {', '.join(PROBE_TARGETS)}, got '{target}'")
    defaults = ("z", "v", "z+v", "f", "f_k")
    names = resolve_reps(table, reps, defaults, perturbed=target == "perturbation")
    doc = _provenance(table, "probe", variant)
    doc["settings"] = {**dataclasses.asdict(cfg), "target": target, "reps": names}
    doc["readings"] = {
        "pooling": _pooling(sorted({p for r in names for p in parse_rep(r)})),
        "actions": "as stored in the input",
        "standardisation": "training statistics of each fit",
        "strength": "grouped cross-validation inside the training episodes",
    }
    fn = action_probe if target == "action" else nuisance_probe
    doc["results"] = {rep: fn(table, rep, cfg) for rep in names}
    return doc


def write_json(doc: Mapping[str, Any], dest: str | os.PathLike[str]) -> str:
    """Serialise ``doc`` deterministically; ``-`` returns the text for stdout, else writes atomically."""
    text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    if str(dest) != "-":
        try:
            atomic_write_text(Path(dest), text)
        except OSError as exc:
            raise UserInputError(f"cannot write {dest}: {exc.strerror}; choose a writable --json path") from exc
    return text


def temporal_csv(doc: Mapping[str, Any], rep: str, variant: str) -> str:
    """The paper's figure-script layout: ``variant,horizon,episodes,cosine_mean,cosine_ci95``."""
    lines = ["variant,horizon,episodes,cosine_mean,cosine_ci95"]
    for row in doc["results"][rep]:
        mean = "" if row["cosine_mean"] is None else repr(row["cosine_mean"])
        ci = "" if row["cosine_ci95"] is None else repr(row["cosine_ci95"])
        lines.append(f"{variant},{row['horizon']},{row['episodes']},{mean},{ci}")
    return "\n".join(lines) + "\n"
