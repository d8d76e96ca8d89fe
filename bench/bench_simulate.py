"""Time ``copper-probe simulate`` for a 40-episode dataset (4 tasks x 10 episodes).

Usage: python bench/bench_simulate.py [--layout robotwin|libero] [--image] [--masks] [--frames T]

Prints the wall time of the whole command (simulation, rendering, encoding, writing)
and the per-episode time. The dataset goes to a temporary folder that is removed.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset
from copper_probe.data.sim.scene import TASKS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layout", default="robotwin", choices=("robotwin", "libero"))
    parser.add_argument("--image", action="store_true", help="PNG images in the parquet instead of mp4")
    parser.add_argument("--masks", action="store_true", help="also render and write segmentation masks")
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--episodes-per-task", type=int, default=10)
    args = parser.parse_args()
    config = SimulateConfig(
        tasks=tuple(TASKS), episodes_per_task=args.episodes_per_task, layout=args.layout, frames=args.frames, masks=args.masks
    )
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ds"
        start = time.perf_counter()
        summary = write_simulated_dataset(out, config, video=not args.image, progress=True)
        seconds = time.perf_counter() - start
        size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    episodes = len(summary["episodes"])
    print(
        json.dumps(
            {
                "episodes": episodes,
                "frames_per_episode": args.frames,
                "layout": args.layout,
                "storage": "image" if args.image else "video (h264)",
                "masks": args.masks,
                "expert_successes": sum(e["expert_success"] for e in summary["episodes"]),
                "seconds": round(seconds, 1),
                "seconds_per_episode": round(seconds / episodes, 2),
                "dataset_bytes": size,
            }
        )
    )


if __name__ == "__main__":
    main()
