"""``temporal``: temporal cosine and displacement across horizons (PROTOCOL.md section 2).

Per representation, the paper's rows (one per horizon Δ: episodes, cosine and
displacement with their Student-t 95% intervals across episodes); the per-episode
values are the units that a comparison of variants pairs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from copper_probe.diagnostics.base import (
    DIFFERENCE_HEAD,
    Compared,
    difference_cells,
    option,
    pooling,
    provenance,
    resolve_reps,
    title,
)
from copper_probe.errors import UserInputError
from copper_probe.formatting import markdown_table, mean_pm, num, text_table
from copper_probe.io.table import RepresentationTable, flatten_rep
from copper_probe.metrics.temporal import (
    DEFAULT_HORIZONS,
    episode_temporal,
    frame_spacing,
    temporal_rows,
)
from copper_probe.parsing import int_list, str_list

NAME = "temporal"
HELP = "temporal cosine and displacement across horizons"
DEFAULT_REPS = ("z", "v")


@dataclasses.dataclass(frozen=True)
class TemporalOptions:
    """What ``temporal`` measures."""

    horizons: tuple[int, ...] = option(DEFAULT_HORIZONS, "--horizons", parse=int_list, help="Δ values (default {default})")
    stride: int = option(1, "--stride", help="keep every N-th recorded frame first (default {default})")
    rep: tuple[str, ...] | None = option(None, "--rep", parse=str_list, help="representations (default: z,v where present)")


def run(table: RepresentationTable, options: TemporalOptions = TemporalOptions(), variant: str | None = None) -> dict[str, Any]:
    """The ``temporal`` result: per representation a list of the paper's rows."""
    names = resolve_reps(table, options.rep, DEFAULT_REPS)
    results = {}
    for rep in names:
        if "+" in rep:
            raise UserInputError(f"temporal takes single representations, got '{rep}'; pass --rep z,v")
        per_ep = episode_temporal(flatten_rep(rep, table.reps[rep]), table.episode, table.frame, options.horizons, options.stride)
        results[rep] = temporal_rows(per_ep, options.horizons)
    spacing = frame_spacing(table.episode, table.frame, options.stride)
    doc = provenance(table, NAME, variant)
    doc["settings"] = {"horizons": sorted(int(h) for h in options.horizons), "stride": options.stride, "reps": names}
    doc["readings"] = {
        "horizon_unit": "recorded frames after the stride (frame-id spacing in frame_spacing)",
        "pooling": pooling(names),
        "normalisation": "unit vectors per frame",
        "ci": "Student t, 95%, sd with ddof 1, across episodes",
    }
    doc["frame_spacing"] = spacing
    doc["results"] = results
    return doc


def unit_values(table: RepresentationTable, rep: str, horizons: tuple[int, ...], stride: int) -> dict[int, dict[str, dict[int, float]]]:
    """episode -> {"cosine", "displacement"} -> horizon -> value: the units a comparison pairs."""
    rows = episode_temporal(flatten_rep(rep, table.require_rep(rep)), table.episode, table.frame, horizons, stride)
    return {e.episode: {"cosine": e.cosine, "displacement": e.displacement} for e in rows}


def text(doc: Mapping[str, Any]) -> str:
    """The terminal table."""
    out = [title(doc, "Temporal stability"), ""]
    for rep, rows in doc["results"].items():
        body = [
            [str(r["horizon"]), str(r["episodes"]),
             f"{num(r['cosine_mean'])} ± {num(r['cosine_ci95'])}",
             f"{num(r['displacement_mean'])} ± {num(r['displacement_ci95'])}"]
            for r in rows
        ]
        out += [f"[{rep}]", text_table(["Δ", "episodes", "cosine (95% CI)", "displacement (95% CI)"], body), ""]
    spacing = doc.get("frame_spacing", {})
    out.append(f"frame-id spacing of consecutive frames: min {spacing.get('min')}, median {spacing.get('median')}, max {spacing.get('max')}")
    return "\n".join(out)


def csv(doc: Mapping[str, Any], rep: str, variant: str) -> str:
    """The paper's figure-script layout: ``variant,horizon,episodes,cosine_mean,cosine_ci95``."""
    lines = ["variant,horizon,episodes,cosine_mean,cosine_ci95"]
    for row in doc["results"][rep]:
        mean = "" if row["cosine_mean"] is None else repr(row["cosine_mean"])
        ci = "" if row["cosine_ci95"] is None else repr(row["cosine_ci95"])
        lines.append(f"{variant},{row['horizon']},{row['episodes']},{mean},{ci}")
    return "\n".join(lines) + "\n"


COMPARED = (
    Compared("temporal", ("cosine", "displacement"), "episodes", DEFAULT_REPS,
             document=lambda t, s, reps, label: run(t, TemporalOptions(s.horizons, s.stride, reps), label),
             unit_values=lambda t, rep, s: unit_values(t, rep, s.horizons, s.stride), per_horizon=True,
             overview=lambda docs: overview_markdown(docs)),
)  # fmt: skip


def overview_markdown(docs: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The demo's short section: one row per variant and representation, every horizon."""
    out = ["## Temporal stability of z (cosine / displacement, 95% CI over episodes)", ""]
    horizons = [r["horizon"] for r in next(iter(docs.values()))["results"]["z"]]
    rows = []
    for v, d in docs.items():
        for rep, rws in d["results"].items():
            rows.append([v, rep, str(rws[0]["episodes"]),
                         *(f"{num(r['cosine_mean'])} ± {num(r['cosine_ci95'])} / {num(r['displacement_mean'])}" for r in rws)])
    return out + markdown_table(["variant", "rep", "episodes", *(f"Δ={h}" for h in horizons)], rows) + [""]


def report_markdown(documents: Mapping[str, Mapping[str, Any]], comparison: Mapping[str, Any]) -> list[str]:
    """The report's section: the main horizon, every horizon, and the differences from the baseline."""
    temporal = {lb: d["temporal"] for lb, d in documents.items() if "temporal" in d}
    if not temporal:
        return []
    h_main = comparison["settings"]["main_horizon"]
    out = ["## Temporal stability", "",
           f"### At Δ = {h_main} (mean ± 95% CI half-width over episodes, Student t)", ""]
    rows = []
    for lb, doc in temporal.items():
        for rep, rws in doc["results"].items():
            r = next(x for x in rws if x["horizon"] == h_main)
            rows.append([lb, rep, str(r["episodes"]), mean_pm(r["cosine_mean"], r["cosine_ci95"]),
                         mean_pm(r["displacement_mean"], r["displacement_ci95"])])
    out += markdown_table(["variant", "rep", "episodes", "cosine", "displacement"], rows) + [""]
    horizons = comparison["settings"]["horizons"]
    for stat in ("cosine", "displacement"):
        out += [f"### {stat.capitalize()} at every horizon (mean ± 95% CI over episodes; n episodes in brackets)", ""]
        rows = []
        for lb, doc in temporal.items():
            for rep, rws in doc["results"].items():
                by_h = {x["horizon"]: x for x in rws}
                rows.append([lb, rep, *(f"{mean_pm(by_h[h][f'{stat}_mean'], by_h[h][f'{stat}_ci95'])} [{by_h[h]['episodes']}]"
                                         for h in horizons)])
        out += markdown_table(["variant", "rep", *(f"Δ={h}" for h in horizons)], rows) + [""]
    diffs = [(lb, rep, row) for lb, d in comparison["differences"].items() for rep, rws in d.get("temporal", {}).items()
             for row in rws]
    if diffs:
        out += [f"### Differences from {comparison['baseline']} (per-episode differences over shared episodes, "
                "Student-t 95% CI)", ""]
        rows = [[f"{lb} − {comparison['baseline']}", rep, str(row["horizon"]), stat, *difference_cells(row[stat])]
                for lb, rep, row in diffs for stat in ("cosine", "displacement")]
        out += markdown_table(["difference", "rep", "Δ", "statistic", *DIFFERENCE_HEAD], rows) + [""]
    return out
