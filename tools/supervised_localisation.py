#!/usr/bin/env python
"""Can a visual path find the task's object at all? Direct supervision of (x, y) from the first frame.

The policy learns where objects are only through the action loss, which makes a path's
failure to localise hard to read: is it the path (what its tokens keep), the number of
scenes, or the weak signal? This trains one path of a freshly built small policy, with a
linear head on the mean of its tokens, to regress the task object's (x, y) from the scene's
first frame, on ``--scenes-per-task`` training scenes (the dataset recipe's scene seeds),
and reports R² and the median error on new scenes (the closed-loop evaluation's seeds):

* ``orthogonal``: the compactor over the shipped pixel source (16 x 16 patches, a fixed
  orthogonal projection to 96 channels, the position code);
* ``pool``: the compactor over pooled patches (``--pool`` pixel cells, the position code);
* ``dino``: the current-frame encoder and grid sampler (the path ``no_world`` keeps).

    python tools/supervised_localisation.py PATH [PATH ...] [--scenes-per-task 100] [--steps 3000]

Tasks: touch_green (the pad), lift_cube (the cube), push_red_left (the red block), at the
shipped cameras. Deterministic for a seed at one thread.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

from copper_probe.data.sim.env import TASKS, make_env
from copper_probe.data.sim.generate import episode_seed
from copper_probe.models.config import tiny_preset
from copper_probe.models.processor import preprocess_views
from copper_probe.training.text import word_table_embeddings
from copper_probe.training.trainer import (
    TrainConfig,
    build_policy,
    model_widths,
    pixel_world_encoder,
)

TARGET = {"touch_green": "target_pad", "lift_cube": "cube", "push_red_left": "red_block"}
SIZES = {"cam_high": (112, 128), "cam_left_wrist": (48, 64), "cam_right_wrist": (48, 64)}
PATHS = ("orthogonal", "pool", "dino")


def render_scenes(base_seed: int, per_task: int) -> dict:
    """First frames (uint8 per camera), the target object's (x, y) and the task index of each scene."""
    imgs: dict[str, list[np.ndarray]] = {c: [] for c in SIZES}
    xy, task = [], []
    for t, name in enumerate(TARGET):
        for i in range(per_task):
            env = make_env(name, "robotwin", episode_seed(base_seed, name, i), image_sizes=SIZES)
            try:
                obs = env.render()
                for c in SIZES:
                    imgs[c].append(obs[c])
                xy.append(env.body_position(TARGET[name])[:2].copy())
                task.append(t)
            finally:
                env.close()
    return {"images": {f"observation.images.{c}": np.stack(v) for c, v in imgs.items()},
            "xy": torch.tensor(np.array(xy), dtype=torch.float32), "task": torch.tensor(task)}  # fmt: skip


def r2(pred: torch.Tensor, y: torch.Tensor) -> list[float]:
    """R² per column of pred against y (no refit: the head's own prediction)."""
    return (1 - ((pred - y) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)).tolist()


def policy_for(path: str, pool: int):
    """A small policy of the shipped structure whose chosen path is trained."""
    views = [(f"observation.images.{c}", h, w) for c, (h, w) in SIZES.items()]
    if path == "pool":
        tcfg = TrainConfig(variant="no_future", world_pool=pool, world_dim=3 * (16 // pool) ** 2 + 32)
    else:
        tcfg = TrainConfig(variant="no_world" if path == "dino" else "no_future")
    cfg = tiny_preset("robotwin", views, 5, 5).replace(world_encoder="pixels", world_dim=tcfg.world_dim,
                                                        **model_widths(tcfg))  # fmt: skip
    return cfg.with_variant(tcfg.variant)


def run(path: str, train: dict, new: dict, steps: int, pool: int, seed: int) -> list[dict]:
    cfg = policy_for(path, pool)
    policy = build_policy(cfg, seed)
    keys = [v.key for v in cfg.views]
    sizes = [(v.height, v.width) for v in cfg.views]
    instr = [TASKS[t] for t in TARGET]
    emb, mask = word_table_embeddings(instr, cfg.text_max_tokens, cfg.text_dim, 0)
    views = {"train": preprocess_views(train["images"], keys, sizes), "new": preprocess_views(new["images"], keys, sizes)}
    sets = {"train": train, "new": new}
    if path == "dino":
        modules = [policy.current_spatial_dino_encoder, policy.abstract_grid_sampler]
        width = cfg.hidden_dim
    else:
        world = pixel_world_encoder(cfg)
        with torch.no_grad():
            source = {k: world([x.unsqueeze(2) for x in v]) for k, v in views.items()}
        modules = [policy.compactor]
        width = cfg.compact_dim
    gen = torch.Generator().manual_seed(seed)
    head = torch.nn.Linear(width, 2)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        head.reset_parameters()
    params = [p for m in modules for p in m.parameters()] + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=1e-3, weight_decay=0.01)
    mu, sd = train["xy"].mean(0), train["xy"].std(0)

    def predict(which: str, idx: torch.Tensor) -> torch.Tensor:
        if path == "dino":
            tokens = policy.abstract_grid_sampler(policy.current_spatial_dino_encoder([x[idx] for x in views[which]])).tokens
        else:
            t = sets[which]["task"][idx]
            tokens, _ = policy.compactor(source[which][idx], emb[t], mask[t])
        return head(tokens.mean(1)) * sd + mu

    out = []
    t0 = time.perf_counter()
    for step in range(steps):
        idx = torch.randint(len(train["xy"]), (32,), generator=gen)
        loss = (((predict("train", idx) - train["xy"][idx]) / sd) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if (step + 1) % 500 == 0 or step + 1 == steps:
            with torch.no_grad():
                p_tr = predict("train", torch.arange(len(train["xy"])))
                p_new = predict("new", torch.arange(len(new["xy"])))
            row = {"step": step + 1, "train_r2_xy": np.round(r2(p_tr, train["xy"]), 3).tolist(),
                   "new_r2_xy": np.round(r2(p_new, new["xy"]), 3).tolist(),
                   "new_median_cm": round(float((p_new - new["xy"]).norm(dim=1).median()) * 100, 2)}  # fmt: skip
            print(f"{path:>10} step {row['step']:>5}: training R² {row['train_r2_xy']}, new R² {row['new_r2_xy']}, "
                  f"new median {row['new_median_cm']} cm ({time.perf_counter() - t0:.0f} s)", flush=True)
            out.append(row)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("paths", nargs="+", choices=PATHS)
    p.add_argument("--scenes-per-task", type=int, default=100, help="training scenes per task (default 100)")
    p.add_argument("--new-scenes-per-task", type=int, default=24, help="new scenes per task (default 24)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--pool", type=int, default=2, help="pixel cell side of the pool path (default 2)")
    p.add_argument("--train-seed", type=int, default=7, help="scene base seed of the training data (default 7)")
    p.add_argument("--new-seed", type=int, default=1000, help="scene base seed of new scenes (default 1000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args()
    torch.set_num_threads(1)
    train = render_scenes(a.train_seed, a.scenes_per_task)
    new = render_scenes(a.new_seed, a.new_scenes_per_task)
    settings = {k: v for k, v in vars(a).items() if k != "json"}  # no path of this machine in the record
    result = {"command": "python tools/supervised_localisation.py " + " ".join(a.paths) +
              f" --scenes-per-task {a.scenes_per_task} --steps {a.steps}", "settings": settings, "paths": {}}
    for path in a.paths:
        result["paths"][path] = run(path, train, new, a.steps, a.pool, a.seed)
    if a.json:
        a.json.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
