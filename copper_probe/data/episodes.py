"""Choosing episodes: n per task from chosen tasks with one fixed seed.

:func:`select_episodes` draws as the paper does (e.g. 25 from each of four RoboTwin
tasks) and returns a JSON-able record of the draw. Which camera feeds which view is
:mod:`copper_probe.data.cameras`; how frames are prepared for a checkpoint is
:mod:`copper_probe.models.processor`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from copper_probe.data.lerobot import EpisodeInfo
from copper_probe.errors import UserInputError

logger = logging.getLogger(__name__)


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


