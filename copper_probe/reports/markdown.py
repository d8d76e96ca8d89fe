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
        ck = json.dumps(rec["checkpoint"], sort_keys=True) if rec["checkpoint"] is not None else "not recorded"
        ds = json.dumps(rec["dataset"], sort_keys=True) if rec["dataset"] is not None else "not recorded"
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
    seen: set[str] = set()
    for docs in documents.values():
        for command, doc in docs.items():
            for k, v in doc.get("readings", {}).items():
                line = f"- {command} {k.replace('_', ' ')}: {json.dumps(v, sort_keys=True) if isinstance(v, dict) else v}"
                if line not in seen:
                    seen.add(line)
                    out.append(line)
    shared = comparison["shared_episodes"]
    counts = ", ".join(f"{r['label']} has {r['episodes']}" for r in comparison["inputs"])
    same = all(r["episodes"] == len(shared) for r in comparison["inputs"])
    out += ["", f"Baseline: **{comparison['baseline']}**. Paired differences use the {len(shared)} episodes "
            f"that all {len(comparison['inputs'])} inputs share "
            + ("(every input has exactly these)." if same else f"({counts}).")]
    if comparison["notes"]:
        out += ["", "Notes:", ""] + [f"- {n}" for n in comparison["notes"]]
    return out + [""]


def _task_section(comparison: Mapping[str, Any]) -> list[str]:
    per = comparison["per_task"]
    if not per:
        return []
    scopes = ["all", *([] if comparison["tasks"] is None else list(comparison["tasks"]))]
    head = ["metric", "rep", "variant", *("shared episodes" if s == "all" else f"task {s}" for s in scopes)]
    out = ["## Per task", "",
           "Values on the shared episodes overall and within each task; temporal and paired values are mean ± 95% CI "
           "over episodes, geometry and probe values mean ± sd over splits fitted within the task.", ""]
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
        cells = [entry["ordering"][s]["text"] if s in entry["ordering"] else "n/a" for s in scopes]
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
    out += _provenance_section(comparison, documents)
    for diag in TABLE_DIAGNOSTICS:
        lines = diag.report_markdown(documents, comparison)
        out += lines
        if lines and diag.report_plot is not None and diag.report_plot[0] in plots:
            out += [f"![{diag.report_plot[1]}]({plots[diag.report_plot[0]]})", ""]
    out += similarity_diag.comparison_markdown(comparison.get("similarity"))
    extras = extras or {}
    if extras.get("focus") is not None:
        out += focus_diag.markdown(extras["focus"])
    if extras.get("masking") is not None:
        out += masking_diag.markdown(extras["masking"])
    out += _task_section(comparison)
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
