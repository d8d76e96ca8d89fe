"""``copper-probe inspect | init | convert | verify``: the bundled model's checkpoints."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from copper_probe._atomic import check_writable, check_writable_folder
from copper_probe.cli.output import STDOUT, add_json_flag, emit, json_file
from copper_probe.extractors.verify import VERIFY_DTYPES, verify_against_reference
from copper_probe.models.checkpoint import (
    checkpoint_hash,
    convert,
    read_checkpoint,
    resolve_config,
)
from copper_probe.models.inspect import inspect_checkpoint
from copper_probe.training.init import init_checkpoint

_DTYPES = ("float32", "bfloat16", "float16")
_VERIFY_DTYPES = ("float32", "bfloat16")


def _encoder_flags(p: argparse.ArgumentParser) -> None:
    """The flags that name the separately shipped encoders (else found in pretrained_weights/)."""
    p.add_argument("--world-encoder", metavar="PATH",
                   help="auto, pixels, or the V-JEPA 2.1 .pt file (or its folder), as extract (default: auto)")
    p.add_argument("--text-encoder", metavar="PATH", help="umT5 folder (config.json + model*.safetensors)")
    p.add_argument("--text-tokenizer", metavar="PATH", help="umT5 tokenizer folder (default: tokenizer/ beside it)")
    p.add_argument("--text-embeddings", metavar="FILE",
                   help="precomputed text embeddings (.safetensors), used instead of the umT5 encoder")  # fmt: skip


def register(subparsers: Any) -> None:
    """Add the model subcommands."""
    p = subparsers.add_parser("inspect", help="show what a policy checkpoint (or a preset) holds")
    p.add_argument("checkpoint", nargs="?", help="policy.pt or a toolkit checkpoint folder")
    p.add_argument("--preset", help="preset name (alone: the preset built on the meta device)")
    p.add_argument("--variant", help="override the variant (full, no_future, no_vision, ...)")
    add_json_flag(p, "what the checkpoint holds")
    _encoder_flags(p)
    p.set_defaults(func=_inspect)

    p = subparsers.add_parser("init", help="write a randomly initialised (untrained) toolkit checkpoint")
    p.add_argument("out", help="output folder")
    p.add_argument("--preset", required=True, help="libero, robotwin, realrobot, tiny-libero or tiny-robotwin")
    p.add_argument("--seed", type=int, default=0, help="seed of the random init (recorded in config.json)")
    p.add_argument("--dataset", help="LeRobot dataset root: take cameras and sizes from it (tiny presets)")
    p.add_argument("--variant", help="ablation variant")
    p.add_argument("--dtype", choices=_DTYPES, default="float32", help="stored dtype")
    p.set_defaults(func=_init)

    p = subparsers.add_parser("convert", help="policy.pt -> toolkit folder, or toolkit folder -> policy.pt")
    p.add_argument("src", help="policy.pt file or toolkit folder")
    p.add_argument("dst", help="toolkit folder or .pt file to write")
    p.add_argument("--preset", help="preset of a released checkpoint (default: from its config)")
    p.set_defaults(func=_convert)

    p = subparsers.add_parser("verify", help="compare with the released code on the same weights")
    p.add_argument("checkpoint", help="policy.pt or a toolkit checkpoint folder")
    p.add_argument("--reference", required=True, help="root of a Copper-Policy checkout (the released code)")
    p.add_argument("--preset", help="preset of a released checkpoint")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the random inputs (with --dataset: of the pixel-patch projection)")
    p.add_argument("--dataset", help="LeRobot dataset root: compare on its frames instead of random inputs")
    p.add_argument("--frames", type=int, help="frames of the episode, spread evenly over it (default 4)")
    p.add_argument("--episode", type=int, help="episode to read (default: the first listed)")
    p.add_argument("--cameras", nargs="+", help="dataset camera per checkpoint view, in view order")
    p.add_argument("--resize", choices=("direct", "center_crop"),
                   help="how frames reach the checkpoint's view sizes (default direct)")
    p.add_argument("--dtype", choices=_VERIFY_DTYPES, default="float32", help="dtype both implementations run in")
    _encoder_flags(p)
    add_json_flag(p, "the comparison")
    p.set_defaults(func=_verify)


def _inspect(args: argparse.Namespace) -> int:
    json_file(args)
    info = inspect_checkpoint(args.checkpoint, args.preset, args.variant, world_encoder=args.world_encoder,
                              text_encoder=args.text_encoder, text_tokenizer=args.text_tokenizer,
                              text_embeddings=args.text_embeddings)  # fmt: skip
    if args.json == STDOUT:
        return emit(info, None, args, sort_keys=True)
    lines: list[str] = []
    lines.append(f"source:        {info['source'] or '(preset on the meta device)'}  [{info['format']}]")
    lines.append(f"preset:        {info['preset']}   variant: {info['variant']}   untrained: {info['untrained']}")
    lines.append(f"dtype:         {info['dtype']}  {info['dtypes']}")
    lines.append(f"parameters:    {info['parameters']['total']:,} (+ {info['buffers']:,} buffer elements, "
                 f"{info['tensors']} tensors)")  # fmt: skip
    for part, n in info["parameters"]["per_part"].items():
        lines.append(f"  {part:<30} {n:>15,}")
    lines.append(f"K = {info['K']}   |v_t| = {info['v_tokens']}   N_f = {info['N_f']}   "
                 f"horizon = {info['action_horizon']}   token budget = {info['token_budget']}")  # fmt: skip
    lines.append(f"canvas:        {info['canvas'][0]}x{info['canvas'][1]} patches")
    for v in info["views"]:
        lines.append(f"  view {v['key']}: {v['height']}x{v['width']} px, grid {v['grid'][0]}x{v['grid'][1]}, "
                     f"origin {tuple(v['origin'])}")  # fmt: skip
    lines.append(f"key check:     {info['key_check']}")
    missing = info["extraction"]["missing_parts"]
    lines.append(f"extraction:    {'missing ' + ', '.join(missing) if missing else 'all parts present'}")
    for item in info["extraction"]["external"]:
        if item["kind"] == "pixels":
            lines.append(f"  uses the {item['what']}: no file needed")
            continue
        given = " (given)" if item["source"] == "flag" else ""
        where = (f"found at {item['found']}{given}" if item["found"]
                 else f"not found (the release keeps it at {item['release_path']})")  # fmt: skip
        lines.append(f"  also needs the {item['what']}: {where}")
    return emit(info, "\n".join(lines), args, sort_keys=True)


def _init(args: argparse.Namespace) -> int:
    import torch

    check_writable_folder(args.out, "init: output folder")
    out = init_checkpoint(args.preset, args.out, seed=args.seed, dataset=args.dataset, variant=args.variant,
                          dtype=getattr(torch, args.dtype))  # fmt: skip
    print(f"wrote untrained {args.preset} checkpoint (seed {args.seed}) to {out}")
    return 0


def _convert(args: argparse.Namespace) -> int:
    dst = Path(args.dst)
    if dst.suffix == ".pt" or dst.is_file():
        check_writable(dst, "convert: destination")
    else:
        check_writable_folder(dst, "convert: destination")
    preset = resolve_config(read_checkpoint(args.src), args.preset).preset
    out = convert(args.src, args.dst, preset=args.preset)
    # The written file is hashed as read back, under the source's preset.
    print(f"wrote {out} ({checkpoint_hash(out, preset=preset)})")
    return 0


def _verify(args: argparse.Namespace) -> int:
    result = verify_against_reference(
        args.checkpoint, args.reference, preset=args.preset, seed=args.seed, dataset=args.dataset,
        frames=args.frames, episode=args.episode, cameras=args.cameras, resize=args.resize,
        world_encoder=args.world_encoder, text_encoder=args.text_encoder, text_tokenizer=args.text_tokenizer,
        text_embeddings=args.text_embeddings, dtype=VERIFY_DTYPES[args.dtype],
    )  # fmt: skip
    if args.json == STDOUT:
        return emit(result, None, args, sort_keys=True)
    lines: list[str] = []
    lines.append(f"checkpoint: {result['checkpoint']}   reference: {result['reference']}")
    lines.append(f"inputs: {result['inputs']}   dtype: {result['dtype']}   batch: {result['batch']}")
    for key in ("dataset", "world_encoder", "text", "dino", "seed"):
        if key in result:
            value = result[key]
            lines.append(f"{key}: {json.dumps(value, sort_keys=True) if isinstance(value, dict) else value}")
    for key in ("z_max_abs_diff", "attn_max_abs_diff", "v_max_abs_diff", "coords_max_abs_diff"):
        if key in result:
            lines.append(f"{key}: {result[key]:.3e}")
    return emit(result, "\n".join(lines), args, sort_keys=True)
