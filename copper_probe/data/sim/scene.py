"""The tabletop scene as an MJCF string: a Cartesian arm with a two-finger gripper.

Frame: the table top is z = 0; +x is to the right and +y away from the front/high
cameras. The arm is a gantry at the back of the table with four joints, slides
``arm_x``, ``arm_y``, ``arm_z`` and hinge ``arm_yaw`` about the vertical, chosen so that
the joint positions (x, y, z) are exactly the world position of the tool centre
point (the point between the fingertips); two fingers slide symmetrically to open
the gripper. Gravity compensation on the arm lets position servos hold it without
a steady-state sag, which keeps the scripted expert simple and repeatable.

Objects: ``red_block`` and ``blue_block`` (4 cm cubes), ``cube`` (a yellow 3.6 cm
cube) and ``target_pad`` (a green disc drawn on the table, visual only). For the
segmentation masks the gripper is the palm and the two fingers (geoms named
``gripper_*``); the gantry (``arm_*``) counts as background. Each task names its
manipulated object and its target in :data:`TASK_ROLES`.

Camera layouts:

- ``robotwin`` (three views, the paper's RoboTwin order): ``cam_high``, a high camera
  above the front edge of the table; ``cam_left_wrist``, mounted on the gripper and
  looking down between the fingers; ``cam_right_wrist``, a fixed close-up camera at
  the right front corner of the workspace. The world has one arm, so the third view
  is this close-up camera rather than the wrist of a second arm.
- ``libero`` (two views, LIBERO's order): ``image``, a front camera, and
  ``wrist_image``, the gripper camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from copper_probe.errors import UserInputError

# Task name -> the instruction stored with the episodes.
TASKS: dict[str, str] = {
    "push_red_left": "push the red block to the left",
    "lift_cube": "lift the cube",
    "stack_red_on_blue": "stack the red block on the blue block",
    "touch_green": "touch the green target",
}

# Per task: the body that is manipulated and the body that is the goal (None: no such body).
TASK_ROLES: dict[str, tuple[str | None, str | None]] = {
    "push_red_left": ("red_block", None),
    "lift_cube": ("cube", None),
    "stack_red_on_blue": ("red_block", "blue_block"),
    "touch_green": (None, "target_pad"),
}

# Layout -> camera names in the dataset's (and the checkpoint's) view order.
LAYOUT_CAMERAS: dict[str, tuple[str, ...]] = {
    "robotwin": ("cam_high", "cam_left_wrist", "cam_right_wrist"),
    "libero": ("image", "wrist_image"),
}

# Default (height, width) per camera; RoboTwin's 256x320 / 128x160 scaled by 1/4.
DEFAULT_IMAGE_SIZES: dict[str, tuple[int, int]] = {
    "cam_high": (64, 80),
    "cam_left_wrist": (32, 40),
    "cam_right_wrist": (32, 40),
    "image": (64, 64),
    "wrist_image": (64, 64),
}

# Object half sizes (m).
BLOCK_HALF = 0.02
CUBE_HALF = 0.018
PAD_RADIUS = 0.03
# Side of the blue block's base (m): the default cube, or up to a 10 cm slab (``simulate --blue-size``), which
# widens where the stacked red block may land. Its height stays 2 BLOCK_HALF.
BLUE_SIZE_DEFAULT = 2 * BLOCK_HALF
BLUE_SIZE_RANGE = (2 * BLOCK_HALF, 0.10)

# Width (m) of each finger pad along the tool's y axis (across the closing direction): the default 2.4 cm, or up to
# 6 cm (``simulate --finger-width``), which widens how far off the object's centre, across the closing direction,
# a grasp may close and still hold it.
FINGER_WIDTH_DEFAULT = 0.024
FINGER_WIDTH_RANGE = (0.024, 0.06)

# Joint names in the state/action order, then the two finger joints.
ARM_JOINTS: tuple[str, ...] = ("arm_x", "arm_y", "arm_z", "arm_yaw")
FINGER_JOINTS: tuple[str, ...] = ("finger_left", "finger_right")
# Finger travel (m): 0 closed, FINGER_OPEN fully open (8.2 cm between the pads).
FINGER_OPEN = 0.04

# Joint limits of the arm (m, m, m, rad), used as the actuators' control ranges too.
ARM_RANGES: tuple[tuple[float, float], ...] = ((-0.25, 0.25), (-0.25, 0.22), (0.0, 0.3), (-1.6, 1.6))

# Geom-name prefix of everything that belongs to the gripper (for the masks).
GRIPPER_PREFIX = "gripper_"

# Fixed cameras: name -> (position, look-at point, vertical field of view in degrees).
_FIXED_CAMERAS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float], float]] = {
    "cam_high": ((0.0, -0.30, 0.36), (0.0, 0.03, 0.0), 52.0),
    "cam_right_wrist": ((0.26, -0.26, 0.20), (0.02, 0.0, 0.02), 55.0),
    "image": ((0.0, -0.36, 0.22), (0.0, 0.03, 0.02), 50.0),
}
_WRIST_CAMERAS: tuple[str, ...] = ("cam_left_wrist", "wrist_image")


@dataclass(frozen=True)
class Layout:
    """A camera layout with its image sizes."""

    name: str  # "robotwin" or "libero"
    cameras: tuple[str, ...]  # camera names in view order
    sizes: tuple[tuple[int, int], ...]  # (height, width) per camera, same order

    def __post_init__(self) -> None:
        if self.name not in LAYOUT_CAMERAS:
            raise UserInputError(f"unknown layout {self.name!r}: expected one of {', '.join(LAYOUT_CAMERAS)}")
        if self.cameras != LAYOUT_CAMERAS[self.name]:
            raise UserInputError(
                f"layout {self.name}: expected cameras {list(LAYOUT_CAMERAS[self.name])}, got {list(self.cameras)}"
            )
        if len(self.sizes) != len(self.cameras):
            raise UserInputError(f"layout {self.name}: expected {len(self.cameras)} image sizes, got {len(self.sizes)}")
        for cam, (h, w) in zip(self.cameras, self.sizes, strict=True):
            if not (8 <= h <= 1024 and 8 <= w <= 1024):
                raise UserInputError(
                    f"camera {cam}: expected an image size between 8 and 1024 pixels per side, got {h}x{w}"
                )

    def size(self, camera: str) -> tuple[int, int]:
        """(height, width) of ``camera``."""
        return self.sizes[self.cameras.index(camera)]


def make_layout(name: str, sizes: dict[str, tuple[int, int]] | None = None) -> Layout:
    """The layout ``name`` with default image sizes, overridden per camera by ``sizes``."""
    if name not in LAYOUT_CAMERAS:
        raise UserInputError(f"unknown layout {name!r}: expected one of {', '.join(LAYOUT_CAMERAS)}")
    cameras = LAYOUT_CAMERAS[name]
    sizes = dict(sizes or {})
    unknown = sorted(set(sizes) - set(cameras))
    if unknown:
        raise UserInputError(
            f"image size for unknown camera(s) {unknown} in layout {name}: expected one of {', '.join(cameras)}"
        )
    resolved = tuple(tuple(int(v) for v in sizes.get(cam, DEFAULT_IMAGE_SIZES[cam])) for cam in cameras)
    return Layout(name, cameras, resolved)  # type: ignore[arg-type]


def check_task(task: str) -> None:
    """Raise :class:`UserInputError` unless ``task`` is one of :data:`TASKS`."""
    if task not in TASKS:
        raise UserInputError(f"unknown task {task!r}: expected one of {', '.join(TASKS)}")


def _xyaxes(position: tuple[float, float, float], target: tuple[float, float, float]) -> str:
    # A MuJoCo camera looks along its -z axis with +y up; derive both axes from a look-at.
    forward = np.asarray(target, float) - np.asarray(position, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return " ".join(f"{v:.6f}" for v in (*right, *up))


def _fmt(values: tuple[float, ...] | np.ndarray) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


# Colour of the push task's start mark (``simulate --push-mark``): a pale square of the red block's footprint.
PUSH_MARK_RGBA = "0.93 0.93 0.9 1"


def build_mjcf(layout: Layout, blue_half: float = BLOCK_HALF, push_mark: bool = False,
               finger_width: float = FINGER_WIDTH_DEFAULT) -> str:  # fmt: skip
    """The MJCF text of the scene with the cameras of ``layout``; the blue block's base is 2 ``blue_half`` wide.

    With ``push_mark`` the scene also has ``push_mark``, a flat visual square of the red block's footprint
    that the environment lays where the block starts (without it the text is as it always was); each finger pad is
    ``finger_width`` wide across the closing direction."""
    max_h = max(h for h, _ in layout.sizes)
    max_w = max(w for _, w in layout.sizes)
    fixed = "\n".join(
        f'    <camera name="{cam}" pos="{_fmt(_FIXED_CAMERAS[cam][0])}" '
        f'xyaxes="{_xyaxes(*_FIXED_CAMERAS[cam][:2])}" fovy="{_FIXED_CAMERAS[cam][2]}"/>'
        for cam in layout.cameras
        if cam in _FIXED_CAMERAS
    )
    wrist = "\n".join(
        f'              <camera name="{cam}" pos="0 -0.07 0.07" xyaxes="1 0 0 0 0.6 0.8" fovy="70"/>'
        for cam in layout.cameras
        if cam in _WRIST_CAMERAS
    )
    (xr, yr, zr, yawr) = ARM_RANGES
    mark = (
        f'    <body name="push_mark" pos="0 0 0.0005">\n'
        f'      <geom name="push_mark" type="box" size="{BLOCK_HALF} {BLOCK_HALF} 0.0005" rgba="{PUSH_MARK_RGBA}" '
        f'class="visual"/>\n'
        f"    </body>\n"
        if push_mark
        else ""
    )
    return f"""<mujoco model="copper_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="{max(max_w, 64)}" offheight="{max(max_h, 64)}"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
    <quality shadowsize="0"/>
  </visual>
  <default>
    <geom solref="0.01 1" solimp="0.95 0.99 0.001" friction="1 0.01 0.001"/>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1"/>
    </default>
    <default class="finger">
      <geom type="box" size="0.005 {finger_width / 2:.6g} 0.028" condim="4" friction="1.5 0.02 0.001" rgba="0.15 0.15 0.17 1"/>
    </default>
    <default class="object">
      <geom type="box" condim="4" density="400"/>
    </default>
  </default>
  <worldbody>
    <light name="key" pos="0.15 -0.25 0.9" dir="-0.15 0.25 -0.9" directional="true"
           diffuse="0.55 0.55 0.55" specular="0.1 0.1 0.1" ambient="0.1 0.1 0.1"/>
    <geom name="floor" type="plane" size="2 2 0.05" pos="0 0 -0.7" rgba="0.35 0.36 0.38 1" class="visual"/>
    <geom name="table" type="box" size="0.4 0.45 0.02" pos="0 0.05 -0.02" rgba="0.62 0.5 0.38 1"/>
    <geom name="backdrop" type="box" size="0.6 0.01 0.4" pos="0 0.52 0.2" rgba="0.78 0.8 0.82 1" class="visual"/>
{fixed}
    <body name="target_pad" pos="0 0 0.0012">
      <geom name="target_pad" type="cylinder" size="{PAD_RADIUS} 0.001" rgba="0.1 0.75 0.2 1" class="visual"/>
    </body>
{mark}    <body name="red_block" pos="0.1 0 {BLOCK_HALF}">
      <freejoint name="red_block"/>
      <geom name="red_block" class="object" size="{BLOCK_HALF} {BLOCK_HALF} {BLOCK_HALF}" rgba="0.85 0.1 0.1 1"/>
    </body>
    <body name="blue_block" pos="-0.1 0 {BLOCK_HALF}">
      <freejoint name="blue_block"/>
      <geom name="blue_block" class="object" size="{blue_half:.6g} {blue_half:.6g} {BLOCK_HALF}" rgba="0.1 0.25 0.85 1"/>
    </body>
    <body name="cube" pos="0 -0.08 {CUBE_HALF}">
      <freejoint name="cube"/>
      <geom name="cube" class="object" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" rgba="0.92 0.8 0.12 1"/>
    </body>
    <body name="arm_carriage_x" gravcomp="1">
      <joint name="arm_x" type="slide" axis="1 0 0" range="{xr[0]} {xr[1]}" damping="5"/>
      <geom name="arm_rail" type="box" size="0.03 0.03 0.03" pos="0 0.4 0.33" rgba="0.55 0.56 0.6 1" class="visual"/>
      <geom name="arm_column" type="cylinder" size="0.018 0.17" pos="0 0.4 0.17" rgba="0.7 0.71 0.74 1" class="visual"/>
      <body name="arm_carriage_z" gravcomp="1">
        <joint name="arm_z" type="slide" axis="0 0 1" range="{zr[0]} {zr[1]}" damping="5"/>
        <geom name="arm_beam" type="box" size="0.012 0.2 0.012" pos="0 0.2 0.16" rgba="0.7 0.71 0.74 1" class="visual" mass="0.3"/>
        <body name="arm_carriage_y" gravcomp="1">
          <joint name="arm_y" type="slide" axis="0 1 0" range="{yr[0]} {yr[1]}" damping="5"/>
          <geom name="arm_link" type="cylinder" size="0.01 0.045" pos="0 0 0.11" rgba="0.55 0.56 0.6 1" class="visual" mass="0.2"/>
          <body name="arm_wrist" gravcomp="1">
            <joint name="arm_yaw" type="hinge" axis="0 0 1" range="{yawr[0]} {yawr[1]}" damping="0.05"/>
            <geom name="gripper_palm" type="box" size="0.05 0.014 0.008" pos="0 0 0.052" rgba="0.25 0.25 0.28 1" mass="0.1"/>
{wrist}
            <body name="finger_left_body" pos="-0.006 0 0.016" gravcomp="1">
              <joint name="finger_left" type="slide" axis="-1 0 0" range="0 {FINGER_OPEN}" damping="1"/>
              <geom name="gripper_finger_left" class="finger" mass="0.02"/>
            </body>
            <body name="finger_right_body" pos="0.006 0 0.016" gravcomp="1">
              <joint name="finger_right" type="slide" axis="1 0 0" range="0 {FINGER_OPEN}" damping="1"/>
              <geom name="gripper_finger_right" class="finger" mass="0.02"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <contact>
    <exclude body1="arm_wrist" body2="finger_left_body"/>
    <exclude body1="arm_wrist" body2="finger_right_body"/>
  </contact>
  <actuator>
    <position name="act_x" joint="arm_x" kp="1500" dampratio="1" ctrlrange="{xr[0]} {xr[1]}" forcerange="-80 80"/>
    <position name="act_y" joint="arm_y" kp="1500" dampratio="1" ctrlrange="{yr[0]} {yr[1]}" forcerange="-80 80"/>
    <position name="act_z" joint="arm_z" kp="1500" dampratio="1" ctrlrange="{zr[0]} {zr[1]}" forcerange="-80 80"/>
    <position name="act_yaw" joint="arm_yaw" kp="8" dampratio="1" ctrlrange="{yawr[0]} {yawr[1]}" forcerange="-5 5"/>
    <position name="act_finger_left" joint="finger_left" kp="300" dampratio="1" ctrlrange="0 {FINGER_OPEN}" forcerange="-6 6"/>
    <position name="act_finger_right" joint="finger_right" kp="300" dampratio="1" ctrlrange="0 {FINGER_OPEN}" forcerange="-6 6"/>
  </actuator>
</mujoco>
"""
