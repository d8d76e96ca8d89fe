"""Extraction from any torch policy: forward hooks on named modules plus an adapter.

The user names the module whose output is z (and optionally the one for v) by its
dotted path in ``model.named_modules()`` (``"encoder.layers.3"``), and gives an
*adapter*: a function from a :class:`~copper_probe.extractors.pipeline.FrameBatch`
(uint8 camera frames, perturbed where the row says, the robot state and the task
text) to the model's inputs, either a mapping of keyword arguments or a tuple of
positional ones. The model is called (``method``, default ``__call__``) under
``torch.inference_mode()``; the hooked modules' outputs of that call are the
representations. A module output may be a tensor, a tuple / list (its first element)
or an object with ``last_hidden_state`` (Hugging Face outputs); its first axis must
be the batch. Sampling, perturbations, action chunks, shards, resume and ranks are
those of every extraction (:mod:`copper_probe.extractors.pipeline`).

Pointing it at a LeRobot policy (``lerobot`` is not a dependency; load the policy
yourself, e.g. ``ACTPolicy.from_pretrained(path)``)::

    from copper_probe.extractors.generic import GenericModel, extract_model, frames_as_float

    def adapter(batch):
        return ({"observation.images.top": frames_as_float(batch, "observation.images.top", (480, 640), low=0.0),
                 "observation.state": torch.from_numpy(batch.state)},)

    model = GenericModel(policy, adapter, z_module="model.encoder", cameras=["observation.images.top"],
                         needs_state=True, method="select_action")
    extract_model(model, ["DATASET/"], "EXPORT/", horizon=policy.config.chunk_size)

``select_action`` keeps an action queue between calls: call ``policy.reset()`` in the
adapter, or hook a module that ``forward`` reaches and use the default method.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from copper_probe.data.lerobot import open_dataset
from copper_probe.data.perturbations import PERTURBATION_NAMES, PerturbationStrengths
from copper_probe.errors import UserInputError
from copper_probe.extractors.copper import _dataset_record
from copper_probe.extractors.pipeline import (
    EncodedBatch,
    ExtractionJob,
    FrameBatch,
    Ranks,
    fingerprint_hash,
    run_extraction,
)
from copper_probe.extractors.sampling import SamplingConfig, plan_datasets, shard_groups
from copper_probe.models.processor import resize_views

logger = logging.getLogger(__name__)

Adapter = Callable[[FrameBatch], Any]


def frames_as_float(batch: FrameBatch, camera: str, size: tuple[int, int] | None = None,
                    low: float = -1.0) -> torch.Tensor:  # fmt: skip
    """One camera of a batch as float [B, 3, H, W] in [low, 1], resized (bilinear, antialias) to ``size``."""

    if camera not in batch.images:
        raise UserInputError(f"the adapter asked for camera {camera!r}; the batch has {', '.join(batch.images)}")
    x = torch.from_numpy(batch.images[camera]).permute(0, 3, 1, 2).float() / 255.0  # (B, 3, H, W) in [0, 1]
    if size is not None:
        x = resize_views(x, size)
    return x * (1.0 - low) + low


def resolve_module(model: nn.Module, path: str) -> nn.Module:
    """The submodule at dotted ``path``; the error lists the top-level names when it does not exist."""
    try:
        return model.get_submodule(path)
    except AttributeError:
        names = [n for n, _ in model.named_modules() if n and "." not in n]
        raise UserInputError(
            f"the model has no module {path!r} (top-level modules: {', '.join(names) or 'none'}); give a dotted "
            "path from model.named_modules()"
        ) from None


def _as_tensor(out: Any, path: str) -> torch.Tensor:
    if isinstance(out, torch.Tensor):
        return out
    if isinstance(out, (tuple, list)) and out and isinstance(out[0], torch.Tensor):
        return out[0]
    hidden = getattr(out, "last_hidden_state", None)
    if isinstance(hidden, torch.Tensor):
        return hidden
    raise UserInputError(
        f"module {path!r} returned {type(out).__name__}; a hooked module must return a tensor, a tuple whose first "
        "element is one, or an output with last_hidden_state"
    )


def model_hash(model: nn.Module) -> str:
    """sha256 over every state-dict entry (name, dtype, shape, bytes) of a model."""
    h = hashlib.sha256()
    for key, t in sorted(model.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{key}|{t.dtype}|{list(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return "sha256:" + h.hexdigest()


class GenericModel:
    """Any torch module as a :class:`~copper_probe.extractors.pipeline.BatchEncoder`.

    Args:
        model: the policy (put in eval mode here).
        adapter: FrameBatch -> keyword mapping or positional tuple of the model's inputs.
        z_module, v_module: dotted module paths whose outputs are z and v (at least one).
        cameras: dataset camera keys the adapter reads, in order.
        needs_state: fill ``FrameBatch.state`` with ``observation.state``.
        method: the model method to call (``"__call__"``, ``"select_action"``, ...).
        clip_frames: 2 to also decode each view's previous frame (``FrameBatch.previous``).
    """

    def __init__(self, model: nn.Module, adapter: Adapter, *, z_module: str | None = None,
                 v_module: str | None = None, cameras: Sequence[str], needs_state: bool = False,
                 method: str = "__call__", clip_frames: int = 1) -> None:  # fmt: skip
        if not isinstance(model, nn.Module):
            raise UserInputError(f"the generic extractor takes a torch.nn.Module, got {type(model).__name__}")
        if z_module is None and v_module is None:
            raise UserInputError("name the module whose output is z (z_module) and/or v (v_module)")
        if not cameras:
            raise UserInputError("the generic extractor needs at least one dataset camera (cameras=[...])")
        if clip_frames not in (1, 2):
            raise UserInputError(f"clip_frames must be 1 or 2, got {clip_frames}")
        if not callable(getattr(model, method, None)):
            raise UserInputError(f"the model has no method {method!r}; use '__call__', 'forward' or one it defines")
        self.model = model.eval()
        self.adapter = adapter
        self.cameras = list(cameras)
        self.needs_state = needs_state
        self.clip_frames = clip_frames
        self.method = method
        self.paths = {name: p for name, p in (("z", z_module), ("v", v_module)) if p is not None}
        self._captured: dict[str, torch.Tensor] = {}
        for name, path in self.paths.items():
            module = resolve_module(model, path)
            module.register_forward_hook(self._hook(name, path))

    def _hook(self, name: str, path: str) -> Callable[..., None]:
        def hook(module: nn.Module, args: Any, out: Any) -> None:
            # The last call wins: a module run twice per forward reports its final output.
            self._captured[name] = _as_tensor(out, path)

        return hook

    def describe(self) -> dict[str, Any]:
        """JSON-able identity of the model and the hooks."""
        return {"class": f"{type(self.model).__module__}.{type(self.model).__qualname__}", "hooks": dict(self.paths),
                "method": self.method, "content_hash": model_hash(self.model),
                "adapter": getattr(self.adapter, "__qualname__", type(self.adapter).__name__)}  # fmt: skip

    def encode(self, batch: FrameBatch) -> EncodedBatch:
        """Run the model on the adapter's inputs; the hooked outputs [B, ...] are the representations."""
        self._captured.clear()
        inputs = self.adapter(batch)
        call = getattr(self.model, self.method)
        if isinstance(inputs, Mapping):
            call(**inputs)
        elif isinstance(inputs, (tuple, list)):
            call(*inputs)
        else:
            raise UserInputError(
                f"the adapter returned {type(inputs).__name__}; return a dict of keyword arguments or a tuple of "
                "positional ones"
            )
        reps = {}
        for name, path in self.paths.items():
            if name not in self._captured:
                raise UserInputError(f"module {path!r} did not run during the model call; hook a module it reaches")
            x = self._captured[name]
            if x.ndim < 2 or x.shape[0] != len(batch):
                raise UserInputError(
                    f"module {path!r} returned shape {list(x.shape)}; expected [{len(batch)}, ...] (batch first)"
                )
            reps[name] = x.float()
        return EncodedBatch(reps=reps)


def extract_model(model: GenericModel, datasets: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str], *,
                  horizon: int, sampling: SamplingConfig | None = None, perturbations: Sequence[str] | None = None,
                  noise_seed: int = 0, batch_size: int = 16, episodes_per_shard: int = 1, variant: str | None = None,
                  overwrite: bool = False, ranks: Ranks | None = None,
                  on_shard: Callable[[int], None] | None = None) -> dict[str, Any]:  # fmt: skip
    """Extract a :class:`GenericModel` on LeRobot datasets into an export directory.

    Args:
        horizon: action-chunk length H stored per row (and needed by sampled frames).

    Returns:
        The run summary (see ``run_extraction``) plus ``out`` and ``fingerprint``.
    """

    sampling = sampling if sampling is not None else SamplingConfig()
    if horizon < 1:
        raise UserInputError(f"horizon must be >= 1 (the action chunk per frame), got {horizon}")
    if batch_size < 1:
        raise UserInputError(f"batch_size must be >= 1, got {batch_size}")
    if not datasets:
        raise UserInputError("extraction needs at least one dataset")
    opened = [open_dataset(d) for d in datasets]
    for ds in opened:
        missing = [c for c in model.cameras if c not in ds.cameras]
        if missing:
            raise UserInputError(
                f"{ds.root} has cameras {', '.join(ds.cameras) or 'none'}; the model reads {', '.join(missing)}; "
                "pass cameras the dataset has"
            )
    names = tuple(perturbations) if perturbations is not None else PERTURBATION_NAMES
    unknown = [p for p in names if p not in PERTURBATION_NAMES]
    if unknown:
        raise UserInputError(f"unknown perturbation {unknown[0]!r}; expected some of {', '.join(PERTURBATION_NAMES)}")
    plans, selections = plan_datasets(opened, horizon, sampling)
    strengths = PerturbationStrengths()
    described = model.describe()
    fingerprint = {
        "model": described,
        "datasets": [_dataset_record(ds) for ds in opened],
        "sampling": sampling.record(),
        "horizon": horizon,
        "perturbations": {"names": list(names), "strengths": dataclasses.asdict(strengths), "noise_seed": noise_seed},
        "cameras": model.cameras,
        "batch_size": batch_size,
        "episodes_per_shard": episodes_per_shard,
        "variant": variant,
    }
    fp = fingerprint_hash(fingerprint)
    provenance = {
        "checkpoint": {"path": None, "content_hash": described["content_hash"], "model": described["class"]},
        "dataset": [{**_dataset_record(ds), "selection": sel} for ds, sel in zip(opened, selections, strict=True)],
        "extraction": {**fingerprint, "fingerprint": fp},
        "layout": {"camera_keys": model.cameras},
        "episodes": [p.record() for p in plans],
        "readings": {
            "episode_ids": "global id = dataset index * 1000000 + the dataset's episode index (task ids alike)",
            "representations": f"outputs of the hooked modules {described['hooks']}",
            "action_padding": "rows whose chunk runs past the episode end repeat its last action (extra.action_is_pad)",
        },
    }
    job = ExtractionJob(
        datasets=opened, groups=shard_groups(plans, episodes_per_shard), horizon=horizon, perturbations=names,
        strengths=strengths, noise_seed=noise_seed, batch_size=batch_size, variant=variant, provenance=provenance,
        fingerprint=fingerprint,
    )  # fmt: skip
    summary = run_extraction(Path(out), job, model, overwrite=overwrite, ranks=ranks, on_shard=on_shard)
    return {**summary, "out": str(out), "fingerprint": fp}


def state_tensor(batch: FrameBatch) -> torch.Tensor:
    """``observation.state`` of a batch as float32 [B, S] (needs ``needs_state=True``)."""
    if batch.state is None:
        raise UserInputError("the adapter reads the robot state; build the GenericModel with needs_state=True")
    return torch.from_numpy(np.ascontiguousarray(batch.state, dtype=np.float32))
