"""A Markdown report comparing variants, built from the result documents."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any


def _f(x: float | None) -> str:
    return "—" if x is None else f"{x:.3f}"


def _pm(s: Mapping[str, Any] | None) -> str:
    if not s or s.get("mean") is None:
        return "—"
    return _f(s["mean"]) if s.get("sd") is None else f"{_f(s['mean'])} ± {_f(s['sd'])}"


def _table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|",
            *("| " + " | ".join(r) + " |" for r in rows)]


def comparison_report(title: str, docs: Mapping[str, Mapping[str, Mapping[str, Any]]], preface: str = "") -> str:
    """Markdown with one section per diagnostic and one row per variant.

    Args:
        title: the report's heading.
        docs: variant -> command name (``temporal``, ``geometry``, ``paired``,
            ``probe_action``, ``probe_perturbation``) -> result document.
        preface: Markdown placed under the title (what the inputs are).
    """
    out = [f"# {title}", ""]
    if preface:
        out += [preface, ""]
    variants = list(docs)
    temporal = {v: d["temporal"] for v, d in docs.items() if "temporal" in d}
    if temporal:
        out += ["## Temporal stability of z (cosine / displacement, 95% CI over episodes)", ""]
        horizons = [r["horizon"] for r in next(iter(temporal.values()))["results"]["z"]]
        rows = []
        for v, d in temporal.items():
            for rep, rws in d["results"].items():
                rows.append([v, rep, str(rws[0]["episodes"]),
                             *(f"{_f(r['cosine_mean'])} ± {_f(r['cosine_ci95'])} / {_f(r['displacement_mean'])}" for r in rws)])
        out += _table(["variant", "rep", "episodes", *(f"Δ={h}" for h in horizons)], rows) + [""]
    geometry = {v: d["geometry"] for v, d in docs.items() if "geometry" in d}
    if geometry:
        first = next(iter(geometry.values()))["results"]["z"]
        out += [f"## Perturbation–temporal geometry of z at rank {first['rank']} "
                f"({first['space']} space, D = {first['dim']}; mean ± sd over splits)", ""]
        keys = ("overlap", "energy", "overlap_heldout", "energy_pooled", "random_overlap", "random_energy")
        rows = [[v, *(_pm(d["results"]["z"][k]) for k in keys)] for v, d in geometry.items()]
        out += _table(["variant", *keys], rows) + [""]
        out += ["Overlap across the rank sweep:", ""]
        ranks = [s["rank"] for s in first["sweep"]]
        rows = [[v, *(_f(s["overlap"]["mean"]) for s in d["results"]["z"]["sweep"])] for v, d in geometry.items()]
        rows.append(["random (k/D)", *(_f(s["random_expectation"]) for s in first["sweep"])])
        out += _table(["variant", *(f"k={k}" for k in ranks)], rows) + [""]
    paired = {v: d["paired"] for v, d in docs.items() if "paired" in d}
    if paired:
        out += ["## Paired clean/perturbed distances (mean ± sd over pairs)", ""]
        rows = [[v, rep, _pm(r["normalized_l2"]), _pm(r["cosine"])] for v, d in paired.items() for rep, r in d["results"].items()]
        out += _table(["variant", "rep", "normalized L2", "cosine"], rows) + [""]
    act = {v: d["probe_action"] for v, d in docs.items() if "probe_action" in d}
    if act:
        out += ["## Linear action probe (R² on held-out episodes, mean ± sd over splits)", ""]
        rows = [[v, rep, _pm(r["r2"]), _pm(r["r2_variance_weighted"])] for v, d in act.items() for rep, r in d["results"].items()]
        out += _table(["variant", "rep", "R² (uniform)", "R² (variance-weighted)"], rows) + [""]
    nui = {v: d["probe_perturbation"] for v, d in docs.items() if "probe_perturbation" in d}
    if nui:
        out += ["## Nuisance probe (balanced accuracy of perturbation identity)", ""]
        rows = [[v, rep, _pm(r["balanced_accuracy"]), _f(r["chance"])] for v, d in nui.items() for rep, r in d["results"].items()]
        out += _table(["variant", "rep", "balanced accuracy", "chance"], rows) + [""]
    out += ["## Provenance", ""]
    for v in variants:
        for name, d in docs[v].items():
            out.append(f"- {v} / {name}: input `{d['input'].get('path')}` (sha256 `{d['input'].get('sha256', '')[:16]}…`), "
                       f"copper-probe {d['toolkit']['version']}, {len(d['episodes'])} episodes")
    return "\n".join(out) + "\n"
