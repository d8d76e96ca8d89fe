"""Attention-map rendering (PROTOCOL.md section 7) on inputs with known answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from matplotlib import colormaps
from viz_fixtures import tiny_layout

from copper_probe.errors import UserInputError
from copper_probe.metrics.maps import (
    SIGMA_PX,
    gaussian_smooth,
    map_v,
    map_z,
    minmax,
    resize_bicubic,
    split_views,
)
from copper_probe.io.layout import ViewLayout
from copper_probe.viz.attention import (
    blend,
    colormap_table,
    compose_canvas,
    display_placements,
    render_maps,
    sampler_points,
    select_steps,
)

SIZES = [(64, 64), (32, 32), (32, 32)]


def _frames(seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8) for h, w in SIZES]


def _expected_blend(heat_rgb: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    lo, hi = float(rgb.min()), float(rgb.max())
    frame = (rgb.astype(np.float64) - lo) / (hi - lo)
    return np.clip(np.round(0.45 * heat_rgb.astype(np.float64) + 0.55 * 255.0 * frame), 0, 255).astype(np.uint8)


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


def test_one_hot_read_attention_lands_on_its_patch_and_view():
    lay = tiny_layout()
    patch = 20 + 1 * 2 + 0  # right wrist (view 2), patch row 1, column 0
    attn = torch.zeros(6, 8, lay.num_patches)
    attn[:, :, patch] = 1.0
    mz = map_z(attn)
    assert mz.dtype == torch.float64 and int(mz.argmax()) == patch and float(mz.sum()) == 1.0
    grids = split_views(mz, lay)
    assert [tuple(g.shape) for g in grids] == [(4, 4), (2, 2), (2, 2)]
    assert float(grids[2][1, 0]) == 1.0 and float(grids[2].sum()) == 1.0
    assert float(grids[0].abs().sum()) == 0.0 and float(grids[1].abs().sum()) == 0.0
    frames = _frames()
    for smooth in (False, True):
        views = render_maps(mz, frames, lay, "magma", smooth=smooth)
        hot = views[2].map01
        r, c = np.unravel_index(np.argmax(hot), hot.shape)
        assert 16 <= r < 32 and 0 <= c < 16  # inside patch (1, 0) of a 32 x 32 image with 2 x 2 patches
        assert hot.max() == pytest.approx(1.0) and hot.min() == 0.0
        # The other views hold a constant (zero) map, which min–max sends to 0: the blend is magma(0).
        for v in (0, 1):
            assert not views[v].map01.any()
            heat = np.broadcast_to(colormap_table("magma")[0], frames[v].shape)
            np.testing.assert_array_equal(views[v].overlay, _expected_blend(heat, frames[v]))


def test_blend_of_a_constant_map_is_the_expected_colour():
    lay = tiny_layout()
    frames = _frames(1)
    magma0 = np.round(np.array(colormaps["magma"](0.0)[:3]) * 255).astype(np.uint8)
    np.testing.assert_array_equal(colormap_table("magma")[0], magma0)
    for cmap in ("magma", "viridis"):
        views = render_maps(torch.full((lay.num_patches,), 0.3, dtype=torch.float64), frames, lay, cmap)
        low = colormap_table(cmap)[0]
        for vm, rgb in zip(views, frames):
            assert not vm.map01.any()
            np.testing.assert_array_equal(vm.overlay, _expected_blend(np.broadcast_to(low, rgb.shape), rgb))
    # A black frame (constant) is normalised to 0 too: only the 0.45 share of the heat is left.
    black = np.zeros((4, 4, 3), dtype=np.uint8)
    heat = np.full((4, 4, 3), 200, dtype=np.uint8)
    np.testing.assert_array_equal(blend(heat, black), np.full((4, 4, 3), 90, dtype=np.uint8))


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


def test_map_errors():
    lay = tiny_layout()
    with pytest.raises(UserInputError, match=r"\[\.\.\., H, K, N\]"):
        map_z(torch.zeros(4, 5))
    with pytest.raises(UserInputError, match="of one width"):
        map_v(torch.zeros(3, 4), torch.zeros(5, 6))
    with pytest.raises(UserInputError, match="must be > 0"):
        map_v(torch.zeros(3, 4), torch.zeros(5, 4), tau=0.0)
    with pytest.raises(UserInputError, match="one value per patch \\(24"):
        split_views(torch.zeros(23), lay)
    with pytest.raises(UserInputError, match="expected 3 frames"):
        render_maps(torch.zeros(24), _frames()[:2], lay, "magma")
    with pytest.raises(UserInputError, match="unknown colormap"):
        colormap_table("no-such-map")


def test_t_canvas_puts_the_wrists_above_the_front_view():
    (h, w), places = display_placements(SIZES, "tshape")
    assert (h, w) == (96, 64)
    assert places == [(32, 0), (0, 0), (0, 32)]  # model order: front, left wrist, right wrist
    solid = [np.full((hh, ww, 3), v, dtype=np.uint8) for (hh, ww), v in zip(SIZES, (10, 20, 30))]
    canvas = compose_canvas(solid, "tshape")
    assert canvas.shape == (96, 64, 3)
    assert (canvas[32:, :] == 10).all() and (canvas[:32, :32] == 20).all() and (canvas[:32, 32:] == 30).all()
    # A narrower front view is centred under the wrists; the rest of the canvas stays black.
    (h, w), places = display_placements([(16, 20), (10, 16), (10, 16)], "tshape")
    assert (h, w) == (26, 32) and places == [(10, 6), (0, 0), (0, 16)]
    # Other layouts keep the camera order in one row.
    assert display_placements([(8, 8), (6, 4)], "horizontal") == ((8, 12), [(0, 0), (0, 8)])
    row = compose_canvas([np.full((8, 8, 3), 1, np.uint8), np.full((6, 4, 3), 2, np.uint8)], "horizontal")
    assert (row[:, :8] == 1).all() and (row[:6, 8:] == 2).all() and (row[6:, 8:] == 0).all()


def test_six_evenly_spaced_steps():
    assert select_steps(range(20)) == [0, 4, 8, 11, 15, 19]
    assert select_steps([9, 3, 5]) == [3, 5, 9]
    assert select_steps(range(20), None) == list(range(20))
    assert select_steps(range(0, 40, 4), 2) == [0, 36]
    with pytest.raises(UserInputError, match="at least 1 step"):
        select_steps(range(20), 0)


def test_sampler_points_on_the_canvas_and_per_view():
    lay = tiny_layout()
    # Canvas 6 x 4 patches; (-0.5, -0.5) is patch position (x 1, y 1.5): inside the 4 x 4 front view.
    # (x 0.5, y 5/6) -> canvas col 3, row 5.5: the right wrist (origin (4, 2)), its col 1, row 1.5.
    coords = torch.tensor([[-0.5, -0.5], [0.5, 5.0 / 6.0]])
    pts = sampler_points(coords, lay, SIZES)
    np.testing.assert_allclose(pts[0], [[16.0, 24.0]])
    assert pts[1].shape == (0, 2)
    np.testing.assert_allclose(pts[2], [[16.0, 24.0]], atol=1e-5)
    per_view = ViewLayout(lay.camera_keys, lay.grids, lay.view_origins, lay.canvas, False, "tshape")
    pts = sampler_points(torch.zeros(3, 2, 2), per_view, SIZES)
    np.testing.assert_allclose(pts[0], [[32.0, 32.0]] * 2)
    np.testing.assert_allclose(pts[1], [[16.0, 16.0]] * 2)
    with pytest.raises(UserInputError, match=r"\[T, 2\]"):
        sampler_points(torch.zeros(3, 2, 2), lay, SIZES)
    with pytest.raises(UserInputError, match=r"\[3, T, 2\]"):
        sampler_points(torch.zeros(4, 2), per_view, SIZES)
