"""``paired``: normalised L2 and cosine between clean and perturbed views (PROTOCOL.md section 4).

Per representation, the mean distances over all clean/perturbed pairs and per
perturbation; the per-episode means are the units a comparison of variants pairs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import torch

from copper_probe.diagnostics.base import (
    DIFFERENCE_HEAD,
    Compared,
    difference_cells,
    differences_of,
    option,
    pooling,
    provenance,
    resolve_reps,
    title,
)
from copper_probe.formatting import markdown_table, pm, text_table
from copper_probe.io.table import RepresentationTable, flatten_rep
from copper_probe.metrics.paired import pair_distances, paired
from copper_probe.parsing import str_list

NAME = "paired"
HELP = "normalised L2 and cosine between clean and perturbed views"
DEFAULT_REPS = ("z", "v", "f", "f_k")


@dataclasses.dataclass(frozen=True)
class PairedOptions:
    """What ``paired`` measures."""

    rep: tuple[str, ...] | None = option(None, "--rep", parse=str_list,
                                          help="representations (default: those with perturbed views)")


def run(table: RepresentationTable, options: PairedOptions = PairedOptions(), variant: str | None = None) -> dict[str, Any]:
    """The ``paired`` result: per representation ``normalized_l2`` and ``cosine``."""
    names = resolve_reps(table, options.rep, DEFAULT_REPS, perturbed=True)
    doc = provenance(table, NAME, variant)
    doc["settings"] = {"reps": names}
    doc["readings"] = {"pooling": pooling(names), "statistic": "mean over clean/perturbed pairs"}
    doc["results"] = {rep: paired(table, rep) for rep in names}
    return doc


def unit_values(table: RepresentationTable, rep: str) -> dict[int, dict[str, float]]:
    """episode -> mean normalised L2 and cosine over its clean/perturbed pairs: the units a comparison pairs."""
    p = table.require_perturbed(rep)
    clean = flatten_rep(rep, table.require_rep(rep))[p.row]  # (M, D)
    l2, cos = pair_distances(clean, flatten_rep(rep, p.reps[rep]))
    ep = table.episode[p.row]
    out = {}
    for e in torch.unique(ep).tolist():
        m = ep == e
        out[int(e)] = {"normalized_l2": float(l2[m].mean()), "cosine": float(cos[m].mean())}
    return out


def text(doc: Mapping[str, Any]) -> str:
    """The terminal table."""
    out = [title(doc, "Paired clean/perturbed distances"), ""]
    rows = []
    for rep, res in doc["results"].items():
        rows.append([f"{rep} (all)", str(res["pairs"]), pm(res["normalized_l2"]), pm(res["cosine"])])
        for name, p in res["per_perturbation"].items():
            rows.append([f"  {name}", str(p["cosine"]["n"]), pm(p["normalized_l2"]), pm(p["cosine"])])
    out.append(text_table(["representation", "pairs", "normalized L2", "cosine"], rows))
    return "\n".join(out)


COMPARED = (
    Compared("paired", ("normalized_l2", "cosine"), "episodes", DEFAULT_REPS,
             document=lambda t, s, reps, label: run(t, PairedOptions(reps), label), needs="perturbed",
             unit_values=lambda t, rep, s: unit_values(t, rep), overview=lambda docs: overview_markdown(docs)),
)  # fmt: skip


def overview_markdown(docs: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The demo's short section: one row per variant and representation."""
    out = ["## Paired clean/perturbed distances (mean ± sd over pairs)", ""]
    rows = [[v, rep, pm(r["normalized_l2"]), pm(r["cosine"])] for v, d in docs.items() for rep, r in d["results"].items()]
    return out + markdown_table(["variant", "rep", "normalized L2", "cosine"], rows) + [""]


def report_markdown(documents: Mapping[str, Mapping[str, Any]], comparison: Mapping[str, Any]) -> list[str]:
    """The report's section: all pairs and per perturbation, and the differences from the baseline."""
    paired = {lb: d["paired"] for lb, d in documents.items() if "paired" in d}
    if not paired:
        return []
    out = ["## Paired perturbation (mean ± sd over clean/perturbed pairs, n = pairs)", ""]
    rows = []
    for lb, doc in paired.items():
        for rep, res in doc["results"].items():
            rows.append([lb, rep, "all", pm(res["normalized_l2"], 4, n=True), pm(res["cosine"], 4, n=True)])
            rows += [[lb, rep, kind, pm(p["normalized_l2"], 4, n=True), pm(p["cosine"], 4, n=True)]
                     for kind, p in res["per_perturbation"].items()]
    out += markdown_table(["variant", "rep", "perturbation", "normalized L2", "cosine"], rows) + [""]
    diffs = [(lb, rep, stat, dd) for lb, rep, res in differences_of(comparison, "paired") for stat, dd in res.items()]
    if diffs:
        out += [f"### Differences from {comparison['baseline']} (per-episode means over pairs, differences over shared "
                "episodes, Student-t 95% CI)", ""]
        rows = [[f"{lb} − {comparison['baseline']}", rep, stat, *difference_cells(dd)] for lb, rep, stat, dd in diffs]
        out += markdown_table(["difference", "rep", "statistic", *DIFFERENCE_HEAD], rows) + [""]
    return out
