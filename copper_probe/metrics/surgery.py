"""Subspace surgery on z (PROTOCOL.md section 5, "Bases for surgery").

The bases file is an npz with ``mean`` [d] and ``nuisance_basis``,
``temporal_basis``, ``random_basis`` [d, R] (orthonormal columns): the layout the
released Copper-Policy evaluation code reads. Surgery removes the leading ``rank``
directions of one basis on the channel axis, z − ((z − mean) U) Uᵀ.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from copper_probe._atomic import atomic_path
from copper_probe.errors import UserInputError
from copper_probe.io.features import _read_npz, _write_npz, file_sha256
from copper_probe.metrics.subspace import project_out

SURGERY_MODES = ("nuisance", "temporal", "random")
BASIS_KEYS = ("mean", "nuisance_basis", "temporal_basis", "random_basis")


def save_bases(bases: Mapping[str, torch.Tensor], path: str | os.PathLike[str], rep: str = "z") -> dict[str, Any]:
    """Write the four arrays atomically; returns a JSON-able record (path, hash, shapes)."""
    p = Path(path)
    try:
        with atomic_path(p) as tmp:
            _write_npz(tmp, {k: bases[k].numpy().astype(np.float32) for k in BASIS_KEYS})
    except OSError as exc:
        raise UserInputError(f"cannot write {p}: {exc.strerror}; choose a writable --export-bases path") from exc
    return {
        "path": str(p),
        "sha256": file_sha256(p),
        "rep": rep,
        "dim": int(bases["mean"].shape[0]),
        "rank": int(bases["nuisance_basis"].shape[1]),
        "fitted_on": "every episode of the input",
    }


def load_bases(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    """Read and check a bases file (float64 tensors)."""
    p = Path(path)
    if not p.is_file():
        raise UserInputError(f"surgery bases {p} do not exist; write them with copper-probe geometry --export-bases {p}")
    arrays, _ = _read_npz(p)
    missing = [k for k in BASIS_KEYS if k not in arrays]
    if missing:
        raise UserInputError(f"{p}: missing {', '.join(missing)}; expected {', '.join(BASIS_KEYS)} (geometry --export-bases writes them)")
    out = {k: torch.from_numpy(np.asarray(arrays[k], dtype=np.float64)) for k in BASIS_KEYS}
    d = out["mean"].shape[0] if out["mean"].ndim == 1 else -1
    for k in BASIS_KEYS[1:]:
        u = out[k]
        if d < 0 or u.ndim != 2 or u.shape[0] != d:
            raise UserInputError(f"{p}: '{k}' must be [d, R] with d = len(mean) = {d}, got {list(u.shape)}")
        gram = u.T @ u
        if not torch.allclose(gram, torch.eye(u.shape[1], dtype=torch.float64), atol=1e-4):
            raise UserInputError(f"{p}: '{k}' does not have orthonormal columns; refit it with geometry --export-bases")
    return out


def apply_surgery(z: torch.Tensor, bases: Mapping[str, torch.Tensor], mode: str, rank: int) -> torch.Tensor:
    """Project the leading ``rank`` directions of the ``mode`` basis out of z [..., d]."""
    if mode not in SURGERY_MODES:
        raise UserInputError.setting("surgery", "surgery_mode", mode, f"one of {', '.join(SURGERY_MODES)}")
    basis = bases[f"{mode}_basis"]
    if not 1 <= rank <= basis.shape[1]:
        raise UserInputError.setting("surgery", "surgery_rank", rank, f"an integer in 1..{basis.shape[1]} (the bases' rank)")
    return project_out(z, bases["mean"], basis[:, :rank])
