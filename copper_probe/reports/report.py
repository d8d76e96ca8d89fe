"""``copper-probe report``: several exports of one dataset compared as variants.

Each input (an export directory or a feature file) is one variant. The report gives
every variant's own numbers (the result documents of :mod:`.documents`, on all of
its episodes) and the differences ``variant − baseline`` paired over the episodes
that every input shares:

* temporal stability and paired distances: per-episode differences, Student-t 95%
  interval over the shared episodes (the episode is the statistical unit);
* geometry and probes: recomputed on the shared episodes, whose deterministic
  splits are then the same for every variant (the same episodes and tasks give the
  same splits), so the per-split differences get a t interval over the splits.

The same comparisons are repeated within each task's shared episodes (geometry and
the action probe refitted on that task alone; the nuisance probe, the slowest fit,
only overall), and an ordering table states whether the overall ordering of the
variants holds on every task.

What is compared, in which unit, and how each section reads comes from the
diagnostics' registry (:data:`copper_probe.diagnostics.COMPARED`); this module pairs
the values and writes the files.

Beyond the paper's tables:

* **Similarity** (on by default, ``ReportConfig.similarity``): linear CKA (plain and
  debiased) and the orthogonal Procrustes distance of each variant's z and v against
  the baseline's (:func:`copper_probe.diagnostics.similarity.against_baseline`), on the
  clean frames both hold: rows matched by (dataset, episode, frame).
* **Attention focus** (whenever an input is an export with attention and masks are
  found): :func:`copper_probe.diagnostics.focus.focus_of_inputs` with its defaults, the
  masks from ``--masks DIR`` or the ``masks/`` folder beside each dataset the export's
  provenance names. An input without attention or masks is named in the notes.
* **Patch masking** (only with ``patch_masking``: it runs the checkpoints again, so
  it is run by :mod:`copper_probe.workflows.report`) from each export's checkpoint.

Everything is built in a temporary folder beside the output folder and renamed
into place at the end, so a report folder is either complete or absent.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from copper_probe import __version__
from copper_probe.diagnostics import COMPARED, Compared
from copper_probe.diagnostics.base import split_values, write_json
from copper_probe.diagnostics.focus import focus_of_inputs
from copper_probe.diagnostics.similarity import against_baseline
from copper_probe.diagnostics.temporal import csv as temporal_csv
from copper_probe.errors import UserInputError
from copper_probe.formatting import signed_interval
from copper_probe.io import load_representations
from copper_probe.io.table import (
    PerturbedViews,
    RepresentationTable,
    validate_table,
)
from copper_probe.metrics.geometry import GeometryConfig
from copper_probe.metrics.probes import (
    DEFAULT_ALPHAS,
    ProbeConfig,
    parse_rep,
)
from copper_probe.metrics.splits import episode_tasks
from copper_probe.metrics.stats import mean_ci
from copper_probe.metrics.temporal import (
    DEFAULT_HORIZONS,
    check_horizons,
)
from copper_probe.models.shipped import portable_path
from copper_probe.reports.closed_loop import (
    CAVEAT,
    closed_loop_checks,
    closed_loop_markdown,
    closed_loop_plot,
)
from copper_probe.reports.findings import verdict
from copper_probe.reports.html import markdown_to_html
from copper_probe.reports.markdown import report_markdown
from copper_probe.reports.plots import write_plots

logger = logging.getLogger(__name__)

REPORT_MD = "REPORT.md"
REPORT_HTML = "REPORT.html"
COMPARISON_JSON = "comparison.json"
TEMPORAL_CSV = "temporal_metrics.csv"
# Default representations per diagnostic, each kept where the input has it.
DEFAULT_REPS: dict[str, tuple[str, ...]] = {c.key: c.default_reps for c in COMPARED}
COMMANDS = tuple(DEFAULT_REPS)
_SPECS: dict[str, Compared] = {c.key: c for c in COMPARED}
FOCUS_JSON = "focus.json"
MASKING_JSON = "masking.json"
# The paper's main horizon; the largest requested one stands in when it is absent.
MAIN_HORIZON = 16
# Keys of the dataset provenance that identify a dataset, most specific first.
_DATASET_KEYS = ("id", "repo_id", "sha256", "fingerprint", "root", "path", "name")


@dataclasses.dataclass(frozen=True)
class ReportConfig:
    """Settings of a report; defaults are PROTOCOL.md's."""

    horizons: tuple[int, ...] = DEFAULT_HORIZONS  # temporal Δ values, in recorded frames after the stride
    stride: int = 1  # temporal: keep every stride-th recorded frame first
    rank: int = 8  # geometry's main rank
    n_splits: int = 5  # episode-level splits of geometry and the probes
    test_fraction: float = 0.2  # share of each task's episodes held out per split
    seed: int = 0  # split j uses seed + j; the geometry random baseline uses seed too
    random_draws: int = 16  # Haar-random subspaces of the geometry baseline
    reps: tuple[str, ...] | None = None  # representations for every diagnostic; None = DEFAULT_REPS where present
    baseline: str | None = None  # variant label the differences are taken against; None = the first input
    probes: bool = True  # run the action and nuisance probes (the slow part)
    probe_alphas: tuple[float, ...] = DEFAULT_ALPHAS  # probe L2 strengths searched
    probe_cv_folds: int = 5  # grouped folds choosing a probe's strength
    probe_max_iter: int = 100  # L-BFGS iterations per logistic fit of the nuisance probe (solver "full")
    probe_solver: str = "path"  # the nuisance probe's logistic solver (copper_probe.metrics.probes.LOGISTIC_SOLVERS)
    allow_mixed: bool = False  # accept inputs whose provenance names different datasets
    overwrite: bool = False  # replace an existing report folder
    similarity: bool = True  # CKA and Procrustes of each variant's z and v against the baseline's (shared frames)
    masks: tuple[str, ...] | None = None  # mask folders, one per dataset (None: <dataset>/masks where present)
    patch_masking: bool = False  # run each export's checkpoint again for the patch-masking table
    device: str = "cpu"  # torch device of the patch masking
    evaluation: str | None = None  # a `copper-probe evaluate --json` document: adds the closed-loop section

    def __post_init__(self) -> None:
        object.__setattr__(self, "horizons", check_horizons(self.horizons))
        if self.stride < 1:
            raise UserInputError(f"--stride must be >= 1, got {self.stride}")
        if not 0.0 < self.test_fraction < 1.0:
            raise UserInputError(f"--test-fraction must lie in (0, 1), got {self.test_fraction}")
        if self.reps is not None:
            if not self.reps:
                raise UserInputError("--rep needs at least one representation, e.g. --rep z,v")
            for rep in self.reps:
                parse_rep(rep)
        # The metric configs validate rank, splits, draws and strengths with their own messages.
        self.geometry_config()
        self.probe_config()

    def geometry_config(self) -> GeometryConfig:
        return GeometryConfig(rank=self.rank, n_splits=self.n_splits, test_fraction=self.test_fraction,
                              seed=self.seed, random_draws=self.random_draws)

    def probe_config(self) -> ProbeConfig:
        if self.n_splits < 1:
            raise UserInputError(f"--splits must be >= 1, got {self.n_splits}")
        return ProbeConfig(n_splits=self.n_splits, test_fraction=self.test_fraction, seed=self.seed,
                           alphas=self.probe_alphas, cv_folds=self.probe_cv_folds, max_iter=self.probe_max_iter,
                           solver=self.probe_solver)  # fmt: skip

    @property
    def main_horizon(self) -> int:
        return MAIN_HORIZON if MAIN_HORIZON in self.horizons else max(self.horizons)


@dataclasses.dataclass(frozen=True)
class Variant:
    """One input of the comparison."""

    label: str  # unique name in the report (the recorded variant, made unique)
    slug: str  # folder name of its JSON documents
    table: RepresentationTable


# ----------------------------------------------------------------------------- inputs


def _label_of(table: RepresentationTable, path: str) -> str:
    if table.variant:
        return table.variant
    p = Path(path.rstrip("/"))
    return p.stem if p.suffix else p.name


def _unique(names: Sequence[str], reserved: Sequence[str] = ()) -> list[str]:
    """Names made unique by suffixing ``-2``, ``-3``, … to repeats and to ``reserved`` names."""
    seen: dict[str, int] = {r: 1 for r in reserved}
    out = []
    taken = set(names) | set(reserved)
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        if seen[n] == 1:
            out.append(n)
            continue
        i = seen[n]
        while f"{n}-{i}" in taken:
            i += 1
        seen[n] = i
        taken.add(f"{n}-{i}")
        out.append(f"{n}-{i}")
    return out


def _slug(label: str) -> str:
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", label).strip("._")
    return s or "variant"


def dataset_identity(table: RepresentationTable) -> str | None:
    """What names the dataset an input came from, or None when it records none.

    A string is taken as is; a mapping by its first identifying key (``id``,
    ``repo_id``, ``sha256``, ``fingerprint``, ``root``, ``path``, ``name``), else its
    canonical JSON.
    """
    prov = table.source.get("provenance") or {}
    ds = prov.get("dataset") if isinstance(prov, Mapping) else None
    if ds is None or ds == "" or ds == {}:
        return None
    if isinstance(ds, Mapping):
        for key in _DATASET_KEYS:
            if ds.get(key):
                return f"{key}={ds[key]}"
        return json.dumps(ds, sort_keys=True)
    return str(ds)


def load_variants(paths: Sequence[str | os.PathLike[str]], allow_mixed: bool = False) -> list[Variant]:
    """Open every input and name it; inputs of different datasets need ``allow_mixed``.

    Raises:
        UserInputError: no inputs, an input that cannot be read, mixed datasets.
    """

    if not paths:
        raise UserInputError("report needs at least one input: pass EXPORT/ directories or feature files, e.g. "
                             "copper-probe report full/ no_future/ --out report/")
    tables = [load_representations(p) for p in paths]
    labels = _unique([_label_of(t, str(p)) for t, p in zip(tables, paths)])
    # A variant's documents must not land in the folder of the plots.
    slugs = _unique([_slug(lb) for lb in labels], reserved=("plots",))
    variants = [Variant(label=lb, slug=s, table=t) for lb, s, t in zip(labels, slugs, tables)]
    ids = {v.label: dataset_identity(v.table) for v in variants}
    distinct = sorted({i for i in ids.values() if i is not None})
    if len(distinct) > 1 and not allow_mixed:
        listing = "; ".join(f"{lb}: {i}" for lb, i in ids.items() if i is not None)
        raise UserInputError(
            f"the inputs come from different datasets ({listing}); compare exports of one dataset, "
            "or pass --allow-mixed to compare them anyway"
        )
    return variants


def _task_map(variants: Sequence[Variant], shared: Sequence[int]) -> dict[int, int] | None:
    """Task of each shared episode, agreed by every input that records tasks (None: none does)."""
    out: dict[int, int] | None = None
    owner = ""
    for v in variants:
        if v.table.task is None:
            continue
        tasks = episode_tasks(v.table.episode, v.table.task)
        mine = {e: tasks[e] for e in shared}
        if out is None:
            out, owner = mine, v.label
            continue
        for e in shared:
            if mine[e] != out[e]:
                raise UserInputError(
                    f"episode {e} is task {out[e]} in {owner} but task {mine[e]} in {v.label}; the inputs do not "
                    "come from the same dataset (pass exports of one dataset)"
                )
    return out


def task_names(variants: Sequence[Variant], tasks: Mapping[int, int] | None) -> dict[str, str]:
    """Task id -> instruction, from the first export whose provenance lists its episodes' instructions."""
    if tasks is None:
        return {}
    for v in variants:
        episodes = (v.table.source.get("provenance") or {}).get("episodes")
        if not isinstance(episodes, list):
            continue
        names: dict[str, str] = {}
        for rec in episodes:
            if isinstance(rec, Mapping) and isinstance(rec.get("id"), int) and isinstance(rec.get("instruction"), str):
                task = tasks.get(rec["id"])
                if task is not None:
                    names.setdefault(str(task), rec["instruction"])
        if names:
            return dict(sorted(names.items(), key=lambda kv: int(kv[0])))
    return {}


def subset_table(table: RepresentationTable, episodes: Sequence[int], tasks: Mapping[int, int] | None = None) -> RepresentationTable:
    """The rows (and perturbed views) of ``episodes``; ``tasks`` overrides the task ids.

    Giving every input the same episode→task map is what makes their splits equal.
    """
    keep = torch.isin(table.episode, torch.tensor(sorted(int(e) for e in episodes), dtype=torch.int64))
    idx = keep.nonzero()[:, 0]
    new_row = torch.full((table.num_rows,), -1, dtype=torch.int64)
    new_row[idx] = torch.arange(idx.numel())
    episode = table.episode[idx]
    if tasks is not None:
        task = torch.tensor([tasks[int(e)] for e in episode.tolist()], dtype=torch.int64)
    else:
        task = None if table.task is None else table.task[idx]
    perturbed = None
    if table.perturbed is not None:
        p = table.perturbed
        m = keep[p.row]
        perturbed = PerturbedViews(reps={k: x[m] for k, x in p.reps.items()}, row=new_row[p.row[m]],
                                   kind=p.kind[m], names=p.names)
    return validate_table(dataclasses.replace(
        table,
        reps={k: x[idx] for k, x in table.reps.items()},
        episode=episode,
        frame=table.frame[idx],
        task=task,
        action=None if table.action is None else table.action[idx],
        perturbed=perturbed,
    ))


# ----------------------------------------------------------------------------- representations


def reps_for(table: RepresentationTable, command: str, requested: Sequence[str] | None) -> list[str]:
    """The representations ``command`` analyses for this input.

    An explicit representation the input lacks is kept, so that the document names
    it in its error; one whose command needs data the input lacks (perturbed views,
    actions) is dropped, like a default. A ``+`` joint only applies to the probes.
    """
    spec = _SPECS[command]
    if not requested:
        return [r for r in spec.default_reps if spec.applies(table, r)]
    chosen = list(requested) if spec.joint else [r for r in requested if "+" not in r]
    if any(p not in table.reps for r in chosen for p in parse_rep(r)):
        return chosen
    return [r for r in chosen if spec.applies(table, r)]


# ----------------------------------------------------------------------------- statistics


# ----------------------------------------------------------------------------- the computation


class _Analysis:
    """Caches one variant's subset computations, keyed by (episodes, command, rep)."""

    def __init__(self, variant: Variant, cfg: ReportConfig, tasks: Mapping[int, int] | None) -> None:
        self.v = variant
        self.cfg = cfg
        self.tasks = tasks
        self._cache: dict[tuple, Any] = {}
        self._tables: dict[tuple[int, ...], RepresentationTable] = {}

    def adopt(self, documents: Mapping[str, Mapping[str, Any]], shared: Sequence[int]) -> None:
        """Reuse the documents' results as the shared-episode ones when they are the same computation.

        They are when the variant has exactly the shared episodes and its own task
        ids are the common ones, so its splits are the shared splits.
        """
        t = self.v.table
        own_tasks = None if t.task is None else episode_tasks(t.episode, t.task)
        if t.episodes() != list(shared) or own_tasks != (None if self.tasks is None else dict(self.tasks)):
            return
        for command in (c.key for c in COMPARED if c.unit == "splits"):
            for rep, res in documents.get(command, {}).get("results", {}).items():
                self._cache[(command, rep, tuple(shared))] = res

    def table(self, episodes: Sequence[int]) -> RepresentationTable:
        key = tuple(episodes)
        if key not in self._tables:
            self._tables[key] = subset_table(self.v.table, episodes, self.tasks)
        return self._tables[key]

    def get(self, key: tuple, fn: Callable[[], Any]) -> Any:
        if key not in self._cache:
            self._cache[key] = fn()
        return self._cache[key]

    def units(self, command: str, rep: str) -> dict[int, Any]:
        """episode -> the values ``command`` (an episode-unit document: temporal, paired) pairs."""
        spec = _SPECS[command]
        return self.get((command, rep), lambda: spec.unit_values(self.v.table, rep, self.cfg))

    def fit(self, command: str, rep: str, episodes: Sequence[int]) -> dict[str, Any]:
        """The split-based result of ``command`` (geometry or a probe) refitted on ``episodes``."""
        spec = _SPECS[command]
        return self.get((command, rep, tuple(episodes)), lambda: spec.refit(self.table(episodes), rep, self.cfg))


def _documents(v: Variant, cfg: ReportConfig, notes: list[str]) -> dict[str, dict[str, Any]]:
    """The per-variant result documents on all of the variant's episodes.

    A diagnostic the input has no data for (no perturbed views, no actions, no z) is
    left out and named in ``notes``.
    """
    t = v.table
    docs: dict[str, dict[str, Any]] = {}
    steps = [c for c in COMPARED if cfg.probes or not c.key.startswith("probe")]
    for spec in tqdm(steps, desc=f"report {v.label}", unit="diagnostic", disable=None, leave=False):
        reps = reps_for(t, spec.key, cfg.reps)
        if not reps:
            notes.append(f"{v.label}: no {spec.key.replace('_', ' ')} (the input has none of "
                         f"{', '.join(cfg.reps or spec.default_reps)}{spec.lacking()})")
            continue
        docs[spec.key] = spec.document(t, cfg, reps, v.label)
    return docs


def _check_same_splits(a: Mapping[str, Any], b: Mapping[str, Any], what: str) -> None:
    if [s.get("test_episodes") for s in a["splits"]] != [s.get("test_episodes") for s in b["splits"]]:
        raise RuntimeError(f"{what}: the two variants' splits differ although their episodes and tasks agree")


# Metrics of the per-task comparison: name -> (command, statistic, what it is).
TASK_METRICS: dict[str, tuple[str, str, str]] = {
    "temporal_cosine": ("temporal", "cosine", "temporal cosine at the main horizon (95% CI over episodes)"),
    "geometry_overlap": ("geometry", "overlap", "geometry overlap at the main rank (± sd over splits within the task)"),
    "geometry_energy": ("geometry", "energy", "geometry energy at the main rank (± sd over splits within the task)"),
    "paired_cosine": ("paired", "cosine", "paired clean/perturbed cosine (95% CI over episodes)"),
    "probe_action_r2": ("probe_action", "r2", "action-probe R² (± sd over splits within the task)"),
}


def _metric_values(a: _Analysis, metric: str, rep: str, episodes: Sequence[int], cfg: ReportConfig) -> tuple[dict[str, Any], dict[int, float]]:
    """(value statistics, unit values for pairing) of a metric on ``episodes``.

    Unit values are keyed by episode id (temporal, paired) or split index (geometry, probes).
    """
    command, stat, _ = TASK_METRICS[metric]
    spec = _SPECS[command]
    if spec.unit == "episodes":
        per = a.units(command, rep)
        if spec.per_horizon:
            h = cfg.main_horizon
            vals = {e: per[e][stat][h] for e in episodes if e in per and h in per[e][stat]}
            if not vals:
                raise UserInputError(f"no episode here is longer than Δ = {h} frames")
        else:
            vals = {e: per[e][stat] for e in episodes if e in per}
            if not vals:
                raise UserInputError("no episode here has perturbed views")
        return mean_ci(list(vals.values()), unit="episodes"), vals
    res = a.fit(command, rep, episodes)
    vals = {int(s["split"]): float(s[stat]) for s in res["splits"]}
    return mean_ci(list(vals.values()), unit="splits"), vals


def _paired_episode_diff(a_vals: Mapping[int, float], b_vals: Mapping[int, float], episodes: Sequence[int]) -> dict[str, Any] | None:
    both = [e for e in episodes if e in a_vals and e in b_vals]
    if not both:
        return None
    out = mean_ci([a_vals[e] - b_vals[e] for e in both], difference=True)
    out["unit"] = "episodes"
    return out


def _ordering(values: Mapping[str, float]) -> str:
    """``a > b = c``: labels by decreasing value, ``=`` for exact ties."""
    items = sorted(values.items(), key=lambda kv: (-kv[1], list(values).index(kv[0])))
    out = items[0][0]
    for (_, prev), (name, val) in zip(items, items[1:]):
        out += (" = " if val == prev else " > ") + name
    return out


def _rank_order(values: Mapping[str, float]) -> list[list[str]]:
    """Groups of tied labels by decreasing value: the ordering as data."""
    groups: list[list[str]] = []
    last: float | None = None
    for name, val in sorted(values.items(), key=lambda kv: (-kv[1], list(values).index(kv[0]))):
        if last is not None and val == last:
            groups[-1].append(name)
        else:
            groups.append([name])
        last = val
    return groups


def resolve_baseline(labels: Sequence[str], baseline: str | None) -> str:
    """The label differences are taken against: ``baseline``, or the first input's."""
    if baseline is None:
        return labels[0]
    if baseline not in labels:
        raise UserInputError(f"--baseline '{baseline}' is not one of the inputs' variants ({', '.join(labels)}); "
                             "pass one of those")
    return baseline


class _RepIndex:
    """Which representations each variant's documents hold, per command."""

    def __init__(self, documents: Mapping[str, Mapping[str, Any]], labels: Sequence[str], baseline: str) -> None:
        self.documents, self.labels, self.baseline = documents, list(labels), baseline

    def of(self, label: str, command: str) -> list[str]:
        doc = self.documents[label].get(command)
        return list(doc["settings"]["reps"]) if doc else []

    def common(self, command: str, among: Sequence[str] | None = None) -> list[str]:
        """Representations of the baseline that every label in ``among`` (default: all) also has."""
        group = self.labels if among is None else among
        return [r for r in self.of(self.baseline, command) if all(r in self.of(lb, command) for lb in group)]

    def holders(self, command: str, rep: str) -> list[str]:
        """The labels that have ``rep`` for ``command`` (a no_world variant has no z, a no_vision one no v)."""
        return [lb for lb in self.labels if rep in self.of(lb, command)]


def _difference(a: _Analysis, base: _Analysis, spec: Compared, rep: str, shared: Sequence[int], cfg: ReportConfig) -> Any:
    """``a − base`` for one document and representation, paired over its unit (episodes or splits)."""
    if spec.unit == "episodes":
        pa, pb = a.units(spec.key, rep), base.units(spec.key, rep)
        if spec.per_horizon:
            rows = []
            for h in cfg.horizons:
                row: dict[str, Any] = {"horizon": h}
                for stat in spec.stats:
                    row[stat] = _paired_episode_diff({e: x[stat][h] for e, x in pa.items() if h in x[stat]},
                                                     {e: x[stat][h] for e, x in pb.items() if h in x[stat]}, shared)
                rows.append(row)
            return rows
        return {stat: _paired_episode_diff({e: x[stat] for e, x in pa.items()}, {e: x[stat] for e, x in pb.items()}, shared)
                for stat in spec.stats}  # fmt: skip
    ra, rb = a.fit(spec.key, rep, shared), base.fit(spec.key, rep, shared)
    _check_same_splits(ra, rb, f"{spec.key} {rep}")
    return {stat: mean_ci([x - y for x, y in zip(split_values(ra, stat), split_values(rb, stat), strict=True)],
                          difference=True, unit="splits")
            for stat in spec.stats}  # fmt: skip


def compare(variants: Sequence[Variant], cfg: ReportConfig) -> dict[str, Any]:
    """Documents, paired differences, per-task values and orderings of ``variants``.

    Returns:
        ``{"documents": {label: {command: doc}}, "comparison": JSON-able dict}``.

    Raises:
        UserInputError: an unknown baseline, no shared episodes, a missing --rep.
    """
    labels = [v.label for v in variants]
    baseline = resolve_baseline(labels, cfg.baseline)
    shared = sorted(set.intersection(*(set(v.table.episodes()) for v in variants)))
    if not shared:
        raise UserInputError(
            "the inputs share no episode ids (" + "; ".join(f"{v.label}: {len(v.table.episodes())} episodes" for v in variants)
            + "); paired differences need exports of the same episodes"
        )
    tasks = _task_map(variants, shared)
    by_task: dict[int, list[int]] = {}
    for e in shared:
        by_task.setdefault(0 if tasks is None else tasks[e], []).append(e)
    analyses = {v.label: _Analysis(v, cfg, tasks) for v in variants}
    notes: list[str] = []
    documents = {v.label: _documents(v, cfg, notes) for v in variants}
    for v in variants:
        analyses[v.label].adopt(documents[v.label], shared)
    base = analyses[baseline]
    others = [lb for lb in labels if lb != baseline]

    reps = _RepIndex(documents, labels, baseline)
    differences: dict[str, dict[str, Any]] = {lb: {} for lb in others}
    for lb in others:
        for spec in COMPARED:
            for rep in reps.common(spec.key, [baseline, lb]):
                differences[lb].setdefault(spec.key, {})[rep] = _difference(analyses[lb], base, spec, rep, shared, cfg)
    per_task = _per_task(analyses, labels, baseline, shared, by_task, tasks is not None, cfg,
                         lambda command: reps.common(command, [baseline]), reps.holders, notes)
    similarity = against_baseline(variants, baseline, notes) if cfg.similarity else None
    comparison = {
        "command": "report",
        "toolkit": {"name": "copper-probe", "version": __version__},
        "inputs": [_input_record(v) for v in variants],
        "settings": {**dataclasses.asdict(cfg), "main_horizon": cfg.main_horizon,
                     "evaluation": None if cfg.evaluation is None else _portable(cfg.evaluation),
                     "geometry": dataclasses.asdict(cfg.geometry_config()),
                     "probe": {k: val for k, val in dataclasses.asdict(cfg.probe_config()).items() if k != "alphas"}},
        "readings": {
            "differences": "variant − baseline, paired over the episodes every input shares",
            "temporal_paired_ci": "per-episode differences, Student t 95% interval over the shared episodes",
            "geometry_probe_ci": "per-split differences over the same deterministic splits of the shared episodes, "
                                 "Student t 95% interval over the splits",
            "per_task": "the same on each task's shared episodes; geometry and the action probe refitted within the task; "
                        "the nuisance probe overall only",
            "ordering": "variants by decreasing mean; '=' an exact tie",
            "values": "each variant's own numbers use all of its episodes (the per-variant documents)",
            "similarity": "linear CKA (plain, debiased) and Procrustes of each variant against the baseline on the "
                          "clean frames both hold",
            "focus": f"attention focus of the exports with attention, on --masks or <dataset>/masks ({FOCUS_JSON})",
            "patch_masking": f"with --patch-masking only: each export's checkpoint rerun on its sampled frames with "
                             f"each mask region removed ({MASKING_JSON})",
        },
        "baseline": baseline,
        "variants": labels,
        "shared_episodes": shared,
        "tasks": None if tasks is None else {str(t): eps for t, eps in sorted(by_task.items())},
        "task_names": task_names(variants, tasks),
        "differences": differences,
        "per_task": per_task,
        "similarity": similarity,
        "notes": notes,
    }
    return {"documents": documents, "comparison": comparison}


def _per_task(
    analyses: Mapping[str, _Analysis],
    labels: Sequence[str],
    baseline: str,
    shared: Sequence[int],
    by_task: Mapping[int, Sequence[int]],
    has_tasks: bool,
    cfg: ReportConfig,
    common_reps: Callable[[str], list[str]],
    holders: Callable[[str, str], list[str]],
    notes: list[str],
) -> dict[str, Any]:
    """Values, differences and orderings per metric, overall (shared episodes) and per task."""
    scopes: list[tuple[str, Sequence[int]]] = [("all", shared)]
    if has_tasks:
        scopes += [(str(t), eps) for t, eps in sorted(by_task.items())]
    else:
        notes.append("the inputs record no task ids: the per-task comparison is the overall one")
    out: dict[str, Any] = {}
    for metric, (command, stat, what) in TASK_METRICS.items():
        if command.startswith("probe") and not cfg.probes:
            continue
        for rep in common_reps(command):
            # Compared among the variants that have this representation.
            present = holders(command, rep)
            if len(present) < 2:
                continue
            entry: dict[str, Any] = {"metric": metric, "rep": rep, "statistic": stat, "what": what,
                                     "values": {}, "differences": {}, "ordering": {}, "errors": {}}
            for scope, eps in scopes:
                unit_vals: dict[str, dict[int, float]] = {}
                try:
                    for lb in present:
                        value, vals = _metric_values(analyses[lb], metric, rep, eps, cfg)
                        entry["values"].setdefault(lb, {})[scope] = value
                        unit_vals[lb] = vals
                except UserInputError as exc:
                    # A task too small for its own splits or rank has no within-task value; say why.
                    entry["errors"][scope] = str(exc)
                    for lb in present:
                        entry["values"].get(lb, {}).pop(scope, None)
                    continue
                means = {lb: entry["values"][lb][scope]["mean"] for lb in present}
                entry["ordering"][scope] = {"text": _ordering(means), "groups": _rank_order(means)}
                for lb in present:
                    if lb == baseline:
                        continue
                    a, b = unit_vals[lb], unit_vals[baseline]
                    keys = sorted(set(a) & set(b))
                    if keys:
                        entry["differences"].setdefault(lb, {})[scope] = {
                            **mean_ci([a[k] - b[k] for k in keys], difference=True), "unit": entry["values"][lb][scope]["unit"]}
            overall = entry["ordering"].get("all")
            task_scopes = [s for s, _ in scopes if s != "all"]
            computed = [s for s in task_scopes if s in entry["ordering"]]
            entry["holds_on_tasks"] = None if overall is None or not task_scopes else {
                "holds": [s for s in computed if entry["ordering"][s]["groups"] == overall["groups"]],
                "fails": [s for s in computed if entry["ordering"][s]["groups"] != overall["groups"]],
                "not_computable": [s for s in task_scopes if s not in computed],
            }
            out[f"{metric}/{rep}"] = entry
    return out


def _input_record(v: Variant) -> dict[str, Any]:
    t = v.table
    prov = dict(t.source.get("provenance") or {})
    return {
        "label": v.label,
        "variant": t.variant,
        "documents": v.slug,
        "path": t.source.get("path"),
        "format": t.source.get("format"),
        "sha256": t.source.get("sha256"),
        "checkpoint": prov.get("checkpoint"),
        "dataset": prov.get("dataset"),
        "provenance": prov,
        "rows": t.num_rows,
        "perturbed_rows": 0 if t.perturbed is None else t.perturbed.count,
        "episodes": len(t.episodes()),
        "tasks": None if t.task is None else sorted(set(t.task.tolist())),
        "reps": {k: list(x.shape[1:]) for k, x in sorted(t.reps.items())},
        "has_action": t.action is not None,
    }


# ----------------------------------------------------------------------------- writing


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise UserInputError(f"--out {out} is a file, not a folder; choose a folder path for the report")
    if out.is_dir() and any(out.iterdir()):
        if not (out / REPORT_MD).exists():
            raise UserInputError(f"--out {out} exists and is not a report folder (no {REPORT_MD}); choose a new or empty folder")
        if not overwrite:
            raise UserInputError(f"--out {out} already holds a report; pass --overwrite to replace it or choose another folder")


def _publish_modes(root: Path) -> None:
    """Ordinary permissions (as the umask allows) for what temporary-file helpers created private."""
    umask = os.umask(0)
    os.umask(umask)
    for path in [root, *root.rglob("*")]:
        path.chmod((0o777 if path.is_dir() else 0o666) & ~umask)


@contextlib.contextmanager
def _staging(out: Path):
    """A temporary folder beside ``out``, renamed onto it when the block succeeds.

    Parent folders it had to create are removed again on failure.
    """
    created: list[Path] = []
    parent = out.parent
    try:
        missing = []
        p = parent
        while not p.exists():
            missing.append(p)
            p = p.parent
        for m in reversed(missing):
            m.mkdir()
            created.append(m)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=parent))
    except OSError as exc:
        for m in reversed(created):
            with contextlib.suppress(OSError):
                m.rmdir()
        raise UserInputError(f"cannot write the report into {out}: {exc.strerror or exc}; choose a writable --out folder") from exc
    try:
        yield tmp
        _publish_modes(tmp)
        old = None
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=parent))
            os.replace(out, old / "report")
        os.replace(tmp, out)
        if old is not None:
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for m in reversed(created):
            with contextlib.suppress(OSError):
                m.rmdir()
        raise


def temporal_metrics_csv(documents: Mapping[str, Mapping[str, Any]], rep: str) -> str:
    """The paper's figure-script CSV: one block of rows per variant (its ``rep`` rows)."""
    lines = ["variant,horizon,episodes,cosine_mean,cosine_ci95"]
    for label, docs in documents.items():
        doc = docs.get("temporal")
        if doc is None or rep not in doc["results"]:
            continue
        lines += temporal_csv(doc, rep, label).splitlines()[1:]
    return "\n".join(lines) + "\n"


def _portable(path: str) -> str:
    return portable_path(path)


def closed_loop_section(evaluation: str | os.PathLike[str], plots: Path) -> str:
    """The report's closed-loop section from an evaluate document: tables, checks and the plot."""

    path = Path(evaluation)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        doc["variants"]  # noqa: B018 - the one key every evaluate document has
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UserInputError(f"--evaluation {path}: expected a `copper-probe evaluate --json` document ({exc})") from None
    closed_loop_plot(doc, plots / "closed_loop.png")
    lines = ["", "## Closed loop: success per condition", "", closed_loop_markdown(doc),
             "![closed-loop success per condition](plots/closed_loop.png)", ""]  # fmt: skip
    checks = closed_loop_checks(doc)
    if checks:
        lines += ["| claim | difference | mean [95% CI] | verdict |", "|---|---|---|---|"]
        for c in checks:
            lines.append(f"| {c['claim']} | {c['difference']} (paper: {c['expect']} 0) | {signed_interval(c['stats'])} "
                         f"| **{verdict(c['stats'], c['expect'])}** |")  # fmt: skip
        lines += ["", CAVEAT, ""]
    return "\n".join(lines)


def build_report(
    inputs: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    cfg: ReportConfig = ReportConfig(),
    patch_masking: Callable[[Sequence[Variant], Sequence[str] | None, str], dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Compute the comparison of ``inputs`` and write the report folder ``out``.

    Writes ``REPORT.md``, ``REPORT.html``, ``temporal_metrics.csv``,
    ``comparison.json``, ``<variant>/<command>.json``, ``plots/*.png`` and, when the
    inputs allow, ``focus.json`` (exports with attention and masks) and ``masking.json``
    (with ``cfg.patch_masking``); see the module docstring.

    Args:
        patch_masking: with ``cfg.patch_masking``, the runner of the patch-masking document
            (``(variants, masks, device) -> document``); it reruns checkpoints, so it comes
            from :mod:`copper_probe.workflows.report`, which calls this with it.

    Returns:
        ``{"out", "report", "html", "csv", "comparison", "documents": {label: {command: path}}, "plots",
        "focus", "masking"}`` (the last two None when not written).

    Raises:
        UserInputError: any bad input or option; nothing is written then.
    """

    if cfg.patch_masking and patch_masking is None:
        raise TypeError("cfg.patch_masking needs a patch_masking runner: call copper_probe.workflows.report.run_report")
    out = Path(out)
    _check_out(out, cfg.overwrite)
    variants = load_variants(inputs, cfg.allow_mixed)
    resolve_baseline([v.label for v in variants], cfg.baseline)
    with _staging(out) as tmp:
        result = compare(variants, cfg)
        documents, comparison = result["documents"], result["comparison"]
        focus = focus_of_inputs(variants, cfg.masks, comparison["notes"])
        masking = patch_masking(variants, cfg.masks, cfg.device) if cfg.patch_masking and patch_masking else None
        extras = {"focus": focus, "masking": masking}
        for name, doc in ((FOCUS_JSON, focus), (MASKING_JSON, masking)):
            if doc is not None:
                write_json(doc, tmp / name)
        paths: dict[str, dict[str, str]] = {}
        for v in variants:
            for command, doc in documents[v.label].items():
                rel = f"{v.slug}/{command}.json"
                write_json(doc, tmp / rel)
                paths.setdefault(v.label, {})[command] = rel
        comparison["documents"] = paths
        temporal_reps = [r for r in (cfg.reps or DEFAULT_REPS["temporal"]) if "+" not in r]
        csv_rep = next((r for r in temporal_reps if any(r in d.get("temporal", {}).get("results", {}) for d in documents.values())), None)
        files: dict[str, str | None] = {"csv": None}
        if csv_rep is not None:
            (tmp / TEMPORAL_CSV).write_text(temporal_metrics_csv(documents, csv_rep), encoding="utf-8")
            files["csv"] = TEMPORAL_CSV
        comparison["files"] = {"temporal_metrics_csv": files["csv"], "csv_rep": csv_rep,
                               "focus": FOCUS_JSON if focus is not None else None,
                               "masking": MASKING_JSON if masking is not None else None}
        plots = write_plots(documents, tmp / "plots")
        comparison["files"]["plots"] = {k: f"plots/{Path(p).name}" for k, p in plots.items()}
        write_json(comparison, tmp / COMPARISON_JSON)
        md = report_markdown(documents, comparison, extras)
        if cfg.evaluation is not None:
            md += closed_loop_section(cfg.evaluation, tmp / "plots")
            plots["closed_loop"] = "plots/closed_loop.png"
        (tmp / REPORT_MD).write_text(md, encoding="utf-8")
        (tmp / REPORT_HTML).write_text(markdown_to_html(md, "copper-probe report", tmp), encoding="utf-8")
    logger.info("wrote report %s", out)
    return {
        "out": str(out),
        "report": str(out / REPORT_MD),
        "html": str(out / REPORT_HTML),
        "csv": None if files["csv"] is None else str(out / files["csv"]),
        "comparison": str(out / COMPARISON_JSON),
        "documents": {lb: {c: str(out / p) for c, p in d.items()} for lb, d in paths.items()},
        "plots": {k: str(out / "plots" / Path(p).name) for k, p in plots.items()},
        "focus": None if focus is None else str(out / FOCUS_JSON),
        "masking": None if masking is None else str(out / MASKING_JSON),
    }
