"""Mask folders (copper_probe.data.masks): both layouts read back exactly; every bad file is one clear error."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from copper_probe.data.masks import open_masks
from copper_probe.data.sim.env import MASK_CLASSES
from copper_probe.errors import UserInputError

KEY = "observation.images.cam_high"


def _folder(root: Path, classes=MASK_CLASSES) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "info.json").write_text(json.dumps({"classes": list(classes)}))
    return root


def _masks(t: int = 6, h: int = 16, w: int = 20, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 4, size=(t, h, w), dtype=np.uint8)


def test_simulate_layout_and_per_episode_files_read_back(tmp_path):
    root = _folder(tmp_path / "m")
    a, b = _masks(seed=1), _masks(seed=2)
    (root / "episode_000000").mkdir()
    np.savez(root / "episode_000000" / "cam_high.npz", mask=a)
    np.savez(root / "episode_000003.npz", **{KEY: b})  # the full key as the array name
    ms = open_masks(root)
    assert ms.classes == MASK_CLASSES
    assert torch.equal(ms.load(0, KEY, size=(16, 20), length=6), torch.from_numpy(a))
    assert torch.equal(ms.load(3, KEY, size=(16, 20)), torch.from_numpy(b))
    rec = ms.record()
    assert rec["files_read"] == 2 and rec["classes"] == list(MASK_CLASSES) and len(rec["sha256"]) == 64
    # Wider integer dtypes with valid ids are accepted as uint8.
    np.savez(root / "episode_000004.npz", cam_high=a.astype(np.int64))
    assert ms.load(4, KEY).dtype == torch.uint8


def test_missing_mask_file(tmp_path):
    ms = open_masks(_folder(tmp_path / "m"))
    with pytest.raises(UserInputError, match=r"no mask for episode 2 camera observation.images.cam_high: expected "
                                             r".*episode_000002/cam_high.npz .* or .*episode_000002.npz"):
        ms.load(2, KEY)
    np.savez(tmp_path / "m" / "episode_000002.npz", cam_left_wrist=_masks())
    with pytest.raises(UserInputError, match="no mask for episode 2"):
        ms.load(2, KEY)


def test_wrong_size_frames_dtype_and_shape(tmp_path):
    root = _folder(tmp_path / "m")
    np.savez(root / "episode_000000.npz", cam_high=_masks(h=10, w=12))
    ms = open_masks(root)
    with pytest.raises(UserInputError, match=r"is 10x12 but camera observation.images.cam_high frames are 16x20: "
                                             r"expected masks at the frame size; .* to 16x20"):
        ms.load(0, KEY, size=(16, 20))
    with pytest.raises(UserInputError, match="has 6 frames but the episode has 7"):
        ms.load(0, KEY, size=(10, 12), length=7)
    np.savez(root / "episode_000001.npz", cam_high=np.zeros((16, 20), np.uint8))
    with pytest.raises(UserInputError, match=r"shape \(16, 20\); expected \[frames, height, width\]"):
        ms.load(1, KEY)
    np.savez(root / "episode_000002.npz", cam_high=np.zeros((2, 16, 20), np.float32))
    with pytest.raises(UserInputError, match="dtype float32; expected uint8"):
        ms.load(2, KEY)
    (root / "episode_000003").mkdir()
    np.savez(root / "episode_000003" / "cam_high.npz", labels=_masks())
    with pytest.raises(UserInputError, match="holds arrays labels; expected one named 'mask'"):
        ms.load(3, KEY)
    (root / "episode_000004.npz").write_bytes(b"not a zip")
    with pytest.raises(UserInputError, match="is not a readable .npz mask file"):
        ms.load(4, KEY)


def test_unknown_class_id(tmp_path):
    root = _folder(tmp_path / "m", classes=("background", "cup"))
    m = np.zeros((3, 4, 4), np.uint8)
    m[1, 2, 2] = 7
    np.savez(root / "episode_000000.npz", cam_high=m)
    with pytest.raises(UserInputError, match=r"holds class id 7, but .*info.json names 2 classes \(ids 0..1: "
                                             r"background, cup\)"):
        open_masks(root).load(0, KEY)


def test_bad_folders(tmp_path):
    with pytest.raises(UserInputError, match="mask folder .* does not exist"):
        open_masks(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserInputError, match="has no info.json: expected one with the class names"):
        open_masks(tmp_path / "empty")
    for info in ({"classes": []}, {"classes": ["a", "a"]}, {"cameras": ["x"]}, ["a"]):
        (tmp_path / "empty" / "info.json").write_text(json.dumps(info))
        with pytest.raises(UserInputError, match="expected 'classes', a list of 1 to 256 distinct"):
            open_masks(tmp_path / "empty")
    (tmp_path / "empty" / "info.json").write_text("{")
    with pytest.raises(UserInputError, match="is not valid JSON"):
        open_masks(tmp_path / "empty")


def test_a_mask_header_declaring_more_than_it_holds_is_refused_unread(tmp_path):
    """A forged header (10^12 pixels declared, 64 bytes present) is refused before anything is allocated."""
    import io
    import zipfile

    root = _folder(tmp_path / "m")
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "|u1", "fortran_order": False, "shape": (10**6, 1000, 1000)})
    with zipfile.ZipFile(root / "episode_000000.npz", "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("cam_high.npy", buf.getvalue() + b"\0" * 64)
    with pytest.raises(UserInputError, match=r"key 'cam_high' declares shape \(1000000, 1000, 1000\) of \|u1 "
                                             r"\(1,000,000,000,000 bytes\) but its entry holds 64 bytes"):  # fmt: skip
        open_masks(root).load(0, KEY)
