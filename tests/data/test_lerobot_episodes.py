"""Episode selection, camera mapping and per-preset preprocessing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from copper_probe.data.cameras import VIEW_SIZES, map_cameras, preset_cameras
from copper_probe.data.episodes import SELECTION_RNG, select_episodes
from copper_probe.data.lerobot import EpisodeInfo, open_dataset
from copper_probe.errors import UserInputError
from copper_probe.models.processor import (
    preprocess_views,
    resize_views,
    to_model_range,
    vjepa_clip,
    vjepa_clip_frame_ids,
)

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot"
TEXTS = ["hang the mug", "place the cup", "scan the object", "stack three blocks"]


def make_episodes(per_task: int = 6) -> list[EpisodeInfo]:
    """Episodes of four tasks with interleaved ids, as a dataset lists them."""
    return [
        EpisodeInfo(episode_index=4 * i + t, length=20 + i, task_indices=(t,), tasks=(TEXTS[t],))
        for i in range(per_task)
        for t in range(4)
    ]


def test_selection_takes_n_per_task_from_each_task():
    episodes = make_episodes()
    chosen = select_episodes(episodes, per_task=5, seed=0)
    by_id = {e.episode_index: e for e in episodes}
    assert chosen.tasks == (0, 1, 2, 3)
    assert len(chosen.episodes) == 20 == len(set(chosen.episodes))
    for task in range(4):
        assert sum(by_id[e].task_index == task for e in chosen.episodes) == 5
    # Ordered by (task, episode id).
    keys = [(by_id[e].task_index, e) for e in chosen.episodes]
    assert keys == sorted(keys)


def test_selection_is_the_documented_draw():
    episodes = make_episodes()
    chosen = select_episodes(episodes, per_task=2, seed=7, tasks=[3, "place the cup"])
    rng = np.random.default_rng(7)
    expected = []
    for task in (1, 3):
        ids = sorted(e.episode_index for e in episodes if e.task_index == task)
        expected.extend(sorted(ids[i] for i in rng.permutation(len(ids))[:2]))
    assert chosen.episodes == tuple(expected)
    assert chosen.tasks == (1, 3)


def test_selection_ignores_file_order_and_depends_on_seed():
    episodes = make_episodes()
    shuffled = [episodes[i] for i in np.random.default_rng(123).permutation(len(episodes))]
    a = select_episodes(episodes, per_task=3, seed=4)
    assert select_episodes(shuffled, per_task=3, seed=4) == a
    assert select_episodes(list(reversed(episodes)), per_task=3, seed=4) == a
    assert any(select_episodes(episodes, per_task=3, seed=s).episodes != a.episodes for s in range(5, 10))


def test_selection_of_all_episodes_is_all_episodes():
    episodes = make_episodes()
    chosen = select_episodes(episodes, per_task=6, seed=1)
    assert sorted(chosen.episodes) == sorted(e.episode_index for e in episodes)


def test_selection_record_is_json_and_complete():
    chosen = select_episodes(make_episodes(), per_task=2, seed=11, tasks=["scan the object"])
    record = json.loads(json.dumps(chosen.record({2: "scan the object"})))
    assert record == {
        "seed": 11,
        "rng": SELECTION_RNG,
        "per_task": 2,
        "tasks": [{"task_index": 2, "task": "scan the object"}],
        "episodes": list(chosen.episodes),
    }


def test_selection_on_a_real_dataset():
    ds = open_dataset(FIXTURES / "v30_image")
    chosen = select_episodes(ds.episodes, per_task=1, seed=0)
    assert chosen.tasks == (0, 1)
    assert 1 in chosen.episodes and len(chosen.episodes) == 2


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"per_task": 0, "seed": 0}, r"expected per_task to be a whole number >= 1, got 0"),
        ({"per_task": 2.0, "seed": 0}, r"expected per_task to be a whole number >= 1, got 2.0"),
        ({"per_task": 1, "seed": -1}, r"expected seed to be a whole number >= 0, got -1"),
        ({"per_task": 7, "seed": 0}, r"task 0 \('hang the mug'\) has 6 episodes, fewer than the 7 asked for"),
        (
            {"per_task": 1, "seed": 0, "tasks": ["fold the towel"]},
            r"task 'fold the towel' is not in the dataset \(tasks: 0: hang the mug; 1: place",
        ),
        ({"per_task": 1, "seed": 0, "tasks": [9]}, r"task 9 is not in the dataset"),
    ],
)
def test_selection_errors(kwargs, message):
    with pytest.raises(UserInputError, match=message):
        select_episodes(make_episodes(), **kwargs)


def test_selection_of_nothing():
    with pytest.raises(UserInputError, match="without episodes"):
        select_episodes([], per_task=1, seed=0)


LIBERO_KEYS = ["observation.images.wrist_image", "observation.images.image", "observation.state"]
ROBOTWIN_KEYS = [
    "observation.images.cam_left_wrist",
    "observation.images.cam_high",
    "observation.images.cam_right_wrist",
]


def test_camera_mapping_by_suffix_and_full_key():
    assert map_cameras(LIBERO_KEYS, ["image", "wrist_image"]) == [
        "observation.images.image",
        "observation.images.wrist_image",
    ]
    assert map_cameras(LIBERO_KEYS, ["images.image", "observation.images.wrist_image"]) == [
        "observation.images.image",
        "observation.images.wrist_image",
    ]
    assert preset_cameras(LIBERO_KEYS, "libero") == ["observation.images.image", "observation.images.wrist_image"]
    assert preset_cameras(ROBOTWIN_KEYS, "robotwin") == [
        "observation.images.cam_high",
        "observation.images.cam_left_wrist",
        "observation.images.cam_right_wrist",
    ]


def test_camera_mapping_errors():
    with pytest.raises(
        UserInputError,
        match=r"camera 'cam_high' is not in the dataset "
        r"\(cameras: observation.images.wrist_image, observation.images.image",
    ):
        preset_cameras(LIBERO_KEYS, "robotwin")
    with pytest.raises(
        UserInputError, match=r"camera 'wrist' matches several cameras \(a.wrist, b.wrist\); give the full key"
    ):
        map_cameras(["a.wrist", "b.wrist"], ["wrist"])
    with pytest.raises(UserInputError, match=r"camera 'observation.images.image' is given for two views"):
        map_cameras(LIBERO_KEYS, ["image", "observation.images.image"])
    with pytest.raises(UserInputError, match=r"unknown preset 'aloha'; expected one of libero, robotwin, realrobot"):
        preset_cameras(LIBERO_KEYS, "aloha")


def test_model_range_endpoints_and_layout():
    images = np.array([[[[0, 255, 51]]]], dtype=np.uint8)  # (1, 1, 1, 3)
    out = to_model_range(images)
    assert out.shape == (1, 3, 1, 1) and out.dtype == torch.float32
    torch.testing.assert_close(out.flatten(), torch.tensor([-1.0, 1.0, 51 * 2 / 255 - 1]), rtol=0, atol=1e-7)
    with pytest.raises(UserInputError, match=r"expected uint8 images \[\.\.\., H, W, 3\], got torch.float32"):
        to_model_range(np.zeros((1, 4, 4, 3), np.float32))


def test_resize_is_antialiased_bilinear():
    x = torch.rand(2, 3, 64, 80, generator=torch.Generator().manual_seed(0))
    out = resize_views(x, (16, 20))
    torch.testing.assert_close(
        out, F.interpolate(x, size=(16, 20), mode="bilinear", antialias=True, align_corners=False), rtol=0, atol=0
    )
    # A constant image stays constant; a pixel checkerboard shrunk 3x averages out with
    # antialiasing, while plain bilinear sampling aliases it into a coarse checkerboard.
    torch.testing.assert_close(
        resize_views(torch.full((1, 3, 30, 30), 0.25), (10, 10)), torch.full((1, 3, 10, 10), 0.25)
    )
    yy, xx = torch.meshgrid(torch.arange(30), torch.arange(30), indexing="ij")
    board = ((yy + xx) % 2).float().expand(1, 3, 30, 30)
    plain = F.interpolate(board, size=(10, 10), mode="bilinear", antialias=False, align_corners=False)
    assert resize_views(board, (10, 10)).std() < 0.25 * plain.std()
    assert resize_views(x, (64, 80)) is x


def test_center_crop_keeps_the_middle():
    x = torch.zeros(1, 3, 10, 20)
    x[..., :, 5:15] = 1.0  # the centred 10x10 square
    out = resize_views(x, (5, 5), mode="center_crop")
    torch.testing.assert_close(out, torch.ones(1, 3, 5, 5))
    with pytest.raises(UserInputError, match=r"unknown resize mode 'rotate'"):
        resize_views(x, (5, 5), mode="rotate")
    with pytest.raises(UserInputError, match=r"expected float images \[N, 3, H, W\]"):
        resize_views(torch.zeros(3, 10, 20), (5, 5))
    with pytest.raises(UserInputError, match=r"expected a target size of positive"):
        resize_views(x, (0, 5))


def test_preprocess_views_on_a_dataset():
    ds = open_dataset(FIXTURES / "v30_image")
    cameras = preset_cameras(list(ds.cameras), "libero")
    frames = ds.frames(0, [0, 1], cameras)
    image, wrist = preprocess_views(frames, cameras, [(16, 20), (24, 32)])
    assert image.shape == (2, 3, 16, 20) and wrist.shape == (2, 3, 24, 32)
    assert image.min() >= -1 and image.max() <= 1
    torch.testing.assert_close(wrist, to_model_range(frames["observation.images.wrist_image"]), rtol=0, atol=0)
    with pytest.raises(UserInputError, match="expected one size per camera"):
        preprocess_views(frames, cameras, [(16, 20)])
    with pytest.raises(UserInputError, match=r"camera 'x' has no frames"):
        preprocess_views(frames, ["x"], [(16, 20)])


def test_vjepa_two_frame_clip():
    assert vjepa_clip_frame_ids([0, 1, 5]) == [(0, 0), (0, 1), (4, 5)]
    prev, cur = torch.zeros(2, 3, 4, 4), torch.ones(2, 3, 4, 4)
    clip = vjepa_clip(prev, cur)
    assert clip.shape == (2, 3, 2, 4, 4)
    assert torch.equal(clip[:, :, 0], prev) and torch.equal(clip[:, :, 1], cur)
    with pytest.raises(UserInputError, match="expected frame ids >= 0"):
        vjepa_clip_frame_ids([-1])
    with pytest.raises(UserInputError, match=r"expected two \[B, 3, H, W\] batches of one shape"):
        vjepa_clip(prev, torch.ones(1, 3, 4, 4))


def test_preset_sizes_give_the_released_patch_grids():
    # REFERENCE.md section 2: LIBERO 14x14 patches per view, RoboTwin 16x20, 8x10, 8x10 (patch 16).
    frames = {k: np.zeros((1, 48, 64, 3), np.uint8) for k in ROBOTWIN_KEYS}
    views = preprocess_views(frames, preset_cameras(ROBOTWIN_KEYS, "robotwin"), VIEW_SIZES["robotwin"])
    assert [tuple(v.shape[-2:]) for v in views] == [(256, 320), (128, 160), (128, 160)]
    assert [(h // 16, w // 16) for h, w in VIEW_SIZES["libero"]] == [(14, 14), (14, 14)]
