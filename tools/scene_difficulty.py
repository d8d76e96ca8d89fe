#!/usr/bin/env python
"""Which scenes does a policy fail? Closed-loop success by where the arm starts from the object, and by its yaw.

Reads ``copper-probe evaluate --json`` results (one or more runs on the same scenes, e.g. two
training seeds of one variant), re-creates each rollout's scene from its seed (simulation is
deterministic: nothing is rolled out) and tables, per task, the successes pooled over the
runs against

* the distance in (x, y) from the arm's start to the task's object, in bins (m);
* the object's |yaw| (degrees), in bins.

It also counts the scenes that every run fails and that every run completes, with the
agreement between runs (the phi coefficient of two runs' outcomes; 0: failures fall on
scenes at random, 1: the runs fail the same scenes).

    python tools/scene_difficulty.py EVAL.json [EVAL.json ...] [--tasks lift_cube ...] [--json OUT]
    python tools/scene_difficulty.py copper_probe/assets/variants/evaluation.json --variant full
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

OBJECT = {"touch_green": "target_pad", "lift_cube": "cube", "push_red_left": "red_block",
          "stack_red_on_blue": "red_block"}  # fmt: skip
DISTANCE_BINS = (0.0, 0.08, 0.12, 0.16, 0.20, math.inf)
YAW_BINS = (0.0, 10.0, 20.0, 30.01)


def outcomes(doc: dict) -> dict[tuple[str, int], bool]:
    """(task, scene seed) -> success of an evaluate document's single variant (or of one closed_loop result),
    clean condition."""
    if "tasks" in doc:
        loop = doc
    else:
        if len(doc.get("variants", {})) != 1:
            raise SystemExit(f"expected one variant per evaluation document, got {sorted(doc.get('variants', {}))}")
        loop = next(iter(doc["variants"].values()))["closed_loop"]
    loop = loop.get("conditions", {}).get("clean", loop)
    return {(t, int(r["seed"])): bool(r["success"]) for t, x in loop["tasks"].items() for r in x["runs"]}


def study_runs(doc: dict, variant: str) -> list[dict]:
    """A variant's clean runs in the study's evaluation.json: the shipped run (``clean``) and the second training
    run (``replicates``) where there is one."""
    runs = [sec["variants"][variant] for sec in (doc.get("clean"), doc.get("replicates"))
            if sec and variant in sec.get("variants", {})]  # fmt: skip
    if not runs:
        raise SystemExit(f"the study's evaluation has no clean runs of {variant!r}; "
                         f"it has {sorted((doc.get('clean') or {}).get('variants', {}))}")  # fmt: skip
    return runs


def binned(values: np.ndarray, wins: np.ndarray, runs: int, edges: tuple[float, ...]) -> list[dict]:
    """Per bin [lo, hi): scenes, successes pooled over ``runs`` runs, and the rate."""
    out = []
    for lo, hi in zip(edges, edges[1:], strict=False):
        m = (values >= lo) & (values < hi)
        n = int(m.sum())
        out.append({"low": lo, "high": hi, "scenes": n, "successes": int(wins[m].sum()), "of": runs * n,
                    "rate": float(wins[m].sum() / (runs * n)) if n else None})  # fmt: skip
    return out


def phi(a: np.ndarray, b: np.ndarray) -> float | None:
    """The phi coefficient of two binary outcome vectors (None where one is constant)."""
    if a.std() == 0 or b.std() == 0:
        return None
    return float(np.corrcoef(a.astype(float), b.astype(float))[0, 1])


def world_of(doc: dict) -> dict:
    """The world keywords (blue size, arm start, push mark, finger width) that an evaluate document records away
    from their defaults (a run of a variant, or one closed_loop result); the defaults where it records none."""
    from copper_probe.data.sim.generate import world_settings

    loop = doc if "tasks" in doc else next(iter(doc.get("variants", {}).values()), {}).get("closed_loop", {})
    return world_settings(loop)


def scene_geometry(task: str, seed: int, world: dict) -> tuple[float, float]:
    """(distance in (x, y) from the arm's start to the task's object in m, the object's |yaw| in degrees)."""
    from copper_probe.data.sim.env import make_env

    env = make_env(task, "robotwin", seed, **world)
    try:
        body = OBJECT[task]
        p = env.body_position(body)
        return float(np.linalg.norm(env.state()[:2] - p[:2])), abs(math.degrees(env.body_yaw(body)))
    finally:
        env.close()


def analyse(docs: list[dict], tasks: list[str], world: dict) -> dict:
    runs = [outcomes(d) for d in docs]
    result = {}
    for task in tasks:
        keys = sorted(k for k in runs[0] if k[0] == task)
        if not keys:
            continue
        missing = [i for i, r in enumerate(runs) if any(k not in r for k in keys)]
        if missing:
            raise SystemExit(f"evaluation {missing[0] + 1} lacks some of the first one's {task} scenes; "
                             "give evaluations of the same scenes")  # fmt: skip
        table = np.array([[r[k] for k in keys] for r in runs])  # (runs, scenes)
        geo = np.array([scene_geometry(task, seed, world) for _, seed in keys])
        wins = table.sum(0)
        result[task] = {
            "scenes": len(keys), "runs": len(runs),
            "by_start_distance_m": binned(geo[:, 0], wins, len(runs), DISTANCE_BINS),
            "by_abs_yaw_deg": binned(geo[:, 1], wins, len(runs), YAW_BINS),
            "every_run_fails": int((wins == 0).sum()), "every_run_succeeds": int((wins == len(runs)).sum()),
            "phi_first_two": phi(table[0], table[1]) if len(runs) > 1 else None,
        }  # fmt: skip
    return result


def _bins(rows: list[dict], unit: str) -> str:
    return "  ".join(f"[{r['low']:g}, {r['high']:g}){unit} {r['successes']}/{r['of']}" for r in rows)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("evaluations", nargs="+", type=Path)
    p.add_argument("--tasks", nargs="*", default=["lift_cube", "push_red_left", "stack_red_on_blue"])
    p.add_argument("--variant", default=None,
                   help="read the study's evaluation.json (copper_probe/assets/variants/): this variant's clean run "
                        "and its second training run")
    p.add_argument("--blue-size", type=float, default=None,
                   help="the world's blue block side (default: what the first evaluation records, else 0.04)")
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args()
    unknown = [t for t in a.tasks if t not in OBJECT]
    if unknown:
        raise SystemExit(f"unknown task {unknown[0]!r}; expected some of {', '.join(OBJECT)}")
    docs = [json.loads(f.read_text()) for f in a.evaluations]
    if a.variant is not None:
        docs = [run for d in docs for run in study_runs(d, a.variant)]
    worlds = [world_of(d) for d in docs]
    if any(w != worlds[0] for w in worlds):
        raise SystemExit(f"the evaluations ran in different worlds ({worlds[0]} and others); give runs of one world")
    world = dict(worlds[0])
    if a.blue_size is not None:
        world["blue_size"] = a.blue_size
    res = analyse(docs, a.tasks, world)
    for task, r in res.items():
        agree = "" if r["phi_first_two"] is None else f", phi of the first two runs {r['phi_first_two']:.2f}"
        print(f"{task}: {r['scenes']} scenes x {r['runs']} runs; every run fails {r['every_run_fails']}, "
              f"every run succeeds {r['every_run_succeeds']}{agree}")
        print(f"  by start distance: {_bins(r['by_start_distance_m'], ' m')}")
        print(f"  by |yaw|:          {_bins(r['by_abs_yaw_deg'], '°')}")
    if a.json is not None:
        tmp = a.json.with_suffix(a.json.suffix + ".tmp")
        record = {"evaluations": [f.name for f in a.evaluations], "variant": a.variant, "results": res}
        tmp.write_text(json.dumps(record, indent=2) + "\n")
        tmp.replace(a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
