"""Benchmark: open a full-size RoboTwin checkpoint and run the extraction pathways on CPU.

Not part of CI. It writes (once) a ``policy.pt`` of random bf16 weights in the released
payload layout (state_dict with dit.* aliases, model_config, config_overrides, step),
about 4 GB, under /tmp (never in the repository), then measures, each in a fresh
process so peak memory is that step's alone:

* ``inspect``: wall time and peak RSS of ``inspect_checkpoint``;
* ``load``: wall time and peak RSS of ``load_policy(task="extract")`` (mmap, only the
  compactor, DINO and sampler materialised);
* ``forward``: one frame (batch 1, three views) through the world pathway (a random
  V-JEPA 2.1 ViT-L in fp32, then the compactor) and the current-frame pathway (DINO
  and the grid sampler), in the checkpoint's bf16 and cast to fp32.

Usage: python bench/bench_models.py [--path $TMPDIR/copper_bench/robotwin_policy.pt] [--rewrite]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_PATH = Path(tempfile.gettempdir()) / "copper_bench" / "robotwin_policy.pt"
# The released inference/robotwin.json fields the reader maps.
ROBOTWIN_CONFIG = {
    "action_per_frame": 8, "future_blocks": 4, "future_pool_size": 1, "future_semantic_steps": 4,
    "obs_cam_keys": ["observation.images.cam_high", "observation.images.cam_left_wrist",
                     "observation.images.cam_right_wrist"],
    "action_dim": 14, "proprio_dim": 14, "text_emb_max_tokens": 128,
    "per_view_image_sizes": [[256, 320], [128, 160], [128, 160]],
    "view_rope_layout": "robotwin_tshape", "grid_sampler_num_tokens": 32, "grid_sampler_global_canvas": True,
    "current_spatial_mode": "sampled", "enable_compact_future": True,
}  # fmt: skip


def _peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM): unlike ru_maxrss it is not inherited across fork + exec."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def write_checkpoint(path: Path, seed: int = 0) -> dict:
    """Random bf16 weights for every key of the robotwin tree, in the released layout."""
    import torch

    from copper_probe.models.checkpoint import write_released
    from copper_probe.models.config import get_preset
    from copper_probe.models.dino import IMAGENET_MEAN, IMAGENET_STD
    from copper_probe.models.policy import expected_shapes

    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(seed)
    tensors = {}
    for key, shape in expected_shapes(get_preset("robotwin")).items():
        if key.endswith("imagenet_mean"):
            tensors[key] = torch.tensor(IMAGENET_MEAN, dtype=torch.bfloat16).view(shape)
        elif key.endswith("imagenet_std"):
            tensors[key] = torch.tensor(IMAGENET_STD, dtype=torch.bfloat16).view(shape)
        elif key == "_dino_spatial_scale":
            tensors[key] = torch.ones(shape, dtype=torch.bfloat16)
        else:
            tensors[key] = (torch.randn(shape, generator=gen) * 0.02).to(torch.bfloat16)
    norm = {"action": {"mode": "z-score", "center": [0.0] * 14, "scale": [1.0] * 14},
            "proprio": {"mode": "z-score", "center": [0.0] * 14, "scale": [1.0] * 14, "clip": 5.0}}  # fmt: skip
    write_released(path, tensors, ROBOTWIN_CONFIG, {"checkpoint_normalization": norm}, step=0, dit_aliases=True)
    return {"write_s": round(time.perf_counter() - t0, 1), "bytes": path.stat().st_size, "seed": seed}


def measure_inspect(path: Path) -> dict:
    from copper_probe.models.inspect import inspect_checkpoint

    t0 = time.perf_counter()
    info = inspect_checkpoint(path)
    return {
        "inspect_s": round(time.perf_counter() - t0, 2),
        "inspect_peak_rss_mb": round(_peak_rss_mb()),
        "parameters_total": info["parameters"]["total"],
        "K": info["K"],
        "key_check": info["key_check"],
    }


def measure_load(path: Path) -> dict:
    from copper_probe.models.checkpoint import load_policy

    t0 = time.perf_counter()
    loaded = load_policy(path, task="extract", need=("z", "v"))
    elapsed = time.perf_counter() - t0
    n = sum(p.numel() for p in loaded.policy.parameters())
    return {"load_extract_s": round(elapsed, 2), "load_extract_peak_rss_mb": round(_peak_rss_mb()),
            "loaded_parameters": n, "loaded_parts": list(loaded.policy.built_parts)}  # fmt: skip


def measure_forward(path: Path) -> dict:
    import torch

    from copper_probe.models.checkpoint import load_policy
    from copper_probe.models.world_encoder import VJEPA21ViT, WorldEncoder, WorldEncoderConfig

    torch.manual_seed(0)
    out: dict = {"threads": torch.get_num_threads()}
    world = WorldEncoder(WorldEncoderConfig(), VJEPA21ViT())
    loaded = load_policy(path, task="extract", need=("z", "v"))
    cfg = loaded.config
    gen = torch.Generator().manual_seed(1)
    views = [torch.rand(1, 3, v.height, v.width, generator=gen) * 2 - 1 for v in cfg.views]
    text = torch.randn(1, cfg.text_max_tokens, cfg.text_dim, generator=gen)
    mask = torch.arange(cfg.text_max_tokens)[None] < 20
    t0 = time.perf_counter()
    s = world([v.unsqueeze(2) for v in views])
    out["world_encoder_fp32_s"] = round(time.perf_counter() - t0, 2)
    out["peak_rss_after_world_mb"] = round(_peak_rss_mb())
    for label in ("bf16", "fp32"):
        # Module.float() casts in place, so the bf16 run must come first.
        policy = loaded.policy if label == "bf16" else loaded.policy.float()
        t0 = time.perf_counter()
        enc = policy.encode(views, s, text * mask[..., None], mask)
        out[f"extract_{label}_s"] = round(time.perf_counter() - t0, 2)
        out[f"z_shape_{label}"] = list(enc.z.shape)
        out[f"peak_rss_after_extract_{label}_mb"] = round(_peak_rss_mb())
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--path", type=Path, default=DEFAULT_PATH, help="where the 4 GB checkpoint lives")
    parser.add_argument("--rewrite", action="store_true", help="write the checkpoint even if it exists")
    parser.add_argument("--step", choices=("inspect", "load", "forward"), help="(internal) run one step")
    args = parser.parse_args()
    if args.step:
        fn = {"inspect": measure_inspect, "load": measure_load, "forward": measure_forward}[args.step]
        print(json.dumps(fn(args.path)))
        return 0
    results: dict = {"path": str(args.path)}
    if args.rewrite or not args.path.exists():
        args.path.parent.mkdir(parents=True, exist_ok=True)
        results.update(write_checkpoint(args.path))
    results["file_bytes"] = args.path.stat().st_size
    for step in ("inspect", "load", "forward"):
        proc = subprocess.run([sys.executable, __file__, "--path", str(args.path), "--step", step],
                              capture_output=True, text=True, check=True)  # fmt: skip
        results.update(json.loads(proc.stdout.strip().splitlines()[-1]))
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
