"""Small datasets and exports with attention for the viz tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from copper_probe.data.lerobot_write import write_dataset
from copper_probe.io.export import ExportWriter
from copper_probe.io.features import file_sha256
from copper_probe.io.layout import ViewLayout
from copper_probe.io.safetensors_io import save_safetensors
from copper_probe.models.config import tiny_preset

CAMS = (
    ("observation.images.cam_high", 64, 64),
    ("observation.images.cam_left_wrist", 32, 32),
    ("observation.images.cam_right_wrist", 32, 32),
)
LIBERO_CAMS = (("observation.images.image", 64, 64), ("observation.images.wrist_image", 32, 48))
HEADS, TOKENS, D_V, D_Z = 2, 8, 6, 4


def tiny_config(kind: str = "robotwin"):
    return tiny_preset(kind, cameras=CAMS if kind == "robotwin" else LIBERO_CAMS, action_dim=3, proprio_dim=4)


def tiny_layout(kind: str = "robotwin") -> ViewLayout:
    return ViewLayout.from_config(tiny_config(kind))


def extraction_layout(cfg) -> dict:
    """The provenance ``layout`` in the form ``copper-probe extract`` writes."""
    return {
        "views": [
            {
                "key": v.key,
                "height": v.height,
                "width": v.width,
                "grid": list(g),
                "origin": list(o),
                "patch_offset": off,
            }
            for v, g, o, off in zip(cfg.views, cfg.grids, cfg.view_origins, cfg.view_patch_offsets)
        ],
        "camera_keys": [v.key for v in cfg.views],
        "canvas": list(cfg.canvas),
        "view_layout": cfg.view_layout,
        "K": cfg.num_queries,
        "N": cfg.num_patches,
    }


def write_frames_dataset(root: Path, lengths=(7, 5), seed: int = 0, cams=CAMS) -> Path:
    """A LeRobot v3.0 dataset (PNG frames) with the tiny layout's cameras."""
    rng = np.random.default_rng(seed)
    episodes = []
    for e, t in enumerate(lengths):
        ep = {"task": f"stack block {e}"}
        for key, h, w in cams:
            ep[key] = rng.integers(0, 256, size=(t, h, w, 3), dtype=np.uint8)
        ep["observation.state"] = rng.normal(size=(t, 4)).astype(np.float32)
        ep["action"] = np.arange(t * 3, dtype=np.float32).reshape(t, 3) + 100 * e
        episodes.append(ep)
    return write_dataset(root, episodes, fps=10, video=False)


def one_hot_attention(n_patches: int, patch: int, k: int) -> np.ndarray:
    """[H, K, N] probabilities that all sit on ``patch``."""
    a = np.zeros((HEADS, k, n_patches), dtype=np.float16)
    a[:, :, patch] = 1.0
    return a


def write_attention_export(
    root: Path,
    dataset: Path | None,
    lengths=(7, 5),
    attention: dict[int, list[int]] | None = None,
    z_patch: int = 0,
    v_patch: int = 1,
    variant: str = "full",
    mv_from_keys: bool = True,
    seed: int = 0,
    perturbed_rows: int = 0,
    kind: str = "robotwin",
) -> Path:
    """An export with one shard per episode; ``attention`` = episode -> frames that carry attention.

    m^Z is one-hot on ``z_patch`` (every head and query); m^V comes from v tokens equal to
    the source key of ``v_patch`` (``extra.source_keys``) or is stored as ``extra.mv``.
    The first ``perturbed_rows`` rows of each episode get two perturbed views each.
    ``kind`` "libero" gives the two-view horizontal layout with a sampler per view.
    """
    cfg = tiny_config(kind)
    layout = ViewLayout.from_config(cfg)
    n_p, k = layout.num_patches, cfg.num_queries
    gen = torch.Generator().manual_seed(seed)
    attention = attention if attention is not None else {e: list(range(t)) for e, t in enumerate(lengths)}
    writer = ExportWriter(root)
    entries = []
    for e, t in enumerate(lengths):
        rows = np.array([f for f in range(t) if f in attention.get(e, [])], dtype=np.int64)
        keys = torch.randn(len(rows), n_p, D_V, generator=gen)
        v = torch.randn(t, TOKENS, D_V, generator=gen)
        for i, r in enumerate(rows):
            v[r] = keys[i, v_patch] * (1.0 + torch.arange(TOKENS, dtype=torch.float32)[:, None])
        arrays = {
            "episode": np.full(t, e, dtype=np.int64),
            "frame": np.arange(t, dtype=np.int64),
            "z": torch.randn(t, k, D_Z, generator=gen).numpy(),
            "v": v.numpy(),
        }
        if len(rows):
            arrays["extra.attn_rows"] = rows
            arrays["extra.attn_z"] = np.stack([one_hot_attention(n_p, z_patch, k)] * len(rows))
            if cfg.sampler_global_canvas:
                coords = np.zeros((t, TOKENS, 2), dtype=np.float32)
                coords[:, 0] = (-0.5, -0.5)  # inside the front view (top of the model canvas)
            else:
                coords = np.zeros((t, cfg.num_views, TOKENS // cfg.num_views, 2), dtype=np.float32)
                coords[:, 1, 0] = (0.5, -0.5)  # the wrist view's first point: right half, upper half
            arrays["extra.coords"] = coords
            if mv_from_keys:
                arrays["extra.source_keys"] = keys.numpy()
            else:
                mv = np.zeros((len(rows), n_p), dtype=np.float32)
                mv[:, v_patch] = 1.0
                arrays["extra.mv"] = mv
        meta = {"episodes": json.dumps([e]), "variant": variant}
        if perturbed_rows:
            rows_p = np.repeat(np.arange(perturbed_rows, dtype=np.int64), 2)
            arrays["perturbed.row"] = rows_p
            arrays["perturbed.kind"] = np.tile(np.array([0, 1], dtype=np.int64), perturbed_rows)
            arrays["perturbed.z"] = arrays["z"][rows_p] + 0.1
            arrays["perturbed.v"] = arrays["v"][rows_p] - 0.1
            meta["perturbed.names"] = "blur,noise"
        path = writer.shard_path(e)
        save_safetensors(arrays, path, meta)
        entries.append({"file": path.relative_to(root).as_posix(), "rows": t, "perturbed_rows": 2 * perturbed_rows,
                        "episodes": [e], "sha256": file_sha256(path)})  # fmt: skip
    prov = {"layout": extraction_layout(cfg)}
    if dataset is not None:
        prov["dataset"] = [{"path": str(dataset)}]
    writer.finalize(entries, variant=variant, perturbation_names=("blur", "noise") if perturbed_rows else (), reps={"z": [k, D_Z], "v": [TOKENS, D_V]},
                    provenance=prov)  # fmt: skip
    return root


MASK_VIEWS = {"cam_high": (64, 64), "cam_left_wrist": (32, 32), "cam_right_wrist": (32, 32)}
CLASSES = ["background", "manipulated_object", "target", "gripper"]


def write_masks(root, lengths=(7, 5)):
    """Front view: the manipulated object is the top-left 48x48 block; wrists: the gripper in the bottom half."""
    root.mkdir(parents=True)
    (root / "info.json").write_text(json.dumps({"classes": CLASSES}))
    for e, t in enumerate(lengths):
        folder = root / f"episode_{e:06d}"
        folder.mkdir()
        for view, (h, w) in MASK_VIEWS.items():
            m = np.zeros((t, h, w), np.uint8)
            if view == "cam_high":
                m[:, :48, :48] = 1
            else:
                m[:, h // 2 :, :] = 3
            np.savez(folder / f"{view}.npz", mask=m)
    return root
