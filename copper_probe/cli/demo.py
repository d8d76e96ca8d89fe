"""``copper-probe demo``: the embedded default run (see :mod:`copper_probe.reports.demo`)."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("demo", help="run every diagnostic on the embedded default and write a report")
    p.add_argument("--out", default="copper-probe-demo", help="output folder (default ./copper-probe-demo)")
    p.add_argument("--seed", type=int, default=0, help="seed of the data and of every split (default 0)")
    p.add_argument("--episodes-per-task", type=int, default=5, help="episodes in each of 4 tasks (default 5)")
    p.add_argument("--frames", type=int, default=48, help="frames per episode (default 48)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from copper_probe.reports.demo import run_demo

    result = run_demo(args.out, seed=args.seed, episodes_per_task=args.episodes_per_task, frames=args.frames,
                      show_progress=sys.stderr.isatty())
    print(f"report: {result['report']}")
    for variant, docs in result["documents"].items():
        print(f"{variant}: " + ", ".join(docs.values()))
    return 0
