"""Episode and frame sampling of extraction (PROTOCOL.md sections 2, 3 and 7)."""

from __future__ import annotations

import pytest

from copper_probe.data.lerobot import EpisodeInfo
from copper_probe.errors import UserInputError
from copper_probe.extractors.pipeline import (
    CLEAN,
    Ranks,
    episode_items,
    fingerprint_hash,
)
from copper_probe.extractors.sampling import (
    EPISODE_ID_STRIDE,
    SamplingConfig,
    evenly_spaced,
    plan_datasets,
    plan_episode,
    shard_groups,
)


class _FakeDataset:
    """Only the metadata plan_datasets reads: episodes, episode(i), root."""

    def __init__(self, lengths_by_task: dict[int, list[int]], root: str = "ds") -> None:
        self.root = root
        self.episodes = []
        i = 0
        for task, lengths in lengths_by_task.items():
            for n in lengths:
                self.episodes.append(EpisodeInfo(i, n, (task,), (f"task {task}",)))
                i += 1

    def episode(self, i: int) -> EpisodeInfo:
        return self.episodes[i]


def test_evenly_spaced_matches_rounded_linspace():
    assert evenly_spaced(list(range(9)), 4) == (0, 3, 5, 8)
    assert evenly_spaced([2, 4, 6], 5) == (2, 4, 6)
    assert evenly_spaced([], 3) == ()
    assert evenly_spaced([1, 2], 0) == ()


def test_plan_episode_valid_frames_need_next_frame_and_full_chunk():
    plan = plan_episode(1, 7, 2, "stack", 40, 32, SamplingConfig(frames_per_episode=16, attention_frames=6))
    assert plan.frames == tuple(range(40))
    # valid t: t + 1 <= 39 and t <= 40 - 32 = 8, so 9 valid frames, all used.
    assert plan.sampled == tuple(range(9))
    assert plan.attention == (0, 8, 16, 23, 31, 39)
    assert plan.episode_id == EPISODE_ID_STRIDE + 7 and plan.task_id == EPISODE_ID_STRIDE + 2
    strided = plan_episode(0, 0, 0, "x", 41, 1, SamplingConfig(stride=4, frames_per_episode=3, attention_frames=0))
    assert strided.frames == tuple(range(0, 41, 4))
    # The next recorded frame must exist, so 40 is not valid; 10 valid frames, positions
    # round(linspace(0, 9, 3)) = (0, 4, 9) with numpy's half-to-even rounding.
    assert strided.sampled == (0, 16, 36)
    assert strided.attention == ()
    with pytest.raises(UserInputError, match="has 31 frames, too few for one valid frame"):
        plan_episode(0, 3, 0, "x", 31, 32, SamplingConfig())


def test_plan_datasets_draws_per_task_with_a_seed_and_keys_by_dataset():
    a = _FakeDataset({0: [40] * 5, 1: [40] * 5}, "a")
    b = _FakeDataset({0: [40] * 3}, "b")
    cfg = SamplingConfig(episodes_per_task=2, seed=3)
    plans, records = plan_datasets([a, b], 8, cfg)
    again, _ = plan_datasets([a, b], 8, cfg)
    assert [p.episode_id for p in plans] == [p.episode_id for p in again]
    assert len(plans) == 2 + 2 + 2
    assert {p.dataset for p in plans} == {0, 1}
    assert all(p.episode_id // EPISODE_ID_STRIDE == p.dataset for p in plans)
    assert records[0]["seed"] == 3 and records[1]["path"] == "b"
    every, _ = plan_datasets([a], 8, SamplingConfig(tasks=("task 1",)))
    assert [p.episode_index for p in every] == [5, 6, 7, 8, 9]
    capped, rec = plan_datasets([a], 8, SamplingConfig(max_episodes=3))
    assert len(capped) == 3 and rec[0]["max_episodes"] == 3
    with pytest.raises(UserInputError, match="fewer than the 4 asked for"):
        plan_datasets([b], 8, SamplingConfig(episodes_per_task=4))


def test_items_shards_and_ranks():
    plan = plan_episode(0, 0, 0, "x", 12, 4, SamplingConfig(frames_per_episode=2, attention_frames=2))
    items = episode_items(plan, 5)
    assert [it.frame for it in items if it.kind == CLEAN] == list(range(12))
    assert [(it.frame, it.kind) for it in items if it.kind != CLEAN][:6] == [(0, 0), (0, 1), (0, 2), (0, 3), (0, 4), (8, 0)]
    assert [it.frame for it in items if it.attention] == [0, 11]
    groups = shard_groups([plan] * 5, 2)
    assert [len(g) for g in groups] == [2, 2, 1]
    ranks = [Ranks(0, 2), Ranks(1, 2)]
    assert [i for i in range(5) if ranks[0].owns(i)] == [0, 2, 4]
    assert [i for i in range(5) if ranks[1].owns(i)] == [1, 3]
    with pytest.raises(UserInputError, match="--episodes-per-shard must be >= 1"):
        shard_groups([plan], 0)
    assert fingerprint_hash({"a": 1, "b": [2]}) == fingerprint_hash({"b": [2], "a": 1})


@pytest.mark.parametrize("kw, match", [
    ({"episodes_per_task": 0}, "episodes per task must be >= 1"),
    ({"seed": -1}, "seed must be >= 0"),
    ({"frames_per_episode": 0}, "--frames-per-episode must be >= 1"),
    ({"attention_frames": -1}, "--attention-frames must be >= 0"),
    ({"max_episodes": 0}, "--max-episodes must be >= 1"),
])  # fmt: skip
def test_sampling_config_errors(kw, match):
    with pytest.raises(UserInputError, match=match):
        SamplingConfig(**kw)
