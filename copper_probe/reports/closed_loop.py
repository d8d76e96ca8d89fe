"""The closed-loop study rendered: success per variant x condition, the paired drops, surgery in the loop.

Reads an ``evaluate`` document (``copper_probe/assets/variants/evaluation.json`` or any
``copper-probe evaluate --perturbations --json`` output) and writes Markdown tables and
a plot of success against condition, one line per variant, with 95% Wilson intervals.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from copper_probe.formatting import text_table
from copper_probe.metrics.stats import mean_ci
from copper_probe.reports.plots import DPI, _save, variant_styles

LABELS = {"clean": "clean", "camera_shift": "camera\nshift", "illumination": "illum.", "color_cast": "colour\ncast",
          "sensor_noise": "sensor\nnoise", "blur": "blur", "moved_camera": "moved\ncamera", "relit": "relit"}  # fmt: skip


def _conditions(doc: Mapping[str, Any]) -> list[str]:
    return list(doc.get("conditions") or ["clean"])


def _cell(r: Mapping[str, Any] | None, drop: bool = True) -> str:
    if r is None:
        return "–"
    lo, hi = r["rate_ci95"]
    text = f"{r['successes']}/{r['rollouts']} ({r['rate']:.2f} [{lo:.2f}, {hi:.2f}])"
    d = r.get("drop_from_clean")
    if drop and d is not None:
        half = d.get("ci95")
        text += f", drop {d['mean']:+.2f}" + (f" ± {half:.2f}" if half is not None else "")
    return text


def _per_condition(cl: Mapping[str, Any], cond: str) -> Mapping[str, Any] | None:
    conds = cl.get("conditions")
    if conds is None:
        return cl if cond == "clean" else None
    return conds.get(cond)


def closed_loop_markdown(doc: Mapping[str, Any]) -> str:
    """Markdown: one table of success per variant x condition, then the surgery table when present."""
    conds = _conditions(doc)
    lines = ["| variant | " + " | ".join(conds) + " |", "|---" * (len(conds) + 1) + "|"]
    for name, v in doc["variants"].items():
        cl = v.get("closed_loop")
        if cl is None:
            continue
        lines.append(f"| `{name}` | " + " | ".join(_cell(_per_condition(cl, c)) for c in conds) + " |")
    out = ["Successes / rollouts (rate [95% Wilson interval]); drop = clean − condition on the same scene seeds, "
           "mean ± Student-t 95% half-width over scenes.", "", *lines]  # fmt: skip
    surgery = doc.get("surgery")
    if surgery:
        modes = [m for m in ("none", "nuisance", "temporal", "random") if m in surgery]
        out += ["", f"Surgery in the loop on `{surgery['variant']}`: the leading {surgery['rank']} directions of "
                "each basis projected out of z_t in every decoded chunk (bases: " + surgery["bases"]["fitted_on"] + ").",
                "", "| removed | " + " | ".join(conds) + " |", "|---" * (len(conds) + 1) + "|"]  # fmt: skip
        for m in modes:
            out.append(f"| {m} | " + " | ".join(_cell(_per_condition(surgery[m], c)) for c in conds) + " |")
    return "\n".join(out) + "\n"


def closed_loop_plot(doc: Mapping[str, Any], path: str | os.PathLike[str]) -> Path | None:
    """Success rate against condition, one line per variant (and per surgery mode), 95% Wilson bars."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    conds = _conditions(doc)
    series: dict[str, Mapping[str, Any]] = {n: v["closed_loop"] for n, v in doc["variants"].items()
                                             if v.get("closed_loop")}  # fmt: skip
    if not series:
        return None
    surgery = doc.get("surgery")
    panels = 2 if surgery else 1
    fig = Figure(figsize=(11.2, 4.6), dpi=DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, panels, squeeze=False)[0]
    styles = variant_styles(list(series))
    x = list(range(len(conds)))

    def draw(ax: Any, name: str, cl: Mapping[str, Any], style: Mapping[str, Any], offset: float) -> None:
        ys, lo, hi = [], [], []
        for c in conds:
            r = _per_condition(cl, c)
            ys.append(float("nan") if r is None else r["rate"])
            lo.append(0.0 if r is None else max(r["rate"] - r["rate_ci95"][0], 0.0))
            hi.append(0.0 if r is None else max(r["rate_ci95"][1] - r["rate"], 0.0))
        ax.errorbar([i + offset for i in x], ys, yerr=[lo, hi], label=name, capsize=2, linewidth=1.4,
                    markersize=4, **style)  # fmt: skip

    n = len(series)
    for k, (name, cl) in enumerate(series.items()):
        draw(axes[0], name, cl, styles[name], (k - (n - 1) / 2) * 0.06)
    axes[0].set_title("closed-loop success per condition (95% Wilson intervals)", fontsize=10)
    if surgery:
        modes = [m for m in ("none", "nuisance", "temporal", "random") if m in surgery]
        colours = {"none": "#1976bc", "nuisance": "#c2185b", "temporal": "#18a66b", "random": "#616161"}
        for k, m in enumerate(modes):
            draw(axes[1], f"{m} removed" if m != "none" else "no surgery", surgery[m],
                 {"color": colours[m], "marker": "o", "linestyle": "-"}, (k - (len(modes) - 1) / 2) * 0.06)
        axes[1].set_title(f"{surgery['variant']}: rank-{surgery['rank']} subspace removed from z_t", fontsize=10)
    for ax in axes:
        ax.set_xticks(x)
        ax.set_xticklabels([LABELS.get(c, c) for c in conds], fontsize=8)
        ax.set_ylim(-0.03, 1.03)
        ax.set_ylabel("success rate")
        ax.grid(alpha=0.3)
        # Below the axes, so no legend covers a line.
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3, frameon=False)
    fig.tight_layout()
    return _save(fig, Path(path))


def _outcomes(cl: Mapping[str, Any], cond: str) -> dict[tuple[str, int], float]:
    """(task, scene seed) -> 1.0 / 0.0 success under ``cond``."""
    r = _per_condition(cl, cond)
    if r is None:
        return {}
    return {(task, run["seed"]): float(run["success"]) for task, t in r["tasks"].items() for run in t["runs"]}


def _paired(a: Mapping[str, Any], b: Mapping[str, Any], conds: list[str], drop: bool) -> dict[str, Any] | None:
    """Paired over scenes (task, seed): per scene, the mean over ``conds`` of success(a) − success(b), or with
    ``drop`` of drop(b) − drop(a) (drop = clean − condition), so that a positive value favours ``a``
    either way; then mean and Student-t 95% interval over scenes. The scene is the unit: its
    outcomes under the conditions are not independent of each other (one clean outcome, one layout)."""

    clean_a, clean_b = _outcomes(a, "clean"), _outcomes(b, "clean")
    per_scene: dict[tuple[str, int], list[float]] = {}
    for c in conds:
        oa, ob = _outcomes(a, c), _outcomes(b, c)
        for key in sorted(set(oa) & set(ob)):
            if drop:
                if key in clean_a and key in clean_b:
                    per_scene.setdefault(key, []).append((clean_b[key] - ob[key]) - (clean_a[key] - oa[key]))
            else:
                per_scene.setdefault(key, []).append(oa[key] - ob[key])
    if not per_scene:
        return None
    values = [sum(v) / len(v) for _, v in sorted(per_scene.items())]
    return {**mean_ci(values, difference=True), "unit": f"scenes (mean over {len(conds)} condition{'s' * (len(conds) > 1)})"}


CAVEAT = ("Drops are absolute differences of success rates, paired over scenes; a policy with lower clean success "
          "has less to lose, so read each drop beside its clean rate.")


def closed_loop_checks(doc: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The paper's robustness claim and the surgery experiment as checks (claim, difference, expect, stats).

    * joint-embedding prediction makes the policy robust: the success drop under the shifts of
      ``no_future`` exceeds that of ``full`` (paired over condition, task and scene);
    * the perturbation subspace of z_t carries the nuisance: removing it (rank R) costs less
      success under shift than removing a random subspace of the same rank.
    """
    checks: list[dict[str, Any]] = []
    shifted = [c for c in _conditions(doc) if c != "clean"]
    variants = doc.get("variants", {})
    cl = {n: v.get("closed_loop") for n, v in variants.items() if v.get("closed_loop")}
    if shifted and "full" in cl and "no_future" in cl:
        checks.append({"claim": "joint-embedding prediction makes closed-loop success robust to the shifts "
                                f"({', '.join(shifted)})",
                       "difference": "drop(no_future) − drop(full)", "expect": ">",
                       "stats": _paired(cl["full"], cl["no_future"], shifted, drop=True)})  # fmt: skip
    surgery = doc.get("surgery")
    if surgery and shifted and "nuisance" in surgery and "random" in surgery:
        rank = surgery["rank"]
        checks.append({"claim": f"removing z_t's rank-{rank} perturbation subspace keeps more success under the "
                                "shifts than removing a random one",
                       "difference": "success(nuisance removed) − success(random removed)", "expect": ">",
                       "stats": _paired(surgery["nuisance"], surgery["random"], shifted, drop=False)})  # fmt: skip
        if "temporal" in surgery:
            checks.append({"claim": f"removing z_t's rank-{rank} temporal subspace costs more success than "
                                    "removing its perturbation subspace",
                           "difference": "success(nuisance removed) − success(temporal removed)", "expect": ">",
                           "stats": _paired(surgery["nuisance"], surgery["temporal"], ["clean", *shifted],
                                            drop=False)})  # fmt: skip
    return checks


def clean_markdown(doc: Mapping[str, Any]) -> str:
    """Markdown: the clean-only evaluation with more rollouts (``doc["clean"]``), one row per variant."""
    clean = doc["clean"]
    tasks = sorted({t for cl in clean["variants"].values() for t in cl.get("tasks", {})})
    lines = ["| variant | " + " | ".join(f"`{t}`" for t in tasks) + " | success [95% CI] |",
             "|---" * (len(tasks) + 2) + "|"]  # fmt: skip
    for name, cl in clean["variants"].items():
        per = [f"{cl['tasks'][t]['successes']}/{cl['tasks'][t]['rollouts']}" if t in cl.get("tasks", {}) else "–"
               for t in tasks]  # fmt: skip
        lines.append(f"| `{name}` | " + " | ".join(per) + f" | {_cell(cl, drop=False)} |")
    return "\n".join(lines)


# Clean-success comparisons of the paper's ablations (variant set against ``full``): which part it removes.
CLEAN_ABLATIONS = (("no_future", "joint-embedding prediction"), ("no_world", "the World input"))


def clean_checks(doc: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The paper's clean ablation claims on ``doc["clean"]``: ``full`` succeeds more often than the variant
    without joint-embedding prediction and than the one without the World input (paired over scenes)."""
    clean = doc.get("clean")
    if not clean:
        return []
    cl = clean["variants"]
    checks = []
    for other, part in CLEAN_ABLATIONS:
        if "full" in cl and other in cl:
            stats = _paired(cl["full"], cl[other], ["clean"], drop=False)
            checks.append({"claim": f"{part} raises clean closed-loop success ({clean['rollouts']} rollouts per task)",
                           "difference": f"success(full) − success({other})", "expect": ">",
                           "stats": None if stats is None else {**stats, "unit": "scenes"}})  # fmt: skip
    return checks


def replicate_markdown(doc: Mapping[str, Any]) -> str:
    """Markdown: each variant's clean success in its shipped run (``doc["clean"]``) and in a second training run
    of the same recipe with another seed (``doc["replicates"]``, the same scenes), their mean and difference."""
    rep, shipped = doc["replicates"], (doc.get("clean") or {}).get("variants", {})
    lines = [f"| variant | shipped run | run with `--seed {rep['seed']}` | mean of the two | second − shipped |",
             "|---|---|---|---|---|"]  # fmt: skip
    for name, cl in rep["variants"].items():
        base = shipped.get(name)
        if base is None:
            lines.append(f"| `{name}` | – | {_cell(cl, drop=False)} | – | – |")
            continue
        mean = (base["successes"] + cl["successes"]) / (base["rollouts"] + cl["rollouts"])
        lines.append(f"| `{name}` | {_cell(base, drop=False)} | {_cell(cl, drop=False)} | {mean:.2f} | "
                     f"{cl['rate'] - base['rate']:+.3f} |")  # fmt: skip
    return "\n".join(lines)


def replicate_checks(doc: Mapping[str, Any]) -> list[dict[str, Any]]:
    """:func:`clean_checks` on the second training runs (``doc["replicates"]``): the same claims, other runs."""
    rep = doc.get("replicates")
    if not rep:
        return []
    return clean_checks({"clean": {"rollouts": rep["rollouts"], "variants": rep["variants"]}})


def format_table(result: dict[str, Any]) -> str:
    """The evaluation as text tables: one row per variant; with conditions, success per condition."""
    rows = []
    tasks: list[str] = []
    for v in result["variants"].values():
        for t in v.get("closed_loop", {}).get("tasks", {}):
            if t not in tasks:
                tasks.append(t)
    header = ["variant", "steps", "chunk MSE (held-out)", "ref: mean", "ref: hold state", *tasks, "success"]
    for name, v in result["variants"].items():
        ce = v.get("chunk_error")
        cells = [name, str(v["steps"])]
        if ce is not None:
            half = ce["policy"]["ci95"]
            cells += [f"{ce['policy']['mean']:.3f}" + (f" ± {half:.3f}" if half is not None else ""),
                      f"{ce['mean']['mean']:.3f}", f"{ce['hold_state']['mean']:.3f}"]  # fmt: skip
        else:
            cells += ["-", "-", "-"]
        cl = v.get("closed_loop")
        for t in tasks:
            r = cl["tasks"].get(t) if cl else None
            cells.append(f"{r['successes']}/{r['rollouts']}" if r else "-")
        cells.append(f"{cl['successes']}/{cl['rollouts']}" if cl else "-")
        rows.append(cells)
    text = text_table(header, rows, numbers_right=False)
    conditions = result.get("conditions") or ["clean"]
    if len(conditions) > 1:
        header = ["variant", *conditions]
        rows = []
        for name, v in result["variants"].items():
            cl = v.get("closed_loop") or {}
            cells = [name]
            for c in conditions:
                r = (cl.get("conditions") or {}).get(c)
                if r is None:
                    cells.append("-")
                    continue
                lo, hi = r["rate_ci95"]
                cell = f"{r['rate']:.2f} [{lo:.2f}, {hi:.2f}]"
                if "drop_from_clean" in r:
                    cell += f" drop {r['drop_from_clean']['mean']:+.2f}"
                cells.append(cell)
            rows.append(cells)
        text += "\n\nsuccess rate [95% Wilson interval] per condition; drop = clean − condition on the same scenes\n"
        text += text_table(header, rows, numbers_right=False)
    return text
