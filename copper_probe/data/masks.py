"""Segmentation mask folders: what ``simulate --masks`` writes, and what a user supplies for real data.

A mask folder ``DIR`` holds::

    DIR/info.json                       {"classes": ["background", "manipulated_object", "target", "gripper"], ...}
    DIR/episode_000000/<camera>.npz     array "mask": uint8 [T, H, W], one file per camera
    DIR/episode_000001.npz              or one file per episode: one uint8 [T, H, W] array per camera

``classes`` lists the class names, index = class id (at most 256 classes). An
episode is the dataset's episode index (``episode_{index:06d}``); ``<camera>`` is the
camera's short name (``cam_high``) or its full dataset key
(``observation.images.cam_high``), both in the file name and as the array name of a
per-episode file. Mask t belongs to frame t of the episode, at the frame's size as
stored in the dataset (H, W of the camera), so a folder has one mask per frame.
Other keys of ``info.json`` (``cameras``, ``layout``) are ignored. Files are read
without pickle.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import zipfile
from pathlib import Path

import numpy as np
import torch

from copper_probe.errors import UserInputError
from copper_probe.io.features import read_npz

logger = logging.getLogger(__name__)

MASK_INFO = "info.json"
MASK_ARRAY = "mask"  # array name in a per-camera file
MAX_CLASSES = 256


def _short(camera_key: str) -> str:
    return camera_key.rsplit(".", 1)[-1]


@dataclasses.dataclass(frozen=True)
class MaskSet:
    """One mask folder (one dataset's episodes)."""

    root: Path  # the folder
    classes: tuple[str, ...]  # class names, index = class id
    info_sha256: str  # SHA-256 of info.json
    _hashes: dict[str, str] = dataclasses.field(default_factory=dict, compare=False, repr=False)

    def candidates(self, episode_index: int, camera_key: str) -> list[tuple[Path, tuple[str, ...]]]:
        """(file, array names tried in it) for one episode's camera, in the order they are looked up."""
        ep = f"episode_{int(episode_index):06d}"
        short = _short(camera_key)
        names = tuple(dict.fromkeys((short, camera_key)))
        return [
            *((self.root / ep / f"{n}.npz", (MASK_ARRAY,)) for n in names),
            (self.root / f"{ep}.npz", names),
        ]

    def load(self, episode_index: int, camera_key: str, size: tuple[int, int] | None = None,
             length: int | None = None) -> torch.Tensor:  # fmt: skip
        """The masks of one episode's camera: uint8 [T, H, W].

        Args:
            episode_index: the dataset's episode index.
            camera_key: the dataset camera key (or its short name).
            size: the camera's frame size (H, W); the masks must match it.
            length: the episode's number of frames; the masks must have one each.

        Raises:
            UserInputError: no file, an unreadable file, wrong dtype, shape or size, a
                class id past the class list.
        """
        tried = self.candidates(episode_index, camera_key)
        for path, names in tried:
            if not path.is_file():
                continue
            array, name = self._read(path, names)
            if array is not None:
                return self._check(array, f"{path}:{name}", camera_key, size, length)
        first, per_episode = tried[0][0], tried[-1][0]
        raise UserInputError(
            f"no mask for episode {episode_index} camera {camera_key}: expected {first} (array '{MASK_ARRAY}' uint8 "
            f"[T, H, W]) or {per_episode} with an array '{_short(camera_key)}', found neither; write the masks in this "
            "layout (see 'copper-probe focus --help') or pass the right --masks folder"
        )

    def _read(self, path: Path, names: tuple[str, ...]) -> tuple[np.ndarray | None, str]:
        try:
            with zipfile.ZipFile(path) as zf:
                held = [n[: -len(".npy")] for n in zf.namelist() if n.endswith(".npy")]
            name = next((n for n in names if n in held), None)
            if name is None:
                if len(names) > 1:  # a per-episode file without this camera
                    return None, ""
                raise UserInputError(
                    f"{path} holds arrays {', '.join(held) or 'none'}; expected one named '{names[0]}' "
                    "(uint8 [T, H, W]); rename the array"
                )
            # Headers first: a declared size that the entry does not hold, or that exceeds memory, is refused unread.
            array = read_npz(path, keys=(name,))[name]
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            if isinstance(exc, UserInputError):
                raise
            raise UserInputError(
                f"{path} is not a readable .npz mask file ({type(exc).__name__}: {exc}); write it with numpy.savez "
                "of uint8 arrays"
            ) from None
        self._hashes[str(path.relative_to(self.root))] = _sha256(path)
        return array, name

    def _check(self, array: np.ndarray, where: str, camera_key: str, size: tuple[int, int] | None,
               length: int | None) -> torch.Tensor:  # fmt: skip
        if array.ndim != 3:
            raise UserInputError(
                f"mask {where} has shape {array.shape}; expected [frames, height, width] (one uint8 mask per frame)"
            )
        if array.dtype != np.uint8:
            if array.dtype.kind not in "iub":
                raise UserInputError(f"mask {where} has dtype {array.dtype}; expected uint8 class ids")
            if array.size and (int(array.min()) < 0 or int(array.max()) > 255):
                raise UserInputError(f"mask {where} holds values outside 0..255; expected uint8 class ids")
            array = array.astype(np.uint8)
        t, h, w = (int(s) for s in array.shape)
        if size is not None and (h, w) != (int(size[0]), int(size[1])):
            raise UserInputError(
                f"mask {where} is {h}x{w} but camera {camera_key} frames are {size[0]}x{size[1]}: expected masks at "
                f"the frame size; render or resize the masks to {size[0]}x{size[1]} (nearest neighbour)"
            )
        if length is not None and t != length:
            raise UserInputError(
                f"mask {where} has {t} frames but the episode has {length}: expected one mask per frame; write a "
                "mask for every frame"
            )
        top = int(array.max()) if array.size else 0
        if top >= len(self.classes):
            raise UserInputError(
                f"mask {where} holds class id {top}, but {self.root / MASK_INFO} names {len(self.classes)} classes "
                f"(ids 0..{len(self.classes) - 1}: {', '.join(self.classes)}); add the class to 'classes'"
            )
        return torch.from_numpy(np.ascontiguousarray(array))

    def record(self) -> dict[str, object]:
        """Provenance: the folder, its classes and one hash of info.json and every mask file read so far."""
        digest = hashlib.sha256(self.info_sha256.encode())
        for rel in sorted(self._hashes):
            digest.update(f"\n{rel}\t{self._hashes[rel]}".encode())
        return {"path": str(self.root), "classes": list(self.classes), "files_read": len(self._hashes),
                "sha256": digest.hexdigest()}  # fmt: skip


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def open_masks(root: str | os.PathLike[str]) -> MaskSet:
    """Open a mask folder (see the module docstring).

    Raises:
        UserInputError: no folder, no or invalid ``info.json``.
    """
    root = Path(root)
    info_path = root / MASK_INFO
    if not root.is_dir():
        raise UserInputError(
            f"mask folder {root} does not exist; expected a folder with {MASK_INFO} and episode_XXXXXX mask files "
            "('copper-probe simulate --masks' writes DS/masks)"
        )
    if not info_path.is_file():
        raise UserInputError(
            f"{root} has no {MASK_INFO}: expected one with the class names, e.g. "
            '{"classes": ["background", "manipulated_object", "target", "gripper"]}; write it beside the masks'
        )
    try:
        info = json.loads(info_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserInputError(f"{info_path} is not valid JSON ({exc}); fix or rewrite it") from None
    classes = info.get("classes") if isinstance(info, dict) else None
    if (not isinstance(classes, list) or not classes or not all(isinstance(c, str) and c for c in classes)
            or len(set(classes)) != len(classes) or len(classes) > MAX_CLASSES):  # fmt: skip
        raise UserInputError(
            f"{info_path}: expected 'classes', a list of 1 to {MAX_CLASSES} distinct non-empty names (index = class "
            f"id), got {classes!r}"
        )
    logger.debug("mask folder %s: classes %s", root, classes)
    return MaskSet(root=root, classes=tuple(classes), info_sha256=_sha256(info_path))
