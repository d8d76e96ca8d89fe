"""The model's input processing (REFERENCE.md section 4): frames as a checkpoint sees them.

Resize with antialias (directly or after a centre crop), scale to [-1, 1], and the
LIBERO two-frame V-JEPA clip. Dataset frames are used as stored: the 180° rotation
and centre crop of the release's evaluation apply to simulator renders, not here.
Extraction, training, the closed loop and ``verify`` all prepare frames with these.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from copper_probe.errors import UserInputError


def to_model_range(images: Any) -> Any:
    """uint8 images [..., H, W, 3] as float32 [..., 3, H, W] in [-1, 1] (x·2/255 − 1)."""
    import torch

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
    import torch
    import torch.nn.functional as F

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
    import torch

    if previous.shape != current.shape or previous.ndim != 4:
        raise UserInputError(
            f"expected two [B, 3, H, W] batches of one shape, got {tuple(previous.shape)} and {tuple(current.shape)}"
        )
    return torch.stack([previous, current], dim=2)  # (B, 3, T=2, H, W)
