"""``temporal``, ``geometry``, ``paired`` and ``probe``: the paper's diagnostics.

Each takes a feature file (.npz / .safetensors), an export directory or a checkpoint
(extracted on ``--dataset DS``, or a matching export reused: ``--export-dir`` or the
cache, see ``copper_probe.extractors.resolve``), prints a table, and with
``--json FILE`` (``-`` for stdout) writes the result document.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from copper_probe.cli.extract import add_extraction_args
from copper_probe.errors import UserInputError


def _int_list(text: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got '{text}'") from None
    if not values:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got '{text}'")
    return values


def _str_list(text: str) -> list[str]:
    values = [x.strip() for x in text.split(",") if x.strip()]
    if not values:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got '{text}'")
    return values


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="feature file (.npz / .safetensors), export directory, or checkpoint")
    p.add_argument("--variant", help="variant name recorded in the results (default: the input's)")
    p.add_argument("--json", metavar="FILE", help="write the result document here ('-' for stdout)")
    p.add_argument("--export-dir", help="with a checkpoint: the export to reuse or write (default: the cache)")
    add_extraction_args(p, stride_flag="--extract-stride")


def _split_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--splits", type=int, default=5, help="episode-level splits (default 5)")
    p.add_argument("--test-fraction", type=float, default=0.2, help="held-out share of each task's episodes (default 0.2)")
    p.add_argument("--seed", type=int, default=0, help="split j uses seed + j (default 0)")


def register(sub: Any) -> None:
    p = sub.add_parser("temporal", help="temporal cosine and displacement across horizons")
    _common(p)
    p.add_argument("--horizons", type=_int_list, default=[1, 2, 4, 8, 16], help="Δ values (default 1,2,4,8,16)")
    p.add_argument("--stride", type=int, default=1, help="keep every N-th recorded frame first (default 1)")
    p.add_argument("--rep", type=_str_list, help="representations (default: z,v where present)")
    p.add_argument("--csv", metavar="FILE",
                   help="also write variant,horizon,episodes,cosine_mean,cosine_ci95 for the first --rep")
    p.set_defaults(func=run_temporal)

    p = sub.add_parser("geometry", help="perturbation–temporal subspace overlap and energy")
    _common(p)
    _split_args(p)
    p.add_argument("--rank", type=int, default=8, help="main rank (default 8)")
    p.add_argument("--ranks", type=_int_list, help="rank sweep (default 1,2,4,8,16,32,64, infeasible ones dropped)")
    p.add_argument("--space", choices=("channel", "flat"), default="channel",
                   help="channel: each token's d-vector (default); flat: one K·d vector per state")
    p.add_argument("--unit", action="store_true", help="normalise each vector before differencing")
    p.add_argument("--temporal-pairs", choices=("sampled", "all"), default="sampled",
                   help="δ_T at the sampled frames (default) or at every adjacent recorded pair")
    p.add_argument("--random-draws", type=int, default=16, help="Haar-random baseline subspaces (default 16)")
    p.add_argument("--rep", type=_str_list, help="representations (default z)")
    p.add_argument("--export-bases", metavar="FILE.npz",
                   help="write surgery bases (mean, nuisance/temporal/random_basis) fitted on every episode")
    p.set_defaults(func=run_geometry)

    p = sub.add_parser("paired", help="normalised L2 and cosine between clean and perturbed views")
    _common(p)
    p.add_argument("--rep", type=_str_list, help="representations (default: those with perturbed views)")
    p.set_defaults(func=run_paired)

    p = sub.add_parser("probe", help="linear action (ridge) or perturbation (logistic) probes")
    _common(p)
    _split_args(p)
    p.add_argument("--target", choices=("action", "perturbation"), default="action", help="what to predict (default action)")
    p.add_argument("--rep", type=_str_list, help="representations, '+' joins (default: z,v,z+v where present)")
    p.add_argument("--cv-folds", type=int, default=5, help="grouped folds for the strength (default 5)")
    p.set_defaults(func=run_probe)


def _load(args: argparse.Namespace):
    from copper_probe.extractors.resolve import checkpoint_representations, is_checkpoint
    from copper_probe.io import load_representations

    if is_checkpoint(args.input):
        from copper_probe.cli.extract import options_from_args

        return checkpoint_representations(args.input, args.dataset, args.export_dir, options_from_args(args))
    if args.dataset or args.export_dir:
        raise UserInputError(
            f"--dataset and --export-dir apply to a checkpoint input; {args.input} is not a checkpoint "
            "(a policy.pt or a folder with config.json and model.safetensors): drop them or pass a checkpoint"
        )
    return load_representations(args.input)


def emit(doc: dict, table_text: str, args: argparse.Namespace) -> int:
    """Print the table; with ``--json`` also write the document (``-``: JSON on stdout, the table on stderr)."""
    from copper_probe.reports.documents import write_json

    if args.json:
        text = write_json(doc, args.json)
        if args.json == "-":
            sys.stdout.write(text)
            print(table_text, file=sys.stderr)
            return 0
    print(table_text)
    return 0


def run_temporal(args: argparse.Namespace) -> int:
    from copper_probe.reports.documents import temporal_csv, temporal_document
    from copper_probe.reports.tables import temporal_table
    from copper_probe._atomic import atomic_write_text

    table = _load(args)
    doc = temporal_document(table, args.horizons, args.stride, args.rep, args.variant)
    if args.csv:
        variant = doc["variant"] or "unnamed"
        try:
            atomic_write_text(Path(args.csv), temporal_csv(doc, doc["settings"]["reps"][0], variant))
        except OSError as exc:
            raise UserInputError(f"cannot write {args.csv}: {exc.strerror}; choose a writable --csv path") from exc
    return emit(doc, temporal_table(doc), args)


def run_geometry(args: argparse.Namespace) -> int:
    from copper_probe.metrics.geometry import GeometryConfig, surgery_bases
    from copper_probe.reports.documents import geometry_document
    from copper_probe.reports.tables import geometry_table

    cfg = GeometryConfig(
        rank=args.rank,
        ranks=tuple(args.ranks) if args.ranks else None,
        space=args.space,
        unit=args.unit,
        n_splits=args.splits,
        test_fraction=args.test_fraction,
        seed=args.seed,
        random_draws=args.random_draws,
        temporal_pairs=args.temporal_pairs,
    )
    if args.export_bases and not args.export_bases.endswith(".npz"):
        raise UserInputError(f"--export-bases must name a .npz file, got '{args.export_bases}'")
    if args.export_bases and cfg.space != "channel":
        raise UserInputError("--export-bases works in the channel space only (the layout surgery applies); drop --space flat")
    table = _load(args)
    doc = geometry_document(table, cfg, args.rep, args.variant)
    if args.export_bases:
        from copper_probe.metrics.surgery import save_bases

        rep = doc["settings"]["reps"][0]
        bases = surgery_bases(table, rep, cfg)
        doc["bases"] = save_bases(bases, args.export_bases, rep=rep)
    return emit(doc, geometry_table(doc), args)


def run_paired(args: argparse.Namespace) -> int:
    from copper_probe.reports.documents import paired_document
    from copper_probe.reports.tables import paired_table

    table = _load(args)
    doc = paired_document(table, args.rep, args.variant)
    return emit(doc, paired_table(doc), args)


def run_probe(args: argparse.Namespace) -> int:
    from copper_probe.metrics.probes import ProbeConfig
    from copper_probe.reports.documents import probe_document
    from copper_probe.reports.tables import probe_table

    cfg = ProbeConfig(n_splits=args.splits, test_fraction=args.test_fraction, seed=args.seed, cv_folds=args.cv_folds)
    table = _load(args)
    doc = probe_document(table, args.target, cfg, args.rep, args.variant)
    return emit(doc, probe_table(doc), args)
