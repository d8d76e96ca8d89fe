"""``copper-probe attention`` (a Rerun recording of attention maps) and ``copper-probe explore`` (viser)."""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from copper_probe.cli.extract import add_extraction_args, options_from_args
from copper_probe.cli.output import STDOUT, add_json_flag, emit, json_file
from copper_probe.data.masks import open_masks
from copper_probe.diagnostics.focus import FocusConfig
from copper_probe.errors import UserInputError
from copper_probe.extractors.attention import load_attention_export
from copper_probe.extractors.resolve import checkpoint_representations, is_checkpoint
from copper_probe.parsing import episode_list, port
from copper_probe.viz.explorer import Explorer, load_variants
from copper_probe.viz.recording import (
    AttentionRecordingConfig,
    check_port_free,
    check_writable,
    open_viewer,
    stop_viewer,
    viewer_url,
    write_attention_recording,
)

if TYPE_CHECKING:
    from copper_probe.extractors.attention import AttentionExport

logger = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "attention",
        help="write the attention maps of exported frames as a Rerun recording",
        description="Draw m^Z (final read block) and m^V (sampler source patches) on the dataset's frames "
        "(PROTOCOL.md section 7) and write them, with the frames, sampler points, actions, states and the "
        "instruction, to a Rerun .rrd recording.",
    )
    p.add_argument(
        "source",
        type=Path,
        help="export directory with attention (from 'copper-probe extract'), or a checkpoint to extract "
        "first (its export is cached; --attention-frames sets the frames kept per episode)",
    )
    p.add_argument(
        "--episodes",
        type=episode_list,
        action="extend",
        default=None,
        help="export episode ids, e.g. '3,7' (default: every episode with attention)",
    )
    p.add_argument("--out", type=Path, required=True, help="the recording to write (FILE.rrd)")
    p.add_argument("--compare", type=Path, action="append", default=None, metavar="EXPORT",
                   help="another export or checkpoint drawn beside the first (repeatable: every variant of a study)")
    steps = p.add_mutually_exclusive_group()
    steps.add_argument("--all-steps", action="store_true", help="draw every frame with attention (default: six)")
    steps.add_argument("--frames-shown", dest="steps", type=int, default=6, metavar="N",
                       help="evenly spaced frames with attention drawn per episode (default: 6)")
    # The former name, kept for scripts; hidden because --steps elsewhere means optimizer steps (train).
    steps.add_argument("--steps", dest="steps_legacy", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--no-smooth", action="store_true", help="no Gaussian smoothing (sigma = 6 px) of the maps")
    p.add_argument("--masks", type=Path, action="append", default=None, metavar="DIR",
                   help="segmentation mask folder of each dataset (repeat, in the extraction's order; see "
                   "'copper-probe focus --help'): draws the masks and the attention focus as time series")  # fmt: skip
    p.add_argument("--focus-q", type=float, default=10.0,
                   help="with --masks: top-q%% of each view's pixels for the focus IoU (default 10)")  # fmt: skip
    viewer = p.add_mutually_exclusive_group()
    viewer.add_argument("--spawn", action="store_true", help="open the recording in the Rerun viewer")
    viewer.add_argument("--serve", action="store_true", help="serve the recording to browsers (rerun --serve-web)")
    p.add_argument("--bind", default="127.0.0.1", help="address --serve listens on (default: 127.0.0.1)")
    p.add_argument("--port", type=port, default=9090, help="web viewer port of --serve (default: 9090)")
    p.add_argument("--grpc-port", type=port, default=9876, help="gRPC port of --serve (default: 9876)")
    add_json_flag(p, "the summary")
    # --dataset (the frames of an export, or what a checkpoint is extracted on) comes with these options.
    add_extraction_args(p)
    p.set_defaults(func=run_attention)

    e = subparsers.add_parser(
        "explore",
        help="browse z trajectories in 3D and the attention maps in a browser (viser)",
        description="Serve a viser page: each export's representation projected on a PCA fitted on that "
        "export, one curve per episode coloured by time, perturbed states joined to their clean state, and a "
        "frame slider that shows the frame with its attention overlay.",
    )
    e.add_argument("exports", type=Path, nargs="+", help="export directories (one variant each)")
    e.add_argument(
        "--dataset",
        type=Path,
        action="append",
        default=None,
        help="LeRobot dataset with the frames (repeat in the extraction's order; default: from the export)",
    )
    e.add_argument("--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1)")
    e.add_argument("--port", type=port, default=8080, help="port to listen on (default: 8080)")
    e.set_defaults(func=run_explore)


def _attention_source(path: Path, args: argparse.Namespace) -> AttentionExport:
    """An export directory as it is, or a checkpoint extracted (or its cached export reused)."""

    if not is_checkpoint(path):
        return load_attention_export(path)

    table = checkpoint_representations(path, args.dataset, None, options_from_args(args))
    return load_attention_export(table.source["path"])


def run_attention(args: argparse.Namespace) -> int:
    if args.steps_legacy is not None:
        logger.warning("attention --steps is now --frames-shown (--steps is train's optimizer steps)")
        args.steps = args.steps_legacy
    if args.steps < 1:
        raise UserInputError(f"--frames-shown must be >= 1, got {args.steps}; or pass --all-steps")
    check_writable(args.out)
    json_file(args)
    if args.serve:
        check_port_free(args.bind, args.port)
        check_port_free(args.bind, args.grpc_port)
    sources = [_attention_source(args.source, args)]
    for other in args.compare or ():
        sources.append(_attention_source(other, args))
    episodes = args.episodes
    if episodes is None:
        episodes = [e for e in sources[0].episodes if sources[0].attention_frames(e)]
        if not episodes:
            raise UserInputError(
                f"{args.source} holds no attention (no extra.attn_rows in any shard); extract with --attention-frames"
            )
    cfg = AttentionRecordingConfig(
        episodes=tuple(episodes), steps=None if args.all_steps else args.steps, smooth=not args.no_smooth
    )
    masks = focus = None
    if args.masks:
        masks, focus = [open_masks(m) for m in args.masks], FocusConfig(q=args.focus_q)
    # A checkpoint is extracted on --dataset, so its export lists the same datasets in the same order.
    summary = write_attention_recording(sources, args.out, cfg, datasets=args.dataset, masks=masks, focus=focus)
    drawn = sum(len(s) for s in summary["steps"].values())
    emit(summary, None if args.json == STDOUT else (
        f"wrote {summary['recording']}: {len(summary['steps'])} episode(s), {drawn} step(s), "
        f"sources {', '.join(s['name'] for s in summary['sources'])}"), args)  # fmt: skip
    if args.spawn or args.serve:
        proc = open_viewer(args.out, serve=args.serve, bind=args.bind, port=args.port, grpc_port=args.grpc_port)
        if args.serve:
            first = summary["steps"][str(cfg.episodes[0])][0]
            print(f"serving on {viewer_url(args.port, args.grpc_port, args.bind, first)} (Ctrl-C stops)")
            try:
                return int(proc.wait())
            except KeyboardInterrupt:
                stop_viewer(proc)
    return 0


def run_explore(args: argparse.Namespace) -> int:
    variants = load_variants(args.exports, datasets=args.dataset)
    explorer = Explorer(variants, host=args.host, port=args.port)
    print(f"explorer on http://{args.host}:{explorer.port} (Ctrl-C stops)")
    try:
        explorer.wait()
    except KeyboardInterrupt:
        pass
    finally:
        explorer.stop()
        _exit_if_threads_linger()
    return 0


def _exit_if_threads_linger(grace_s: float = 10.0) -> None:
    """After a server stopped, leave even if one of its threads does not: Ctrl-C must end the process.

    viser joins its event-loop thread for a bounded time only; on a loaded machine that thread can
    outlive ``stop()``, and the interpreter would then wait for it at exit, for ever.
    """
    deadline = time.monotonic() + grace_s
    for thread in threading.enumerate():
        if thread is threading.main_thread() or thread.daemon:
            continue
        thread.join(max(0.0, deadline - time.monotonic()))
    lingering = [t.name for t in threading.enumerate() if t is not threading.main_thread() and not t.daemon and t.is_alive()]
    if lingering:
        logger.warning("the server's threads %s did not stop within %.0f s; exiting anyway", lingering, grace_s)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
