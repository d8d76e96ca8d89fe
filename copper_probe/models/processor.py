"""The model's input processing (REFERENCE.md section 4): frames and statistics as a checkpoint sees them.

Resize with antialias (directly or after a centre crop), scale to [-1, 1], and the
LIBERO two-frame V-JEPA clip. Dataset frames are used as stored: the 180° rotation
and centre crop of the release's evaluation apply to simulator renders, not here.
Extraction, training, the closed loop and ``verify`` all prepare frames with these.

The normalisation statistics a checkpoint stores (``checkpoint_normalization``:
per-channel action and state statistics, in z-score, min/max or q01/q99 mode) are
here too: their validation, :class:`NormalizationStats` (normalise / denormalise as
the release does) and the z-score entries the toolkit's training computes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from copper_probe.errors import UserInputError


def to_model_range(images: Any) -> Any:
    """uint8 images [..., H, W, 3] as float32 [..., 3, H, W] in [-1, 1] (x·2/255 − 1)."""
    tensor = torch.as_tensor(np.asarray(images)) if not isinstance(images, torch.Tensor) else images
    if tensor.dtype != torch.uint8 or tensor.ndim < 3 or tensor.shape[-1] != 3:
        raise UserInputError(
            f"expected uint8 images [..., H, W, 3], got {tensor.dtype} {tuple(tensor.shape)}; "
            "pass frames as the reader returns them"
        )
    return tensor.movedim(-1, -3).to(torch.float32) * (2.0 / 255.0) - 1.0  # (..., 3, H, W)


def resize_views(images: Any, size: tuple[int, int], mode: Literal["direct", "center_crop"] = "direct") -> Any:
    """Resize float images [N, 3, H, W] to [N, 3, h, w]: bilinear, antialias, align_corners off.

    ``direct`` stretches to (h, w); ``center_crop`` first cuts the largest centred
    region with the target's aspect ratio.
    """
    if (
        not isinstance(images, torch.Tensor)
        or images.ndim != 4
        or images.shape[1] != 3
        or not images.is_floating_point()
    ):
        raise UserInputError(
            "expected float images [N, 3, H, W], "
            f"got {getattr(images, 'dtype', type(images))} {tuple(getattr(images, 'shape', ()))}"
        )
    h, w = (int(s) for s in size)
    if h < 1 or w < 1:
        raise UserInputError(f"expected a target size of positive (H, W), got {size}")
    if mode == "center_crop":
        H, W = images.shape[-2:]
        # The largest centred crop whose aspect ratio is h:w.
        crop_h, crop_w = (H, round(H * w / h)) if H * w <= W * h else (round(W * h / w), W)
        top, left = (H - crop_h) // 2, (W - crop_w) // 2
        images = images[..., top : top + crop_h, left : left + crop_w]
    elif mode != "direct":
        raise UserInputError(f"unknown resize mode {mode!r}; expected 'direct' or 'center_crop'")
    if tuple(images.shape[-2:]) == (h, w):
        return images
    return F.interpolate(images, size=(h, w), mode="bilinear", antialias=True, align_corners=False)


def preprocess_views(
    frames: dict[str, np.ndarray],
    cameras: Sequence[str],
    sizes: Sequence[tuple[int, int]],
    mode: Literal["direct", "center_crop"] = "direct",
) -> list[Any]:
    """Model inputs for each view: frames {key: uint8 [n, H, W, 3]} -> list of float32 [n, 3, h, w] in [-1, 1]."""
    if len(cameras) != len(sizes):
        raise UserInputError(f"expected one size per camera, got {len(cameras)} cameras and {len(sizes)} sizes")
    missing = [c for c in cameras if c not in frames]
    if missing:
        raise UserInputError(
            f"camera {missing[0]!r} has no frames (decoded: {', '.join(frames)}); decode it with frames(cameras=...)"
        )
    return [resize_views(to_model_range(frames[c]), size, mode) for c, size in zip(cameras, sizes, strict=True)]


def vjepa_clip_frame_ids(frame_ids: Sequence[int]) -> list[tuple[int, int]]:
    """(previous, current) frame ids of each LIBERO V-JEPA clip; at frame 0 the current frame twice."""
    bad = [t for t in frame_ids if int(t) < 0]
    if bad:
        raise UserInputError(f"expected frame ids >= 0, got {bad[0]}")
    return [(max(int(t) - 1, 0), int(t)) for t in frame_ids]


def vjepa_clip(previous: Any, current: Any) -> Any:
    """Stack two frames [B, 3, H, W] into a V-JEPA clip [B, 3, 2, H, W] (previous first)."""
    if previous.shape != current.shape or previous.ndim != 4:
        raise UserInputError(
            f"expected two [B, 3, H, W] batches of one shape, got {tuple(previous.shape)} and {tuple(current.shape)}"
        )
    return torch.stack([previous, current], dim=2)  # (B, 3, T=2, H, W)


# ---------------------------------------------------------------------- normalisation statistics
NORMALIZATION_MODES: tuple[str, ...] = ("z-score", "min/max", "q01/q99")
# The smallest z-score scale the toolkit's training writes (a constant channel stays finite).
STD_FLOOR = 1e-3


@dataclass(frozen=True)
class NormalizationStats:
    """Per-channel normalisation of actions or state, as stored in ``checkpoint_normalization``."""

    mode: str  # "z-score" (center = mean, scale = std), "min/max" or "q01/q99" (center = low, scale = high)
    center: tuple[float, ...]  # mean, or the low bound
    scale: tuple[float, ...]  # std, or the high bound
    zscore_exclude_dims: tuple[int, ...] = ()  # z-score only: channels passed through unnormalised
    clip: float | None = None  # bound on normalised values (state: 5.0 in the release); None = no clamp

    def __post_init__(self) -> None:
        if self.mode not in NORMALIZATION_MODES:
            raise UserInputError(
                f"normalisation mode must be one of {NORMALIZATION_MODES}, got {self.mode!r}"
            )
        if len(self.center) == 0 or len(self.center) != len(self.scale):
            raise UserInputError(
                f"normalisation center and scale must be non-empty and of one length, got "
                f"{len(self.center)} and {len(self.scale)}"
            )
        if not all(math.isfinite(x) for x in (*self.center, *self.scale)):
            raise UserInputError("normalisation center/scale contain a non-finite value; fix the statistics")
        bad = [d for d in self.zscore_exclude_dims if not 0 <= d < len(self.center)]
        if bad:
            raise UserInputError(f"zscore_exclude_dims {bad} are outside 0..{len(self.center) - 1}")
        if self.clip is not None and not self.clip > 0:
            raise UserInputError(f"normalisation clip must be > 0 or None, got {self.clip!r}")

    @classmethod
    def from_dict(cls, entry: dict[str, Any]) -> NormalizationStats:
        """Build from one ``checkpoint_normalization`` entry (``{"mode", "center", "scale", ...}``)."""
        missing = [k for k in ("mode", "center", "scale") if k not in entry]
        if missing:
            raise UserInputError(
                f"normalisation entry lacks {missing}; expected keys mode, center, scale "
                f"(optional zscore_exclude_dims, clip), got {sorted(entry)}"
            )
        clip = entry.get("clip")
        return cls(
            mode=str(entry["mode"]).lower(),
            center=tuple(float(x) for x in torch.as_tensor(entry["center"]).flatten().tolist()),
            scale=tuple(float(x) for x in torch.as_tensor(entry["scale"]).flatten().tolist()),
            zscore_exclude_dims=tuple(int(d) for d in entry.get("zscore_exclude_dims", ())),
            clip=None if clip is None else float(clip),
        )

    def _tensors(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if x.shape[-1] != len(self.center):
            raise UserInputError(
                f"last axis has {x.shape[-1]} channels but the statistics have {len(self.center)}"
            )
        work = torch.promote_types(x.dtype, torch.float32)
        center = torch.tensor(self.center, dtype=work, device=x.device)
        scale = torch.tensor(self.scale, dtype=work, device=x.device)
        return x.to(work), center, scale

    def _excluded(self, out: torch.Tensor, raw: torch.Tensor) -> torch.Tensor:
        if self.mode != "z-score" or not self.zscore_exclude_dims:
            return out
        keep = torch.zeros(raw.shape[-1], dtype=torch.bool, device=raw.device)
        keep[list(self.zscore_exclude_dims)] = True
        return torch.where(keep, raw, out)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """Physical ``[..., C]`` -> normalised ``[..., C]`` (then clamped to +-clip if set).

        z-score: ``(x - mean) / (std + 1e-8)``. Bounds: ``(x - lo) * 2 / (hi - lo) - 1``; a
        channel with ``hi - lo < 1e-4`` becomes ``x - lo`` instead of dividing by ~0.
        """
        xw, center, scale = self._tensors(x)
        if self.mode == "z-score":
            out = self._excluded((xw - center) / (scale + 1e-8), xw)
        else:
            span = scale - center
            valid = span >= 1e-4
            safe = torch.where(valid, span, torch.full_like(span, 2.0))
            out = torch.where(valid, (xw - center) * (2.0 / safe) - 1.0, xw - center)
        if self.clip is not None:
            out = out.clamp(-self.clip, self.clip)
        return out

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised ``[..., C]`` -> physical ``[..., C]``, the inverse of :meth:`normalize` (before its clamp)."""
        xw, center, scale = self._tensors(x)
        if self.mode == "z-score":
            out = self._excluded(xw * (scale + 1e-8) + center, xw)
        else:
            span = scale - center
            valid = span >= 1e-4
            out = torch.where(valid, (xw + 1.0) * (span / 2.0) + center, xw + center)
        return out


def check_normalization(norm: Any) -> dict[str, Any] | None:
    """Validate ``checkpoint_normalization`` ({"action": {...}, "proprio": {...}}); None passes."""
    if norm is None:
        return None
    if not isinstance(norm, Mapping):
        raise UserInputError(f"checkpoint_normalization is a {type(norm).__name__}; expected a dict")
    for name, entry in norm.items():
        if name not in ("action", "proprio"):
            raise UserInputError(f"checkpoint_normalization has entry {name!r}; expected 'action' and/or 'proprio'")
        if not isinstance(entry, Mapping) or entry.get("mode") not in NORMALIZATION_MODES:
            mode = entry.get("mode") if isinstance(entry, Mapping) else entry
            raise UserInputError(
                f"checkpoint_normalization.{name}.mode is {mode!r}; expected one of {NORMALIZATION_MODES}"
            )
        for part in ("center", "scale"):
            if part not in entry:
                raise UserInputError(f"checkpoint_normalization.{name} has no {part!r}; it needs center and scale")
        if RELATIVE_KEY in entry:
            dims = entry[RELATIVE_KEY]
            width = len(entry["center"]) if isinstance(entry["center"], Sequence) else 0
            if name != "action" or not isinstance(dims, Sequence) or isinstance(dims, str) or not all(
                isinstance(d, int) and not isinstance(d, bool) and 0 <= d < width for d in dims
            ) or len(set(dims)) != len(dims):
                raise UserInputError(
                    f"checkpoint_normalization.{name}.{RELATIVE_KEY} is {dims!r}; expected, on the action entry only, "
                    f"distinct channel indices in 0..{max(width - 1, 0)}"
                )
    return dict(norm)


# Action channels stored relative to the state at the chunk's first frame (checkpoint_normalization.action):
# channel d of every action in a chunk a_{t:t+H} is kept as a_d - s_d(t), the state's channel d at frame t.
RELATIVE_KEY = "relative_to_state"


def relative_dims(entry: Mapping[str, Any] | None) -> tuple[int, ...]:
    """The action channels an entry stores relative to the state (() for absolute actions, the release's)."""
    return tuple(int(d) for d in (entry or {}).get(RELATIVE_KEY, ()))


def chunk_to_relative(chunk: np.ndarray, state: np.ndarray, dims: Sequence[int]) -> np.ndarray:
    """Absolute action chunks [n, H, A] -> stored form: channels ``dims`` minus the state [n, P] they start from."""
    out = np.array(chunk, dtype=np.float64)
    if dims:
        d = list(dims)
        out[..., d] -= np.asarray(state, dtype=np.float64)[:, None, d]
    return out


def chunk_from_relative(chunk: np.ndarray, state: np.ndarray, dims: Sequence[int]) -> np.ndarray:
    """The inverse of :func:`chunk_to_relative`: stored chunks [n, H, A] -> absolute targets, in ``chunk``'s dtype."""
    out = np.array(chunk)
    if dims:
        d = list(dims)
        out[..., d] = (out[..., d].astype(np.float64) + np.asarray(state, dtype=np.float64)[:, None, d]).astype(out.dtype)
    return out


def zscore_entry(x: np.ndarray) -> dict[str, Any]:
    """A z-score ``checkpoint_normalization`` entry for the rows of ``x`` [n, C]."""
    x = np.asarray(x, dtype=np.float64)
    mean = x.mean(axis=0)
    std = np.maximum(x.std(axis=0), STD_FLOOR)
    return {"mode": "z-score", "center": [float(v) for v in mean], "scale": [float(v) for v in std]}


def apply_zscore(x: np.ndarray, entry: dict[str, Any]) -> np.ndarray:
    """(x - center) / scale, float32."""
    c = np.asarray(entry["center"], dtype=np.float64)
    s = np.asarray(entry["scale"], dtype=np.float64)
    return ((np.asarray(x, dtype=np.float64) - c) / s).astype(np.float32)
