"""Choosing episodes and preparing their frames for a checkpoint.

* :func:`select_episodes`: n episodes per task from chosen tasks with one fixed seed,
  as the paper draws them (e.g. 25 from each of four RoboTwin tasks), with a
  JSON-able record of the draw.
* :func:`map_cameras`: dataset camera keys in a checkpoint's view order.
* :func:`preprocess_views` and :func:`vjepa_clip`: the image preprocessing of
  REFERENCE.md section 4 (resize with antialias, [-1, 1] scaling, the LIBERO
  two-frame V-JEPA clip). Dataset frames are used as stored: the 180° rotation and
  centre crop of the release's evaluation apply to simulator renders, not here.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from copper_probe.data.lerobot import EpisodeInfo
from copper_probe.errors import UserInputError

logger = logging.getLogger(__name__)

# Camera order of each released preset (REFERENCE.md section 2), as key suffixes.
VIEW_PRESETS: dict[str, tuple[str, ...]] = {
    "libero": ("images.image", "images.wrist_image"),
    "robotwin": ("cam_high", "cam_left_wrist", "cam_right_wrist"),
    "realrobot": ("front", "right", "left"),
}

# Per-view model input sizes (H, W) of each preset (REFERENCE.md section 2).
VIEW_SIZES: dict[str, tuple[tuple[int, int], ...]] = {
    "libero": ((224, 224), (224, 224)),
    "robotwin": ((256, 320), (128, 160), (128, 160)),
    "realrobot": ((256, 320), (128, 160), (128, 160)),
}

# The generator behind every draw; recorded so a reader can redo it.
SELECTION_RNG = "numpy.random.default_rng(seed).permutation"


@dataclass(frozen=True)
class EpisodeSelection:
    """The outcome of :func:`select_episodes`."""

    episodes: tuple[int, ...]  # chosen episode ids, ordered by (task index, episode id)
    tasks: tuple[int, ...]  # the task indices drawn from, ascending
    per_task: int  # episodes drawn from each task
    seed: int  # seed of the draw

    def record(self, task_names: dict[int, str] | None = None) -> dict[str, Any]:
        """A JSON-able account of the draw: seed, generator, tasks and episodes."""
        return {
            "seed": self.seed,
            "rng": SELECTION_RNG,
            "per_task": self.per_task,
            "tasks": [
                {"task_index": t, **({"task": task_names[t]} if task_names and t in task_names else {})}
                for t in self.tasks
            ],
            "episodes": list(self.episodes),
        }


def _resolve_task(task: int | str, known: dict[int, str]) -> int:
    if isinstance(task, (int, np.integer)) and not isinstance(task, bool):
        if int(task) in known:
            return int(task)
    elif isinstance(task, str):
        matches = [i for i, text in known.items() if text == task]
        if matches:
            return matches[0]
        if task.isdigit() and int(task) in known:
            return int(task)
    listing = "; ".join(f"{i}: {t}" for i, t in sorted(known.items()))
    raise UserInputError(f"task {task!r} is not in the dataset (tasks: {listing}); give a task index or its exact text")


def select_episodes(
    episodes: Sequence[EpisodeInfo],
    *,
    per_task: int,
    seed: int,
    tasks: Sequence[int | str] | None = None,
) -> EpisodeSelection:
    """Draw ``per_task`` episodes from each chosen task with one seeded generator.

    An episode belongs to its first task. Tasks are visited in ascending index order
    and each task's episode ids are sorted before the shuffle, so the order in which
    the files list episodes never changes the draw. ``tasks`` takes indices or exact
    texts; None means every task that has an episode.
    """
    if isinstance(per_task, bool) or not isinstance(per_task, (int, np.integer)) or per_task < 1:
        raise UserInputError(f"expected per_task to be a whole number >= 1, got {per_task!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise UserInputError(f"expected seed to be a whole number >= 0, got {seed!r}")
    if not episodes:
        raise UserInputError("cannot select episodes from a dataset without episodes; check the dataset path")
    by_task: dict[int, list[int]] = {}
    known: dict[int, str] = {}
    for episode in episodes:
        by_task.setdefault(episode.task_index, []).append(episode.episode_index)
        known.setdefault(episode.task_index, episode.task)
    chosen = sorted(by_task) if tasks is None else sorted({_resolve_task(t, known) for t in tasks})
    rng = np.random.default_rng(int(seed))
    picked: list[int] = []
    for task in chosen:
        ids = sorted(by_task[task])
        if len(ids) < per_task:
            raise UserInputError(
                f"task {task} ({known[task]!r}) has {len(ids)} episodes, fewer than the {per_task} asked for; "
                "lower per_task or drop the task"
            )
        order = rng.permutation(len(ids))
        picked.extend(sorted(ids[i] for i in order[:per_task]))
    logger.info("selected %d episodes from %d tasks with seed %d", len(picked), len(chosen), seed)
    return EpisodeSelection(tuple(picked), tuple(chosen), int(per_task), int(seed))


def map_cameras(available: Sequence[str], views: Sequence[str]) -> list[str]:
    """The dataset camera key for each view name, in the order of ``views``.

    A view matches a key that equals it or ends with ``"." + view`` (so ``image``
    matches ``observation.images.image`` but not ``observation.images.wrist_image``).
    """
    listing = ", ".join(available) if available else "none"
    keys: list[str] = []
    for view in views:
        if view in available:
            keys.append(view)
            continue
        matches = [k for k in available if k.endswith("." + view)]
        if not matches:
            raise UserInputError(
                f"camera {view!r} is not in the dataset (cameras: {listing}); give one of those keys or a suffix of one"
            )
        if len(matches) > 1:
            raise UserInputError(f"camera {view!r} matches several cameras ({', '.join(matches)}); give the full key")
        keys.append(matches[0])
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        raise UserInputError(
            f"camera {repeated[0]!r} is given for two views ({', '.join(views)}); name each camera once"
        )
    return keys


def preset_cameras(available: Sequence[str], preset: str) -> list[str]:
    """The dataset camera keys in the view order of a released preset (``libero``, ``robotwin``, ``realrobot``)."""
    if preset not in VIEW_PRESETS:
        raise UserInputError(f"unknown preset {preset!r}; expected one of {', '.join(VIEW_PRESETS)}")
    return map_cameras(available, VIEW_PRESETS[preset])


def to_model_range(images: Any) -> Any:
    """uint8 images [..., H, W, 3] as float32 [..., 3, H, W] in [-1, 1] (x·2/255 − 1)."""
    import torch

    tensor = torch.as_tensor(np.asarray(images)) if not isinstance(images, torch.Tensor) else images
    if tensor.dtype != torch.uint8 or tensor.ndim < 3 or tensor.shape[-1] != 3:
        raise UserInputError(
            f"expected uint8 images [..., H, W, 3], got {tensor.dtype} {tuple(tensor.shape)}; "
            "pass frames as the reader returns them"
        )
    return tensor.movedim(-1, -3).to(torch.float32) * (2.0 / 255.0) - 1.0  # (..., 3, H, W)


def resize_views(images: Any, size: tuple[int, int], mode: Literal["direct", "center_crop"] = "direct") -> Any:
    """Resize float images [N, 3, H, W] to [N, 3, h, w]: bilinear, antialias, align_corners off.

    ``direct`` stretches to (h, w); ``center_crop`` first cuts the largest centred
    region with the target's aspect ratio.
    """
    import torch
    import torch.nn.functional as F

    if (
        not isinstance(images, torch.Tensor)
        or images.ndim != 4
        or images.shape[1] != 3
        or not images.is_floating_point()
    ):
        raise UserInputError(
            "expected float images [N, 3, H, W], "
            f"got {getattr(images, 'dtype', type(images))} {tuple(getattr(images, 'shape', ()))}"
        )
    h, w = (int(s) for s in size)
    if h < 1 or w < 1:
        raise UserInputError(f"expected a target size of positive (H, W), got {size}")
    if mode == "center_crop":
        H, W = images.shape[-2:]
        # The largest centred crop whose aspect ratio is h:w.
        crop_h, crop_w = (H, round(H * w / h)) if H * w <= W * h else (round(W * h / w), W)
        top, left = (H - crop_h) // 2, (W - crop_w) // 2
        images = images[..., top : top + crop_h, left : left + crop_w]
    elif mode != "direct":
        raise UserInputError(f"unknown resize mode {mode!r}; expected 'direct' or 'center_crop'")
    if tuple(images.shape[-2:]) == (h, w):
        return images
    return F.interpolate(images, size=(h, w), mode="bilinear", antialias=True, align_corners=False)


def preprocess_views(
    frames: dict[str, np.ndarray],
    cameras: Sequence[str],
    sizes: Sequence[tuple[int, int]],
    mode: Literal["direct", "center_crop"] = "direct",
) -> list[Any]:
    """Model inputs for each view: frames {key: uint8 [n, H, W, 3]} -> list of float32 [n, 3, h, w] in [-1, 1]."""
    if len(cameras) != len(sizes):
        raise UserInputError(f"expected one size per camera, got {len(cameras)} cameras and {len(sizes)} sizes")
    missing = [c for c in cameras if c not in frames]
    if missing:
        raise UserInputError(
            f"camera {missing[0]!r} has no frames (decoded: {', '.join(frames)}); decode it with frames(cameras=...)"
        )
    return [resize_views(to_model_range(frames[c]), size, mode) for c, size in zip(cameras, sizes, strict=True)]


def vjepa_clip_frame_ids(frame_ids: Sequence[int]) -> list[tuple[int, int]]:
    """(previous, current) frame ids of each LIBERO V-JEPA clip; at frame 0 the current frame twice."""
    bad = [t for t in frame_ids if int(t) < 0]
    if bad:
        raise UserInputError(f"expected frame ids >= 0, got {bad[0]}")
    return [(max(int(t) - 1, 0), int(t)) for t in frame_ids]


def vjepa_clip(previous: Any, current: Any) -> Any:
    """Stack two frames [B, 3, H, W] into a V-JEPA clip [B, 3, 2, H, W] (previous first)."""
    import torch

    if previous.shape != current.shape or previous.ndim != 4:
        raise UserInputError(
            f"expected two [B, 3, H, W] batches of one shape, got {tuple(previous.shape)} and {tuple(current.shape)}"
        )
    return torch.stack([previous, current], dim=2)  # (B, 3, T=2, H, W)
