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
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from copper_probe._atomic import atomic_path, atomic_write_text, new_folder
from copper_probe.errors import UserInputError
from copper_probe.io.torch_files import safe_torch_load
from copper_probe.models.config import (
    PRESETS,
    PolicyConfig,
    check_compact_layout,
    check_released_switches,
    get_preset,
    merge_released_config,
)
from copper_probe.models.policy import (
    TASK_PARTS,
    CopperPolicy,
    build_on_meta,
    part_of,
    variant_parts,
)
from copper_probe.models.processor import check_normalization

logger = logging.getLogger(__name__)

FORMAT_NAME = "copper-probe/policy"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
# config_overrides key that carries a full toolkit config through the released layout.
TOOLKIT_CONFIG_KEY = "copper_probe_config"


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


# Every change the reader makes to a released state dict's keys, in one table: (prefix found,
# prefix it becomes, why). Each fix applied is logged. A fixed key whose target also exists must
# hold the same tensor (an alias), or the checkpoint is refused.
RELEASE_KEY_FIXES: tuple[tuple[str, str, str], ...] = (
    ("dit.", "mot.", "the release saves dit.* aliases that share storage with mot.*"),
)


def _fix_release_keys(state: Mapping[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], bool]:
    """Apply :data:`RELEASE_KEY_FIXES`; returns the fixed dict and whether any fix applied."""
    sources = tuple(src for src, _, _ in RELEASE_KEY_FIXES)
    out: dict[str, torch.Tensor] = {k: v for k, v in state.items() if not k.startswith(sources)}
    applied = False
    for src, dst, why in RELEASE_KEY_FIXES:
        moved = folded = 0
        for key, value in state.items():
            if not key.startswith(src):
                continue
            applied = True
            twin = dst + key[len(src) :]
            if twin in out:
                same = out[twin].shape == value.shape and out[twin].dtype == value.dtype and (
                    out[twin].data_ptr() == value.data_ptr() or torch.equal(out[twin], value)
                )
                if not same:
                    raise UserInputError(
                        f"checkpoint has {key!r} and {twin!r} with different values; they must be aliases of one "
                        f"tensor (drop the {src}* keys or make them equal)"
                    )
                folded += 1
            else:
                out[twin] = value
                moved += 1
        if moved or folded:
            logger.info("release key fix %s* -> %s*: %d aliases folded, %d keys renamed (%s)", src, dst, folded, moved, why)
    return out, applied


def read_released(path: str | Path) -> RawCheckpoint:
    """Open a released-layout ``policy.pt`` lazily (mmap); nothing in it is executed."""
    path = Path(path)
    if not path.is_file():
        raise UserInputError(f"checkpoint file {path} does not exist; give the path to policy.pt")
    payload = safe_torch_load(path, "checkpoint", legacy=False, resave=(
        "torch.save({'state_dict': sd, 'model_config': dict(cfg), 'config_overrides': {}, 'step': 0}, 'policy.pt')"))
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
    tensors, aliases = _fix_release_keys(state)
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
    except RecursionError:
        raise UserInputError(f"{cfg_path} nests JSON too deeply to be a checkpoint config") from None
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
    kinds = {"released": (released, dict), "released.model_config": (released.get("model_config") or {}, dict),
             "released.config_overrides": (released.get("config_overrides") or {}, dict),
             "released.dit_aliases": (released.get("dit_aliases", False), bool)} if isinstance(released, dict) else {
             "released": (released, dict)}  # fmt: skip
    for name, (value, kind) in kinds.items():
        if not isinstance(value, kind):
            raise UserInputError(
                f"{cfg_path}: {name!r} must be {'an object' if kind is dict else 'true or false'}, got "
                f"{type(value).__name__} {str(value)[:40]!r}; rewrite it with `copper-probe convert`"
            )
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
    check_released_switches({**raw.model_config, **raw.config_overrides})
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
    check_compact_layout({**raw.model_config, **raw.config_overrides}, cfg.view_layout)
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


def tensor_shapes(tensors: Mapping[str, torch.Tensor]) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in tensors.items()}


def check_keys(raw: RawCheckpoint, cfg: PolicyConfig) -> None:
    """Strict check of every key and shape against the model of ``cfg``; a difference is an error."""
    meta_model = build_on_meta(cfg)
    expected = meta_model.state_dict()
    diff = key_diff(tensor_shapes(expected), tensor_shapes(raw.tensors))
    if not diff.ok:
        raise UserInputError(
            f"{raw.path} does not match a {cfg.preset!r} model (variant {cfg.variant!r}): {diff.summary()}; "
            "pick the preset/variant it was trained with (--preset, --variant) or fix the file"
        )
    # A weight must stay a floating tensor: an integer or boolean one cannot be a parameter (and would not mean
    # the same numbers); integer buffers (counters, indices) must stay integers.
    wrong = [
        (k, str(raw.tensors[k].dtype).replace("torch.", ""), str(v.dtype).replace("torch.", ""))
        for k, v in expected.items()
        if v.is_floating_point() != raw.tensors[k].is_floating_point()
    ]
    if wrong:
        key, got, want = wrong[0]
        raise UserInputError(
            f"{raw.path}: tensor {key!r} is {got} where the model holds {want}"
            f"{f' (and {len(wrong) - 1} more tensors)' if len(wrong) > 1 else ''}; weights must be floating point "
            "(float32, bfloat16 or float16): re-save the checkpoint with its original dtypes"
        )


def check_finite_weights(path: str | Path, tensors: Mapping[str, torch.Tensor]) -> None:
    """Every floating weight is finite: a NaN or inf weight is damage, refused before any output is planned."""
    for key in sorted(tensors):
        t = tensors[key]
        if t.is_floating_point() and t.numel() and not bool(torch.isfinite(t).all()):
            bad = int((~torch.isfinite(t)).sum())
            raise UserInputError(
                f"{path}: weight {key!r} holds {bad} NaN or inf value{'s' if bad > 1 else ''} of {t.numel()}; "
                "the checkpoint is damaged (or diverged in training): use an earlier or intact copy"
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
    check_finite_weights(path, state)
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
    """Write ``config.json`` + ``model.safetensors`` into folder ``out`` (each file atomically).

    A folder this call creates is removed again when writing fails (a full disk).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserInputError(f"output {out} exists and is not a folder; give a folder path for the checkpoint")
    check = key_diff(tensor_shapes(build_on_meta(cfg).state_dict()), tensor_shapes(tensors))
    if not check.ok:
        raise UserInputError(f"refusing to write a checkpoint that does not match its config: {check.summary()}")
    with new_folder(out):
        _write_toolkit_files(out, cfg, tensors, normalization, released)
    return out


def _write_toolkit_files(out: Path, cfg: Any, tensors: Mapping[str, torch.Tensor],
                         normalization: Any, released: Mapping[str, Any] | None) -> None:  # fmt: skip
    from safetensors.torch import save_file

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


