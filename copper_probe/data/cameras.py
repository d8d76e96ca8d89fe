"""Which dataset camera feeds which model view.

A checkpoint names its views by key (``cam_high``, ``images.image``, …); a dataset
names its cameras by full feature key (``observation.images.cam_high``). A view
matches the camera whose key is the view's key or ends with ``.<view key>``; the
released presets' view orders are :data:`VIEW_PRESETS`.
"""

from __future__ import annotations

from collections.abc import Sequence

from copper_probe.errors import UserInputError

# Camera order of each released preset (REFERENCE.md section 2), as key suffixes.
VIEW_PRESETS: dict[str, tuple[str, ...]] = {
    "libero": ("images.image", "images.wrist_image"),
    "robotwin": ("cam_high", "cam_left_wrist", "cam_right_wrist"),
    "realrobot": ("front", "right", "left"),
}


# Per-view model input sizes (H, W) of each preset (REFERENCE.md section 2).
VIEW_SIZES: dict[str, tuple[tuple[int, int], ...]] = {
    "libero": ((224, 224), (224, 224)),
    "robotwin": ((256, 320), (128, 160), (128, 160)),
    "realrobot": ((256, 320), (128, 160), (128, 160)),
}


def map_cameras(available: Sequence[str], views: Sequence[str]) -> list[str]:
    """The dataset camera key for each view name, in the order of ``views``.

    A view matches a key that equals it or ends with ``"." + view`` (so ``image``
    matches ``observation.images.image`` but not ``observation.images.wrist_image``).
    """
    listing = ", ".join(available) if available else "none"
    keys: list[str] = []
    for view in views:
        if view in available:
            keys.append(view)
            continue
        matches = [k for k in available if k.endswith("." + view)]
        if not matches:
            raise UserInputError(
                f"camera {view!r} is not in the dataset (cameras: {listing}); give one of those keys or a suffix of one"
            )
        if len(matches) > 1:
            raise UserInputError(f"camera {view!r} matches several cameras ({', '.join(matches)}); give the full key")
        keys.append(matches[0])
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        raise UserInputError(
            f"camera {repeated[0]!r} is given for two views ({', '.join(views)}); name each camera once"
        )
    return keys


def preset_cameras(available: Sequence[str], preset: str) -> list[str]:
    """The dataset camera keys in the view order of a released preset (``libero``, ``robotwin``, ``realrobot``)."""
    if preset not in VIEW_PRESETS:
        raise UserInputError(f"unknown preset {preset!r}; expected one of {', '.join(VIEW_PRESETS)}")
    return map_cameras(available, VIEW_PRESETS[preset])
