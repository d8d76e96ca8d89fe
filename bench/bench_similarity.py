"""Benchmark: streaming linear CKA (plain, debiased) and Procrustes at 10^5 frames × 13,824 dims.

Not part of CI. Two representations of the same frames are generated chunk by chunk
(float32, seeded per chunk, never held whole): X ~ N(0, 1) and Y = X with its columns
permuted, scaled and mixed with independent noise, so every metric has a non-trivial
value. The benchmark times, in one process:

* ``baseline``: the one-shot reference functions (n×n kernels, one D×D SVD) on a small
  problem, and the streaming accumulator on the same data, with their max |Δ|;
* ``stream``: the streaming accumulator (feature route) at the full size, fed the
  generated chunks.

It prints wall times, the streaming/one-shot ratio at the small size, the full/small
ratio against the n·D² scaling of the work, the accumulator's memory estimate and the
process's peak RSS (VmHWM) after each step. The full size needs about 6.3 GB for the
sums (plus a chunk) and hours of CPU time on a small machine; ``--quick`` runs a
small version in well under 30 s.

Usage: python bench/bench_similarity.py [--quick] [--threads 1] [--seed 0] [--frames N] [--dim D]
       [--chunk-rows C] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path


def _threads(argv: list[str]) -> int:
    """Set BLAS/OpenMP threads from ``--threads`` before torch is imported (default 1)."""
    n = 1
    for i, a in enumerate(argv):
        if a == "--threads" and i + 1 < len(argv):
            n = int(argv[i + 1])
        elif a.startswith("--threads="):
            n = int(a.split("=", 1)[1])
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)
    return n


def _peak_rss_mb() -> float:
    """Peak resident set of this process (VmHWM), MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _chunks(frames: int, dim: int, chunk: int, seed: int):
    """Seeded float32 chunks (x [c, D], y [c, D]); chunk i uses seed + 1 + i, the column map uses seed."""
    import torch

    g = torch.Generator().manual_seed(seed)
    perm = torch.randperm(dim, generator=g)
    scale = 0.5 + torch.rand(dim, generator=g)
    for i, start in enumerate(range(0, frames, chunk)):
        gi = torch.Generator().manual_seed(seed + 1 + i)
        x = torch.randn(min(chunk, frames - start), dim, generator=gi)
        y = x[:, perm] * scale + 0.7 * torch.randn(x.shape, generator=gi)
        yield x, y


def _stream(frames: int, dim: int, chunk: int, seed: int, device: str) -> tuple[dict, float]:
    from copper_probe.metrics.similarity import SimilarityAccumulator

    t0 = time.perf_counter()
    acc = SimilarityAccumulator(dim, dim, device=device)
    for x, y in _chunks(frames, dim, chunk, seed):
        acc.update(x, y)
    out = acc.result()
    return out, time.perf_counter() - t0


def main() -> int:
    threads = _threads(sys.argv[1:])
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small sizes (well under 30 s)")
    p.add_argument("--threads", type=int, default=1, help="BLAS threads (default 1: stable on a shared machine)")
    p.add_argument("--seed", type=int, default=0, help="seed of the generated chunks (default 0)")
    p.add_argument("--frames", type=int, help="frames of the streaming run (default 100000; quick 6000)")
    p.add_argument("--dim", type=int, help="dims of the streaming run (default 13824; quick 768)")
    p.add_argument("--chunk-rows", type=int, help="rows per chunk (default: about 256 MiB of float64; quick 1000)")
    p.add_argument("--device", default="cpu", help="torch device of the sums (default cpu)")
    args = p.parse_args()

    import torch

    from copper_probe.metrics.similarity import (
        METRICS,
        debiased_linear_cka,
        linear_cka,
        procrustes_distance,
        route_bytes,
    )

    frames = args.frames or (6000 if args.quick else 100_000)
    dim = args.dim or (768 if args.quick else 13_824)
    small_n, small_d = (1500, 256) if args.quick else (4000, 1024)
    # Quick: several chunks even at the small size; full: about 256 MiB of float64 per chunk.
    chunk = args.chunk_rows or (1000 if args.quick else max(1, (1 << 28) // (8 * 2 * dim)))
    print(f"threads {threads}, torch {torch.__version__}, device {args.device}, seed {args.seed}")

    # One-shot reference against streaming on the same small data.
    xs, ys = zip(*_chunks(small_n, small_d, 512, args.seed))
    x, y = torch.cat(xs).double(), torch.cat(ys).double()
    t0 = time.perf_counter()
    ref = {"cka": linear_cka(x, y), "cka_debiased": debiased_linear_cka(x, y), "procrustes": procrustes_distance(x, y)}
    t_one = time.perf_counter() - t0
    small, t_small = _stream(small_n, small_d, min(chunk, 512), args.seed, args.device)
    diff = max(abs(small[m] - ref[m]) for m in METRICS)
    rss_base = _peak_rss_mb()
    print(f"baseline n={small_n} D={small_d}: one-shot {t_one:.3f} s, streaming {t_small:.3f} s "
          f"(streaming/one-shot {t_small / t_one:.2f}x), max |Δ| {diff:.2e}, peak RSS {rss_base:.0f} MB")

    est = route_bytes(frames, dim, dim)["features"] + 8 * chunk * 2 * dim
    print(f"stream n={frames} D={dim}: {chunk} rows per chunk, sums + SVD copy + chunk ≈ {est / 1e9:.2f} GB")
    full, t_full = _stream(frames, dim, chunk, args.seed, args.device)
    rss_full = _peak_rss_mb()
    work = (frames * dim * dim) / (small_n * small_d * small_d)
    print(f"stream n={frames} D={dim}: {t_full:.2f} s ({frames / t_full:.0f} frames/s), "
          f"full/small time {t_full / t_small:.1f}x for {work:.1f}x the n·D² work, peak RSS {rss_full:.0f} MB")
    print(json.dumps({
        "threads": threads, "seed": args.seed, "device": args.device,
        "baseline": {"frames": small_n, "dim": small_d, "one_shot_s": round(t_one, 4), "stream_s": round(t_small, 4),
                     "ratio_stream_over_one_shot": round(t_small / t_one, 3), "max_abs_diff": diff,
                     "peak_rss_mb": round(rss_base, 1), **{m: small[m] for m in METRICS}},
        "stream": {"frames": frames, "dim": dim, "chunk_rows": chunk, "seconds": round(t_full, 3),
                   "estimate_gb": round(est / 1e9, 3), "peak_rss_mb": round(rss_full, 1),
                   "ratio_full_over_small": round(t_full / t_small, 2), "work_ratio": round(work, 2),
                   **{m: full[m] for m in METRICS}},
    }))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
