"""``doctor``: check a checkpoint, datasets, an export and the machine before a long run.

Prints one line per check, ``<ok|warning|error>: <check>: <message>`` (a warning or an
error says how to fix it), then a count; ``--json`` prints the document of
``copper_probe.doctor.doctor_document`` instead. Exit code 2 when any check is an
error, else 0.
"""

from __future__ import annotations

import argparse
from typing import Any

from copper_probe.cli.output import STDOUT, add_json_flag, emit
from copper_probe.doctor import DoctorOptions, doctor_document, run_doctor
from copper_probe.errors import UserInputError
from copper_probe.parsing import str_list


def register(sub: Any) -> None:
    p = sub.add_parser("doctor", help="check a checkpoint, datasets, an export and the machine before a long run")
    p.add_argument("checkpoint", nargs="?", metavar="CKPT", help="policy.pt or a toolkit checkpoint folder")
    p.add_argument("--dataset", action="append", default=[], metavar="DS", help="LeRobot dataset root (repeatable)")
    p.add_argument("--export", metavar="EXPORT", help="an export directory that should belong to CKPT")
    p.add_argument("--out", help="where the export will be written, for the disk check (default: the export cache)")
    p.add_argument("--preset", help="preset of a released checkpoint (default: from its config)")
    p.add_argument("--world-encoder", default="auto", help="auto, pixels, or the V-JEPA 2.1 .pt file (as extract)")
    p.add_argument("--text-embeddings", help="precomputed text embeddings (.safetensors)")
    p.add_argument("--text-encoder", help="umT5 folder (default: searched beside the checkpoint)")
    p.add_argument("--cameras", type=str_list, help="dataset camera per model view, in view order")
    p.add_argument("--resize", choices=("direct", "center_crop"), default="direct", help="frame resize (default direct)")
    p.add_argument("--stride", type=int, default=1, help="record every N-th frame, for the size estimate (default 1)")
    p.add_argument("--frames-per-episode", type=int, default=16,
                   help="sampled frames per episode, for the size estimate (default 16)")
    p.add_argument("--attention-frames", type=int, default=6,
                   help="frames per episode with attention kept, for the size estimate (default 6)")
    p.add_argument("--sim", action="store_true", help="the run simulates: MuJoCo that cannot render is an error")
    p.add_argument("--device", help="torch device the run will use (default: not checked)")
    add_json_flag(p, "the checks")
    p.set_defaults(func=run_doctor_cmd)


def run_doctor_cmd(args: argparse.Namespace) -> int:
    for flag, value in (("--stride", args.stride), ("--frames-per-episode", args.frames_per_episode)):
        if value < 1:
            raise UserInputError(f"{flag} must be >= 1, got {value}")
    if args.attention_frames < 0:
        raise UserInputError(f"--attention-frames must be >= 0, got {args.attention_frames}")
    opts = DoctorOptions(
        out=args.out, preset=args.preset, world_encoder=args.world_encoder, text_embeddings=args.text_embeddings,
        text_encoder=args.text_encoder, cameras=args.cameras, resize=args.resize, stride=args.stride,
        frames_per_episode=args.frames_per_episode, attention_frames=args.attention_frames, simulate=args.sim,
        device=args.device,
    )  # fmt: skip
    checks = run_doctor(args.checkpoint, args.dataset, args.export, opts)
    doc = doctor_document(checks)
    n = doc["counts"]
    lines = [c.line() for c in checks] + [f"{n['error']} error(s), {n['warning']} warning(s), {n['ok']} ok"]
    emit(doc, None if args.json == STDOUT else "\n".join(lines), args)
    return int(doc["exit_code"])
