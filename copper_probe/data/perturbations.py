"""The perturbation suite of PROTOCOL.md section 3: five deterministic image perturbations.

Every perturbation is a pure function of (image, strengths, seed): the same input
always gives the same bits. Images are RGB ``uint8`` arrays of shape [H, W, 3], the
frame as stored in the dataset (before any model resizing). Results are rounded to
the nearest integer and saturated to [0, 255].

Reading fixed here where the protocol is silent:

- ``camera_shift`` moves the content right by ``dx * W`` and down by ``dy * H`` pixels,
  sub-pixel amounts interpolated bilinearly, the uncovered border filled by replicating
  the edge pixels.
- ``sensor_noise`` draws from a generator seeded by a hash (numpy ``SeedSequence``) of
  (base seed, episode, frame, view), so a rerun gives identical bits and every frame
  and view has its own draw.
- A two-frame clip is perturbed "alike": the same strengths and, for ``sensor_noise``,
  the same noise draw (that of the clip's current frame) on every frame of the clip,
  so the perturbation adds no spurious change between the clip's frames.
- A strength sweep scales each perturbation away from the identity: scale 0 is the
  clean image, 1 the default, 2 twice as far (gains move as ``1 + s * (g - 1)``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import numbers
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from copper_probe.errors import UserInputError

logger = logging.getLogger(__name__)

# The protocol's order; a feature file's ``perturbed.kind`` indexes this tuple.
PERTURBATION_NAMES: tuple[str, ...] = ("camera_shift", "illumination", "color_cast", "sensor_noise", "blur")


def _finite(name: str, value: float) -> None:
    if not isinstance(value, numbers.Real) or isinstance(value, bool) or not math.isfinite(value):
        raise UserInputError(f"perturbation strength {name}: expected a finite number, got {value!r}; pass a real number")


@dataclass(frozen=True)
class PerturbationStrengths:
    """Strengths of the five perturbations; the defaults are PROTOCOL.md section 3's."""

    shift_x: float = 0.06  # camera_shift: translation as a fraction of the width, positive moves content right
    shift_y: float = 0.04  # camera_shift: translation as a fraction of the height, positive moves content down
    illumination_gain: float = 0.65  # illumination: every intensity multiplied by this, then clipped
    color_gains: tuple[float, float, float] = (1.15, 1.0, 0.85)  # color_cast: per-channel gains in R, G, B order
    noise_sigma: float = 0.05  # sensor_noise: Gaussian standard deviation as a fraction of the full range 255
    blur_sigma: float = 0.0075  # blur: Gaussian sigma as a fraction of the shorter image side

    def __post_init__(self) -> None:
        for name in ("shift_x", "shift_y", "illumination_gain", "noise_sigma", "blur_sigma"):
            _finite(name, getattr(self, name))
        for name in ("shift_x", "shift_y"):
            if not -1.0 < getattr(self, name) < 1.0:
                raise UserInputError(
                    f"perturbation strength {name}: expected a fraction of the image in (-1, 1), got {getattr(self, name)}; "
                    "use e.g. 0.06 for 6%"
                )
        if self.illumination_gain < 0:
            raise UserInputError(
                f"perturbation strength illumination_gain: expected >= 0, got {self.illumination_gain}; use e.g. 0.65"
            )
        gains = tuple(self.color_gains)
        if len(gains) != 3:
            raise UserInputError(
                f"perturbation strength color_gains: expected three gains (R, G, B), got {len(gains)}; use e.g. (1.15, 1.0, 0.85)"
            )
        for gain in gains:
            _finite("color_gains", gain)
            if gain < 0:
                raise UserInputError(f"perturbation strength color_gains: expected gains >= 0, got {gains}; use e.g. (1.15, 1.0, 0.85)")
        object.__setattr__(self, "color_gains", tuple(float(g) for g in gains))
        for name in ("noise_sigma", "blur_sigma"):
            if getattr(self, name) < 0:
                raise UserInputError(f"perturbation strength {name}: expected >= 0, got {getattr(self, name)}; pass 0 or more")

    def scaled(self, name: str, scale: float) -> PerturbationStrengths:
        """A copy with perturbation ``name`` moved ``scale`` times as far from the identity."""
        check_name(name)
        _finite("scale", scale)
        if scale < 0:
            raise UserInputError(f"strength scale: expected >= 0, got {scale}; 0 is the clean image, 1 the default")
        if name == "camera_shift":
            return dataclasses.replace(self, shift_x=self.shift_x * scale, shift_y=self.shift_y * scale)
        if name == "illumination":
            return dataclasses.replace(self, illumination_gain=1.0 + scale * (self.illumination_gain - 1.0))
        if name == "color_cast":
            gains = tuple(1.0 + scale * (g - 1.0) for g in self.color_gains)
            return dataclasses.replace(self, color_gains=gains)  # type: ignore[arg-type]
        if name == "sensor_noise":
            return dataclasses.replace(self, noise_sigma=self.noise_sigma * scale)
        return dataclasses.replace(self, blur_sigma=self.blur_sigma * scale)


def check_name(name: str) -> None:
    """Raise :class:`UserInputError` unless ``name`` is one of :data:`PERTURBATION_NAMES`."""
    if name not in PERTURBATION_NAMES:
        raise UserInputError(f"unknown perturbation {name!r}: expected one of {', '.join(PERTURBATION_NAMES)}")


def check_image(image: np.ndarray, what: str = "image") -> None:
    """Raise :class:`UserInputError` unless ``image`` is a uint8 array of shape [H, W, 3]."""
    if not isinstance(image, np.ndarray):
        raise UserInputError(f"{what}: expected a numpy uint8 array [H, W, 3], got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
        raise UserInputError(f"{what}: expected shape [H, W, 3], got {list(image.shape)}; pass one RGB frame")
    if image.dtype != np.uint8:
        raise UserInputError(f"{what}: expected dtype uint8, got {image.dtype}; convert with .astype(np.uint8) from 0..255")


def _check_index(name: str, value: int) -> None:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0:
        raise UserInputError(f"sensor_noise {name}: expected a non-negative integer, got {value!r}")


def camera_shift(image: np.ndarray, dx: float = 0.06, dy: float = 0.04) -> np.ndarray:
    """Translate ``image`` [H, W, 3] uint8 by ``dx * W`` right and ``dy * H`` down, border replicated."""
    import cv2

    check_image(image)
    PerturbationStrengths(shift_x=dx, shift_y=dy)
    height, width = image.shape[:2]
    matrix = np.array([[1.0, 0.0, dx * width], [0.0, 1.0, dy * height]], dtype=np.float64)  # (2, 3) affine
    return cv2.warpAffine(image, matrix, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _channel_gains(image: np.ndarray, gains: tuple[float, float, float]) -> np.ndarray:
    import cv2

    # cv2.transform rounds to nearest and saturates to uint8 in one pass.
    matrix = np.diag(np.asarray(gains, dtype=np.float64))  # (3, 3), one gain per channel
    return cv2.transform(np.ascontiguousarray(image), matrix)


def illumination(image: np.ndarray, gain: float = 0.65) -> np.ndarray:
    """Multiply every intensity of ``image`` [H, W, 3] uint8 by ``gain``, rounded and clipped."""
    check_image(image)
    PerturbationStrengths(illumination_gain=gain)
    return _channel_gains(image, (gain, gain, gain))


def color_cast(image: np.ndarray, gains: Sequence[float] = (1.15, 1.0, 0.85)) -> np.ndarray:
    """Multiply the R, G, B channels of ``image`` [H, W, 3] uint8 by ``gains``, rounded and clipped."""
    check_image(image)
    strengths = PerturbationStrengths(color_gains=tuple(gains))  # type: ignore[arg-type]
    return _channel_gains(image, strengths.color_gains)


def noise_generator(seed: int, episode: int, frame: int, view: int) -> np.random.Generator:
    """The generator of one (episode, frame, view)'s sensor noise: a hash of all four integers."""
    for name, value in (("seed", seed), ("episode", episode), ("frame", frame), ("view", view)):
        _check_index(name, value)
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), int(episode), int(frame), int(view)])))


def sensor_noise(
    image: np.ndarray, sigma: float = 0.05, *, seed: int = 0, episode: int = 0, frame: int = 0, view: int = 0
) -> np.ndarray:
    """Add Gaussian noise of std ``sigma * 255`` to ``image`` [H, W, 3] uint8, rounded and clipped.

    The draw depends only on (seed, episode, frame, view) and the image shape.
    """
    check_image(image)
    PerturbationStrengths(noise_sigma=sigma)
    rng = noise_generator(seed, episode, frame, view)
    noise = rng.standard_normal(image.shape, dtype=np.float32) * np.float32(sigma * 255.0)  # [H, W, 3]
    return np.clip(np.rint(image.astype(np.float32) + noise), 0, 255).astype(np.uint8)


def blur(image: np.ndarray, sigma: float = 0.0075) -> np.ndarray:
    """Gaussian blur of ``image`` [H, W, 3] uint8 with sigma ``sigma * min(H, W)`` pixels."""
    import cv2

    check_image(image)
    PerturbationStrengths(blur_sigma=sigma)
    pixels = sigma * min(image.shape[:2])
    if pixels == 0:
        return image.copy()
    # OpenCV would derive sigma from the kernel size when sigma is 0; an explicit
    # kernel of 3 sigma each side keeps all but 0.3% of the mass for every size.
    radius = max(1, math.ceil(3.0 * pixels))
    return cv2.GaussianBlur(image, (2 * radius + 1, 2 * radius + 1), sigmaX=pixels, sigmaY=pixels, borderType=cv2.BORDER_REFLECT_101)


def apply_perturbation(
    name: str,
    image: np.ndarray,
    strengths: PerturbationStrengths | None = None,
    *,
    seed: int = 0,
    episode: int = 0,
    frame: int = 0,
    view: int = 0,
) -> np.ndarray:
    """Apply perturbation ``name`` to one view ``image`` [H, W, 3] uint8; returns a new [H, W, 3] uint8.

    ``seed``, ``episode``, ``frame`` and ``view`` key the sensor noise and are ignored by
    the other four perturbations.
    """
    check_name(name)
    s = strengths if strengths is not None else PerturbationStrengths()
    if name == "camera_shift":
        return camera_shift(image, s.shift_x, s.shift_y)
    if name == "illumination":
        return illumination(image, s.illumination_gain)
    if name == "color_cast":
        return color_cast(image, s.color_gains)
    if name == "sensor_noise":
        return sensor_noise(image, s.noise_sigma, seed=seed, episode=episode, frame=frame, view=view)
    return blur(image, s.blur_sigma)


def apply_to_views(
    name: str,
    views: Sequence[np.ndarray],
    strengths: PerturbationStrengths | None = None,
    *,
    seed: int = 0,
    episode: int = 0,
    frame: int = 0,
) -> list[np.ndarray]:
    """Apply ``name`` to every camera view of one frame; view ``i`` gets noise key ``view=i``.

    ``views`` is a sequence of [H_i, W_i, 3] uint8 images in the model's camera order.
    """
    return [
        apply_perturbation(name, image, strengths, seed=seed, episode=episode, frame=frame, view=i)
        for i, image in enumerate(views)
    ]


def apply_to_clip(
    name: str,
    clip: np.ndarray,
    strengths: PerturbationStrengths | None = None,
    *,
    seed: int = 0,
    episode: int = 0,
    frame: int = 0,
    view: int = 0,
) -> np.ndarray:
    """Perturb every frame of a clip [T, H, W, 3] uint8 alike (e.g. a two-frame V-JEPA clip).

    All frames get the same strengths and the same noise draw, the one keyed by
    (seed, episode, ``frame``, view) where ``frame`` is the clip's current frame.
    Returns a new [T, H, W, 3] uint8 array.
    """
    if not isinstance(clip, np.ndarray) or clip.ndim != 4:
        shape = list(clip.shape) if isinstance(clip, np.ndarray) else type(clip).__name__
        raise UserInputError(f"clip: expected a uint8 array [T, H, W, 3], got {shape}; stack the frames with np.stack")
    if clip.shape[0] < 1:
        raise UserInputError("clip: expected at least one frame, got 0")
    return np.stack(
        [
            apply_perturbation(name, clip[i], strengths, seed=seed, episode=episode, frame=frame, view=view)
            for i in range(clip.shape[0])
        ]
    )


def strength_sweep(
    name: str, scales: Sequence[float], base: PerturbationStrengths | None = None
) -> Iterator[tuple[float, PerturbationStrengths]]:
    """Yield ``(scale, strengths)`` with perturbation ``name`` scaled by each of ``scales``.

    Scale 0 is the identity, 1 the ``base`` strength (the defaults unless given).
    """
    check_name(name)
    if len(scales) == 0:
        raise UserInputError("strength sweep: expected at least one scale, got none; pass e.g. [0.5, 1, 2]")
    base = base if base is not None else PerturbationStrengths()
    checked = [base.scaled(name, float(scale)) for scale in scales]
    for scale, strengths in zip(scales, checked, strict=True):
        yield float(scale), strengths
