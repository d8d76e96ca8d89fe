"""Benchmark: extraction throughput against a bare loop of the same model forward.

Not part of CI. Two settings, each on a small synthetic LeRobot dataset written once
under /tmp (PNG frames, never in the repository):

* ``tiny``: the tiny-robotwin preset (an untrained checkpoint from ``init``), the
  whole ``extract`` pipeline. Reports frames/s and where the time goes: decoding and
  perturbing measured alone (the pipeline runs them in a thread beside the model),
  the model, the consumer's wait for frames, and writing.
* ``full``: the released RoboTwin sizes with random weights, in memory (no 4 GB file):
  the extraction parts of the policy (compactor, DINOv2-L, grid sampler) and a random
  V-JEPA 2.1 ViT-L world encoder, fp32 on the CPU. RoboTwin-sized frames (240 x 320
  and 240 x 320 wrists, resized by the pipeline). The pipeline's frames/s over the
  bare loop's frames/s on the same batches is the figure of merit (target >= 0.8).

Both numbers of a ratio are measured in the same process, one after the other.
Peak memory of loading a full checkpoint for extraction only is measured by
``bench/bench_models.py`` (step ``load``).

Usage: python bench/bench_extract.py [--setting tiny|full|both] [--threads N] [--frames N] [--json FILE]
"""

from __future__ import annotations

import sys

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
from _common import fix_threads

THREADS = fix_threads(sys.argv, default=1)

import argparse
import shutil
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from _common import machine_line, print_table, rss_mb, write_json

ROOT = Path(tempfile.gettempdir()) / "copper_bench_extract"
TASKS = ("stack the red block", "push the blue cube left")


def write_dataset(root: Path, cameras: tuple[tuple[str, int, int], ...], episodes: int, length: int) -> Path:
    """Synthetic episodes: textured frames with a drifting square (fixed seed)."""
    from copper_probe.data.lerobot_write import write_dataset as write

    if (root / "meta" / "info.json").is_file():
        return root
    shutil.rmtree(root, ignore_errors=True)
    rng = np.random.default_rng(0)
    eps = []
    for i in range(episodes):
        ep = {"task": TASKS[i % len(TASKS)]}
        for name, h, w in cameras:
            base = rng.integers(40, 200, size=(h, w, 3)).astype(np.uint8)
            frames = np.repeat(base[None], length, axis=0)
            for t in range(length):
                y, x = (t * h) // (2 * length), (t * w) // (2 * length)
                frames[t, y : y + h // 4, x : x + w // 4] = (250, 40, 40)
            ep[f"observation.images.{name}"] = frames
        ep["observation.state"] = rng.standard_normal((length, 14)).astype(np.float32)
        ep["action"] = rng.standard_normal((length, 14)).astype(np.float32)
        eps.append(ep)
    return write(root, eps, fps=10, video=False)


def text_file(path: Path, width: int, length: int) -> Path:
    from copper_probe.models.text_encoder import save_text_embeddings

    gen = torch.Generator().manual_seed(0)
    mask = torch.arange(length)[None] < torch.tensor([length // 2, length // 3])[:, None]
    emb = torch.randn(len(TASKS), length, width, generator=gen) * mask[..., None]
    return save_text_embeddings(path, list(TASKS), emb, mask, encoder="bench")


def decode_and_perturb_alone(job, encoder) -> tuple[float, float, int]:
    """Seconds to decode, and to decode + perturb, every batch of every shard (no model)."""
    from copper_probe.extractors import pipeline

    t0 = time.perf_counter()
    for group in job.groups:
        for plan in group:
            pipeline._episode_inputs(job, encoder, plan)
    decode = time.perf_counter() - t0
    rows = 0
    t0 = time.perf_counter()
    for group in job.groups:
        for batch in pipeline.iter_batches(job, encoder, group):
            rows += len(batch)
    return decode, time.perf_counter() - t0, rows


def bare_loop(job, encoder) -> tuple[float, int]:
    """The same batches, prepared beforehand, through the encoder alone."""
    from copper_probe.extractors import pipeline

    batches = [b for group in job.groups for b in pipeline.iter_batches(job, encoder, group)]
    t0 = time.perf_counter()
    with torch.inference_mode():
        for b in batches:
            encoder.encode(b)
    return time.perf_counter() - t0, sum(len(b) for b in batches)


def capture_job(extract, *args, **kwargs):
    """Run extract_checkpoint-like setup but keep the job and encoder instead of running."""
    from copper_probe.extractors import copper

    captured = {}
    real = copper.run_extraction

    def keep(out, job, encoder, **kw):
        captured["job"], captured["encoder"] = job, encoder
        return real(out, job, encoder, **kw)

    copper.run_extraction = keep
    try:
        summary = extract(*args, **kwargs)
    finally:
        copper.run_extraction = real
    return summary, captured["job"], captured["encoder"]


def bench_tiny(frames: int) -> dict:
    from copper_probe.extractors.copper import ExtractOptions, extract_checkpoint
    from copper_probe.extractors.sampling import SamplingConfig
    from copper_probe.training.init import init_checkpoint

    cams = (("cam_high", 64, 64), ("cam_left_wrist", 32, 32), ("cam_right_wrist", 32, 32))
    ds = write_dataset(ROOT / f"tiny_ds_{frames}", cams, episodes=8, length=frames)
    ckpt = ROOT / f"tiny_ckpt_{frames}"
    if not (ckpt / "config.json").is_file():
        init_checkpoint("tiny-robotwin", ckpt, seed=0, dataset=ds)
    text = text_file(ROOT / "tiny_text.safetensors", 24, 8)
    opts = ExtractOptions(sampling=SamplingConfig(frames_per_episode=16), text_embeddings=str(text), batch_size=32)
    out = ROOT / "tiny_export"
    shutil.rmtree(out, ignore_errors=True)
    summary, job, encoder = capture_job(extract_checkpoint, ckpt, [ds], out, opts)
    decode, decode_perturb, _ = decode_and_perturb_alone(job, encoder)
    bare_s, bare_rows = bare_loop(job, encoder)
    return {
        "setting": "tiny-robotwin", "rows": summary["rows"], "pipeline_fps": summary["frames_per_second"],
        "bare_fps": round(bare_rows / bare_s, 1), "ratio": round(summary["frames_per_second"] / (bare_rows / bare_s), 3),
        "decode_s": round(decode, 3), "perturb_s": round(decode_perturb - decode, 3),
        "model_s": summary["stages"]["model"], "wait_input_s": summary["stages"]["wait_input"],
        "write_s": summary["stages"]["write"], "total_s": summary["seconds"],
    }  # fmt: skip


def bench_full() -> dict:
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.data.perturbations import (
        PERTURBATION_NAMES,
        PerturbationStrengths,
    )
    from copper_probe.extractors.copper import CopperEncoder, ExtractOptions
    from copper_probe.extractors.pipeline import ExtractionJob, run_extraction
    from copper_probe.extractors.sampling import (
        SamplingConfig,
        plan_datasets,
        shard_groups,
    )
    from copper_probe.models.config import get_preset
    from copper_probe.models.policy import TASK_PARTS, CopperPolicy
    from copper_probe.models.world_encoder import (
        VIT_LARGE,
        VJEPA21ViT,
        WorldEncoder,
        WorldEncoderConfig,
    )

    cfg = get_preset("robotwin")
    cams = (("cam_high", 240, 320), ("cam_left_wrist", 240, 320), ("cam_right_wrist", 240, 320))
    # Episodes just long enough for a 32-step chunk; few sampled frames keep the CPU run short.
    ds_root = write_dataset(ROOT / "full_ds", cams, episodes=1, length=34)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    policy = CopperPolicy(cfg, parts=TASK_PARTS["extract"]).eval()
    world = WorldEncoder(WorldEncoderConfig(kind="vjepa2_1"), VJEPA21ViT(VIT_LARGE).eval())
    build_s = time.perf_counter() - t0
    ds = open_dataset(ds_root)
    # Every 8th frame and one sampled frame: 5 clean + 5 perturbed rows of a 34-frame episode.
    opts = ExtractOptions(sampling=SamplingConfig(stride=8, frames_per_episode=1, attention_frames=1), batch_size=2)
    gen = torch.Generator().manual_seed(0)
    text = {t: (torch.randn(cfg.text_max_tokens, cfg.text_dim, generator=gen),
                torch.ones(cfg.text_max_tokens, dtype=torch.bool)) for t in TASKS}  # fmt: skip
    cameras = [f"observation.images.{c}" for c, _, _ in cams]
    loaded = SimpleNamespace(policy=policy, config=cfg)
    encoder = CopperEncoder(loaded, world, lambda: text, cameras, opts, None, None)
    plans, _ = plan_datasets([ds], cfg.action_horizon, opts.sampling)
    job = ExtractionJob(datasets=[ds], groups=shard_groups(plans, 1), horizon=cfg.action_horizon,
                        perturbations=PERTURBATION_NAMES, strengths=PerturbationStrengths(), noise_seed=0,
                        batch_size=opts.batch_size, variant="bench", provenance={}, fingerprint={"bench": "full"})  # fmt: skip
    out = ROOT / "full_export"
    shutil.rmtree(out, ignore_errors=True)
    bare_s, bare_rows = bare_loop(job, encoder)
    summary = run_extraction(out, job, encoder)
    bare_fps = bare_rows / bare_s
    return {
        "setting": "robotwin sizes, random weights, fp32", "rows": summary["rows"],
        "pipeline_fps": summary["frames_per_second"], "bare_fps": round(bare_fps, 3),
        "ratio": round(summary["frames_per_second"] / bare_fps, 3), "model_s": summary["stages"]["model"],
        "wait_input_s": summary["stages"]["wait_input"], "write_s": summary["stages"]["write"],
        "total_s": summary["seconds"], "build_s": round(build_s, 1), "peak_rss_mb": round(rss_mb(), 0),
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--setting", choices=("tiny", "full", "both"), default="both")
    parser.add_argument("--threads", type=int, default=THREADS, help="BLAS / torch threads (default 1)")
    parser.add_argument("--frames", type=int, default=64, help="tiny: frames per episode (>= 34 for the 32-step chunk)")
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    ROOT.mkdir(parents=True, exist_ok=True)
    results = {"machine": machine_line("start"), "threads": args.threads, "runs": []}
    if args.setting in ("tiny", "both"):
        results["runs"].append(bench_tiny(args.frames))
    if args.setting in ("full", "both"):
        results["runs"].append(bench_full())
    keys = ["setting", "rows", "pipeline_fps", "bare_fps", "ratio", "model_s", "wait_input_s", "write_s", "total_s"]
    print_table("extraction throughput (pipeline vs bare forward, same batches, same process)", keys,
                [[r.get(k) for k in keys] for r in results["runs"]])  # fmt: skip
    for r in results["runs"]:
        extra = {k: v for k, v in r.items() if k not in keys}
        if extra:
            print(f"{r['setting']}: {extra}")
    if args.json:
        write_json(args.json, results)


if __name__ == "__main__":
    main()
