import json

import numpy as np

from copper_probe.data.lerobot_write import write_dataset
from copper_probe.training.init import init_checkpoint


def test_init_from_a_dataset_rounds_sizes_to_the_patch_and_records_the_dataset(tmp_path):
    rng = np.random.default_rng(0)
    episode = {
        "task": "lift the cube",
        "observation.images.cam_high": rng.integers(0, 255, (4, 64, 80, 3), dtype=np.uint8),
        "observation.images.cam_left_wrist": rng.integers(0, 255, (4, 32, 40, 3), dtype=np.uint8),
        "observation.images.cam_right_wrist": rng.integers(0, 255, (4, 24, 40, 3), dtype=np.uint8),
        "observation.state": rng.normal(size=(4, 5)).astype(np.float32),
        "action": rng.normal(size=(4, 5)).astype(np.float32),
    }
    ds = write_dataset(tmp_path / "ds", [episode], fps=10, video=False)
    ckpt = init_checkpoint("tiny-robotwin", tmp_path / "ckpt", seed=0, dataset=ds)
    cfg = json.loads((ckpt / "config.json").read_text())["config"]
    sizes = {v["key"]: (v["height"], v["width"]) for v in cfg["views"]}
    # 80 and 64 are multiples of 16; 40 -> 48 (nearest, ties up), 24 -> 32.
    assert sizes == {"observation.images.cam_high": (64, 80), "observation.images.cam_left_wrist": (32, 48),
                     "observation.images.cam_right_wrist": (32, 48)}
    assert cfg["dataset_path"] == str(ds.resolve())
    assert cfg["action_dim"] == 5 and cfg["proprio_dim"] == 5
