#!/usr/bin/env python
"""Does a trained policy find the objects? Its first action chunk against the scene, on training and new scenes.

For each task and scene, the policy sees the first frame and decodes one chunk; the
chunk's last commanded (x, y) is compared with the task's first object and with the
scripted expert's command at the same step (the expert's commands depend on the
scene only, so they are computed without stepping the world). Per task and scene set
it prints:

* R² of the chunk-end x and y on the object's (x, y) (a least-squares affine fit over
  the scenes; the expert gets about 1: where it goes is a function of where the object is);
* the median distance between the policy's and the expert's chunk-end (x, y), in cm.

A policy that localises from its images has R² near 1 on both scene sets; one that
memorised its training scenes has R² near 1 on them and well below on new ones.

    python tools/localisation_check.py CKPT [CKPT ...] [--scenes 24] [--train-seed 7] [--new-seed 1000]

``CKPT`` is a checkpoint folder written by ``copper-probe train`` or a shipped variant's
name (``full``, ``no_world``, ...). Training scenes are the dataset recipe's scene
seeds (``--train-seed``, episodes 0..N-1 of each task); new scenes those of the
closed-loop evaluation (``--new-seed``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from importlib.resources import files
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

from copper_probe.data.sim.env import make_env
from copper_probe.data.sim.expert import ScriptedExpert
from copper_probe.data.sim.generate import episode_seed
from copper_probe.training.evaluate import PolicyRunner

TARGET = {"touch_green": "target_pad", "lift_cube": "cube", "push_red_left": "red_block",
          "stack_red_on_blue": "red_block"}  # fmt: skip


def r2_affine(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """R² per column of y [n, k] under a least-squares affine fit on x [n, m]."""
    design = np.c_[x, np.ones(len(x))]
    coef = np.linalg.lstsq(design, y, rcond=None)[0]
    res = y - design @ coef
    return 1.0 - (res**2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)


def check(runner: PolicyRunner, task: str, base_seed: int, scenes: int) -> dict:
    sizes = {v.key.removeprefix("observation.images."): (v.height, v.width) for v in runner.cfg.views}
    pred, obj, expert = [], [], []
    for i in range(scenes):
        env = make_env(task, "robotwin", episode_seed(base_seed, task, i), image_sizes=sizes)
        try:
            obs = env.render()
            acts, _ = runner.act({f"observation.images.{c}": obs[c][None] for c in obs}, env.state()[None],
                                 env.instruction, seed=i)  # fmt: skip
            ex = ScriptedExpert(env)
            cmds = np.stack([ex.act() for _ in range(acts.shape[1])])
            pred.append(acts[0, -1, :2])
            expert.append(cmds[-1, :2])
            obj.append(env.body_position(TARGET[task])[:2].copy())
        finally:
            env.close()
    pred, obj, expert = (np.asarray(a, dtype=np.float64) for a in (pred, obj, expert))
    return {"r2_policy_xy": r2_affine(pred, obj).round(3).tolist(), "r2_expert_xy": r2_affine(expert, obj).round(3).tolist(),
            "median_cm_to_expert": round(float(np.median(np.linalg.norm(pred - expert, axis=1)) * 100), 2)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--scenes", type=int, default=24, help="scenes per task and scene set (default 24)")
    p.add_argument("--train-seed", type=int, default=7, help="scene base seed of the training data (default 7)")
    p.add_argument("--new-seed", type=int, default=1000, help="scene base seed of new scenes (default 1000)")
    p.add_argument("--tasks", nargs="*", default=list(TARGET))
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args()
    torch.set_num_threads(1)
    out = {}
    for ck in a.checkpoints:
        path = Path(ck) if Path(ck).is_dir() else Path(str(files("copper_probe") / "assets" / "variants" / ck))
        runner = PolicyRunner(path)
        out[ck] = {}
        for task in a.tasks:
            row = {"training scenes": check(runner, task, a.train_seed, a.scenes),
                   "new scenes": check(runner, task, a.new_seed, a.scenes)}  # fmt: skip
            out[ck][task] = row
            for which, r in row.items():
                print(f"{ck:>24} {task:>18} {which:>15}: R² x, y {r['r2_policy_xy']} (expert {r['r2_expert_xy']}), "
                      f"median {r['median_cm_to_expert']} cm from the expert", flush=True)
    if a.json:
        a.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
