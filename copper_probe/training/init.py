"""``copper-probe init``: a randomly initialised (untrained) toolkit checkpoint.

From a preset (optionally shaped to a LeRobot dataset's cameras and state/action
sizes), with seeded weights and, for the tiny presets, a seeded word-table text
embedding file beside it, so that ``init`` → ``temporal --dataset`` runs without any
downloaded encoder.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import torch

from copper_probe.data.lerobot import open_dataset
from copper_probe.data.sim.scene import TASKS
from copper_probe.errors import UserInputError
from copper_probe.models.checkpoint import write_toolkit
from copper_probe.models.config import get_preset, tiny_preset
from copper_probe.models.policy import CopperPolicy
from copper_probe.models.pretrained import TEXT_EMBEDDINGS_FILE
from copper_probe.training.text import write_word_table

logger = logging.getLogger(__name__)


def lerobot_cameras(dataset: str | Path) -> tuple[list[tuple[str, int, int]], int, int]:
    """(cameras as (key, height, width), action size, state size) from a LeRobot ``meta/info.json``."""
    info_path = Path(dataset) / "meta" / "info.json"
    if not info_path.is_file():
        raise UserInputError(f"{info_path} not found; --dataset must be a LeRobot dataset root (with meta/info.json)")
    try:
        features = json.loads(info_path.read_text(encoding="utf-8"))["features"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise UserInputError(f"{info_path} has no readable 'features' ({exc}); is it a LeRobot dataset?") from None
    cams = []
    for key, feat in features.items():
        if feat.get("dtype") in ("video", "image"):
            names = list(feat.get("names") or ["height", "width", "channels"])
            shape = list(feat["shape"])
            dims = dict(zip(names, shape, strict=False))
            cams.append((key, int(dims.get("height", shape[0])), int(dims.get("width", shape[1]))))
    if not cams or "action" not in features or "observation.state" not in features:
        raise UserInputError(
            f"{info_path} needs image/video features, 'action' and 'observation.state'; found {sorted(features)}"
        )
    return cams, int(features["action"]["shape"][0]), int(features["observation.state"]["shape"][0])


def _nearest_multiple(x: int, m: int) -> int:
    """The multiple of ``m`` nearest to ``x`` (ties up), at least ``m``."""
    return max(m, (x + m // 2) // m * m)


def init_checkpoint(preset: str, out: str | Path, seed: int = 0, dataset: str | Path | None = None,
                    variant: str | None = None, dtype: torch.dtype = torch.float32) -> Path:  # fmt: skip
    """Write a randomly initialised toolkit checkpoint (config marked ``untrained``).

    With ``dataset`` (tiny presets only) the cameras, image sizes (rounded to the
    nearest multiple of 16) and action/state sizes come from the dataset, so the model
    fits the data it is made for; the dataset's path is recorded in the config, so
    the diagnostics find it without ``--dataset``.
    """

    if dataset is not None:
        if not preset.startswith("tiny-"):
            raise UserInputError(f"--dataset sizes a tiny model; preset {preset!r} is a released size (use tiny-*)")
        cams, action_dim, state_dim = lerobot_cameras(dataset)
        # Tiny presets take multiples of 16 (the world encoder's patch); frames are
        # resized to the nearest such size at extraction, as the released presets resize.
        fitted = [(key, _nearest_multiple(h, 16), _nearest_multiple(w, 16)) for key, h, w in cams]
        for (key, h, w), (_, fh, fw) in zip(cams, fitted):
            if (h, w) != (fh, fw):
                logger.info("camera %s is %dx%d: the tiny model takes it at %dx%d", key, h, w, fh, fw)
        cfg = tiny_preset(preset[len("tiny-") :], fitted, action_dim, state_dim)
        cfg = cfg.replace(dataset_path=str(Path(dataset).resolve()))
    else:
        cfg = get_preset(preset)
    if variant is not None:
        cfg = cfg.with_variant(variant)
    cfg = cfg.replace(untrained=True, init_seed=int(seed))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = CopperPolicy(cfg)
    tensors = {k: v.to(dtype) if v.is_floating_point() else v for k, v in model.state_dict().items()}
    out = write_toolkit(out, cfg, tensors)
    if preset.startswith("tiny-"):
        # A tiny model has no umT5 to run: write seeded word-table instruction embeddings beside it
        # (the dataset's instructions, else the simulated tasks'), so extraction works at once.
        write_word_table(Path(out) / TEXT_EMBEDDINGS_FILE, _instructions(dataset), cfg.text_max_tokens, cfg.text_dim,
                         seed=int(seed))  # fmt: skip
    logger.info("wrote untrained %s checkpoint (seed %d) to %s", cfg.preset, seed, out)
    return out


def _instructions(dataset: str | Path | None) -> list[str]:
    """The distinct instructions of a dataset (sorted), or of the simulated tasks without one."""
    if dataset is None:
        return sorted(TASKS.values())

    try:
        tasks = sorted({e.task for e in open_dataset(dataset).episodes})
    except UserInputError as exc:
        logger.warning("the instructions of %s cannot be read (%s); the text embeddings cover the simulated tasks",
                       dataset, exc)  # fmt: skip
        return sorted(TASKS.values())
    return tasks or sorted(TASKS.values())
