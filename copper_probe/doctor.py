"""Checks before a long run: does the checkpoint, dataset, export and machine have what it needs?

:func:`run_doctor` returns one :class:`Check` per question, each ``ok``, ``warning``
or ``error`` with a message that, for the last two, says how to fix it:

=============  ==================================================================
check          question
=============  ==================================================================
checkpoint     the checkpoint opens (``read_checkpoint``) and its config resolves
keys           every tensor of its model is there with its shape (``check_keys``)
dataset        each dataset opens (LeRobot v2.1 / v3.0 metadata)
world encoder  the world encoder extraction will use is found (pixel patches need
               no file; V-JEPA 2.1 is searched like ``extract`` searches it)
text encoder   the text source is found: precomputed embeddings holding every
               instruction of the datasets, or the umT5 folder
cameras        each checkpoint view has a dataset camera (as ``extract`` maps them),
               at an aspect ratio the resize accepts, and its first frame decodes
export         the export is complete, its shards are there, and it was extracted
               from this checkpoint (content hash in its provenance)
disk           the folder extraction writes to has room for the estimated export
mujoco         MuJoCo renders offscreen (EGL, else OSMesa), for ``simulate``
device         the requested torch device exists (with ``--device``)
=============  ==================================================================

A check whose input failed an earlier check (the cameras of a checkpoint that does
not open) is not run. The only file written is the checkpoint-hash cache entry that
extraction writes too; the files read are the inputs' metadata, one frame per
camera, the checkpoint's tensors (for its content hash, when an export is checked)
and the export's manifest.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import logging
import math
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from safetensors import SafetensorError, safe_open

from copper_probe import __version__
from copper_probe.data.lerobot import open_dataset
from copper_probe.data.sim._gl import _probe
from copper_probe.diagnostics import DIAGNOSTICS, unmet_needs
from copper_probe.errors import UserInputError
from copper_probe.extractors.cache import cache_root, cached_checkpoint_hash
from copper_probe.extractors.copper import check_sizes, map_views
from copper_probe.io.export import check_export_structure, read_manifest
from copper_probe.models.checkpoint import check_keys as strict_keys
from copper_probe.models.checkpoint import read_checkpoint, resolve_config
from copper_probe.models.pretrained import (
    beside_text_embeddings,
    find_encoders,
    plan_world_encoder,
)
from copper_probe.models.text_encoder import (
    PrecomputedTextEmbeddings,
    TextEncoderConfig,
)

logger = logging.getLogger(__name__)

STATUSES = ("ok", "warning", "error")
# Free space below this multiple of the estimated export size is a warning.
DISK_WARN_FACTOR = 1.5
# The five perturbations of PROTOCOL.md section 3, each one perturbed row per sampled frame.
PERTURBATIONS_PER_FRAME = 5
_CAUGHT = (UserInputError, ValueError, OSError)


@dataclasses.dataclass(frozen=True)
class Check:
    """The answer to one question."""

    name: str  # which check ("checkpoint", "keys", ...)
    status: str  # "ok", "warning" or "error"
    message: str  # what was found; for a warning or an error, also the fix

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"Check.status must be one of {STATUSES}, got {self.status!r}")

    def line(self) -> str:
        """``<status>: <name>: <message>``, the line the CLI prints."""
        return f"{self.status}: {self.name}: {self.message}"


@dataclasses.dataclass(frozen=True)
class DoctorOptions:
    """What the run to come will use, as far as the checks need it."""

    out: str | None = None  # where the export will be written (None: the export cache)
    preset: str | None = None  # preset of a released checkpoint (None: from its config)
    world_encoder: str = "auto"  # "auto", "pixels" or a V-JEPA 2.1 file, as extract takes it
    text_embeddings: str | None = None  # precomputed text embeddings file
    text_encoder: str | None = None  # umT5 folder (None: searched beside the checkpoint)
    cameras: tuple[str, ...] | None = None  # dataset camera per view, in view order (None: by key)
    resize: str = "direct"  # "direct" or "center_crop", as extract takes it
    stride: int = 1  # record every stride-th frame (for the size estimate)
    frames_per_episode: int = 16  # sampled frames per episode (for the size estimate)
    attention_frames: int = 6  # frames per episode whose attention is kept (for the size estimate)
    simulate: bool = False  # the run simulates: a MuJoCo that cannot render is an error, not a warning
    device: str | None = None  # torch device the run uses (None: not checked)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


# ---- the checks ---------------------------------------------------------------------------
def check_checkpoint(path: str | os.PathLike[str], preset: str | None) -> tuple[Check, Any, Any]:
    """(check, raw checkpoint or None, resolved config or None)."""

    try:
        raw = read_checkpoint(path)
        cfg = resolve_config(raw, preset)
    except _CAUGHT as exc:
        return Check("checkpoint", "error", _first_line(exc)), None, None
    untrained = ", untrained" if cfg.untrained else ""
    return (Check("checkpoint", "ok", f"{path} opens ({raw.format} format, preset {cfg.preset}, variant "
                                      f"{cfg.variant}{untrained})"), raw, cfg)  # fmt: skip


def check_keys(raw: Any, cfg: Any) -> Check:
    try:
        strict_keys(raw, cfg)
    except _CAUGHT as exc:
        return Check("keys", "error", _first_line(exc))
    return Check("keys", "ok", f"all {len(raw.tensors)} tensors of a {cfg.preset} model (variant {cfg.variant}) "
                               "are present with their shapes")  # fmt: skip


def check_world_encoder(checkpoint: str | os.PathLike[str], cfg: Any, choice: str) -> Check:
    """The world encoder ``extract --world-encoder choice`` would use, found or not."""

    if not cfg.use_world:
        return Check("world encoder", "ok", f"variant {cfg.variant} has no world input; none is needed")
    try:
        plan = plan_world_encoder(cfg.world_encoder, cfg.world_dim, choice)
    except UserInputError as exc:
        return Check("world encoder", "error", _first_line(exc))
    if plan.kind == "pixels":
        return Check("world encoder", "ok", f"pixel patches projected to width {cfg.world_dim} (no file needed)")
    try:
        found = find_encoders(checkpoint, world_encoder=plan.path, need_world=True, need_text=False).world_encoder
    except _CAUGHT as exc:
        return Check("world encoder", "error", _first_line(exc))
    return Check("world encoder", "ok", f"V-JEPA 2.1 ViT-L at {found}")


def check_text(checkpoint: str | os.PathLike[str], cfg: Any, opts: DoctorOptions,
               instructions: Sequence[str] | None) -> Check:  # fmt: skip
    """Precomputed embeddings that hold every instruction, or a umT5 folder."""


    embeddings = beside_text_embeddings(checkpoint, opts.text_embeddings, opts.text_encoder)  # as extraction does
    if embeddings is not None:
        overflow = "truncate" if cfg.preset.endswith("libero") else "error"
        try:
            tcfg = TextEncoderConfig(max_length=cfg.text_max_tokens, overflow=overflow, embed_dim=cfg.text_dim)
            pre = PrecomputedTextEmbeddings(embeddings, tcfg)
            if instructions:
                pre.encode(sorted(set(instructions)))
        except _CAUGHT as exc:
            return Check("text encoder", "error", _first_line(exc))
        held = (f"holds all {len(set(instructions))} instructions of the dataset" if instructions
                else f"holds {len(pre.texts)} instructions (pass --dataset to check they cover its tasks)")  # fmt: skip
        return Check("text encoder", "ok", f"precomputed embeddings {embeddings} {held}")
    try:
        files = find_encoders(checkpoint, text_encoder=opts.text_encoder, need_world=False).text_encoder
    except _CAUGHT as exc:
        return Check("text encoder", "error", f"{_first_line(exc)}; or pass --text-embeddings FILE "
                                              "(copper_probe.models.text_encoder.save_text_embeddings writes one)")  # fmt: skip
    return Check("text encoder", "ok", f"umT5 at {files.model_dir}")


def check_dataset(root: str | os.PathLike[str]) -> tuple[Check, Any]:
    """(check, the opened dataset or None)."""

    try:
        ds = open_dataset(root)
    except _CAUGHT as exc:
        return Check("dataset", "error", _first_line(exc)), None
    cams = ", ".join(k.split("observation.images.", 1)[-1] for k in ds.cameras) or "none"
    return (Check("dataset", "ok", f"{root} opens (LeRobot {ds.version}, {len(ds.episodes)} episodes, "
                                   f"{len(ds.tasks)} tasks, {ds.fps} fps, cameras {cams})"), ds)  # fmt: skip


def check_cameras(cfg: Any, ds: Any, opts: DoctorOptions) -> Check:
    """Every view has a camera the resize accepts, and the first frame of each decodes."""

    try:
        keys = map_views(cfg, ds, list(opts.cameras) if opts.cameras else None)
        check_sizes(cfg, ds, keys, opts.resize)
    except _CAUGHT as exc:
        return Check("cameras", "error", _first_line(exc))
    if not ds.episodes:
        return Check("cameras", "error", f"{ds.root} lists no episode, so no frame can be read; copy the dataset again")
    first = ds.episodes[0].episode_index
    try:
        frames = ds.frames(first, [0], keys)
    except ImportError as exc:
        return Check("cameras", "error", f"decoding {ds.root} needs {exc.name or 'a missing module'}: "
                                         "pip install 'copper-probe[data]'")  # fmt: skip
    except (*_CAUGHT, RuntimeError) as exc:
        return Check("cameras", "error", f"{ds.root} episode {first} frame 0 does not decode ({_first_line(exc)}); "
                                         "copy the dataset again")  # fmt: skip
    pairs = []
    for view, key in zip(cfg.views, keys, strict=True):
        h, w = frames[key].shape[1:3]
        pairs.append(f"{view.key.split('observation.images.', 1)[-1]} <- {key.split('observation.images.', 1)[-1]} "
                     f"({h}x{w} -> {view.height}x{view.width})")  # fmt: skip
    return Check("cameras", "ok", f"{'; '.join(pairs)}; frame 0 of episode {first} decodes")


def check_export(export: str | os.PathLike[str], checkpoint: str | os.PathLike[str] | None, preset: str | None,
                 opened: bool) -> Check:  # fmt: skip
    """The export is complete and, with a checkpoint that opened, was extracted from it."""

    root = Path(export)
    try:
        manifest = check_export_structure(root)
    except _CAUGHT as exc:
        return Check("export", "error", _first_line(exc))
    made_by = ((manifest.get("provenance") or {}).get("checkpoint") or {}).get("content_hash")
    rows = f"{manifest.get('rows', 0)} rows, variant {manifest.get('variant')}"
    if checkpoint is None or not opened:
        return Check("export", "ok", f"{root} is complete ({rows}; checkpoint {made_by or 'not recorded'})")
    if made_by is None:
        return Check("export", "warning", f"{root} records no checkpoint hash ({rows}), so it cannot be matched to "
                                          f"{checkpoint}; extract it again with copper-probe extract to be sure")  # fmt: skip
    try:
        content = cached_checkpoint_hash(checkpoint, preset)
    except _CAUGHT as exc:
        return Check("export", "error", f"the content hash of {checkpoint} cannot be computed ({_first_line(exc)})")
    if made_by != content:
        return Check("export", "error", f"{root} was extracted from checkpoint {made_by}, not from {checkpoint} "
                                        f"({content}); pass the export of this checkpoint or extract a new one with "
                                        f"copper-probe extract {checkpoint} --out NEW_EXPORT")  # fmt: skip
    return Check("export", "ok", f"{root} was extracted from this checkpoint ({content}; {rows})")


def check_diagnostics(export: str | os.PathLike[str]) -> Check:
    """Which diagnostics of the registry the export can feed, and what the others lack.

    Reads only the manifest and the shards' headers (key names), not the tensors.
    """
    root = Path(export)
    try:
        manifest = read_manifest(root)
        keys: set[str] = set()
        for entry in manifest.get("shards", []):
            with safe_open(str(root / entry["file"]), framework="pt") as fh:
                keys.update(fh.keys())
    except _CAUGHT as exc:
        return Check("diagnostics", "error", _first_line(exc))
    except SafetensorError as exc:
        return Check("diagnostics", "error", f"{root}: a shard is not a readable safetensors file ({exc}); "
                                             "rerun the extraction")  # fmt: skip
    if ((manifest.get("provenance") or {}).get("checkpoint") or {}).get("path"):
        keys.add("checkpoint")
    ready, lacking = [], []
    for name, diag in DIAGNOSTICS.items():
        unmet = unmet_needs(diag, keys)
        if unmet:
            lacking.append(f"{name} (needs {'; '.join(unmet)})")
        else:
            ready.append(name)
    text = f"the export feeds {', '.join(ready) or 'no diagnostic'}"
    if lacking:
        text += f"; not {', '.join(lacking)}"
    return Check("diagnostics", "ok" if ready else "warning", text)


def estimate_export_bytes(cfg: Any, datasets: Sequence[Any], opts: DoctorOptions) -> int:
    """Bytes an extraction of every episode of ``datasets`` writes (z and v float32, actions, extras).

    Per recorded frame: z [K, d], v [|v_t|, d_v], the action chunk [H, A] and the
    sampler points; per sampled frame five perturbed z and v; per attention frame the
    read-block probabilities [heads, K, N] (float16) and m^V [N]. Headers and the
    manifest are small against these.
    """
    k, d = cfg.num_queries, cfg.compact_dim
    row = 4 * (k * d + cfg.num_current_tokens * cfg.hidden_dim + 2 * cfg.num_current_tokens)
    action = 4 * cfg.action_horizon * cfg.action_dim + cfg.action_horizon + 16  # chunk, pad flags, ids
    attention = 2 * cfg.compact_heads * k * cfg.num_patches + 4 * cfg.num_patches
    total = 0
    for ds in datasets:
        for ep in ds.episodes:
            recorded = math.ceil(ep.length / opts.stride)
            # Valid frames t = k·stride have a next recorded frame and a full action chunk.
            last = min(ep.length - cfg.action_horizon, ep.length - 1 - opts.stride)
            sampled = min(opts.frames_per_episode, last // opts.stride + 1 if last >= 0 else 0)
            kept = min(opts.attention_frames, recorded)
            total += recorded * (row + action) + sampled * PERTURBATIONS_PER_FRAME * row + kept * attention
    return total


def _existing(path: Path) -> Path:
    path = path.absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_disk(cfg: Any, datasets: Sequence[Any], opts: DoctorOptions) -> Check:
    """Free space where the export goes against its estimated size (when a checkpoint and dataset tell it)."""

    target = Path(opts.out) if opts.out else cache_root() / "exports"
    where = _existing(target)
    try:
        free = shutil.disk_usage(where).free
    except OSError as exc:
        return Check("disk", "error", f"cannot read the free space at {where} ({exc.strerror}); pass a writable --out")
    if cfg is None or not datasets:
        return Check("disk", "ok", f"{_bytes(free)} free at {where} (export size not estimated: pass a checkpoint "
                                   "and --dataset)")  # fmt: skip
    need = estimate_export_bytes(cfg, datasets, opts)
    if free < need:
        return Check("disk", "error", f"{_bytes(free)} free at {where}, the export needs about {_bytes(need)}; "
                                      "free space or pass --out on a larger disk")  # fmt: skip
    if free < DISK_WARN_FACTOR * need:
        return Check("disk", "warning", f"{_bytes(free)} free at {where}, the export needs about {_bytes(need)}: "
                                        "little to spare; free space or pass --out on a larger disk")  # fmt: skip
    return Check("disk", "ok", f"{_bytes(free)} free at {where}, the export needs about {_bytes(need)}")


@functools.cache
def _render_probe(backend: str, env_key: tuple[tuple[str, str], ...]) -> str | None:
    """None if MuJoCo renders with ``backend`` in a fresh process (cached per environment)."""

    return _probe(backend)


def _probe_now(backend: str) -> str | None:
    names = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "__EGL_VENDOR_LIBRARY_FILENAMES", "LD_LIBRARY_PATH")
    return _render_probe(backend, tuple((k, os.environ.get(k, "")) for k in names))


def check_mujoco(simulate: bool) -> Check:
    """MuJoCo renders offscreen: with the user's MUJOCO_GL, else EGL, else OSMesa."""
    bad = "error" if simulate else "warning"
    why = "" if simulate else " (only copper-probe simulate needs it)"
    if importlib.util.find_spec("mujoco") is None:
        return Check("mujoco", bad, f"MuJoCo is not installed{why}; pip install 'copper-probe[sim]'")
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        err = _probe_now(chosen)
        if err is None:
            return Check("mujoco", "ok", f"renders offscreen with MUJOCO_GL={chosen}")
        return Check("mujoco", bad, f"cannot render with MUJOCO_GL={chosen} ({err}){why}; install its libraries "
                                    "(libegl1 for egl, libosmesa6 for osmesa) or set MUJOCO_GL to a working backend")  # fmt: skip
    egl = _probe_now("egl")
    if egl is None:
        return Check("mujoco", "ok", "renders offscreen with EGL (MUJOCO_GL=egl)")
    osmesa = _probe_now("osmesa")
    if osmesa is None:
        return Check("mujoco", "warning", f"EGL cannot render ({egl}); OSMesa can, in software and slower: install "
                                          "libegl1 and a GPU driver for EGL, or export MUJOCO_GL=osmesa")  # fmt: skip
    return Check("mujoco", bad, f"cannot render offscreen ({egl}; {osmesa}){why}; install libegl1 (or libosmesa6) "
                                "or set MUJOCO_GL to a working backend")  # fmt: skip


def check_device(device: str) -> Check:
    import torch

    try:
        dev = torch.device(device)
    except RuntimeError:
        return Check("device", "error", f"{device!r} is not a torch device; pass cpu, cuda or cuda:N")
    if dev.type == "cpu":
        return Check("device", "ok", f"cpu ({torch.get_num_threads()} torch threads)")
    if dev.type != "cuda":
        return Check("device", "warning", f"{device}: only cpu and cuda are checked; make sure torch can use it")
    if not torch.cuda.is_available():
        return Check("device", "error", f"{device} requested but torch {torch.__version__} sees no CUDA device "
                                        f"(built for CUDA {torch.version.cuda}); install a CUDA build of torch or "
                                        "pass --device cpu")  # fmt: skip
    index = dev.index or 0
    if index >= torch.cuda.device_count():
        return Check("device", "error", f"{device} requested but torch sees {torch.cuda.device_count()} CUDA device(s); "
                                        "pass an index below that")  # fmt: skip
    props = torch.cuda.get_device_properties(index)
    return Check("device", "ok", f"cuda:{index} is {props.name} with {props.total_memory / 2**30:.0f} GiB")


# ---- all of them ---------------------------------------------------------------------------
def run_doctor(checkpoint: str | os.PathLike[str] | None = None, datasets: Sequence[str | os.PathLike[str]] = (),
               export: str | os.PathLike[str] | None = None, opts: DoctorOptions = DoctorOptions()) -> list[Check]:  # fmt: skip
    """Every check that the given inputs allow, in a fixed order (see the module docstring)."""
    checks: list[Check] = []
    raw = cfg = None
    if checkpoint is not None:
        first, raw, cfg = check_checkpoint(checkpoint, opts.preset)
        checks.append(first)
        if cfg is not None:
            checks.append(check_keys(raw, cfg))
    opened = []
    for root in datasets:
        check, ds = check_dataset(root)
        checks.append(check)
        if ds is not None:
            opened.append(ds)
    if checkpoint is not None and cfg is not None:
        instructions = [ep.task for ds in opened for ep in ds.episodes] if opened else None
        checks.append(check_world_encoder(checkpoint, cfg, opts.world_encoder))
        checks.append(check_text(checkpoint, cfg, opts, instructions))
        checks.extend(check_cameras(cfg, ds, opts) for ds in opened)
    if export is not None:
        checks.append(check_export(export, checkpoint, opts.preset, cfg is not None))
        checks.append(check_diagnostics(export))
    checks.append(check_disk(cfg, opened, opts))
    checks.append(check_mujoco(opts.simulate))
    if opts.device is not None:
        checks.append(check_device(opts.device))
    for c in checks:
        logger.debug("%s", c.line())
    return checks


def doctor_document(checks: Sequence[Check]) -> dict[str, Any]:
    """The ``--json`` output: every check and the counts per status."""

    counts = {s: sum(c.status == s for c in checks) for s in STATUSES}
    return {
        "command": "doctor",
        "toolkit": {"name": "copper-probe", "version": __version__},
        "checks": [dataclasses.asdict(c) for c in checks],
        "counts": counts,
        "exit_code": 2 if counts["error"] else 0,
    }
