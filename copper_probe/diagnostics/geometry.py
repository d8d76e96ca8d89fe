"""``geometry``: perturbation–temporal subspace overlap and energy (PROTOCOL.md section 5).

Per representation, the overlap and energy of the leading perturbation and temporal
subspaces at the main rank and across the rank sweep, against Haar-random subspaces
of the same rank; per-split values are the units a comparison of variants pairs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from copper_probe.diagnostics.base import option, provenance, resolve_reps, title
from copper_probe.formatting import pm, text_table
from copper_probe.io.table import RepresentationTable
from copper_probe.metrics.geometry import (
    SPACES,
    TEMPORAL_PAIRS,
    GeometryConfig,
    geometry,
)
from copper_probe.parsing import int_list, str_list

NAME = "geometry"
HELP = "perturbation–temporal subspace overlap and energy"
DEFAULT_REPS = ("z",)
_D = GeometryConfig()
COLUMNS = ("overlap", "energy", "overlap_heldout", "energy_pooled", "random_overlap", "random_energy")


@dataclasses.dataclass(frozen=True)
class GeometryOptions:
    """What ``geometry`` measures (the defaults are :class:`GeometryConfig`'s, PROTOCOL.md's)."""

    n_splits: int = option(_D.n_splits, "--splits", help="episode-level splits (default {default})")
    test_fraction: float = option(_D.test_fraction, "--test-fraction",
                                  help="held-out share of each task's episodes (default {default})")
    seed: int = option(_D.seed, "--seed", help="split j uses seed + j (default {default})")
    rank: int = option(_D.rank, "--rank", help="main rank (default {default})")
    ranks: tuple[int, ...] | None = option(_D.ranks, "--ranks", parse=int_list,
                                           help="rank sweep (default 1,2,4,8,16,32,64, infeasible ones dropped)")
    space: str = option(_D.space, "--space", choices=SPACES,
                        help="channel: each token's d-vector (default); flat: one K·d vector per state")
    unit: bool = option(_D.unit, "--unit", help="normalise each vector before differencing")
    temporal_pairs: str = option(_D.temporal_pairs, "--temporal-pairs", choices=TEMPORAL_PAIRS,
                                 help="δ_T at the sampled frames (default) or at every adjacent recorded pair")
    random_draws: int = option(_D.random_draws, "--random-draws",
                               help="Haar-random baseline subspaces (default {default})")
    rep: tuple[str, ...] | None = option(None, "--rep", parse=str_list, help="representations (default z)")

    def __post_init__(self) -> None:
        self.config()  # the metrics' checks, before any input is read

    def config(self) -> GeometryConfig:
        """The metrics' settings."""
        return GeometryConfig(rank=self.rank, ranks=self.ranks, space=self.space, unit=self.unit,
                              n_splits=self.n_splits, test_fraction=self.test_fraction, seed=self.seed,
                              random_draws=self.random_draws, temporal_pairs=self.temporal_pairs)  # fmt: skip


def run(table: RepresentationTable, options: GeometryOptions = GeometryOptions(), variant: str | None = None) -> dict[str, Any]:
    """The ``geometry`` result: per representation the object of PROTOCOL.md section 5."""
    return document(table, options.config(), options.rep, variant)


def document(table: RepresentationTable, cfg: GeometryConfig, reps: Any = None, variant: str | None = None) -> dict[str, Any]:
    """:func:`run` from the metrics' settings directly."""
    names = resolve_reps(table, reps, DEFAULT_REPS, perturbed=True)
    doc = provenance(table, NAME, variant)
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


def split_values(result: Mapping[str, Any], key: str) -> list[float]:
    """One value per split: the units a comparison pairs (splits match across variants on shared episodes)."""
    return [float(s[key]) for s in result["splits"]]


def text(doc: Mapping[str, Any]) -> str:
    """The terminal table."""
    out = [title(doc, "Perturbation–temporal geometry"), ""]
    for rep, res in doc["results"].items():
        out.append(f"[{rep}] space {res['space']}, D = {res['dim']}, rank {res['rank']} "
                   f"(random expectation k/D = {res['random_expectation']:.4f}); mean ± sd over splits")
        rows = [[f"all (k={res['rank']})", *(pm(res[c]) for c in COLUMNS)]]
        rows += [[name, *(pm(p[c]) for c in COLUMNS)] for name, p in res["per_perturbation"].items()]
        out += [text_table(["", *COLUMNS], rows), ""]
        sweep = [[str(s["rank"]), *(pm(s[c]) for c in COLUMNS)] for s in res["sweep"]]
        out += ["rank sweep", text_table(["k", *COLUMNS], sweep)]
        if res["dropped_ranks"]:
            out.append(f"dropped ranks (above the feasible {res['feasible_rank']}): {res['dropped_ranks']}")
        if res["energy_skipped"]:
            out.append(f"zero-norm held-out perturbation changes left out of energy: {res['energy_skipped']}")
        out.append("")
    return "\n".join(out).rstrip()
