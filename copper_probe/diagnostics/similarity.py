"""``similarity``: linear CKA (plain, debiased) and Procrustes distance between two exports.

Layout (the single-input documents' keys, with the two inputs side by side)::

    {"command": "similarity", "toolkit", "inputs": {"a": {...}, "b": {...}}, "variant": {"a", "b"},
     "episodes", "frames", "settings", "readings", "results": {<rep>: {...}}}

Each input records ``path``, ``format``, ``sha256``, ``checkpoint``, ``dataset`` and
``variant``; ``results.<rep>`` holds ``cka``, ``cka_debiased``, ``procrustes``,
``frames``, ``samples``, ``tokens``, ``dims``, ``space``, ``route``, ``chunk`` and
``baseline``. No timestamps: equal inputs and settings give byte-identical JSON.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import torch

from copper_probe import __version__
from copper_probe.diagnostics.base import option
from copper_probe.errors import UserInputError
from copper_probe.formatting import markdown_table, num, pm, text_table
from copper_probe.io.table import POOLED_REPS, RepresentationTable
from copper_probe.metrics.similarity import (
    METRICS,
    ROUTES,
    SPACES,
    SimilarityConfig,
    _dataset_names,
    frame_keys,
    table_similarity,
)
from copper_probe.parsing import str_list

NAME = "similarity"
HELP = "linear CKA (plain, debiased) and Procrustes distance between two exports"
DEFAULT_REPS = ("z", "v")
_D = SimilarityConfig()


@dataclasses.dataclass(frozen=True)
class SimilarityOptions:
    """What ``similarity`` measures (the defaults are :class:`SimilarityConfig`'s)."""

    rep: tuple[str, ...] | None = option(None, "--rep", parse=str_list,
                                          help="representations (default: z,v where both hold them)")
    space: str = option(_D.space, "--space", choices=SPACES,
                        help="flat: one vector per frame (default); channel: each token a sample")
    route: str = option(_D.route, "--route", choices=ROUTES,
                        help="features: D×D sums over row chunks; gram: n×n kernels; auto: the smaller (default)")
    chunk_rows: int | None = option(_D.chunk_rows, "--chunk-rows", parse=int,
                                    help="rows per chunk (default: about 256 MiB of float64)")
    permutations: int = option(_D.permutations, "--permutations",
                               help="permutations of EXPORT_B's frames for a baseline (default {default}: none)")
    seed: int = option(_D.seed, "--seed", help="seed of the permutations (default {default})")
    device: str = option(_D.device, "--device", help="torch device for the sums (default {default})")

    def __post_init__(self) -> None:
        self.config()  # the metrics' checks, before any input is read

    def config(self) -> SimilarityConfig:
        """The metrics' settings."""
        return SimilarityConfig(space=self.space, route=self.route, chunk_rows=self.chunk_rows,
                                permutations=self.permutations, seed=self.seed, device=self.device)  # fmt: skip


def run(a: RepresentationTable, b: RepresentationTable, options: SimilarityOptions = SimilarityOptions()) -> dict[str, Any]:
    """The ``similarity`` result of two inputs holding the same frames."""
    return similarity_document(a, b, options.rep, options.config())


def _input_record(table: RepresentationTable) -> dict[str, Any]:
    prov = dict(table.source.get("provenance", {}) or {})
    record = {k: table.source[k] for k in ("path", "format", "sha256") if k in table.source}
    record.update(checkpoint=prov.get("checkpoint"), dataset=prov.get("dataset"), variant=table.variant)
    return record


def resolve_pair_reps(a: RepresentationTable, b: RepresentationTable, requested: Sequence[str] | None) -> list[str]:
    """Explicit representations must be in both inputs; by default z and v where both have them."""
    if requested:
        for rep in requested:
            if "+" in rep:
                raise UserInputError(f"similarity compares single representations, got '{rep}'; pass --rep z,v")
            a.require_rep(rep)
            b.require_rep(rep)
        return list(requested)
    have = [r for r in DEFAULT_REPS if r in a.reps and r in b.reps]
    if not have:
        raise UserInputError(
            f"the inputs share none of {', '.join(DEFAULT_REPS)} ({a.source.get('path', 'the first input')} holds "
            f"{', '.join(sorted(a.reps))}, {b.source.get('path', 'the second input')} {', '.join(sorted(b.reps))}); "
            "pass --rep with a representation both hold"
        )
    return have


def similarity_document(a: RepresentationTable, b: RepresentationTable, reps: Sequence[str] | None = None,
                        cfg: SimilarityConfig = SimilarityConfig()) -> dict[str, Any]:  # fmt: skip
    """The ``similarity`` result: per representation a's against b's on their shared frames."""
    names = resolve_pair_reps(a, b, reps)
    results = {rep: table_similarity(a, b, rep, cfg) for rep in names}
    return {
        "command": "similarity",
        "toolkit": {"name": "copper-probe", "version": __version__},
        "inputs": {"a": _input_record(a), "b": _input_record(b)},
        "variant": {"a": a.variant, "b": b.variant},
        "episodes": a.episodes(),
        "frames": a.num_rows,
        "settings": {**dataclasses.asdict(cfg), "reps": names},
        "readings": {
            "frames": "clean rows matched by (dataset, episode, frame); perturbed views are not compared",
            "space": ("flat: one vector per frame" if cfg.space == "flat"
                      else "channel: each token of each frame is a sample, tokens paired by index"),  # fmt: skip
            "pooling": {r: ("mean over tokens" if r in POOLED_REPS and cfg.space == "flat" else "flattened token-major")
                        for r in names},  # fmt: skip
            "cka": "linear kernel, centred (Kornblith et al. 2019)",
            "cka_debiased": "unbiased HSIC estimator (Song et al. 2012), as in Nguyen et al. 2021",
            "procrustes": ("2 - 2 ||X^T Y||_* for centred X, Y scaled to unit Frobenius norm "
                           "(0 for a rotated copy, at most 2)"),
            "baseline": (f"{cfg.permutations} permutations of b's frames seeded with {cfg.seed}" if cfg.permutations
                         else "none (--permutations 0)"),  # fmt: skip
        },
        "results": results,
    }


def text(doc: Mapping[str, Any]) -> str:
    """The terminal table of a similarity document."""
    a, b = doc["inputs"]["a"], doc["inputs"]["b"]
    va, vb = doc["variant"]["a"] or "unnamed", doc["variant"]["b"] or "unnamed"
    out = [f"Representation similarity — {a.get('path', '')} ({va}) vs {b.get('path', '')} ({vb}), "
           f"{doc['frames']} shared frames, {doc['settings']['space']} space", ""]  # fmt: skip
    headers = ["rep", "D_a", "D_b", "samples", "route", "CKA", "debiased CKA", "Procrustes"]
    with_base = any(res["baseline"] for res in doc["results"].values())
    if with_base:
        headers += ["CKA (permuted)", "debiased (permuted)", "Procrustes (permuted)"]
    rows = []
    for rep, res in doc["results"].items():
        row = [rep, str(res["dims"][0]), str(res["dims"][1]), str(res["samples"]), res["route"],
               *(num(res[m], 4) for m in METRICS)]  # fmt: skip
        if with_base:
            row += [pm(res["baseline"][m], 4) if res["baseline"] else "—" for m in METRICS]
        rows.append(row)
    out.append(text_table(headers, rows))
    out.append("")
    out.append("CKA 1 and Procrustes 0: the same representation up to rotation and scale; "
               "debiased CKA near 0: unrelated.")  # fmt: skip
    return "\n".join(out)


# ---------------------------------------------------------------------- against a report's baseline
def shared_frame_tables(a: RepresentationTable, b: RepresentationTable
                        ) -> tuple[RepresentationTable, RepresentationTable]:  # fmt: skip
    """a and b cut to the clean frames both hold (matched as the similarity command matches them), in a's order."""

    by_name = _dataset_names(a) is not None and _dataset_names(b) is not None
    ka, kb = frame_keys(a, by_name), frame_keys(b, by_name)
    where_b = {k: i for i, k in enumerate(kb)}
    pairs = [(i, where_b[k]) for i, k in enumerate(ka) if k in where_b]
    rows_a = torch.tensor([p[0] for p in pairs], dtype=torch.int64)
    rows_b = torch.tensor([p[1] for p in pairs], dtype=torch.int64)
    return _rows(a, rows_a), _rows(b, rows_b)



def _rows(t: RepresentationTable, rows: torch.Tensor) -> RepresentationTable:
    if rows.numel() == t.num_rows and bool((rows == torch.arange(t.num_rows)).all()):
        return t
    return dataclasses.replace(
        t, reps={k: x[rows] for k, x in t.reps.items()}, episode=t.episode[rows], frame=t.frame[rows],
        task=None if t.task is None else t.task[rows], action=None if t.action is None else t.action[rows],
        perturbed=None,
    )  # fmt: skip



def against_baseline(variants: Sequence[Any], baseline: str, notes: list[str]) -> dict[str, Any] | None:
    """``comparison["similarity"]``: each variant's z and v against the baseline's on their shared frames.

    A representation one side lacks is skipped; one that cannot be compared (too few
    shared frames, a constant representation) is named in ``not_computed`` and the notes.
    """

    by_label = {v.label: v for v in variants}
    others = [v for v in variants if v.label != baseline]
    if not others:
        return None
    cfg = SimilarityConfig()
    base = by_label[baseline].table
    results: dict[str, dict[str, Any]] = {}
    failed: dict[str, dict[str, str]] = {}
    for v in others:
        reps = [r for r in DEFAULT_REPS if r in v.table.reps and r in base.reps]
        if not reps:
            continue
        a, b = shared_frame_tables(v.table, base)
        for rep in reps:
            try:
                results.setdefault(v.label, {})[rep] = table_similarity(a, b, rep, cfg)
            except UserInputError as exc:
                failed.setdefault(v.label, {})[rep] = str(exc)
                notes.append(f"{v.label}: no similarity of {rep} to {baseline} ({exc})")
    return {
        "baseline": baseline,
        "settings": dataclasses.asdict(cfg),
        "readings": {
            "frames": "clean rows both inputs hold, matched by (dataset, episode, frame); perturbed views are not "
            "compared",
            "pooling": "z flattened token-major, v mean-pooled over its tokens (flat space)",
            "cka": "linear kernel, centred; cka_debiased: the unbiased HSIC estimator",
            "procrustes": "2 - 2 ||X^T Y||_* for centred X, Y scaled to unit Frobenius norm (0: a rotated copy)",
        },
        "results": results,
        "not_computed": failed,
    }



def comparison_markdown(section: Mapping[str, Any] | None) -> list[str]:
    """Markdown lines of the similarity section (nothing when there is none)."""
    if not section or not section["results"]:
        return []

    base = section["baseline"]
    out = [f"## Representation similarity to {base} (on the shared frames)", "",
           "Linear CKA and debiased CKA (1: the same representation up to rotation and scale; debiased near 0: "
           "unrelated) and the orthogonal Procrustes distance (0: a rotated copy, at most 2); z flattened, v "
           "mean-pooled.", ""]  # fmt: skip
    rows = [[f"{label} vs {base}", rep, str(res["frames"]), f"{res['dims'][0]} / {res['dims'][1]}", num(res["cka"], 4),
             num(res["cka_debiased"], 4), num(res["procrustes"], 4)]
            for label, reps in section["results"].items() for rep, res in reps.items()]  # fmt: skip
    return out + markdown_table(["comparison", "rep", "frames", "D (variant / baseline)", "CKA", "debiased CKA",
                         "Procrustes"], rows) + [""]  # fmt: skip
