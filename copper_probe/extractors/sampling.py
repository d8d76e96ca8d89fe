"""Which episodes and frames an extraction records (PROTOCOL.md sections 2, 3 and 7).

Several datasets may be read at once (LIBERO's four suites, one RoboTwin dataset per
task). Episodes and tasks get the global ids of :mod:`copper_probe.io.episode_ids`.

Per chosen episode:

* recorded frames: every ``stride``-th frame from 0 (``stride = 1``: every frame), the
  rows the temporal analysis reads as they are;
* sampled frames: ``frames_per_episode`` uniformly spaced *valid* recorded frames,
  valid meaning the next recorded frame exists and a full action chunk
  a_{t:t+H-1} exists; each gets the five perturbations and its action chunk;
* attention frames: ``attention_frames`` evenly spaced recorded frames (the six steps
  of the attention figures), whose final read-block attention is kept.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from copper_probe.data.episodes import select_episodes
from copper_probe.errors import UserInputError
from copper_probe.io.episode_ids import EPISODE_ID_STRIDE, join_episode_id

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SamplingConfig:
    """How episodes and frames are chosen; the defaults are the paper's."""

    episodes_per_task: int | None = None  # episodes drawn per task (None: every episode)
    seed: int = 0  # seed of the per-task episode draw
    tasks: tuple[str, ...] | None = None  # task indices or exact texts to keep (None: all)
    stride: int = 1  # record every stride-th frame (1: every frame; RoboTwin's figures use 4)
    frames_per_episode: int = 16  # uniformly spaced valid frames per episode for geometry and probes
    attention_frames: int = 6  # evenly spaced frames per episode whose read attention is kept (0: none)
    max_episodes: int | None = None  # keep only the first this many chosen episodes per dataset (None: all)

    def __post_init__(self) -> None:
        if self.episodes_per_task is not None and self.episodes_per_task < 1:
            raise UserInputError(
                f"episodes per task must be >= 1, got {self.episodes_per_task}; pass --episodes-per-task N or omit it"
            )
        if self.seed < 0:
            raise UserInputError(f"the sampling seed must be >= 0, got {self.seed}")
        if self.stride < 1:
            raise UserInputError(f"--stride must be >= 1 (1 records every frame), got {self.stride}")
        if self.frames_per_episode < 1:
            raise UserInputError(f"--frames-per-episode must be >= 1, got {self.frames_per_episode}")
        if self.attention_frames < 0:
            raise UserInputError(f"--attention-frames must be >= 0 (0 keeps no attention), got {self.attention_frames}")
        if self.max_episodes is not None and self.max_episodes < 1:
            raise UserInputError(f"--max-episodes must be >= 1, got {self.max_episodes}")

    def record(self) -> dict[str, Any]:
        """JSON-able settings."""
        out = dataclasses.asdict(self)
        out["tasks"] = list(self.tasks) if self.tasks is not None else None
        return out


@dataclass(frozen=True)
class EpisodePlan:
    """The frames one episode contributes."""

    dataset: int  # index of the dataset in the extraction's --dataset list
    episode_index: int  # the dataset's own episode id
    episode_id: int  # global id: dataset * EPISODE_ID_STRIDE + episode_index
    task_id: int  # global task id: dataset * EPISODE_ID_STRIDE + task_index
    instruction: str  # the task text
    length: int  # frames in the episode
    frames: tuple[int, ...]  # recorded frame ids, ascending
    sampled: tuple[int, ...]  # sampled valid frame ids (a subset of frames)
    attention: tuple[int, ...]  # frames whose read attention is kept (a subset of frames)

    def record(self) -> dict[str, Any]:
        """JSON-able summary (no frame lists: they follow from the settings)."""
        return {
            "id": self.episode_id,
            "dataset": self.dataset,
            "episode": self.episode_index,
            "task": self.task_id,
            "instruction": self.instruction,
            "length": self.length,
            "frames": len(self.frames),
            "sampled": list(self.sampled),
        }


def evenly_spaced(items: Sequence[int], n: int) -> tuple[int, ...]:
    """``n`` items at ``numpy.round(linspace(0, len - 1, n))`` positions (half to even; all items when fewer)."""
    if n <= 0 or not items:
        return ()
    if len(items) <= n:
        return tuple(items)
    positions = np.round(np.linspace(0, len(items) - 1, n)).astype(np.int64)
    return tuple(int(items[i]) for i in positions)


def plan_episode(dataset: int, episode_index: int, task_index: int, instruction: str, length: int,
                 horizon: int, cfg: SamplingConfig) -> EpisodePlan:  # fmt: skip
    """Recorded, sampled and attention frames of one episode.

    Raises:
        UserInputError: the episode has no valid frame (too short for the action chunk).
    """
    frames = tuple(range(0, length, cfg.stride))
    last_start = length - max(horizon, 1)
    valid = [t for t in frames if t + cfg.stride <= length - 1 and t <= last_start]
    if not valid:
        raise UserInputError(
            f"dataset {dataset} episode {episode_index} has {length} frames, too few for one valid frame "
            f"(needs the next recorded frame at +{cfg.stride} and an action chunk of {horizon}); "
            f"drop the episode or use a checkpoint with a shorter horizon"
        )
    sampled = evenly_spaced(valid, cfg.frames_per_episode)
    if len(sampled) < cfg.frames_per_episode:
        logger.warning(
            "dataset %d episode %d has only %d valid frames, fewer than --frames-per-episode %d; all are used",
            dataset, episode_index, len(sampled), cfg.frames_per_episode,
        )  # fmt: skip
    return EpisodePlan(
        dataset=dataset,
        episode_index=episode_index,
        episode_id=join_episode_id(dataset, episode_index),
        task_id=join_episode_id(dataset, task_index),
        instruction=instruction,
        length=length,
        frames=frames,
        sampled=sampled,
        attention=evenly_spaced(frames, cfg.attention_frames),
    )


def plan_datasets(datasets: Sequence[Any], horizon: int, cfg: SamplingConfig) -> tuple[list[EpisodePlan], list[dict]]:
    """Plans of every chosen episode of every dataset, in (dataset, task, episode) order.

    Args:
        datasets: opened ``LeRobotDataset`` objects, in --dataset order.
        horizon: action-chunk length H the sampled frames need.

    Returns:
        (plans, one JSON-able selection record per dataset).
    """

    if len(datasets) >= EPISODE_ID_STRIDE:
        raise UserInputError(f"at most {EPISODE_ID_STRIDE - 1} datasets at once, got {len(datasets)}")
    plans: list[EpisodePlan] = []
    records = []
    for d, ds in enumerate(datasets):
        infos = list(ds.episodes)
        big = [e.episode_index for e in infos if e.episode_index >= EPISODE_ID_STRIDE]
        if big:
            raise UserInputError(f"{ds.root}: episode index {big[0]} is >= {EPISODE_ID_STRIDE}, which global ids cannot hold")
        per_task = cfg.episodes_per_task
        if per_task is None:
            chosen_tasks = None
            if cfg.tasks is not None:
                chosen_tasks = set(select_episodes(infos, per_task=1, seed=cfg.seed, tasks=cfg.tasks).tasks)
            ids = sorted(e.episode_index for e in infos if chosen_tasks is None or e.task_index in chosen_tasks)
            by_id = {e.episode_index: e for e in infos}
            chosen = sorted(ids, key=lambda i: (by_id[i].task_index, i))
            record = {"per_task": None, "seed": cfg.seed, "episodes": chosen}
        else:
            sel = select_episodes(infos, per_task=per_task, seed=cfg.seed, tasks=cfg.tasks)
            chosen = list(sel.episodes)
            record = sel.record()
        if cfg.max_episodes is not None:
            chosen = chosen[: cfg.max_episodes]
            record["max_episodes"] = cfg.max_episodes
        record["path"] = str(ds.root)
        records.append(record)
        for idx in chosen:
            info = ds.episode(idx)
            plans.append(plan_episode(d, idx, info.task_index, info.task, info.length, horizon, cfg))
    if not plans:
        raise UserInputError("no episode was chosen; check --tasks and --episodes-per-task")
    return plans, records


def shard_groups(plans: Sequence[EpisodePlan], episodes_per_shard: int) -> list[list[EpisodePlan]]:
    """Consecutive groups of whole episodes, one per shard."""
    if episodes_per_shard < 1:
        raise UserInputError(f"--episodes-per-shard must be >= 1, got {episodes_per_shard}")
    return [list(plans[i : i + episodes_per_shard]) for i in range(0, len(plans), episodes_per_shard)]
