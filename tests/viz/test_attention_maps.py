"""Attention-map rendering (PROTOCOL.md section 7) on inputs with known answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from matplotlib import colormaps
from viz_fixtures import tiny_layout

from copper_probe.errors import UserInputError
from copper_probe.io.layout import ViewLayout
from copper_probe.metrics.maps import (
    map_v,
    map_z,
    split_views,
)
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
