"""Benchmark: training steps per second with the pooled world tokens recomputed each step or held (--hold-world).

Not part of CI. Simulates a small dataset at the shipped recipe's camera sizes (cam_high 112 x 128, wrists
48 x 64; 4 tasks x --episodes-per-task episodes of 64 frames) into a temporary folder, then trains the recipe's
model (``full``, ``--world-pool 2``, ``--state-dropout 0.5``, one torch thread) for --steps steps, alternating
the two ways (recomputed, held, recomputed, held, ...) in this process, and prints each call's steps/s (from the
run's ``speed.json``: the steps alone, not the loading), the ratio held / recomputed of the medians, and whether
the two ways wrote byte-identical weights (they must).

Usage: python bench/bench_train.py [--steps S] [--episodes-per-task N] [--repeats R] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import finish, fix_threads, machine_line, print_table  # noqa: E402

THREADS = fix_threads(sys.argv)

import torch  # noqa: E402

from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset  # noqa: E402
from copper_probe.data.sim.scene import TASKS  # noqa: E402
from copper_probe.training.trainer import TrainConfig, train  # noqa: E402

SIZES = (("cam_high", 112, 128), ("cam_left_wrist", 48, 64), ("cam_right_wrist", 48, 64))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=60, help="optimizer steps per timed call (default 60)")
    parser.add_argument("--episodes-per-task", type=int, default=6, help="simulated episodes per task (default 6)")
    parser.add_argument("--repeats", type=int, default=2, help="timed calls of each way (default 2)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--json", type=Path, help="also write every number to this JSON file")
    args = parser.parse_args(argv)
    torch.set_num_threads(THREADS)
    results = {"machine_start": machine_line("start"), "steps": args.steps, "threads": THREADS,
               "episodes_per_task": args.episodes_per_task, "calls": []}  # fmt: skip
    failures: list[str] = []
    tcfg = TrainConfig(variant="full", steps=args.steps, checkpoint_every=args.steps, log_every=args.steps,
                       world_pool=2, world_dim=3 * 8 * 8 + 32, state_dropout=0.5, seed=0, holdout_per_task=1)  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="copper_bench_train_") as tmp_name:
        tmp = Path(tmp_name)
        ds = tmp / "ds"
        write_simulated_dataset(ds, SimulateConfig(tuple(TASKS), args.episodes_per_task, seed=7, frames=64,
                                                   image_sizes=SIZES), video=False, progress=False)  # fmt: skip
        first: dict[str, bytes] = {}  # the first call's model.safetensors: every call must write the same
        for i in range(args.repeats):
            for hold in (False, True):
                out = tmp / f"run{i}_{int(hold)}"
                train(ds, out, tcfg, hold_world=hold)
                speed = json.loads((out / "speed.json").read_text())
                way = "held" if hold else "recomputed"
                results["calls"].append({"way": way, **speed})
                blob = (out / "model.safetensors").read_bytes()
                if blob != first.setdefault("weights", blob):
                    failures.append(f"call {i} ({way}): weights differ from the first call's")
                print(f"{way:>10}: {speed['steps_per_second']:.3f} steps/s ({speed['steps']} steps, {speed['frames']} frames)",
                      flush=True)  # fmt: skip
    med = {w: statistics.median(c["steps_per_second"] for c in results["calls"] if c["way"] == w)
           for w in ("recomputed", "held")}  # fmt: skip
    results["median_steps_per_second"] = med
    results["ratio_held_over_recomputed"] = med["held"] / med["recomputed"]
    results["identical_weights"] = not failures
    print_table("training steps/s, full --world-pool 2 --state-dropout 0.5 (median of the calls)",
                ["way", "steps/s", "ratio"],
                [["recomputed", med["recomputed"], 1.0], ["held", med["held"], results["ratio_held_over_recomputed"]]])
    return finish(results, failures, args.json)


if __name__ == "__main__":
    sys.exit(main())
