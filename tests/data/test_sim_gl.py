"""Choosing the offscreen OpenGL backend: EGL first, OSMesa when EGL cannot make a context."""

from __future__ import annotations

import os
import subprocess
import sys

from copper_probe.data.sim._gl import _probe

_SCRIPT = """
import logging, sys
logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
from copper_probe.errors import UserInputError
from copper_probe.data.sim._gl import load_mujoco
try:
    load_mujoco()
except UserInputError as exc:
    print("ERROR", exc)
    sys.exit(3)
from copper_probe.data.sim.env import make_env
with make_env("touch_green", "libero", 0, image_sizes={"image": (16, 16), "wrist_image": (16, 16)}) as env:
    print("RENDERED", env.render()["image"].shape)
"""


def _run(extra_env: dict[str, str]) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env.update(extra_env)
    return subprocess.run([sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, timeout=300, check=False)


def test_egl_is_chosen_when_it_works():
    done = _run({})
    assert done.returncode == 0, done.stderr
    assert "RENDERED (16, 16, 3)" in done.stdout
    assert "falling back" not in done.stderr


def test_broken_egl_falls_back_to_osmesa_or_says_why():
    # An EGL vendor list that names no driver makes every EGL display fail to initialise.
    broken = {"__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent/egl_vendor.json"}
    done = _run(broken)
    osmesa_works = _probe("osmesa") is None
    if osmesa_works:
        assert done.returncode == 0, done.stderr
        assert "falling back to MUJOCO_GL=osmesa" in done.stderr
        assert "RENDERED (16, 16, 3)" in done.stdout
    else:
        assert done.returncode == 3, done.stdout + done.stderr
        assert "offscreen rendering is unavailable: expected EGL or OSMesa to make an OpenGL context" in done.stdout
        assert "egl:" in done.stdout and "osmesa:" in done.stdout and "Install libegl1" in done.stdout
