"""Benchmark: the nuisance probe's path solver against the previous full route, and a numpy yardstick.

Not part of CI. On one export (``--export DIR``, e.g. a demo export; default a seeded
synthetic table at the demo's scale: 40 episodes × 16 sampled frames × 6 classes, z of
16 × 64 = 1,024 features), in this process and on one thread by default:

* the yardstick: one numpy thin SVD of split 0's training feature matrix (the probe's
  rows of the training episodes, standardised), the cost of one exact factorization
  of the data the probe fits;
* ``nuisance_probe`` with PROTOCOL.md's grid (19 strengths, 5 grouped folds, 5 splits)
  with ``solver="path"`` and with ``solver="full"``;

and prints each time as a ratio to the yardstick, the ratio full / path, and the
accuracy of the path route against the full one (largest |Δ balanced accuracy| over
splits, whether every split chose the same strength). The full route stops each fit
after 100 L-BFGS iterations, so it is the reference for speed, not for the optimum:
the path route converges to its tolerance.

Usage: python bench/bench_nuisance.py [--export DIR] [--rep z] [--json FILE] [--threads N] [--solvers path[,full]]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import finish, fix_threads, machine_line, print_table, rss_mb, timed

THREADS = fix_threads(sys.argv)

import numpy as np
import torch

from copper_probe.io.export import load_export
from copper_probe.io.synthetic import SyntheticSpec, synthetic_table
from copper_probe.metrics.probes import (
    ProbeConfig,
    nuisance_probe,
    probe_features,
    standardize,
)
from copper_probe.metrics.splits import episode_splits, episode_tasks

ACCURACY_TOL = 0.01  # largest accepted |Δ balanced accuracy| between the routes on a split

DEMO_SCALE = SyntheticSpec(tasks=4, episodes_per_task=10, frames=64, tokens=16, dim=64, v_tokens=8, v_dim=64,
                           frames_per_episode=16, horizon=8, action_dim=5, noise=0.3)  # fmt: skip
# The paper's RoboTwin scale (as bench/bench_geometry.py): 100 episodes × 16 sampled frames × (clean + 5 kinds), z of
# 36 × 384 = 13,824 features: 9,600 rows, D > n, so every fold is fitted in the dual.
PAPER_SCALE = SyntheticSpec(tasks=4, episodes_per_task=25, frames=49, tokens=36, dim=384, v_tokens=1, v_dim=16,
                            frames_per_episode=16, horizon=32, action_dim=14)  # fmt: skip
SCALES = {"demo": DEMO_SCALE, "paper": PAPER_SCALE}


def yardstick(table, rep: str) -> float:
    """Seconds of one numpy thin SVD of split 0's standardised training rows (clean + perturbed)."""
    pert = table.require_perturbed(rep.split("+")[0])
    clean_rows = torch.unique(pert.row)
    x = torch.cat([probe_features(table, rep, False)[clean_rows], probe_features(table, rep, True)])
    episode = torch.cat([table.episode[clean_rows], table.episode[pert.row]])
    task = None if table.task is None else torch.cat([table.task[clean_rows], table.task[pert.row]])
    split = episode_splits(episode_tasks(episode, task), 5, 0.2, 0)[0]
    train = torch.isin(episode, torch.tensor(list(split.train), dtype=torch.int64))
    (xs,) = standardize(x[train])
    a = xs.numpy()
    _, secs = timed(lambda: np.linalg.svd(a, full_matrices=False))
    return secs


def _describe(export: Path | None, scale: str = "demo") -> str:
    """The input as the results may name it: the export's folder name, never a machine's path."""
    return f"export folder {export.resolve().name!r}" if export else f"synthetic {scale} scale"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--export", type=Path, help="an export directory (default: a synthetic table at the demo's scale)")
    p.add_argument("--rep", default="z")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--threads", type=int, default=THREADS)
    p.add_argument("--solvers", default="path,full", help="routes timed (default path,full; full is the accuracy reference)")
    p.add_argument("--scale", choices=sorted(SCALES), default="demo",
                   help="the synthetic table without --export: the demo's scale (default) or the paper's (9,600 x 13,824)")
    p.add_argument("--splits", type=int, default=5,
                   help="splits of the probe (default PROTOCOL.md's 5; fewer times a part of the work, e.g. 1 at the paper's scale)")
    args = p.parse_args()
    if not 1 <= args.splits <= 5:
        p.error(f"--splits takes 1 to 5, got {args.splits}")
    torch.set_num_threads(THREADS)
    results: dict = {"machine_start": machine_line("start"), "input": _describe(args.export, args.scale),
                     "rep": args.rep, "splits": args.splits}  # fmt: skip
    table = load_export(args.export) if args.export else synthetic_table(SCALES[args.scale])
    base = yardstick(table, args.rep)
    runs = {}
    solvers = args.solvers.split(",")
    if not set(solvers) <= {"path", "full"} or "path" not in solvers:
        p.error(f"--solvers takes path or path,full, got {args.solvers!r}")
    for solver in solvers:
        doc, secs = timed(lambda s=solver: nuisance_probe(table, args.rep, ProbeConfig(solver=s, n_splits=args.splits)))
        runs[solver] = {"s": secs, "balanced_accuracy": doc["balanced_accuracy"], "features": doc["features"],
                        "splits": doc["splits"]}  # fmt: skip
    path = runs["path"]
    if "full" not in runs:
        results.update(yardstick_s=base, runs=runs, ratio_path=path["s"] / base, peak_rss_mb=rss_mb())
        print_table(f"nuisance probe, PROTOCOL.md's grid (19 strengths x 5 folds x {args.splits} of 5 splits)",
                    ["route", "seconds", "/ yardstick", "balanced accuracy"],
                    [["numpy thin SVD (yardstick)", base, 1.0, "-"],
                     ["path", path["s"], path["s"] / base, path["balanced_accuracy"]["mean"]]])  # fmt: skip
        return finish(results, [], args.json)
    full = runs["full"]
    d_acc = max(abs(a["balanced_accuracy"] - b["balanced_accuracy"]) for a, b in zip(path["splits"], full["splits"]))
    same_alpha = all(a["alpha"] == b["alpha"] for a, b in zip(path["splits"], full["splits"]))
    results.update(yardstick_s=base, runs=runs, max_abs_delta_balanced_accuracy=d_acc, same_strengths=same_alpha,
                   ratio_path=path["s"] / base, ratio_full=full["s"] / base, speedup_full_over_path=full["s"] / path["s"],
                   peak_rss_mb=rss_mb())  # fmt: skip
    print_table(f"nuisance probe, PROTOCOL.md's grid (19 strengths x 5 folds x {args.splits} of 5 splits)",
                ["route", "seconds", "/ yardstick", "balanced accuracy"],
                [["numpy thin SVD (yardstick)", base, 1.0, "-"],
                 ["path", path["s"], path["s"] / base, path["balanced_accuracy"]["mean"]],
                 ["full", full["s"], full["s"] / base, full["balanced_accuracy"]["mean"]]])  # fmt: skip
    print(f"full / path = {full['s'] / path['s']:.2f}x; max |Δ balanced accuracy| over splits = {d_acc:.2e}; "
          f"same strength on every split: {same_alpha}")
    failures = [] if d_acc <= ACCURACY_TOL else [f"|Δ balanced accuracy| {d_acc:.3g} > {ACCURACY_TOL}"]
    return finish(results, failures, args.json)


if __name__ == "__main__":
    raise SystemExit(main())
