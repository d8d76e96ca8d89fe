"""``copper-probe simulate``: make a LeRobot v3.0 dataset in the MuJoCo tabletop world."""

from __future__ import annotations

import argparse
import json
import sys

from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset
from copper_probe.data.sim.scene import LAYOUT_CAMERAS, TASKS, make_layout
from copper_probe.errors import UserInputError
from copper_probe.io.features import file_sha256
from copper_probe.parsing import image_size
from copper_probe.training.evaluate import PolicyDriver, PolicyRunner

# Kept in step with copper_probe.data.sim.scene; repeated here so --help needs no import of it.
_LAYOUTS = ("robotwin", "libero")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``simulate`` subcommand."""
    p = subparsers.add_parser(
        "simulate",
        help="make a LeRobot v3.0 dataset of scripted episodes in the MuJoCo tabletop world",
        description=(
            "Roll out scripted experts in a small MuJoCo tabletop world (one Cartesian arm with a "
            "two-finger gripper) and write the episodes as a LeRobot v3.0 dataset. Tasks: "
            "push_red_left, lift_cube, stack_red_on_blue, touch_green (all four unless --tasks names some; "
            "--list-tasks prints them with their instructions). Deterministic for a seed."
        ),
    )
    p.add_argument("out", metavar="OUT", nargs="?", help="output folder (new or empty, or an old dataset with --overwrite)")
    p.add_argument("--list-tasks", action="store_true", help="print the task names with their instructions and exit")
    p.add_argument("--tasks", nargs="+", default=None, metavar="TASK",
                   help="task names, in episode order (default: all four tasks)")  # fmt: skip
    p.add_argument("--episodes-per-task", type=int, default=10, metavar="N",
                   help="episodes of each task (>= 1, default 10)")  # fmt: skip
    p.add_argument(
        "--layout",
        default="robotwin",
        help=f"camera layout, one of {', '.join(_LAYOUTS)} (default robotwin: cam_high, cam_left_wrist, cam_right_wrist)",
    )
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0); recorded in OUT/simulation.json")
    p.add_argument("--frames", type=int, default=64, metavar="T", help="frames per episode (default 64)")
    p.add_argument("--fps", type=int, default=10, help="frames per second (default 10)")
    p.add_argument(
        "--image-size",
        type=image_size,
        action="append",
        default=[],
        metavar="CAM=HxW",
        help="override one camera's image size, e.g. cam_high=128x160 (repeatable)",
    )
    p.add_argument("--masks", action="store_true", help="also write segmentation masks to OUT/masks/")
    p.add_argument("--action-noise", type=float, default=0.0, metavar="SD",
                   help="sd in m of seeded offsets added to the executed actions while the recorded actions stay "
                   "the expert's (noise injection, DART; default 0)")  # fmt: skip
    p.add_argument("--blue-size", type=float, default=0.04, metavar="M",
                   help="side in m of the blue block's base, 0.04 to 0.1 (default 0.04: the 4 cm cube); a wider slab "
                        "widens where stack_red_on_blue may set the red block down")  # fmt: skip
    p.add_argument("--arm-start", default="over", metavar="REGION",
                   help="where the arm starts: over (default: over the back of the objects' area) or behind (behind "
                        "it, at least 7 cm from every object, so each episode begins with an approach)")  # fmt: skip
    p.add_argument("--push-mark", action="store_true",
                   help="draw the red block's start footprint on the table in push_red_left, so that how far the "
                        "block has gone (the task's goal: 7 cm) shows in every image")  # fmt: skip
    p.add_argument("--finger-width", type=float, default=0.024, metavar="M",
                   help="width in m of each finger pad across the closing direction, 0.024 to 0.06 (default 0.024); "
                        "wider pads hold an object grasped further off its centre")  # fmt: skip
    p.add_argument("--policy", default=None, metavar="CKPT",
                   help="a checkpoint written by `copper-probe train` that drives further episodes while the expert "
                   "labels them (data aggregation, DAgger); needs --policy-episodes-per-task")  # fmt: skip
    p.add_argument("--policy-episodes-per-task", type=int, default=0, metavar="M",
                   help="policy-driven episodes of each task, on new scenes, after the expert's (default 0)")  # fmt: skip
    p.add_argument("--policy-execute", type=int, default=8, metavar="K",
                   help="actions of each decoded chunk the policy executes (default 8, as evaluate)")  # fmt: skip
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="processes that roll episodes out (default 1; the dataset is the same for any N)")  # fmt: skip
    storage = p.add_mutually_exclusive_group()
    storage.add_argument("--video", dest="video", action="store_true", default=True, help="store cameras as mp4 (default)")
    storage.add_argument("--image", dest="video", action="store_false", help="store cameras as PNG images in the parquet")
    p.add_argument("--codec", default="h264", choices=("h264", "av1"), help="video codec for --video (default h264)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it already holds a dataset")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Build the configuration, simulate, write, print a one-line summary."""

    if args.list_tasks:
        width = max(len(t) for t in TASKS)
        for task, instruction in TASKS.items():
            print(f"{task.ljust(width)}  {instruction}")
        return 0
    if args.out is None:
        raise UserInputError("simulate: expected an output folder OUT, got none; e.g. copper-probe simulate sim_ds/")
    if not 1 <= args.workers <= 64:
        raise UserInputError(f"--workers: expected an integer from 1 to 64, got {args.workers}")
    if args.layout not in _LAYOUTS:
        raise UserInputError(f"unknown layout {args.layout!r}: expected one of {', '.join(_LAYOUTS)}")
    driver, policy_sha = None, None
    if args.policy is not None:
        driver, policy_sha = _policy_driver(args)
    config = SimulateConfig(
        tasks=tuple(args.tasks) if args.tasks is not None else tuple(TASKS),
        episodes_per_task=args.episodes_per_task,
        layout=args.layout,
        seed=args.seed,
        frames=args.frames,
        fps=args.fps,
        image_sizes=tuple(args.image_size),
        masks=args.masks,
        action_noise=args.action_noise,
        blue_size=args.blue_size,
        arm_start=args.arm_start,
        push_mark=args.push_mark,
        finger_width=args.finger_width,
        policy=args.policy,
        policy_sha256=policy_sha,
        policy_episodes_per_task=args.policy_episodes_per_task,
        policy_execute=args.policy_execute,
    )
    summary = write_simulated_dataset(
        args.out, config, video=args.video, codec=args.codec, overwrite=args.overwrite, progress=sys.stderr.isatty(),
        workers=args.workers, driver=driver,
    )
    eps = summary["episodes"]
    line = {"out": str(args.out), "episodes": len(eps),
            "expert_successes": sum(ep.get("expert_success", False) for ep in eps), "seed": args.seed}  # fmt: skip
    if args.policy is not None:
        line["policy_successes"] = sum(ep.get("policy_success", False) for ep in eps)
    print(json.dumps(line))
    return 0


def _policy_driver(args: argparse.Namespace) -> tuple[object, str]:
    """The --policy checkpoint as a driver, checked against the asked layout and image sizes."""
    runner = PolicyRunner(args.policy)
    layout = make_layout(args.layout, {cam: (h, w) for cam, h, w in args.image_size})
    want = [(f"observation.images.{c}", hw) for c, hw in zip(LAYOUT_CAMERAS[args.layout], layout.sizes, strict=True)]
    got = [(v.key, (v.height, v.width)) for v in runner.cfg.views]
    if want != got:
        raise UserInputError(
            f"--policy {args.policy} sees {', '.join(f'{k}={h}x{w}' for k, (h, w) in got)}, but the dataset asked for has "
            f"{', '.join(f'{k}={h}x{w}' for k, (h, w) in want)}; pass the --layout and --image-size it was trained on"
        )
    return PolicyDriver(args.policy, runner), file_sha256(runner.path / "model.safetensors")
