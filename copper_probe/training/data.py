"""Training data: a LeRobot dataset held in memory as the model's inputs.

Every frame of the chosen episodes is decoded once and turned into what the policy
reads: the camera views in [-1, 1] at the model's sizes, the frozen world encoder's
tokens S (computed once: the encoder never changes), the normalised state, the
normalised action chunk a_{t:t+H} and the frame indices of the future targets.

Conventions (stated, since the release's training code is not public):

* **Action chunks past the episode's end** repeat the last action: the arm holds
  its final target, which is what the simulated servos do.
* **Future target nodes**: N_f nodes split the horizon H into equal blocks; node k
  is the frame at the end of block k, t + (k + 1)·H / N_f, clamped to the last frame.
* **Normalisation**: z-score per channel over the training episodes' frames, the
  standard deviation floored at 1e-3 (constant channels pass through centred).
  Channels trained relative to the state (``train --relative-actions``) are a_d - s_d(t)
  for every action of the chunk starting at frame t, z-scored over every chunk entry.
* **Pooled pixel sources are not held**: a pooled patch (``pixel_projection='pool'``)
  costs more to keep (72 KB per frame at pool 2) than to recompute from the uint8
  views each batch, so :meth:`TrainingData.world_tokens` computes it per batch unless
  ``hold_pooled`` asks to hold it (computed once from the same uint8 views: the same numbers);
  other sources are computed once, at load.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from copper_probe.errors import UserInputError
from copper_probe.models.processor import (
    RELATIVE_KEY,
    apply_zscore,
    chunk_to_relative,
    preprocess_views,
    relative_dims,
    zscore_entry,
)
from copper_probe.training.feature_cache import EntryWriter, FeatureCache

logger = logging.getLogger(__name__)


@dataclass
class TrainingData:
    """Model inputs of every frame of the selected episodes, flattened over frames.

    Frame ``i`` belongs to episode ``episode[i]`` at index ``frame[i]``.
    """

    views: list[torch.Tensor]  # one uint8 [F, 3, h_v, w_v] per model view (model_views() gives [-1, 1])
    world: torch.Tensor | None  # S float32 [F, N, C] (None without world input, or when recomputed per batch)
    state: torch.Tensor  # float32 [F, P] normalised
    chunks: torch.Tensor  # float32 [F, H, A] normalised action chunks
    future_index: torch.Tensor  # int64 [F, N_f] flat frame index of each future target
    task: torch.Tensor  # int64 [F] index into ``instructions``
    episode: torch.Tensor  # int64 [F] dataset episode index
    frame: torch.Tensor  # int64 [F] frame index inside the episode
    instructions: tuple[str, ...]  # distinct instructions, sorted
    normalization: dict[str, Any]  # checkpoint_normalization: {"action": {...}, "proprio": {...}}
    world_encoder: Any | None = None  # the frozen source, when S is recomputed per batch instead of held

    def world_tokens(self, rows: torch.Tensor) -> torch.Tensor:
        """S [B, N, C] of frames ``rows``: held, or recomputed from the views by the frozen source."""
        if self.world is not None:
            return self.world[rows]
        if self.world_encoder is None:
            raise UserInputError("training data: this model reads no world tokens (loaded without a world encoder)")
        with torch.no_grad():
            return self.world_encoder([v.unsqueeze(2) for v in self.model_views(rows)])

    @property
    def num_frames(self) -> int:
        return int(self.frame.shape[0])

    def model_views(self, rows: torch.Tensor) -> list[torch.Tensor]:
        """The views of frames ``rows`` as the model reads them: float32 [B, 3, h, w] in [-1, 1]
        (x·2/255 − 1, exactly what ``to_model_range`` gives)."""
        return model_range(self.views, rows)


def model_range(views: Sequence[torch.Tensor], rows: torch.Tensor) -> list[torch.Tensor]:
    """Frames ``rows`` of uint8 views [F, 3, h, w] as float32 in [-1, 1] (x·2/255 − 1)."""
    return [v[rows].to(torch.float32) * (2.0 / 255.0) - 1.0 for v in views]


def chunk_indices(length: int, horizon: int) -> np.ndarray:
    """[length, horizon] frame indices of a_{t:t+H}, repeating the last frame past the end."""
    t = np.arange(length)[:, None] + np.arange(horizon)[None, :]
    return np.minimum(t, length - 1)


def future_frames(length: int, horizon: int, nodes: int) -> np.ndarray:
    """[length, nodes] frame of each future target node: t + (k + 1)·H/N_f, clamped."""
    step = horizon / nodes
    offsets = np.array([round((k + 1) * step) for k in range(nodes)])
    return np.minimum(np.arange(length)[:, None] + offsets[None, :], length - 1)


def load_training_data(
    ds: Any,
    cfg: Any,
    cameras: Sequence[str],
    episodes: Sequence[int],
    world_encoder: Any | None,
    normalization: dict[str, Any] | None = None,
    show_progress: bool = False,
    hold_pooled: bool = False,
    relative: Sequence[int] = (),
    cache: FeatureCache | None = None,
    fingerprint: str | None = None,
) -> TrainingData:
    """Decode and prepare ``episodes`` of the dataset ``ds`` for the model ``cfg``.

    Args:
        ds: an open LeRobot dataset (copper_probe.data.lerobot).
        cfg: the PolicyConfig being trained.
        cameras: dataset camera keys in the model's view order.
        episodes: dataset episode indices.
        world_encoder: the frozen WorldEncoder (None for a variant without world input).
        normalization: statistics to use; None computes them from these episodes.
        hold_pooled: hold a pooled pixel source's tokens too (computed once after loading, from the uint8 views
            exactly as each batch would recompute them, so training gives the same numbers either way): ~70 KB of
            memory per frame at pool 2 for ~1.6x the training steps per second (``bench/bench_train.py``).
        relative: action channels to store relative to the state at each chunk's first frame (a_d - s_d(t));
            their statistics are then taken over every chunk entry. Ignored when ``normalization`` is given: its
            action entry's ``relative_to_state`` decides.
        cache: a :class:`~copper_probe.training.feature_cache.FeatureCache`: the uint8 views and the world tokens
            are mapped from it when an entry for these inputs exists, and written into it (then mapped) otherwise.
        fingerprint: the dataset's fingerprint (``dataset_record``), which keys the cache; required with ``cache``.
    """
    if not episodes:
        raise UserInputError("training data: expected at least one episode, got none")
    if ds.state_key is None or ds.action_key is None:
        raise UserInputError(
            f"{ds.root} has no observation.state / action features; training needs both (features: "
            f"{', '.join(ds.features)})"
        )
    horizon = cfg.action_horizon
    nodes = max(cfg.num_future_steps, 1)
    sizes = [(v.height, v.width) for v in cfg.views]
    # Filled in place (no list of per-episode copies to concatenate: peak memory is the data once).
    total = sum(ds.episode(e).length for e in episodes)
    recompute_world = world_encoder is not None and recomputed_per_batch(world_encoder)
    held_world = world_encoder is not None and (not recompute_world or hold_pooled)
    if cache is not None and fingerprint is None:
        raise ValueError("load_training_data: a feature cache needs the dataset's fingerprint")
    views_id = {"fingerprint": fingerprint, "cameras": list(cameras), "sizes": [list(s) for s in sizes],
                "episodes": [int(e) for e in episodes]}  # fmt: skip
    # The tokens of a source depend on its settings and, in their last bits, on torch and its thread count.
    world_id = {**views_id, "torch": torch.__version__, "threads": torch.get_num_threads(),
                "source": dataclasses.asdict(world_encoder.config) if world_encoder is not None else None}  # fmt: skip
    view_shapes = {f"view{i}": (total, 3, h, w) for i, (h, w) in enumerate(sizes)}
    mapped = cache.open("views", views_id, view_shapes) if cache is not None else None
    mapped_world = None
    if mapped is not None and held_world:
        # The token grid's shape is the entry's (None: any), its frame count must be this data's.
        mapped_world = (cache.open("world", world_id, {"world": (total, None, None)}) or {}).get("world")
    views_out = cache.writer("views", views_id) if cache is not None and mapped is None else None
    world_out = cache.writer("world", world_id) if cache is not None and held_world and mapped_world is None else None
    if mapped is not None:
        views = [mapped[f"view{i}"] for i in range(len(sizes))]
    elif views_out is not None:
        views = [views_out.empty(f"view{i}", (total, 3, h, w), torch.uint8) for i, (h, w) in enumerate(sizes)]
    else:
        views = [torch.empty(total, 3, h, w, dtype=torch.uint8) for h, w in sizes]
    instructions = sorted({ds.episode(e).task for e in episodes})
    # At load, a held source not found in the cache is computed from each episode's frames as they are decoded.
    load_world = world_encoder if world_encoder is not None and not recompute_world and mapped_world is None else None
    try:
        world, per_episode = _read_episodes(ds, episodes, cameras, sizes, instructions, horizon, nodes, views,
                                            mapped is None, load_world, world_out, mapped_world, total, show_progress)  # fmt: skip
        if recompute_world and hold_pooled:
            if world is None:
                world = _held_tokens(world_encoder, views, total, out=world_out)
            recompute_world = False
    except BaseException:
        for w in (views_out, world_out):
            if w is not None:
                w.abort()
        raise
    states, actions, chunk_rows, fut_rows, tasks, eps, frames = per_episode
    if views_out is not None:
        views_out.commit()
    if world_out is not None:
        world_out.commit()
    state = np.concatenate(states)
    action = np.concatenate(actions)
    if state.shape[1] != cfg.proprio_dim or action.shape[1] != cfg.action_dim:
        raise UserInputError(
            f"{ds.root} has state [{state.shape[1]}] and action [{action.shape[1]}], the model takes "
            f"[{cfg.proprio_dim}] and [{cfg.action_dim}]; build the model from this dataset"
        )
    rows = np.concatenate(chunk_rows)
    dims = relative_dims(normalization["action"]) if normalization is not None else tuple(int(d) for d in relative)
    bad = [d for d in dims if not 0 <= d < min(action.shape[1], state.shape[1])]
    if bad:
        raise UserInputError(
            f"relative actions: channels {bad} are outside the {action.shape[1]} action and {state.shape[1]} state "
            f"channels; name channels present in both (e.g. 0,1,2,3)"
        )
    if dims:
        # Stored relative to the state each chunk starts from; statistics over every chunk entry (the offsets
        # grow along the chunk, so per-frame actions would understate their spread).
        rel = chunk_to_relative(action[rows], state, dims)  # (F, H, A) float64
        if normalization is None:
            entry = {**zscore_entry(rel.reshape(-1, rel.shape[-1])), RELATIVE_KEY: list(dims)}
            normalization = {"action": entry, "proprio": zscore_entry(state)}
        chunks = torch.from_numpy(apply_zscore(rel, normalization["action"]))
        del rel
    else:
        if normalization is None:
            normalization = {"action": zscore_entry(action), "proprio": zscore_entry(state)}
        action_n = torch.from_numpy(apply_zscore(action, normalization["action"]))
        chunks = action_n[torch.from_numpy(rows)]  # (F, H, A)
    return TrainingData(
        views=views,
        world=world,
        state=torch.from_numpy(apply_zscore(state, normalization["proprio"])),
        chunks=chunks.contiguous(),
        future_index=torch.from_numpy(np.concatenate(fut_rows)).long(),
        task=torch.from_numpy(np.concatenate(tasks)).long(),
        episode=torch.from_numpy(np.concatenate(eps)).long(),
        frame=torch.from_numpy(np.concatenate(frames)).long(),
        instructions=tuple(instructions),
        normalization=normalization,
        world_encoder=world_encoder if recompute_world else None,
    )


def _read_episodes(ds: Any, episodes: Sequence[int], cameras: Sequence[str], sizes: list[tuple[int, int]],
                   instructions: list[str], horizon: int, nodes: int, views: list[torch.Tensor], fill_views: bool,
                   world_encoder: Any | None, world_out: EntryWriter | None, world: torch.Tensor | None,
                   total: int, show_progress: bool) -> tuple[torch.Tensor | None, tuple[list[np.ndarray], ...]]:  # fmt: skip
    """Each episode's state, actions and indices; its frames decoded into ``views`` (``fill_views``) and through
    ``world_encoder`` into the world tokens (allocated in ``world_out`` when given) when either needs them."""
    from tqdm import tqdm

    states, actions, chunk_rows, fut_rows, tasks, eps, frames = [], [], [], [], [], [], []
    offset = 0
    for e in tqdm(list(episodes), desc="load episodes", unit="episode", disable=not show_progress):
        info = ds.episode(e)
        length = info.length
        table = ds.table(e, [ds.state_key, ds.action_key])
        if fill_views or world_encoder is not None:
            decoded = ds.frames(e, list(range(length)), list(cameras))
            for cam, size in zip(cameras, sizes, strict=True):
                if tuple(decoded[cam].shape[1:3]) != tuple(size):
                    raise UserInputError(
                        f"{ds.root}: camera {cam} is {decoded[cam].shape[1]}x{decoded[cam].shape[2]}, the model reads "
                        f"{size[0]}x{size[1]}; build the model from this dataset"
                    )
            if fill_views:
                for i, cam in enumerate(cameras):
                    frames_i = torch.from_numpy(np.ascontiguousarray(decoded[cam])).movedim(-1, -3)
                    views[i][offset : offset + length] = frames_i
            if world_encoder is not None:
                per_view = preprocess_views(decoded, list(cameras), sizes)  # [T, 3, h, w] each, in [-1, 1]
                with torch.inference_mode():
                    for j in range(0, length, 64):
                        w = world_encoder([v[j : j + 64].unsqueeze(2) for v in per_view])
                        if world is None:
                            world = _empty(world_out, (total, *w.shape[1:]), w.dtype)
                        world[offset + j : offset + j + w.shape[0]] = w
        states.append(table[ds.state_key].reshape(length, -1))
        actions.append(table[ds.action_key].reshape(length, -1))
        chunk_rows.append(offset + chunk_indices(length, horizon))
        fut_rows.append(offset + future_frames(length, horizon, nodes))
        tasks.append(np.full(length, instructions.index(info.task)))
        eps.append(np.full(length, int(e)))
        frames.append(np.arange(length))
        offset += length
    return world, (states, actions, chunk_rows, fut_rows, tasks, eps, frames)


def _held_tokens(world_encoder: Any, views: list[torch.Tensor], total: int, block: int = 256,
                 out: EntryWriter | None = None) -> torch.Tensor:  # fmt: skip
    """A per-batch source's tokens of every frame, each block computed as a batch would (``model_range`` of the
    uint8 views, then the encoder: both per frame, so a token does not depend on the block it is computed in).
    With ``out`` (a cache entry being written) the tokens are written into its file."""
    held: torch.Tensor | None = None
    with torch.inference_mode():
        for i in range(0, total, block):
            w = world_encoder([v.unsqueeze(2) for v in model_range(views, torch.arange(i, min(i + block, total)))])
            if held is None:
                held = _empty(out, (total, *w.shape[1:]), w.dtype)
            held[i : i + w.shape[0]] = w
    assert held is not None
    return held


def _empty(out: EntryWriter | None, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised tensor: in memory, or in the cache entry being written."""
    return torch.empty(*shape, dtype=dtype) if out is None else out.empty("world", shape, dtype)


def recomputed_per_batch(world_encoder: Any) -> bool:
    """Whether training recomputes this source's tokens per batch (pooled pixels) instead of holding them."""
    config = world_encoder.config  # a copper_probe.models.world_encoder.WorldEncoder
    return config.kind == "pixels" and config.pixel_projection == "pool"
