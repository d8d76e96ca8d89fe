"""The report's first section: what the comparison concludes.

One row per variant − baseline difference of each diagnostic's headline statistic
(temporal cosine at the main horizon, overlap and energy at the main rank, paired
cosine, probe R² and balanced accuracy), with its 95% interval, n and a verdict: higher
or lower when the interval excludes 0, not resolved when it contains 0. A geometry rank
at or above half the dimension (k/D ≥ 0.5, where overlap and energy tend to 1 by
construction) is shown but withheld from the verdicts. When the variants include
``full`` and ``no_future``, the paper's claims follow, stated as FINDINGS.md states
them, from the same numbers.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from copper_probe.diagnostics import COMPARED
from copper_probe.formatting import markdown_table, signed_interval
from copper_probe.reports.findings import paper_orderings, verdict

# The headline statistics of each compared document, in the order shown.
HEADLINE: dict[str, tuple[str, ...]] = {
    "temporal": ("cosine",),
    "geometry": ("overlap", "energy"),
    "paired": ("cosine",),
    "probe_action": ("r2",),
    "probe_perturbation": ("balanced_accuracy",),
}
MEANINGLESS_RANK = 0.5  # k/D at or above which a subspace statistic says nothing


def direction(stats: Mapping[str, Any] | None) -> str:
    """'higher', 'lower' or 'not resolved' for a paired difference with a 95% interval."""
    if stats is None or stats.get("low") is None:
        return "no interval (too few units)"
    if stats["low"] > 0:
        return "higher"
    if stats["high"] < 0:
        return "lower"
    return "not resolved"


def _measure(key: str, stat: str, comparison: Mapping[str, Any]) -> str:
    st = comparison["settings"]
    if key == "temporal":
        return f"temporal {stat} (Δ = {st['main_horizon']})"
    if key == "geometry":
        return f"perturbation–temporal {stat} (rank {st['rank']})"
    return {"paired": f"paired {stat} (clean vs perturbed)", "probe_action": "action-probe R²",
            "probe_perturbation": "nuisance-probe balanced accuracy"}.get(key, f"{key} {stat}")  # fmt: skip


def rank_ratio(documents: Mapping[str, Mapping[str, Any]], label: str, rep: str) -> tuple[int, int] | None:
    res = (documents.get(label, {}).get("geometry") or {}).get("results", {}).get(rep)
    if not isinstance(res, Mapping) or res.get("dim") in (None, 0):
        return None
    return int(res["rank"]), int(res["dim"])


def summary_rows(comparison: Mapping[str, Any], documents: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One record per (variant, document, representation, headline statistic)."""
    baseline = comparison["baseline"]
    h = comparison["settings"]["main_horizon"]
    rows: list[dict[str, Any]] = []
    for label, by_key in comparison["differences"].items():
        for spec in COMPARED:
            for rep, diff in by_key.get(spec.key, {}).items():
                if spec.per_horizon:
                    diff = next((r for r in diff if r.get("horizon") == h), None)
                if not isinstance(diff, Mapping):
                    continue
                ratio = rank_ratio(documents, baseline, rep) if spec.key == "geometry" else None
                withheld = ratio is not None and ratio[0] / ratio[1] >= MEANINGLESS_RANK
                for stat in HEADLINE.get(spec.key, spec.stats[:1]):
                    s = diff.get(stat)
                    if not isinstance(s, Mapping):
                        continue
                    rows.append({
                        "comparison": f"{label} − {baseline}", "document": spec.key, "rep": rep, "stat": stat,
                        "measure": _measure(spec.key, stat, comparison), "difference": s,
                        "k_over_d": None if ratio is None else f"{ratio[0]}/{ratio[1]}",
                        "verdict": (f"withheld: k/D = {ratio[0]}/{ratio[1]} ≥ {MEANINGLESS_RANK}, overlap and energy "
                                    "are near 1 by construction") if withheld else direction(s),
                    })  # fmt: skip
    return rows


def summary_markdown(comparison: Mapping[str, Any], documents: Mapping[str, Mapping[str, Any]],
                     focus: Mapping[str, Any] | None = None) -> list[str]:  # fmt: skip
    """The Summary section: the verdict table, then the paper's claims when the variants allow them."""
    rows = summary_rows(comparison, documents)
    out = ["## Summary", ""]
    if not rows:
        return out + [f"Only the baseline **{comparison['baseline']}** is present: nothing is compared.", ""]
    n_resolved = sum(r["verdict"] in ("higher", "lower") for r in rows)
    out += [f"{n_resolved} of {len(rows)} differences from **{comparison['baseline']}** are resolved: **higher** or "
            "**lower** when the 95% interval excludes 0, **not resolved** when it contains 0. Each is paired over the "
            "shared episodes (temporal, paired) or over the same splits (geometry, probes); n counts those units. "
            "The sections below hold every statistic, horizon and rank; provenance is at the end.", ""]
    table = [[r["comparison"], r["measure"], r["rep"], signed_interval(r["difference"]).split(" (n")[0],
              f"{r['difference'].get('n')} {r['difference'].get('unit', '')}".strip(),
              r["k_over_d"] or "", r["verdict"]] for r in rows]  # fmt: skip
    out += markdown_table(["comparison", "measure", "rep", "difference [95% CI]", "n", "k/D", "verdict"], table) + [""]
    labels = set(comparison["variants"])
    if comparison["baseline"] == "full" and "no_future" in labels:
        checks = paper_orderings(dict(comparison), dict(documents), dict(focus) if focus else None)
        claim_rows = []
        for c in checks:
            s = c["stats"]
            n = "—" if not isinstance(s, Mapping) else f"{s.get('n')} {s.get('unit', '')}".strip()
            claim_rows.append([c["claim"], c["difference"], signed_interval(s).split(" (n")[0] if s else "n/a", n,
                               verdict(s, c["expect"])])
        out += ["### The paper's claims", "",
                "Each claim as a paired difference; **reproduces** when its 95% interval excludes 0 on the paper's "
                "side, **opposite** on the other side, **not resolved** when it contains 0.", ""]
        out += markdown_table(["claim", "difference", "value [95% CI]", "n", "verdict"], claim_rows) + [""]
    return out
