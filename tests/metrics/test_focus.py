"""Attention focus: closed-form mass, IoU and baselines (copper_probe.metrics.focus)."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from copper_probe.data.sim.env import (
    MASK_BACKGROUND,
    MASK_CLASSES,
    MASK_GRIPPER,
    MASK_OBJECT,
    MASK_TARGET,
)
from copper_probe.errors import UserInputError
from copper_probe.io.layout import ViewLayout
from copper_probe.metrics.focus import (
    TASK_RELEVANT,
    FrameFocus,
    episode_focus,
    frame_focus,
    mask_regions,
    mass_shares,
    random_iou,
    region_masks,
    top_count,
    top_region,
    view_image_maps,
    view_shares,
)

REGIONS = mask_regions(MASK_CLASSES)
NAMES = list(REGIONS)


def _mask(h: int, w: int) -> torch.Tensor:
    return torch.full((h, w), MASK_BACKGROUND, dtype=torch.uint8)


def test_regions_are_the_classes_and_the_task_relevant_union():
    assert REGIONS == {"background": (0,), "manipulated_object": (1,), "target": (2,), "gripper": (3,),
                       TASK_RELEVANT: (MASK_OBJECT, MASK_TARGET, MASK_GRIPPER)}  # fmt: skip
    assert mask_regions(MASK_CLASSES, ["gripper", "manipulated_object"])[TASK_RELEVANT] == (1, 3)
    assert TASK_RELEVANT not in mask_regions(["floor", "sky"])  # none of the default union's classes
    with pytest.raises(UserInputError, match="unknown mask class 'cup' .* background, manipulated_object"):
        mask_regions(MASK_CLASSES, ["cup"])
    with pytest.raises(UserInputError, match="named 'task_relevant'"):
        mask_regions(["background", TASK_RELEVANT])
    m = torch.tensor([[0, 1], [2, 3]], dtype=torch.uint8)
    assert region_masks(m, REGIONS)[-1].tolist() == [[False, True], [True, True]]


def test_one_hot_attention_on_its_region_gives_mass_one_and_iou_one():
    mask = _mask(10, 10)
    mask[4, :] = MASK_OBJECT  # 10 pixels = 10% of the view: exactly the top-10% region
    att = torch.zeros(10, 10, dtype=torch.float64)
    att[4, :] = 1.0
    ff = frame_focus(att, mask, REGIONS, q=10)
    obj, bg, rel = NAMES.index("manipulated_object"), NAMES.index("background"), NAMES.index(TASK_RELEVANT)
    assert ff.mass[obj] == 1.0 and ff.mass[rel] == 1.0 and ff.mass[bg] == 0.0
    assert ff.iou[obj] == 1.0 and ff.iou[bg] == 0.0
    # One pixel, one-hot: k = 1 pixel at q = 1 of 100 pixels.
    one = _mask(10, 10)
    one[7, 2] = MASK_GRIPPER
    hot = torch.zeros(10, 10)
    hot[7, 2] = 1.0
    ff = frame_focus(hot, one, REGIONS, q=1)
    g = NAMES.index("gripper")
    assert ff.mass[g] == 1.0 and ff.iou[g] == 1.0 and ff.present.tolist() == [True, False, False, True, True]


def test_uniform_map_puts_the_area_share_on_each_region():
    mask = _mask(8, 10)
    mask[0:3, 0:4] = MASK_OBJECT  # 12 pixels
    mask[7, 5:10] = MASK_TARGET  # 5 pixels
    ff = frame_focus(torch.full((8, 10), 0.3, dtype=torch.float64), mask, REGIONS)
    expected = torch.tensor([63, 12, 5, 0, 17], dtype=torch.float64) / 80
    assert torch.allclose(ff.mass, expected, rtol=0, atol=1e-15)
    assert torch.equal(ff.area, expected)  # the baseline of a uniform map is the area share itself
    assert ff.present.tolist() == [True, True, True, False, True]


def test_uniform_patch_map_through_the_views_gives_the_area_share():
    layout = ViewLayout(camera_keys=("front", "wrist"), grids=((2, 3), (2, 2)), view_origins=((0, 0), (2, 0)),
                        canvas=(4, 3), global_canvas=True, view_layout="horizontal")  # fmt: skip
    patch_map = torch.full((10,), 0.1, dtype=torch.float64)
    maps = view_image_maps(patch_map, layout, [(32, 48), (20, 24)])
    assert [tuple(m.shape) for m in maps] == [(32, 48), (20, 24)]
    assert torch.allclose(view_shares(patch_map, layout), torch.tensor([0.6, 0.4], dtype=torch.float64))
    mask = _mask(20, 24)
    mask[5:9, 3:20] = MASK_OBJECT
    for smooth in (False, True):
        ff = frame_focus(view_image_maps(patch_map, layout, [(32, 48), (20, 24)], smooth=smooth)[1], mask, REGIONS)
        assert float(ff.mass[1]) == pytest.approx(68 / 480, abs=1e-12)


def test_one_hot_patch_stays_within_its_bicubic_support():
    # The bicubic kernel is positive within one source pixel and negative from one to two: after clamping
    # the undershoot (and the positive products of two negative lobes) a one-hot patch's mass lies in its
    # 5x5 patch block, so a mask of that block holds all of it.
    layout = ViewLayout(camera_keys=("cam",), grids=((7, 7),), view_origins=((0, 0),), canvas=(7, 7),
                        global_canvas=True, view_layout="horizontal")  # fmt: skip
    patch_map = torch.zeros(49, dtype=torch.float64)
    patch_map[24] = 1.0  # the centre patch, pixels 48..63 of 112
    att = view_image_maps(patch_map, layout, [(112, 112)])[0]
    block = _mask(112, 112)
    block[16:96, 16:96] = MASK_OBJECT
    ff = frame_focus(att, block, REGIONS, q=10)
    assert float(ff.mass[1]) == 1.0 and float(ff.mass[0]) == 0.0
    # The top 10% (1255 of 12544 pixels) have positive values, all inside the 80x80 block.
    assert int((att > 0).sum()) >= 1255
    assert float(ff.iou[1]) == pytest.approx(1255 / 6400, abs=1e-15)


def test_map_off_the_mask_gives_mass_zero_and_iou_zero():
    mask = _mask(6, 6)
    mask[0:2, 0:2] = MASK_OBJECT
    att = torch.zeros(6, 6)
    att[4:6, 3:6] = torch.rand(2, 3, generator=torch.Generator().manual_seed(0)) + 0.5
    ff = frame_focus(att, mask, REGIONS, q=10)
    assert float(ff.mass[1]) == 0.0 and float(ff.iou[1]) == 0.0 and float(ff.mass[0]) == 1.0


def test_hand_computed_iou_with_a_tie_at_the_boundary():
    att = torch.tensor([[0, 9, 0, 0, 0],
                        [0, 0, 5, 5, 5],
                        [5, 0, 0, 0, 0],
                        [0, 0, 0, 0, 1]], dtype=torch.float64)  # fmt: skip
    # q = 20% of 20 pixels: k = 4; the four 5s tie for three places, raster order keeps (1, 2..4).
    top = top_region(att, q=20)
    assert top.nonzero().tolist() == [[0, 1], [1, 2], [1, 3], [1, 4]]
    mask = _mask(4, 5)
    for r, c in ((0, 1), (0, 2), (1, 4), (2, 0), (3, 0)):
        mask[r, c] = MASK_TARGET
    ff = frame_focus(att, mask, REGIONS, q=20)
    t = NAMES.index("target")
    assert float(ff.iou[t]) == pytest.approx(2 / 7, abs=1e-15)  # |{(0,1), (1,4)}| / (4 + 5 - 2)
    assert float(ff.mass[t]) == pytest.approx(19 / 30, abs=1e-15)  # (9 + 5 + 5) / 30
    # A constant map: ties everywhere, the first k pixels in raster order.
    assert top_region(torch.ones(3, 4), q=25).reshape(-1).tolist() == [True] * 3 + [False] * 9


def test_top_count():
    assert top_count(30, 10) == 3  # no extra pixel from float noise
    assert top_count(4096, 10) == 410
    assert top_count(5, 10) == 1 and top_count(5, 100) == 5
    for q in (0, -1, 100.5, float("nan")):
        with pytest.raises(UserInputError, match=r"FocusConfig.q: expected a percentage of the view's pixels in \(0, 100\]"):
            top_count(10, q)


@pytest.mark.parametrize("pixels,area,k", [(7, 3, 2), (7, 3, 4), (6, 5, 3), (8, 1, 8), (5, 2, 1)])
def test_random_iou_equals_the_average_over_every_region(pixels, area, k):
    region = set(range(area))
    ious = [len(region & set(t)) / len(region | set(t)) for t in itertools.combinations(range(pixels), k)]
    assert random_iou(pixels, area, k) == pytest.approx(sum(ious) / len(ious), abs=1e-13)


def test_random_iou_limits():
    assert random_iou(100, 0, 10) == 0.0
    assert random_iou(100, 100, 10) == pytest.approx(0.1, abs=1e-14)
    # Large P: the intersection concentrates at km/P, so E[IoU] approaches (km/P) / (k + m - km/P).
    p, m, k = 81920, 20000, 8192
    approx = (k * m / p) / (k + m - k * m / p)
    assert random_iou(p, m, k) == pytest.approx(approx, rel=1e-3)
    with pytest.raises(ValueError):
        random_iou(10, 11, 1)


def test_bad_maps_are_refused():
    mask = _mask(2, 2)
    with pytest.raises(UserInputError, match="non-negative"):
        mass_shares(torch.tensor([[1.0, -0.5], [0.0, 0.0]]), region_masks(mask, REGIONS))
    with pytest.raises(UserInputError, match="no mass"):
        mass_shares(torch.zeros(2, 2), region_masks(mask, REGIONS))
    with pytest.raises(UserInputError, match="NaN or inf"):
        frame_focus(torch.tensor([[1.0, math.nan], [0.0, 0.0]]), mask, REGIONS)
    with pytest.raises(UserInputError, match=r"of \(3, 2\) pixels cannot be compared with a mask of \(2, 2\)"):
        frame_focus(torch.ones(3, 2), mask, REGIONS)
    with pytest.raises(UserInputError, match="integer class ids"):
        region_masks(torch.zeros(2, 2), REGIONS)


def _frame(mass: list[float], present: list[bool]) -> FrameFocus:
    x = torch.tensor(mass, dtype=torch.float64)
    return FrameFocus(mass=x, iou=x / 2, area=x / 4, random_iou=x / 8, present=torch.tensor(present))


def test_episode_means_leave_out_frames_without_the_region():
    ep = episode_focus([_frame([0.2, 0.6], [True, True]), _frame([0.4, 0.9], [True, False])])
    assert ep["frames"].tolist() == [2, 1]
    assert ep["mass"].tolist() == pytest.approx([0.3, 0.6])
    assert ep["iou"].tolist() == pytest.approx([0.15, 0.3])
    none = episode_focus([_frame([0.2, 0.0], [True, False])])
    assert math.isnan(float(none["mass"][1])) and int(none["frames"][1]) == 0


