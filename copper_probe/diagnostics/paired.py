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
    option,
    pooling,
    provenance,
    resolve_reps,
    title,
)
from copper_probe.formatting import pm, text_table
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
