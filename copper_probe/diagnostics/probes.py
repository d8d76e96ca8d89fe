"""``probe``: linear action (ridge) and perturbation (logistic) probes (PROTOCOL.md section 6).

Per representation, held-out R² of the action chunk or balanced accuracy of the
perturbation's identity, over episode-level splits, with the strength chosen by
grouped cross-validation inside each split's training episodes; per-split values are
the units a comparison of variants pairs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from copper_probe.diagnostics.base import (
    option,
    pooling,
    provenance,
    resolve_reps,
    title,
)
from copper_probe.errors import UserInputError
from copper_probe.formatting import num, pm, text_table
from copper_probe.io.table import RepresentationTable
from copper_probe.metrics.probes import (
    ProbeConfig,
    action_probe,
    nuisance_probe,
    parse_rep,
)
from copper_probe.parsing import str_list

NAME = "probe"
HELP = "linear action (ridge) or perturbation (logistic) probes"
TARGETS = ("action", "perturbation")
DEFAULT_REPS = ("z", "v", "z+v", "f", "f_k")
_D = ProbeConfig()


@dataclasses.dataclass(frozen=True)
class ProbeOptions:
    """What ``probe`` measures (the defaults are :class:`ProbeConfig`'s, PROTOCOL.md's)."""

    n_splits: int = option(_D.n_splits, "--splits", help="episode-level splits (default {default})")
    test_fraction: float = option(_D.test_fraction, "--test-fraction",
                                  help="held-out share of each task's episodes (default {default})")
    seed: int = option(_D.seed, "--seed", help="split j uses seed + j (default {default})")
    target: str = option("action", "--target", choices=TARGETS, help="what to predict (default {default})")
    rep: tuple[str, ...] | None = option(None, "--rep", parse=str_list,
                                          help="representations, '+' joins (default: z,v,z+v where present)")
    cv_folds: int = option(_D.cv_folds, "--cv-folds", help="grouped folds for the strength (default {default})")

    def __post_init__(self) -> None:
        self.config()  # the metrics' checks, before any input is read

    def config(self) -> ProbeConfig:
        """The metrics' settings."""
        return ProbeConfig(n_splits=self.n_splits, test_fraction=self.test_fraction, seed=self.seed, cv_folds=self.cv_folds)


def run(table: RepresentationTable, options: ProbeOptions = ProbeOptions(), variant: str | None = None) -> dict[str, Any]:
    """The ``probe`` result: ``r2`` / ``r2_variance_weighted`` or ``balanced_accuracy`` per representation."""
    return document(table, options.target, options.config(), options.rep, variant)


def document(table: RepresentationTable, target: str, cfg: ProbeConfig, reps: Any = None,
             variant: str | None = None) -> dict[str, Any]:  # fmt: skip
    """:func:`run` from the metrics' settings directly."""
    if target not in TARGETS:
        raise UserInputError(f"--target must be one of {', '.join(TARGETS)}, got '{target}'")
    names = resolve_reps(table, reps, DEFAULT_REPS, perturbed=target == "perturbation")
    doc = provenance(table, NAME, variant)
    doc["settings"] = {**dataclasses.asdict(cfg), "target": target, "reps": names}
    doc["readings"] = {
        "pooling": pooling(sorted({p for r in names for p in parse_rep(r)})),
        "actions": "as stored in the input",
        "standardisation": "training statistics of each fit",
        "strength": "grouped cross-validation inside the training episodes",
    }
    fn = action_probe if target == "action" else nuisance_probe
    doc["results"] = {rep: fn(table, rep, cfg) for rep in names}
    return doc


def split_values(result: Mapping[str, Any], key: str) -> list[float]:
    """One value per split: the units a comparison pairs."""
    return [float(s[key]) for s in result["splits"]]


def text(doc: Mapping[str, Any]) -> str:
    """The terminal table."""
    target = doc["settings"]["target"]
    out = [title(doc, f"Linear {target} probe"), ""]
    if target == "action":
        rows = [[rep, pm(r["r2"]), pm(r["r2_variance_weighted"]), str(r["features"]), str(len(r["splits"]))]
                for rep, r in doc["results"].items()]
        out.append(text_table(["representation", "R² (uniform)", "R² (variance-weighted)", "features", "splits"], rows))
    else:
        rows = [[rep, pm(r["balanced_accuracy"]), num(r["chance"]), str(r["features"]), str(len(r["splits"]))]
                for rep, r in doc["results"].items()]
        out.append(text_table(["representation", "balanced accuracy", "chance", "features", "splits"], rows))
    out.append("mean ± sd over episode-level splits")
    return "\n".join(out)
