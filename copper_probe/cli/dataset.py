"""``copper-probe dataset DS [--json]``: what a LeRobot dataset holds."""

from __future__ import annotations

import argparse
from typing import Any

from copper_probe.cli.output import STDOUT, add_json_flag, emit
from copper_probe.data.lerobot import open_dataset


def describe(root: str) -> dict[str, Any]:
    """A JSON-able summary of the dataset at ``root``: version, fps, tasks, cameras, episodes, shapes."""

    ds = open_dataset(root)
    return {
        "root": str(ds.root),
        "version": ds.version,
        "fps": ds.fps,
        "robot_type": ds.robot_type,
        "total_frames": sum(e.length for e in ds.episodes),
        "tasks": [{"task_index": i, "task": t} for i, t in sorted(ds.tasks.items())],
        "cameras": [
            {
                "key": c.key,
                "height": c.height,
                "width": c.width,
                "channels": c.channels,
                "storage": c.storage,
                "codec": c.codec,
            }
            for c in ds.cameras.values()
        ],
        "state": {"key": ds.state_key, "shape": list(ds.state_shape)} if ds.state_key else None,
        "action": {"key": ds.action_key, "shape": list(ds.action_shape)} if ds.action_key else None,
        "episodes": [
            {"episode_index": e.episode_index, "length": e.length, "task": e.task, "task_index": e.task_index}
            for e in ds.episodes
        ],
    }


def _text(summary: dict[str, Any]) -> str:
    lines = [
        f"dataset   {summary['root']}",
        f"format    LeRobot {summary['version']}, {summary['fps']:g} fps, robot {summary['robot_type'] or 'unnamed'}",
        f"episodes  {len(summary['episodes'])} ({summary['total_frames']} frames)",
    ]
    for name in ("state", "action"):
        entry = summary[name]
        lines.append(f"{name:<9} {entry['key']} {tuple(entry['shape'])}" if entry else f"{name:<9} none")
    lines.append(f"tasks     {len(summary['tasks'])}")
    lines += [f"  [{t['task_index']}] {t['task']}" for t in summary["tasks"]]
    lines.append(f"cameras   {len(summary['cameras'])}")
    for c in summary["cameras"]:
        storage = f"video {c['codec']}" if c["storage"] == "video" else "image"
        lines.append(f"  {c['key']}  {c['height']}x{c['width']}x{c['channels']}  {storage}")
    lines.append("episode  length  task")
    lines += [
        f"  {e['episode_index']:>6}  {e['length']:>6}  [{e['task_index']}] {e['task']}" for e in summary["episodes"]
    ]
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    summary = describe(args.dataset)
    return emit(summary, None if args.json == STDOUT else _text(summary), args)


def register(subparsers: Any) -> None:
    """Add the ``dataset`` subcommand."""
    p = subparsers.add_parser(
        "dataset",
        help="show what a LeRobot dataset holds",
        description=(
            "Print a LeRobot (v2.1 or v3.0) dataset's format version, fps, tasks, cameras, "
            "state/action shapes and episodes."
        ),
    )
    p.add_argument("dataset", metavar="DS", help="dataset folder (the one holding meta/info.json)")
    add_json_flag(p, "the summary (keys version, fps, tasks, cameras, episodes, ...)")
    p.set_defaults(func=_run)
