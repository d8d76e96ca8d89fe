"""Deterministic episode-level splits (PROTOCOL.md sections 4 and 8).

Split j draws from a generator seeded with ``seed + j``. Within each task (tasks
sorted; no tasks = one task) the sorted episode ids are shuffled and the first
max(1, round(test_fraction · n_task)) go to the test side when the task has at
least two episodes; a one-episode task stays in training. No episode is ever on
both sides, and file order never changes a split.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import torch

from copper_probe.errors import UserInputError


@dataclasses.dataclass(frozen=True)
class Split:
    """One train/test partition of episode ids (both sorted)."""

    index: int
    seed: int
    train: tuple[int, ...]
    test: tuple[int, ...]


def _round_half_up(x: float) -> int:
    # Python's round() is banker's rounding; the protocol means the usual rounding.
    return int(math.floor(x + 0.5))


def episode_tasks(episode: torch.Tensor, task: torch.Tensor | None) -> dict[int, int]:
    """Episode id -> task id (0 for all when tasks are unknown).

    Raises:
        UserInputError: if an episode's rows disagree on its task.
    """
    if task is None:
        return {int(e): 0 for e in torch.unique(episode).tolist()}
    out: dict[int, int] = {}
    for ep in torch.unique(episode).tolist():
        ts = torch.unique(task[episode == ep]).tolist()
        if len(ts) != 1:
            raise UserInputError(f"episode {ep} has rows of several tasks {ts}; one task per episode")
        out[int(ep)] = int(ts[0])
    return out


def episode_splits(
    tasks_of: Mapping[int, int],
    n_splits: int = 5,
    test_fraction: float = 0.2,
    seed: int = 0,
) -> list[Split]:
    """The ``n_splits`` deterministic splits of the episodes in ``tasks_of``.

    Args:
        tasks_of: episode id -> task id.
        n_splits: number of splits (>= 1).
        test_fraction: share of each task's episodes held out, in (0, 1).
        seed: base seed; split j uses ``seed + j``.

    Raises:
        UserInputError: bad arguments, or fewer than 1 test / 2 training episodes.
    """
    if n_splits < 1:
        raise UserInputError.setting("splits", "n_splits", n_splits, "an integer >= 1")
    if not 0.0 < test_fraction < 1.0:
        raise UserInputError.setting("splits", "test_fraction", test_fraction, "a share in (0, 1)")
    by_task: dict[int, list[int]] = {}
    for ep, t in tasks_of.items():
        by_task.setdefault(int(t), []).append(int(ep))
    splits = []
    for j in range(n_splits):
        gen = torch.Generator().manual_seed(seed + j)
        test: list[int] = []
        for t in sorted(by_task):
            eps = sorted(by_task[t])
            if len(eps) < 2:
                continue
            n_test = max(1, _round_half_up(test_fraction * len(eps)))
            perm = torch.randperm(len(eps), generator=gen).tolist()
            test.extend(eps[i] for i in perm[:n_test])
        test_set = set(test)
        train = sorted(e for e in tasks_of if e not in test_set)
        if len(test_set) < 1 or len(train) < 2:
            raise UserInputError(
                f"{len(tasks_of)} episodes cannot be split into >= 2 training and >= 1 test episodes "
                f"(got {len(train)} / {len(test_set)}); the probes and geometry need at least 3 episodes, "
                "and a task needs 2 to contribute a test episode"
            )
        splits.append(Split(index=j, seed=seed + j, train=tuple(train), test=tuple(sorted(test_set))))
    return splits


def grouped_folds(episodes: Sequence[int], n_folds: int, seed: int) -> list[tuple[int, ...]]:
    """Partition ``episodes`` into ``min(n_folds, len)`` folds for grouped cross-validation.

    The sorted ids are shuffled with a generator seeded by ``seed`` and dealt round-robin.
    """
    eps = sorted(int(e) for e in episodes)
    k = min(n_folds, len(eps))
    if k < 2:
        raise UserInputError(
            f"grouped cross-validation needs >= 2 training episodes, got {len(eps)}; use more episodes"
        )
    perm = torch.randperm(len(eps), generator=torch.Generator().manual_seed(seed)).tolist()
    folds: list[list[int]] = [[] for _ in range(k)]
    for i, p in enumerate(perm):
        folds[i % k].append(eps[p])
    return [tuple(sorted(f)) for f in folds]
