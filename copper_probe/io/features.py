"""The flat feature file: one ``.npz`` or ``.safetensors`` any framework can write.

Keys (README "Feature files" documents them for users):

================  ==============  ==============================================
key               dtype, shape    meaning
================  ==============  ==============================================
z, v, f, f_k      float [N, ...]  representations of the clean rows (at least
                                  one of z, v); [N, K, d] keeps the token axis
episode           int [N]         episode id
frame             int [N]         frame id, distinct within an episode
task              int [N]         optional, non-negative task id
action            float [N, H, A] optional, the action chunk starting at the frame
variant           string          optional (npz: 0-d string array; safetensors:
                                  metadata ``variant``)
perturbed.<rep>   float [M, ...]  optional perturbed views of some rows
perturbed.row     int [M]         clean row each view perturbs
perturbed.kind    int [M]         0-based index into perturbed.names
perturbed.names   strings         npz: string array; safetensors: metadata
                                  ``perturbed.names``, comma-separated
extra.*           anything        ignored by the toolkit
================  ==============  ==============================================

Loading never executes code: npz is read with ``allow_pickle=False`` and
safetensors holds raw tensors only.
"""

from __future__ import annotations

import hashlib
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from copper_probe._atomic import atomic_path
from copper_probe.errors import UserInputError
from copper_probe.io.safetensors_io import save_safetensors
from copper_probe.io.table import (
    REP_NAMES,
    PerturbedViews,
    RepresentationTable,
    validate_table,
)

FEATURE_SUFFIXES: tuple[str, ...] = (".npz", ".safetensors")
_ROW_KEYS = ("episode", "frame", "task", "action")
_PERTURBED_FIELDS = ("row", "kind", "names")
_KNOWN = frozenset(REP_NAMES) | frozenset(_ROW_KEYS) | {"variant"} | {
    f"perturbed.{k}" for k in (*REP_NAMES, *_PERTURBED_FIELDS)
}


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_npz(path: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays: dict[str, np.ndarray] = {}
            for key in npz.files:
                try:
                    arrays[key] = npz[key]
                except ValueError as exc:
                    raise UserInputError(
                        f"{path}: key '{key}' is an object array that needs pickle, which is never "
                        "loaded; store it as a numeric or fixed-width string array"
                    ) from exc
    except UserInputError:
        raise
    except ValueError as exc:
        if "pickle" in str(exc):
            raise UserInputError(
                f"{path} is a pickle, not an npz archive; pickles are never loaded "
                "(they can run code): save with numpy.savez or safetensors"
            ) from exc
        raise UserInputError(f"{path} is not a readable npz archive ({exc}); rewrite it with numpy.savez") from exc
    except (zipfile.BadZipFile, EOFError, OSError) as exc:
        raise UserInputError(
            f"{path} is not a readable npz archive (truncated or corrupt: {exc}); rewrite it with numpy.savez"
        ) from exc
    meta: dict[str, str] = {}
    for key in ("variant", "perturbed.names"):
        if key in arrays:
            value = arrays.pop(key)
            if value.dtype.kind not in "US":
                raise UserInputError(f"{path}: '{key}' must be a string array, got dtype {value.dtype}")
            meta[key] = str(value) if value.ndim == 0 else ",".join(str(s) for s in value.reshape(-1))
    return arrays, meta


def _read_safetensors(path: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="np") as fh:
            meta = dict(fh.metadata() or {})
            arrays = {key: fh.get_tensor(key) for key in fh.keys()}
    except (SafetensorError, OSError, ValueError, TypeError) as exc:
        raise UserInputError(
            f"{path} is not a readable safetensors file (truncated or corrupt: {exc}); "
            "rewrite it with safetensors.numpy.save_file or safetensors.torch.save_file"
        ) from exc
    return arrays, meta


def _to_tensor(path: Path, key: str, a: np.ndarray) -> torch.Tensor:
    if a.dtype.kind in "fc":
        if a.dtype.kind == "c":
            raise UserInputError(f"{path}: '{key}' is complex; store real floats")
        # float16/bfloat16 inputs are widened: metrics accumulate in float32 or better.
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64 if a.dtype == np.float64 else np.float32))
    if a.dtype.kind in "iu":
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.int64))
    if a.dtype.kind == "b":
        return torch.from_numpy(np.ascontiguousarray(a))
    raise UserInputError(f"{path}: '{key}' has unsupported dtype {a.dtype}; store numbers")


def table_from_arrays(
    arrays: Mapping[str, np.ndarray], meta: Mapping[str, str], source: dict[str, Any]
) -> RepresentationTable:
    """Build and validate a table from the feature-file keys (see module docstring)."""
    path = Path(source.get("path", "input"))
    arrays = {k: v for k, v in arrays.items() if not k.startswith("extra.")}
    unknown = sorted(set(arrays) - _KNOWN)
    if unknown:
        raise UserInputError(
            f"{path}: unknown keys {', '.join(unknown)}; expected z/v/f/f_k, episode, frame, "
            "task, action, perturbed.<rep|row|kind|names> (prefix other data with 'extra.')"
        )
    missing = [k for k in ("episode", "frame") if k not in arrays]
    if missing:
        raise UserInputError(
            f"{path}: missing key(s) {', '.join(missing)}; a feature file needs episode [N] and frame [N] "
            f"beside z and/or v (found: {', '.join(sorted(arrays)) or 'nothing'})"
        )
    t = {k: _to_tensor(path, k, a) for k, a in arrays.items()}
    reps = {k: t[k] for k in REP_NAMES if k in t}
    if not reps:
        raise UserInputError(
            f"{path}: no representation found; expected at least one of z, v "
            f"(found: {', '.join(sorted(arrays))})"
        )
    p_reps = {k: t[f"perturbed.{k}"] for k in REP_NAMES if f"perturbed.{k}" in t}
    p_fields = [k for k in ("perturbed.row", "perturbed.kind") if k in t]
    perturbed = None
    if p_reps or p_fields or "perturbed.names" in meta:
        need = [k for k in ("perturbed.row", "perturbed.kind") if k not in t]
        if "perturbed.names" not in meta:
            need.append("perturbed.names")
        if need:
            raise UserInputError(
                f"{path}: perturbed views need {', '.join(need)} as well; "
                "give perturbed.<rep>, perturbed.row, perturbed.kind and perturbed.names together"
            )
        names = tuple(s.strip() for s in meta["perturbed.names"].split(",")) if meta["perturbed.names"] else ()
        perturbed = PerturbedViews(reps=p_reps, row=t["perturbed.row"], kind=t["perturbed.kind"], names=names)
    table = RepresentationTable(
        reps=reps,
        episode=t["episode"],
        frame=t["frame"],
        task=t.get("task"),
        action=t.get("action"),
        variant=meta.get("variant") or None,
        perturbed=perturbed,
        source=source,
    )
    return validate_table(table)


def load_feature_file(path: str | os.PathLike[str]) -> RepresentationTable:
    """Read a feature file (``.npz`` or ``.safetensors``) into a validated table.

    Raises:
        UserInputError: missing or unreadable file, wrong keys, bad values.
    """
    p = Path(path)
    if not p.is_file():
        raise UserInputError(
            f"feature file {p} does not exist; pass an existing .npz/.safetensors file or an export directory"
        )
    if p.suffix == ".npz":
        arrays, meta = _read_npz(p)
        fmt = "npz"
    elif p.suffix == ".safetensors":
        arrays, meta = _read_safetensors(p)
        fmt = "safetensors"
    else:
        raise UserInputError(
            f"{p}: unknown file type '{p.suffix}'; expected a .npz or .safetensors feature file or an export directory"
        )
    source = {"path": str(p), "format": f"feature-file/{fmt}", "sha256": file_sha256(p)}
    return table_from_arrays(arrays, meta, source)


def table_to_arrays(table: RepresentationTable) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """The feature-file arrays and string metadata of a table (inverse of table_from_arrays)."""
    arrays: dict[str, np.ndarray] = {k: v.numpy() for k, v in table.reps.items()}
    arrays["episode"] = table.episode.numpy()
    arrays["frame"] = table.frame.numpy()
    if table.task is not None:
        arrays["task"] = table.task.numpy()
    if table.action is not None:
        arrays["action"] = table.action.numpy()
    meta: dict[str, str] = {}
    if table.variant:
        meta["variant"] = table.variant
    if table.perturbed is not None:
        p = table.perturbed
        for k, v in p.reps.items():
            arrays[f"perturbed.{k}"] = v.numpy()
        arrays["perturbed.row"] = p.row.numpy()
        arrays["perturbed.kind"] = p.kind.numpy()
        meta["perturbed.names"] = ",".join(p.names)
    return arrays, meta


def _write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """An uncompressed npz with fixed entry timestamps, so equal arrays give equal bytes."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)


def save_feature_file(table: RepresentationTable, path: str | os.PathLike[str]) -> Path:
    """Write a table as a feature file, atomically; the suffix picks the format."""
    p = Path(path)
    arrays, meta = table_to_arrays(table)
    if p.suffix == ".safetensors":
        save_safetensors(arrays, p, meta or None)
    elif p.suffix == ".npz":
        out = dict(arrays)
        if "variant" in meta:
            out["variant"] = np.array(meta["variant"])
        if "perturbed.names" in meta:
            out["perturbed.names"] = np.array(table.perturbed.names if table.perturbed else [], dtype=str)
        with atomic_path(p) as tmp:
            _write_npz(tmp, out)
    else:
        raise UserInputError(f"{p}: a feature file must end in .npz or .safetensors")
    return p
