"""``copper-probe demo``: the embedded default run (see :mod:`copper_probe.workflows.demo`)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from copper_probe.workflows.demo import DemoConfig, run_demo
from copper_probe.workflows.synthetic_demo import run_synthetic_demo


def register(sub: Any) -> None:
    p = sub.add_parser(
        "demo",
        help="run every diagnostic on the shipped trained variants and write a report",
        description="Simulate fresh episodes, extract z_t, v_t and attention from the five shipped Copper-Policy "
                    "variants, run every diagnostic, write the report, a Rerun recording and FINDINGS.md (whether "
                    "the paper's orderings reproduce). --synthetic runs the known-answer demo on planted geometry.",
    )
    p.add_argument("--out", default="copper-probe-demo", help="output folder (default ./copper-probe-demo)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scenes, splits and baselines (default 0)")
    p.add_argument("--episodes-per-task", type=int, default=None,
                   help="episodes in each of 4 tasks (default 10; synthetic 5)")
    p.add_argument("--frames", type=int, default=None, help="frames per episode (default 64; synthetic 48)")
    p.add_argument("--no-recording", action="store_true", help="skip the Rerun recording")
    p.add_argument("--variants", default=None, help=argparse.SUPPRESS)
    p.add_argument("--synthetic", action="store_true", help="planted-geometry representations instead of the variants")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    progress = sys.stderr.isatty()
    if args.synthetic:
        result = run_synthetic_demo(args.out, seed=args.seed, episodes_per_task=args.episodes_per_task or 5,
                                    frames=args.frames or 48, show_progress=progress)  # fmt: skip
        print(f"report: {result['report']}")
        for variant, docs in result["documents"].items():
            print(f"{variant}: " + ", ".join(docs.values()))
        return 0

    cfg = DemoConfig(seed=args.seed, episodes_per_task=args.episodes_per_task or 10, frames=args.frames or 64,
                     recording=not args.no_recording)  # fmt: skip
    summary = run_demo(args.out, cfg, variants=args.variants, show_progress=progress)
    print(f"findings: {summary['findings']}")
    print(f"report: {summary['report']}")
    print(f"html: {summary['html']}")
    if summary["recording"]:
        print(f"recording: {summary['recording']}")
    print(f"dataset: {summary['dataset']}")
    for check in summary["orderings"]:
        print(f"  {check['claim']}: {check['verdict']}")
    return 0
