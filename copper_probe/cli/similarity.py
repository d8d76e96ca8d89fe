"""``similarity``: linear CKA (plain, debiased) and Procrustes distance between two inputs.

Both inputs are feature files (.npz / .safetensors) or export directories holding the
same frames (for example the exports of the ``full`` and the ``no_future``
checkpoint on one dataset). Prints a table and with ``--json FILE`` (``-`` for
stdout) writes the result document (``copper_probe.reports.similarity``).
"""

from __future__ import annotations

import argparse
from typing import Any


def _str_list(text: str) -> list[str]:
    values = [x.strip() for x in text.split(",") if x.strip()]
    if not values:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got '{text}'")
    return values


def register(sub: Any) -> None:
    p = sub.add_parser("similarity", help="linear CKA (plain, debiased) and Procrustes distance between two exports")
    p.add_argument("input_a", metavar="EXPORT_A", help="feature file (.npz / .safetensors) or export directory")
    p.add_argument("input_b", metavar="EXPORT_B", help="the same frames from another checkpoint")
    p.add_argument("--rep", type=_str_list, help="representations (default: z,v where both hold them)")
    p.add_argument("--space", choices=("flat", "channel"), default="flat",
                   help="flat: one vector per frame (default); channel: each token a sample")
    p.add_argument("--route", choices=("auto", "features", "gram"), default="auto",
                   help="features: D×D sums over row chunks; gram: n×n kernels; auto: the smaller (default)")
    p.add_argument("--chunk-rows", type=int, help="rows per chunk (default: about 256 MiB of float64)")
    p.add_argument("--permutations", type=int, default=0,
                   help="permutations of EXPORT_B's frames for a baseline (default 0: none)")
    p.add_argument("--seed", type=int, default=0, help="seed of the permutations (default 0)")
    p.add_argument("--device", default="cpu", help="torch device for the sums (default cpu)")
    p.add_argument("--json", metavar="FILE", help="write the result document here ('-' for stdout)")
    p.set_defaults(func=run_similarity)


def run_similarity(args: argparse.Namespace) -> int:
    from copper_probe.io import load_representations
    from copper_probe.metrics.similarity import SimilarityConfig
    from copper_probe.reports.similarity import similarity_document, similarity_table

    cfg = SimilarityConfig(space=args.space, route=args.route, chunk_rows=args.chunk_rows,
                           permutations=args.permutations, seed=args.seed, device=args.device)  # fmt: skip
    a = load_representations(args.input_a)
    b = load_representations(args.input_b)
    doc = similarity_document(a, b, args.rep, cfg)
    table = similarity_table(doc)
    from copper_probe.cli.diagnostics import emit

    return emit(doc, table, args)
