"""Checkpoint I/O: the released ``policy.pt`` and the toolkit's own format.

Released payload (REFERENCE.md section 1): a torch zip file holding
``{"state_dict", "model_config", "config_overrides", "step"}``, bf16 tensors, with
``dit.*`` aliases sharing storage with every ``mot.*`` key. It is opened with
``torch.load(weights_only=True, mmap=True)``: nothing in it executes, and tensors are
paged in from the file only when used, so loading what extraction needs stays far
below the file size.

Toolkit format: a folder with ``config.json`` (the resolved ``PolicyConfig``, the
normalisation statistics and the released payload's own config, kept verbatim) and
``model.safetensors`` (one tensor per key, no aliases). ``convert`` goes both ways
and is exact: the same tensors bit for bit, the same config dicts.

The content hash covers the resolved config, the normalisation and every tensor's
name, dtype, shape and bytes, so a checkpoint and its conversion hash the same.
"""

from __future__ import annotations

import hashlib
import json
import logging
import pickle
import re
import zipfile
from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from copper_probe._atomic import atomic_path, atomic_write_text
from copper_probe.errors import UserInputError
from copper_probe.models.config import PRESETS, PolicyConfig, get_preset, merge_released_config
from copper_probe.models.policy import TASK_PARTS, CopperPolicy, build_on_meta, part_of, variant_parts

logger = logging.getLogger(__name__)

FORMAT_NAME = "copper-probe/policy"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
NORM_MODES = ("z-score", "min/max", "q01/q99")
# config_overrides key that carries a full toolkit config through the released layout.
TOOLKIT_CONFIG_KEY = "copper_probe_config"


def _allowed_globals() -> list[Any]:
    """Data-only reconstructors a plain export may contain beyond torch's default set.

    numpy scalars and dtypes appear when a step counter or a statistic was a numpy
    number; nothing else is admitted.
    """
    import numpy as np

    allowed: list[Any] = [np.dtype]
    try:
        from numpy._core.multiarray import scalar
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import scalar  # type: ignore[no-redef]
    allowed.append(scalar)
    allowed += [type(np.dtype(t)) for t in ("float64", "float32", "int64", "int32", "bool")]
    return allowed


# ---- reading ------------------------------------------------------------------------
@dataclass
class RawCheckpoint:
    """A checkpoint's contents before a model is built: lazy tensors and config dicts."""

    path: Path  # the file or folder read
    format: str  # "released" or "toolkit"
    tensors: dict[str, torch.Tensor]  # key -> tensor (mmap-backed or read on demand); dit.* folded into mot.*
    model_config: dict[str, Any]  # released model_config (empty for toolkit checkpoints without one)
    config_overrides: dict[str, Any]  # released config_overrides
    step: Any  # released training step (None when absent)
    dit_aliases: bool  # the released file carried dit.* copies of mot.*
    config: PolicyConfig | None = None  # resolved config (toolkit format only; released needs a preset)
    normalization: dict[str, Any] | None = None  # checkpoint_normalization
    extra: dict[str, Any] = field(default_factory=dict)  # other top-level payload entries, kept for convert


def _fold_dit(state: Mapping[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], bool]:
    """Map ``dit.*`` aliases onto ``mot.*``; a dit tensor that differs from its mot twin is an error."""
    out: dict[str, torch.Tensor] = {}
    aliases = False
    for key, value in state.items():
        if not key.startswith("dit."):
            out[key] = value
    for key, value in state.items():
        if not key.startswith("dit."):
            continue
        aliases = True
        twin = "mot." + key[len("dit.") :]
        if twin in out:
            same = out[twin].shape == value.shape and out[twin].dtype == value.dtype and (
                out[twin].data_ptr() == value.data_ptr() or torch.equal(out[twin], value)
            )
            if not same:
                raise UserInputError(
                    f"checkpoint has {key!r} and {twin!r} with different values; they must be aliases of one "
                    "tensor (drop the dit.* keys or make them equal)"
                )
        else:
            out[twin] = value
    return out, aliases


def _torch_load(path: Path) -> Any:
    try:
        with torch.serialization.safe_globals(_allowed_globals()):
            return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"GLOBAL ([\w.]+)", str(exc))
        name = found.group(1) if found else "an object outside the allow-list"
        raise UserInputError(
            f"{path} needs {name} to unpickle, which is not loaded (it could run code); in an environment you "
            "trust, re-save it holding only tensors, dicts, lists and numbers, e.g. torch.save({'state_dict': sd, "
            "'model_config': dict(cfg), 'config_overrides': {}, 'step': 0}, 'policy.pt')"
        ) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserInputError(
            f"{path} is not a readable torch zip checkpoint ({first}); it may be truncated or saved in the "
            "legacy format: re-download it (check SHA256SUMS) or re-save it with torch.save"
        ) from None


def read_released(path: str | Path) -> RawCheckpoint:
    """Open a released-layout ``policy.pt`` lazily (mmap); nothing in it is executed."""
    path = Path(path)
    if not path.is_file():
        raise UserInputError(f"checkpoint file {path} does not exist; give the path to policy.pt")
    payload = _torch_load(path)
    if not isinstance(payload, Mapping):
        raise UserInputError(f"{path} holds a {type(payload).__name__}; expected a dict payload with 'state_dict'")
    state = payload.get("state_dict", payload)
    if not isinstance(state, Mapping) or not state:
        raise UserInputError(f"{path}: 'state_dict' is empty or not a dict; expected key -> tensor")
    bad = [k for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise UserInputError(
            f"{path}: state_dict entries {bad[:3]} are not tensors; a policy state dict maps keys to tensors"
        )
    tensors, aliases = _fold_dit(state)
    model_config = payload.get("model_config") if "state_dict" in payload else None
    overrides = payload.get("config_overrides") if "state_dict" in payload else None
    for name, value in (("model_config", model_config), ("config_overrides", overrides)):
        if value is not None and not isinstance(value, Mapping):
            raise UserInputError(f"{path}: {name} is a {type(value).__name__}; expected a dict")
    extra = {k: v for k, v in payload.items() if k not in ("state_dict", "model_config", "config_overrides", "step")}
    if "state_dict" not in payload:
        extra = {}
    merged = {**dict(model_config or {}), **dict(overrides or {})}
    return RawCheckpoint(
        path=path,
        format="released",
        tensors=tensors,
        model_config=dict(model_config or {}),
        config_overrides=dict(overrides or {}),
        step=payload.get("step") if "state_dict" in payload else None,
        dit_aliases=aliases,
        normalization=check_normalization(merged.get("checkpoint_normalization")),
        extra=extra,
    )


def check_normalization(norm: Any) -> dict[str, Any] | None:
    """Validate ``checkpoint_normalization`` ({"action": {...}, "proprio": {...}}); None passes."""
    if norm is None:
        return None
    if not isinstance(norm, Mapping):
        raise UserInputError(f"checkpoint_normalization is a {type(norm).__name__}; expected a dict")
    for name, entry in norm.items():
        if name not in ("action", "proprio"):
            raise UserInputError(f"checkpoint_normalization has entry {name!r}; expected 'action' and/or 'proprio'")
        if not isinstance(entry, Mapping) or entry.get("mode") not in NORM_MODES:
            mode = entry.get("mode") if isinstance(entry, Mapping) else entry
            raise UserInputError(
                f"checkpoint_normalization.{name}.mode is {mode!r}; expected one of {NORM_MODES}"
            )
        for part in ("center", "scale"):
            if part not in entry:
                raise UserInputError(f"checkpoint_normalization.{name} has no {part!r}; it needs center and scale")
    return dict(norm)


def read_toolkit(folder: str | Path) -> RawCheckpoint:
    """Open a toolkit checkpoint folder (``config.json`` + ``model.safetensors``)."""
    from safetensors import SafetensorError, safe_open

    folder = Path(folder)
    cfg_path, w_path = folder / CONFIG_FILE, folder / WEIGHTS_FILE
    if not cfg_path.is_file() or not w_path.is_file():
        raise UserInputError(
            f"{folder} is not a toolkit checkpoint: expected {CONFIG_FILE} and {WEIGHTS_FILE} in it "
            "(write one with `copper-probe convert policy.pt OUT/` or `copper-probe init`)"
        )
    try:
        meta = json.loads(cfg_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserInputError(f"{cfg_path} is not valid JSON ({exc}); rewrite it with `copper-probe convert`") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise UserInputError(f"{cfg_path} has format {meta.get('format') if isinstance(meta, dict) else None!r}; "
                             f"expected {FORMAT_NAME!r}")  # fmt: skip
    if meta.get("format_version") != FORMAT_VERSION:
        raise UserInputError(
            f"{cfg_path} has format_version {meta.get('format_version')!r}; this toolkit reads {FORMAT_VERSION}"
        )
    cfg = PolicyConfig.from_dict(meta.get("config") or {})
    try:
        with safe_open(str(w_path), framework="pt") as f:
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - safe_open has no __iter__
    except (SafetensorError, OSError) as exc:
        raise UserInputError(f"{w_path} is not a readable safetensors file ({exc}); it may be truncated") from None
    released = meta.get("released") or {}
    return RawCheckpoint(
        path=folder,
        format="toolkit",
        tensors=tensors,
        model_config=dict(released.get("model_config") or {}),
        config_overrides=dict(released.get("config_overrides") or {}),
        step=released.get("step"),
        dit_aliases=bool(released.get("dit_aliases", False)),
        config=cfg,
        normalization=check_normalization(meta.get("normalization")),
    )


def read_checkpoint(path: str | Path) -> RawCheckpoint:
    """A released ``policy.pt`` file or a toolkit folder, by what ``path`` is."""
    path = Path(path)
    if path.is_dir():
        return read_toolkit(path)
    if path.is_file():
        return read_released(path)
    raise UserInputError(f"checkpoint {path} does not exist; give a policy.pt file or a toolkit folder")


def infer_preset(model_config: Mapping[str, Any]) -> str:
    """The released preset a payload's config belongs to (by layout and camera keys)."""
    keys = " ".join(str(k) for k in model_config.get("obs_cam_keys") or ())
    if model_config.get("view_rope_layout") == "robotwin_tshape" or "cam_high" in keys:
        return "realrobot" if "front" in keys else "robotwin"
    return "libero"


def resolve_config(raw: RawCheckpoint, preset: str | None = None, variant: str | None = None) -> PolicyConfig:
    """The model config of a checkpoint: toolkit config as stored, or preset + released config."""
    own = raw.config_overrides.get(TOOLKIT_CONFIG_KEY)
    if raw.config is not None:
        if preset is not None and preset != raw.config.preset:
            raise UserInputError(
                f"{raw.path} is a {raw.config.preset!r} checkpoint with its own config; drop --preset {preset}"
            )
        cfg = raw.config
    elif isinstance(own, Mapping) and preset is None:
        cfg = PolicyConfig.from_dict(own)
    else:
        if preset is not None and preset not in PRESETS:
            raise UserInputError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
        name = preset or infer_preset({**raw.model_config, **raw.config_overrides})
        cfg = merge_released_config(get_preset(name), raw.model_config, raw.config_overrides)
    mean = raw.tensors.get("_dino_spatial_mean")
    if mean is not None and mean.numel() != cfg.dino_spatial_mean_dim:
        try:
            cfg = cfg.replace(dino_spatial_mean_dim=int(mean.numel()))
        except ValueError as exc:
            raise UserInputError(f"checkpoint _dino_spatial_mean does not fit: {exc}") from None
    if variant is not None:
        cfg = cfg.with_variant(variant)
    return cfg


# ---- strict key check -----------------------------------------------------------------
@dataclass(frozen=True)
class KeyDiff:
    """How a checkpoint's keys differ from a model's."""

    missing: tuple[str, ...]  # in the model, not in the file
    unexpected: tuple[str, ...]  # in the file, not in the model
    mismatched: tuple[tuple[str, tuple[int, ...], tuple[int, ...]], ...]  # (key, file shape, model shape)

    @property
    def ok(self) -> bool:
        """No difference at all."""
        return not (self.missing or self.unexpected or self.mismatched)

    def summary(self, limit: int = 4) -> str:
        """One line naming the first ``limit`` keys of each kind."""

        def few(items: list[str]) -> str:
            more = f", ... {len(items) - limit} more" if len(items) > limit else ""
            return ", ".join(items[:limit]) + more

        parts = []
        if self.missing:
            parts.append(f"{len(self.missing)} missing ({few(list(self.missing))})")
        if self.unexpected:
            parts.append(f"{len(self.unexpected)} unexpected ({few(list(self.unexpected))})")
        if self.mismatched:
            shapes = [f"{k}: file {list(a)} vs model {list(b)}" for k, a, b in self.mismatched]
            parts.append(f"{len(self.mismatched)} shape mismatches ({few(shapes)})")
        return "; ".join(parts)


def key_diff(expected: Mapping[str, tuple[int, ...]], found: Mapping[str, tuple[int, ...]]) -> KeyDiff:
    """Compare key -> shape maps (sorted output)."""
    missing = tuple(sorted(set(expected) - set(found)))
    unexpected = tuple(sorted(set(found) - set(expected)))
    mismatched = tuple(
        (k, tuple(found[k]), tuple(expected[k])) for k in sorted(set(expected) & set(found))
        if tuple(found[k]) != tuple(expected[k])
    )  # fmt: skip
    return KeyDiff(missing, unexpected, mismatched)


def _shapes(tensors: Mapping[str, torch.Tensor]) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in tensors.items()}


def check_keys(raw: RawCheckpoint, cfg: PolicyConfig) -> None:
    """Strict check of every key and shape against the model of ``cfg``; a difference is an error."""
    meta_model = build_on_meta(cfg)
    diff = key_diff(_shapes(meta_model.state_dict()), _shapes(raw.tensors))
    if not diff.ok:
        raise UserInputError(
            f"{raw.path} does not match a {cfg.preset!r} model (variant {cfg.variant!r}): {diff.summary()}; "
            "pick the preset/variant it was trained with (--preset, --variant) or fix the file"
        )


# ---- loading ----------------------------------------------------------------------------
@dataclass
class LoadedPolicy:
    """A policy with the parts one task needs, and what came with it."""

    policy: CopperPolicy  # parts outside the task are None
    config: PolicyConfig  # resolved config
    normalization: dict[str, Any] | None  # checkpoint_normalization
    step: Any  # released training step
    path: Path  # source file or folder
    format: str  # "released" or "toolkit"


# The parts each output needs; a checkpoint whose variant lacks them cannot give it.
OUTPUT_PARTS: dict[str, tuple[str, ...]] = {
    "z": ("compactor", "compact_anchor_proj", "compact_hidden_query_embed"),
    "attn": ("compactor",),
    "v": ("current_spatial_dino_encoder", "abstract_grid_sampler"),
    "actions": ("mot", "action_in", "action_head", "action_context_proj", "action_time_mlp", "context_proprio_in"),
}


def load_policy(path: str | Path, task: str = "extract", preset: str | None = None, variant: str | None = None,
                dtype: torch.dtype | None = None, need: Collection[str] = ()) -> LoadedPolicy:  # fmt: skip
    """Load a checkpoint strictly, materialising only the parts ``task`` needs.

    Args:
        path: a released ``policy.pt`` or a toolkit folder.
        task: "extract" (compactor, DINO, sampler: no MoT), "act" or "all".
        preset, variant: override what the checkpoint's config implies.
        dtype: cast to this dtype (None keeps the stored dtype, e.g. bf16, memory-mapped).
        need: outputs the caller requires ("z", "attn", "v", "actions"); a checkpoint
            without the modules for one of them is an error here, not later.
    """
    if task not in TASK_PARTS:
        raise UserInputError(f"unknown task {task!r}; expected one of {sorted(TASK_PARTS)}")
    unknown = sorted(set(need) - set(OUTPUT_PARTS))
    if unknown:
        raise UserInputError(f"unknown outputs {unknown}; expected some of {sorted(OUTPUT_PARTS)}")
    raw = read_checkpoint(path)
    cfg = resolve_config(raw, preset, variant)
    have = set(variant_parts(cfg))
    for output in need:
        lacking = [p for p in OUTPUT_PARTS[output] if p not in have]
        if lacking:
            raise UserInputError(
                f"{path} (variant {cfg.variant!r}) has no {', '.join(lacking)}, which {output!r} needs; "
                "use a checkpoint of a variant that has it or drop that output"
            )
        if output == "actions" and task == "extract":
            raise UserInputError("'actions' needs the MoT, which task='extract' does not load; use task='act'")
    check_keys(raw, cfg)
    wanted = [p for p in TASK_PARTS[task] if p in variant_parts(cfg)]
    if task == "extract" and not wanted:
        raise UserInputError(f"{path}: variant {cfg.variant!r} has nothing to extract")
    policy = build_on_meta(cfg, wanted)
    state = {k: v for k, v in raw.tensors.items() if part_of(k) in wanted}
    policy.load_state_dict(state, strict=True, assign=True)
    if dtype is not None:
        policy = policy.to(dtype)
    policy.eval()
    logger.info("loaded %s parts %s of %s (%s)", task, wanted, path, cfg.preset)
    return LoadedPolicy(policy, cfg, raw.normalization, raw.step, Path(path), raw.format)


# ---- writing ----------------------------------------------------------------------------
def _canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def _tensor_bytes(t: torch.Tensor) -> memoryview:
    flat = t.detach().contiguous().reshape(-1)
    return memoryview(flat.view(torch.uint8).numpy()) if flat.numel() else memoryview(b"")


def content_hash(cfg: PolicyConfig, tensors: Mapping[str, torch.Tensor],
                 normalization: Mapping[str, Any] | None) -> str:  # fmt: skip
    """sha256 of the resolved config, the normalisation and every tensor (name, dtype, shape, bytes)."""
    h = hashlib.sha256()
    h.update(_canonical_json({"config": cfg.to_dict(), "normalization": normalization}).encode())
    for key in sorted(tensors):
        t = tensors[key]
        h.update(_canonical_json([key, str(t.dtype), list(t.shape)]).encode())
        h.update(_tensor_bytes(t))
    return "sha256:" + h.hexdigest()


def checkpoint_hash(path: str | Path, preset: str | None = None) -> str:
    """The content hash of a checkpoint on disk (either format)."""
    raw = read_checkpoint(path)
    return content_hash(resolve_config(raw, preset), raw.tensors, raw.normalization)


def _jsonable(name: str, value: Any) -> Any:
    try:
        return json.loads(_canonical_json(value))
    except (TypeError, ValueError) as exc:
        raise UserInputError(
            f"{name} holds a value JSON cannot store exactly ({exc}); convert keeps configs exact, so save "
            "plain dicts, lists, strings and numbers"
        ) from None


def write_toolkit(out: str | Path, cfg: PolicyConfig, tensors: Mapping[str, torch.Tensor],
                  normalization: Mapping[str, Any] | None = None, released: Mapping[str, Any] | None = None,
                  ) -> Path:  # fmt: skip
    """Write ``config.json`` + ``model.safetensors`` into folder ``out`` (each file atomically)."""
    from safetensors.torch import save_file

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserInputError(f"output {out} exists and is not a folder; give a folder path for the checkpoint")
    check = key_diff(_shapes(build_on_meta(cfg).state_dict()), _shapes(tensors))
    if not check.ok:
        raise UserInputError(f"refusing to write a checkpoint that does not match its config: {check.summary()}")
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "config": cfg.to_dict(),
        "normalization": _jsonable("checkpoint_normalization", normalization),
        "released": _jsonable("released config", dict(released)) if released is not None else None,
        "content_hash": content_hash(cfg, tensors, normalization),
    }
    with atomic_path(out / WEIGHTS_FILE) as tmp:
        save_file({k: t.contiguous() for k, t in sorted(tensors.items())}, str(tmp),
                  # One metadata key: safetensors writes several in no fixed order.
                  metadata={"copper_probe": _canonical_json({"format": FORMAT_NAME, "hash": meta["content_hash"]})})
    atomic_write_text(out / CONFIG_FILE, json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return out


def write_released(path: str | Path, tensors: Mapping[str, torch.Tensor], model_config: Mapping[str, Any],
                   config_overrides: Mapping[str, Any], step: Any, dit_aliases: bool = True,
                   extra: Mapping[str, Any] | None = None) -> Path:  # fmt: skip
    """Write a payload in the released layout (``dit.*`` aliases share storage with ``mot.*``)."""
    path = Path(path)
    state: dict[str, torch.Tensor] = dict(tensors)
    if dit_aliases:
        state.update({"dit." + k[len("mot.") :]: v for k, v in tensors.items() if k.startswith("mot.")})
    payload = {**dict(extra or {}), "state_dict": state, "model_config": dict(model_config),
               "config_overrides": dict(config_overrides), "step": step}  # fmt: skip
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def convert(src: str | Path, dst: str | Path, preset: str | None = None) -> Path:
    """Released file -> toolkit folder, or toolkit folder -> released file; exact both ways."""
    raw = read_checkpoint(src)
    cfg = resolve_config(raw, preset)
    check_keys(raw, cfg)
    if raw.format == "released":
        released = {"model_config": raw.model_config, "config_overrides": raw.config_overrides,
                    "step": raw.step, "dit_aliases": raw.dit_aliases}  # fmt: skip
        if not raw.model_config and set(raw.config_overrides) <= {TOOLKIT_CONFIG_KEY, "checkpoint_normalization"} \
                and TOOLKIT_CONFIG_KEY in raw.config_overrides and raw.step is None and not raw.dit_aliases:
            # A toolkit-born checkpoint coming home: nothing released to remember.
            released = None
        if raw.extra:
            raise UserInputError(
                f"{src} has top-level entries {sorted(raw.extra)} besides the released ones; the toolkit format "
                "cannot keep them exactly, so remove them first"
            )
        return write_toolkit(dst, cfg, raw.tensors, raw.normalization, released)
    model_config = dict(raw.model_config)
    overrides = dict(raw.config_overrides)
    if not model_config and not overrides:
        # A toolkit-born checkpoint: carry the full config so the released reader gets it back.
        overrides = {TOOLKIT_CONFIG_KEY: cfg.to_dict()}
        if raw.normalization is not None:
            overrides["checkpoint_normalization"] = raw.normalization
    return write_released(dst, raw.tensors, model_config, overrides, raw.step, raw.dit_aliases)


def iter_parts(tensors: Mapping[str, torch.Tensor]) -> Iterator[tuple[str, int]]:
    """(top-level part, element count) for the keys of a state dict, in first-seen order."""
    counts: dict[str, int] = {}
    for k, v in tensors.items():
        counts[part_of(k)] = counts.get(part_of(k), 0) + v.numel()
    yield from counts.items()


# ---- inspect, init, verify ------------------------------------------------------------
def _buffer_keys(model: CopperPolicy) -> set[str]:
    return {name for name, _ in model.named_buffers()}


def _external_encoders(cfg: PolicyConfig, path: str | Path | None, world: str | Path | None = None,
                       text: str | Path | None = None, tokenizer: str | Path | None = None,
                       embeddings: str | Path | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """The separately shipped encoders extraction needs: where the release keeps them, and if found.

    Explicit choices (``world`` ... ``embeddings``, as ``pretrained.resolve_encoders``
    takes them) win over the search; an explicit path that does not exist is an error.
    """
    from copper_probe.models import pretrained

    if world is None and cfg.world_encoder == "pixels":
        world = pretrained.WORLD_PIXELS
    need_world = cfg.use_world and (cfg.world_encoder != "module" or world is not None)
    found = pretrained.resolve_encoders(path, world, text, tokenizer, embeddings=embeddings,
                                        need_world=need_world, need_text=cfg.use_world, strict=False)  # fmt: skip
    out = []
    for entry in (found["world"], found["text"]):
        if entry is None:
            continue
        located = entry["path"] if entry["path"] is not None else (entry["kind"] if entry["error"] is None else None)
        out.append({"what": entry["what"], "kind": entry["kind"], "release_path": entry["release_path"],
                    "found": str(located) if located is not None else None, "source": entry["source"]})  # fmt: skip
    return out


def inspect_checkpoint(path: str | Path | None = None, preset: str | None = None,
                       variant: str | None = None, *, world_encoder: str | Path | None = None,
                       text_encoder: str | Path | None = None, text_tokenizer: str | Path | None = None,
                       text_embeddings: str | Path | None = None) -> dict[str, Any]:  # fmt: skip
    """What a checkpoint (or a preset, built on the meta device) holds; JSON-ready.

    Nothing is materialised: shapes come from the mmap'ed / safetensors headers.
    ``extraction.external`` lists the separately shipped encoders extraction needs,
    found from the explicit choices (``world_encoder``: a V-JEPA file or "pixels";
    ``text_encoder``, ``text_tokenizer``; ``text_embeddings``: a precomputed file)
    or beside the checkpoint in the release's ``pretrained_weights/`` tree.
    """
    if path is None and preset is None:
        raise UserInputError("inspect needs a checkpoint path or --preset NAME")
    if path is not None:
        raw = read_checkpoint(path)
        cfg = resolve_config(raw, preset, variant)
        tensors: Mapping[str, torch.Tensor] = raw.tensors
        source, fmt, step, norm = str(path), raw.format, raw.step, raw.normalization
    else:
        cfg = get_preset(str(preset))
        if variant is not None:
            cfg = cfg.with_variant(variant)
        tensors = build_on_meta(cfg).state_dict()
        source, fmt, step, norm = None, "preset", None, None
    model = build_on_meta(cfg)
    buffers = _buffer_keys(model)
    diff = key_diff(_shapes(model.state_dict()), _shapes(tensors))
    per_part: dict[str, int] = {}
    for key, t in tensors.items():
        if key not in buffers:
            per_part[part_of(key)] = per_part.get(part_of(key), 0) + t.numel()
    dtypes: dict[str, int] = {}
    for t in tensors.values():
        dtypes[str(t.dtype).replace("torch.", "")] = dtypes.get(str(t.dtype).replace("torch.", ""), 0) + 1
    extract_parts = [p for p in TASK_PARTS["extract"] if p in variant_parts(cfg)]
    missing_parts = sorted({part_of(k) for k in diff.missing} & set(extract_parts))
    external = _external_encoders(cfg, path, world_encoder, text_encoder, text_tokenizer, text_embeddings)
    return {
        "source": source,
        "format": fmt,
        "preset": cfg.preset,
        "variant": cfg.variant,
        "untrained": cfg.untrained,
        "step": step if isinstance(step, (int, float, str, type(None))) else str(step),
        "dtype": max(dtypes, key=lambda k: dtypes[k]) if dtypes else None,
        "dtypes": dict(sorted(dtypes.items())),
        "parameters": {"total": sum(per_part.values()), "per_part": per_part},
        "buffers": sum(t.numel() for k, t in tensors.items() if k in buffers),
        "tensors": len(tensors),
        "K": cfg.num_queries,
        "v_tokens": cfg.num_current_tokens,
        "N_f": cfg.num_future_steps,
        "action_horizon": cfg.action_horizon,
        "token_budget": cfg.token_budget,
        "canvas": list(cfg.canvas),
        "views": [
            {"key": v.key, "height": v.height, "width": v.width, "grid": list(g), "origin": list(o)}
            for v, g, o in zip(cfg.views, cfg.grids, cfg.view_origins, strict=True)
        ],
        "normalization": {k: v.get("mode") for k, v in norm.items()} if norm else None,
        "key_check": "ok" if diff.ok else diff.summary(),
        "extraction": {"missing_parts": missing_parts, "external": external},
    }


def lerobot_cameras(dataset: str | Path) -> tuple[list[tuple[str, int, int]], int, int]:
    """(cameras as (key, height, width), action size, state size) from a LeRobot ``meta/info.json``."""
    info_path = Path(dataset) / "meta" / "info.json"
    if not info_path.is_file():
        raise UserInputError(f"{info_path} not found; --dataset must be a LeRobot dataset root (with meta/info.json)")
    try:
        features = json.loads(info_path.read_text(encoding="utf-8"))["features"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise UserInputError(f"{info_path} has no readable 'features' ({exc}); is it a LeRobot dataset?") from None
    cams = []
    for key, feat in features.items():
        if feat.get("dtype") in ("video", "image"):
            names = list(feat.get("names") or ["height", "width", "channels"])
            shape = list(feat["shape"])
            dims = dict(zip(names, shape, strict=False))
            cams.append((key, int(dims.get("height", shape[0])), int(dims.get("width", shape[1]))))
    if not cams or "action" not in features or "observation.state" not in features:
        raise UserInputError(
            f"{info_path} needs image/video features, 'action' and 'observation.state'; found {sorted(features)}"
        )
    return cams, int(features["action"]["shape"][0]), int(features["observation.state"]["shape"][0])


def _nearest_multiple(x: int, m: int) -> int:
    """The multiple of ``m`` nearest to ``x`` (ties up), at least ``m``."""
    return max(m, (x + m // 2) // m * m)


def init_checkpoint(preset: str, out: str | Path, seed: int = 0, dataset: str | Path | None = None,
                    variant: str | None = None, dtype: torch.dtype = torch.float32) -> Path:  # fmt: skip
    """Write a randomly initialised toolkit checkpoint (config marked ``untrained``).

    With ``dataset`` (tiny presets only) the cameras, image sizes (rounded to the
    nearest multiple of 16) and action/state sizes come from the dataset, so the model
    fits the data it is made for; the dataset's path is recorded in the config, so
    the diagnostics find it without ``--dataset``.
    """
    from copper_probe.models.config import tiny_preset

    if dataset is not None:
        if not preset.startswith("tiny-"):
            raise UserInputError(f"--dataset sizes a tiny model; preset {preset!r} is a released size (use tiny-*)")
        cams, action_dim, state_dim = lerobot_cameras(dataset)
        # Tiny presets take multiples of 16 (the world encoder's patch); frames are
        # resized to the nearest such size at extraction, as the released presets resize.
        fitted = [(key, _nearest_multiple(h, 16), _nearest_multiple(w, 16)) for key, h, w in cams]
        for (key, h, w), (_, fh, fw) in zip(cams, fitted):
            if (h, w) != (fh, fw):
                logger.info("camera %s is %dx%d: the tiny model takes it at %dx%d", key, h, w, fh, fw)
        cfg = tiny_preset(preset[len("tiny-") :], fitted, action_dim, state_dim)
        cfg = cfg.replace(dataset_path=str(Path(dataset).resolve()))
    else:
        cfg = get_preset(preset)
    if variant is not None:
        cfg = cfg.with_variant(variant)
    cfg = cfg.replace(untrained=True, init_seed=int(seed))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = CopperPolicy(cfg)
    tensors = {k: v.to(dtype) if v.is_floating_point() else v for k, v in model.state_dict().items()}
    out = write_toolkit(out, cfg, tensors)
    if preset.startswith("tiny-"):
        # A tiny model has no umT5 to run: write seeded word-table instruction embeddings beside it
        # (the dataset's instructions, else the simulated tasks'), so extraction works at once.
        from copper_probe.models.text_encoder import TEXT_EMBEDDINGS_FILE
        from copper_probe.training.text import write_word_table

        write_word_table(Path(out) / TEXT_EMBEDDINGS_FILE, _instructions(dataset), cfg.text_max_tokens, cfg.text_dim,
                         seed=int(seed))  # fmt: skip
    logger.info("wrote untrained %s checkpoint (seed %d) to %s", cfg.preset, seed, out)
    return out


def _instructions(dataset: str | Path | None) -> list[str]:
    """The distinct instructions of a dataset (sorted), or of the simulated tasks without one."""
    if dataset is None:
        from copper_probe.data.sim.scene import TASKS

        return sorted(TASKS.values())
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.data.sim.scene import TASKS

    try:
        tasks = sorted({e.task for e in open_dataset(dataset).episodes})
    except UserInputError as exc:
        logger.warning("the instructions of %s cannot be read (%s); the text embeddings cover the simulated tasks",
                       dataset, exc)  # fmt: skip
        return sorted(TASKS.values())
    return tasks or sorted(TASKS.values())


def _reference_modules(reference: Path) -> tuple[Any, Any]:
    """Import the released compactor and grid-sampler classes from a checkout at ``reference``."""
    import importlib
    import sys

    needed = ("wan_va/modules/compact_control_latent.py", "wan_va/modules/compact_semantic_mot_model.py")
    if not reference.is_dir() or not all((reference / n).is_file() for n in needed):
        raise UserInputError(
            f"{reference} is not the released Copper-Policy code: expected {' and '.join(needed)} under it; "
            "pass the root of a Copper-Policy checkout to --reference"
        )
    sys.path.insert(0, str(reference))
    try:
        ccl = importlib.import_module("wan_va.modules.compact_control_latent")
        csm = importlib.import_module("wan_va.modules.compact_semantic_mot_model")
    except Exception as exc:  # noqa: BLE001 - the user's code may fail to import for reasons of its own
        raise UserInputError(f"importing the released code from {reference} failed: {exc!r}") from None
    finally:
        sys.path.remove(str(reference))
    # A wan_va imported earlier in this process from elsewhere would be compared instead.
    for module in (ccl, csm):
        origin = Path(getattr(module, "__file__", "") or "").resolve()
        if not origin.is_relative_to(reference.resolve()):
            raise UserInputError(
                f"{module.__name__} is already imported from {origin}, not from {reference}; "
                "run verify in a fresh Python process"
            )
    return ccl.CompactControlLatent, csm.AbstractConditionedGridSampler


@dataclass
class VerifyInputs:
    """The inputs both implementations get, and how they were made."""

    world: torch.Tensor | None  # S [B, N, world_dim] as the compactor reads it (normalised when the checkpoint says so)
    text: torch.Tensor | None  # [B, L, text_dim], zero past the mask
    text_mask: torch.Tensor | None  # [B, L] bool, True on real tokens
    patches: torch.Tensor | None  # DINO patch tokens [B, N, dino width] the sampler reads
    record: dict[str, Any]  # JSON-ready account of where the inputs came from


def _random_inputs(cfg: PolicyConfig, seed: int, batch: int) -> VerifyInputs:
    """Seeded world tokens, text (every other sample half padding, so the mask counts) and DINO patches."""
    gen = torch.Generator().manual_seed(seed)
    world = text = mask = patches = None
    if cfg.use_world:
        world = torch.randn(batch, cfg.num_patches, cfg.world_dim, generator=gen)
        text = torch.randn(batch, cfg.text_max_tokens, cfg.text_dim, generator=gen)
        lengths = torch.tensor([cfg.text_max_tokens if i % 2 == 0 else 1 + cfg.text_max_tokens // 2
                                for i in range(batch)])  # fmt: skip
        mask = torch.arange(cfg.text_max_tokens)[None] < lengths[:, None]  # (B, L)
        text = text * mask[..., None]
    if cfg.use_vision:
        patches = torch.randn(batch, cfg.num_patches, cfg.dino.hidden_size, generator=gen)
    return VerifyInputs(world, text, mask, patches, {"inputs": "seeded-random", "seed": seed, "batch": batch})


def _dataset_cameras(cfg: PolicyConfig, ds: Any, cameras: Sequence[str] | None) -> list[str]:
    """The dataset camera key of each checkpoint view, in view order."""
    from copper_probe.data.episodes import map_cameras

    views = [v.key for v in cfg.views]
    available = list(ds.cameras)
    if cameras is not None:
        if len(cameras) != len(views):
            raise UserInputError(
                f"--cameras names {len(cameras)} cameras; the checkpoint has {len(views)} views ({', '.join(views)})"
            )
        return map_cameras(available, list(cameras))
    try:
        return map_cameras(available, [v.split("observation.images.", 1)[-1] for v in views])
    except UserInputError:
        raise UserInputError(
            f"{ds.root} has cameras {', '.join(available) or 'none'}; the checkpoint's views are "
            f"{', '.join(views)}; pass --cameras with one dataset camera per view, in that order"
        ) from None


def _frame_ids(length: int, frames: int, episode: int) -> list[int]:
    """``frames`` frame ids spread evenly over an episode of ``length``, first and last included."""
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise UserInputError(f"--frames must be a whole number >= 1, got {frames!r}")
    if frames > length:
        raise UserInputError(
            f"episode {episode} has {length} frames, fewer than --frames {frames}; lower --frames or pick a "
            "longer --episode"
        )
    if frames == 1:
        return [0]
    # A step of (length-1)/(frames-1) >= 1 keeps the rounded ids distinct.
    return [round(i * (length - 1) / (frames - 1)) for i in range(frames)]


def _verify_world_encoder(cfg: PolicyConfig, entry: Mapping[str, Any], seed: int,
                          dtype: torch.dtype) -> tuple[Any, dict[str, Any]]:  # fmt: skip
    """The frozen world encoder a resolved ``world`` entry names, and its record."""
    from copper_probe.models.world_encoder import VIT_LARGE, WorldEncoderConfig, build_world_encoder

    if entry["kind"] == "pixels":
        wcfg = WorldEncoderConfig(kind="pixels", pixel_projection="orthogonal", out_dim=cfg.world_dim, seed=seed,
                                  pixel_position_dims=cfg.world_position_dims,
                                  patch_size=cfg.image_patch_size)  # fmt: skip
        record = {"kind": "pixels", "projection": "orthogonal", "out_dim": cfg.world_dim, "seed": seed,
                  "patch_size": cfg.image_patch_size}  # fmt: skip
        if cfg.world_position_dims:
            record["position_dims"] = cfg.world_position_dims
        return build_world_encoder(wcfg), record
    if cfg.world_dim != VIT_LARGE.embed_dim:
        raise UserInputError(
            f"the checkpoint reads {cfg.world_dim}-wide world tokens but V-JEPA 2.1 ViT-L gives "
            f"{VIT_LARGE.embed_dim}; pass --world-encoder pixels for a model made with other widths"
        )
    precision = "float32" if dtype == torch.float32 else "bfloat16"
    wcfg = WorldEncoderConfig(kind="vjepa2_1", weights=str(entry["path"]), vjepa=VIT_LARGE, precision=precision)
    record = {"kind": "vjepa2_1", "path": str(entry["path"]), "precision": precision}
    return build_world_encoder(wcfg), record


def _verify_text(cfg: PolicyConfig, entry: Mapping[str, Any], tasks: Sequence[str]
                 ) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:  # fmt: skip
    """Text embeddings [B, L, D] and mask [B, L] of ``tasks`` from the resolved ``text`` entry."""
    from copper_probe.models.text_encoder import PrecomputedTextEmbeddings, TextEncoderConfig, UMT5TextEncoder

    # LIBERO's evaluation truncates long prompts; RoboTwin's refuses them.
    overflow = "truncate" if cfg.preset.endswith("libero") else "error"
    tcfg = TextEncoderConfig(max_length=cfg.text_max_tokens, overflow=overflow, embed_dim=cfg.text_dim)
    if entry["kind"] == "precomputed":
        source: Any = PrecomputedTextEmbeddings(entry["path"], tcfg)
        record = {"source": "precomputed", "path": str(entry["path"]), "encoder": source.encoder}
    else:
        source = UMT5TextEncoder.load(entry["files"], tcfg)
        record = {"source": "umt5", "path": str(entry["path"]), "dtype": tcfg.dtype}
    got = source.encode(list(tasks))
    record.update(max_length=tcfg.max_length, overflow=overflow)
    return got.embeddings, got.mask, record


def _dataset_inputs(loaded: LoadedPolicy, dataset: str | Path, frames: int, episode: int | None,
                    cameras: Sequence[str] | None, resize: str, encoders: Mapping[str, Any], seed: int,
                    dtype: torch.dtype) -> VerifyInputs:  # fmt: skip
    """The inputs of ``frames`` frames of one dataset episode, preprocessed as REFERENCE.md section 4 says.

    Views are resized to the checkpoint's per-view sizes and scaled to [-1, 1]; the
    world encoder reads [previous, current] clips where the checkpoint was trained on
    them (LIBERO) and single frames otherwise; the DINO patches come from the
    checkpoint's own current-frame encoder (the transformers class the released code
    uses too), so the comparison covers the compactor and the sampler.
    """
    from copper_probe.data.episodes import preprocess_views, vjepa_clip, vjepa_clip_frame_ids
    from copper_probe.data.lerobot import open_dataset

    cfg, policy = loaded.config, loaded.policy
    ds = open_dataset(dataset)
    if episode is None:
        # An empty dataset gets the reader's "episode 0 does not exist" error.
        episode = ds.episodes[0].episode_index if ds.episodes else 0
    info = ds.episode(episode)
    ids = _frame_ids(info.length, frames, info.episode_index)
    keys = _dataset_cameras(cfg, ds, cameras)
    sizes = [(v.height, v.width) for v in cfg.views]
    views = preprocess_views(ds.frames(info.episode_index, ids, keys), keys, sizes, resize)  # [n, 3, h, w] each
    source = {"root": str(ds.root), "episode": info.episode_index, "frames": ids, "cameras": keys,
              "task": info.task, "resize": resize}  # fmt: skip
    record: dict[str, Any] = {"inputs": "dataset", "batch": len(ids), "dataset": source}
    world = text = mask = patches = None
    if cfg.use_world:
        text, mask, record["text"] = _verify_text(cfg, encoders["text"], [info.task] * len(ids))
        encoder, record["world_encoder"] = _verify_world_encoder(cfg, encoders["world"], seed, dtype)
        if cfg.world_frames == 2:
            previous_ids = [p for p, _ in vjepa_clip_frame_ids(ids)]
            source["previous_frames"] = previous_ids
            previous = preprocess_views(ds.frames(info.episode_index, previous_ids, keys), keys, sizes, resize)
            clips = [vjepa_clip(p, c) for p, c in zip(previous, views, strict=True)]  # (n, 3, 2, h, w)
        else:
            clips = [v.unsqueeze(2) for v in views]  # (n, 3, 1, h, w)
        # The encoder is built for the checkpoint's widths and grid, so S fits the compactor.
        world = policy.normalize_world(encoder(clips).to(dtype))  # (n, N, world_dim)
        del encoder
    if cfg.use_vision:
        with torch.no_grad():
            patches = policy.current_spatial_dino_encoder([v.to(dtype) for v in views])  # (n, N, C_dino)
        record["dino"] = "the checkpoint's current-frame encoder (transformers Dinov2WithRegisters), shared"
    return VerifyInputs(world, text, mask, patches, record)


def _max_abs_diff(a: torch.Tensor, b: torch.Tensor, what: str) -> float:
    if tuple(a.shape) != tuple(b.shape):
        raise UserInputError(
            f"the released code returns {what} of shape {list(b.shape)}, this toolkit {list(a.shape)}; "
            "the checkout does not match the checkpoint's architecture"
        )
    return float((a.float() - b.float()).abs().max())


def _compare(compactor_cls: Any, sampler_cls: Any, cfg: PolicyConfig, ours: CopperPolicy, inputs: VerifyInputs,
             dtype: torch.dtype) -> dict[str, float]:  # fmt: skip
    """Largest |ours - released| of z, the final read attention, v and the sampler coordinates."""
    layout = {"horizontal": "horizontal", "tshape": "robotwin_tshape"}[cfg.view_layout]
    out: dict[str, float] = {}
    if cfg.use_world:
        ref_c = compactor_cls(
            input_dim=cfg.world_dim, output_dim=cfg.compact_dim, num_tokens=cfg.num_queries, depth=cfg.compact_depth,
            num_heads=cfg.compact_heads, head_dim=cfg.compact_head_dim, mlp_ratio=float(cfg.compact_mlp_ratio),
            eps=cfg.eps, norm_output=True, conditioning_mode="patch_motivation_key", conditioning_dim=cfg.text_dim,
            view_rope_layout=layout, num_views=cfg.num_views, grid_h=cfg.grids[0][0], grid_w=cfg.grids[0][1],
            per_view_grid_sizes=cfg.grids, token_layout="spatial_global", token_scope="hybrid",
            spatial_mode="axis_spatial", spatial_band_rows=cfg.band_rows, spatial_band_cols=cfg.band_cols,
        )  # fmt: skip
        ref_c.load_state_dict(ours.compactor.state_dict(), strict=True)
        ref_c.to(dtype).eval()
        # CompactControlLatent.forward has no attention flag: the last read block is asked directly.
        captured: list[torch.Tensor] = []
        last = ref_c.conditioning_read_blocks[-1]
        original = last.forward

        def capture(*args: Any, **kwargs: Any) -> Any:
            kwargs["return_attn"] = True
            result, attn = original(*args, **kwargs)
            captured.append(attn)
            return result

        last.forward = capture
        s, text = inputs.world.to(dtype), inputs.text.to(dtype)
        with torch.no_grad():
            z_ref = ref_c(s, conditioning_context=text, conditioning_mask=inputs.text_mask)
            z, attn = ours.compactor(s, text, inputs.text_mask, return_attn=True)
        out["z_max_abs_diff"] = _max_abs_diff(z, z_ref, "z_t")
        out["attn_max_abs_diff"] = _max_abs_diff(attn, captured[-1], "the read attention")
    if cfg.use_vision:
        ref_s = sampler_cls(
            source_dim=cfg.dino.hidden_size, hidden_dim=cfg.hidden_dim, num_views=cfg.num_views,
            num_tokens=cfg.sampler_tokens, per_view_grid_sizes=cfg.grids, view_rope_layout=layout,
            global_canvas=cfg.sampler_global_canvas, share_coord_head=not cfg.sampler_global_canvas,
            coord_embed=True,
        )  # fmt: skip
        ref_s.load_state_dict(ours.abstract_grid_sampler.state_dict(), strict=True)
        ref_s.to(dtype).eval()
        patches = inputs.patches.to(dtype)
        with torch.no_grad():
            v_ref, coords_ref = ref_s(patches)
            sampled = ours.abstract_grid_sampler(patches)
        out["v_max_abs_diff"] = _max_abs_diff(sampled.tokens, v_ref, "v_t")
        out["coords_max_abs_diff"] = _max_abs_diff(sampled.coords, coords_ref, "the sampler coordinates")
    return out


VERIFY_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def verify_against_reference(path: str | Path, reference: str | Path, preset: str | None = None,
                             seed: int = 0, batch: int = 2, *, dataset: str | Path | None = None,
                             frames: int | None = None, episode: int | None = None,
                             cameras: Sequence[str] | None = None, resize: str | None = None,
                             world_encoder: str | Path | None = None,
                             text_encoder: str | Path | None = None, text_tokenizer: str | Path | None = None,
                             text_embeddings: str | Path | None = None,
                             dtype: torch.dtype = torch.float32) -> dict[str, Any]:  # fmt: skip
    """Run this toolkit's and the released compactor and sampler on the same weights and inputs.

    Without ``dataset`` the inputs are seeded random world tokens, text embeddings
    (with padding) and DINO patches. With ``dataset`` they are ``frames`` frames of one
    episode (default: the first listed), spread evenly over it (default 4 frames,
    resized ``resize="direct"``): the world tokens come
    from the world encoder (``world_encoder``: a V-JEPA 2.1 file, ``"pixels"``, or
    None to find the release's copy), the text embeddings of the episode's task from
    umT5 (``text_encoder``/``text_tokenizer``, or found) or a precomputed file
    (``text_embeddings``), the DINO patches from the checkpoint's current-frame
    encoder. Both sides run in ``dtype`` (float32 or bfloat16).

    Returns:
        JSON-ready dict: ``inputs`` ("seeded-random" or "dataset") and their record,
        ``dtype``, and the largest absolute differences ``z_max_abs_diff`` (z_t
        [B, K, d]), ``attn_max_abs_diff`` (final read attention [B, H, K, N]),
        ``v_max_abs_diff`` (v_t [B, |v_t|, d_v]) and ``coords_max_abs_diff``, for
        the parts the checkpoint's variant has.

    Raises:
        UserInputError: ``reference`` is not the released code, encoder options come
            without ``dataset``, or an input (dataset, camera, encoder) is missing.
    """
    from copper_probe.models import pretrained

    if dtype not in VERIFY_DTYPES.values():
        raise UserInputError(f"verify runs in float32 or bfloat16, got {dtype}; pick one of {sorted(VERIFY_DTYPES)}")
    if dataset is None:
        given = [flag for flag, value in (("--world-encoder", world_encoder), ("--text-encoder", text_encoder),
                                          ("--text-tokenizer", text_tokenizer), ("--text-embeddings", text_embeddings),
                                          ("--frames", frames), ("--episode", episode), ("--cameras", cameras),
                                          ("--resize", resize)) if value is not None]  # fmt: skip
        if given:
            raise UserInputError(
                f"{', '.join(given)} only shape dataset inputs, but no --dataset was given; add --dataset DS "
                "or drop them"
            )
    compactor_cls, sampler_cls = _reference_modules(Path(reference))
    loaded = load_policy(path, task="extract", preset=preset, dtype=dtype)
    cfg, ours = loaded.config, loaded.policy
    if dataset is None:
        inputs = _random_inputs(cfg, seed, batch)
    else:
        if cfg.use_world and cfg.world_encoder == "module" and world_encoder is None:
            raise UserInputError(
                "the checkpoint's world encoder is a user module, which verify cannot build; pass "
                "--world-encoder with a V-JEPA 2.1 file or 'pixels'"
            )
        default_world = pretrained.WORLD_PIXELS if cfg.world_encoder == "pixels" else None
        encoders = pretrained.resolve_encoders(
            path, world_encoder if world_encoder is not None else default_world, text_encoder, text_tokenizer,
            embeddings=text_embeddings, need_world=cfg.use_world, need_text=cfg.use_world,
        )  # fmt: skip
        inputs = _dataset_inputs(loaded, dataset, 4 if frames is None else frames, episode, cameras,
                                 resize or "direct", encoders, seed, dtype)  # fmt: skip
    result: dict[str, Any] = {"checkpoint": str(path), "reference": str(reference),
                              "dtype": str(dtype).replace("torch.", ""), **inputs.record}  # fmt: skip
    result.update(_compare(compactor_cls, sampler_cls, cfg, ours, inputs, dtype))
    return result
