"""``copper-probe train`` and ``copper-probe evaluate``: small Copper-Policy variants on a simulated dataset."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from copper_probe._atomic import check_writable
from copper_probe.cli.output import add_json_flag, emit, json_file
from copper_probe.models.shipped import resolve_checkpoint
from copper_probe.parsing import int_list
from copper_probe.reports.closed_loop import format_table
from copper_probe.training.evaluate import CONDITIONS, EvalConfig, evaluate_many
from copper_probe.training.trainer import TrainConfig, init_settings, train

# Kept in step with copper_probe.training.trainer.VARIANTS; repeated so --help imports no torch.
_VARIANTS = ("full", "no_future", "no_vision", "no_future_no_vision", "no_world", "state_only")


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``train`` and ``evaluate`` subcommands."""
    p = sub.add_parser(
        "train",
        help="train a small Copper-Policy variant on a LeRobot dataset (the paper's joint objective)",
        description=(
            "Train a tiny Copper-Policy with the joint objective: flow matching of the action chunk and, for "
            "variants with joint-embedding prediction, of the EMA compactor's future targets. The world source "
            "is the pixels (fixed orthogonal patch projection); the text encoder a frozen word table. "
            "Deterministic for a seed at a fixed --threads; an interrupted run resumes where it stopped."
        ),
    )
    p.add_argument("dataset", metavar="DS", help="LeRobot dataset folder (cameras multiples of 16 px)")
    p.add_argument("--out", required=True, help="checkpoint folder (written in the toolkit format)")
    p.add_argument("--variant", default="full", choices=_VARIANTS, help="ablation variant (default full); state_only is the reference that sees no image")
    p.add_argument("--steps", type=int, default=3000, help="optimizer steps (default 3000)")
    p.add_argument("--batch-size", type=int, default=32, help="frames per step (default 32)")
    p.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (default 1e-3)")
    p.add_argument("--ema-decay", type=float, default=0.99, help="EMA compactor decay m (default 0.99)")
    p.add_argument("--weights-ema", type=float, default=0.0, metavar="M",
                   help="checkpoints hold an exponential average of every weight with decay M, ramped as "
                        "min(M, (1+t)/(10+t)) (default 0: the online weights; e.g. 0.999)")
    p.add_argument("--future-weight", type=float, default=1.0, help="weight of the prediction loss (default 1)")
    p.add_argument("--holdout-per-task", type=int, default=2, help="episodes per task kept out (default 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the init, batches and noise (default 0)")
    p.add_argument("--checkpoint-every", type=int, default=500, help="steps between checkpoints (default 500)")
    p.add_argument("--log-every", type=int, default=50, help="steps between loss log entries (default 50)")
    p.add_argument("--augment-shift", type=int, default=0, metavar="PX",
                   help="shift each view by a random offset of up to PX pixels per sample, edges replicated "
                        "(default 0: none); the world tokens are recomputed from the shifted views")
    p.add_argument("--state-dropout", type=float, default=0.0, metavar="P",
                   help="probability per sample of showing the policy the mean state instead of its own, so that "
                        "it must find the arm and the objects in the images (default 0: never)")
    p.add_argument("--relative-actions", type=int_list, default=(), metavar="D,D,...",
                   help="train these action channels relative to the state at each chunk's first frame "
                        "(a_d - s_d(t); evaluation adds the state back), e.g. 0,1,2,3 for the simulated arm's "
                        "x, y, z and yaw (default: none, absolute targets as in the release)")
    p.add_argument("--early-frames", type=int, default=0, metavar="N",
                   help="the first N frames of each episode (the approach, where the chunk depends on where the "
                        "object lies) are drawn --early-weight times as often (default 0: uniform)")
    p.add_argument("--early-weight", type=float, default=1.0, metavar="W",
                   help="sampling weight of the --early-frames against 1 for the others (default 1: uniform)")
    p.add_argument("--world-pool", type=int, default=0, metavar="PX",
                   help="world source: each 16 x 16 patch as the means of its PX x PX pixel cells (2, 4 or 8), "
                        "which keeps where things lie inside the patch, plus the position code "
                        "(default 0: the fixed orthogonal projection to 96 channels)")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="start the weights from this checkpoint of the same model (e.g. to go on training on a "
                   "dataset grown with simulate --policy); the optimizer and schedule start afresh")  # fmt: skip
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1; results depend on it)")
    p.add_argument("--hold-world", action="store_true",
                   help="hold --world-pool's tokens in memory instead of recomputing them each step: the same "
                        "numbers, ~1.6x the steps/s, ~70 KB more memory per frame (7 GB at 400 episodes per task)")
    p.add_argument("--feature-cache", default=None, metavar="DIR",
                   help="write the decoded views and held world tokens once into DIR and memory-map them in every "
                        "later run on the same data: concurrent runs share one copy in memory (two --hold-world runs "
                        "at 400 episodes per task fit in 24 GB) and skip decoding; the same numbers (default: none)")
    p.add_argument("--overwrite", action="store_true", help="start afresh even if OUT holds a run")
    p.add_argument("--no-resume", action="store_true", help="refuse to continue a run found in OUT")
    p.add_argument("--stop-after", type=int, default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=run_train)

    e = sub.add_parser(
        "evaluate",
        help="action-chunk error on held-out episodes and closed-loop success in the MuJoCo world",
        description=(
            "For each checkpoint trained by `copper-probe train`: the error of the decoded action chunk "
            "(10-step decoder) on its held-out episodes, and closed-loop success of rollouts in the simulated "
            "world from fixed scene seeds."
        ),
    )
    e.add_argument("checkpoints", nargs="+", metavar="CKPT",
                   help="checkpoint folders written by `copper-probe train`, or a shipped variant's name")  # fmt: skip
    e.add_argument("--dataset", default=None,
                   help="dataset of the held-out episodes (default: remake the recorded training episodes from "
                   "their recipe and check their fingerprint)")  # fmt: skip
    e.add_argument("--closed-loop-only", action="store_true",
                   help="skip the held-out chunk error (needs no dataset)")  # fmt: skip
    e.add_argument("--perturbations", nargs="*", default=None, metavar="COND",
                   help="also run every rollout under these conditions (alone: all of camera_shift, illumination, "
                   "color_cast, sensor_noise, blur, moved_camera, relit)")  # fmt: skip
    e.add_argument("--perturbation-seed", type=int, default=0, help="seed of sensor_noise's draws (default 0)")
    e.add_argument("--surgery", default=None, metavar="BASES.npz",
                   help="project a subspace out of z in every decoded chunk (bases from geometry --export-bases)")
    e.add_argument("--surgery-mode", default="nuisance", choices=("nuisance", "temporal", "random"),
                   help="which basis --surgery removes (default nuisance)")  # fmt: skip
    e.add_argument("--surgery-rank", type=int, default=8, help="leading directions removed (default 8; 0: none)")
    e.add_argument("--rollouts", type=int, default=10, help="closed-loop rollouts per task (default 10; 0 skips)")
    e.add_argument("--scene-seed", type=int, default=1000, help="base seed of the rollout scenes (default 1000)")
    e.add_argument("--max-frames", type=int, default=96, help="frame budget of a rollout (default 96)")
    e.add_argument("--execute", type=int, default=8, help="actions executed per decoded chunk (default 8)")
    e.add_argument("--chunk-stride", type=int, default=4, help="held-out frames between scored chunks (default 4)")
    e.add_argument("--seed", type=int, default=0, help="seed of the decoder's start noise (default 0)")
    e.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    add_json_flag(e, "the results")
    e.set_defaults(func=run_evaluate)


def run_train(args: argparse.Namespace) -> int:
    import torch


    torch.set_num_threads(max(1, args.threads))
    tcfg = TrainConfig(variant=args.variant, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                       ema_decay=args.ema_decay, weights_ema=args.weights_ema, future_weight=args.future_weight,
                       holdout_per_task=args.holdout_per_task, seed=args.seed,
                       checkpoint_every=args.checkpoint_every, log_every=args.log_every,
                       augment_shift=args.augment_shift, state_dropout=args.state_dropout,
                       early_frames=args.early_frames, early_weight=args.early_weight,
                       relative_actions=args.relative_actions,
                       **world_pool_settings(args.world_pool), **init_settings(args.init))  # fmt: skip
    record = train(args.dataset, args.out, tcfg, resume=not args.no_resume, overwrite=args.overwrite,
                   stop_after=args.stop_after, show_progress=sys.stderr.isatty(), init=args.init,
                   hold_world=args.hold_world, feature_cache=args.feature_cache)  # fmt: skip
    last = record["log"][-1] if record["log"] else {}
    losses = ", ".join(f"{k} {v:.4f}" for k, v in last.items() if k not in ("step", "lr"))
    state = "complete" if record["complete"] else "stopped (resume with the same command)"
    print(f"{args.out}: {record['train_config']['variant']} step {record['steps_done']}/{args.steps} {state}; {losses}")
    return 0


def world_pool_settings(pool: int) -> dict[str, int]:
    """TrainConfig fields for ``--world-pool``: the pool, and the token width it implies."""
    if not pool:
        return {}
    positions = TrainConfig.world_position_dims
    width = 3 * (16 // pool) ** 2 + positions if pool > 0 and 16 % pool == 0 else TrainConfig.world_dim
    return {"world_pool": pool, "world_dim": width}


def run_evaluate(args: argparse.Namespace) -> int:
    import torch


    torch.set_num_threads(max(1, args.threads))

    perturbations: tuple[str, ...] = ()
    if args.perturbations is not None:
        perturbations = tuple(args.perturbations) if args.perturbations else CONDITIONS[1:]
    ecfg = EvalConfig(rollouts=args.rollouts, scene_seed=args.scene_seed, max_frames=args.max_frames,
                      execute=args.execute, chunk_stride=args.chunk_stride, seed=args.seed,
                      perturbations=perturbations, perturbation_seed=args.perturbation_seed,
                      surgery=args.surgery, surgery_mode=args.surgery_mode, surgery_rank=args.surgery_rank)  # fmt: skip
    target = json_file(args)
    if target:
        check_writable(target)
    checkpoints = [resolve_checkpoint(c) for c in args.checkpoints]
    result: dict[str, Any] = evaluate_many(checkpoints, ecfg, dataset=args.dataset,
                                           show_progress=sys.stderr.isatty(),
                                           chunks=not args.closed_loop_only)  # fmt: skip
    emit(result, format_table(result), args, sort_keys=True)
    if target:
        print(f"wrote {target}")
    return 0
