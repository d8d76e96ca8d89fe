"""Shared helpers of the metric benchmarks: machine state, timing, child-process memory, tables.

Peak memory is measured inside a fresh child process (``VmHWM`` of
``/proc/self/status``), so each number is that step's own and not the maximum of
everything the parent did before. The child reports one JSON object on the last
line of its stdout.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def fix_threads(argv: Sequence[str], default: int = 1) -> int:
    """Set the BLAS/OpenMP thread count from ``--threads N`` in ``argv`` (else ``default``).

    Must run before numpy or torch is imported: their BLAS libraries read the count
    once, at load. Child processes inherit it through the environment. One thread
    is the default because on a shared machine a multi-threaded LAPACK call whose
    threads get descheduled waits at every synchronisation point, which made a
    2-thread eigh of 800 × 800 take 17 s against 0.2 s single-threaded here;
    fixed single-thread timings keep the ratios meaningful under load.
    """
    n = default
    for i, a in enumerate(argv):
        if a == "--threads" and i + 1 < len(argv):
            n = int(argv[i + 1])
        elif a.startswith("--threads="):
            n = int(a.split("=", 1)[1])
    if n < 1:
        raise SystemExit(f"--threads must be >= 1, got {n}")
    for var in THREAD_VARS:
        os.environ[var] = str(n)
    return n


def machine_line(when: str) -> dict[str, Any]:
    """Load average, CPU count and thread settings, printed at the start and end of a run."""
    import torch

    load = os.getloadavg()
    info = {
        "when": when,
        "unix_time": round(time.time()),
        "loadavg_1_5_15": [round(x, 2) for x in load],
        "cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "blas_env": {v: os.environ.get(v) for v in THREAD_VARS},
        "mem_available_gb": round(mem_available_bytes() / 2**30, 1),
    }
    print(f"# machine {when}: loadavg {info['loadavg_1_5_15']}, {info['cpus']} CPUs, "
          f"torch threads {info['torch_threads']}, OPENBLAS_NUM_THREADS {os.environ.get('OPENBLAS_NUM_THREADS')}, MemAvailable {info['mem_available_gb']} GiB", flush=True)
    return info


def mem_available_bytes() -> int:
    """MemAvailable of /proc/meminfo (what can be allocated without swapping)."""
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("/proc/meminfo has no MemAvailable line")


def rss_mb(field: str = "VmHWM") -> float:
    """This process's peak (``VmHWM``) or current (``VmRSS``) resident set in MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0
    # Without /proc, ru_maxrss (KiB on Linux) is the closest peak figure.
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timed(fn: Callable[[], T]) -> tuple[T, float]:
    """(fn(), wall seconds)."""
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def run_child(script: str, args: Sequence[str], timeout_s: float | None = None) -> dict[str, Any] | None:
    """Run ``python script args...`` and parse the JSON of its last stdout line.

    Returns None when the child ran past ``timeout_s`` (it is killed). A child that
    fails raises RuntimeError with its stderr tail, since a benchmark step that
    crashed must not pass as a number.
    """
    try:
        # The parent's thread count (fix_threads put it in the environment), which the child sets again from its argv.
        threads = ["--threads", os.environ.get("OMP_NUM_THREADS", "1")]
        proc = subprocess.run([sys.executable, script, *args, *threads], capture_output=True, text=True, timeout=timeout_s,
                              check=False)  # fmt: skip
    except subprocess.TimeoutExpired:
        return None
    if proc.returncode != 0:
        raise RuntimeError(f"child step {list(args)} exited {proc.returncode}:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def print_table(title: str, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """A fixed-width text table."""
    cells = [[_fmt(c) for c in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) for i, h in enumerate(header)]
    print(f"\n## {title}")
    print("  ".join(h.rjust(w) for h, w in zip(header, widths)))
    for r in cells:
        print("  ".join(c.rjust(w) for c, w in zip(r, widths)))
    sys.stdout.flush()


def _fmt(c: Any) -> str:
    if isinstance(c, float):
        if c == 0 or 1e-3 <= abs(c) < 1e5:
            return f"{c:.3f}" if abs(c) < 100 else f"{c:.1f}"
        return f"{c:.2e}"
    return str(c)


def write_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Write the results atomically (write, then rename)."""
    from copper_probe._atomic import atomic_write_text

    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def finish(results: dict[str, Any], failures: list[str], json_path: str | os.PathLike[str] | None) -> int:
    """Record the failures and the end-of-run machine state, write the JSON, report; the exit status."""
    results["failures"] = failures
    results["machine_end"] = machine_line("end")
    if json_path:
        write_json(json_path, results)
    for f in failures:
        print(f"!!! ACCURACY FAILURE: {f}", file=sys.stderr)
    return 1 if failures else 0
