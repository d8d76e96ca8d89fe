"""``copper-probe simulate`` in video mode writes the same bytes in every process.

x264's macroblock-tree rate control reads an uninitialised stack buffer on small
frames, so with it an mp4 depended on what the EGL renderer had left on the stack of
the process that simulated it; the writer therefore encodes without it.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from copper_probe.data.lerobot_write import VideoOptions, _encode_video

SIMULATE = ["--tasks", "lift_cube", "push_red_left", "--episodes-per-task", "1", "--frames", "12", "--seed", "0"]
CAMERAS = ("cam_high", "cam_left_wrist", "cam_right_wrist")


def _simulate_in_new_process(out: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "copper_probe", "simulate", str(out), *SIMULATE],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert done.returncode == 0, done.stderr


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_two_processes_write_byte_identical_video_datasets(tmp_path):
    _simulate_in_new_process(tmp_path / "a")
    _simulate_in_new_process(tmp_path / "b")
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    videos = {f"videos/observation.images.{cam}/chunk-000/file-000.mp4" for cam in CAMERAS}
    assert videos <= set(a), sorted(a)
    assert sorted(a) == sorted(b)
    differing = [name for name in a if a[name] != b[name]]
    assert differing == [], differing


def _x264_settings(path: Path) -> list[str]:
    """The option list x264 writes into its SEI message, e.g. ['cabac=1', ..., 'mbtree=0', ...]."""
    data = path.read_bytes()
    start = data.index(b"options: ") + len(b"options: ")
    return data[start : data.index(b"\x00", start)].decode("ascii").split()


def test_h264_is_encoded_single_threaded_without_macroblock_tree(tmp_path):
    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 256, size=(4, 16, 24, 3), dtype=np.uint8)]  # one episode, [T, H, W, 3]
    path = tmp_path / "v.mp4"
    _encode_video(path, frames, 10, VideoOptions(codec="h264"))
    settings = _x264_settings(path)
    assert "mbtree=0" in settings, settings
    assert "threads=1" in settings and "lookahead_threads=1" in settings, settings
    assert "keyint=2" in settings, settings
