"""The extraction loop shared by every model: frames in, an export directory out.

A :class:`BatchEncoder` turns a batch of decoded (and perhaps perturbed) camera frames
into representations; everything else lives here: decoding, the five perturbations
on the stored frames (before any resizing), batching within a shard, the action
chunks, progress with frames/s, shard writing, resume and rank sharding.

Determinism: a batch never crosses a shard, and shards are whole episodes in plan
order, so the same shard is computed from the same batches whether the run was
interrupted, resumed, or split over ranks. A decoding thread prepares the next batch
while the model runs on the current one, and a writer thread saves the finished shard
while the next is computed; the order of batches is fixed by the plan.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import queue
import shutil
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from safetensors import SafetensorError, safe_open

from copper_probe import __version__
from copper_probe._atomic import atomic_write_text, first_missing
from copper_probe._device import busy_note
from copper_probe.data.perturbations import apply_to_views
from copper_probe.errors import UserInputError
from copper_probe.extractors.sampling import EpisodePlan
from copper_probe.io.export import MANIFEST, ExportWriter
from copper_probe.io.features import file_sha256
from copper_probe.io.safetensors_io import save_safetensors
from copper_probe.io.table import REP_NAMES

logger = logging.getLogger(__name__)

PLAN_FILE = "extraction.json"
CLEAN = -1


@dataclass(frozen=True)
class FrameItem:
    """One model input: a frame of an episode, clean or under one perturbation."""

    plan: EpisodePlan  # the episode
    frame: int  # frame id
    kind: int  # CLEAN or an index into the perturbation names
    attention: bool  # keep this row's read attention


@dataclass
class FrameBatch:
    """Decoded inputs of a batch, in item order."""

    items: list[FrameItem]  # what each row is
    images: dict[str, np.ndarray]  # dataset camera key -> uint8 [B, H, W, 3] (perturbed where the item says)
    previous: dict[str, np.ndarray] | None  # the frame before each (same perturbation), for two-frame clips
    state: np.ndarray | None  # observation.state [B, S] float32, or None when the dataset has none
    instructions: list[str]  # task text per row

    def __len__(self) -> int:
        return len(self.items)


@dataclass
class EncodedBatch:
    """What an encoder returns for a batch of B rows."""

    reps: dict[str, torch.Tensor]  # representation name -> float [B, ...] (stored as float32)
    extras: dict[str, torch.Tensor] = field(default_factory=dict)  # per-row extras [B, ...] -> extra.<name>
    attention: dict[str, torch.Tensor] = field(default_factory=dict)  # per-row maps kept for attention rows only


class BatchEncoder(Protocol):
    """A model seen by the extraction loop."""

    cameras: list[str]  # dataset camera keys, in the model's view order
    clip_frames: int  # 1, or 2 when the model also needs the previous frame of each view
    needs_state: bool  # whether FrameBatch.state must be filled

    def encode(self, batch: FrameBatch) -> EncodedBatch:
        """Representations of one batch (called under torch.inference_mode)."""
        ...


@dataclass(frozen=True)
class ExtractionJob:
    """Everything one export needs besides the model."""

    datasets: Sequence[Any]  # opened LeRobotDataset objects, in --dataset order
    groups: Sequence[Sequence[EpisodePlan]]  # one group of whole episodes per shard
    horizon: int  # action-chunk length H stored per row
    perturbations: tuple[str, ...]  # perturbation names, in kind order
    strengths: Any  # PerturbationStrengths
    noise_seed: int  # base seed of sensor_noise
    batch_size: int  # rows per model call
    variant: str | None  # variant recorded in the export
    provenance: Mapping[str, Any]  # written into the manifest
    fingerprint: Mapping[str, Any]  # what makes two extractions the same (checked on resume)


def fingerprint_hash(fingerprint: Mapping[str, Any]) -> str:
    """Short hex digest of an extraction fingerprint."""
    text = json.dumps(fingerprint, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# ---- frames -------------------------------------------------------------------------
def _perturb(name: str, images: Sequence[np.ndarray], job: ExtractionJob, plan: EpisodePlan, frame: int) -> list[np.ndarray]:
    return apply_to_views(name, images, job.strengths, seed=job.noise_seed, episode=plan.episode_id, frame=frame)


def episode_items(plan: EpisodePlan, n_kinds: int) -> list[FrameItem]:
    """Clean rows of every recorded frame, then each sampled frame under each perturbation."""
    attn = set(plan.attention)
    items = [FrameItem(plan, t, CLEAN, t in attn) for t in plan.frames]
    items += [FrameItem(plan, t, k, False) for t in plan.sampled for k in range(n_kinds)]
    return items


def _episode_inputs(job: ExtractionJob, encoder: BatchEncoder, plan: EpisodePlan) -> tuple[dict, np.ndarray | None]:
    """Decoded frames {frame id: [uint8 [H, W, 3] per view]} (previous frames included) and the state [T, S]."""
    ds = job.datasets[plan.dataset]
    need = set(plan.frames)
    if encoder.clip_frames == 2:
        need |= {max(t - 1, 0) for t in plan.frames}
    ids = sorted(need)
    decoded = ds.frames(plan.episode_index, ids, encoder.cameras)
    images = {t: [decoded[c][i] for c in encoder.cameras] for i, t in enumerate(ids)}
    state = None
    if encoder.needs_state:
        if ds.state_key is None:
            raise UserInputError(f"{ds.root} has no observation.state; this model needs the robot state")
        state = np.asarray(ds.table(plan.episode_index, [ds.state_key])[ds.state_key], dtype=np.float32)
    return images, state


def iter_batches(job: ExtractionJob, encoder: BatchEncoder, group: Sequence[EpisodePlan]) -> Iterator[FrameBatch]:
    """Batches of one shard, in item order, decoded and perturbed."""
    pending: list[tuple[FrameItem, list[np.ndarray], list[np.ndarray] | None, np.ndarray | None]] = []
    for plan in group:
        frames, state = _episode_inputs(job, encoder, plan)
        for item in episode_items(plan, len(job.perturbations)):
            views = frames[item.frame]
            prev = frames[max(item.frame - 1, 0)] if encoder.clip_frames == 2 else None
            if item.kind != CLEAN:
                name = job.perturbations[item.kind]
                # Both frames of a clip get the current frame's perturbation (and noise draw).
                views = _perturb(name, views, job, plan, item.frame)
                if prev is not None:
                    prev = _perturb(name, prev, job, plan, item.frame)
            pending.append((item, views, prev, None if state is None else state[item.frame]))
            if len(pending) == job.batch_size:
                yield _stack(pending, encoder)
                pending = []
    if pending:
        yield _stack(pending, encoder)


def _stack(rows: list, encoder: BatchEncoder) -> FrameBatch:
    cams = encoder.cameras
    images = {c: np.stack([r[1][i] for r in rows]) for i, c in enumerate(cams)}
    previous = None
    if encoder.clip_frames == 2:
        previous = {c: np.stack([r[2][i] for r in rows]) for i, c in enumerate(cams)}
    state = np.stack([r[3] for r in rows]) if encoder.needs_state else None
    return FrameBatch(
        items=[r[0] for r in rows], images=images, previous=previous, state=state,
        instructions=[r[0].plan.instruction for r in rows],
    )  # fmt: skip


class _Prefetch:
    """Runs a batch iterator in a thread, one batch ahead, preserving order and errors."""

    _DONE = object()

    def __init__(self, source: Iterator[FrameBatch], depth: int = 2) -> None:
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(source,), daemon=True)
        self._thread.start()

    def _run(self, source: Iterator[FrameBatch]) -> None:
        try:
            for batch in source:
                if self._stop.is_set():
                    return
                self._queue.put(batch)
            self._queue.put(self._DONE)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the consumer
            self._queue.put(exc)

    def __iter__(self) -> Iterator[FrameBatch]:
        try:
            while True:
                got = self._queue.get()
                if got is self._DONE:
                    return
                if isinstance(got, BaseException):
                    raise got
                yield got
        finally:
            self._stop.set()
            while self._thread.is_alive():
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    self._thread.join(timeout=0.05)


# ---- one shard -----------------------------------------------------------------------
@dataclass
class ShardTimes:
    """Seconds spent per stage (decode+perturb overlap the model; this is the consumer's wait)."""

    wait_input: float = 0.0  # consumer waiting for decoded/perturbed batches
    model: float = 0.0  # encoder calls
    write: float = 0.0  # assembling and writing shards
    rows: int = 0  # model rows computed


def _action_chunks(ds: Any, plan: EpisodePlan, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """[n, H, A] chunks at every recorded frame and [n, H] pad flags (the last action repeated past the end)."""
    if ds.action_key is None:
        raise UserInputError(f"{ds.root} has no 'action' feature; extraction stores the action chunk of each frame")
    actions = np.asarray(ds.table(plan.episode_index, [ds.action_key])[ds.action_key], dtype=np.float32)
    actions = actions.reshape(actions.shape[0], -1)  # (T, A)
    idx = np.asarray(plan.frames)[:, None] + np.arange(horizon)[None, :]  # (n, H)
    pad = idx > plan.length - 1
    return actions[np.minimum(idx, plan.length - 1)], pad


def compute_shard(job: ExtractionJob, encoder: BatchEncoder, group: Sequence[EpisodePlan], times: ShardTimes,
                  progress: Callable[[int], None]) -> tuple[dict[str, np.ndarray], dict[str, str]]:  # fmt: skip
    """Arrays and metadata of one shard (a feature file of whole episodes plus ``extra.*``)."""
    clean: dict[str, list[torch.Tensor]] = {}
    pert: dict[str, list[torch.Tensor]] = {}
    extras: dict[str, list[torch.Tensor]] = {}
    attention: dict[str, list[torch.Tensor]] = {}
    items: list[FrameItem] = []
    source = iter(_Prefetch(iter_batches(job, encoder, group)))
    try:
        while True:
            t0 = time.perf_counter()
            batch = next(source, None)
            times.wait_input += time.perf_counter() - t0
            if batch is None:
                break
            t0 = time.perf_counter()
            with torch.inference_mode():
                out = encoder.encode(batch)
            times.model += time.perf_counter() - t0
            times.rows += len(batch)
            _collect(batch, out, clean, pert, extras, attention)
            items.extend(batch.items)
            progress(len(batch))
    finally:
        source.close()  # stops the decoding thread when the model fails
    t0 = time.perf_counter()
    arrays, meta = _assemble(job, group, items, clean, pert, extras, attention)
    times.write += time.perf_counter() - t0
    return arrays, meta


def _collect(batch: FrameBatch, out: EncodedBatch, clean: dict, pert: dict, extras: dict, attention: dict) -> None:
    """Split one batch's outputs into clean rows, perturbed rows, per-row extras and attention rows."""
    is_clean = torch.tensor([it.kind for it in batch.items]) == CLEAN
    for name, x in out.reps.items():
        x = x.detach().to("cpu", torch.float32)
        _check_finite(name, x, batch)
        clean.setdefault(name, []).append(x[is_clean])
        pert.setdefault(name, []).append(x[~is_clean])
    for name, x in out.extras.items():
        extras.setdefault(name, []).append(x.detach().cpu()[is_clean])
    want = torch.tensor([it.attention for it in batch.items], dtype=torch.bool)
    for name, x in out.attention.items():
        attention.setdefault(name, []).append(x.detach().cpu()[want])


def _check_finite(name: str, x: torch.Tensor, batch: FrameBatch) -> None:
    bad = ~torch.isfinite(x.reshape(x.shape[0], -1)).all(dim=1)
    if bool(bad.any()):
        it = batch.items[int(bad.nonzero()[0, 0])]
        raise UserInputError(
            f"the model produced NaN or inf in '{name}' for dataset {it.plan.dataset} episode {it.plan.episode_index} "
            f"frame {it.frame}; try --dtype float32, the weights may be damaged"
        )


def _cat(parts: list[torch.Tensor]) -> torch.Tensor:
    return torch.cat(parts, dim=0) if parts else torch.empty(0)


def _assemble(job: ExtractionJob, group: Sequence[EpisodePlan], items: list[FrameItem], clean: dict, pert: dict,
              extras: dict, attention: dict) -> tuple[dict[str, np.ndarray], dict[str, str]]:  # fmt: skip
    clean_items = [it for it in items if it.kind == CLEAN]
    pert_items = [it for it in items if it.kind != CLEAN]
    row_of = {(it.plan.episode_id, it.frame): i for i, it in enumerate(clean_items)}
    arrays: dict[str, np.ndarray] = {name: _cat(parts).numpy() for name, parts in clean.items()}
    arrays["episode"] = np.array([it.plan.episode_id for it in clean_items], dtype=np.int64)
    arrays["frame"] = np.array([it.frame for it in clean_items], dtype=np.int64)
    arrays["task"] = np.array([it.plan.task_id for it in clean_items], dtype=np.int64)
    chunks, pads = [], []
    for plan in group:
        a, p = _action_chunks(job.datasets[plan.dataset], plan, job.horizon)
        chunks.append(a)
        pads.append(p)
    arrays["action"] = np.concatenate(chunks).astype(np.float32)
    arrays["extra.action_is_pad"] = np.concatenate(pads)
    meta: dict[str, str] = {}
    if job.variant:
        meta["variant"] = job.variant
    if job.perturbations:
        for name, parts in pert.items():
            arrays[f"perturbed.{name}"] = _cat(parts).numpy()
        arrays["perturbed.row"] = np.array([row_of[(it.plan.episode_id, it.frame)] for it in pert_items], dtype=np.int64)
        arrays["perturbed.kind"] = np.array([it.kind for it in pert_items], dtype=np.int64)
        meta["perturbed.names"] = ",".join(job.perturbations)
    for name, parts in extras.items():
        arrays[f"extra.{name}"] = _cat(parts).numpy()
    attn_rows = [i for i, it in enumerate(clean_items) if it.attention]
    if attention:
        arrays["extra.attn_rows"] = np.array(attn_rows, dtype=np.int64)
        for name, parts in attention.items():
            arrays[f"extra.{name}"] = _cat(parts).numpy()
    meta["episodes"] = json.dumps(sorted({p.episode_id for p in group}))
    return arrays, meta


# ---- ranks ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Ranks:
    """This process's place among torchrun ranks (one process: rank 0 of 1)."""

    rank: int = 0  # this process
    world: int = 1  # processes in all

    def owns(self, shard: int) -> bool:
        """Shards are dealt round-robin, so every rank gets a share of long and short episodes."""
        return shard % self.world == self.rank


def torchrun_ranks() -> Ranks:
    """Ranks from torchrun's environment; starts a gloo group for the final barrier when world > 1."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Ranks()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="gloo")
    return Ranks(rank=dist.get_rank(), world=dist.get_world_size())


def _barrier(ranks: Ranks) -> None:
    if ranks.world > 1:
        import torch.distributed as dist

        dist.barrier()


# ---- the export ------------------------------------------------------------------------
def _check_finished_shard(path: Path) -> None:
    """A shard found on resume must be a readable safetensors file (shards are written whole, then renamed)."""
    try:
        with safe_open(str(path), framework="np") as fh:
            fh.keys()
    except (SafetensorError, OSError) as exc:
        size = path.stat().st_size if path.exists() else 0
        raise UserInputError(
            f"{path} is {'empty' if size == 0 else 'not a readable safetensors file'} ({exc}), so the export cannot "
            "resume from it; delete that shard and rerun the same command to recompute it, or pass --overwrite"
        ) from None


def _check_plan_file(root: Path, job: ExtractionJob, overwrite: bool) -> None:
    """Refuse to resume into an export started with other settings (or another checkpoint)."""
    path = root / PLAN_FILE
    want = {"format": "copper-probe-extraction/1", "fingerprint": job.fingerprint}
    if path.exists() and not overwrite:
        try:
            have = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            have = None
        if have != json.loads(json.dumps(want)):
            made_by = (have or {}).get("fingerprint", {}).get("checkpoint", {}) if isinstance(have, dict) else {}
            raise UserInputError(
                f"{root} holds an extraction with other settings (checkpoint {made_by.get('content_hash', '?')}); "
                "choose another --out, or pass --overwrite to start it again"
            )
        return
    foreign = (root / "manifest.json").exists() or any((root / "shards").glob("shard-*.safetensors"))
    if foreign and not overwrite:
        raise UserInputError(
            f"{root} holds an export that this extraction did not start (no {PLAN_FILE}); choose another --out, "
            "or pass --overwrite to replace it"
        )
    if overwrite:
        for old in (root / "shards").glob("shard-*.safetensors"):
            old.unlink()
    atomic_write_text(path, json.dumps(want, indent=2, sort_keys=True) + "\n")


def _remove_unfinished(root: Path, created: Path | None, keep_plan: bool) -> None:
    """After a failure with no finished shard, leave the output place as it was: nothing to resume from."""
    shards = root / "shards"
    if any(shards.glob("shard-*.safetensors")) or (root / MANIFEST).exists():
        return  # finished shards stay: the same command resumes from them
    if created is not None:
        shutil.rmtree(created, ignore_errors=True)
        return
    if not keep_plan:
        (root / PLAN_FILE).unlink(missing_ok=True)
    for tmp in shards.glob(".*.tmp"):
        tmp.unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        shards.rmdir()


def run_extraction(out: str | os.PathLike[str], job: ExtractionJob, encoder: BatchEncoder, *,
                   overwrite: bool = False, ranks: Ranks | None = None,
                   on_shard: Callable[[int], None] | None = None) -> dict[str, Any]:  # fmt: skip
    """Compute every shard this rank owns that is not on disk yet; rank 0 writes the manifest.

    Args:
        out: the export directory.
        on_shard: called with each shard index after it is written (tests interrupt here).

    Returns:
        A summary: rows computed, seconds per stage, frames/s, shards written / reused.

    Raises:
        UserInputError: unwritable or full output folder, an export of other settings.
    """
    from tqdm import tqdm


    ranks = ranks or Ranks()
    root = Path(out)
    if (root / MANIFEST).exists() and not overwrite:
        _check_plan_file(root, job, overwrite=False)
        logger.info("%s is already a complete export of these settings; nothing to do", root)
        return {"rows": 0, "reused": True, "shards_written": 0}
    if root.exists() and not root.is_dir():
        raise UserInputError(f"--out {root} is a file; give a directory for the export")
    created = first_missing(root)
    had_plan = (root / PLAN_FILE).exists() and not overwrite
    try:
        try:
            writer = ExportWriter(root, overwrite=overwrite)
            if ranks.rank == 0:
                _check_plan_file(root, job, overwrite)
        except OSError as exc:
            raise UserInputError(f"cannot write the export to {root}: {exc.strerror}; choose a writable --out") from exc
        if ranks.rank == 0:
            for path in sorted((root / "shards").glob("shard-*.safetensors")):
                _check_finished_shard(path)
            # Only rank 0 cleans up temporaries: another rank's cleanup could remove a file being written.
            for i, entry in writer.completed_shards().items():
                planned = sorted(p.episode_id for p in job.groups[i]) if i < len(job.groups) else None
                if entry["episodes"] != planned:
                    raise UserInputError(
                        f"{writer.shard_path(i)} holds episodes {entry['episodes']}, the plan puts {planned} there; "
                        "the export was made with other settings: pass --overwrite"
                    )
        _barrier(ranks)
        if ranks.rank != 0:
            _check_plan_file(root, job, overwrite=False)
        done = {int(p.stem.split("-")[1]) for p in (root / "shards").glob("shard-*.safetensors")}
        todo = [i for i in range(len(job.groups)) if ranks.owns(i) and i not in done]
        n_items = len(job.perturbations)
        total = sum(len(p.frames) + len(p.sampled) * n_items for i in todo for p in job.groups[i])
        times = ShardTimes()
        start = time.perf_counter()
        bar = tqdm(total=total, unit="frame", desc=(f"extract (rank {ranks.rank})" if ranks.world > 1 else "extract") + busy_note(),
                   disable=None, file=sys.stderr, smoothing=0.1)  # fmt: skip
        def write(i: int, arrays: dict[str, np.ndarray], meta: dict[str, str]) -> None:
            t0 = time.perf_counter()
            try:
                save_safetensors(arrays, writer.shard_path(i), meta)
            except OSError as exc:
                raise UserInputError(
                    f"cannot write shard {writer.shard_path(i)}: {exc.strerror}; free space or choose another --out "
                    "(finished shards are kept: rerun the same command to resume)"
                ) from exc
            times.write += time.perf_counter() - t0

        # Shard i is written on a second thread while shard i + 1 is computed; at most one
        # write is in flight, and its errors surface before the next one starts.
        pending: tuple[int, Future[None]] | None = None
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="shard-writer") as pool:
            try:
                for i in todo:
                    arrays, meta = compute_shard(job, encoder, job.groups[i], times, bar.update)
                    if pending is not None:
                        pending[1].result()
                        if on_shard is not None:
                            on_shard(pending[0])
                    pending = (i, pool.submit(write, i, arrays, meta))
                if pending is not None:
                    pending[1].result()
                    if on_shard is not None:
                        on_shard(pending[0])
            finally:
                bar.close()
        elapsed = time.perf_counter() - start
        _barrier(ranks)
        if ranks.rank == 0:
            done = writer.completed_shards()
            missing = [i for i in range(len(job.groups)) if i not in done]
            if missing:
                raise UserInputError(f"{root}: shards {missing[:5]} are missing after the run; rerun the command to resume")
            entries = [done[i] for i in range(len(job.groups))]
            first = _first_shard_shapes(writer.shard_path(0))
            try:
                writer.finalize(entries, variant=job.variant, perturbation_names=job.perturbations, reps=first,
                                provenance={**job.provenance, "toolkit": {"name": "copper-probe", "version": __version__}})  # fmt: skip
            except OSError as exc:
                raise UserInputError(f"cannot write {root / MANIFEST}: {exc.strerror}; free space and rerun") from exc
            for entry in entries:
                if file_sha256(root / entry["file"]) != entry["sha256"]:
                    raise UserInputError(f"{root}: shard {entry['file']} changed while the manifest was written; rerun")
        _barrier(ranks)
    except BaseException:
        if ranks.world == 1:
            _remove_unfinished(root, created, keep_plan=had_plan)
        raise
    summary = {
        "rows": times.rows,
        "seconds": round(elapsed, 3),
        "frames_per_second": round(times.rows / elapsed, 2) if elapsed > 0 else None,
        "stages": {"wait_input": round(times.wait_input, 3), "model": round(times.model, 3),
                   "write": round(times.write, 3)},  # fmt: skip
        "shards_written": len(todo),
        "shards_reused": len(done) if ranks.rank == 0 else None,
        "reused": False,
    }
    logger.info("extraction: %s", summary)
    return summary


def _first_shard_shapes(path: Path) -> dict[str, list[int]]:
    from safetensors import safe_open


    with safe_open(str(path), framework="np") as fh:
        return {k: list(fh.get_slice(k).get_shape()[1:]) for k in REP_NAMES if k in set(fh.keys())}
