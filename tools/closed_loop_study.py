"""The closed-loop study of the shipped variants: success under every condition, and surgery in the loop.

Runs, with the toolkit's own commands (each printed before it runs):

1. ``copper-probe evaluate`` of every shipped variant and the state-only reference with
   ``--perturbations`` (the five image perturbations and the two physical shifts), the
   held-out chunk error from the recorded recipe;
2. for every variant with z: a fresh dataset (scene seed 2000, disjoint from training's 7
   and the rollouts' 1000), its export, and ``geometry --export-bases`` (rank 8);
3. ``evaluate --surgery BASES --surgery-mode M --surgery-rank 8`` of ``full`` for the
   nuisance, temporal and random bases, under every condition;
4. ``evaluate --closed-loop-only --rollouts 50`` of every variant (``--clean-rollouts``: the
   paper's LIBERO protocol of 50 per task, on the same scene seeds), for clean rates with
   intervals a quarter as wide as those of step 1's per-condition rollouts;
5. with ``--replicate-seed S --train-ds DS``: every trained variant (or those ``--replicate-variants``
   names) trained again by ``copper-probe train`` with the shipped recipe but ``--seed S`` (checked:
   the run's settings equal the shipped ones but for the seed), ``--train-lanes`` runs at a time, and
   step 4's evaluation of each, so the study
   states how far a variant's success moves between two training runs;

then writes ``copper_probe/assets/variants/evaluation.json`` (the evaluation, plus
``surgery`` with one closed-loop result per mode and the bases' provenance, ``clean``
with step 4's results and command, and ``replicates`` with step 5's) and the
plot ``reports/demo/closed_loop.png`` (success against condition, one line per variant).

Usage: python tools/closed_loop_study.py WORK_DIR [--rollouts 10] [--clean-rollouts 50] [--jobs 2]
                                        [--replicate-seed 1 --train-ds DS [--train-lanes 2] [--feature-cache DIR]
                                         [--replicate-variants V ...]]
Deterministic: the same inputs give the same JSON. Each step is skipped when its output exists.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from variants_build_md import recipe_flags  # noqa: E402 - the recipe's flags, as BUILD.md writes them

ASSETS = ROOT / "copper_probe" / "assets" / "variants"
VARIANTS = ("full", "no_future", "no_vision", "no_future_no_vision", "no_world", "state_only")
WITH_Z = ("full", "no_future", "no_vision", "no_future_no_vision")
SURGERY_VARIANT = "full"
MODES = ("nuisance", "temporal", "random")
RANK = 8
BASES_SEED = 2000
CLEAN_ROLLOUTS = 50  # per task: the paper's LIBERO protocol
REPLICATED = ("full", "no_future", "no_vision", "no_future_no_vision", "no_world")  # the trained variants (not the reference)


def train_command(variant: str, seed: int, ds: str, out: str, cache: str | None = None) -> list[str]:
    """The shipped variant's training command with another seed (its recipe's flags from its training.json);
    ``cache``: the --feature-cache folder (the same numbers; lets two runs share their held inputs)."""
    tc = json.loads((ASSETS / variant / "training.json").read_text())["train_config"]
    return ["copper-probe", "train", ds, "--out", out, "--variant", variant, "--steps", str(tc["steps"]),
            "--seed", str(seed), "--threads", "1", "--checkpoint-every", str(tc["checkpoint_every"]),
            *shlex.split(recipe_flags(tc)), "--hold-world",
            *(["--feature-cache", cache] if cache is not None else [])]  # fmt: skip


def bases_world(variant: str) -> list[str]:
    """The ``simulate`` world flags of the variant's training dataset, so the bases are fitted in its world."""
    from copper_probe.data.sim.recipe import world_flags

    recipe = (json.loads((ASSETS / variant / "training.json").read_text()).get("dataset") or {}).get("recipe") or {}
    return world_flags(recipe.get("simulate"))


def same_recipe(variant: str, run_dir: Path, seed: int) -> dict:
    """The replicate's record, after checking that its settings are the shipped variant's but for the seed."""
    shipped = json.loads((ASSETS / variant / "training.json").read_text())
    record = json.loads((run_dir / "training.json").read_text())
    from dataclasses import fields

    from copper_probe.training.trainer import TrainConfig

    # Settings added to the trainer after a run was recorded count at their defaults.
    defaults = json.loads(json.dumps({f.name: f.default for f in fields(TrainConfig)}))
    a, b = {**defaults, **shipped["train_config"]}, {**defaults, **record["train_config"]}
    a.pop("seed"), b.pop("seed")
    differ = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if differ or record["train_config"]["seed"] != seed or not record.get("complete"):
        raise SystemExit(f"{run_dir}: not the shipped {variant} recipe at seed {seed} (settings that differ: "
                         f"{', '.join(differ) or 'none'}; complete: {record.get('complete')})")
    if record["dataset"]["fingerprint"] != shipped["dataset"]["fingerprint"]:
        raise SystemExit(f"{run_dir}: trained on another dataset than the shipped {variant}; pass its --train-ds")
    return record


def run(args: list[str]) -> None:
    print("+", shlex.join(args), flush=True)
    subprocess.run(args, check=True, env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("work", type=Path)
    p.add_argument("--rollouts", type=int, default=10)
    p.add_argument("--clean-rollouts", type=int, default=CLEAN_ROLLOUTS,
                   help=f"rollouts per task of the clean-only evaluation (default {CLEAN_ROLLOUTS}; 0 skips it)")
    p.add_argument("--jobs", type=int, default=2, help="commands run at once (one core each)")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), help="shipped variants to evaluate (default all)")
    p.add_argument("--out", type=Path, default=None, help="where the merged JSON goes (default: the shipped evaluation.json)")
    p.add_argument("--bases-episodes", type=int, default=10, help="episodes per task of the bases' dataset")
    p.add_argument("--replicate-seed", type=int, default=None, metavar="S",
                   help="also train every variant again with --seed S (the shipped recipe otherwise) and evaluate its "
                        "clean closed loop as step 4 does (default: no replicates)")
    p.add_argument("--train-ds", type=Path, default=None,
                   help="the shipped variants' training dataset, for --replicate-seed runs not yet trained")
    p.add_argument("--replicate-variants", nargs="+", default=list(REPLICATED), choices=REPLICATED, metavar="V",
                   help="the variants trained again with --replicate-seed (default every trained variant: "
                        f"{' '.join(REPLICATED)})")
    p.add_argument("--feature-cache", type=Path, default=None, metavar="DIR",
                   help="the replicate runs' train --feature-cache (default WORK_DIR/cache)")
    p.add_argument("--train-lanes", type=int, default=1, choices=(1, 2),
                   help="replicate runs trained at once, one core each (default 1; 2 fits in 24 GB as the runs "
                        "share their held inputs through the feature cache)")
    a = p.parse_args()
    work = a.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    ev = ["--rollouts", str(a.rollouts), "--perturbations", "--threads", "1"]

    def evaluate(variant: str) -> None:
        out = work / f"evaluate_{variant}.json"
        if not out.is_file():
            run(["copper-probe", "evaluate", variant, *ev, "--json", str(out)])

    def bases(variant: str) -> None:
        out = work / f"bases_{variant}.npz"
        if out.is_file():
            return
        cfg = json.loads((ASSETS / variant / "config.json").read_text())["config"]
        sizes = [f"{v['key'].removeprefix('observation.images.')}={v['height']}x{v['width']}" for v in cfg["views"]]
        ds = work / "bases_ds"
        if not (ds / "simulation.json").is_file():
            run(["copper-probe", "simulate", str(ds), "--episodes-per-task", str(a.bases_episodes), "--seed", str(BASES_SEED), "--image",
                 *[x for s in sizes for x in ("--image-size", s)], *bases_world(variant), "--workers", "1"])
        export = work / f"export_{variant}"
        if not (export / "manifest.json").is_file():
            run(["copper-probe", "extract", variant, "--dataset", str(ds), "--out", str(export), "--overwrite"])
        run(["copper-probe", "geometry", str(export), "--rank", str(RANK), "--export-bases", str(out),
             "--json", str(work / f"geometry_{variant}.json")])

    def surgery(mode: str) -> None:
        out = work / f"surgery_{mode}.json"
        if not out.is_file():
            run(["copper-probe", "evaluate", SURGERY_VARIANT, *ev, "--closed-loop-only", "--surgery",
                 str(work / f"bases_{SURGERY_VARIANT}.npz"), "--surgery-mode", mode, "--surgery-rank", str(RANK),
                 "--json", str(out)])

    def clean(variant: str) -> None:
        out = work / f"clean_{variant}.json"
        if a.clean_rollouts and not out.is_file():
            run(["copper-probe", "evaluate", variant, *clean_args, "--json", str(out)])

    clean_args = ["--closed-loop-only", "--rollouts", str(a.clean_rollouts), "--threads", "1"]
    bases(SURGERY_VARIANT)  # makes the shared dataset first
    with ThreadPoolExecutor(max(1, a.jobs)) as pool:
        jobs = [pool.submit(evaluate, v) for v in a.variants if (ASSETS / v / "config.json").is_file()]
        jobs += [pool.submit(surgery, m) for m in MODES]
        jobs += [pool.submit(clean, v) for v in a.variants if (ASSETS / v / "config.json").is_file()]
        for j in jobs:
            j.result()

    replicated = [v for v in REPLICATED if v in a.variants and v in a.replicate_variants
                  and (ASSETS / v / "config.json").is_file()]
    seed = a.replicate_seed
    if seed is not None and a.clean_rollouts:
        # --train-lanes trainings at a time (they share one copy of the held inputs through the feature cache);
        # each finished run's evaluation goes on beside the next training.
        cache = str(a.feature_cache or work / "cache")

        def replicate(v: str, evaluations: ThreadPoolExecutor) -> Future | None:
            out = work / f"replicate{seed}_clean_{v}.json"
            run_dir = work / f"seed{seed}" / v
            if out.is_file():
                return None
            done = (run_dir / "training.json").is_file() and json.loads((run_dir / "training.json").read_text()).get("complete")
            if not done:
                if a.train_ds is None:
                    raise SystemExit(f"--replicate-seed {seed}: {run_dir} is not trained yet; pass --train-ds DS")
                run(train_command(v, seed, str(a.train_ds), str(run_dir), cache))
            same_recipe(v, run_dir, seed)
            return evaluations.submit(run, ["copper-probe", "evaluate", str(run_dir), *clean_args, "--json", str(out)])

        with ThreadPoolExecutor(1) as evaluations, ThreadPoolExecutor(a.train_lanes) as lanes:
            trained = [lanes.submit(replicate, v, evaluations) for v in replicated]
            for f in [t.result() for t in trained]:
                if f is not None:
                    f.result()

    merged: dict = {"config": None, "conditions": None, "variants": {}, "surgery": None}
    for v in a.variants:
        f = work / f"evaluate_{v}.json"
        if not f.is_file():
            continue
        doc = json.loads(f.read_text())
        merged["config"], merged["conditions"] = doc["config"], doc["conditions"]
        merged["variants"].update(doc["variants"])
    geometry = json.loads((work / f"geometry_{SURGERY_VARIANT}.json").read_text())
    merged["surgery"] = {
        "variant": SURGERY_VARIANT,
        "rank": RANK,
        "bases": {"fitted_on": f"copper-probe simulate --episodes-per-task {a.bases_episodes} --seed {BASES_SEED} "
                  f"{shlex.join(bases_world(SURGERY_VARIANT))} (the variant's image sizes and world), copper-probe "
                  "extract, copper-probe geometry --rank 8 --export-bases".replace("  ", " "),
                  "sha256": geometry["bases"]["sha256"], "dim": geometry["bases"]["dim"],
                  "rank": geometry["bases"]["rank"]},
        "none": merged["variants"][SURGERY_VARIANT]["closed_loop"],
        **{m: json.loads((work / f"surgery_{m}.json").read_text())["variants"][SURGERY_VARIANT]["closed_loop"]
           for m in MODES},
    }
    if a.clean_rollouts:
        merged["clean"] = {"rollouts": a.clean_rollouts,
                           "command": "copper-probe evaluate VARIANT " + " ".join(clean_args[:-2]),
                           "variants": {v: json.loads((work / f"clean_{v}.json").read_text())["variants"][v]["closed_loop"]
                                        for v in a.variants if (work / f"clean_{v}.json").is_file()}}  # fmt: skip
    if seed is not None and a.clean_rollouts:
        runs = {v: json.loads((work / f"replicate{seed}_clean_{v}.json").read_text())["variants"] for v in replicated}
        merged["replicates"] = {
            "seed": seed, "rollouts": a.clean_rollouts,
            "train": {v: shlex.join(train_command(v, seed, "TRAIN_DS", v)) for v in replicated},
            "command": "copper-probe evaluate RUN " + " ".join(clean_args[:-2]),
            "variants": {v: next(iter(r.values()))["closed_loop"] for v, r in runs.items()},
        }  # fmt: skip
    merged["regenerate"] = "python tools/closed_loop_study.py WORK_DIR --rollouts %d" % a.rollouts + (
        "" if a.clean_rollouts == CLEAN_ROLLOUTS else f" --clean-rollouts {a.clean_rollouts}") + (
        "" if seed is None else f" --replicate-seed {seed} --train-ds TRAIN_DS") + (
        "" if seed is None or set(a.replicate_variants) == set(REPLICATED)
        else " --replicate-variants " + " ".join(v for v in REPLICATED if v in a.replicate_variants))
    target = a.out if a.out is not None else ASSETS / "evaluation.json"
    target.write_text(json.dumps(merged, indent=2, sort_keys=True) + "\n")
    from copper_probe.reports.closed_loop import closed_loop_plot

    plot = ROOT / "reports" / "demo" / "closed_loop.png" if a.out is None else target.with_name("closed_loop.png")
    closed_loop_plot(merged, plot)
    print(f"wrote {target} and {plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
