"""The perturbation suite: closed-form answers, identical bits on rerun, every bad input."""

from __future__ import annotations

import numpy as np
import pytest

from copper_probe.data import perturbations as P
from copper_probe.data.perturbations import (
    PERTURBATION_NAMES,
    PerturbationStrengths,
    apply_perturbation,
    apply_to_clip,
    apply_to_views,
    strength_sweep,
)
from copper_probe.errors import UserInputError


def _random_image(seed: int, h: int = 48, w: int = 64) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def test_names_are_the_protocols_in_order():
    assert PERTURBATION_NAMES == ("camera_shift", "illumination", "color_cast", "sensor_noise", "blur")


@pytest.mark.parametrize("name", PERTURBATION_NAMES)
def test_rerun_gives_identical_bits_and_input_untouched(name):
    image = _random_image(1)
    before = image.copy()
    a = apply_perturbation(name, image, seed=3, episode=2, frame=5, view=1)
    b = apply_perturbation(name, image.copy(), seed=3, episode=2, frame=5, view=1)
    assert a.dtype == np.uint8 and a.shape == image.shape
    assert a.tobytes() == b.tobytes()
    np.testing.assert_array_equal(image, before)
    assert not np.array_equal(a, image), "default strength must change a random image"


def test_illumination_of_constant_image():
    image = np.full((10, 12, 3), 200, np.uint8)
    out = P.illumination(image, 0.65)
    assert np.all(out == 130)
    bright = P.illumination(image, 1.5)
    assert np.all(bright == 255), "must clip, not wrap"


def test_color_cast_per_channel():
    image = np.full((4, 5, 3), 200, np.uint8)
    out = P.color_cast(image)
    assert np.all(out[..., 0] == 230) and np.all(out[..., 1] == 200) and np.all(out[..., 2] == 170)
    out = P.color_cast(np.full((4, 5, 3), 240, np.uint8))
    assert np.all(out[..., 0] == 255), "240 * 1.15 = 276 clips to 255"


def test_camera_shift_moves_a_known_pixel_with_replicated_border():
    h, w = 50, 100  # 6% of 100 = 6 px right, 4% of 50 = 2 px down
    image = np.zeros((h, w, 3), np.uint8)
    image[10, 20] = (255, 128, 7)
    image[0, :] = 90  # top row: replicated into the two uncovered rows
    image[:, 0] = 60  # left column: replicated into the six uncovered columns
    out = P.camera_shift(image)
    np.testing.assert_array_equal(out[12, 26], (255, 128, 7))
    assert out[10, 20].sum() == 0
    assert np.all(out[0:2, 7:] == 90)
    assert np.all(out[3:, 0:6] == 60)
    assert np.all(out[0:3, 0:7] == 60), "the corner replicates the top-left pixel"
    back = P.camera_shift(image, -0.06, -0.04)
    np.testing.assert_array_equal(back[8, 14], (255, 128, 7))


def test_sensor_noise_std_and_seeds():
    grey = np.full((128, 128, 3), 128, np.uint8)
    out = P.sensor_noise(grey, seed=0)
    diff = out.astype(np.float64) - 128.0
    assert abs(diff.std() - 0.05 * 255) < 0.15
    assert abs(diff.mean()) < 0.1
    keys = [dict(seed=1), dict(episode=1), dict(frame=1), dict(view=1)]
    draws = [P.sensor_noise(grey, **k) for k in keys]
    for i, d in enumerate(draws):
        assert not np.array_equal(d, out), keys[i]
        for j in range(i):
            assert not np.array_equal(d, draws[j])
    np.testing.assert_array_equal(P.sensor_noise(grey, frame=1), draws[2])


def test_blur_constant_stays_constant_and_mean_is_preserved():
    constant = np.full((40, 60, 3), 77, np.uint8)
    assert np.all(P.blur(constant, 0.05) == 77)
    image = _random_image(2, 80, 80)
    out = P.blur(image, 0.05)  # 4 px sigma
    assert abs(out.astype(np.float64).mean() - image.astype(np.float64).mean()) < 0.5
    assert out.astype(np.float64).std() < 0.5 * image.astype(np.float64).std()
    np.testing.assert_array_equal(P.blur(image, 0.0), image)


def test_default_blur_sigma_is_three_quarter_percent_of_shorter_side():
    import cv2

    image = _random_image(4, 200, 300)
    expected = cv2.GaussianBlur(image, (11, 11), 1.5, sigmaY=1.5, borderType=cv2.BORDER_REFLECT_101)
    np.testing.assert_array_equal(P.blur(image), expected)


def test_views_get_their_own_noise_and_clip_frames_the_same_noise():
    grey = np.full((16, 16, 3), 128, np.uint8)
    views = apply_to_views("sensor_noise", [grey, grey], seed=0, episode=1, frame=2)
    assert not np.array_equal(views[0], views[1])
    np.testing.assert_array_equal(views[1], P.sensor_noise(grey, seed=0, episode=1, frame=2, view=1))
    clip = np.stack([grey, grey])
    out = apply_to_clip("sensor_noise", clip, seed=0, episode=1, frame=2, view=1)
    assert out.shape == clip.shape
    np.testing.assert_array_equal(out[0], out[1])
    np.testing.assert_array_equal(out[0], views[1])
    shifted = apply_to_clip("camera_shift", np.stack([_random_image(5), _random_image(6)]))
    np.testing.assert_array_equal(shifted[1], P.camera_shift(_random_image(6)))


def test_strength_sweep_scales_from_identity():
    image = _random_image(7)
    sweep = list(strength_sweep("illumination", [0, 1, 2]))
    assert [s for s, _ in sweep] == [0.0, 1.0, 2.0]
    assert sweep[1][1] == PerturbationStrengths()
    assert sweep[2][1].illumination_gain == pytest.approx(0.3)
    for name in PERTURBATION_NAMES:
        ((_, zero),) = list(strength_sweep(name, [0.0]))
        np.testing.assert_array_equal(apply_perturbation(name, image, zero), image)
    ((_, double),) = list(strength_sweep("color_cast", [2.0]))
    assert double.color_gains == pytest.approx((1.3, 1.0, 0.7))
    ((_, half),) = list(strength_sweep("camera_shift", [0.5]))
    assert (half.shift_x, half.shift_y) == pytest.approx((0.03, 0.02))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(shift_x=1.5), "shift_x: expected a fraction"),
        (dict(shift_y=float("nan")), "shift_y: expected a finite number"),
        (dict(illumination_gain=-0.1), "illumination_gain: expected >= 0"),
        (dict(color_gains=(1.0, 1.0)), "color_gains: expected three gains"),
        (dict(color_gains=(1.0, -1.0, 1.0)), "color_gains: expected gains >= 0"),
        (dict(color_gains=(1.0, float("inf"), 1.0)), "color_gains: expected a finite number"),
        (dict(noise_sigma=-0.01), "noise_sigma: expected >= 0"),
        (dict(blur_sigma="big"), "blur_sigma: expected a finite number"),
        (dict(blur_sigma=True), "blur_sigma: expected a finite number"),
    ],
)
def test_bad_strengths(kwargs, match):
    with pytest.raises(UserInputError, match=match):
        PerturbationStrengths(**kwargs)


def test_bad_inputs():
    image = _random_image(8)
    with pytest.raises(UserInputError, match="unknown perturbation 'fog': expected one of camera_shift"):
        apply_perturbation("fog", image)
    with pytest.raises(UserInputError, match=r"expected shape \[H, W, 3\], got \[48, 64\]"):
        apply_perturbation("blur", image[..., 0])
    with pytest.raises(UserInputError, match="expected dtype uint8, got float32"):
        apply_perturbation("blur", image.astype(np.float32))
    with pytest.raises(UserInputError, match="expected a numpy uint8 array"):
        apply_perturbation("blur", image.tolist())
    with pytest.raises(UserInputError, match="sensor_noise frame: expected a non-negative integer, got -1"):
        apply_perturbation("sensor_noise", image, frame=-1)
    with pytest.raises(UserInputError, match=r"clip: expected a uint8 array \[T, H, W, 3\], got \[48, 64, 3\]"):
        apply_to_clip("blur", image)
    with pytest.raises(UserInputError, match="clip: expected at least one frame"):
        apply_to_clip("blur", image[None][:0])
    with pytest.raises(UserInputError, match="strength scale: expected >= 0, got -1"):
        list(strength_sweep("blur", [-1]))
    with pytest.raises(UserInputError, match="strength sweep: expected at least one scale"):
        list(strength_sweep("blur", []))
    with pytest.raises(UserInputError, match="unknown perturbation 'glare'"):
        list(strength_sweep("glare", [1]))
