"""Patch masking: closed-form removal, control blocks and distances (copper_probe.metrics.masking)."""

from __future__ import annotations

import pytest
import torch

from copper_probe.errors import UserInputError
from copper_probe.metrics.masking import (
    blur_image,
    check_fill,
    chunk_mse,
    control_rng,
    dilate,
    episode_means,
    fill_colour,
    inpaint,
    patch_shape,
    random_patch,
    representation_shift,
)
from copper_probe.metrics.paired import pair_distances


def _frame(h: int = 12, w: int = 16, colour=(40, 90, 200)) -> torch.Tensor:
    return torch.tensor(colour, dtype=torch.uint8).expand(h, w, 3).clone()


def _block(h: int, w: int, top: int, left: int, rows: int, cols: int) -> torch.Tensor:
    m = torch.zeros(h, w, dtype=torch.bool)
    m[top : top + rows, left : left + cols] = True
    return m


@pytest.mark.parametrize("fill", ["median", "blur"])
def test_a_region_of_its_own_colour_changes_nothing(fill):
    image = _frame()
    region = _block(12, 16, 3, 4, 5, 6)
    out = inpaint(image, dilate(region, 2), fill, background=~region)
    assert torch.equal(out, image)


@pytest.mark.parametrize("fill", ["median", "blur"])
def test_a_region_of_zero_area_changes_nothing(fill):
    image = torch.randint(0, 256, (9, 11, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    empty = torch.zeros(9, 11, dtype=torch.bool)
    assert torch.equal(dilate(empty, 3), empty)
    assert torch.equal(inpaint(image, empty, fill, background=~empty), image)
    mask, box = random_patch(9, 11, 0, control_rng(0, 1, 2, 0, 0))
    assert not bool(mask.any()) and box == (0, 0, 0, 0)


def test_median_fill_paints_the_background_median_inside_and_nothing_outside():
    image = _frame(6, 6, (10, 20, 30))
    obj = _block(6, 6, 1, 1, 2, 2)
    image[obj] = torch.tensor([255, 0, 0], dtype=torch.uint8)
    image[5, :] = torch.tensor([50, 60, 70], dtype=torch.uint8)  # 6 of the 32 background pixels differ
    out = inpaint(image, obj, "median", background=~obj)
    assert out[obj].tolist() == [[10, 20, 30]] * 4
    assert torch.equal(out[~obj], image[~obj])
    # The lower median of an even count: two pixels of 1 and two of 3 give 1.
    tiny = torch.tensor([[[1, 1, 1], [3, 3, 3]], [[1, 1, 1], [3, 3, 3]]], dtype=torch.uint8)
    assert fill_colour(tiny, torch.zeros(2, 2, dtype=torch.bool), None).tolist() == [1, 1, 1]


def test_median_fallbacks_when_the_background_is_removed_or_absent():
    image = _frame(4, 4, (5, 5, 5))
    bg = _block(4, 4, 0, 0, 4, 2)
    image[~bg] = 200
    # Removing the background itself: its own median colour (no background pixel lies outside the region).
    assert fill_colour(image, bg, bg).tolist() == [5, 5, 5]
    # Masks without a background class: the median of the pixels outside the region.
    assert fill_colour(image, bg, None).tolist() == [200, 200, 200]
    # Everything removed and no background: the whole frame's median (the lower one of 8 + 8).
    assert fill_colour(image, torch.ones(4, 4, dtype=torch.bool), None).tolist() == [5, 5, 5]


def test_dilation_is_a_square_of_the_stated_radius():
    one = torch.zeros(11, 11, dtype=torch.bool)
    one[5, 5] = True
    assert int(dilate(one, 2).sum()) == 25 and torch.equal(dilate(one, 2), _block(11, 11, 3, 3, 5, 5))
    assert torch.equal(dilate(one, 0), one)
    corner = torch.zeros(6, 6, dtype=torch.bool)
    corner[0, 0] = True
    assert int(dilate(corner, 2).sum()) == 9  # clipped at the border


def test_blur_fill_uses_the_blurred_frame_inside_the_region_only():
    image = torch.zeros(20, 20, 3, dtype=torch.uint8)
    image[:, 10:] = 200
    region = _block(20, 20, 5, 8, 10, 4)
    out = inpaint(image, region, "blur", background=None, blur_sigma=0.1)
    blurred = blur_image(image, 2.0)
    assert torch.equal(out[region], blurred[region]) and torch.equal(out[~region], image[~region])
    assert 0 < int(out[10, 9, 0]) < 200  # the edge is smeared across the region
    assert torch.equal(blur_image(_frame(), 3.0), _frame())  # a constant frame stays as it is


@pytest.mark.parametrize(("h", "w"), [(12, 16), (7, 40), (40, 7), (1, 9), (9, 1)])
def test_the_control_patch_has_exactly_the_region_area(h, w):
    for area in sorted({1, 2, 3, h, w, (h * w) // 3, h * w - 1, h * w}):
        if area < 1 or area > h * w:
            continue
        for seed in range(3):
            mask, (top, left, rows, cols) = random_patch(h, w, area, control_rng(seed, 7, 3, 1, 2))
            assert int(mask.sum()) == area
            assert 0 <= top <= h - rows and 0 <= left <= w - cols and rows * cols >= area
            assert not bool(mask[:top].any()) and not bool(mask[:, :left].any())
            assert (rows, cols) == patch_shape(h, w, area)


def test_control_draws_depend_on_their_key_only():
    a = random_patch(30, 40, 50, control_rng(0, 3, 5, 1, 0))
    b = random_patch(30, 40, 50, control_rng(0, 3, 5, 1, 0))
    assert torch.equal(a[0], b[0]) and a[1] == b[1]
    others = {random_patch(30, 40, 50, control_rng(*key))[1] for key in [(1, 3, 5, 1, 0), (0, 4, 5, 1, 0),
                                                                       (0, 3, 6, 1, 0), (0, 3, 5, 2, 0),
                                                                       (0, 3, 5, 1, 1)]}  # fmt: skip
    assert len(others | {a[1]}) > 1


def test_representation_shift_is_the_paired_definition():
    g = torch.Generator().manual_seed(0)
    z = torch.randn(4, 3, 5, generator=g)
    l2, cos = representation_shift(z, z.clone(), "z")
    assert torch.equal(l2, torch.zeros(4, dtype=torch.float64)) and torch.allclose(cos, torch.ones(4, dtype=torch.float64))
    l2, cos = representation_shift(z, 2 * z, "z")  # twice as long, same direction
    assert torch.allclose(l2, torch.ones(4, dtype=torch.float64)) and torch.allclose(cos, torch.ones(4, dtype=torch.float64))
    other = torch.randn(4, 3, 5, generator=g)
    expected = pair_distances(z.reshape(4, -1), other.reshape(4, -1))
    got = representation_shift(z, other, "z")
    assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1])
    # v is mean-pooled over its tokens: reordering the tokens moves nothing (up to float32 summation order).
    v = torch.randn(2, 6, 4, generator=g)
    shuffled = v[:, torch.randperm(6, generator=g)]
    assert torch.allclose(representation_shift(v, shuffled, "v")[0], torch.zeros(2, dtype=torch.float64), atol=1e-6)
    with pytest.raises(UserInputError, match="zero vector"):
        representation_shift(torch.zeros(1, 2, 3), torch.ones(1, 2, 3), "z")
    with pytest.raises(UserInputError, match="differ in shape"):
        representation_shift(z, z[:2], "z")


def test_chunk_mse_and_episode_aggregation():
    clean = torch.zeros(3, 4, 2)
    assert chunk_mse(clean, clean + 0.5).tolist() == [0.25] * 3
    moved = clean.clone()
    moved[1, 0, 0] = 2.0
    assert chunk_mse(clean, moved).tolist() == [0.0, 0.5, 0.0]
    assert episode_means(torch.tensor([1.0, 5.0, 3.0]), torch.tensor([True, False, True])) == 2.0
    assert episode_means(torch.tensor([1.0]), torch.tensor([False])) is None


def test_bad_inputs_are_user_errors():
    image = _frame(6, 6)
    with pytest.raises(UserInputError, match=r"at the frame size \(6, 6\), got torch.bool \(5, 6\)"):
        inpaint(image, torch.zeros(5, 6, dtype=torch.bool))
    with pytest.raises(UserInputError, match="uint8 \\[H, W, 3\\]"):
        inpaint(image.float(), torch.zeros(6, 6, dtype=torch.bool))
    with pytest.raises(UserInputError, match="MaskingConfig.fill: expected one of median, blur"):
        inpaint(image, torch.zeros(6, 6, dtype=torch.bool), "grey")
    with pytest.raises(UserInputError, match="MaskingConfig.dilate: expected an integer number of pixels >= 0"):
        check_fill("median", -1, 0.05)
    with pytest.raises(UserInputError, match=r"MaskingConfig.blur_sigma: expected a share of the shorter image side in \(0, 1\]"):
        check_fill("blur", 2, 0.0)
