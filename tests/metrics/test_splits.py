import pytest
import torch

from copper_probe.errors import UserInputError
from copper_probe.metrics.splits import episode_splits, episode_tasks, grouped_folds


def _tasks(n_per_task: dict[int, int]) -> dict[int, int]:
    out, e = {}, 0
    for task, n in n_per_task.items():
        for _ in range(n):
            out[e * 7 + 3] = task  # non-contiguous ids
            e += 1
    return out


def test_splits_are_deterministic_disjoint_and_stratified():
    tasks = _tasks({0: 10, 1: 5, 2: 1})
    a = episode_splits(tasks, n_splits=5, test_fraction=0.2, seed=3)
    b = episode_splits(dict(reversed(list(tasks.items()))), n_splits=5, test_fraction=0.2, seed=3)
    assert a == b  # file order never changes a split
    for s in a:
        assert not set(s.train) & set(s.test)
        assert set(s.train) | set(s.test) == set(tasks)
        per_task = [sum(1 for e in s.test if tasks[e] == t) for t in (0, 1, 2)]
        assert per_task == [2, 1, 0]  # round(0.2·10), max(1, round(0.2·5)), a 1-episode task stays in training
        assert s.seed == 3 + s.index
    assert len({s.test for s in a}) > 1  # different seeds give different splits


def test_split_uses_seed_plus_j():
    tasks = _tasks({0: 8})
    five = episode_splits(tasks, n_splits=5, seed=10)
    one = episode_splits(tasks, n_splits=1, seed=13)
    assert five[3].test == one[0].test


def test_round_half_up():
    # 0.25 · 10 = 2.5 rounds to 3, not to the even 2.
    s = episode_splits(_tasks({0: 10}), n_splits=1, test_fraction=0.25)[0]
    assert len(s.test) == 3


def test_too_few_episodes():
    with pytest.raises(UserInputError, match="cannot be split into >= 2 training and >= 1 test"):
        episode_splits(_tasks({0: 2}), n_splits=5)
    with pytest.raises(UserInputError, match="cannot be split"):
        episode_splits(_tasks({0: 1, 1: 1, 2: 1}), n_splits=2)


def test_bad_arguments():
    with pytest.raises(UserInputError, match="splits.n_splits: expected an integer >= 1, got 0"):
        episode_splits(_tasks({0: 5}), n_splits=0)
    with pytest.raises(UserInputError, match=r"splits.test_fraction: expected a share in \(0, 1\)"):
        episode_splits(_tasks({0: 5}), test_fraction=1.0)


def test_episode_tasks_consistency():
    ep = torch.tensor([0, 0, 1, 1])
    assert episode_tasks(ep, None) == {0: 0, 1: 0}
    assert episode_tasks(ep, torch.tensor([2, 2, 5, 5])) == {0: 2, 1: 5}
    with pytest.raises(UserInputError, match="episode 1 has rows of several tasks"):
        episode_tasks(ep, torch.tensor([2, 2, 5, 6]))


def test_grouped_folds_partition():
    folds = grouped_folds([5, 1, 9, 3, 7, 11, 2], 5, seed=0)
    assert len(folds) == 5
    assert sorted(e for f in folds for e in f) == [1, 2, 3, 5, 7, 9, 11]
    assert grouped_folds([5, 1, 9], 5, seed=0) == grouped_folds([9, 5, 1], 5, seed=0)
    assert len(grouped_folds([1, 2, 3], 5, seed=0)) == 3
    with pytest.raises(UserInputError, match="needs >= 2 training episodes"):
        grouped_folds([4], 5, seed=0)
