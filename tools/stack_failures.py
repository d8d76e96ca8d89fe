#!/usr/bin/env python
"""Where a policy's stack_red_on_blue rollouts fail: the phase each rollout reached.

Runs the closed loop of ``copper-probe evaluate`` (same scenes, seeds and decoder) on the stacking task and
follows the red block at every frame. Each rollout gets one outcome:

* ``stacked``: the task's goal held;
* ``no grasp``: the fingers never closed on the red block (two finger contacts);
* ``not lifted``: grasped, but never raised 1 cm above the table;
* ``not brought over``: lifted, but never carried within the blue block's half-width of its centre;
* ``set down off the block``: carried over the blue block, released, and on the table at the end;
* ``other``: anything else (e.g. set on the block but still held when the frames ran out).

Usage: python tools/stack_failures.py CKPT [--rollouts 10] [--json FILE]
(CKPT: a checkpoint written by ``copper-probe train``, or a shipped variant's name.)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

TASK = "stack_red_on_blue"
OUTCOMES = ("stacked", "no grasp", "not lifted", "not brought over", "set down off the block", "other")


def follow(env: Any) -> dict[str, Any]:
    """Wrap ``env.step`` so that each step updates the returned record of what the red block went through."""
    from copper_probe.data.sim.scene import BLOCK_HALF

    log: dict[str, Any] = {"grasped": False, "max_red_z": 0.0, "min_xy_lifted": None}
    step = env.step

    def stepped(action: np.ndarray) -> Any:
        out = step(action)
        red, blue = env.body_position("red_block"), env.body_position("blue_block")
        log["max_red_z"] = max(log["max_red_z"], float(red[2]))
        if env.gripper_contacts("red_block") >= 2:
            log["grasped"] = True
        if red[2] > 2 * BLOCK_HALF + 0.01:
            d = float(np.linalg.norm(red[:2] - blue[:2]))
            log["min_xy_lifted"] = d if log["min_xy_lifted"] is None else min(log["min_xy_lifted"], d)
        return out

    env.step = stepped
    return log


def outcome(log: dict[str, Any], success: bool, red_z_end: float, blue_half: float) -> str:
    """The rollout's outcome (one of OUTCOMES) from :func:`follow`'s record and the end state."""
    from copper_probe.data.sim.scene import BLOCK_HALF

    if success:
        return "stacked"
    if not log["grasped"]:
        return "no grasp"
    if log["max_red_z"] < BLOCK_HALF + 0.01:
        return "not lifted"
    if log["min_xy_lifted"] is None or log["min_xy_lifted"] >= blue_half:
        return "not brought over"
    if abs(red_z_end - BLOCK_HALF) < 0.005:
        return "set down off the block"
    return "other"


def stack_failures(ckpt: str, rollouts: int) -> dict[str, Any]:
    from copper_probe.data.sim.env import make_env
    from copper_probe.data.sim.generate import episode_seed
    from copper_probe.models.shipped import resolve_checkpoint
    from copper_probe.training.evaluate import (
        EvalConfig,
        PolicyRunner,
        noise_seeds,
        rollout_batch,
        scene_layout,
    )

    runner = PolicyRunner(resolve_checkpoint(ckpt))
    ecfg = EvalConfig(rollouts=rollouts)
    layout, sizes = scene_layout(runner)
    seeds = [episode_seed(ecfg.scene_seed, TASK, i) for i in range(rollouts)]
    envs = [make_env(TASK, layout, s, image_sizes=sizes, **runner.sim_world) for s in seeds]
    try:
        logs = [follow(e) for e in envs]
        # closed_loop's scenes and noise seeds, so each rollout is the one `evaluate` scores.
        runs = rollout_batch(envs, runner.act, ecfg, noise_seeds(ecfg), episodes=list(range(rollouts)))
        rows = []
        for env, log, run, seed in zip(envs, logs, runs, seeds, strict=True):
            red, blue = env.body_position("red_block"), env.body_position("blue_block")
            rows.append({"seed": seed, "outcome": outcome(log, run["success"], float(red[2]), env.blue_half),
                         "frames": run["frames"], "max_red_z_cm": round(100 * log["max_red_z"], 2),
                         "closest_over_blue_cm": None if log["min_xy_lifted"] is None else round(100 * log["min_xy_lifted"], 2),
                         "end_xy_to_blue_cm": round(100 * float(np.linalg.norm(red[:2] - blue[:2])), 2)})  # fmt: skip
    finally:
        for e in envs:
            e.close()
    counts = Counter(r["outcome"] for r in rows)
    return {"checkpoint": ckpt, "task": TASK, "scene_seed": ecfg.scene_seed, "blue_size": runner.blue_size,
            "outcomes": {o: counts.get(o, 0) for o in OUTCOMES}, "rollouts": rows}  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("ckpt")
    p.add_argument("--rollouts", type=int, default=10)
    p.add_argument("--json", default=None, metavar="FILE")
    a = p.parse_args()
    result = stack_failures(a.ckpt, a.rollouts)
    for o, n in result["outcomes"].items():
        print(f"{o:24s} {n}/{a.rollouts}")
    if a.json:
        from copper_probe._atomic import atomic_write_text

        atomic_write_text(a.json, json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
