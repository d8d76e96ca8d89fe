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

``--probe-scenes N`` also asks where a failure lies: whether the representation holds
the object's place even when the chunk does not follow it. A ridge probe (strength by
5-fold cross-validation on the training scenes) from the first frame's z_t (flattened,
K·d) and, where the variant has them, its v_t tokens to the object's (x, y) is fitted on
N training scenes per task and scored (R²) on the new ones. A high probe R² with a low
chunk R² puts the loss of the place in the decoder; a low one, in the encoder.

    python tools/localisation_check.py CKPT [CKPT ...] [--scenes 24] [--train-seed 7] [--new-seed 1000]
                                       [--probe-scenes 300]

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
        env = make_env(task, "robotwin", episode_seed(base_seed, task, i), image_sizes=sizes, **runner.sim_world)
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


def first_frame_features(runner: PolicyRunner, task: str, base_seed: int, scenes: int) -> dict[str, np.ndarray]:
    """{"z": [n, K·d], "v": [n, |v|·d_v] (where the variant has them), "object": [n, 2]} of each scene's first frame."""
    from copper_probe.models.processor import preprocess_views

    cfg = runner.cfg
    sizes = {v.key.removeprefix("observation.images."): (v.height, v.width) for v in cfg.views}
    keys = [v.key for v in cfg.views]
    feats: dict[str, list[np.ndarray]] = {"z": [], "v": [], "object": []}
    got = runner.text.encode([make_env(task, "robotwin", 0, image_sizes=sizes).instruction])
    for i in range(scenes):
        env = make_env(task, "robotwin", episode_seed(base_seed, task, i), image_sizes=sizes, **runner.sim_world)
        try:
            obs = env.render()
            views = preprocess_views({f"observation.images.{c}": obs[c][None] for c in obs}, keys,
                                     [(v.height, v.width) for v in cfg.views])  # fmt: skip
            world = runner.world([v.unsqueeze(2) for v in views]) if runner.world is not None else None
            with torch.inference_mode():
                enc = runner.policy.encode(views if cfg.use_vision else None, world, got.embeddings.float(), got.mask,
                                           return_attn=False)  # fmt: skip
            for name, t in (("z", enc.z), ("v", enc.v)):
                if t is not None:
                    feats[name].append(t.reshape(-1).double().numpy())
            feats["object"].append(env.body_position(TARGET[task])[:2].copy())
        finally:
            env.close()
    return {k: np.asarray(v) for k, v in feats.items() if v}


def ridge_probe(x_train: np.ndarray, y_train: np.ndarray, x_new: np.ndarray, y_new: np.ndarray) -> dict:
    """Ridge from standardised features to (x, y): strength by 5-fold CV on the training rows, R² on the new rows."""
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-8
    a, b = (x_train - mu) / sd, (x_new - mu) / sd
    ym = y_train.mean(0)
    alphas = np.logspace(-3, 4, 15) * a.shape[1]
    folds = np.arange(len(a)) % 5

    def fit(xa: np.ndarray, ya: np.ndarray, alpha: float) -> np.ndarray:  # dual form: n <= K·d here
        g = xa @ xa.T
        return xa.T @ np.linalg.solve(g + alpha * np.eye(len(g)), ya - ya.mean(0))

    def r2(y: np.ndarray, pred: np.ndarray) -> np.ndarray:
        return 1.0 - ((y - pred) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)

    cv = []
    for alpha in alphas:
        err = 0.0
        for f in range(5):
            tr, te = folds != f, folds == f
            w = fit(a[tr], y_train[tr], alpha)
            err += float(((a[te] @ w + y_train[tr].mean(0) - y_train[te]) ** 2).sum())
        cv.append(err)
    alpha = float(alphas[int(np.argmin(cv))])
    w = fit(a, y_train, alpha)
    return {"r2_new_xy": r2(y_new, b @ w + ym).round(3).tolist(), "r2_train_xy": r2(y_train, a @ w + ym).round(3).tolist(),
            "alpha_per_feature": alpha / a.shape[1], "features": int(a.shape[1]), "train_scenes": int(len(a))}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--scenes", type=int, default=24, help="scenes per task and scene set (default 24)")
    p.add_argument("--train-seed", type=int, default=7, help="scene base seed of the training data (default 7)")
    p.add_argument("--new-seed", type=int, default=1000, help="scene base seed of new scenes (default 1000)")
    p.add_argument("--tasks", nargs="*", default=list(TARGET))
    p.add_argument("--probe-scenes", type=int, default=0,
                   help="also probe z_t / v_t for the object's place: ridge on this many training scenes per task")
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
            if a.probe_scenes:
                train_f = first_frame_features(runner, task, a.train_seed, a.probe_scenes)
                new_f = first_frame_features(runner, task, a.new_seed, a.scenes)
                row["probe"] = {}
                for rep in ("z", "v"):
                    if rep in train_f:
                        pr = ridge_probe(train_f[rep], train_f["object"], new_f[rep], new_f["object"])
                        row["probe"][rep] = pr
                        print(f"{ck:>24} {task:>18} {'probe ' + rep:>15}: R² x, y new {pr['r2_new_xy']} "
                              f"(training {pr['r2_train_xy']}; {pr['features']} features, {pr['train_scenes']} scenes)",
                              flush=True)
    if a.json:
        a.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
