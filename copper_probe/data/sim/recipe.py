"""A simulated dataset named by how to make it, not by where it lies.

Trained checkpoints record their training dataset as a *recipe* (the ``simulate``
settings from the dataset's ``simulation.json``, and the command line that gives
them) and a *content fingerprint*: SHA-256 over the sorted relative paths, sizes
and SHA-256 of every file under ``meta/``, ``data/`` and ``videos/``. The masks and
``simulation.json`` are left out (masks do not change the episodes; the summary
records the toolkit version). Simulation is deterministic, so the recipe remakes
the same files and the fingerprint proves it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shlex
from pathlib import Path
from typing import Any

from copper_probe.data.sim.env import ARM_START_DEFAULT
from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset
from copper_probe.data.sim.scene import BLUE_SIZE_DEFAULT, FINGER_WIDTH_DEFAULT
from copper_probe.errors import UserInputError
from copper_probe.io.features import file_sha256

logger = logging.getLogger(__name__)

FINGERPRINTED = ("meta", "data", "videos")
SIMULATION_FILE = "simulation.json"


def dataset_fingerprint(root: str | Path) -> str:
    """Hex SHA-256 over (relative path, size, content SHA-256) of the dataset's files."""

    root = Path(root)
    h = hashlib.sha256()
    for top in FINGERPRINTED:
        base = root / top
        if not base.is_dir():
            continue
        for path in sorted(p for p in base.rglob("*") if p.is_file()):
            rel = path.relative_to(root).as_posix()
            h.update(f"{rel}\0{path.stat().st_size}\0{file_sha256(path)}\n".encode())
    return h.hexdigest()


def world_flags(config: dict[str, Any] | None) -> list[str]:
    """The ``simulate`` flags of a recorded config's world settings, each only where it differs from its default."""
    config = config or {}
    args: list[str] = []
    if config.get("blue_size", BLUE_SIZE_DEFAULT) != BLUE_SIZE_DEFAULT:
        args += ["--blue-size", repr(float(config["blue_size"]))]
    if config.get("arm_start", ARM_START_DEFAULT) != ARM_START_DEFAULT:
        args += ["--arm-start", str(config["arm_start"])]
    if config.get("push_mark"):
        args.append("--push-mark")
    if config.get("finger_width", FINGER_WIDTH_DEFAULT) != FINGER_WIDTH_DEFAULT:
        args += ["--finger-width", repr(float(config["finger_width"]))]
    return args


def simulate_command(config: dict[str, Any], storage: dict[str, Any], out: str = "train_ds") -> str:
    """The ``copper-probe simulate`` command line that makes a dataset with these settings."""
    args = ["copper-probe", "simulate", out, "--tasks", *config["tasks"],
            "--episodes-per-task", str(config["episodes_per_task"]), "--layout", str(config["layout"]),
            "--seed", str(config["seed"]), "--frames", str(config["frames"]), "--fps", str(config["fps"])]  # fmt: skip
    for cam, h, w in config.get("image_sizes") or ():
        args += ["--image-size", f"{cam}={h}x{w}"]
    if config.get("masks"):
        args.append("--masks")
    if config.get("action_noise"):
        args += ["--action-noise", repr(float(config["action_noise"]))]
    args += world_flags(config)
    if config.get("policy_episodes_per_task"):
        args += ["--policy", str(config["policy"]), "--policy-episodes-per-task", str(config["policy_episodes_per_task"]),
                 "--policy-execute", str(config.get("policy_execute", 8))]  # fmt: skip
    if storage.get("video"):
        args += ["--video", "--codec", str(storage.get("codec") or "h264")]
    else:
        args.append("--image")
    return shlex.join(args)


def dataset_record(root: str | Path) -> dict[str, Any]:
    """``{"recipe": {...} | None, "fingerprint": hex}`` for a dataset folder (no path)."""
    root = Path(root)
    recipe = None
    sim = root / SIMULATION_FILE
    if sim.is_file():
        summary = json.loads(sim.read_text(encoding="utf-8"))
        config, storage = summary["config"], summary["storage"]
        recipe = {"simulate": config, "storage": storage, "command": simulate_command(config, storage)}
    return {"recipe": recipe, "fingerprint": dataset_fingerprint(root)}


def regenerate(record: dict[str, Any], out: str | Path, *, workers: int = 1, progress: bool = False) -> Path:
    """Remake a recorded simulated dataset in ``out`` and check its fingerprint."""

    recipe = record.get("recipe")
    if not recipe:
        raise UserInputError(
            "the checkpoint's training dataset was not simulated, so it cannot be remade; pass --dataset DS"
        )
    cfg = dict(recipe["simulate"])
    cfg["tasks"] = tuple(cfg["tasks"])
    cfg["image_sizes"] = tuple(tuple(x) for x in cfg.get("image_sizes") or ())
    storage = recipe["storage"]
    out = Path(out)
    write_simulated_dataset(out, SimulateConfig(**cfg), video=bool(storage.get("video")),
                            codec=storage.get("codec") or "h264", overwrite=True, progress=progress,
                            workers=workers)  # fmt: skip
    got = dataset_fingerprint(out)
    if got != record.get("fingerprint"):
        raise UserInputError(
            f"the remade training dataset in {out} has fingerprint {got[:12]}, the checkpoint recorded "
            f"{str(record.get('fingerprint'))[:12]} (another toolkit or library version writes other bytes); "
            f"pass the original dataset with --dataset DS, or make it with: {recipe['command']}"
        )
    logger.info("remade the training dataset in %s (fingerprint %s)", out, got[:12])
    return out
