"""Scripted experts: a waypoint plan per task, followed with seeded noise.

Each plan is a list of phases; a phase's goal is computed from the scene when the
phase begins (so it follows where the objects really are), and the commanded target
moves toward it at a bounded speed. Noise, all drawn from a generator seeded by the
environment's seed: a per-episode speed factor, an offset on every goal and a small
jitter on every command. The commands are the actions; the objects' randomised
positions are what the cameras show, so the actions depend on the images.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from copper_probe.data.sim.env import SimEnv
from copper_probe.data.sim.scene import BLOCK_HALF, CUBE_HALF, FINGER_OPEN

_OPEN, _CLOSED = FINGER_OPEN, 0.0
_HOVER = 0.10  # tool height (m) above the table while travelling
_SPEED = 0.22  # m/s of the commanded target at speed factor 1
_GRIP_SPEED = 0.08  # m/s of the finger target


@dataclass(frozen=True)
class _Phase:
    goal: Callable[[SimEnv, np.ndarray], tuple[np.ndarray, float, float]]  # (scene, last goal [5]) -> (xyz, yaw, finger)
    hold: float  # seconds to stay at the goal once reached
    name: str  # for logs and tests


def _grasp_yaw(env: SimEnv, body: str) -> float:
    # The fingers close along the tool's x axis; a cube looks the same every quarter turn.
    yaw = env.body_yaw(body)
    return (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4


def _at(body: str, z: float, grip: float, dx: float = 0.0, yaw_of: str | None = None) -> Callable[..., tuple]:
    def goal(env: SimEnv, last: np.ndarray) -> tuple[np.ndarray, float, float]:
        p = env.body_position(body).copy()
        p[0] += dx
        p[2] = z
        yaw = _grasp_yaw(env, yaw_of) if yaw_of else last[3]
        return p, float(yaw), grip

    return goal


def _from_last(dx: float = 0.0, z: float | None = None, grip: float | None = None) -> Callable[..., tuple]:
    # Relative to the previous goal, not the measured tool, which lags the command.
    def goal(env: SimEnv, last: np.ndarray) -> tuple[np.ndarray, float, float]:
        p = last[:3].copy()
        p[0] += dx
        if z is not None:
            p[2] = z
        return p, float(last[3]), float(last[4]) if grip is None else grip

    return goal


def _plan(task: str) -> list[_Phase]:
    if task == "push_red_left":
        side = BLOCK_HALF + 0.03
        return [
            _Phase(_at("red_block", _HOVER, _CLOSED, dx=side), 0.0, "above right of block"),
            _Phase(_at("red_block", 0.018, _CLOSED, dx=side), 0.1, "down beside block"),
            _Phase(_from_last(dx=-0.13), 0.1, "push left"),
            _Phase(_from_last(z=_HOVER), 10.0, "retreat"),
        ]
    if task == "lift_cube":
        return [
            _Phase(_at("cube", _HOVER, _OPEN, yaw_of="cube"), 0.0, "above cube"),
            _Phase(_at("cube", CUBE_HALF, _OPEN, yaw_of="cube"), 0.1, "down to cube"),
            _Phase(_from_last(grip=_CLOSED), 0.3, "close"),
            _Phase(_from_last(z=0.16), 10.0, "lift"),
        ]
    if task == "stack_red_on_blue":
        place = 3 * BLOCK_HALF + 0.004
        return [
            _Phase(_at("red_block", _HOVER, _OPEN, yaw_of="red_block"), 0.0, "above red"),
            _Phase(_at("red_block", BLOCK_HALF, _OPEN, yaw_of="red_block"), 0.1, "down to red"),
            _Phase(_from_last(grip=_CLOSED), 0.3, "close"),
            _Phase(_from_last(z=0.13), 0.0, "lift"),
            _Phase(_at("blue_block", 0.13, _CLOSED, yaw_of="blue_block"), 0.1, "above blue"),
            _Phase(_at("blue_block", place, _CLOSED, yaw_of="blue_block"), 0.2, "lower onto blue"),
            _Phase(_from_last(grip=_OPEN), 0.2, "release"),
            _Phase(_from_last(z=0.14), 10.0, "retreat"),
        ]
    return [
        _Phase(_at("target_pad", _HOVER, _CLOSED), 0.0, "above pad"),
        _Phase(_at("target_pad", 0.014, _CLOSED), 10.0, "touch pad"),
    ]


class ScriptedExpert:
    """The scripted expert of one episode; call :meth:`act` once per frame."""

    def __init__(self, env: SimEnv) -> None:
        self.env = env
        self._rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([env.seed, 0xE7])))
        self._speed = float(self._rng.uniform(0.8, 1.2)) * _SPEED / env.fps  # m per frame
        self._plan = _plan(env.task)
        self._index = -1
        self._held = 0
        s = env.state().astype(np.float64)
        self._command = s.copy()  # x, y, z, yaw, finger target
        self._goal = s.copy()
        self._next_phase()

    @property
    def phase(self) -> str:
        """The current phase's name."""
        return self._plan[self._index].name

    def _next_phase(self) -> None:
        self._index = min(self._index + 1, len(self._plan) - 1)
        self._held = 0
        xyz, yaw, grip = self._plan[self._index].goal(self.env, self._goal)
        offset = self._rng.normal(0.0, 0.002, size=3) * (1.0, 1.0, 0.3)
        self._goal = np.array([*(np.asarray(xyz) + offset), yaw, grip])

    def act(self) -> np.ndarray:
        """The next action [5] float32 (joint targets and finger target)."""
        step = self._goal - self._command
        dist = float(np.linalg.norm(step[:3]))
        if dist > self._speed:
            step[:3] *= self._speed / dist
        step[3] = float(np.clip(step[3], -0.25, 0.25))
        step[4] = float(np.clip(step[4], -_GRIP_SPEED / self.env.fps, _GRIP_SPEED / self.env.fps))
        self._command = self._command + step
        if np.allclose(self._command, self._goal, atol=1e-9):
            if self._held >= round(self._plan[self._index].hold * self.env.fps):
                self._next_phase()
            else:
                self._held += 1
        jitter = np.zeros(5)
        jitter[:3] = self._rng.normal(0.0, 0.001, size=3)
        return (self._command + jitter).astype(np.float32)


def expert(env: SimEnv) -> ScriptedExpert:
    """The scripted expert for ``env``'s task, seeded from ``env.seed``; create it right after reset."""
    return ScriptedExpert(env)


# ---- the replanning expert: labels for states another driver reached ------------------------

_NEAR_XY = 0.004  # m: a command this close (in x, y) to a phase's goal counts as there
_NEAR_Z = 0.005  # m: the same in height
_CLOSED_CMD = 0.001  # a finger command at or below this is "closed"


def _xy_near(a: np.ndarray, b: np.ndarray, tol: float = _NEAR_XY) -> bool:
    return bool(np.linalg.norm(np.asarray(a[:2]) - np.asarray(b[:2])) <= tol)


class ReplanningExpert:
    """The scripted expert's plan, entered wherever the scene is: a label for any state.

    Each frame it reads which phase of the task's plan the scene is in — from where the
    objects are, whether the fingers hold one and where the last executed command put
    the arm's targets — and returns one step of the expert's bounded-speed move from
    that command toward the phase's goal (the same speeds, yaw and finger rates). It
    keeps no state between frames but one flag (the fingers closed on nothing and must
    open first), so it labels the frames of a rollout that another driver (a policy)
    produced: the data-aggregation labels of DAgger. No noise: the
    labels are clean. When it drives the loop itself it completes every task.
    """

    def __init__(self, env: SimEnv) -> None:
        self.env = env
        self.task = env.task
        self._speed = _SPEED / env.fps
        self._missed = False  # the fingers closed on nothing; they open before the next try

    def _goal(self, cmd: np.ndarray) -> tuple[np.ndarray, float, float, str]:
        """(xyz, yaw, finger, phase name) of the phase the scene is in, given the last command ``cmd`` [5]."""
        env = self.env
        if self.task == "touch_green":
            pad = env.body_position("target_pad")
            if _xy_near(cmd, pad):
                return np.array([pad[0], pad[1], 0.014]), float(cmd[3]), _CLOSED, "touch pad"
            return np.array([pad[0], pad[1], _HOVER]), float(cmd[3]), _CLOSED, "above pad"
        if self.task == "push_red_left":
            block, start = env.body_position("red_block"), env.start["red_block"]
            side = BLOCK_HALF + 0.03
            if start[0] - block[0] >= 0.09:
                return np.array([cmd[0], cmd[1], _HOVER]), float(cmd[3]), _CLOSED, "retreat"
            beside = np.array([block[0] + side, block[1]])
            low = cmd[2] <= 0.018 + _NEAR_Z
            if low and abs(cmd[1] - block[1]) <= 0.01 and -0.005 <= cmd[0] - block[0] <= side + 0.008:
                return np.array([start[0] + side - 0.13, block[1], 0.018]), float(cmd[3]), _CLOSED, "push left"
            if _xy_near(cmd, beside):
                return np.array([*beside, 0.018]), float(cmd[3]), _CLOSED, "down beside block"
            if cmd[2] < _HOVER - _NEAR_Z and not _xy_near(cmd, beside, 0.02):
                # Low and off the push line: rise before travelling (never through the block).
                return np.array([cmd[0], cmd[1], _HOVER]), float(cmd[3]), _CLOSED, "above right of block"
            return np.array([*beside, _HOVER]), float(cmd[3]), _CLOSED, "above right of block"
        if self.task == "lift_cube":
            return self._grasp_goal("cube", CUBE_HALF, cmd, lift_z=0.16)
        # stack_red_on_blue
        red, blue = env.body_position("red_block"), env.body_position("blue_block")
        place = 3 * BLOCK_HALF + 0.004
        on_blue = _xy_near(red, blue, env.blue_half) and abs(red[2] - (blue[2] + 2 * BLOCK_HALF)) < 0.006
        held = env.gripper_contacts("red_block") >= 2 and cmd[4] <= _CLOSED_CMD
        if on_blue and (not held or cmd[2] <= place + _NEAR_Z):
            if cmd[4] < _OPEN - 1e-6:
                return np.array(cmd[:3]), float(cmd[3]), _OPEN, "release"
            return np.array([cmd[0], cmd[1], 0.14]), float(cmd[3]), _OPEN, "retreat"
        if held:
            yaw = _grasp_yaw(env, "blue_block")
            if not _xy_near(cmd, blue):
                if cmd[2] < 0.13 - _NEAR_Z and not _xy_near(cmd, blue, 0.03):
                    return np.array([cmd[0], cmd[1], 0.13]), float(cmd[3]), _CLOSED, "lift"
                return np.array([blue[0], blue[1], 0.13]), yaw, _CLOSED, "above blue"
            return np.array([blue[0], blue[1], place]), yaw, _CLOSED, "lower onto blue"
        return self._grasp_goal("red_block", BLOCK_HALF, cmd, lift_z=0.13)

    def _grasp_goal(self, body: str, half: float, cmd: np.ndarray, lift_z: float) -> tuple[np.ndarray, float, float, str]:
        env = self.env
        obj = env.body_position(body)
        yaw = _grasp_yaw(env, body)
        if env.gripper_contacts(body) >= 2 and cmd[4] <= _CLOSED_CMD:
            self._missed = False
            return np.array([cmd[0], cmd[1], lift_z]), float(cmd[3]), _CLOSED, "lift"
        at_grasp = _xy_near(cmd, obj) and abs(cmd[2] - half) <= _NEAR_Z
        if at_grasp and cmd[4] <= _CLOSED_CMD:
            self._missed = True  # closed on nothing: open again, then come down again
        if self._missed:
            if cmd[4] >= _OPEN - 1e-6:
                self._missed = False
            else:
                return np.array([cmd[0], cmd[1], max(float(cmd[2]), half + 0.02)]), float(cmd[3]), _OPEN, "reopen"
        if at_grasp and (cmd[4] < _OPEN - 1e-6 or abs(cmd[3] - yaw) <= 0.02):
            return np.array(cmd[:3]), float(cmd[3]), _CLOSED, "close"
        if _xy_near(cmd, obj) and cmd[4] >= _OPEN - 1e-6:
            return np.array([obj[0], obj[1], half]), yaw, _OPEN, "down to object"
        if cmd[2] < _HOVER - _NEAR_Z and not _xy_near(cmd, obj, 0.02):
            # Low away from the object: rise before travelling.
            return np.array([cmd[0], cmd[1], _HOVER]), yaw, _OPEN, "above object"
        return np.array([obj[0], obj[1], _HOVER]), yaw, _OPEN, "above object"

    def phase(self, command: np.ndarray) -> str:
        """The name of the phase the scene is in, given the last executed command [5]."""
        return self._goal(np.asarray(command, dtype=np.float64))[3]

    def act(self, command: np.ndarray) -> np.ndarray:
        """The expert's next command [5] float32 from the last executed command ``command`` [5]."""
        cmd = np.asarray(command, dtype=np.float64)
        xyz, yaw, grip, _ = self._goal(cmd)
        goal = np.array([*xyz, yaw, grip])
        step = goal - cmd
        dist = float(np.linalg.norm(step[:3]))
        if dist > self._speed:
            step[:3] *= self._speed / dist
        step[3] = float(np.clip(step[3], -0.25, 0.25))
        step[4] = float(np.clip(step[4], -_GRIP_SPEED / self.env.fps, _GRIP_SPEED / self.env.fps))
        return (cmd + step).astype(np.float32)
