"""FINDINGS.md: whether the paper's orderings reproduce, stated from the paired intervals.

Each claim is a paired difference between two variants (or two representations)
with its 95% interval; the verdict is *reproduces* when the interval excludes 0 on
the paper's side, *opposite* when it excludes 0 on the other side, and *not
resolved* when it includes 0. Beside them, whether the shipped policies act (the
closed-loop evaluation).
"""

from __future__ import annotations

from typing import Any

from copper_probe.formatting import signed_interval
from copper_probe.metrics.stats import mean_ci
from copper_probe.reports.closed_loop import (
    CAVEAT,
    clean_checks,
    clean_markdown,
    closed_loop_checks,
    closed_loop_markdown,
    format_table,
    replicate_checks,
    replicate_markdown,
)


def verdict(d: dict[str, Any] | None, expect: str) -> str:
    """'reproduces', 'opposite' or 'not resolved' for a difference whose sign should be ``expect``."""
    if d is None or d.get("low") is None:
        return "not resolved (too few units for an interval)"
    lo, hi = d["low"], d["high"]
    if (expect == ">" and lo > 0) or (expect == "<" and hi < 0):
        return "reproduces"
    if (expect == ">" and hi < 0) or (expect == "<" and lo > 0):
        return "opposite"
    return "not resolved (the 95% interval contains 0)"


def _focus_check(focus: dict[str, Any] | None) -> dict[str, Any]:
    """The paper's qualitative claim, measured: z_t's attention mass on the task-relevant pixels of the
    first view, paired over episodes (no_future − full)."""

    claim = "joint-embedding prediction keeps z_t's attention on the task-relevant pixels (m^Z mass"
    stats, view = None, None
    res = (focus or {}).get("results", {})
    if "full" in res and "no_future" in res and res["full"]:
        view = next(iter(res["full"]))
        try:
            a = res["no_future"][view]["attention_z"]["task_relevant"]["per_episode"]
            b = res["full"][view]["attention_z"]["task_relevant"]["per_episode"]
        except KeyError:
            a = b = None
        if a and b:
            ma, mb = dict(zip(a["episode"], a["mass"], strict=True)), dict(zip(b["episode"], b["mass"], strict=True))
            both = sorted(set(ma) & set(mb))
            if both:
                stats = mean_ci([ma[e] - mb[e] for e in both], difference=True, unit="episodes")
    return {"claim": f"{claim}, {view or 'first view'})", "difference": "no_future − full", "expect": "<",
            "stats": stats}  # fmt: skip


def paper_orderings(comparison: dict[str, Any], documents: dict[str, dict[str, Any]],
                    focus: dict[str, Any] | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """The paper's two predictions (and, with ``focus``, its attention claim) as checks on the
    comparison (differences: variant − full)."""

    checks: list[dict[str, Any]] = []
    h = comparison["settings"]["main_horizon"]
    nf = comparison["differences"].get("no_future", {})
    row = next((r for r in nf.get("temporal", {}).get("z", []) if r["horizon"] == h), None)
    checks.append({"claim": f"joint-embedding prediction raises z_t's temporal cosine (Δ = {h})",
                   "difference": "no_future − full", "expect": "<", "stats": row["cosine"] if row else None})  # fmt: skip
    for stat in ("overlap", "energy"):
        checks.append({"claim": f"joint-embedding prediction lowers the perturbation–temporal {stat} of z_t "
                                f"(rank {comparison['settings']['rank']})",
                       "difference": "no_future − full", "expect": ">",
                       "stats": nf.get("geometry", {}).get("z", {}).get(stat)})  # fmt: skip
    probe = documents.get("full", {}).get("probe_action")
    stats = None
    r2 = {}
    if probe and "z" in probe["results"] and "v" in probe["results"]:
        zs = [float(s["r2"]) for s in probe["results"]["z"]["splits"]]
        vs = [float(s["r2"]) for s in probe["results"]["v"]["splits"]]
        stats = mean_ci([b - a for a, b in zip(zs, vs, strict=True)], difference=True, unit="splits")
        r2 = {"z": sum(zs) / len(zs), "v": sum(vs) / len(vs)}
    checks.append({"claim": "v_t carries more linearly decodable action information than z_t (full)",
                   "difference": "R²(v) − R²(z)", "expect": ">", "stats": stats, "r2": r2})  # fmt: skip
    probe_check = checks[-1]
    if focus is not None:
        checks.append(_focus_check(focus))
    for c in checks:
        c["verdict"] = verdict(c["stats"], c["expect"])
    if r2 and max(r2.values()) <= 0:
        # Both probes do worse than the training mean on held-out episodes: there is no decodable
        # action information to rank, whatever the sign of the difference.
        probe_check["verdict"] = (f"not resolved (held-out R² is below 0 for both: z {r2['z']:+.3f}, v {r2['v']:+.3f}; "
                                 "neither predicts the chunk linearly here)")
    return checks


def findings_markdown(checks: list[dict[str, Any]], evaluation: dict[str, Any] | None, summary: dict[str, Any], *,
                      training_seed: int, probe_grid: tuple[int, int]) -> str:  # fmt: skip
    """FINDINGS.md: the orderings with their intervals, then whether the policies act.

    ``probe_grid`` is (strengths, folds) of the demo's probes.
    """
    lines = ["# copper-probe demo: does the paper's effect appear at this scale?", "",
             f"Five Copper-Policy variants trained here on simulated data ({summary['training']}), measured on "
             f"{summary['episodes']} fresh episodes (scene seed {summary['seed']}; training used "
             f"{training_seed}). Differences are paired over the same episodes (temporal) or the same "
             "deterministic splits (geometry, probe), with Student-t 95% intervals. A claim *reproduces* only "
             "when its whole interval has the paper's sign; a negative or unresolved result is reported as such. "
             + ("(The demo's probes search PROTOCOL.md's 19 strengths with 5 grouped folds.)" if tuple(probe_grid) == (19, 5)
              else f"(The demo's probes search {probe_grid[0]} strengths with {probe_grid[1]} folds, as its "
                   "probe tables state; `copper-probe report` uses PROTOCOL.md's 19 and 5.)"),
             "", "| claim | difference | mean [95% CI] | verdict |", "|---|---|---|---|"]  # fmt: skip
    for c in checks:
        lines.append(f"| {c['claim']} | {c['difference']} (paper: {c['expect']} 0) | {signed_interval(c['stats'])} | "
                     f"**{c['verdict']}** |")  # fmt: skip
    lines += ["", "The full tables, per-task values and plots: [report/REPORT.md](report/REPORT.md).", ""]
    if evaluation is not None:
        cfg = evaluation["config"]
        lines += ["## Do the trained policies act?", "",
                  "Measured by `copper-probe evaluate` when the variants were trained (see "
                  "`copper_probe/assets/variants/BUILD.md`): action-chunk MSE on held-out training-set episodes in "
                  "normalised units (references: predicting the mean, holding the current state), and closed-loop "
                  f"successes of {cfg['rollouts']} rollouts per task (10-step decoder, {cfg['execute']} actions "
                  f"executed per chunk, at most {cfg['max_frames']} frames, scene seed {cfg['scene_seed']}).",
                  "", "```", format_table(evaluation), "```", ""]  # fmt: skip
        if evaluation.get("clean"):
            clean = evaluation["clean"]
            lines += [f"The clean rollouts again with {clean['rollouts']} per task (the paper's LIBERO protocol; the "
                      f"same scene seeds, so the first {cfg['rollouts']} per task are those above), which narrows "
                      f"every interval: `{clean['command']}`.", "", clean_markdown(evaluation), "",
                      "| claim | difference | mean [95% CI] | verdict |", "|---|---|---|---|"]  # fmt: skip
            checks_clean = clean_checks(evaluation)
            for c in checks_clean:
                lines.append(f"| {c['claim']} | {c['difference']} (paper: {c['expect']} 0) | "
                             f"{signed_interval(c['stats'])} | **{verdict(c['stats'], c['expect'])}** |")  # fmt: skip
            lines += ["", "These intervals are over scenes for one training run per variant: they leave out how much "
                      "a variant's success moves from one training run to the next.", ""]
            if evaluation.get("replicates"):
                lines += _replicates_section(evaluation, checks_clean)
        lines += [_acting_summary(evaluation), ""]
        if evaluation.get("conditions") and len(evaluation["conditions"]) > 1:
            lines += ["## The paper's headline in closed loop", "",
                      "The same rollouts (same scene seeds) with every observation the policy sees perturbed "
                      "(PROTOCOL.md section 3's five image perturbations, by the function extraction applies) or "
                      "the world re-rendered (every camera moved 2 cm; lights dimmed and tinted), and `full` with "
                      "a subspace of z_t projected out in every decoded chunk (`evaluate --surgery`). Regenerate: "
                      f"`{evaluation.get('regenerate', 'python tools/closed_loop_study.py WORK_DIR')}`.", "",
                      closed_loop_markdown(evaluation), "![success per condition](closed_loop.png)", "",
                      "| claim | difference | mean [95% CI] | verdict |", "|---|---|---|---|"]  # fmt: skip
            for c in closed_loop_checks(evaluation):
                lines.append(f"| {c['claim']} | {c['difference']} (paper: {c['expect']} 0) | "
                             f"{signed_interval(c['stats'])} | **{verdict(c['stats'], c['expect'])}** |")  # fmt: skip
            lines += ["", CAVEAT, ""]
    return "\n".join(lines)


def _replicates_section(evaluation: dict[str, Any], first: list[dict[str, Any]]) -> list[str]:
    """Every variant trained a second time (another seed, the same recipe and scenes): its success beside the shipped
    run's, the clean checks on the second runs, and whether each check's verdict holds in both runs."""
    rep = evaluation["replicates"]
    shipped = [n for n in (evaluation.get("clean") or {}).get("variants", {}) if n != "state_only"]
    which = ("of every variant" if set(shipped) <= set(rep["variants"])
             else "of " + ", ".join(f"`{n}`" for n in rep["variants"]) + " (not of "
             + ", ".join(f"`{n}`" for n in shipped if n not in rep["variants"]) + ")")  # fmt: skip
    lines = [f"A second training run {which}, the same recipe with `--seed {rep['seed']}` "
             f"(`{next(iter(rep['train'].values()))}` for `{next(iter(rep['train']))}`; the others alike), evaluated "
             "on the same scenes, shows how far success moves between two runs of one recipe:", "",
             replicate_markdown(evaluation), "", "| claim (second runs) | difference | mean [95% CI] | verdict |",
             "|---|---|---|---|"]  # fmt: skip
    second = replicate_checks(evaluation)
    for c in second:
        lines.append(f"| {c['claim']} | {c['difference']} (paper: {c['expect']} 0) | "
                     f"{signed_interval(c['stats'])} | **{verdict(c['stats'], c['expect'])}** |")  # fmt: skip
    both = {c["difference"]: c for c in first}
    said = []
    for c in second:
        a = both.get(c["difference"])
        if a is None:
            continue
        va, vb = (verdict(x["stats"], x["expect"]).split(" (")[0] for x in (a, c))  # without the reason
        said.append(f"{c['difference']}: {va} in the shipped runs, {vb} in the second "
                    + ("(the same verdict)" if va == vb else "(**the verdict changes with the training run**)"))
    if said:
        lines += ["", "Across the two runs: " + "; ".join(said) + ". A verdict that changes with the run is a "
                  "property of one training run, not of the variant."]  # fmt: skip
    return lines + [""]


# The clean closed-loop success a shipped `full` should reach for its representation findings to describe a policy
# that does the tasks.
ACTING_GOAL = 0.8


def _acting_summary(evaluation: dict[str, Any]) -> str:
    """One honest sentence on whether the variants act, from the evaluation's numbers."""
    rows = evaluation["variants"]
    # The clean-only evaluation with more rollouts, where there is one, gives the rates (narrower intervals).
    loops = {n: v["closed_loop"] for n, v in rows.items() if "closed_loop" in v}
    loops.update((evaluation.get("clean") or {}).get("variants", {}))
    rates = {n: cl["rate"] for n, cl in loops.items()}
    below = [n for n, v in rows.items() if "chunk_error" in v
             and v["chunk_error"]["policy"]["mean"] < min(v["chunk_error"]["mean"]["mean"], v["chunk_error"]["hold_state"]["mean"])]
    scored = sum("chunk_error" in v for v in rows.values())
    text = (f"Open loop, {len(below)} of {scored} policies decode held-out chunks with less error than both "
            "references. ")  # fmt: skip
    if "state_only" in rates and "full" in rates:
        text += (f"The state-only reference (no image) completes {rates['state_only']:.0%} of its rollouts, "
                 f"`full` {rates['full']:.0%}: " + ("the tasks need vision, and `full` uses it. "
                 if rates["full"] - rates["state_only"] >= 0.3 else "`full` is not clearly above what the state "
                 "alone allows. "))  # fmt: skip
        rates = {n: r for n, r in rates.items() if n != "state_only"}
    if rates:
        best = max(rates.values())
        text += (f"Closed loop, the best variant completes {best:.0%} of its rollouts"
                 + (": at this scale the variants do **not** act reliably, so the representation findings above "
                    "describe policies that have learned the demonstrations' action statistics without mastering "
                    "the tasks." if best < 0.5 else "."))  # fmt: skip
    full = loops.get("full")
    if full is not None and full.get("tasks"):
        tasks = full["tasks"]
        weakest = min(tasks, key=lambda t: (tasks[t]["rate"], t))
        lo, hi = full["rate_ci95"]
        text += (f" `full` completes {full['successes']}/{full['rollouts']} ({full['rate']:.0%}, 95% interval "
                 f"[{lo:.0%}, {hi:.0%}]), " + ("at or above" if full["rate"] >= ACTING_GOAL else "short of")
                 + f" the {ACTING_GOAL:.0%} a competent policy should reach; its weakest task is `{weakest}` "
                 f"({tasks[weakest]['successes']}/{tasks[weakest]['rollouts']}).")  # fmt: skip
    return text
