"""Plain-text tables of the result documents, for the terminal and the reports."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any


def _fmt(x: float | None, digits: int = 3) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def _stat(s: Mapping[str, Any] | None, digits: int = 3) -> str:
    if s is None:
        return "—"
    sd = s.get("sd")
    return _fmt(s["mean"], digits) if sd is None else f"{_fmt(s['mean'], digits)} ± {_fmt(sd, digits)}"


def render(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """Left-aligned first column, right-aligned others, a rule under the header."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)]

    def line(cells: Sequence[str]) -> str:
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    return "\n".join([line(headers), "  ".join("-" * w for w in widths), *(line(r) for r in rows)])


def _title(doc: Mapping[str, Any], what: str) -> str:
    variant = doc.get("variant") or "unnamed variant"
    return f"{what} — {doc['input'].get('path', '')} ({variant}, {len(doc['episodes'])} episodes)"


def temporal_table(doc: Mapping[str, Any]) -> str:
    out = [_title(doc, "Temporal stability"), ""]
    for rep, rows in doc["results"].items():
        body = [
            [str(r["horizon"]), str(r["episodes"]),
             f"{_fmt(r['cosine_mean'])} ± {_fmt(r['cosine_ci95'])}",
             f"{_fmt(r['displacement_mean'])} ± {_fmt(r['displacement_ci95'])}"]
            for r in rows
        ]
        out += [f"[{rep}]", render(["Δ", "episodes", "cosine (95% CI)", "displacement (95% CI)"], body), ""]
    spacing = doc.get("frame_spacing", {})
    out.append(f"frame-id spacing of consecutive frames: min {spacing.get('min')}, median {spacing.get('median')}, max {spacing.get('max')}")
    return "\n".join(out)


_GEOM_COLS = ("overlap", "energy", "overlap_heldout", "energy_pooled", "random_overlap", "random_energy")


def geometry_table(doc: Mapping[str, Any]) -> str:
    out = [_title(doc, "Perturbation–temporal geometry"), ""]
    for rep, res in doc["results"].items():
        out.append(f"[{rep}] space {res['space']}, D = {res['dim']}, rank {res['rank']} "
                   f"(random expectation k/D = {res['random_expectation']:.4f}); mean ± sd over splits")
        rows = [[f"all (k={res['rank']})", *(_stat(res[c]) for c in _GEOM_COLS)]]
        rows += [[name, *(_stat(p[c]) for c in _GEOM_COLS)] for name, p in res["per_perturbation"].items()]
        out += [render(["", *_GEOM_COLS], rows), ""]
        sweep = [[str(s["rank"]), *(_stat(s[c]) for c in _GEOM_COLS)] for s in res["sweep"]]
        out += ["rank sweep", render(["k", *_GEOM_COLS], sweep)]
        if res["dropped_ranks"]:
            out.append(f"dropped ranks (above the feasible {res['feasible_rank']}): {res['dropped_ranks']}")
        if res["energy_skipped"]:
            out.append(f"zero-norm held-out perturbation changes left out of energy: {res['energy_skipped']}")
        out.append("")
    return "\n".join(out).rstrip()


def paired_table(doc: Mapping[str, Any]) -> str:
    out = [_title(doc, "Paired clean/perturbed distances"), ""]
    rows = []
    for rep, res in doc["results"].items():
        rows.append([f"{rep} (all)", str(res["pairs"]), _stat(res["normalized_l2"]), _stat(res["cosine"])])
        for name, p in res["per_perturbation"].items():
            rows.append([f"  {name}", str(p["cosine"]["n"]), _stat(p["normalized_l2"]), _stat(p["cosine"])])
    out.append(render(["representation", "pairs", "normalized L2", "cosine"], rows))
    return "\n".join(out)


def probe_table(doc: Mapping[str, Any]) -> str:
    target = doc["settings"]["target"]
    out = [_title(doc, f"Linear {target} probe"), ""]
    if target == "action":
        rows = [[rep, _stat(r["r2"]), _stat(r["r2_variance_weighted"]), str(r["features"]), str(len(r["splits"]))]
                for rep, r in doc["results"].items()]
        out.append(render(["representation", "R² (uniform)", "R² (variance-weighted)", "features", "splits"], rows))
    else:
        rows = [[rep, _stat(r["balanced_accuracy"]), _fmt(r["chance"]), str(r["features"]), str(len(r["splits"]))]
                for rep, r in doc["results"].items()]
        out.append(render(["representation", "balanced accuracy", "chance", "features", "splits"], rows))
    out.append("mean ± sd over episode-level splits")
    return "\n".join(out)
