"""Import MuJoCo with a working offscreen OpenGL backend.

MuJoCo and PyOpenGL fix their backend when first imported, so a failed EGL context
cannot be swapped for OSMesa inside the same process. When ``MUJOCO_GL`` is unset the
EGL backend is therefore tried once in a child process first; if it cannot make a
context, ``MUJOCO_GL=osmesa`` is used instead and a warning says why. A backend the
user set in ``MUJOCO_GL`` is used as given.
"""

from __future__ import annotations

import functools
import logging
import os
import subprocess
import sys
from types import ModuleType

from copper_probe.errors import UserInputError

logger = logging.getLogger(__name__)

_PROBE = (
    "import mujoco\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\"1\"/></worldbody></mujoco>')\n"
    "r = mujoco.Renderer(m, 8, 8)\n"
    "r.update_scene(mujoco.MjData(m))\n"
    "r.render()\n"
    "r.close()\n"
)


def _probe(backend: str) -> str | None:
    """None if ``backend`` renders in a fresh process, else the reason it does not."""
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        done = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120, check=False
        )
    except subprocess.TimeoutExpired:
        return f"{backend}: no context within 120 s"
    if done.returncode == 0:
        return None
    lines = [line for line in done.stderr.strip().splitlines() if line.strip()]
    return f"{backend}: {lines[-1] if lines else f'exit code {done.returncode}'}"


@functools.cache
def load_mujoco() -> ModuleType:
    """The ``mujoco`` module, imported with a rendering backend that works here."""
    if "mujoco" not in sys.modules and not os.environ.get("MUJOCO_GL"):
        egl_error = _probe("egl")
        if egl_error is None:
            os.environ["MUJOCO_GL"] = "egl"
            os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        else:
            osmesa_error = _probe("osmesa")
            if osmesa_error is not None:
                raise UserInputError(
                    f"offscreen rendering is unavailable: expected EGL or OSMesa to make an OpenGL context, got "
                    f"{egl_error}; {osmesa_error}. Install libegl1 (or libosmesa6) or set MUJOCO_GL to a working backend"
                )
            logger.warning("EGL rendering failed (%s); falling back to MUJOCO_GL=osmesa (software, slower)", egl_error)
            os.environ["MUJOCO_GL"] = "osmesa"
            os.environ["PYOPENGL_PLATFORM"] = "osmesa"
    import mujoco

    logger.debug("mujoco %s with MUJOCO_GL=%s", mujoco.__version__, os.environ.get("MUJOCO_GL"))
    return mujoco
