"""A Markdown report comparing variants, built from the result documents."""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from copper_probe.diagnostics import COMPARED, TABLE_DIAGNOSTICS
from copper_probe.diagnostics import focus as focus_diag
from copper_probe.diagnostics import masking as masking_diag
from copper_probe.diagnostics import similarity as similarity_diag
from copper_probe.diagnostics.base import DIFFERENCE_HEAD, difference_cells
from copper_probe.formatting import markdown_table, mean_pm, pm
from copper_probe.reports.summary import MEANINGLESS_RANK, rank_ratio, summary_markdown


def comparison_report(title: str, docs: Mapping[str, Mapping[str, Mapping[str, Any]]], preface: str = "") -> str:
    """Markdown with one section per diagnostic and one row per variant.

    Args:
        title: the report's heading.
        docs: variant -> command name (``temporal``, ``geometry``, ``paired``,
            ``probe_action``, ``probe_perturbation``) -> result document.
        preface: Markdown placed under the title (what the inputs are).
    """
    out = [f"# {title}", ""]
    if preface:
        out += [preface, ""]
    variants = list(docs)
    for spec in COMPARED:
        present = {v: d[spec.key] for v, d in docs.items() if spec.key in d}
        if present and spec.overview is not None:
            out += spec.overview(present)
    out += ["## Provenance", ""]
    for v in variants:
        for name, d in docs[v].items():
            out.append(f"- {v} / {name}: input `{d['input'].get('path')}` (sha256 `{d['input'].get('sha256', '')[:16]}…`), "
                       f"copper-probe {d['toolkit']['version']}, {len(d['episodes'])} episodes")
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------- the comparison report


def _code(x: Any) -> str:
    return "—" if x is None or x == "" else f"`{x}`"


def _compact(value: Any) -> Any:
    """``value`` with every long list of integers (episode ids) written as its count and range."""
    if isinstance(value, Mapping):
        return {k: _compact(v) for k, v in value.items()}
    if isinstance(value, list):
        if len(value) > 8 and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            return f"{len(value)} ids, {min(value)}–{max(value)}"
        return [_compact(v) for v in value]
    return value


def _merged_readings(documents: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """One line per (document, reading) across the variants: objects merged key by key (each variant
    states the representations it has), differing plain values listed with the variants that give them."""
    merged: dict[tuple[str, str], Any] = {}
    givers: dict[tuple[str, str], dict[str, list[str]]] = {}
    for label, docs in documents.items():
        for command, doc in docs.items():
            for k, v in doc.get("readings", {}).items():
                key = (command, k)
                if isinstance(v, dict) and isinstance(merged.get(key, {}), dict) and all(
                        merged.get(key, {}).get(i, x) == x for i, x in v.items()):  # fmt: skip
                    merged[key] = {**merged.get(key, {}), **v}
                    continue
                text = json.dumps(v, sort_keys=True) if isinstance(v, (dict, list)) else str(v)
                givers.setdefault(key, {}).setdefault(text, []).append(label)
                merged.setdefault(key, None)
    lines = []
    for (command, k), v in merged.items():
        name = f"- {command} {k.replace('_', ' ')}: "
        by_value = givers.get((command, k))
        if by_value is None:
            lines.append(name + (json.dumps(v, sort_keys=True) if isinstance(v, dict) else str(v)))
        elif len(by_value) == 1:
            lines.append(name + next(iter(by_value)))
        else:
            lines.append(name + "; ".join(f"{t} ({', '.join(lbs)})" for t, lbs in by_value.items()))
    return lines


def _provenance_section(comparison: Mapping[str, Any], documents: Mapping[str, Mapping[str, Any]]) -> list[str]:
    out = ["## Inputs and provenance", ""]
    rows = []
    for rec in comparison["inputs"]:
        rows.append([rec["label"], _code(rec["variant"]), _code(rec["path"]), _code(rec["format"]), _code(rec["sha256"]),
                     str(rec["episodes"]), "—" if rec["tasks"] is None else ", ".join(map(str, rec["tasks"])),
                     str(rec["rows"]), str(rec["perturbed_rows"]),
                     ", ".join(f"{k} {tuple(v)}" for k, v in rec["reps"].items()), "yes" if rec["has_action"] else "no"])
    out += markdown_table(["label", "variant", "path", "format", "sha256", "episodes", "tasks", "rows", "perturbed rows",
                   "representations", "actions"], rows) + [""]
    for rec in comparison["inputs"]:
        ck = json.dumps(_compact(rec["checkpoint"]), sort_keys=True) if rec["checkpoint"] is not None else "not recorded"
        ds = json.dumps(_compact(rec["dataset"]), sort_keys=True) if rec["dataset"] is not None else "not recorded"
        out.append(f"- **{rec['label']}**: checkpoint {_code(ck)}; dataset {_code(ds)}; "
                   f"documents in `{rec['documents']}/`")
    st = comparison["settings"]
    out += ["", f"Toolkit: copper-probe {comparison['toolkit']['version']}. Settings: horizons "
            f"{', '.join(map(str, st['horizons']))} (main Δ = {st['main_horizon']}, stride {st['stride']}); "
            f"geometry rank {st['rank']}, {st['geometry']['space']} space, {st['random_draws']} random draws; "
            f"{st['n_splits']} splits holding out {st['test_fraction']} of each task's episodes; seed {st['seed']} "
            f"(split j uses seed + j; the random baseline uses the seed); probes "
            f"{'on' if st['probes'] else 'off (--no-probes)'}; representations "
            f"{', '.join(st['reps']) if st['reps'] else 'the defaults present in each input'}.", ""]
    out += ["Readings:", ""]
    out += [f"- {k.replace('_', ' ')}: {v}" for k, v in comparison["readings"].items()]
    out += _merged_readings(documents)
    shared = comparison["shared_episodes"]
    counts = ", ".join(f"{r['label']} has {r['episodes']}" for r in comparison["inputs"])
    same = all(r["episodes"] == len(shared) for r in comparison["inputs"])
    out += ["", f"Baseline: **{comparison['baseline']}**. Paired differences use the {len(shared)} episodes "
            f"that all {len(comparison['inputs'])} inputs share "
            + ("(every input has exactly these)." if same else f"({counts}).")]
    if comparison["notes"]:
        out += ["", "Notes:", ""] + [f"- {n}" for n in comparison["notes"]]
    return out + [""]


DEGENERATE_R2 = -1.0  # a mean R² below this: held-out targets that barely vary (SS_tot near 0)


def _withheld(entry: Mapping[str, Any], scope: str, documents: Mapping[str, Mapping[str, Any]],
              baseline: str) -> str | None:  # fmt: skip
    """Why an entry's values on ``scope`` are not ranked, or None when they can be."""
    if entry["metric"].startswith("geometry"):
        ratio = rank_ratio(documents, baseline, entry["rep"])
        if ratio is not None and ratio[0] / ratio[1] >= MEANINGLESS_RANK:
            return f"withheld: k/D = {ratio[0]}/{ratio[1]} ≥ {MEANINGLESS_RANK}"
    if entry.get("statistic") == "r2":
        low = [v[scope]["mean"] for v in entry["values"].values() if v.get(scope) is not None]
        if any(m < DEGENERATE_R2 for m in low):
            return f"withheld: R² < {DEGENERATE_R2:g} (held-out actions barely vary; SS_tot near 0)"
    return None


def _task_section(comparison: Mapping[str, Any], documents: Mapping[str, Mapping[str, Any]] | None = None) -> list[str]:
    per = comparison["per_task"]
    documents = documents or {}
    if not per:
        return []
    scopes = ["all", *([] if comparison["tasks"] is None else list(comparison["tasks"]))]
    head = ["metric", "rep", "variant", *("shared episodes" if s == "all" else f"task {s}" for s in scopes)]
    out = ["## Per task", "",
           "Values on the shared episodes overall and within each task; temporal and paired values are mean ± 95% CI "
           "over episodes, geometry and probe values mean ± sd over splits fitted within the task. Values whose "
           f"denominator is degenerate (a probe R² below {DEGENERATE_R2:g}: the task's held-out actions barely vary) "
           "or whose rank is at least half the dimension are marked and left out of the ordering.", ""]
    names = comparison.get("task_names") or {}
    if names:
        out += ["Tasks: " + "; ".join(f"**task {t}**: {name}" for t, name in names.items()) + ".", ""]
    rows = []
    for entry in per.values():
        for lb, vals in entry["values"].items():
            cells = []
            for s in scopes:
                v = vals.get(s)
                if v is None:
                    cells.append("n/a")
                elif v["unit"] == "episodes":
                    cells.append(f"{mean_pm(v['mean'], v['ci95'])} (n={v['n']})")
                else:
                    cells.append(pm(v, 4, n=True))
                if v is not None and entry.get("statistic") == "r2" and v["mean"] < DEGENERATE_R2:
                    cells[-1] += " (degenerate)"
                elif v is not None and entry["metric"].startswith("geometry") and _withheld(entry, s, documents,
                                                                                            comparison["baseline"]):
                    cells[-1] += " (k/D ≥ 0.5)"
            rows.append([entry["metric"], entry["rep"], lb, *cells])
    out += markdown_table(head, rows) + [""]
    errors = [(entry["metric"], entry["rep"], s, msg) for entry in per.values() for s, msg in entry["errors"].items()]
    if errors:
        out += ["Not computable: " + "; ".join(f"{m} {r} on {'the shared episodes' if s == 'all' else 'task ' + s}: {msg}"
                                               for m, r, s, msg in errors), ""]
    rows = []
    for entry in per.values():
        for lb, by_scope in entry["differences"].items():
            for s in scopes:
                if s in by_scope:
                    rows.append([entry["metric"], entry["rep"], f"{lb} − {comparison['baseline']}",
                                 "shared episodes" if s == "all" else f"task {s}", *difference_cells(by_scope[s])])
    if rows:
        out += [f"### Differences from {comparison['baseline']} per task (episodes: per-episode differences; splits: "
                "per-split differences; Student-t 95% CI)", ""]
        out += markdown_table(["metric", "rep", "difference", "scope", *DIFFERENCE_HEAD], rows) + [""]
    out += ["### Ordering of the variants (by decreasing mean)", ""]
    rows = []
    for entry in per.values():
        overall = entry["ordering"].get("all")
        cells = [(_withheld(entry, s, documents, comparison["baseline"]) or entry["ordering"][s]["text"])
                 if s in entry["ordering"] else "n/a" for s in scopes]  # fmt: skip
        h = entry["holds_on_tasks"]
        if h is None:
            verdict = "n/a"
        else:
            total = len(h["holds"]) + len(h["fails"]) + len(h["not_computable"])
            verdict = f"{'yes' if not h['fails'] and not h['not_computable'] else 'no'} ({len(h['holds'])} of {total} tasks"
            verdict += f"; {len(h['not_computable'])} not computable)" if h["not_computable"] else ")"
        diffs = [d for by_scope in entry["differences"].values() for d in by_scope.values() if d["excludes_zero"] is not None]
        clear = f"{sum(d['excludes_zero'] for d in diffs)} of {len(diffs)}" if diffs else "—"
        rows.append([entry["metric"], entry["rep"], *cells, verdict if overall is not None else "n/a", clear])
    out += markdown_table(["metric", "rep", *("shared episodes" if s == "all" else f"task {s}" for s in scopes),
                   "same ordering on every task", f"differences from {comparison['baseline']} whose 95% CI excludes 0"],
                  rows) + [""]
    return out


def report_markdown(documents: Mapping[str, Mapping[str, Mapping[str, Any]]], comparison: Mapping[str, Any],
                    extras: Mapping[str, Mapping[str, Any] | None] | None = None) -> str:
    """The comparison report: every number in tables, the plots linked below them.

    Args:
        documents: variant label -> command -> result document.
        comparison: the ``comparison.json`` object of :func:`copper_probe.reports.report.compare`
            with ``files`` (the CSV and plots written beside the report); its ``similarity``
            section becomes a table.
        extras: ``focus`` and ``masking`` documents (:mod:`copper_probe.diagnostics.focus`,
            :mod:`copper_probe.diagnostics.masking`), each
            a section when present.
    """

    labels = list(documents)
    out = ["# copper-probe report", "",
           f"{len(labels)} variant{'s' if len(labels) != 1 else ''} compared: " + ", ".join(f"**{lb}**" for lb in labels)
           + f"; differences are variant − {comparison['baseline']}.", ""]
    plots = comparison.get("files", {}).get("plots", {})
    extras = extras or {}
    out += summary_markdown(comparison, documents, extras.get("focus"))
    for diag in TABLE_DIAGNOSTICS:
        lines = diag.report_markdown(documents, comparison)
        out += lines
        if lines and diag.report_plot is not None and diag.report_plot[0] in plots:
            out += [f"![{diag.report_plot[1]}]({plots[diag.report_plot[0]]})", ""]
    out += similarity_diag.comparison_markdown(comparison.get("similarity"))
    if extras.get("focus") is not None:
        out += focus_diag.differences_markdown(extras["focus"], comparison["baseline"])
        out += focus_diag.markdown(extras["focus"])
    if extras.get("masking") is not None:
        out += masking_diag.markdown(extras["masking"])
    out += _task_section(comparison, documents)
    out += _provenance_section(comparison, documents)
    files = comparison.get("files", {})
    out += ["## Files", ""]
    if files.get("temporal_metrics_csv"):
        out.append(f"- `{files['temporal_metrics_csv']}`: variant,horizon,episodes,cosine_mean,cosine_ci95 of "
                   f"{files['csv_rep']}, one block per variant (the paper's figure-script layout)")
    out.append("- `comparison.json`: differences, per-task values, orderings and the similarity to the baseline")
    if files.get("focus"):
        out.append(f"- `{files['focus']}`: the attention-focus document (per episode, view, map and region)")
    if files.get("masking"):
        out.append(f"- `{files['masking']}`: the patch-masking document (per episode, region and channel)")
    for lb, docs in comparison.get("documents", {}).items():
        out.append(f"- {lb}: " + ", ".join(f"`{p}`" for p in docs.values()))
    return "\n".join(out) + "\n"
