"""Benchmark: the ridge action probe at the paper's scale against a direct primal solve.

Not part of CI. It builds a synthetic table at the paper's scale (4 tasks × 25
episodes, 16 sampled frames each = 1,600 rows; z of K = 36 tokens × d = 384 flattened
to 13,824 features, v of L = 32 tokens × 1,280 pooled to 1,280, action chunks of
H = 32 × 14 = 448 outputs; seeded), keeps the sampled rows and, for z, v and z+v on
split 0's training / held-out episodes:

* times ``ridge_path`` for all 19 strengths at once (eigenbasis of the standardised
  training features; the dual form when D > n) against a direct solve of
  ``(XᵀX + αI) W = Xᵀ(Y − ȳ)`` on the same standardised features in numpy float64
  for ONE strength (the middle of the grid, α = 10^1.5), in this process, and
  prints the speed ratio (direct s / ridge_path s) and max |Δ| of the predictions;
* times the whole ``action_probe()`` (5 splits × 5 grouped folds × 19 strengths)
  and its peak RSS in a child process that reads the rows from a feature file.

Usage: python bench/bench_probe.py [--quick] [--json FILE] [--seed S] [--threads N]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

# Run as a script, the folder of this file is on sys.path; imported from elsewhere
# (a test running it in-process) it may not be, and _common lives beside it.
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (
    finish,
    fix_threads,
    machine_line,
    print_table,
    rss_mb,
    run_child,
    timed,
)

THREADS = fix_threads(sys.argv)

import numpy as np
import torch

from copper_probe.io.features import load_feature_file, save_feature_file
from copper_probe.io.synthetic import SyntheticSpec, synthetic_table
from copper_probe.io.table import RepresentationTable, validate_table
from copper_probe.metrics.probes import (
    DEFAULT_ALPHAS,
    action_probe,
    probe_features,
    r2_scores,
    ridge_path,
)
from copper_probe.metrics.splits import episode_splits, episode_tasks

TOL = 1e-6  # largest accepted |Δ| of a prediction relative to the largest |prediction|
ALPHA_INDEX = len(DEFAULT_ALPHAS) // 2  # the one strength the direct solve is timed at
REPS = ("z", "v", "z+v")

PAPER = SyntheticSpec(tasks=4, episodes_per_task=25, frames=49, tokens=36, dim=384, v_tokens=32, v_dim=1280,
                      frames_per_episode=16, horizon=32, action_dim=14)  # fmt: skip
QUICK = SyntheticSpec(tasks=4, episodes_per_task=5, frames=24, tokens=8, dim=96, v_tokens=4, v_dim=64,
                      frames_per_episode=8, horizon=4, action_dim=3)  # fmt: skip


def sampled_table(spec: SyntheticSpec) -> RepresentationTable:
    """The synthetic table's sampled clean rows (those with perturbed views), without the views.

    ``action_probe`` uses exactly these rows, in this order, on the full table; the
    smaller table keeps the child's peak memory the probe's own.
    """
    full = synthetic_table(spec)
    rows = torch.unique(full.perturbed.row)  # sorted, as action_probe takes them
    assert full.task is not None and full.action is not None
    return validate_table(RepresentationTable(
        reps={name: x[rows].clone() for name, x in full.reps.items()}, episode=full.episode[rows].clone(),
        frame=full.frame[rows].clone(), task=full.task[rows].clone(), action=full.action[rows].clone(),
        variant=full.variant, source={**full.source, "rows": "sampled"},
    ))  # fmt: skip


def direct_ridge(x_tr: np.ndarray, y_tr: np.ndarray, x_te: np.ndarray, alpha: float) -> tuple[np.ndarray, dict[str, float]]:
    """Primal ridge by one dense solve, float64: predictions [m, O] and the time of each stage."""
    times = {}
    (xs_tr, xs_te, yc, ym), times["standardise_s"] = timed(lambda: _standardise(x_tr, y_tr, x_te))
    (gram, rhs), times["gram_s"] = timed(lambda: (xs_tr.T @ xs_tr, xs_tr.T @ yc))  # (D, D), (D, O)
    gram[np.diag_indices_from(gram)] += alpha
    w, times["solve_s"] = timed(lambda: np.linalg.solve(gram, rhs))  # (D, O)
    pred, times["predict_s"] = timed(lambda: xs_te @ w + ym)
    times["total_s"] = sum(times.values())
    return pred, times


def _standardise(x_tr: np.ndarray, y_tr: np.ndarray, x_te: np.ndarray) -> tuple[np.ndarray, ...]:
    x64 = x_tr.astype(np.float64)
    mu = x64.mean(axis=0)
    sd = x64.std(axis=0)
    # Same convention as the probe: a feature constant on the training rows is only centred.
    sd[sd == 0] = 1.0
    y64 = y_tr.astype(np.float64)
    ym = y64.mean(axis=0)
    return (x64 - mu) / sd, (x_te.astype(np.float64) - mu) / sd, y64 - ym, ym


def compare_rep(table: RepresentationTable, rep: str, seed: int) -> dict[str, Any]:
    """ridge_path (19 strengths) against one direct solve on split 0."""
    x = probe_features(table, rep, perturbed=False)  # (N, D)
    assert table.action is not None
    y = table.action.reshape(table.num_rows, -1)  # (N, H·A)
    s = episode_splits(episode_tasks(table.episode, table.task), 5, 0.2, seed)[0]
    tr = torch.isin(table.episode, torch.tensor(s.train))
    te = torch.isin(table.episode, torch.tensor(s.test))
    x_tr, y_tr, x_te = x[tr].contiguous(), y[tr].contiguous(), x[te].contiguous()
    path, t_ours = timed(lambda: ridge_path(x_tr, y_tr, x_te, DEFAULT_ALPHAS))  # (A, m, O)
    alpha = DEFAULT_ALPHAS[ALPHA_INDEX]
    pred, t_direct = direct_ridge(x_tr.numpy(), y_tr.numpy(), x_te.numpy(), alpha)
    ours = path[ALPHA_INDEX].numpy()
    delta = float(np.max(np.abs(ours - pred)))
    scale = float(np.max(np.abs(pred)))
    r2_ours = r2_scores(y[te], path[ALPHA_INDEX])[0]
    r2_direct = r2_scores(y[te], torch.from_numpy(pred))[0]
    n_tr, d = int(x_tr.shape[0]), int(x_tr.shape[1])
    return {
        "rep": rep, "features": d, "outputs": int(y.shape[1]), "train_rows": n_tr, "test_rows": int(x_te.shape[0]),
        "form": "dual" if d > n_tr else "primal", "alpha": alpha, "ridge_path_s": t_ours, "direct": t_direct,
        "speed_ratio_one_strength": t_direct["total_s"] / t_ours,
        # The direct route refactors XᵀX + αI for every strength; its XᵀX is shared.
        "speed_ratio_19_extrapolated": (t_direct["standardise_s"] + t_direct["gram_s"]
                                        + len(DEFAULT_ALPHAS) * (t_direct["solve_s"] + t_direct["predict_s"])) / t_ours,
        "max_abs_delta_pred": delta, "max_abs_pred": scale, "rel_delta_pred": delta / scale,
        "r2_ours": r2_ours, "r2_direct": r2_direct,
    }  # fmt: skip


def probe_step(features: str, rep: str, seed: int) -> dict[str, Any]:
    """(child) the whole action_probe() on a feature file."""
    from copper_probe.metrics.probes import ProbeConfig

    table, t_load = timed(lambda: load_feature_file(features))
    rss_before = rss_mb("VmRSS")
    res, t = timed(lambda: action_probe(table, rep, ProbeConfig(seed=seed)))
    return {"rep": rep, "action_probe_s": t, "load_s": t_load, "rss_before_mb": rss_before, "peak_rss_mb": rss_mb(),
            "r2": res["r2"]["mean"], "r2_sd": res["r2"]["sd"], "r2_variance_weighted": res["r2_variance_weighted"]["mean"],
            "alphas": [d["alpha"] for d in res["splits"]], "features": res["features"], "outputs": res["outputs"],
            "form": res["form"]}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small smoke run (< 30 s) instead of the paper scale")
    parser.add_argument("--json", type=Path, help="also write every number to this JSON file")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic data and the splits")
    parser.add_argument("--threads", type=int, default=1, help="BLAS/torch threads of every step (children too)")
    parser.add_argument("--step", choices=("probe",), help=argparse.SUPPRESS)
    parser.add_argument("--features", help=argparse.SUPPRESS)
    parser.add_argument("--rep", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.step == "probe":
        print(json.dumps(probe_step(args.features, args.rep, args.seed)))
        return 0

    results: dict[str, Any] = {"seed": args.seed, "scale": "quick" if args.quick else "paper", "tolerance_rel": TOL, "threads": THREADS}
    results["machine_start"] = machine_line("start")
    spec = dataclasses.replace(QUICK if args.quick else PAPER, seed=args.seed)
    results["synthetic_spec"] = dataclasses.asdict(spec)
    table, t_gen = timed(lambda: sampled_table(spec))
    print(f"# synthetic table ({spec.variant}, seed {spec.seed}), sampled rows: z {list(table.reps['z'].shape)}, "
          f"v {list(table.reps['v'].shape)}, action {list(table.action.shape)}, built in {t_gen:.1f} s", flush=True)  # fmt: skip
    warm = torch.randn(60, 40, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    ridge_path(warm[:40], warm[:40, :3], warm[40:], [1.0]), np.linalg.solve(warm[:40, :40].numpy() + np.eye(40), warm[:40, :3].numpy())

    failures = []
    results["compare"] = {}
    rows = []
    for rep in REPS:
        r = compare_rep(table, rep, args.seed)
        results["compare"][rep] = r
        d = r["direct"]
        rows.append([rep, r["features"], r["outputs"], f"{r['train_rows']}/{r['test_rows']}", r["form"], r["ridge_path_s"],
                     d["total_s"], d["gram_s"], d["solve_s"], r["speed_ratio_one_strength"], r["speed_ratio_19_extrapolated"],
                     r["max_abs_delta_pred"], r["rel_delta_pred"], r["r2_ours"] - r["r2_direct"]])  # fmt: skip
        if not r["rel_delta_pred"] < TOL:
            failures.append(f"{rep}: predictions differ by {r['max_abs_delta_pred']:.3e} ({r['rel_delta_pred']:.3e} relative)")
    print_table(f"split 0: ridge_path (19 strengths) vs direct numpy solve at α = {DEFAULT_ALPHAS[ALPHA_INDEX]:.4g} (one strength); "
                "ratio = direct s / ridge_path s",
                ["rep", "D", "O", "train/test", "form", "ridge_path s", "direct s", "(XᵀX s)", "(solve s)", "ratio 1 vs 19",
                 "ratio 19 vs 19 (extrap.)", "max|Δ pred|", "rel |Δ|", "Δ R²"], rows)  # fmt: skip

    with tempfile.TemporaryDirectory(prefix="copper_bench_probe_") as tmp_name:
        features = Path(tmp_name) / "rows.safetensors"
        save_feature_file(table, features)
        del table
        script = str(Path(__file__).resolve())
        full = {rep: run_child(script, ["--step", "probe", "--features", str(features), "--rep", rep, "--seed", str(args.seed)])
                for rep in REPS}  # fmt: skip
    results["action_probe"] = full
    print_table("action_probe() end to end (5 splits × 5 grouped folds × 19 strengths), child process per rep",
                ["rep", "D", "O", "form", "action_probe s", "peak RSS MiB", "RSS before MiB", "R² mean", "R² sd", "R² var-w",
                 "chosen α per split"],
                [[rep, f["features"], f["outputs"], f["form"], f["action_probe_s"], f["peak_rss_mb"], f["rss_before_mb"],
                  f["r2"], f["r2_sd"], f["r2_variance_weighted"], ",".join(f"{a:.3g}" for a in f["alphas"])]
                 for rep, f in full.items()])  # fmt: skip
    for rep in REPS:
        per_fit = full[rep]["action_probe_s"] / (5 * 6)
        print(f"{rep}: action_probe / one ridge_path on split 0 = {full[rep]['action_probe_s'] / results['compare'][rep]['ridge_path_s']:.1f} "
              f"(30 ridge_path calls: 25 CV folds + 5 final fits; {per_fit:.3g} s each on average)")

    return finish(results, failures, args.json)


if __name__ == "__main__":
    sys.exit(main())
