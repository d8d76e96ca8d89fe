"""``temporal``, ``geometry``, ``paired`` and ``probe``: the paper's diagnostics on one input.

Each takes a feature file (.npz / .safetensors), an export directory or a checkpoint
(extracted on ``--dataset DS``, or a matching export reused: ``--export-dir`` or the
cache, see ``copper_probe.extractors.resolve``), prints a table, and with
``--json [FILE]`` prints or writes the result document. The commands and their
options come from the diagnostics' registry (:data:`copper_probe.diagnostics.TABLE_DIAGNOSTICS`).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from copper_probe._atomic import atomic_write_text
from copper_probe.cli.extract import add_extraction_args, options_from_args
from copper_probe.cli.output import add_json_flag, emit, json_file
from copper_probe.diagnostics import TABLE_DIAGNOSTICS, Diagnostic
from copper_probe.diagnostics import geometry as geometry_diag
from copper_probe.diagnostics import temporal as temporal_diag
from copper_probe.diagnostics.base import add_flags, from_args
from copper_probe.errors import UserInputError
from copper_probe.extractors.resolve import checkpoint_representations, is_checkpoint
from copper_probe.io import load_representations
from copper_probe.io.table import RepresentationTable
from copper_probe.metrics.geometry import surgery_bases
from copper_probe.metrics.surgery import save_bases


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="feature file (.npz / .safetensors), export directory, or checkpoint")
    p.add_argument("--variant", help="variant name recorded in the results (default: the input's)")
    add_json_flag(p)
    p.add_argument("--export-dir", help="with a checkpoint: the export to reuse or write (default: the cache)")
    add_extraction_args(p, stride_flag="--extract-stride")


def register(sub: Any) -> None:
    for diag in TABLE_DIAGNOSTICS:
        p = sub.add_parser(diag.name, help=diag.help)
        _common(p)
        add_flags(p, diag.options)
        if diag.name == "temporal":
            p.add_argument("--csv", metavar="FILE",
                           help="also write variant,horizon,episodes,cosine_mean,cosine_ci95 for the first --rep")  # fmt: skip
        if diag.name == "geometry":
            p.add_argument("--export-bases", metavar="FILE.npz",
                           help="write surgery bases (mean, nuisance/temporal/random_basis) fitted on every episode")  # fmt: skip
        p.set_defaults(func=_runner(diag))


def load_input(args: argparse.Namespace) -> RepresentationTable:
    """The input as a table: a feature file, an export, or a checkpoint extracted (or its export reused)."""
    if is_checkpoint(args.input):
        return checkpoint_representations(args.input, args.dataset, args.export_dir, options_from_args(args))
    if args.dataset or args.export_dir:
        raise UserInputError(
            f"--dataset and --export-dir apply to a checkpoint input; {args.input} is not a checkpoint "
            "(a policy.pt or a folder with config.json and model.safetensors): drop them or pass a checkpoint"
        )
    return load_representations(args.input)


def _runner(diag: Diagnostic) -> Any:
    def run(args: argparse.Namespace) -> int:
        options = from_args(diag.options, args)
        json_file(args)
        before = _CHECKS.get(diag.name)
        if before is not None:
            before(args, options)
        table = load_input(args)
        doc = diag.run(table, options, args.variant)
        after = _AFTER.get(diag.name)
        if after is not None:
            after(args, options, table, doc)
        return emit(doc, diag.text(doc), args)

    return run


# ---------------------------------------------------------------------- the commands' extra outputs
def _check_geometry(args: argparse.Namespace, options: geometry_diag.GeometryOptions) -> None:
    if args.export_bases and not args.export_bases.endswith(".npz"):
        raise UserInputError(f"--export-bases must name a .npz file, got '{args.export_bases}'")
    if args.export_bases and options.space != "channel":
        raise UserInputError("--export-bases works in the channel space only (the layout surgery applies); drop --space flat")


def _geometry_bases(args: argparse.Namespace, options: geometry_diag.GeometryOptions, table: RepresentationTable,
                    doc: dict[str, Any]) -> None:  # fmt: skip
    if not args.export_bases:
        return

    rep = doc["settings"]["reps"][0]
    doc["bases"] = save_bases(surgery_bases(table, rep, options.config()), args.export_bases, rep=rep)


def _temporal_csv(args: argparse.Namespace, options: temporal_diag.TemporalOptions, table: RepresentationTable,
                  doc: dict[str, Any]) -> None:  # fmt: skip
    if not args.csv:
        return
    variant = doc["variant"] or "unnamed"
    try:
        atomic_write_text(Path(args.csv), temporal_diag.csv(doc, doc["settings"]["reps"][0], variant))
    except OSError as exc:
        raise UserInputError(f"cannot write {args.csv}: {exc.strerror}; choose a writable --csv path") from exc


_CHECKS = {"geometry": _check_geometry}
_AFTER = {"geometry": _geometry_bases, "temporal": _temporal_csv}
