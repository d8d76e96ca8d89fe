"""A folder of training inputs written once and memory-mapped by every run that reads the same data.

``train --feature-cache DIR`` keeps the decoded uint8 camera views and the frozen world source's tokens
of a dataset's training episodes as ``.npy`` files under ``DIR``. The first run writes them (straight
into the files, so they never sit twice in memory); every later run on the same inputs maps them
copy-on-write instead of decoding the frames again. Runs on one machine then share one copy in the
operating system's page cache: two ``--hold-world`` runs on 400 episodes per task fit in 24 GB where two
private copies do not. The numbers are the ones the run would compute itself, so a run trains the same
weights with or without the cache.

Layout: one folder per entry, ``DIR/<kind>-<key>/``, with one ``.npy`` per tensor and ``entry.json``
(what the key was made from, and each tensor's shape and dtype). An entry is built in a temporary
folder and renamed into place when complete, so an interrupted run leaves no entry that a later run
could take for whole. The key is the SHA-256 of what determines the contents: the dataset's
fingerprint, the cameras and their sizes, the episodes, and for world tokens the source's record.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from copper_probe.errors import UserInputError

logger = logging.getLogger(__name__)

ENTRY_FILE = "entry.json"
FORMAT = "copper_probe.feature_cache"

_DTYPES = {torch.uint8: np.uint8, torch.float32: np.float32}


def entry_key(identity: dict[str, Any]) -> str:
    """Hex SHA-256 of an entry's identity (canonical JSON)."""
    return hashlib.sha256(json.dumps(identity, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


class FeatureCache:
    """The cache folder ``root`` (created on first use)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise UserInputError(f"--feature-cache {self.root}: expected a folder, found a file; name a folder")

    def entry_dir(self, kind: str, identity: dict[str, Any]) -> Path:
        return self.root / f"{kind}-{entry_key(identity)[:32]}"

    def open(self, kind: str, identity: dict[str, Any],
             shapes: dict[str, tuple[int | None, ...]]) -> dict[str, torch.Tensor] | None:  # fmt: skip
        """The entry's tensors (mapped copy-on-write), or None when no complete entry exists.

        ``shapes`` are the shapes the caller expects (None: any size along that axis); an entry that disagrees
        (its identity or its files) is refused with a message that names it, since it cannot have been written
        from these inputs.
        """
        folder = self.entry_dir(kind, identity)
        meta_path = folder / ENTRY_FILE
        if not meta_path.is_file():
            return None
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            recorded = {name: tuple(t["shape"]) for name, t in meta["tensors"].items()}
            same_identity = meta.get("format") == FORMAT and meta.get("identity") == json.loads(json.dumps(identity))
        except (ValueError, KeyError, TypeError) as exc:
            raise UserInputError(
                f"{meta_path}: not a feature cache entry ({exc}); delete {folder} to rebuild it"
            ) from None
        if not same_identity or not _fits(recorded, shapes):
            raise UserInputError(
                f"{folder}: holds tensors {recorded} for other inputs, expected {shapes}; delete the folder to rebuild it"
            )
        out = {}
        for name in shapes:
            path = folder / f"{name}.npy"
            try:
                arr = np.load(path, mmap_mode="c")
            except (OSError, ValueError) as exc:
                raise UserInputError(f"{path}: unreadable ({exc}); delete {folder} to rebuild it") from None
            if tuple(arr.shape) != recorded[name]:
                raise UserInputError(
                    f"{path}: shape {tuple(arr.shape)}, its entry says {recorded[name]}; delete {folder} to rebuild it"
                )
            out[name] = torch.from_numpy(arr)
        logger.info("feature cache: mapped %s", folder)
        return out

    def writer(self, kind: str, identity: dict[str, Any]) -> EntryWriter:
        return EntryWriter(self.entry_dir(kind, identity), identity)


def _fits(recorded: dict[str, tuple[int, ...]], expected: dict[str, tuple[int | None, ...]]) -> bool:
    if set(recorded) != set(expected):
        return False
    return all(len(recorded[k]) == len(v) and all(e is None or e == r for r, e in zip(recorded[k], v, strict=True))
               for k, v in expected.items())  # fmt: skip


class EntryWriter:
    """Tensors allocated in files of a temporary folder; :meth:`commit` renames the folder into place."""

    def __init__(self, folder: Path, identity: dict[str, Any]) -> None:
        self.folder = folder
        self.identity = json.loads(json.dumps(identity))
        self.tmp = folder.with_name(f"{folder.name}.tmp-{os.getpid()}")
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.tmp.mkdir(parents=True)
        self.arrays: dict[str, np.memmap] = {}

    def empty(self, name: str, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
        """An uninitialised tensor backed by the file ``name.npy``."""
        if dtype not in _DTYPES:
            raise ValueError(f"feature cache: dtype {dtype} is not cached (uint8 or float32)")
        arr = np.lib.format.open_memmap(
            self.tmp / f"{name}.npy",
            mode="w+",
            dtype=_DTYPES[dtype],
            shape=tuple(shape),
        )
        self.arrays[name] = arr
        return torch.from_numpy(arr)

    def commit(self) -> None:
        """Flush the files, write ``entry.json`` last and move the folder into place (atomic rename). If another run
        finished the same entry first, this one's copy is dropped: both hold the same numbers."""
        for arr in self.arrays.values():
            arr.flush()
        meta = {"format": FORMAT, "identity": self.identity,
                "tensors": {k: {"shape": list(a.shape), "dtype": str(a.dtype)} for k, a in self.arrays.items()}}  # fmt: skip
        (self.tmp / ENTRY_FILE).write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
        try:
            os.rename(self.tmp, self.folder)
        except OSError:
            if not (self.folder / ENTRY_FILE).is_file():
                raise
            shutil.rmtree(self.tmp, ignore_errors=True)  # mapped files stay readable until unmapped
            return
        logger.info("feature cache: wrote %s", self.folder)

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)
