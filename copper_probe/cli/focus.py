"""``copper-probe focus``: how much of m^Z and m^V falls on segmentation-mask classes."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from copper_probe.cli.extract import add_extraction_args
from copper_probe.cli.viz import _episode_list
from copper_probe.errors import UserInputError

_MASK_HELP = (
    "mask folder of one dataset (repeat per dataset, in the extraction's order; default: DS/masks as "
    "'simulate --masks' writes it). Layout: DIR/info.json with 'classes' (names, index = class id) and "
    "DIR/episode_XXXXXX/<camera>.npz holding 'mask' uint8 [T, H, W] at the frame size, or DIR/episode_XXXXXX.npz "
    "with one such array per camera"
)


def _names(text: str) -> tuple[str, ...]:
    values = tuple(x.strip() for x in text.split(",") if x.strip())
    if not values:
        raise argparse.ArgumentTypeError(f"expected comma-separated class names, got {text!r}")
    return values


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "focus",
        help="attention focus: share of m^Z / m^V mass and top-q%% IoU on segmentation-mask classes",
        description="For every exported frame with attention, each map (m^Z, m^V) and view: the share of the "
        "view's attention mass on each mask class and on the task-relevant union (manipulated object + target + "
        "gripper), the IoU of the top-q% attention pixels with it, and the random-map baselines (area share; "
        "expected IoU of a random top-q% region). Mean and Student-t 95% CI over episodes, per variant.",
    )
    p.add_argument("sources", type=Path, nargs="+",
                   help="export directories with attention (one variant each), or checkpoints to extract")  # fmt: skip
    p.add_argument("--masks", type=Path, action="append", default=None, metavar="DIR", help=_MASK_HELP)
    p.add_argument("--q", type=float, default=10.0,
                   help="top-q%% of each view's pixels form the region (default 10)")  # fmt: skip
    p.add_argument("--smooth", action="store_true",
                   help="measure the figures' smoothed map (Gaussian, sigma = 6 px), not the resized one")  # fmt: skip
    p.add_argument("--relevant", type=_names, default=None, metavar="A,B",
                   help="classes of the task-relevant union (default: manipulated_object,target,gripper)")  # fmt: skip
    p.add_argument("--episodes", type=_episode_list, action="extend", default=None,
                   help="export episode ids, e.g. '0,3' (default: every episode with attention)")  # fmt: skip
    p.add_argument("--json", metavar="FILE", help="write the result document here ('-' for stdout)")
    p.add_argument("--export-dir", help="with one checkpoint: the export to reuse or write (default: the cache)")
    add_extraction_args(p)
    p.set_defaults(func=run_focus)


def _source(path: Path, args: argparse.Namespace) -> Any:
    """An export as it is, or a checkpoint extracted (or its matching export reused)."""
    from copper_probe.extractors.resolve import checkpoint_representations, is_checkpoint
    from copper_probe.extractors.attention import load_attention_export

    if not is_checkpoint(path):
        return load_attention_export(path)
    from copper_probe.cli.extract import options_from_args

    table = checkpoint_representations(path, args.dataset, args.export_dir, options_from_args(args))
    return load_attention_export(table.source["path"])


def run_focus(args: argparse.Namespace) -> int:
    from copper_probe.data.masks import open_masks
    from copper_probe.viz.focus import FocusConfig, focus_document, focus_table

    cfg = FocusConfig(q=args.q, smooth=args.smooth, relevant=args.relevant,
                      episodes=tuple(args.episodes) if args.episodes else None)  # fmt: skip
    if args.export_dir and len(args.sources) > 1:
        raise UserInputError("--export-dir names one export; pass it with a single checkpoint")
    masks = [open_masks(m) for m in args.masks] if args.masks else None
    sources = [_source(s, args) for s in args.sources]
    doc = focus_document(sources, cfg, masks=masks, datasets=args.dataset)
    table = focus_table(doc)
    from copper_probe.cli.diagnostics import emit

    return emit(doc, table, args)
