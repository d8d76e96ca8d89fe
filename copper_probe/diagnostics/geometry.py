"""``geometry``: perturbation–temporal subspace overlap and energy (PROTOCOL.md section 5).

Per representation, the overlap and energy of the leading perturbation and temporal
subspaces at the main rank and across the rank sweep, against Haar-random subspaces
of the same rank; per-split values are the units a comparison of variants pairs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from copper_probe.diagnostics.base import (
    DIFFERENCE_HEAD,
    Compared,
    difference_cells,
    differences_of,
    option,
    provenance,
    resolve_reps,
    title,
)
from copper_probe.formatting import markdown_table, num, pm, text_table
from copper_probe.io.table import RepresentationTable
from copper_probe.metrics.geometry import (
    SOLVERS,
    SPACES,
    TEMPORAL_PAIRS,
    GeometryConfig,
    geometry,
)
from copper_probe.metrics.shared_fits import GRAM_DENSE_MAX, GRAM_TOLERANCE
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
    solver: str = option(_D.solver, "--solver", choices=SOLVERS,
                         help="fast: sums shared by every fit, block Krylov in the flat space (default); "
                              "exact: every fit's full eigendecomposition from scratch")
    rep: tuple[str, ...] | None = option(None, "--rep", parse=str_list, help="representations (default z)")

    def __post_init__(self) -> None:
        self.config()  # the metrics' checks, before any input is read

    def config(self) -> GeometryConfig:
        """The metrics' settings."""
        return GeometryConfig(rank=self.rank, ranks=self.ranks, space=self.space, unit=self.unit,
                              n_splits=self.n_splits, test_fraction=self.test_fraction, seed=self.seed,
                              random_draws=self.random_draws, temporal_pairs=self.temporal_pairs,
                              solver=self.solver)  # fmt: skip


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
        "solver": ("fast: second moments (or inner products) summed once over the episodes and shared by every fit; "
                   "moments fully eigendecomposed (D × D), inner-product sub-blocks up to "
                   f"{GRAM_DENSE_MAX} rows too, larger ones by block Krylov seeded with {cfg.seed} + the fit's index, "
                   f"iterated until max ||A y − θ y|| <= {GRAM_TOLERANCE:g} θ_1 (also where neither sum fits in "
                   "memory and each fit reads its vectors); products in the vectors' precision (at least float32), "
                   "sums in float64" if cfg.solver == "fast" else
                   "exact: every fit's second-moment or Gram matrix formed anew and fully eigendecomposed"),
    }
    doc["results"] = {rep: geometry(table, rep, cfg) for rep in names}
    doc["readings"]["certificate"] = {rep: certificate_reading(res["certificate"]) for rep, res in doc["results"].items()}
    return doc


def certificate_reading(cert: Mapping[str, Any]) -> str:
    """One line saying how well the fits determine the subspaces (``results.<rep>.certificate``)."""
    gaps = [(r["rank"], r["gap"]) for r in cert["ranks"] if r["gap"] is not None]
    line = f"{cert['fits']} fits ({cert['solver']}, {cert['statistics']})"
    if cert.get("max_relative_residual") is not None:
        line += f"; max relative residual ||M v − σ u|| / σ_1 = {cert['max_relative_residual']:.1e}"
    if gaps:
        k, g = min(gaps, key=lambda kg: kg[1])
        line += f"; smallest gap σ_k/σ_(k+1) = {g:.6g} (k = {k})"
    bad = cert.get("ill_determined_ranks") or []
    if bad:
        line += (f"; ill-determined at ranks {', '.join(map(str, bad))} (Davis–Kahan angle bound above "
                 f"{cert['angle_tolerance']:g}: the spectrum has too small a gap there, exact or not)")
    return line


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
        if "certificate" in res:
            out.append("fits: " + certificate_reading(res["certificate"]))
        out.append("")
    return "\n".join(out).rstrip()


COMPARED = (
    Compared("geometry", ("overlap", "energy"), "splits", DEFAULT_REPS,
             document=lambda t, s, reps, label: document(t, s.geometry_config(), reps, label), needs="perturbed",
             refit=lambda t, rep, s: geometry(t, rep, s.geometry_config()), overview=lambda docs: overview_markdown(docs)),
)  # fmt: skip


def overview_markdown(docs: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The demo's short section: z at the main rank and its overlap across the sweep."""
    first = next(iter(docs.values()))["results"]["z"]
    out = [f"## Perturbation–temporal geometry of z at rank {first['rank']} "
           f"({first['space']} space, D = {first['dim']}; mean ± sd over splits)", ""]
    rows = [[v, *(pm(d["results"]["z"][k]) for k in COLUMNS)] for v, d in docs.items()]
    out += markdown_table(["variant", *COLUMNS], rows) + [""]
    out += ["Overlap across the rank sweep:", ""]
    ranks = [s["rank"] for s in first["sweep"]]
    rows = [[v, *(num(s["overlap"]["mean"]) for s in d["results"]["z"]["sweep"])] for v, d in docs.items()]
    rows.append(["random (k/D)", *(num(s["random_expectation"]) for s in first["sweep"])])
    return out + markdown_table(["variant", *(f"k={k}" for k in ranks)], rows) + [""]


def report_markdown(documents: Mapping[str, Mapping[str, Any]], comparison: Mapping[str, Any]) -> list[str]:
    """The report's section: the main rank, per perturbation, the sweep and the differences from the baseline."""
    geom = {lb: d["geometry"] for lb, d in documents.items() if "geometry" in d}
    if not geom:
        return []
    rank = comparison["settings"]["rank"]
    out = ["## Perturbation–temporal geometry", "",
           f"### At rank {rank} (mean ± sd over splits, n = splits; random: n = draws × splits)", ""]
    rows = []
    for lb, doc in geom.items():
        for rep, res in doc["results"].items():
            rows.append([lb, rep, res["space"], str(res["dim"]), *(pm(res[k], 4, n=True) for k in COLUMNS),
                         num(res["random_expectation"], 4)])
    out += markdown_table(["variant", "rep", "space", "D", *COLUMNS, "k/D"], rows) + [""]
    out += [f"### Per perturbation at rank {rank} (mean ± sd over splits)", ""]
    rows = [[lb, rep, kind, pm(p["overlap"], 4, n=True), pm(p["energy"], 4, n=True), pm(p["energy_pooled"], 4, n=True)]
            for lb, doc in geom.items() for rep, res in doc["results"].items() for kind, p in res["per_perturbation"].items()]
    out += markdown_table(["variant", "rep", "perturbation", "overlap", "energy", "energy_pooled"], rows) + [""]
    for stat in ("overlap", "energy"):
        out += [f"### {stat.capitalize()} across the rank sweep (mean ± sd over splits)", ""]
        ranks = sorted({s["rank"] for d in geom.values() for res in d["results"].values() for s in res["sweep"]})
        rows = []
        dims: dict[int, None] = {}
        for lb, doc in geom.items():
            for rep, res in doc["results"].items():
                by_k = {s["rank"]: s for s in res["sweep"]}
                rows.append([lb, rep, *(pm(by_k[k][stat], 4, n=True) if k in by_k else "—" for k in ranks)])
                dims[res["dim"]] = None
        rows += [[f"random k/D (D = {dim})", "", *(num(k / dim, 4) for k in ranks)] for dim in dims]
        low_d = min(dims) if dims else None
        marked = [f"k={k} †" if low_d and k / low_d >= 0.5 else f"k={k}" for k in ranks]
        out += markdown_table(["variant", "rep", *marked], rows) + [""]
        if any("†" in m for m in marked) and stat == "energy":
            out += [f"† k/D ≥ 0.5 (D = {low_d}): overlap and energy approach 1 by construction as k nears D; these "
                    "columns are kept for the sweep's shape, not read as results (the summary withholds them).", ""]
        dropped = {lb: res["dropped_ranks"] for lb, d in geom.items() for res in d["results"].values() if res["dropped_ranks"]}
        if dropped and stat == "energy":
            out += ["Ranks dropped as infeasible: " + "; ".join(f"{lb}: {v}" for lb, v in dropped.items()), ""]
    diffs = [(lb, rep, stat, dd) for lb, rep, res in differences_of(comparison, "geometry") for stat, dd in res.items()]
    if diffs:
        out += [f"### Differences from {comparison['baseline']} at rank {rank} (per-split differences over the same "
                "splits of the shared episodes, Student-t 95% CI over splits)", ""]
        rows = [[f"{lb} − {comparison['baseline']}", rep, stat, *difference_cells(dd)] for lb, rep, stat, dd in diffs]
        out += markdown_table(["difference", "rep", "statistic", *DIFFERENCE_HEAD], rows) + [""]
    return out
