"""``similarity``: linear CKA (plain, debiased) and Procrustes distance between two inputs.

Both inputs are feature files (.npz / .safetensors) or export directories holding the
same frames (for example the exports of the ``full`` and the ``no_future``
checkpoint on one dataset). Prints a table and with ``--json [FILE]`` prints or
writes the result document (:mod:`copper_probe.diagnostics.similarity`).
"""

from __future__ import annotations

import argparse
from typing import Any

from copper_probe.cli.output import add_json_flag, emit, json_file
from copper_probe.diagnostics import similarity as similarity_diag
from copper_probe.diagnostics.base import add_flags, from_args
from copper_probe.io import load_representations


def register(sub: Any) -> None:
    p = sub.add_parser(similarity_diag.NAME, help=similarity_diag.HELP)
    p.add_argument("input_a", metavar="EXPORT_A", help="feature file (.npz / .safetensors) or export directory")
    p.add_argument("input_b", metavar="EXPORT_B", help="the same frames from another checkpoint")
    add_flags(p, similarity_diag.SimilarityOptions)
    add_json_flag(p)
    p.set_defaults(func=run_similarity)


def run_similarity(args: argparse.Namespace) -> int:
    options = from_args(similarity_diag.SimilarityOptions, args)
    json_file(args)
    doc = similarity_diag.run(load_representations(args.input_a), load_representations(args.input_b), options)
    return emit(doc, similarity_diag.text(doc), args)
