"""The checkpoint's normalisation statistics (models/processor.py): round trips, known values, errors."""

import pytest
import torch

from copper_probe.errors import UserInputError
from copper_probe.models.processor import NormalizationStats


def _xs(seed: int = 0) -> torch.Tensor:
    return torch.randn(4, 6, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


@pytest.mark.parametrize("mode", ["z-score", "min/max", "q01/q99"])
def test_normalization_round_trips(mode):
    if mode == "z-score":
        stats = NormalizationStats(mode, (0.5, -1.0, 2.0), (2.0, 0.1, 3.0), zscore_exclude_dims=(2,))
    else:
        stats = NormalizationStats(mode, (-1.0, 0.0, 3.0), (1.0, 10.0, 3.0))  # last channel degenerate
    x = _xs()
    back = stats.denormalize(stats.normalize(x))
    diff = (back - x).abs().max().item()
    print(f"max round-trip error {mode} (float64): {diff:.3e}")
    assert diff < 1e-12
    fwd = stats.denormalize(stats.normalize(stats.denormalize(x)))
    torch.testing.assert_close(fwd, stats.denormalize(x), rtol=0, atol=1e-12)


def test_normalization_known_values():
    mm = NormalizationStats("min/max", (0.0, -2.0, 5.0), (2.0, 2.0, 5.0))
    torch.testing.assert_close(mm.normalize(torch.tensor([[1.0, 2.0, 7.0]])), torch.tensor([[0.0, 1.0, 2.0]]))
    torch.testing.assert_close(mm.denormalize(torch.tensor([[-1.0, 1.0, 0.5]])), torch.tensor([[0.0, 2.0, 5.5]]))
    z = NormalizationStats("z-score", (1.0, 1.0), (2.0, 2.0), zscore_exclude_dims=(1,), clip=1.0)
    torch.testing.assert_close(z.normalize(torch.tensor([[5.0, 5.0]])), torch.tensor([[1.0, 1.0]]))  # clamped
    torch.testing.assert_close(z.normalize(torch.tensor([[2.0, 0.5]])), torch.tensor([[0.5, 0.5]]), atol=1e-7, rtol=0)
    assert z.normalize(torch.zeros(1, 2, dtype=torch.bfloat16)).dtype == torch.float32


def test_normalization_from_checkpoint_entry_and_errors():
    entry = {"mode": "Z-Score", "center": torch.tensor([0.0, 1.0]), "scale": [1.0, 2.0], "clip": 5}
    stats = NormalizationStats.from_dict(entry)
    assert stats == NormalizationStats("z-score", (0.0, 1.0), (1.0, 2.0), clip=5.0)
    with pytest.raises(UserInputError, match=r"normalisation entry lacks \['scale'\]"):
        NormalizationStats.from_dict({"mode": "z-score", "center": [0.0]})
    for args, kwargs, match in [
        (("mean/std", (0.0,), (1.0,)), {}, "normalisation mode must be one of"),
        (("z-score", (0.0,), (1.0, 2.0)), {}, "center and scale must be non-empty and of one length"),
        (("z-score", (float("nan"),), (1.0,)), {}, "non-finite"),
        (("z-score", (0.0,), (1.0,)), {"zscore_exclude_dims": (1,)}, r"zscore_exclude_dims \[1\] are outside"),
        (("z-score", (0.0,), (1.0,)), {"clip": 0.0}, "clip must be > 0"),
    ]:
        with pytest.raises(UserInputError, match=match):
            NormalizationStats(*args, **kwargs)
    with pytest.raises(UserInputError, match="last axis has 3 channels but the statistics have 2"):
        stats.denormalize(torch.zeros(1, 3))
