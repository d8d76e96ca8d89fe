"""Physically rendered perturbations: the same simulator state seen by a moved camera
or under different light, to compare with the image-space perturbations of
:mod:`copper_probe.data.perturbations`.

Both functions leave the environment exactly as they found it: the model's camera
and light parameters are restored and the physics state is never stepped, so an
episode can be rendered clean and perturbed frame by frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from copper_probe.data.sim.env import SimEnv
from copper_probe.errors import UserInputError


def _check_vector(name: str, value: Sequence[float], length: int) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (length,) or not np.all(np.isfinite(v)):
        raise UserInputError(f"{name}: expected {length} finite numbers, got {np.asarray(value).tolist()!r}")
    return v


def _check_cameras(env: SimEnv, cameras: Sequence[str] | None) -> tuple[str, ...]:
    if cameras is None:
        return env.cameras
    unknown = [c for c in cameras if c not in env.cameras]
    if unknown:
        raise UserInputError(f"unknown camera(s) {unknown}: expected some of {', '.join(env.cameras)}")
    return tuple(cameras)


def render_moved_camera(
    env: SimEnv,
    offset: Sequence[float] = (0.02, 0.0, 0.0),
    *,
    pan_deg: float = 0.0,
    cameras: Sequence[str] | None = None,
) -> dict[str, np.ndarray]:
    """Render ``cameras`` (all by default) with each camera moved in its own frame.

    ``offset`` is (right, up, backward) in metres in the camera's frame, so (0.02, 0, 0)
    moves every camera 2 cm to its right; ``pan_deg`` then turns it about its own up
    axis (positive turns left). Returns camera -> uint8 [H, W, 3].
    """
    mujoco = env.mujoco
    shift = _check_vector("camera offset", offset, 3)
    if not math.isfinite(pan_deg) or abs(pan_deg) > 90:
        raise UserInputError(f"pan_deg: expected a finite angle within +-90 degrees, got {pan_deg}")
    names = _check_cameras(env, cameras)
    m = env.model
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in names]
    saved_pos = m.cam_pos[ids].copy()
    saved_quat = m.cam_quat[ids].copy()
    half = math.radians(pan_deg) / 2
    pan = np.array([math.cos(half), 0.0, math.sin(half), 0.0])  # about the camera's +y (up) axis
    try:
        for k, cam_id in enumerate(ids):
            moved = np.zeros(3)
            mujoco.mju_rotVecQuat(moved, shift, saved_quat[k])  # camera frame -> parent body frame
            m.cam_pos[cam_id] = saved_pos[k] + moved
            quat = np.zeros(4)
            mujoco.mju_mulQuat(quat, saved_quat[k], pan)
            m.cam_quat[cam_id] = quat
        # Camera poses in data are derived quantities; recompute only the kinematics so
        # the physics state (and thus the rest of the episode) is untouched.
        mujoco.mj_kinematics(m, env.data)
        mujoco.mj_camlight(m, env.data)
        return env.render(names)
    finally:
        m.cam_pos[ids] = saved_pos
        m.cam_quat[ids] = saved_quat
        mujoco.mj_kinematics(m, env.data)
        mujoco.mj_camlight(m, env.data)


def render_relit(
    env: SimEnv,
    intensity: float = 0.65,
    color: Sequence[float] = (1.0, 0.85, 0.7),
    *,
    cameras: Sequence[str] | None = None,
) -> dict[str, np.ndarray]:
    """Render ``cameras`` with every light's colour multiplied by ``intensity * color`` (RGB).

    The scene's key light and the headlight are both scaled, diffuse and ambient
    alike, which is what dimming or tinting the room's lights does. Returns
    camera -> uint8 [H, W, 3].
    """
    tint = _check_vector("light color", color, 3)
    if not math.isfinite(intensity) or intensity < 0:
        raise UserInputError(f"light intensity: expected a finite number >= 0, got {intensity}")
    if np.any(tint < 0):
        raise UserInputError(f"light color: expected RGB factors >= 0, got {tint.tolist()}")
    names = _check_cameras(env, cameras)
    m = env.model
    gain = intensity * tint
    saved = (m.light_diffuse.copy(), m.light_ambient.copy(), m.light_specular.copy())
    head = m.vis.headlight
    saved_head = (head.diffuse.copy(), head.ambient.copy())
    try:
        m.light_diffuse[:] = saved[0] * gain
        m.light_ambient[:] = saved[1] * gain
        m.light_specular[:] = saved[2] * gain
        head.diffuse[:] = saved_head[0] * gain
        head.ambient[:] = saved_head[1] * gain
        return env.render(names)
    finally:
        m.light_diffuse[:], m.light_ambient[:], m.light_specular[:] = saved
        head.diffuse[:], head.ambient[:] = saved_head
