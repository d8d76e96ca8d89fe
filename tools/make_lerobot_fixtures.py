"""Regenerate the LeRobot fixtures in tests/fixtures/lerobot/ with real LeRobot.

The project never depends on ``lerobot``; these fixtures prove compatibility with it.
Run this script with the Python of a scratch virtual environment that has LeRobot,
outside the repository:

    SCRATCH=../scratch   # any folder outside the repository
    python -m venv $SCRATCH/lerobot044
    $SCRATCH/lerobot044/bin/pip install lerobot==0.4.4
    apt-get install -y libavcodec59 libavformat59 libavutil57 libswscale6 \\
        libswresample4 libavdevice59 libavfilter8   # for torchcodec's decoding

and for v2.1 a second one, ``$SCRATCH/lerobot033`` with ``pip install lerobot==0.3.3``.

Versions used for the committed fixtures: lerobot 0.4.4 (codebase v3.0) with torch
2.10.0 (CUDA build, run on the CPU), datasets 4.8.5, torchcodec 0.10.0, av 15.1.0,
numpy 2.2.6; lerobot 0.3.3 (codebase v2.1) with torch 2.7.1, datasets 3.6.0,
torchcodec 0.5, av 18.1.1, numpy 2.4.6; pyarrow 26.0.1 in both; Python 3.11. Each
``*_lerobot_read.json`` records the versions that read it.

LeRobot's own files are not byte-reproducible (it samples frames for image
statistics and stores a random fingerprint in the parquet schema); the datasets the
copper-probe writer makes are, and the tests check that they still match.

Commands:

* ``write OUT`` (LeRobot 0.4.4): LeRobot writes two tiny v3.0 datasets with its own
  ``LeRobotDataset.create / add_frame / save_episode / finalize`` API:
  ``v30_image`` (PNG in parquet) and ``v30_av1`` (libsvtav1, LeRobot's default).
* ``write-v21 OUT`` (LeRobot 0.3.3, which writes v2.1): ``v21_mixed`` with one
  AV1 video camera and one image camera.

  Each dataset gets ``<name>_lerobot_read.npz`` / ``.json`` beside it: what LeRobot
  itself returns (states, actions, indices, and uint8 frames; for video cameras the
  first, middle and last frame of each episode, listed in ``video_rows``).
* ``write-copper OUT`` (the project's own Python, no LeRobot): copper-probe's
  ``write_dataset`` writes the same episodes as ``written_image`` (PNG) and
  ``written_h264`` (H.264, crf 23).
* ``read DATASET EVIDENCE`` (LeRobot 0.4.4): LeRobot opens a dataset (e.g. one the
  copper-probe writer made) and writes what it read to ``EVIDENCE.npz`` and
  ``EVIDENCE.json``.

The committed fixtures were made with::

    OUT=tests/fixtures/lerobot
    $SCRATCH/lerobot044/bin/python tools/make_lerobot_fixtures.py write $OUT
    $SCRATCH/lerobot033/bin/python tools/make_lerobot_fixtures.py write-v21 $OUT
    python tools/make_lerobot_fixtures.py write-copper $OUT
    for d in written_image written_h264; do
        $SCRATCH/lerobot044/bin/python tools/make_lerobot_fixtures.py read $OUT/$d $OUT/${d}_lerobot_read
    done

The frames are synthetic and deterministic (numpy seed 0): a gradient background
with a moving coloured square, so video codecs see real motion.
"""

from __future__ import annotations

import json
import shutil
import sys
from importlib.metadata import version
from pathlib import Path

import numpy as np

FPS = 10
CAMERAS = {"observation.images.image": (32, 40), "observation.images.wrist_image": (24, 32)}
TASKS = ["push the red block to the left", "lift the cube"]
LENGTHS = [10, 8, 12]
STATE_DIM, ACTION_DIM = 4, 3


def synthetic_episode(episode: int, rng: np.random.Generator) -> dict[str, np.ndarray | str]:
    """One episode: task, per-camera uint8 [T, H, W, 3], state [T, 4], action [T, 3]."""
    length = LENGTHS[episode]
    out: dict[str, np.ndarray | str] = {"task": TASKS[episode % len(TASKS)]}
    for n, (key, (h, w)) in enumerate(CAMERAS.items()):
        yy, xx = np.mgrid[0:h, 0:w]
        frames = np.empty((length, h, w, 3), dtype=np.uint8)
        for t in range(length):
            frames[t, ..., 0] = (xx * 255 // (w - 1)).astype(np.uint8)
            frames[t, ..., 1] = (yy * 255 // (h - 1)).astype(np.uint8)
            frames[t, ..., 2] = 40 * (n + 1)
            top, left = (2 + t) % (h - 8), (3 + 2 * t + 5 * episode) % (w - 8)
            frames[t, top : top + 8, left : left + 8] = (255, 40, 40) if n == 0 else (40, 255, 40)
        out[key] = frames
    out["observation.state"] = rng.standard_normal((length, STATE_DIM)).astype(np.float32)
    out["action"] = rng.uniform(-1, 1, (length, ACTION_DIM)).astype(np.float32)
    return out


def features(storage: dict[str, str]) -> dict:
    feats = {
        key: {"dtype": storage[key], "shape": (h, w, 3), "names": ["height", "width", "channels"]}
        for key, (h, w) in CAMERAS.items()
    }
    feats["observation.state"] = {
        "dtype": "float32",
        "shape": (STATE_DIM,),
        "names": [f"s{i}" for i in range(STATE_DIM)],
    }
    feats["action"] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": [f"a{i}" for i in range(ACTION_DIM)]}
    return feats


def write_with_lerobot(root: Path, storage: dict[str, str], vcodec: str | None) -> None:
    """LeRobot writes the synthetic episodes; ``storage`` maps camera -> "video" | "image"."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if root.exists():
        shutil.rmtree(root)
    feats = features(storage)
    video = "video" in storage.values()
    legacy = version("lerobot").startswith("0.3.")  # 0.3.x: add_frame(frame, task), no vcodec, no finalize
    extra = {} if legacy else {"vcodec": vcodec}
    ds = LeRobotDataset.create(
        repo_id=f"copper_probe/{root.name}",
        fps=FPS,
        features=feats,
        root=root,
        robot_type="synthetic",
        use_videos=video,
        **extra,
    )
    rng = np.random.default_rng(0)
    for episode in range(len(LENGTHS)):
        data = synthetic_episode(episode, rng)
        for t in range(LENGTHS[episode]):
            frame = {k: v[t] for k, v in data.items() if k != "task"}
            if legacy:
                ds.add_frame(frame, task=data["task"])
            else:
                frame["task"] = data["task"]
                ds.add_frame(frame)
        ds.save_episode()
    if legacy:
        # 0.3.x leaves its PNG staging folder behind; the parquet holds the image bytes.
        shutil.rmtree(root / "images", ignore_errors=True)
    else:
        ds.finalize()


def read_with_lerobot(root: Path, evidence: Path) -> None:
    """Record what LeRobot returns for every frame of the dataset at ``root``."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"copper_probe/{root.name}", root=root)
    # Decoded video frames compress badly: keep the first, middle and last frame of each
    # episode for video cameras (every frame for image cameras) to keep the evidence small.
    episodes = ds.meta.episodes
    # 0.4.x keeps episodes in a datasets.Dataset, 0.3.x in a dict {index: {"length": ...}}.
    lengths = list(episodes["length"]) if not isinstance(episodes, dict) else [e["length"] for e in episodes.values()]
    ends = np.cumsum(lengths)
    starts = ends - np.asarray(lengths)
    sample_rows = sorted({int(r) for s, e in zip(starts, ends, strict=True) for r in (s, (s + e) // 2, e - 1)})
    arrays: dict[str, list] = {}
    for i in range(len(ds)):
        item = ds[i]
        for key, value in item.items():
            if isinstance(value, torch.Tensor):
                if key in ds.meta.video_keys and i not in sample_rows:
                    continue
                if key in ds.meta.camera_keys:
                    # LeRobot returns float [3, H, W] in [0, 1]; back to the stored uint8 [H, W, 3].
                    value = (value.permute(1, 2, 0) * 255).round().clamp(0, 255).to(torch.uint8)
                arrays.setdefault(key, []).append(value.numpy())
            elif key == "task":
                arrays.setdefault(key, []).append(value)
    tasks = arrays.pop("task")
    np.savez_compressed(evidence.with_suffix(".npz"), **{k: np.stack(v) for k, v in arrays.items()})
    record = {
        "dataset": root.name,
        "codebase_version": ds.meta.info["codebase_version"],
        "fps": ds.fps,
        "num_episodes": ds.num_episodes,
        "num_frames": ds.num_frames,
        "camera_keys": list(ds.meta.camera_keys),
        "video_keys": list(ds.meta.video_keys),
        "video_rows": sample_rows,
        "video_backend": ds.video_backend,
        "tasks_per_frame": tasks,
        "shapes": {k: list(np.stack(v).shape) for k, v in arrays.items()},
        "versions": {p: version(p) for p in ("lerobot", "torch", "datasets", "pyarrow", "av", "torchcodec", "numpy")},
    }
    evidence.with_suffix(".json").write_text(json.dumps(record, indent=1) + "\n")


def main(argv: list[str]) -> int:
    if len(argv) == 2 and argv[0] in ("write", "write-v21"):
        out = Path(argv[1])
        out.mkdir(parents=True, exist_ok=True)
        image, wrist = CAMERAS
        if argv[0] == "write":
            jobs = (
                ("v30_image", {image: "image", wrist: "image"}, "libsvtav1"),
                ("v30_av1", {image: "video", wrist: "video"}, "libsvtav1"),
            )
        else:
            jobs = (("v21_mixed", {image: "video", wrist: "image"}, None),)
        for name, storage, vcodec in jobs:
            write_with_lerobot(out / name, storage, vcodec)
            read_with_lerobot(out / name, out / f"{name}_lerobot_read")
        return 0
    if len(argv) == 2 and argv[0] == "write-copper":
        from copper_probe.data.lerobot_write import write_dataset

        out = Path(argv[1])
        for name, video in (("written_image", False), ("written_h264", True)):
            if (out / name).exists():
                shutil.rmtree(out / name)
            rng = np.random.default_rng(0)
            episodes = [synthetic_episode(e, rng) for e in range(len(LENGTHS))]
            write_dataset(out / name, episodes, fps=FPS, video=video, codec="h264", crf=23, robot_type="synthetic")
        return 0
    if len(argv) == 3 and argv[0] == "read":
        read_with_lerobot(Path(argv[1]), Path(argv[2]))
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
