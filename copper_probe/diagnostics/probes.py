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
from copper_probe.formatting import markdown_table, num, pm, text_table
from copper_probe.io.table import RepresentationTable
from copper_probe.metrics.probes import (
    DEFAULT_ALPHAS,
    LOGISTIC_SOLVERS,
    PATH_PATIENCE,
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
    solver: str = option(_D.solver, "--solver", choices=LOGISTIC_SOLVERS,
                         help="logistic fits of --target perturbation: path (preconditioned L-BFGS to a gradient "
                              "tolerance, the strength path stopped past the CV minimum) or full (every strength, "
                              "plain L-BFGS for a fixed iteration count) (default {default})")
    tol: float = option(_D.tol, "--tol",
                        help="--solver path: a logistic fit stops when every preconditioned gradient component is at "
                             "most this; smaller fits the weak strengths closer to their optimum, at more iterations "
                             "(default {default})")
    max_iter: int = option(_D.max_iter, "--max-iter",
                           help="L-BFGS iterations at most per logistic fit, both solvers (default {default})")

    def __post_init__(self) -> None:
        self.config()  # the metrics' checks, before any input is read

    def config(self) -> ProbeConfig:
        """The metrics' settings."""
        return ProbeConfig(n_splits=self.n_splits, test_fraction=self.test_fraction, seed=self.seed, cv_folds=self.cv_folds,
                           solver=self.solver, tol=self.tol, max_iter=self.max_iter)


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
    if target == "perturbation":
        doc["readings"]["logistic"] = (
            f"preconditioned L-BFGS to a gradient tolerance of {cfg.tol:g} (at most {cfg.max_iter} "
            f"iterations), warm-started from the next stronger strength, the path stopped {PATH_PATIENCE} strengths "
            "past the cross-validation minimum (per split: strengths_fitted, weakest_fitted, fits_short_of_tol)"
            if cfg.solver == "path" else f"plain L-BFGS, {cfg.max_iter} iterations at most, every strength"
        )
    fn = action_probe if target == "action" else nuisance_probe
    doc["results"] = {rep: fn(table, rep, cfg) for rep in names}
    return doc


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


COMPARED = (
    Compared("probe_action", ("r2", "r2_variance_weighted"), "splits", DEFAULT_REPS,
             document=lambda t, s, reps, label: document(t, "action", s.probe_config(), reps, label),
             needs="action", joint=True, refit=lambda t, rep, s: action_probe(t, rep, s.probe_config()),
             overview=lambda docs: overview_markdown(docs, "action")),
    Compared("probe_perturbation", ("balanced_accuracy",), "splits", ("z", "v"),
             document=lambda t, s, reps, label: document(t, "perturbation", s.probe_config(), reps, label),
             needs="perturbed", joint=True, refit=lambda t, rep, s: nuisance_probe(t, rep, s.probe_config()),
             overview=lambda docs: overview_markdown(docs, "perturbation")),
)  # fmt: skip


def overview_markdown(docs: Mapping[str, Mapping[str, Any]], target: str) -> list[str]:
    """The demo's short section of one probe (``action`` or ``perturbation``)."""
    if target == "action":
        out = ["## Linear action probe (R² on held-out episodes, mean ± sd over splits)", ""]
        rows = [[v, rep, pm(r["r2"]), pm(r["r2_variance_weighted"])] for v, d in docs.items() for rep, r in d["results"].items()]
        return out + markdown_table(["variant", "rep", "R² (uniform)", "R² (variance-weighted)"], rows) + [""]
    out = ["## Nuisance probe (balanced accuracy of perturbation identity)", ""]
    rows = [[v, rep, pm(r["balanced_accuracy"]), num(r["chance"])] for v, d in docs.items() for rep, r in d["results"].items()]
    return out + markdown_table(["variant", "rep", "balanced accuracy", "chance"], rows) + [""]


def settings_markdown(doc: Mapping[str, Any]) -> list[str]:
    """One line stating the probe's strength grid and folds, and whether they are PROTOCOL.md's."""
    st = doc.get("settings") or {}
    alphas = list(st.get("alphas") or [])
    protocol = len(alphas) == len(DEFAULT_ALPHAS) and st.get("cv_folds") == 5
    grid = f"{len(alphas)} strengths ({alphas[0]:g} … {alphas[-1]:g})" if alphas else "default strengths"
    line = f"Settings: {grid}, {st.get('cv_folds')} grouped folds"
    if st.get("target") == "perturbation" and st.get("solver", "full") == "path":
        line += (f"; logistic fits to a preconditioned gradient tolerance of {st.get('tol', 1e-4):g} (at most "
                 f"{st.get('max_iter')} L-BFGS iterations), strengths fitted from the strongest down to "
                 f"{PATH_PATIENCE} past the cross-validation minimum")
    elif st.get("target") == "perturbation" and st.get("max_iter") is not None:
        line += f", at most {st['max_iter']} L-BFGS iterations per fit"
    line += ": PROTOCOL.md's grid." if protocol else ": **reduced** from PROTOCOL.md's 19 strengths and 5 folds."
    return [line, ""]


def report_markdown(documents: Mapping[str, Mapping[str, Any]], comparison: Mapping[str, Any]) -> list[str]:
    """The report's section: both probes, their settings and the differences from the baseline."""
    out: list[str] = []
    act = {lb: d["probe_action"] for lb, d in documents.items() if "probe_action" in d}
    if act:
        out += ["## Action probes (R² on held-out episodes, mean ± sd over splits, n = splits)", ""]
        out += settings_markdown(next(iter(act.values())))
        rows = [[lb, rep, str(r["features"]), pm(r["r2"], 4, n=True), pm(r["r2_variance_weighted"], 4, n=True)]
                for lb, d in act.items() for rep, r in d["results"].items()]
        out += markdown_table(["variant", "rep", "features", "R² (uniform)", "R² (variance-weighted)"], rows) + [""]
    nui = {lb: d["probe_perturbation"] for lb, d in documents.items() if "probe_perturbation" in d}
    if nui:
        out += ["## Nuisance probe (balanced accuracy of the perturbation identity, mean ± sd over splits)", ""]
        out += settings_markdown(next(iter(nui.values())))
        rows = [[lb, rep, str(len(r["classes"])), pm(r["balanced_accuracy"], 4, n=True), num(r["chance"], 4)]
                for lb, d in nui.items() for rep, r in d["results"].items()]
        out += markdown_table(["variant", "rep", "classes", "balanced accuracy", "chance"], rows) + [""]
    diffs = [(lb, cmd, rep, stat, dd) for lb, d in comparison["differences"].items()
             for cmd in ("probe_action", "probe_perturbation") for rep, res in d.get(cmd, {}).items()
             for stat, dd in res.items()]
    if diffs:
        out += [f"### Probe differences from {comparison['baseline']} (per-split differences over the same splits of "
                "the shared episodes, Student-t 95% CI over splits)", ""]
        rows = [[f"{lb} − {comparison['baseline']}", cmd.replace("probe_", ""), rep, stat, *difference_cells(dd)]
                for lb, cmd, rep, stat, dd in diffs]
        out += markdown_table(["difference", "probe", "rep", "statistic", *DIFFERENCE_HEAD], rows) + [""]
    return out
