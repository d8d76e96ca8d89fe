"""``copper-probe mask-patches``: remove the object, the gripper or the background and measure what moves."""

from __future__ import annotations

import argparse
from typing import Any

from copper_probe.cli.extract import _list
from copper_probe.errors import UserInputError

_MASK_HELP = (
    "mask folder of one dataset (repeat per --dataset, in the same order; default: DS/masks as 'simulate --masks' "
    "writes it). Layout: DIR/info.json with 'classes' (names, index = class id) and DIR/episode_XXXXXX/<camera>.npz "
    "holding 'mask' uint8 [T, H, W] at the frame size, or DIR/episode_XXXXXX.npz with one such array per camera"
)


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "mask-patches",
        help="patch masking: how far z, v and the decoded action chunk move when a mask region is removed",
        description="On the sampled frames of extraction, remove each region (a mask class: manipulated object, "
        "gripper, background, ...) from every view, dilated and filled with the background's median colour (or "
        "blurred), and measure normalized L2 and cosine of z and v and the MSE of the decoded action chunk against "
        "the clean frame; beside it, the same for a random block of the same area. Mean and Student-t 95%% CI over "
        "episodes, per variant.",
    )
    p.add_argument("checkpoints", nargs="+", metavar="CKPT", help="policy.pt or toolkit checkpoint folders (variants)")
    p.add_argument("--dataset", action="append", required=True, metavar="DS",
                   help="LeRobot dataset root (repeat for several)")  # fmt: skip
    p.add_argument("--masks", action="append", default=None, metavar="DIR", help=_MASK_HELP)
    p.add_argument("--regions", type=_list, metavar="A,B",
                   help="regions to remove: mask classes or task_relevant (default: manipulated_object,gripper,"
                   "background where the masks have them)")  # fmt: skip
    p.add_argument("--episodes-per-task", type=int, help="episodes drawn per task (default: every episode)")
    p.add_argument("--frames-per-episode", type=int, default=16, help="sampled valid frames per episode (default 16)")
    p.add_argument("--seed", "--sample-seed", dest="seed", type=int, default=0,
                   help="seed of the per-task episode draw, as extraction's --sample-seed (default 0)")  # fmt: skip
    p.add_argument("--tasks", type=_list, help="task indices or texts to keep (default: all)")
    p.add_argument("--stride", type=int, default=1, help="the extraction's frame stride (default 1)")
    p.add_argument("--max-episodes", type=int, help="keep only the first N chosen episodes per dataset")
    p.add_argument("--fill", choices=("median", "blur"), default="median",
                   help="median: the background's per-frame median colour (default); blur: a Gaussian blur")  # fmt: skip
    p.add_argument("--dilate", type=int, default=2, metavar="PX", help="pixels the region grows by (default 2)")
    p.add_argument("--blur-sigma", type=float, default=0.05,
                   help="with --fill blur: sigma as a share of the shorter image side (default 0.05)")  # fmt: skip
    p.add_argument("--no-control", action="store_true", help="skip the random same-area patch control")
    p.add_argument("--control-seed", type=int, default=0, help="seed of the random patches (default 0)")
    p.add_argument("--decoder-seed", type=int, default=0,
                   help="base seed of the decoder's start noise (+ the global episode id; default 0)")  # fmt: skip
    p.add_argument("--no-actions", action="store_true", help="measure z and v only (no action decoding)")
    p.add_argument("--names", type=_list, help="one name per checkpoint (default: the variants)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--dtype", choices=("float32", "bfloat16", "float16", "checkpoint"),
                   help="model dtype (default: bfloat16 on GPU, float32 on CPU)")  # fmt: skip
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's own choice)")
    p.add_argument("--resize", choices=("direct", "center_crop"), default="direct", help="frame resize (default direct)")
    p.add_argument("--cameras", type=_list, help="dataset camera per model view, in view order")
    p.add_argument("--world-encoder", default="auto", help="auto, pixels, or the V-JEPA 2.1 .pt file")
    p.add_argument("--text-embeddings", help="precomputed text embeddings (default: beside the checkpoint, else umT5)")
    p.add_argument("--text-encoder", help="umT5 folder (default: searched beside the checkpoint)")
    p.add_argument("--text-cache", help="text embedding cache folder (default: <cache>/text)")
    p.add_argument("--text-overflow", choices=("truncate", "error"), help="an instruction longer than the text length")
    p.add_argument("--preset", help="preset of a released checkpoint (default: from its config)")
    p.add_argument("--json", metavar="FILE", help="write the result document here ('-' for stdout)")
    p.set_defaults(func=run_masking)


def config_from_args(args: argparse.Namespace) -> Any:
    """``MaskingConfig`` from parsed arguments."""
    import torch

    from copper_probe.extractors.masking import MaskingConfig
    from copper_probe.extractors.sampling import SamplingConfig

    if args.threads is not None:
        if args.threads < 1:
            raise UserInputError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    sampling = SamplingConfig(episodes_per_task=args.episodes_per_task, seed=args.seed, tasks=args.tasks,
                              stride=args.stride, frames_per_episode=args.frames_per_episode, attention_frames=0,
                              max_episodes=args.max_episodes)  # fmt: skip
    return MaskingConfig(
        regions=args.regions, sampling=sampling, fill=args.fill, dilate=args.dilate, blur_sigma=args.blur_sigma,
        control=not args.no_control, control_seed=args.control_seed, decoder_seed=args.decoder_seed,
        actions=not args.no_actions, device=args.device, dtype=args.dtype, resize=args.resize, cameras=args.cameras,
        world_encoder=args.world_encoder, text_embeddings=args.text_embeddings, text_encoder=args.text_encoder,
        text_cache=args.text_cache, text_overflow=args.text_overflow, preset=args.preset,
    )  # fmt: skip


def run_masking(args: argparse.Namespace) -> int:
    from copper_probe.extractors.masking import mask_patches_document
    from copper_probe.reports.masking import masking_table

    cfg = config_from_args(args)
    doc = mask_patches_document(args.checkpoints, args.dataset, cfg, masks=args.masks, names=args.names)
    table = masking_table(doc)
    from copper_probe.cli.diagnostics import emit

    return emit(doc, table, args)
