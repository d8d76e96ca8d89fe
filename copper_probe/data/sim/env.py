"""The simulated tabletop environment: reset, step, render, masks, success.

State (float32 [5]): the arm joints ``arm_x``, ``arm_y``, ``arm_z`` (m), ``arm_yaw``
(rad), then the gripper opening, the mean of the two finger joints (m, 0 closed,
0.04 open). An action (float32 [5]) is the joint-position target of the same five
quantities for the next frame; the actuators are position servos, so a chunk
a_{t:t+H} is simply the next H commanded targets. One frame lasts ``1 / fps`` s.

Per-episode randomness (object positions and yaws, the arm's start) comes from a
generator seeded by ``seed`` alone, so ``make_env(task, layout, seed)`` followed by
the same actions reproduces a trajectory exactly.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from copper_probe.data.sim._gl import load_mujoco
from copper_probe.data.sim.scene import (
    ARM_JOINTS,
    ARM_RANGES,
    BLOCK_HALF,
    BLUE_SIZE_DEFAULT,
    BLUE_SIZE_RANGE,
    CUBE_HALF,
    FINGER_JOINTS,
    FINGER_OPEN,
    FINGER_WIDTH_DEFAULT,
    FINGER_WIDTH_RANGE,
    GRIPPER_PREFIX,
    PAD_RADIUS,
    TASK_ROLES,
    TASKS,
    Layout,
    build_mjcf,
    check_task,
    make_layout,
)
from copper_probe.errors import UserInputError

logger = logging.getLogger(__name__)

STATE_NAMES: tuple[str, ...] = ("arm_x", "arm_y", "arm_z", "arm_yaw", "gripper")
ACTION_NAMES: tuple[str, ...] = ("target_x", "target_y", "target_z", "target_yaw", "target_gripper")

# Mask classes (PROTOCOL: where attention falls).
MASK_BACKGROUND, MASK_OBJECT, MASK_TARGET, MASK_GRIPPER = 0, 1, 2, 3
MASK_CLASSES: tuple[str, ...] = ("background", "manipulated_object", "target", "gripper")

# Longest physics step (s); 10 frames per second gives 50 steps of exactly 2 ms.
_TIMESTEP = 0.002
# Sampling area of object centres (m) and the least distance between two of them, which
# leaves room for the open fingers (5.1 cm each side) beside any object.
_AREA_X = (-0.13, 0.13)
_AREA_Y = (-0.10, 0.10)
_MIN_GAP = 0.095
# Object yaws are uniform in +-30 degrees. A cube looks the same every quarter turn, so a
# range reaching +-45 degrees would put the wrap point of the grasp yaw inside the
# distribution: two nearly identical images would ask for grasps 90 degrees apart,
# which no regression on images can learn. Within +-30 degrees the grasp yaw is a
# continuous function of what the cameras show.
YAW_RANGE = math.pi / 6
# Where the arm's tool centre starts (m): x, y, z ranges per start region (``simulate --arm-start``).
# ``over``: over the back of the objects' area, so some objects start right below the tool, where
# neither the wrist camera (it looks ahead and down) shows them nor the data show much approach.
# ``behind``: behind the objects' area (its back edge is y = 0.10), so every object starts at
# least 7 cm away in y and every episode begins with an approach the cameras can follow.
ARM_STARTS: dict[str, tuple[tuple[float, float], ...]] = {
    "over": ((-0.06, 0.06), (0.08, 0.14), (0.16, 0.22)),
    "behind": ((-0.06, 0.06), (0.17, 0.22), (0.16, 0.22)),
}
ARM_START_DEFAULT = "over"
_MOVABLE = ("red_block", "blue_block", "cube")
_PLACED = ("red_block", "blue_block", "cube", "target_pad")


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


class SimEnv:
    """One task in one camera layout; see the module docstring for state and actions."""

    def __init__(self, task: str, layout: Layout, seed: int, fps: int = 10, blue_size: float = BLUE_SIZE_DEFAULT,
                 arm_start: str = ARM_START_DEFAULT, push_mark: bool = False,
                 finger_width: float = FINGER_WIDTH_DEFAULT) -> None:  # fmt: skip
        check_task(task)
        check_arm_start(arm_start)
        check_finger_width(finger_width)
        self.finger_width = float(finger_width)
        check_push_mark(push_mark)
        self.arm_start = arm_start
        # The mark is drawn only where it says something: the push task's start footprint of the red block.
        self.push_mark = push_mark and task == "push_red_left"
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
            raise UserInputError(f"seed: expected a non-negative integer, got {seed!r}")
        if not isinstance(fps, int) or not 1 <= fps <= 50:
            raise UserInputError(f"fps: expected an integer from 1 to 50, got {fps!r}")
        check_blue_size(blue_size)
        self.blue_half = float(blue_size) / 2
        # A wider blue block reaches further at any yaw (its half-diagonal grows by √2 × the extra half-width):
        # keep its gaps to the others, and the push path, as wide as the default cube's.
        self._wider = {b: (self.blue_half - BLOCK_HALF) * math.sqrt(2) if b == "blue_block" else 0.0 for b in _PLACED}
        extra = np.array([self._wider[b] for b in _PLACED])
        self._extra_gap = extra[:, None] + extra[None, :]
        mujoco = load_mujoco()
        self.mujoco = mujoco
        self.task = task
        self.instruction = TASKS[task]
        self.layout = layout
        self.cameras = layout.cameras
        self.seed = int(seed)
        self.fps = fps
        # Whole physics steps of at most 2 ms per frame, so a frame lasts exactly 1 / fps.
        self.substeps = math.ceil(1.0 / (fps * _TIMESTEP) - 1e-9)
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(layout, self.blue_half, push_mark=self.push_mark,
                                                            finger_width=self.finger_width))  # fmt: skip
        self.model.opt.timestep = 1.0 / (fps * self.substeps)
        self.data = mujoco.MjData(self.model)
        m = self.model
        name = mujoco.mj_name2id
        obj = mujoco.mjtObj
        self._arm_qpos = np.array([m.jnt_qposadr[name(m, obj.mjOBJ_JOINT, j)] for j in ARM_JOINTS])
        self._finger_qpos = np.array([m.jnt_qposadr[name(m, obj.mjOBJ_JOINT, j)] for j in FINGER_JOINTS])
        self._body = {b: name(m, obj.mjOBJ_BODY, b) for b in (*_PLACED, "arm_wrist")}
        self._mark = name(m, obj.mjOBJ_BODY, "push_mark") if self.push_mark else -1
        self._free_qpos = {b: m.jnt_qposadr[name(m, obj.mjOBJ_JOINT, b)] for b in _MOVABLE}
        self._finger_geoms = {name(m, obj.mjOBJ_GEOM, f"{GRIPPER_PREFIX}{f}") for f in FINGER_JOINTS}
        self._geom_class = self._mask_lookup()
        self._renderers: dict[tuple[int, int], Any] = {}
        self.start: dict[str, np.ndarray] = {}
        self.ever_succeeded = False
        self.frame = 0
        self.reset()

    def _mask_lookup(self) -> np.ndarray:
        """Mask class per geom id, [ngeom] uint8."""
        mujoco, m = self.mujoco, self.model
        manipulated, target = TASK_ROLES[self.task]
        classes = np.zeros(m.ngeom, np.uint8)
        for g in range(m.ngeom):
            gname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
            if gname.startswith(GRIPPER_PREFIX):
                classes[g] = MASK_GRIPPER
            elif manipulated is not None and gname == manipulated:
                classes[g] = MASK_OBJECT
            elif target is not None and gname == target:
                classes[g] = MASK_TARGET
        return classes

    # ------------------------------------------------------------------ episode
    def reset(self) -> np.ndarray:
        """Put the scene in this seed's start configuration; returns the state [5] float32."""
        mujoco, m, d = self.mujoco, self.model, self.data
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, 0x5C3E])))
        mujoco.mj_resetData(m, d)
        positions = self._sample_positions(rng)
        for body, (x, y) in positions.items():
            yaw = float(rng.uniform(-YAW_RANGE, YAW_RANGE))
            if body == "target_pad":
                m.body_pos[self._body[body]] = (x, y, 0.0012)
                continue
            half = CUBE_HALF if body == "cube" else BLOCK_HALF
            adr = self._free_qpos[body]
            d.qpos[adr : adr + 3] = (x, y, half)
            d.qpos[adr + 3 : adr + 7] = _yaw_quat(yaw)
        # The same three draws for every start region, so a seed places the objects alike in each.
        start_arm = np.array([*(rng.uniform(lo, hi) for lo, hi in ARM_STARTS[self.arm_start]), 0.0], dtype=np.float64)
        d.qpos[self._arm_qpos] = start_arm
        d.qpos[self._finger_qpos] = FINGER_OPEN
        d.ctrl[:] = (*start_arm, FINGER_OPEN, FINGER_OPEN)
        if self.push_mark:
            rx, ry = positions["red_block"]
            m.body_pos[self._mark] = (rx, ry, 0.0005)
            adr = self._free_qpos["red_block"]
            m.body_quat[self._mark] = d.qpos[adr + 3 : adr + 7]  # the block's start yaw: the mark is its footprint
        mujoco.mj_forward(m, d)
        self.start = {b: self.body_position(b).copy() for b in _PLACED}
        self.ever_succeeded = False
        self.frame = 0
        return self.state()

    def _sample_positions(self, rng: np.random.Generator) -> dict[str, tuple[float, float]]:
        # Rejection sampling; the push task also keeps the red block's path to the left
        # and its right side clear.
        for _ in range(10_000):
            placed: dict[str, tuple[float, float]] = {}
            for body in _PLACED:
                if body == "red_block" and self.task == "push_red_left":
                    xy = (float(rng.uniform(0.0, 0.13)), float(rng.uniform(*_AREA_Y)))
                else:
                    xy = (float(rng.uniform(*_AREA_X)), float(rng.uniform(*_AREA_Y)))
                placed[body] = xy
            points = np.array(list(placed.values()))  # [4, 2]
            gaps = np.linalg.norm(points[:, None] - points[None], axis=-1) + np.eye(len(points))
            if (gaps - self._extra_gap).min() < _MIN_GAP:
                continue
            if self.task == "push_red_left":
                rx, ry = placed["red_block"]
                if any(
                    rx - 0.20 < x < rx + 0.10 and abs(y - ry) < 0.07 + self._wider[b]
                    for b, (x, y) in placed.items() if b != "red_block"
                ):  # fmt: skip
                    continue
            return placed
        raise RuntimeError("could not place the objects apart; the sampling area is too small")

    def state(self) -> np.ndarray:
        """[5] float32: arm_x, arm_y, arm_z, arm_yaw, gripper opening."""
        q = self.data.qpos
        return np.array([*q[self._arm_qpos], q[self._finger_qpos].mean()], dtype=np.float32)

    def step(self, action: np.ndarray) -> np.ndarray:
        """Command the targets ``action`` [5] for one frame; returns the new state [5] float32."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (5,):
            raise UserInputError(f"action: expected shape [5] ({', '.join(ACTION_NAMES)}), got {list(a.shape)}")
        if not np.all(np.isfinite(a)):
            raise UserInputError(f"action: expected finite numbers, got {a.tolist()}")
        lows = np.array([r[0] for r in ARM_RANGES] + [0.0])
        highs = np.array([r[1] for r in ARM_RANGES] + [FINGER_OPEN])
        a = np.clip(a, lows, highs)
        self.data.ctrl[:] = (*a[:4], a[4], a[4])
        mujoco = self.mujoco
        for _ in range(self.substeps):
            mujoco.mj_step(self.model, self.data)
        # mj_step leaves positions, contacts and cameras one substep behind qpos; bring
        # them up to date so render, success and state all describe the same instant.
        mujoco.mj_forward(self.model, self.data)
        self.frame += 1
        if self.success():
            self.ever_succeeded = True
        return self.state()

    # --------------------------------------------------------------- geometry
    def body_position(self, body: str) -> np.ndarray:
        """World position [3] of ``body`` (an object name, or ``arm_wrist`` for the tool centre)."""
        return self.data.xpos[self._body[body]]

    def body_yaw(self, body: str) -> float:
        """Rotation of ``body`` about the vertical (rad)."""
        xmat = self.data.xmat[self._body[body]].reshape(3, 3)  # (3, 3) body-to-world rotation
        return math.atan2(xmat[1, 0], xmat[0, 0])

    def tool_position(self) -> np.ndarray:
        """World position [3] of the point between the fingertips."""
        return self.body_position("arm_wrist").copy()

    def gripper_contacts(self, body: str) -> int:
        """How many finger geoms touch ``body`` now."""
        target_geom = self.model.body_geomadr[self._body[body]]
        touching = set()
        for i in range(self.data.ncon):
            c = self.data.contact[i]
            pair = {int(c.geom1), int(c.geom2)}
            if target_geom in pair:
                touching |= pair & self._finger_geoms
        return len(touching)

    # ---------------------------------------------------------------- success
    def success(self) -> bool:
        """Whether the task's goal holds in the current state."""
        if self.task == "push_red_left":
            now, start = self.body_position("red_block"), self.start["red_block"]
            return bool(start[0] - now[0] >= 0.07 and abs(now[2] - BLOCK_HALF) < 0.005)
        if self.task == "lift_cube":
            return bool(self.body_position("cube")[2] >= CUBE_HALF + 0.06)
        if self.task == "stack_red_on_blue":
            red, blue = self.body_position("red_block"), self.body_position("blue_block")
            return bool(
                np.linalg.norm(red[:2] - blue[:2]) < self.blue_half
                and abs(red[2] - (blue[2] + 2 * BLOCK_HALF)) < 0.006
                and abs(blue[2] - BLOCK_HALF) < 0.004
                and self.gripper_contacts("red_block") == 0
            )
        pad, tool = self.body_position("target_pad"), self.tool_position()
        # The finger bottoms lie 12 mm below the tool centre.
        return bool(np.linalg.norm(tool[:2] - pad[:2]) < PAD_RADIUS and tool[2] - 0.012 < 0.006)

    # -------------------------------------------------------------- rendering
    def _renderer(self, camera: str) -> Any:
        size = self.layout.size(camera)
        if size not in self._renderers:
            self._renderers[size] = self.mujoco.Renderer(self.model, height=size[0], width=size[1])
        return self._renderers[size]

    def render(self, cameras: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """RGB images of ``cameras`` (default all, in layout order), camera -> uint8 [H, W, 3]."""
        images = {}
        for cam in self.cameras if cameras is None else cameras:
            r = self._renderer(cam)
            r.update_scene(self.data, camera=cam)
            images[cam] = r.render().copy()
        return images

    def render_masks(self) -> dict[str, np.ndarray]:
        """Every camera's segmentation, camera -> uint8 [H, W] of :data:`MASK_CLASSES` indices."""
        masks = {}
        geom_type = int(self.mujoco.mjtObj.mjOBJ_GEOM)
        for cam in self.cameras:
            r = self._renderer(cam)
            r.enable_segmentation_rendering()
            try:
                r.update_scene(self.data, camera=cam)
                seg = r.render()  # [H, W, 2]: object id, object type; -1 where nothing was drawn
            finally:
                r.disable_segmentation_rendering()
            ids, types = seg[..., 0], seg[..., 1]
            is_geom = (types == geom_type) & (ids >= 0)
            mask = np.zeros(ids.shape, np.uint8)
            mask[is_geom] = self._geom_class[ids[is_geom]]
            masks[cam] = mask
        return masks

    def close(self) -> None:
        """Free the OpenGL contexts."""
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    def __enter__(self) -> SimEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def check_arm_start(arm_start: Any) -> None:
    """Refuse an arm start region that is not one of ARM_STARTS, in one line."""
    if arm_start not in ARM_STARTS:
        raise UserInputError(
            f"arm start: expected one of {', '.join(ARM_STARTS)}, got {arm_start!r}; pass e.g. --arm-start behind "
            f"(default {ARM_START_DEFAULT})"
        )


def check_push_mark(push_mark: Any) -> None:
    """Refuse a push mark setting that is not a bool, in one line."""
    if not isinstance(push_mark, bool):
        raise UserInputError(f"push mark: expected true or false, got {push_mark!r}")


def check_finger_width(finger_width: Any) -> None:
    """Refuse a finger pad width outside FINGER_WIDTH_RANGE, in one line."""
    lo, hi = FINGER_WIDTH_RANGE
    if isinstance(finger_width, bool) or not isinstance(finger_width, (int, float)) \
            or not lo <= float(finger_width) <= hi:  # fmt: skip
        raise UserInputError(
            f"finger width: expected the width of each finger pad from {lo:g} to {hi:g} m, got {finger_width!r}; "
            f"pass e.g. --finger-width 0.05 (default {FINGER_WIDTH_DEFAULT:g})"
        )


def check_blue_size(blue_size: Any) -> None:
    """Refuse a blue-block side outside BLUE_SIZE_RANGE, in one line."""
    lo, hi = BLUE_SIZE_RANGE
    if isinstance(blue_size, bool) or not isinstance(blue_size, (int, float)) or not lo <= float(blue_size) <= hi:
        raise UserInputError(
            f"blue size: expected the side of the blue block's base from {lo:g} to {hi:g} m, got {blue_size!r}; "
            f"pass e.g. --blue-size 0.08 (default {BLUE_SIZE_DEFAULT:g}, the 4 cm cube)"
        )


def make_env(
    task: str,
    layout: str = "robotwin",
    seed: int = 0,
    *,
    image_sizes: dict[str, tuple[int, int]] | None = None,
    fps: int = 10,
    blue_size: float = BLUE_SIZE_DEFAULT,
    arm_start: str = ARM_START_DEFAULT,
    push_mark: bool = False,
    finger_width: float = FINGER_WIDTH_DEFAULT,
) -> SimEnv:
    """The environment for ``task`` in camera layout ``layout`` ("robotwin" or "libero").

    ``image_sizes`` overrides (height, width) per camera name; ``seed`` fixes the
    start configuration; ``blue_size`` is the side of the blue block's base (m);
    ``arm_start`` names the arm's start region (:data:`ARM_STARTS`); ``push_mark`` draws
    the red block's start footprint on the table in the push task, so that how far the
    block has gone, which decides success, shows in every image; ``finger_width`` is each finger pad's
    width across the closing direction (m).
    """
    check_task(task)
    return SimEnv(task, make_layout(layout, image_sizes), seed, fps=fps, blue_size=blue_size, arm_start=arm_start,
                  push_mark=push_mark, finger_width=finger_width)  # fmt: skip
