"""``copper-probe report``: compare exports of one dataset as variants (see :mod:`copper_probe.reports.report`)."""

from __future__ import annotations

import argparse
from typing import Any

from copper_probe.metrics.temporal import DEFAULT_HORIZONS
from copper_probe.parsing import int_list, str_list
from copper_probe.reports.report import ReportConfig
from copper_probe.workflows.report import run_report


def register(sub: Any) -> None:
    p = sub.add_parser(
        "report",
        help="tables, plots and paired differences of several exports (variants) of one dataset",
        description="Write REPORT.md, REPORT.html, temporal_metrics.csv, plots and every JSON document into --out. "
                    "Each input is one variant; differences are taken against --baseline over the shared episodes.",
    )
    p.add_argument("inputs", nargs="*", metavar="EXPORT", help="export directories or feature files, one per variant")
    p.add_argument("--out", required=True, metavar="DIR", help="report folder (written atomically)")
    p.add_argument("--horizons", type=int_list, default=DEFAULT_HORIZONS, help="temporal Δ values (default 1,2,4,8,16)")
    p.add_argument("--stride", type=int, default=1, help="temporal: keep every N-th recorded frame first (default 1)")
    p.add_argument("--rank", type=int, default=8, help="geometry's main rank (default 8)")
    p.add_argument("--splits", type=int, default=5, help="episode-level splits of geometry and probes (default 5)")
    p.add_argument("--test-fraction", type=float, default=0.2, help="held-out share of each task's episodes (default 0.2)")
    p.add_argument("--seed", type=int, default=0, help="split j uses seed + j; also the random baseline (default 0)")
    p.add_argument("--random-draws", type=int, default=16, help="Haar-random baseline subspaces (default 16)")
    p.add_argument("--rep", type=str_list,
                   help="representations for every diagnostic, '+' joins for probes (default: z,v,z+v,f,f_k where present)")
    p.add_argument("--baseline", metavar="VARIANT", help="variant the differences are taken against (default: the first input)")
    p.add_argument("--no-probes", action="store_true", help="skip the action and nuisance probes (the slow part)")
    p.add_argument("--allow-mixed", action="store_true", help="accept inputs whose provenance names different datasets")
    p.add_argument("--overwrite", action="store_true", help="replace an existing report folder")
    p.add_argument("--no-similarity", action="store_true",
                   help="skip the CKA / Procrustes similarity of each variant to the baseline")
    p.add_argument("--masks", action="append", default=None, metavar="DIR",
                   help="mask folder per dataset for attention focus and patch masking (default: DS/masks beside "
                        "each dataset the exports record)")
    p.add_argument("--patch-masking", action="store_true",
                   help="rerun each export's recorded checkpoint with mask regions removed (the patch-masking table)")
    p.add_argument("--device", default="cpu", help="torch device of --patch-masking (default cpu)")
    p.add_argument("--evaluation", metavar="FILE",
                   help="a `copper-probe evaluate --json` document: adds the closed-loop section and its plot")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = ReportConfig(
        horizons=tuple(args.horizons),
        stride=args.stride,
        rank=args.rank,
        n_splits=args.splits,
        test_fraction=args.test_fraction,
        seed=args.seed,
        random_draws=args.random_draws,
        reps=tuple(args.rep) if args.rep else None,
        baseline=args.baseline,
        probes=not args.no_probes,
        allow_mixed=args.allow_mixed,
        overwrite=args.overwrite,
        similarity=not args.no_similarity,
        masks=tuple(args.masks) if args.masks else None,
        patch_masking=args.patch_masking,
        device=args.device,
        evaluation=args.evaluation,
    )
    result = run_report(args.inputs, args.out, cfg)
    print(f"report: {result['report']}")
    print(f"html: {result['html']}")
    if result["csv"]:
        print(f"csv: {result['csv']}")
    print(f"comparison: {result['comparison']}")
    for name, path in result["plots"].items():
        print(f"plot {name}: {path}")
    for name in ("focus", "masking"):
        if result[name]:
            print(f"{name}: {result[name]}")
    return 0
