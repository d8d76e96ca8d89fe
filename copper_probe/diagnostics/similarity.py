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

from copper_probe import __version__
from copper_probe.diagnostics.base import option
from copper_probe.errors import UserInputError
from copper_probe.formatting import num, pm, text_table
from copper_probe.io.table import POOLED_REPS, RepresentationTable
from copper_probe.metrics.similarity import METRICS, ROUTES, SPACES, SimilarityConfig, table_similarity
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
