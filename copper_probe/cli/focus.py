"""``copper-probe focus``: how much of m^Z and m^V falls on segmentation-mask classes."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from copper_probe.cli.extract import add_extraction_args, options_from_args
from copper_probe.cli.output import add_json_flag, emit, json_file
from copper_probe.data.masks import open_masks
from copper_probe.diagnostics import focus as focus_diag
from copper_probe.diagnostics.base import add_flags, from_args
from copper_probe.errors import UserInputError
from copper_probe.extractors.attention import load_attention_export
from copper_probe.extractors.resolve import checkpoint_representations, is_checkpoint

_MASK_HELP = (
    "mask folder of one dataset (repeat per dataset, in the extraction's order; default: DS/masks as "
    "'simulate --masks' writes it). Layout: DIR/info.json with 'classes' (names, index = class id) and "
    "DIR/episode_XXXXXX/<camera>.npz holding 'mask' uint8 [T, H, W] at the frame size, or DIR/episode_XXXXXX.npz "
    "with one such array per camera"
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "focus",
        help=focus_diag.HELP.replace("%", "%%"),
        description="For every exported frame with attention, each map (m^Z, m^V) and view: the share of the "
        "view's attention mass on each mask class and on the task-relevant union (manipulated object + target + "
        "gripper), the IoU of the top-q% attention pixels with it, and the random-map baselines (area share; "
        "expected IoU of a random top-q% region). Mean and Student-t 95% CI over episodes, per variant.",
    )
    p.add_argument("sources", type=Path, nargs="+",
                   help="export directories with attention (one variant each), or checkpoints to extract")  # fmt: skip
    p.add_argument("--masks", type=Path, action="append", default=None, metavar="DIR", help=_MASK_HELP)
    add_flags(p, focus_diag.FocusConfig)
    add_json_flag(p)
    p.add_argument("--export-dir", help="with one checkpoint: the export to reuse or write (default: the cache)")
    add_extraction_args(p)
    p.set_defaults(func=run_focus)


def _source(path: Path, args: argparse.Namespace) -> Any:
    """An export as it is, or a checkpoint extracted (or its matching export reused)."""
    if not is_checkpoint(path):
        return load_attention_export(path)
    table = checkpoint_representations(path, args.dataset, args.export_dir, options_from_args(args))
    return load_attention_export(table.source["path"])


def run_focus(args: argparse.Namespace) -> int:
    cfg = from_args(focus_diag.FocusConfig, args)
    json_file(args)
    if args.export_dir and len(args.sources) > 1:
        raise UserInputError("--export-dir names one export; pass it with a single checkpoint")
    masks = [open_masks(m) for m in args.masks] if args.masks else None
    sources = [_source(s, args) for s in args.sources]
    doc = focus_diag.focus_document(sources, cfg, masks=masks, datasets=args.dataset)
    return emit(doc, focus_diag.text(doc), args)
