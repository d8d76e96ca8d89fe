"""The in-memory representation table that every diagnostic reads.

A table is a flat list of clean frames (one row each) with their representations,
plus optional perturbed views of some rows. Both input paths (a feature file and the
toolkit's export directory) produce one :class:`RepresentationTable`, validated once
by :func:`validate_table`, so the metrics never re-check file-level invariants.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import torch

from copper_probe.errors import UserInputError

# Representation names a table may hold (PROTOCOL.md section 1).
REP_NAMES: tuple[str, ...] = ("z", "v", "f", "f_k")
# Representations that are mean-pooled over their token axis before the metrics
# (PROTOCOL.md section 1); every other one is flattened token-major.
POOLED_REPS: frozenset[str] = frozenset({"v", "f"})


@dataclasses.dataclass(frozen=True)
class PerturbedViews:
    """Perturbed views of some clean rows.

    Attributes:
        reps: representation name -> float tensor [M, ...] (same trailing shape as
            the clean representation of that name).
        row: int64 [M], index of the clean row each view perturbs.
        kind: int64 [M], 0-based index into ``names`` ("clean" is not a kind).
        names: the perturbation names, in kind order.
    """

    reps: Mapping[str, torch.Tensor]
    row: torch.Tensor
    kind: torch.Tensor
    names: tuple[str, ...]

    @property
    def count(self) -> int:
        return int(self.row.shape[0])


@dataclasses.dataclass(frozen=True)
class RepresentationTable:
    """Clean frames and their representations.

    Attributes:
        reps: representation name -> float tensor [N, ...].
        episode: int64 [N] episode id of each row.
        frame: int64 [N] frame id of each row (distinct within an episode).
        task: int64 [N] non-negative task id of each row, or None when unknown.
        action: float [N, H, A] action chunk starting at each row's frame, or None.
        variant: the checkpoint variant these came from, or None.
        perturbed: perturbed views of some rows, or None.
        source: provenance of the input (path, hash, format, ...), JSON-able.
    """

    reps: Mapping[str, torch.Tensor]
    episode: torch.Tensor
    frame: torch.Tensor
    task: torch.Tensor | None = None
    action: torch.Tensor | None = None
    variant: str | None = None
    perturbed: PerturbedViews | None = None
    source: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def num_rows(self) -> int:
        return int(self.episode.shape[0])

    def episodes(self) -> list[int]:
        """Sorted distinct episode ids."""
        return sorted(set(self.episode.tolist()))

    def require_rep(self, name: str) -> torch.Tensor:
        """The clean representation ``name``; a clear error if the table lacks it."""
        if name not in self.reps:
            have = ", ".join(sorted(self.reps)) or "none"
            raise UserInputError(
                f"representation '{name}' is not in {self.source.get('path', 'the input')} "
                f"(it holds: {have}); pass --rep with one of those"
            )
        return self.reps[name]

    def require_perturbed(self, name: str) -> PerturbedViews:
        """The perturbed views, checking that they include representation ``name``."""
        path = self.source.get("path", "the input")
        if self.perturbed is None or self.perturbed.count == 0:
            raise UserInputError(
                f"{path} has no perturbed rows (keys perturbed.{name}, perturbed.row, "
                "perturbed.kind, perturbed.names); extract with perturbations or add them"
            )
        if name not in self.perturbed.reps:
            have = ", ".join(sorted(self.perturbed.reps))
            raise UserInputError(
                f"{path} has perturbed views of {have} but not of '{name}'; "
                f"add perturbed.{name} or choose --rep {have}"
            )
        return self.perturbed


def _check_finite(name: str, x: torch.Tensor, path: str) -> None:
    if x.is_floating_point() and not bool(torch.isfinite(x).all()):
        bad = (~torch.isfinite(x)).reshape(x.shape[0], -1).any(dim=1).nonzero()[0, 0].item()
        raise UserInputError(
            f"{path}: '{name}' has NaN or inf values (first at row {bad}); "
            "fix the values upstream, the metrics never skip them"
        )


def _check_int(name: str, x: torch.Tensor, n: int, path: str) -> None:
    if x.is_floating_point() or x.is_complex() or x.dtype == torch.bool:
        raise UserInputError(f"{path}: '{name}' must be an integer array, got {x.dtype}; store it as int64")
    if x.ndim != 1 or x.shape[0] != n:
        raise UserInputError(
            f"{path}: '{name}' must have shape [{n}] (one per row), got {list(x.shape)}"
        )


def check_row_counts(path: str, shapes: Mapping[str, tuple[int, ...]]) -> None:
    """Every per-row key (episode, frame, task, action, z, v, f, f_k) has the same first dimension.

    Takes shapes only, so a reader can check what a file declares before it reads the data.
    """
    order = ("episode", "frame", *REP_NAMES, "task", "action")
    lengths = {k: (shapes[k][0] if shapes[k] else 0) for k in order if k in shapes}
    if len(set(lengths.values())) > 1:
        listing = ", ".join(f"{k} {v}" for k, v in lengths.items())
        raise UserInputError(
            f"{path}: mismatched lengths ({listing} rows); every per-row key needs the same first dimension N"
        )


def validate_table(table: RepresentationTable) -> RepresentationTable:
    """Check every file-level invariant of PROTOCOL.md section 8; return the table.

    Raises:
        UserInputError: on any violation, with a one-line message.
    """
    path = str(table.source.get("path", "input"))
    if not table.reps:
        raise UserInputError(f"{path}: no representation found; expected at least one of z, v")
    shapes = {"episode": tuple(table.episode.shape), "frame": tuple(table.frame.shape)}
    shapes.update({k: tuple(v.shape) for k, v in table.reps.items()})
    if table.task is not None:
        shapes["task"] = tuple(table.task.shape)
    if table.action is not None:
        shapes["action"] = tuple(table.action.shape)
    check_row_counts(path, shapes)
    n = table.num_rows
    _check_int("episode", table.episode, n, path)
    _check_int("frame", table.frame, n, path)
    if n == 0:
        raise UserInputError(f"{path}: the table has no rows")
    for name, x in table.reps.items():
        if not x.is_floating_point():
            raise UserInputError(f"{path}: '{name}' must be a float array, got {x.dtype}")
        if x.ndim < 2 or x.shape[0] != n:
            raise UserInputError(
                f"{path}: '{name}' must have shape [{n}, ...] to match 'episode', got {list(x.shape)}"
            )
        _check_finite(name, x, path)
    if table.task is not None:
        _check_int("task", table.task, n, path)
        if bool((table.task < 0).any()):
            raise UserInputError(f"{path}: 'task' has negative ids; task ids must be >= 0 for every row")
    if table.action is not None:
        if table.action.ndim != 3 or table.action.shape[0] != n:
            raise UserInputError(
                f"{path}: 'action' must have shape [{n}, H, A] (the chunk at each row), "
                f"got {list(table.action.shape)}"
            )
        _check_finite("action", table.action, path)
    pairs = torch.stack([table.episode, table.frame], dim=1)  # (N, 2)
    uniq, counts = torch.unique(pairs, dim=0, return_counts=True)
    if bool((counts > 1).any()):
        ep, fr = uniq[counts > 1][0].tolist()
        raise UserInputError(
            f"{path}: duplicate row for episode {ep} frame {fr}; each (episode, frame) must appear once"
        )
    p = table.perturbed
    if p is not None:
        m = p.count
        _check_int("perturbed.row", p.row, m, path)
        _check_int("perturbed.kind", p.kind, m, path)
        if m and (int(p.row.min()) < 0 or int(p.row.max()) >= n):
            bad = int(p.row[(p.row < 0) | (p.row >= n)][0])
            raise UserInputError(
                f"{path}: perturbed.row holds {bad}, which points at no clean row (valid: 0..{n - 1})"
            )
        if m and (int(p.kind.min()) < 0 or int(p.kind.max()) >= len(p.names)):
            bad = int(p.kind[(p.kind < 0) | (p.kind >= len(p.names))][0])
            raise UserInputError(
                f"{path}: perturbed.kind holds {bad}, an unknown kind: perturbed.names has "
                f"{len(p.names)} names ({', '.join(p.names) or 'none'}); kinds are 0-based"
            )
        if len(set(p.names)) != len(p.names) or any(not s or "," in s for s in p.names):
            raise UserInputError(
                f"{path}: perturbed.names must be distinct non-empty names without commas, got {list(p.names)}"
            )
        if "clean" in p.names:
            raise UserInputError(f"{path}: 'clean' is not a perturbation kind; remove it from perturbed.names")
        if not p.reps:
            raise UserInputError(f"{path}: perturbed rows carry no representation (expected perturbed.z and/or perturbed.v)")
        for name, x in p.reps.items():
            if name not in table.reps:
                raise UserInputError(f"{path}: perturbed.{name} has no clean '{name}' to pair with")
            if x.shape[0] != m or x.shape[1:] != table.reps[name].shape[1:]:
                raise UserInputError(
                    f"{path}: perturbed.{name} must have shape [{m}, "
                    f"{', '.join(map(str, table.reps[name].shape[1:]))}], got {list(x.shape)}"
                )
            _check_finite(f"perturbed.{name}", x, path)
        pair = p.row * len(p.names) + p.kind
        if torch.unique(pair).numel() != m:
            raise UserInputError(f"{path}: a clean row has two perturbed views of the same kind; keep one")
    return table


def flatten_rep(name: str, x: torch.Tensor) -> torch.Tensor:
    """Flatten a representation for the metrics (PROTOCOL.md section 1).

    Args:
        name: the representation's name; ``v`` and ``f`` are mean-pooled over their
            token axis, every other one is flattened token-major.
        x: float [N, ...].

    Returns:
        float [N, D].
    """
    if name in POOLED_REPS and x.ndim >= 3:
        x = x.mean(dim=1)  # (N, L, d) -> (N, d)
    return x.reshape(x.shape[0], -1)


def rep_tokens(name: str, x: torch.Tensor) -> torch.Tensor:
    """A representation as tokens of channels: float [N, T, d] (channel space).

    A [N, D] representation is one token of D channels (PROTOCOL.md section 5).
    """
    if x.ndim == 2:
        return x.unsqueeze(1)  # (N, D) -> (N, 1, D)
    return x.reshape(x.shape[0], -1, x.shape[-1])  # (N, ..., d) -> (N, T, d)

