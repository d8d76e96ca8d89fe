"""``copper-probe extract``: from a checkpoint and datasets to an export directory.

The extraction arguments are shared with the diagnostics, which accept a checkpoint
as their input (``add_extraction_args`` / ``options_from_args``).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from copper_probe._atomic import check_writable, check_writable_folder
from copper_probe.cli.output import STDOUT, add_json_flag, emit
from copper_probe.errors import UserInputError
from copper_probe.extractors.copper import ExtractOptions, extract_checkpoint
from copper_probe.extractors.pipeline import torchrun_ranks
from copper_probe.extractors.sampling import SamplingConfig
from copper_probe.io import load_export, save_feature_file
from copper_probe.parsing import str_list


def add_extraction_args(p: argparse.ArgumentParser, *, stride_flag: str = "--stride") -> None:
    """The options that say how a checkpoint is extracted (for ``extract`` and the diagnostics)."""
    g = p.add_argument_group("extraction (when the input is a checkpoint)")
    g.add_argument("--dataset", action="append", default=None, metavar="DS",
                   help="LeRobot dataset root (repeat for several: LIBERO suites, one RoboTwin dataset per task)")
    g.add_argument("--episodes-per-task", type=int, help="episodes drawn per task (default: every episode)")
    g.add_argument("--sample-seed", type=int, default=0, help="seed of the per-task episode draw (default 0)")
    g.add_argument("--tasks", type=str_list, help="task indices or texts to keep (default: all)")
    g.add_argument(stride_flag, dest="extract_stride", type=int, default=1,
                   help="record every N-th frame (default 1: every frame)")
    g.add_argument("--frames-per-episode", type=int, default=16, help="sampled valid frames per episode (default 16)")
    g.add_argument("--attention-frames", type=int, default=6, help="frames per episode whose attention is kept (default 6)")
    g.add_argument("--max-episodes", type=int, help="keep only the first N chosen episodes per dataset")
    g.add_argument("--reps", type=str_list, default=("z", "v"), help="representations to export: z,v,f,f_k (default z,v)")
    g.add_argument("--z-source", choices=("online", "ema"), default="online",
                   help="online z_t (default) or the EMA compactor's z~ (the prediction target space)")
    g.add_argument("--read-block", type=int, help="export this read block's output (0-based) as z instead")
    g.add_argument("--mot-layer", type=int, help="export the MoT video stream's hidden state after this layer")
    g.add_argument("--perturbations", type=str_list, help="perturbation names (default: all five)")
    g.add_argument("--noise-seed", type=int, default=0, help="base seed of sensor_noise (default 0)")
    g.add_argument("--batch-size", type=int, default=16, help="rows per model call (default 16)")
    g.add_argument("--episodes-per-shard", type=int, default=1, help="episodes per shard file (default 1)")
    g.add_argument("--device", default="cpu", help="torch device (default cpu)")
    g.add_argument("--dtype", choices=("float32", "bfloat16", "float16", "checkpoint"),
                   help="model dtype; checkpoint keeps the stored one (default: bfloat16 on GPU, float32 on CPU)")
    g.add_argument("--threads", type=int, help="torch CPU threads (default: torch's own choice)")
    g.add_argument("--resize", choices=("direct", "center_crop"), default="direct", help="frame resize (default direct)")
    g.add_argument("--cameras", type=str_list, help="dataset camera per model view, in view order")
    g.add_argument("--world-encoder", default="auto", help="auto, pixels, or the V-JEPA 2.1 .pt file")
    g.add_argument("--text-embeddings", help="precomputed text embeddings (.safetensors, see the README)")
    g.add_argument("--text-encoder", help="umT5 folder (default: searched beside the checkpoint)")
    g.add_argument("--text-cache", help="text embedding cache folder (default: <cache>/text)")
    g.add_argument("--text-overflow", choices=("truncate", "error"),
                   help="an instruction longer than the checkpoint's text length (default: LIBERO truncates, else error)")
    g.add_argument("--preset", help="preset of a released checkpoint (default: from its config)")
    g.add_argument("--surgery", metavar="FILE.npz", help="project a subspace out of z (geometry --export-bases)")
    g.add_argument("--surgery-mode", choices=("nuisance", "temporal", "random"), default="nuisance",
                   help="which basis to remove (default nuisance)")
    g.add_argument("--surgery-rank", type=int, default=8, help="leading directions removed (default 8)")


def options_from_args(args: argparse.Namespace, variant: str | None = None) -> Any:
    """``ExtractOptions`` from parsed arguments."""
    import torch


    if args.threads is not None:
        if args.threads < 1:
            raise UserInputError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    sampling = SamplingConfig(
        episodes_per_task=args.episodes_per_task, seed=args.sample_seed, tasks=args.tasks, stride=args.extract_stride,
        frames_per_episode=args.frames_per_episode, attention_frames=args.attention_frames,
        max_episodes=args.max_episodes,
    )  # fmt: skip
    return ExtractOptions(
        sampling=sampling, reps=tuple(args.reps), z_source=args.z_source,
        read_block=args.read_block, mot_layer=args.mot_layer, perturbations=args.perturbations, noise_seed=args.noise_seed,
        batch_size=args.batch_size, episodes_per_shard=args.episodes_per_shard, device=args.device, dtype=args.dtype,
        resize=args.resize, cameras=args.cameras, world_encoder=args.world_encoder,
        text_embeddings=args.text_embeddings, text_encoder=args.text_encoder, text_cache=args.text_cache,
        text_overflow=args.text_overflow,
        preset=args.preset, variant=variant, surgery=args.surgery, surgery_mode=args.surgery_mode,
        surgery_rank=args.surgery_rank,
    )  # fmt: skip


def register(subparsers: Any) -> None:
    """Add ``extract``."""
    p = subparsers.add_parser("extract", help="extract representations from a checkpoint on LeRobot datasets")
    p.add_argument("checkpoint", nargs="+",
                   help="policy.pt or toolkit folder; several make a series of variants (OUT/<name>/ each)")
    p.add_argument("--out", required=True, help="export directory to write (resumed when it exists)")
    p.add_argument("--variant", help="variant name recorded in the export (default: the checkpoint's)")
    p.add_argument("--variant-names", type=str_list, help="with several checkpoints: one name each (default: folder names)")
    p.add_argument("--feature-file", metavar="FILE", help="also write the flat feature file (.npz / .safetensors)")
    p.add_argument("--overwrite", action="store_true", help="start again in an --out that holds another extraction")
    add_json_flag(p, "the run summary")
    add_extraction_args(p)
    p.set_defaults(func=run_extract)


def series_names(checkpoints: list[str], names: tuple[str, ...] | None) -> list[str]:
    """One variant name per checkpoint of a series: given, or the folder / file stem."""
    if names is not None:
        if len(names) != len(checkpoints):
            raise UserInputError(f"--variant-names gives {len(names)} names for {len(checkpoints)} checkpoints")
        out = list(names)
    else:
        out = [Path(c).stem if Path(c).is_file() else Path(c).name for c in checkpoints]
    if len(set(out)) != len(out):
        raise UserInputError(f"the series' variant names repeat ({', '.join(out)}); pass --variant-names")
    return out


def run_extract(args: argparse.Namespace) -> int:
    if not args.dataset:
        raise UserInputError("extract needs --dataset DS (a LeRobot dataset root; repeat for several)")
    if args.feature_file and Path(args.feature_file).suffix not in (".npz", ".safetensors"):
        raise UserInputError(f"--feature-file must end in .npz or .safetensors, got '{args.feature_file}'")
    check_writable_folder(args.out, "--out")
    if args.feature_file:
        check_writable(args.feature_file, "--feature-file")
    ranks = torchrun_ranks()
    series = len(args.checkpoint) > 1
    if series and args.variant:
        raise UserInputError("--variant names one checkpoint; with a series pass --variant-names")
    names = series_names(args.checkpoint, args.variant_names) if series else [args.variant]
    summaries = []
    for ckpt, name in zip(args.checkpoint, names, strict=True):
        out = Path(args.out) / name if series else Path(args.out)
        summary = extract_checkpoint(ckpt, args.dataset, out, options_from_args(args, name), overwrite=args.overwrite,
                                     ranks=ranks)  # fmt: skip
        if args.feature_file and ranks.rank == 0:
            target = Path(args.feature_file)
            if series:
                target = target.with_name(f"{target.stem}-{name}{target.suffix}")
            save_feature_file(load_export(out), target)
            summary["feature_file"] = str(target)
        summaries.append(summary)
    if ranks.rank != 0:
        return 0
    lines = []
    for s in summaries:
        if s.get("reused"):
            lines.append(f"{s['out']}: already complete (same checkpoint and settings); nothing extracted")
        else:
            lines.append(f"{s['out']}: {s['rows']} rows in {s['seconds']} s ({s['frames_per_second']} frames/s; "
                         f"model {s['stages']['model']} s, waiting for frames {s['stages']['wait_input']} s, "
                         f"write {s['stages']['write']} s)")  # fmt: skip
    return emit(summaries if series else summaries[0], None if args.json == STDOUT else "\n".join(lines), args,
                sort_keys=True)  # fmt: skip
