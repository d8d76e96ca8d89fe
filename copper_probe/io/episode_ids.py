"""The global episode and task ids of an export.

Several datasets may be read at once (LIBERO's four suites, one RoboTwin dataset per
task). An export keys an episode by (dataset index, the dataset's episode index) and
stores the global id ``dataset_index * EPISODE_ID_STRIDE + episode_index``; a task gets
``dataset_index * EPISODE_ID_STRIDE + task_index``. Every id is a non-negative integer
that a reader splits back without a lookup table.
"""

from __future__ import annotations

# Global episode id = dataset index * this + the dataset's own episode index.
EPISODE_ID_STRIDE = 1_000_000


def join_episode_id(dataset: int, index: int) -> int:
    """The global id of episode (or task) ``index`` of dataset ``dataset``."""
    return int(dataset) * EPISODE_ID_STRIDE + int(index)


def split_episode_id(episode: int) -> tuple[int, int]:
    """(dataset index, the dataset's episode index) of a global episode (or task) id."""
    return int(episode) // EPISODE_ID_STRIDE, int(episode) % EPISODE_ID_STRIDE
