"""The MuJoCo tabletop world: determinism, replay, experts, masks, physical perturbations."""

from __future__ import annotations

import numpy as np
import pytest

from copper_probe.data.sim.env import MASK_GRIPPER, MASK_OBJECT, MASK_TARGET, make_env
from copper_probe.data.sim.expert import expert
from copper_probe.data.sim.generate import episode_seed, simulate_episode
from copper_probe.data.sim.physical import render_moved_camera, render_relit
from copper_probe.data.sim.scene import (
    DEFAULT_IMAGE_SIZES,
    LAYOUT_CAMERAS,
    TASKS,
    make_layout,
)
from copper_probe.errors import UserInputError

SMALL = {"cam_high": (32, 40), "cam_left_wrist": (16, 20), "cam_right_wrist": (16, 20)}


def _roll(env, frames):
    policy = expert(env)
    states, actions = [], []
    for _ in range(frames):
        states.append(env.state())
        actions.append(policy.act())
        env.step(actions[-1])
    return np.stack(states), np.stack(actions)


def test_layouts_and_default_sizes():
    with make_env("lift_cube", "robotwin", 0) as env:
        images = env.render()
        assert list(images) == ["cam_high", "cam_left_wrist", "cam_right_wrist"]
        assert images["cam_high"].shape == (64, 80, 3) and images["cam_left_wrist"].shape == (32, 40, 3)
        assert all(img.dtype == np.uint8 and img.std() > 5 for img in images.values()), "a real scene, not a blank"
    with make_env("lift_cube", "libero", 0, image_sizes={"image": (48, 56)}) as env:
        images = env.render()
        assert list(images) == ["image", "wrist_image"]
        assert images["image"].shape == (48, 56, 3) and images["wrist_image"].shape == DEFAULT_IMAGE_SIZES["wrist_image"] + (3,)
    assert set(LAYOUT_CAMERAS) == {"robotwin", "libero"}


def test_same_seed_same_episode_and_different_seed_differs():
    a = simulate_episode("stack_red_on_blue", "robotwin", 11, frames=12, image_sizes=SMALL, masks=True)
    b = simulate_episode("stack_red_on_blue", "robotwin", 11, frames=12, image_sizes=SMALL, masks=True)
    c = simulate_episode("stack_red_on_blue", "robotwin", 12, frames=12, image_sizes=SMALL)
    keys = [k for k in a.episode if k != "task"]
    assert a.episode["task"] == "stack the red block on the blue block"
    for key in keys:
        assert a.episode[key].tobytes() == b.episode[key].tobytes(), key
    for cam in a.masks:
        assert a.masks[cam].tobytes() == b.masks[cam].tobytes()
    assert not np.array_equal(a.episode["observation.images.cam_high"][0], c.episode["observation.images.cam_high"][0])
    assert a.episode["observation.state"].shape == (12, 5) and a.episode["action"].dtype == np.float32
    assert a.masks["cam_high"].shape == (12, 32, 40)


def test_replaying_actions_reproduces_the_trajectory():
    with make_env("lift_cube", "libero", 5) as env:
        states, actions = _roll(env, 30)
        final = env.data.qpos.copy()
    with make_env("lift_cube", "libero", 5) as env:
        replay = []
        for a in actions:
            replay.append(env.state())
            env.step(a)
        np.testing.assert_array_equal(np.stack(replay), states)
        np.testing.assert_array_equal(env.data.qpos, final)
        assert env.success()
    # Reset goes back to the same start; the episode has real change over time.
    with make_env("lift_cube", "libero", 5) as env:
        np.testing.assert_array_equal(env.state(), states[0])
        assert np.abs(states[-1] - states[0]).max() > 0.05


@pytest.mark.parametrize("task", list(TASKS))
def test_expert_succeeds_on_most_seeds(task):
    # Threshold: at least 4 of 5 seeds (the expert solved 50 of 50 per task when measured).
    wins = 0
    for i in range(5):
        with make_env(task, "robotwin", episode_seed(0, task, i)) as env:
            start = env.success()
            _roll(env, 64)
            assert not start, "the goal must not hold at the start"
            wins += env.success()
            assert env.ever_succeeded >= env.success()
    assert wins >= 4, f"{task}: expert solved {wins} of 5"


def test_tasks_make_contact_and_move_objects():
    with make_env("stack_red_on_blue", "robotwin", 3) as env:
        policy = expert(env)
        start = env.body_position("red_block").copy()
        contacts = 0
        for _ in range(64):
            env.step(policy.act())
            contacts = max(contacts, env.gripper_contacts("red_block"))
        assert contacts == 2, "both fingers grasp the block"
        assert np.linalg.norm(env.body_position("red_block")[:2] - start[:2]) > 0.05
        np.testing.assert_allclose(env.body_position("red_block")[:2], env.body_position("blue_block")[:2], atol=0.02)


def test_object_positions_are_randomised_per_seed():
    positions = set()
    for seed in range(4):
        with make_env("push_red_left", "robotwin", seed) as env:
            positions.add(tuple(np.round(env.body_position("red_block"), 4)))
    assert len(positions) == 4


def test_masks_align_with_rendered_pixels():
    with make_env("stack_red_on_blue", "robotwin", 3) as env:
        masks = env.render_masks()
        before = env.render()
        red = env.mujoco.mj_name2id(env.model, env.mujoco.mjtObj.mjOBJ_GEOM, "red_block")
        env.model.geom_rgba[red] = (0.1, 0.9, 0.9, 1.0)
        after = env.render()
        for cam in ("cam_high", "cam_right_wrist"):
            changed = np.abs(after[cam].astype(int) - before[cam].astype(int)).sum(-1) > 30
            obj = masks[cam] == MASK_OBJECT
            assert obj.sum() >= 4, cam
            iou = (changed & obj).sum() / (changed | obj).sum()
            assert iou > 0.6, (cam, iou)
            assert changed[obj].mean() > 0.8
        assert {MASK_TARGET, MASK_GRIPPER} <= set(np.unique(masks["cam_high"]))
    with make_env("touch_green", "libero", 0) as env:
        classes = set(np.unique(env.render_masks()["image"]))
        assert MASK_TARGET in classes and MASK_OBJECT not in classes, "touch has a target and no manipulated object"


def test_physical_perturbations_change_images_and_leave_state_alone():
    with make_env("lift_cube", "robotwin", 2, image_sizes=SMALL) as env:
        policy = expert(env)
        for _ in range(5):
            env.step(policy.act())
        qpos = env.data.qpos.copy()
        clean = env.render()
        moved = render_moved_camera(env, (0.03, 0.0, 0.0))
        dim = render_relit(env, intensity=0.5, color=(1.0, 1.0, 1.0))
        warm = render_relit(env, intensity=1.0, color=(1.0, 0.6, 0.6), cameras=["cam_high"])
        assert list(warm) == ["cam_high"]
        for cam in env.cameras:
            assert not np.array_equal(moved[cam], clean[cam]), cam
            assert dim[cam].astype(float).mean() < 0.75 * clean[cam].astype(float).mean(), cam
        w, c = warm["cam_high"].astype(float), clean["cam_high"].astype(float)
        assert w[..., 2].mean() < c[..., 2].mean() - 5 and abs(w[..., 0].mean() - c[..., 0].mean()) < 3
        np.testing.assert_array_equal(env.data.qpos, qpos)
        again = env.render()
        for cam in env.cameras:
            np.testing.assert_array_equal(again[cam], clean[cam])
        np.testing.assert_array_equal(render_moved_camera(env, (0.0, 0.0, 0.0))["cam_high"], clean["cam_high"])
        np.testing.assert_array_equal(render_relit(env, 1.0, (1.0, 1.0, 1.0))["cam_high"], clean["cam_high"])
        panned = render_moved_camera(env, (0.0, 0.0, 0.0), pan_deg=10.0, cameras=["cam_high"])
        assert not np.array_equal(panned["cam_high"], clean["cam_high"])


def test_bad_input():
    with pytest.raises(UserInputError, match="unknown task 'fly': expected one of push_red_left, lift_cube"):
        make_env("fly", "robotwin", 0)
    with pytest.raises(UserInputError, match="unknown layout 'aloha': expected one of robotwin, libero"):
        make_env("lift_cube", "aloha", 0)
    with pytest.raises(UserInputError, match=r"image size for unknown camera\(s\) \['image'\] in layout robotwin"):
        make_layout("robotwin", {"image": (32, 32)})
    with pytest.raises(UserInputError, match="camera cam_high: expected an image size between 8 and 1024"):
        make_layout("robotwin", {"cam_high": (4, 40)})
    with pytest.raises(UserInputError, match="seed: expected a non-negative integer, got -1"):
        make_env("lift_cube", "robotwin", -1)
    with make_env("lift_cube", "libero", 0, image_sizes={"image": (16, 16), "wrist_image": (16, 16)}) as env:
        with pytest.raises(UserInputError, match=r"action: expected shape \[5\]"):
            env.step(np.zeros(4))
        with pytest.raises(UserInputError, match="action: expected finite numbers"):
            env.step(np.array([0, 0, np.nan, 0, 0]))
        with pytest.raises(UserInputError, match="camera offset: expected 3 finite numbers"):
            render_moved_camera(env, (0.1, 0.0))
        with pytest.raises(UserInputError, match="pan_deg: expected a finite angle"):
            render_moved_camera(env, pan_deg=120.0)
        with pytest.raises(UserInputError, match=r"unknown camera\(s\) \['cam_high'\]"):
            render_moved_camera(env, cameras=["cam_high"])
        with pytest.raises(UserInputError, match="light intensity: expected a finite number >= 0"):
            render_relit(env, intensity=-1.0)
        with pytest.raises(UserInputError, match="light color: expected RGB factors >= 0"):
            render_relit(env, color=(1.0, -0.5, 1.0))


@pytest.mark.parametrize("fps", [5, 30])
def test_frames_last_one_over_fps_and_the_expert_still_succeeds(fps):
    with make_env("stack_red_on_blue", "robotwin", 1, fps=fps) as env:
        assert env.substeps * env.model.opt.timestep == pytest.approx(1.0 / fps, abs=1e-12)
        assert env.model.opt.timestep <= 0.002
        _roll(env, 7 * fps)
        assert env.success()
    with pytest.raises(UserInputError, match="fps: expected an integer from 1 to 50, got 60"):
        make_env("lift_cube", "robotwin", 0, fps=60)
