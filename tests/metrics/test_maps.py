"""PROTOCOL.md section 7's maps (metrics/maps.py): m^Z, m^V, smoothing, resizing, normalisation, and the view layout."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from viz_fixtures import tiny_layout

from copper_probe.errors import UserInputError
from copper_probe.io.layout import ViewLayout
from copper_probe.metrics.maps import (
    SIGMA_PX,
    gaussian_smooth,
    map_v,
    minmax,
    resize_bicubic,
    split_views,
)


def test_layout_of_the_tiny_robotwin_model():
    lay = tiny_layout()
    assert lay.grids == ((4, 4), (2, 2), (2, 2))
    assert lay.offsets == (0, 16, 20) and lay.num_patches == 24
    assert lay.view_origins == ((0, 0), (4, 0), (4, 2)) and lay.canvas == (6, 4)
    assert lay.view_names == ("cam_high", "cam_left_wrist", "cam_right_wrist")


def test_layout_validation():
    with pytest.raises(ValueError, match="does not fit"):
        ViewLayout(("a",), ((4, 4),), ((1, 0),), (4, 4), True, "horizontal")
    with pytest.raises(ValueError, match="one per camera"):
        ViewLayout(("a", "b"), ((4, 4),), ((0, 0),), (4, 4), True, "horizontal")
    with pytest.raises(ValueError, match="view_layout"):
        ViewLayout(("a",), ((4, 4),), ((0, 0),), (4, 4), True, "diagonal")


def test_minmax():
    assert not minmax(torch.full((3, 5), 7.25)).any()
    # Bicubic rounding leaves a constant map "almost" constant; it must still come out 0.
    assert not minmax(resize_bicubic(torch.full((3, 3), 0.1), (17, 23))).any()
    np.testing.assert_allclose(minmax(torch.tensor([1.0, 2.0, 3.0])).numpy(), [0.0, 0.5, 1.0])
    with pytest.raises(UserInputError, match="NaN or inf"):
        minmax(torch.tensor([0.0, float("nan")]))


def test_gaussian_smoothing_has_the_given_sigma():
    delta = torch.zeros(61, 61, dtype=torch.float64)
    delta[30, 30] = 1.0
    out = gaussian_smooth(delta, SIGMA_PX)
    assert float(out.sum()) == pytest.approx(1.0, abs=1e-12)
    ys = torch.arange(61, dtype=torch.float64) - 30
    var_y = float((out.sum(dim=1) * ys**2).sum())
    assert var_y == pytest.approx(SIGMA_PX**2, rel=0.01)
    flat = gaussian_smooth(torch.full((5, 7), 2.0))
    assert torch.allclose(flat, torch.full((5, 7), 2.0, dtype=torch.float64), atol=1e-12, rtol=0)
    with pytest.raises(UserInputError, match="sigma must be > 0"):
        gaussian_smooth(delta, 0.0)


def test_gaussian_smoothing_equals_an_edge_padded_convolution():
    rng = np.random.default_rng(3)
    img = rng.normal(size=(20, 33))
    r = int(np.ceil(4 * SIGMA_PX))
    x = np.arange(-r, r + 1)
    k = np.exp(-0.5 * (x / SIGMA_PX) ** 2)
    k /= k.sum()
    padded = np.pad(img, r, mode="edge")
    rows = np.stack([np.convolve(row, k, mode="valid") for row in padded])  # (20 + 2r, 33)
    ref = np.stack([np.convolve(col, k, mode="valid") for col in rows.T]).T  # (20, 33)
    np.testing.assert_allclose(gaussian_smooth(torch.from_numpy(img)).numpy(), ref, rtol=0, atol=1e-12)
    with pytest.raises(UserInputError, match=r"one map \[H, W\]"):
        gaussian_smooth(torch.zeros(2, 3, 4))


def test_bicubic_resize_keeps_the_peak_in_place():
    grid = torch.zeros(4, 4)
    grid[2, 3] = 1.0
    big = resize_bicubic(grid, (64, 64))
    r, c = np.unravel_index(int(big.argmax()), (64, 64))
    assert 32 <= r < 48 and 48 <= c < 64


def test_mv_of_tokens_equal_to_one_patch_key_peaks_there():
    gen = torch.Generator().manual_seed(0)
    keys = torch.randn(24, 16, generator=gen)
    tokens = keys[17] * torch.arange(1, 9, dtype=torch.float32)[:, None]  # (8, 16): scaled copies of k_17
    mv = map_v(tokens, keys)
    assert int(mv.argmax()) == 17
    assert float(mv.sum()) == pytest.approx(1.0, abs=1e-12)  # one softmax over every view's patches
    # Cosine similarity ignores the scale; τ sharpens: a lower temperature puts more mass on the peak.
    assert float(map_v(tokens, keys, tau=0.05)[17]) > float(mv[17])
    split = split_views(mv, tiny_layout())
    assert float(split[1][0, 1]) == float(mv[17])  # patch 17: left wrist (offset 16), row 0, col 1
    assert sum(float(g.sum()) for g in split) == pytest.approx(1.0)
    # Batched input gives the rows of the unbatched one.
    batch = map_v(torch.stack([tokens, tokens]), torch.stack([keys, keys]))
    assert torch.equal(batch[1], mv)




def test_peak_over_uniform_is_one_for_a_flat_map_and_n_for_a_one_hot_one():
    from copper_probe.metrics.maps import peak_over_uniform

    assert peak_over_uniform(torch.full((3, 4), 0.25)) == pytest.approx(1.0, abs=1e-15)
    one_hot = torch.zeros(3, 4)
    one_hot[1, 2] = 0.7
    assert peak_over_uniform(one_hot) == pytest.approx(12.0, abs=1e-12)
    assert peak_over_uniform(torch.tensor([[1.0, 3.0]])) == pytest.approx(1.5, abs=1e-15)
    assert peak_over_uniform(torch.zeros(2, 2)) is None  # no mass, no shape
    with pytest.raises(UserInputError, match="NaN or inf"):
        peak_over_uniform(torch.tensor([[float("nan"), 1.0]]))
    with pytest.raises(UserInputError, match="at least one patch"):
        peak_over_uniform(torch.zeros(0, 3))
