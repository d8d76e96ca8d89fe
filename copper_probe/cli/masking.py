"""``copper-probe mask-patches``: remove the object, the gripper or the background and measure what moves."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

import torch

from copper_probe.cli.output import add_json_flag, emit, json_file
from copper_probe.diagnostics import masking as masking_diag
from copper_probe.diagnostics.base import add_flags, from_args
from copper_probe.errors import UserInputError
from copper_probe.extractors.masking import MaskingConfig
from copper_probe.extractors.sampling import SamplingConfig
from copper_probe.parsing import str_list

_MASK_HELP = (
    "mask folder of one dataset (repeat per --dataset, in the same order; default: DS/masks as 'simulate --masks' "
    "writes it). Layout: DIR/info.json with 'classes' (names, index = class id) and DIR/episode_XXXXXX/<camera>.npz "
    "holding 'mask' uint8 [T, H, W] at the frame size, or DIR/episode_XXXXXX.npz with one such array per camera"
)


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        masking_diag.NAME,
        help=masking_diag.HELP,
        description="On the sampled frames of extraction, remove each region (a mask class: manipulated object, "
        "gripper, background, ...) from every view, dilated and filled with the background's median colour (or "
        "blurred), and measure normalized L2 and cosine of z and v and the MSE of the decoded action chunk against "
        "the clean frame; beside it, the same for a random block of the same area. Mean and Student-t 95% CI over "
        "episodes, per variant.",
    )
    p.add_argument("checkpoints", nargs="+", metavar="CKPT", help="policy.pt or toolkit checkpoint folders (variants)")
    p.add_argument("--dataset", action="append", required=True, metavar="DS",
                   help="LeRobot dataset root (repeat for several)")  # fmt: skip
    p.add_argument("--masks", action="append", default=None, metavar="DIR", help=_MASK_HELP)
    add_flags(p, masking_diag.MaskingOptions)
    p.add_argument("--episodes-per-task", type=int, help="episodes drawn per task (default: every episode)")
    p.add_argument("--frames-per-episode", type=int, default=16, help="sampled valid frames per episode (default 16)")
    p.add_argument("--seed", "--sample-seed", dest="seed", type=int, default=0,
                   help="seed of the per-task episode draw, as extraction's --sample-seed (default 0)")  # fmt: skip
    p.add_argument("--tasks", type=str_list, help="task indices or texts to keep (default: all)")
    p.add_argument("--stride", type=int, default=1, help="the extraction's frame stride (default 1)")
    p.add_argument("--max-episodes", type=int, help="keep only the first N chosen episodes per dataset")
    p.add_argument("--names", type=str_list, help="one name per checkpoint (default: the variants)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--dtype", choices=("float32", "bfloat16", "float16", "checkpoint"),
                   help="model dtype (default: bfloat16 on GPU, float32 on CPU)")  # fmt: skip
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's own choice)")
    p.add_argument("--resize", choices=("direct", "center_crop"), default="direct", help="frame resize (default direct)")
    p.add_argument("--cameras", type=str_list, help="dataset camera per model view, in view order")
    p.add_argument("--world-encoder", default="auto", help="auto, pixels, or the V-JEPA 2.1 .pt file")
    p.add_argument("--text-embeddings", help="precomputed text embeddings (default: beside the checkpoint, else umT5)")
    p.add_argument("--text-encoder", help="umT5 folder (default: searched beside the checkpoint)")
    p.add_argument("--text-cache", help="text embedding cache folder (default: <cache>/text)")
    p.add_argument("--text-overflow", choices=("truncate", "error"), help="an instruction longer than the text length")
    p.add_argument("--preset", help="preset of a released checkpoint (default: from its config)")
    add_json_flag(p)
    p.set_defaults(func=run_masking)


def config_from_args(args: argparse.Namespace) -> Any:
    """``MaskingConfig`` from parsed arguments."""
    if args.threads is not None:
        if args.threads < 1:
            raise UserInputError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    sampling = SamplingConfig(episodes_per_task=args.episodes_per_task, seed=args.seed, tasks=args.tasks,
                              stride=args.stride, frames_per_episode=args.frames_per_episode, attention_frames=0,
                              max_episodes=args.max_episodes)  # fmt: skip
    removal = from_args(masking_diag.MaskingOptions, args)
    return MaskingConfig(
        **{f.name: getattr(removal, f.name) for f in dataclasses.fields(removal)}, sampling=sampling, device=args.device, dtype=args.dtype, resize=args.resize, cameras=args.cameras,
        world_encoder=args.world_encoder, text_embeddings=args.text_embeddings, text_encoder=args.text_encoder,
        text_cache=args.text_cache, text_overflow=args.text_overflow, preset=args.preset,
    )  # fmt: skip


def run_masking(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    json_file(args)
    doc = masking_diag.mask_patches_document(args.checkpoints, args.dataset, cfg, masks=args.masks, names=args.names)
    return emit(doc, masking_diag.text(doc), args)
