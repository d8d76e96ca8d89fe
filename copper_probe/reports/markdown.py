"""A Markdown report comparing variants, built from the result documents."""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from copper_probe.diagnostics import focus as focus_diag
from copper_probe.diagnostics import masking as masking_diag
from copper_probe.formatting import markdown_table, mean_pm, num, pm, small
from copper_probe.metrics.probes import DEFAULT_ALPHAS
from copper_probe.reports.measures import similarity_markdown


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
    temporal = {v: d["temporal"] for v, d in docs.items() if "temporal" in d}
    if temporal:
        out += ["## Temporal stability of z (cosine / displacement, 95% CI over episodes)", ""]
        horizons = [r["horizon"] for r in next(iter(temporal.values()))["results"]["z"]]
        rows = []
        for v, d in temporal.items():
            for rep, rws in d["results"].items():
                rows.append([v, rep, str(rws[0]["episodes"]),
                             *(f"{num(r['cosine_mean'])} ± {num(r['cosine_ci95'])} / {num(r['displacement_mean'])}" for r in rws)])
        out += markdown_table(["variant", "rep", "episodes", *(f"Δ={h}" for h in horizons)], rows) + [""]
    geometry = {v: d["geometry"] for v, d in docs.items() if "geometry" in d}
    if geometry:
        first = next(iter(geometry.values()))["results"]["z"]
        out += [f"## Perturbation–temporal geometry of z at rank {first['rank']} "
                f"({first['space']} space, D = {first['dim']}; mean ± sd over splits)", ""]
        keys = ("overlap", "energy", "overlap_heldout", "energy_pooled", "random_overlap", "random_energy")
        rows = [[v, *(pm(d["results"]["z"][k]) for k in keys)] for v, d in geometry.items()]
        out += markdown_table(["variant", *keys], rows) + [""]
        out += ["Overlap across the rank sweep:", ""]
        ranks = [s["rank"] for s in first["sweep"]]
        rows = [[v, *(num(s["overlap"]["mean"]) for s in d["results"]["z"]["sweep"])] for v, d in geometry.items()]
        rows.append(["random (k/D)", *(num(s["random_expectation"]) for s in first["sweep"])])
        out += markdown_table(["variant", *(f"k={k}" for k in ranks)], rows) + [""]
    paired = {v: d["paired"] for v, d in docs.items() if "paired" in d}
    if paired:
        out += ["## Paired clean/perturbed distances (mean ± sd over pairs)", ""]
        rows = [[v, rep, pm(r["normalized_l2"]), pm(r["cosine"])] for v, d in paired.items() for rep, r in d["results"].items()]
        out += markdown_table(["variant", "rep", "normalized L2", "cosine"], rows) + [""]
    act = {v: d["probe_action"] for v, d in docs.items() if "probe_action" in d}
    if act:
        out += ["## Linear action probe (R² on held-out episodes, mean ± sd over splits)", ""]
        rows = [[v, rep, pm(r["r2"]), pm(r["r2_variance_weighted"])] for v, d in act.items() for rep, r in d["results"].items()]
        out += markdown_table(["variant", "rep", "R² (uniform)", "R² (variance-weighted)"], rows) + [""]
    nui = {v: d["probe_perturbation"] for v, d in docs.items() if "probe_perturbation" in d}
    if nui:
        out += ["## Nuisance probe (balanced accuracy of perturbation identity)", ""]
        rows = [[v, rep, pm(r["balanced_accuracy"]), num(r["chance"])] for v, d in nui.items() for rep, r in d["results"].items()]
        out += markdown_table(["variant", "rep", "balanced accuracy", "chance"], rows) + [""]
    out += ["## Provenance", ""]
    for v in variants:
        for name, d in docs[v].items():
            out.append(f"- {v} / {name}: input `{d['input'].get('path')}` (sha256 `{d['input'].get('sha256', '')[:16]}…`), "
                       f"copper-probe {d['toolkit']['version']}, {len(d['episodes'])} episodes")
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------- the comparison report


def _diff_cells(d: Mapping[str, Any] | None) -> list[str]:
    """n, mean, 95% interval, whether it excludes 0."""
    if not d:
        return ["—", "—", "—", "—"]
    interval = "—" if d["low"] is None else f"[{small(d['low'])}, {small(d['high'])}]"
    excl = "—" if d["excludes_zero"] is None else ("yes" if d["excludes_zero"] else "no")
    return [f"{d['n']} {d.get('unit', '')}".strip(), small(d["mean"]), interval, excl]


_DIFF_HEAD = ("n", "mean difference", "95% CI", "excludes 0")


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


def _temporal_section(documents: Mapping[str, Mapping[str, Any]], comparison: Mapping[str, Any]) -> list[str]:
    temporal = {lb: d["temporal"] for lb, d in documents.items() if "temporal" in d}
    if not temporal:
        return []
    h_main = comparison["settings"]["main_horizon"]
    out = ["## Temporal stability", "",
           f"### At Δ = {h_main} (mean ± 95% CI half-width over episodes, Student t)", ""]
    rows = []
    for lb, doc in temporal.items():
        for rep, rws in doc["results"].items():
            r = next(x for x in rws if x["horizon"] == h_main)
            rows.append([lb, rep, str(r["episodes"]), mean_pm(r["cosine_mean"], r["cosine_ci95"]),
                         mean_pm(r["displacement_mean"], r["displacement_ci95"])])
    out += markdown_table(["variant", "rep", "episodes", "cosine", "displacement"], rows) + [""]
    horizons = comparison["settings"]["horizons"]
    for stat in ("cosine", "displacement"):
        out += [f"### {stat.capitalize()} at every horizon (mean ± 95% CI over episodes; n episodes in brackets)", ""]
        rows = []
        for lb, doc in temporal.items():
            for rep, rws in doc["results"].items():
                by_h = {x["horizon"]: x for x in rws}
                rows.append([lb, rep, *(f"{mean_pm(by_h[h][f'{stat}_mean'], by_h[h][f'{stat}_ci95'])} [{by_h[h]['episodes']}]"
                                         for h in horizons)])
        out += markdown_table(["variant", "rep", *(f"Δ={h}" for h in horizons)], rows) + [""]
    diffs = [(lb, rep, row) for lb, d in comparison["differences"].items() for rep, rws in d.get("temporal", {}).items()
             for row in rws]
    if diffs:
        out += [f"### Differences from {comparison['baseline']} (per-episode differences over shared episodes, "
                "Student-t 95% CI)", ""]
        rows = [[f"{lb} − {comparison['baseline']}", rep, str(row["horizon"]), stat, *_diff_cells(row[stat])]
                for lb, rep, row in diffs for stat in ("cosine", "displacement")]
        out += markdown_table(["difference", "rep", "Δ", "statistic", *_DIFF_HEAD], rows) + [""]
    return out


def _geometry_section(documents: Mapping[str, Mapping[str, Any]], comparison: Mapping[str, Any]) -> list[str]:
    geom = {lb: d["geometry"] for lb, d in documents.items() if "geometry" in d}
    if not geom:
        return []
    keys = ("overlap", "energy", "overlap_heldout", "energy_pooled", "random_overlap", "random_energy")
    rank = comparison["settings"]["rank"]
    out = ["## Perturbation–temporal geometry", "",
           f"### At rank {rank} (mean ± sd over splits, n = splits; random: n = draws × splits)", ""]
    rows = []
    for lb, doc in geom.items():
        for rep, res in doc["results"].items():
            rows.append([lb, rep, res["space"], str(res["dim"]), *(pm(res[k], 4, n=True) for k in keys), num(res["random_expectation"], 4)])
    out += markdown_table(["variant", "rep", "space", "D", *keys, "k/D"], rows) + [""]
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
        out += markdown_table(["variant", "rep", *(f"k={k}" for k in ranks)], rows) + [""]
        dropped = {lb: res["dropped_ranks"] for lb, d in geom.items() for res in d["results"].values() if res["dropped_ranks"]}
        if dropped and stat == "energy":
            out += ["Ranks dropped as infeasible: " + "; ".join(f"{lb}: {v}" for lb, v in dropped.items()), ""]
    diffs = [(lb, rep, stat, dd) for lb, d in comparison["differences"].items()
             for rep, res in d.get("geometry", {}).items() for stat, dd in res.items()]
    if diffs:
        out += [f"### Differences from {comparison['baseline']} at rank {rank} (per-split differences over the same "
                "splits of the shared episodes, Student-t 95% CI over splits)", ""]
        rows = [[f"{lb} − {comparison['baseline']}", rep, stat, *_diff_cells(dd)] for lb, rep, stat, dd in diffs]
        out += markdown_table(["difference", "rep", "statistic", *_DIFF_HEAD], rows) + [""]
    return out


def _paired_section(documents: Mapping[str, Mapping[str, Any]], comparison: Mapping[str, Any]) -> list[str]:
    paired = {lb: d["paired"] for lb, d in documents.items() if "paired" in d}
    if not paired:
        return []
    out = ["## Paired perturbation (mean ± sd over clean/perturbed pairs, n = pairs)", ""]
    rows = []
    for lb, doc in paired.items():
        for rep, res in doc["results"].items():
            rows.append([lb, rep, "all", pm(res["normalized_l2"], 4, n=True), pm(res["cosine"], 4, n=True)])
            rows += [[lb, rep, kind, pm(p["normalized_l2"], 4, n=True), pm(p["cosine"], 4, n=True)] for kind, p in res["per_perturbation"].items()]
    out += markdown_table(["variant", "rep", "perturbation", "normalized L2", "cosine"], rows) + [""]
    diffs = [(lb, rep, stat, dd) for lb, d in comparison["differences"].items()
             for rep, res in d.get("paired", {}).items() for stat, dd in res.items()]
    if diffs:
        out += [f"### Differences from {comparison['baseline']} (per-episode means over pairs, differences over shared "
                "episodes, Student-t 95% CI)", ""]
        rows = [[f"{lb} − {comparison['baseline']}", rep, stat, *_diff_cells(dd)] for lb, rep, stat, dd in diffs]
        out += markdown_table(["difference", "rep", "statistic", *_DIFF_HEAD], rows) + [""]
    return out


def _probe_settings(doc: Mapping[str, Any]) -> list[str]:
    """One line stating the probe's strength grid and folds, and whether they are PROTOCOL.md's."""

    st = doc.get("settings") or {}
    alphas = list(st.get("alphas") or [])
    protocol = len(alphas) == len(DEFAULT_ALPHAS) and st.get("cv_folds") == 5
    grid = f"{len(alphas)} strengths ({alphas[0]:g} … {alphas[-1]:g})" if alphas else "default strengths"
    line = f"Settings: {grid}, {st.get('cv_folds')} grouped folds"
    if st.get("target") == "perturbation" and st.get("max_iter") is not None:
        line += f", at most {st['max_iter']} L-BFGS iterations per fit"
    line += ": PROTOCOL.md's grid." if protocol else ": **reduced** from PROTOCOL.md's 19 strengths and 5 folds."
    return [line, ""]


def _probe_section(documents: Mapping[str, Mapping[str, Any]], comparison: Mapping[str, Any]) -> list[str]:
    out: list[str] = []
    act = {lb: d["probe_action"] for lb, d in documents.items() if "probe_action" in d}
    if act:
        out += ["## Action probes (R² on held-out episodes, mean ± sd over splits, n = splits)", ""]
        out += _probe_settings(next(iter(act.values())))
        rows = [[lb, rep, str(r["features"]), pm(r["r2"], 4, n=True), pm(r["r2_variance_weighted"], 4, n=True)]
                for lb, d in act.items() for rep, r in d["results"].items()]
        out += markdown_table(["variant", "rep", "features", "R² (uniform)", "R² (variance-weighted)"], rows) + [""]
    nui = {lb: d["probe_perturbation"] for lb, d in documents.items() if "probe_perturbation" in d}
    if nui:
        out += ["## Nuisance probe (balanced accuracy of the perturbation identity, mean ± sd over splits)", ""]
        out += _probe_settings(next(iter(nui.values())))
        rows = [[lb, rep, str(len(r["classes"])), pm(r["balanced_accuracy"], 4, n=True), num(r["chance"], 4)]
                for lb, d in nui.items() for rep, r in d["results"].items()]
        out += markdown_table(["variant", "rep", "classes", "balanced accuracy", "chance"], rows) + [""]
    diffs = [(lb, cmd, rep, stat, dd) for lb, d in comparison["differences"].items()
             for cmd in ("probe_action", "probe_perturbation") for rep, res in d.get(cmd, {}).items()
             for stat, dd in res.items()]
    if diffs:
        out += [f"### Probe differences from {comparison['baseline']} (per-split differences over the same splits of "
                "the shared episodes, Student-t 95% CI over splits)", ""]
        rows = [[f"{lb} − {comparison['baseline']}", cmd.replace("probe_", ""), rep, stat, *_diff_cells(dd)]
                for lb, cmd, rep, stat, dd in diffs]
        out += markdown_table(["difference", "probe", "rep", "statistic", *_DIFF_HEAD], rows) + [""]
    return out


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
                                 "shared episodes" if s == "all" else f"task {s}", *_diff_cells(by_scope[s])])
    if rows:
        out += [f"### Differences from {comparison['baseline']} per task (episodes: per-episode differences; splits: "
                "per-split differences; Student-t 95% CI)", ""]
        out += markdown_table(["metric", "rep", "difference", "scope", *_DIFF_HEAD], rows) + [""]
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
        extras: ``focus`` and ``masking`` documents (:mod:`copper_probe.reports.measures`), each
            a section when present.
    """

    labels = list(documents)
    out = ["# copper-probe report", "",
           f"{len(labels)} variant{'s' if len(labels) != 1 else ''} compared: " + ", ".join(f"**{lb}**" for lb in labels)
           + f"; differences are variant − {comparison['baseline']}.", ""]
    plots = comparison.get("files", {}).get("plots", {})
    out += _provenance_section(comparison, documents)
    sections = (
        (_temporal_section(documents, comparison), "temporal_cosine", "temporal cosine against horizon"),
        (_geometry_section(documents, comparison), "geometry_rank", "overlap and energy against rank"),
        (_paired_section(documents, comparison), None, ""),
        (_probe_section(documents, comparison), "probe_r2", "action-probe R² per representation"),
    )
    for lines, plot, alt in sections:
        out += lines
        if lines and plot in plots:
            out += [f"![{alt}]({plots[plot]})", ""]
    out += similarity_markdown(comparison.get("similarity"))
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
