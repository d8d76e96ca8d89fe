"""Benchmark: subspace fits of the perturbation–temporal geometry against a thin numpy SVD.

Not part of CI. At the paper's scale (PROTOCOL.md section 5: 1,600 clean states ×
5 perturbations × K = 36 tokens of d = 384) it builds a synthetic table with planted
low-rank structure plus isotropic noise (``synthetic_table``: 4 tasks × 25 episodes,
16 sampled frames each, seeded), takes its change vectors with ``change_vectors``
in both spaces (channel: 288,000 vectors of D = 384; flat: 8,000 of D = 13,824)
and, on split 0's training / held-out episodes:

* fits U_T and U_N at rank R = 64 with ``top_singular_subspace`` and with
  ``np.linalg.svd(X, full_matrices=False)`` (leading right singular vectors of
  X [n, D]), in float64 and in float32, in this process;
* computes overlap and energy at every rank 1..R from both (the baseline's with
  plain numpy) and prints the speed ratio (numpy / ours) and max |Δ|, which must
  stay below 1e-4 (exit status 1 otherwise);
* times ``geometry()`` end to end in both spaces (5 splits, per perturbation, 16
  random draws) in a child process that reads the table from a feature file;
* at D = 10^5 (8,000 vectors, float32, 3.2 GB; rank-64 signal with decaying
  singular values plus noise) measures time and peak RSS of a rank-64 fit in a
  child process, and runs the numpy baseline there too when memory and the time
  extrapolated from the flat-space fit allow it (< 10 min).

Usage: python bench/bench_geometry.py [--quick] [--json FILE] [--seed S] [--threads N] [--only compare|e2e|wide ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import statistics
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
    mem_available_bytes,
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
from copper_probe.metrics.geometry import GeometryConfig, change_vectors, geometry
from copper_probe.metrics.splits import episode_splits, episode_tasks
from copper_probe.metrics.subspace import (
    energy_sweep,
    fast_singular_subspace,
    overlap_sweep,
    top_singular_subspace,
)

TOL = 1e-4  # largest accepted |Δ| of overlap or energy between the two fits
RANK = 64  # largest rank fitted and swept
NUMPY_LIMIT_S = 600.0  # the wide numpy baseline runs only when expected to finish within this

PAPER = SyntheticSpec(tasks=4, episodes_per_task=25, frames=49, tokens=36, dim=384, v_tokens=1, v_dim=16,
                      frames_per_episode=16, horizon=32, action_dim=14)  # fmt: skip
QUICK = SyntheticSpec(tasks=4, episodes_per_task=5, frames=24, tokens=8, dim=96, v_tokens=1, v_dim=16,
                      frames_per_episode=8, horizon=4, action_dim=3)  # fmt: skip
WIDE_PAPER = (8000, 100_000)  # (vectors, D) of the wide fit
WIDE_QUICK = (400, 10_000)
PARTS = ("compare", "e2e", "wide")


def numpy_basis(x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Leading k right singular vectors of x [n, D] (= left ones of xᵀ): ([D, k], [k])."""
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    return vt[:k].T, s[:k]


def numpy_sweep(u_t: np.ndarray, u_n: np.ndarray, d_test: np.ndarray, k_max: int) -> dict[str, np.ndarray]:
    """Overlap, energy and pooled energy at ranks 1..k_max, written independently of copper_probe."""
    ranks = np.arange(1, k_max + 1)
    m = u_n.T.astype(np.float64) @ u_t.astype(np.float64)  # (R, R)
    overlap = np.array([(m[:k, :k] ** 2).sum() / k for k in ranks])
    d = d_test.astype(np.float64)
    norms = (d**2).sum(axis=1)  # (m,)
    d, norms = d[norms > 0], norms[norms > 0]
    cum = np.cumsum((d @ u_t.astype(np.float64)) ** 2, axis=1)  # (m', R)
    return {"overlap": overlap, "energy": (cum / norms[:, None]).mean(axis=0), "energy_pooled": cum.sum(axis=0) / norms.sum()}


def ours_sweep(u_t: torch.Tensor, u_n: torch.Tensor, d_test: torch.Tensor, k_max: int) -> dict[str, np.ndarray]:
    """The same three sweeps through copper_probe's overlap_sweep / energy_sweep; each array [k_max]."""
    ranks = list(range(1, k_max + 1))
    ov = overlap_sweep(u_n, u_t, ranks)
    en, pooled, _ = energy_sweep(d_test, u_t, ranks)
    return {"overlap": np.array([ov[k] for k in ranks]), "energy": np.array([en[k] for k in ranks]),
            "energy_pooled": np.array([pooled[k] for k in ranks])}  # fmt: skip


def split_sets(table: Any, space: str, seed: int) -> dict[str, torch.Tensor]:
    """Training temporal / training and held-out perturbation changes of split 0."""
    cv = change_vectors(table, "z", GeometryConfig(space=space, seed=seed))
    s = episode_splits(episode_tasks(table.episode, table.task), 5, 0.2, seed)[0]
    tr_t = torch.isin(cv.temporal_episode, torch.tensor(s.train))
    tr_n = torch.isin(cv.nuisance_episode, torch.tensor(s.train))
    te_n = torch.isin(cv.nuisance_episode, torch.tensor(s.test))
    return {"t_train": cv.temporal[tr_t].contiguous(), "n_train": cv.nuisance[tr_n].contiguous(),
            "n_test": cv.nuisance[te_n].contiguous(), "all_t": cv.temporal.shape[0], "all_n": cv.nuisance.shape[0]}  # fmt: skip


def compare_space(table: Any, space: str, seed: int) -> dict[str, Any]:
    """Fit both ways on one split and compare the sweeps."""
    sets = split_sets(table, space, seed)
    x_t, x_n, x_te = sets["t_train"], sets["n_train"], sets["n_test"]
    k = min(RANK, x_t.shape[0], x_n.shape[0], x_t.shape[1])
    (u_t, s_t), t_ours_t = timed(lambda: top_singular_subspace(x_t, k))
    (u_n, s_n), t_ours_n = timed(lambda: top_singular_subspace(x_n, k))
    ours = ours_sweep(u_t, u_n, x_te, k)
    out: dict[str, Any] = {
        "space": space, "D": int(x_t.shape[1]), "rank": k, "route": "covariance eigh" if x_n.shape[1] <= x_n.shape[0] else "Gram eigh",
        "vectors": {"temporal_all": sets["all_t"], "perturbation_all": sets["all_n"], "temporal_train": int(x_t.shape[0]),
                    "perturbation_train": int(x_n.shape[0]), "perturbation_heldout": int(x_te.shape[0])},
        "ours_s": {"U_T": t_ours_t, "U_N": t_ours_n, "total": t_ours_t + t_ours_n},
        "ours_at_rank8": {"overlap": float(ours["overlap"][7]), "energy": float(ours["energy"][7])} if k >= 8 else None,
        "baselines": {},
    }  # fmt: skip
    for dtype in ("float64", "float32"):
        a_t, a_n = x_t.numpy().astype(dtype), x_n.numpy().astype(dtype)
        (b_t, bs_t), t_np_t = timed(functools.partial(numpy_basis, a_t, k))
        (b_n, bs_n), t_np_n = timed(functools.partial(numpy_basis, a_n, k))
        ref = numpy_sweep(b_t, b_n, x_te.numpy(), k)
        sv = max(float(np.max(np.abs(bs_t - s_t.numpy()) / bs_t[0])), float(np.max(np.abs(bs_n - s_n.numpy()) / bs_n[0])))
        out["baselines"][dtype] = {
            "numpy_s": {"U_T": t_np_t, "U_N": t_np_n, "total": t_np_t + t_np_n},
            "speed_ratio": (t_np_t + t_np_n) / (t_ours_t + t_ours_n),
            "max_abs_delta": {key: float(np.max(np.abs(ours[key] - ref[key]))) for key in ours},
            "max_rel_delta_singular_values": sv,
        }
    return out


def _deltas(a: Any, b: Any, key: str = "") -> dict[str, float]:
    """Largest |Δ| per statistic family (overlap*, energy*) between two geometry results."""
    out: dict[str, float] = {}
    if isinstance(a, dict):
        for k in a:
            if k in ("certificate", "n", "sd"):
                continue
            for fam, v in _deltas(a[k], b[k], k if k in STAT_FAMILIES else key).items():
                out[fam] = max(out.get(fam, 0.0), v)
    elif isinstance(a, list):
        for x, y in zip(a, b):
            for fam, v in _deltas(x, y, key).items():
                out[fam] = max(out.get(fam, 0.0), v)
    elif isinstance(a, float) and isinstance(b, float) and key:
        out[key] = abs(a - b)
    return out


STAT_FAMILIES = ("overlap", "energy", "overlap_heldout", "energy_pooled", "random_overlap", "random_energy")


def e2e_step(features: str, space: str, seed: int, solvers: str, yardstick: bool, repeats: int = 1) -> dict[str, Any]:
    """(child) geometry() end to end on a feature file, per solver, beside the yardstick: one thin SVD. With
    ``repeats`` > 1 every solver and the yardstick run that many times, interleaved (geometry, SVD, geometry, ...),
    and each time reported is the median of its runs (all runs are kept), since timings here vary by a third."""
    table, t_load = timed(lambda: load_feature_file(features))
    rss_before = rss_mb("VmRSS")
    out: dict[str, Any] = {"space": space, "load_s": t_load, "rss_before_mb": rss_before, "solvers": {},
                           "repeats": repeats}  # fmt: skip
    results = {}
    runs: dict[str, list[float]] = {}
    x = None
    for _ in range(repeats):
        for solver in solvers.split(","):  # fast first: the peak RSS after it is its own
            res, t = timed(lambda: geometry(table, "z", GeometryConfig(space=space, seed=seed, solver=solver)))
            runs.setdefault(solver, []).append(t)
            if solver in results:
                continue
            results[solver] = res
            out["solvers"][solver] = {"peak_rss_mb": rss_mb(), "overlap_r8": res["overlap"]["mean"],
                                      "energy_r8": res["energy"]["mean"], "random_overlap_r8": res["random_overlap"]["mean"],
                                      "certificate": res["certificate"]}  # fmt: skip
            out.update({"ranks": [b["rank"] for b in res["sweep"]], "vectors": res["vectors"], "dim": res["dim"]})
        if yardstick:  # its matrix is formed after the first geometry runs, whose peak RSS is then their own
            if x is None:
                x = split_sets(table, space, seed)["n_train"].numpy().astype(np.float64)
            _, t_svd = timed(functools.partial(np.linalg.svd, x, full_matrices=False))
            runs.setdefault("yardstick", []).append(t_svd)
    for solver in results:
        out["solvers"][solver].update({"geometry_s": statistics.median(runs[solver]), "runs_s": runs[solver]})
    if "fast" in results and "exact" in results:
        out["max_abs_delta_fast_vs_exact"] = _deltas(results["exact"], results["fast"])
    if x is not None:
        out["yardstick"] = {"what": f"numpy thin SVD of split 0's training δ_N {list(x.shape)} float64",
                            "seconds": statistics.median(runs["yardstick"]), "runs_s": runs["yardstick"]}  # fmt: skip
    return out


def wide_data(n: int, d: int, seed: int) -> torch.Tensor:
    """x float32 [n, d]: a rank-64 signal, singular values decaying 10× geometrically, plus noise.

    The signal's smallest singular value stays well above the noise edge
    (0.1·(√d + √n)), so the rank-64 subspace is well defined and two exact
    methods must agree on it.
    """
    g = torch.Generator().manual_seed(seed)
    scales = 20.0 * torch.logspace(0, -1, RANK)  # (R,)
    a = torch.randn(n, RANK, generator=g) * scales  # (n, R)
    b = torch.linalg.qr(torch.randn(d, RANK, generator=g))[0].T.contiguous()  # (R, d), orthonormal rows
    x = torch.empty(n, d)
    step = 256
    for i in range(0, n, step):
        rows = min(step, n - i)
        x[i : i + rows] = a[i : i + rows] @ b + 0.1 * torch.randn(rows, d, generator=g)
    return x


def wide_step(n: int, d: int, seed: int, method: str, out_path: str) -> dict[str, Any]:
    """(child) one rank-64 fit of the wide data; the basis goes to ``out_path`` (.npy)."""
    from copper_probe._atomic import atomic_path

    x, t_gen = timed(lambda: wide_data(n, d, seed))
    rss_before = rss_mb("VmRSS")
    extra: dict[str, Any] = {}
    if method == "fast":
        (u, s, fit), t = timed(lambda: fast_singular_subspace(x, RANK, seed=seed))
        u, s = u.numpy(), s.numpy()
        extra = {"route": fit.route, "products": fit.products, "relative_residual": fit.relative_residual(),
                 "gap_at_rank": fit.gap(RANK), "angle_bound": fit.angle_bound(RANK)}  # fmt: skip
    elif method == "ours":
        (u, s), t = timed(lambda: top_singular_subspace(x, RANK))
        u, s = u.numpy(), s.numpy()
    else:
        (u, s), t = timed(lambda: numpy_basis(x.numpy(), RANK))
    peak = rss_mb()
    with atomic_path(out_path) as tmp, open(tmp, "wb") as f:
        np.save(f, np.ascontiguousarray(u, dtype=np.float64))
    return {"method": method, "n": n, "D": d, "fit_s": t, "generate_s": t_gen, "data_mb": x.numel() * 4 / 2**20,
            "rss_before_fit_mb": rss_before, "peak_rss_mb": peak, "singular_values": [float(v) for v in s], **extra}  # fmt: skip


def run_wide(n: int, d: int, seed: int, flat_np32_s: float, flat_shape: tuple[int, int], tmp: Path,
             exact: bool = False) -> dict[str, Any]:
    script = str(Path(__file__).resolve())
    common = ["--n", str(n), "--d", str(d), "--seed", str(seed)]
    ours = run_child(script, ["--step", "wide", "--method", "fast", "--out", str(tmp / "ours.npy"), *common])
    assert ours is not None
    out: dict[str, Any] = {"ours": ours}
    if exact:
        ex = run_child(script, ["--step", "wide", "--method", "ours", "--out", str(tmp / "exact.npy"), *common])
        assert ex is not None
        m = np.load(tmp / "ours.npy").T @ np.load(tmp / "exact.npy")
        out["exact"] = ex
        out["max_abs_delta_fast_vs_exact"] = float(max(abs(1 - (m[:k, :k] ** 2).sum() / k) for k in range(1, RANK + 1)))
    need = 4 * n * d * 4 + 2**30  # data, numpy's Fortran copy, Vt and LAPACK workspace, float32
    # gesdd on a wide matrix costs ~ n² D: scale the measured flat-space float32 fit.
    expect_s = flat_np32_s * (n**2 * d) / (flat_shape[0] ** 2 * flat_shape[1])
    out["numpy_expected_s"] = expect_s
    out["numpy_memory_needed_gb"] = need / 2**30
    avail = mem_available_bytes()
    if need > avail:
        out["numpy_skipped"] = f"needs ~{need / 2**30:.1f} GiB, {avail / 2**30:.1f} GiB available"
    elif expect_s > NUMPY_LIMIT_S:
        out["numpy_skipped"] = (f"extrapolated {expect_s:.0f} s (from a {flat_shape[0]} x {flat_shape[1]} float32 SVD in "
                                f"{flat_np32_s:.1f} s) exceeds {NUMPY_LIMIT_S:.0f} s")
    else:
        res = run_child(script, ["--step", "wide", "--method", "numpy", "--out", str(tmp / "numpy.npy"), *common],
                        timeout_s=NUMPY_LIMIT_S + ours["generate_s"] + 60)  # fmt: skip
        if res is None:
            out["numpy_skipped"] = f"ran past {NUMPY_LIMIT_S:.0f} s (killed)"
        else:
            out["numpy"] = res
            u_o, u_n = np.load(tmp / "ours.npy"), np.load(tmp / "numpy.npy")
            m = u_o.T @ u_n  # (R, R)
            out["max_abs_delta_subspace"] = float(max(abs(1 - (m[:k, :k] ** 2).sum() / k) for k in range(1, RANK + 1)))
            s_o, s_n = np.array(ours["singular_values"]), np.array(res["singular_values"])
            out["max_rel_delta_singular_values"] = float(np.max(np.abs(s_o - s_n)) / s_n[0])
            out["speed_ratio"] = res["fit_s"] / ours["fit_s"]
    return out


def run_compare(table: Any, seed: int, results: dict[str, Any], failures: list[str]) -> None:
    """Split-0 fits in both spaces, against numpy in float64 and float32; prints the table."""
    rows = []
    results["spaces"] = {}
    for space in ("channel", "flat"):
        r = compare_space(table, space, seed)
        results["spaces"][space] = r
        v = r["vectors"]
        for dtype, b in r["baselines"].items():
            worst = max(b["max_abs_delta"].values())
            rows.append([space, r["route"], f"{v['temporal_train']}/{v['perturbation_train']}/{v['perturbation_heldout']}",
                         r["D"], r["rank"], r["ours_s"]["total"], dtype, b["numpy_s"]["total"], b["speed_ratio"],
                         b["max_abs_delta"]["overlap"], b["max_abs_delta"]["energy"], b["max_abs_delta"]["energy_pooled"]])  # fmt: skip
            if not worst < TOL:
                failures.append(f"{space} space vs numpy {dtype}: max |Δ| {worst:.3e} >= {TOL:g}")
    print_table(f"split-0 fits of U_T and U_N, rank 1..{RANK} sweep (ratio = numpy s / ours s)",
                ["space", "ours via", "n_T/n_N/n_heldout", "D", "R", "ours s", "numpy", "numpy s", "ratio",
                 "max|Δ overlap|", "max|Δ energy|", "max|Δ pooled|"], rows)  # fmt: skip


def run_e2e(features: Path, seed: int, results: dict[str, Any], failures: list[str], solvers: Any = "fast,exact",
            label: str = "paper scale", yardstick: bool = True, spaces: tuple[str, ...] = ("channel", "flat"),
            repeats: int = 1) -> None:  # fmt: skip
    """geometry() in both spaces, each in a child process reading ``features``, per solver, with the yardstick."""
    script = str(Path(__file__).resolve())
    e2e = {}
    for space in spaces:
        chosen = solvers if isinstance(solvers, str) else solvers[space]
        e2e[space] = run_child(script, ["--step", "e2e", "--features", str(features), "--space", space, "--seed", str(seed),
                                        "--solvers", chosen, "--repeats", str(repeats),
                                        *([] if yardstick else ["--no-yardstick"])])  # fmt: skip
    results.setdefault("end_to_end", {})[label] = e2e
    rows = []
    base = results["end_to_end"].get("paper scale", {})
    for space, e in e2e.items():
        y = e["yardstick"]["seconds"] if "yardstick" in e else None
        for solver, r in e["solvers"].items():
            c = r["certificate"]
            if y is None:  # growth: against the same space's fast run at the paper scale
                ref = base.get(space, {}).get("solvers", {}).get("fast", {}).get("geometry_s")
                y_cell, ratio = "-", (f"x{r['geometry_s'] / ref:.2f} of paper" if ref else "-")
            else:
                y_cell, ratio = y, r["geometry_s"] / y
            rows.append([space, e["dim"], f"{e['vectors']['temporal']}/{e['vectors']['perturbation']}", solver,
                         c["statistics"], r["geometry_s"], y_cell, ratio, r["peak_rss_mb"],
                         c.get("max_relative_residual"), ",".join(map(str, c["ill_determined_ranks"])) or "-"])  # fmt: skip
    print_table(f"geometry() end to end, {label} (5 splits, per perturbation, 16 random draws, ranks "
                f"{next(iter(e2e.values()))['ranks']}); ratio = geometry s / yardstick s (one numpy thin SVD of split 0's training "
                "δ_N, same process)",
                ["space", "D", "δ_T/δ_N", "solver", "statistics", "geometry s", "yardstick s", "ratio", "peak RSS MiB",
                 "max rel. residual", "ill-determined"], rows)  # fmt: skip
    for space, e in e2e.items():
        d = e.get("max_abs_delta_fast_vs_exact")
        if d is None:
            continue
        print(f"{space}: max |fast − exact| " + ", ".join(f"{k} {v:.1e}" for k, v in sorted(d.items())))
        if max(d.values()) > 1e-6:
            failures.append(f"{space} {label}: fast and exact differ by {max(d.values()):.2e} (> 1e-6)")


def run_wide_part(shape: tuple[int, int], seed: int, results: dict[str, Any], failures: list[str], tmp: Path,
                  exact: bool = False) -> None:
    """The rank-64 fit at large D (ours, and numpy where it fits); prints the table."""
    n, d = shape
    if "spaces" in results:
        flat = results["spaces"]["flat"]
        ref_s, ref_shape = flat["baselines"]["float32"]["numpy_s"]["U_N"], (flat["vectors"]["perturbation_train"], flat["D"])
    else:
        # Without the flat-space fit, time a float32 SVD at a quarter of both sizes (1/64 of the cost).
        ref_shape = (n // 4, d // 4)
        calib = torch.randn(*ref_shape, generator=torch.Generator().manual_seed(seed)).numpy()
        _, ref_s = timed(functools.partial(numpy_basis, calib, RANK))
        del calib
    wide = run_wide(n, d, seed, ref_s, ref_shape, tmp, exact)
    wide["numpy_extrapolated_from"] = {"shape": list(ref_shape), "seconds": ref_s}
    results["wide"] = wide
    o = wide["ours"]
    wrows = [[f"ours fast ({o['route']}, {o['products']} products)", n, d, o["data_mb"], o["fit_s"], o["peak_rss_mb"],
              o["rss_before_fit_mb"], o["peak_rss_mb"] - o["rss_before_fit_mb"]]]  # fmt: skip
    if "exact" in wide:
        p = wide["exact"]
        wrows.append(["ours exact (Gram eigh)", n, d, p["data_mb"], p["fit_s"], p["peak_rss_mb"], p["rss_before_fit_mb"],
                      p["peak_rss_mb"] - p["rss_before_fit_mb"]])  # fmt: skip
    if "numpy" in wide:
        p = wide["numpy"]
        wrows.append(["numpy svd float32", n, d, p["data_mb"], p["fit_s"], p["peak_rss_mb"], p["rss_before_fit_mb"],
                      p["peak_rss_mb"] - p["rss_before_fit_mb"]])  # fmt: skip
    print_table(f"rank-{RANK} fit at D = {d}, child process per method",
                ["method", "n", "D", "data MiB", "fit s", "peak RSS MiB", "RSS before fit MiB", "fit overhead MiB"], wrows)
    print(f"fits in 24 GiB: {o['peak_rss_mb'] < 24 * 1024} (peak {o['peak_rss_mb'] / 1024:.2f} GiB; "
          f"fit overhead / data = {(o['peak_rss_mb'] - o['rss_before_fit_mb']) / o['data_mb']:.2f}); certificate: relative "
          f"residual {o['relative_residual']:.1e}, gap σ_64/σ_65 {o['gap_at_rank']:.3g}, angle bound {o['angle_bound']:.1e}")
    if "exact" in wide:
        print(f"fast vs exact: max |1 − overlap| over ranks 1..{RANK} = {wide['max_abs_delta_fast_vs_exact']:.1e}; "
              f"time exact / fast = {wide['exact']['fit_s'] / o['fit_s']:.1f}")
        if not wide["max_abs_delta_fast_vs_exact"] < 1e-6:
            failures.append(f"D = {d}: fast and exact subspaces differ by {wide['max_abs_delta_fast_vs_exact']:.2e}")
    if "numpy" in wide:
        print(f"speed ratio numpy / ours: {wide['speed_ratio']:.2f}; max |1 - overlap(ours, numpy)| over ranks 1..{RANK}: "
              f"{wide['max_abs_delta_subspace']:.2e}; max relative |Δσ|: {wide['max_rel_delta_singular_values']:.2e}")
        if not wide["max_abs_delta_subspace"] < TOL:
            failures.append(f"D = {d}: subspaces differ by {wide['max_abs_delta_subspace']:.3e}")
    else:
        print(f"numpy baseline skipped: {wide['numpy_skipped']} "
              f"(expected {wide['numpy_expected_s']:.0f} s from {list(ref_shape)} in {ref_s:.1f} s, "
              f"~{wide['numpy_memory_needed_gb']:.1f} GiB)")



def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small smoke run (< 30 s) instead of the paper scale")
    parser.add_argument("--json", type=Path, help="also write every number to this JSON file")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic data and the splits")
    parser.add_argument("--threads", type=int, default=1, help="BLAS/torch threads of every step (children too)")
    parser.add_argument("--only", action="append", choices=PARTS,
                        help="run only this part (repeatable): the split-0 comparison, geometry() end to end, the wide fit")
    parser.add_argument("--channel-solvers", default="fast,exact", help="solvers timed in the channel space (default fast,exact)")
    parser.add_argument("--flat-solvers", default="fast,exact",
                        help="solvers timed in the flat space (default fast,exact; the exact one takes ~8 minutes)")
    parser.add_argument("--wide-exact", action="store_true", help="also run the exact wide fit (about 10 minutes at D = 10^5)")
    parser.add_argument("--spaces", default="channel,flat", help="spaces timed end to end (default channel,flat)")
    parser.add_argument("--growth", action="store_true",
                        help="also time the fast route at 4x the episodes and at 4x the token width (no exact route)")
    parser.add_argument("--growth-rows", default="episodes,width",
                        help="with --growth, which rows: episodes and/or width, comma-separated (default both)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="end to end: run each solver and the yardstick this many times, interleaved, and report "
                             "the medians (default 1)")
    parser.add_argument("--step", choices=("e2e", "wide"), help=argparse.SUPPRESS)
    parser.add_argument("--solvers", default="fast,exact", help=argparse.SUPPRESS)
    parser.add_argument("--no-yardstick", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--features", help=argparse.SUPPRESS)
    parser.add_argument("--space", help=argparse.SUPPRESS)
    parser.add_argument("--method", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("--n", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--d", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    rows = tuple(x for x in args.growth_rows.split(",") if x)
    if not rows or set(rows) - {"episodes", "width"}:
        parser.error(f"--growth-rows takes episodes and/or width, comma-separated; got {args.growth_rows!r}")
    if args.step == "e2e":
        print(json.dumps(e2e_step(args.features, args.space, args.seed, args.solvers, not args.no_yardstick, args.repeats)))
        return 0
    if args.step == "wide":
        print(json.dumps(wide_step(args.n, args.d, args.seed, args.method, args.out)))
        return 0

    results: dict[str, Any] = {"seed": args.seed, "scale": "quick" if args.quick else "paper", "tolerance": TOL, "threads": THREADS}
    results["machine_start"] = machine_line("start")
    spec = dataclasses.replace(QUICK if args.quick else PAPER, seed=args.seed)
    results["synthetic_spec"] = dataclasses.asdict(spec)
    parts = set(args.only or PARTS)
    results["parts"] = sorted(parts)
    if parts & {"compare", "e2e"}:
        table, t_gen = timed(lambda: synthetic_table(spec))
        print(f"# synthetic table ({spec.variant}, seed {spec.seed}): z {list(table.reps['z'].shape)}, "
              f"perturbed z {list(table.perturbed.reps['z'].shape)}, built in {t_gen:.1f} s", flush=True)  # fmt: skip
    warm = torch.randn(200, 50, generator=torch.Generator().manual_seed(0))
    top_singular_subspace(warm, 4), numpy_basis(warm.numpy(), 4)  # first BLAS/LAPACK calls pay one-off setup

    failures: list[str] = []
    if "compare" in parts:
        run_compare(table, args.seed, results, failures)
    with tempfile.TemporaryDirectory(prefix="copper_bench_geometry_") as tmp_name:
        tmp = Path(tmp_name)
        if "e2e" in parts:
            features = tmp / "table.safetensors"
            save_feature_file(table, features)
            del table
            spaces = tuple(x for x in args.spaces.split(",") if x)
            if not spaces or set(spaces) - {"channel", "flat"}:
                parser.error(f"--spaces takes channel and/or flat, comma-separated; got {args.spaces!r}")
            run_e2e(features, args.seed, results, failures, {"channel": args.channel_solvers, "flat": args.flat_solvers},
                    spaces=spaces, repeats=args.repeats)
            if args.growth:
                growth = {"episodes": ("4x episodes", {"episodes_per_task": spec.episodes_per_task * 4}),
                          "width": ("4x token width", {"dim": spec.dim * 4})}  # fmt: skip
                for label, change in (growth[r] for r in ("episodes", "width") if r in rows):
                    big = tmp / "big.safetensors"
                    save_feature_file(synthetic_table(dataclasses.replace(spec, **change)), big)
                    run_e2e(big, args.seed, results, failures, solvers="fast", label=label, yardstick=False, spaces=spaces)
                    big.unlink()
        if "wide" in parts:
            run_wide_part(WIDE_QUICK if args.quick else WIDE_PAPER, args.seed, results, failures, tmp, args.wide_exact)

    return finish(results, failures, args.json)


if __name__ == "__main__":
    sys.exit(main())
