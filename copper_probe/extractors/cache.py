"""On-disk caches of extraction: checkpoint content hashes and exports by checkpoint.

The content hash of a checkpoint covers its config and every tensor (not the file's
bytes, so ``convert`` keeps it), which means reading 4 GB; it is cached under the
checkpoint's absolute path and the size and modification time of its files, and
recomputed when any of them changes.

Exports made for the metric commands live under ``<cache>/exports/<hash>-<fp>/``
where ``<hash>`` is a prefix of the checkpoint's content hash and ``<fp>`` the
extraction fingerprint; ``<cache>`` is ``$COPPER_PROBE_CACHE`` or
``~/.cache/copper-probe``.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

from copper_probe._atomic import atomic_write_text
from copper_probe.models.checkpoint import checkpoint_hash

logger = logging.getLogger(__name__)

HASH_INDEX = "checkpoint_hashes.json"


def cache_root() -> Path:
    """``$COPPER_PROBE_CACHE`` or ``~/.cache/copper-probe``."""
    env = os.environ.get("COPPER_PROBE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "copper-probe"


def _stamp(path: Path) -> list[Any]:
    files = sorted(p for p in path.iterdir() if p.is_file()) if path.is_dir() else [path]
    return [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in files]


def _read_index(file: Path) -> dict[str, Any]:
    try:
        data = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return {}
    return data if isinstance(data, dict) else {}


def cached_checkpoint_hash(path: str | os.PathLike[str], preset: str | None = None) -> str:
    """The checkpoint's content hash, from the cache when its files are unchanged."""

    p = Path(path).absolute()
    key = json.dumps([str(p), preset])
    index_file = cache_root() / HASH_INDEX
    index = _read_index(index_file)
    stamp = _stamp(p)
    hit = index.get(key)
    if isinstance(hit, dict) and hit.get("stamp") == stamp:
        return str(hit["hash"])
    value = checkpoint_hash(p, preset)
    index[key] = {"stamp": stamp, "hash": value}
    try:
        atomic_write_text(index_file, json.dumps(index, indent=1, sort_keys=True) + "\n")
    except OSError as exc:
        logger.warning("could not update the hash cache %s: %s", index_file, exc)
    return value


def export_cache_dir(content_hash: str, fingerprint: str) -> Path:
    """Where the export of a checkpoint (content hash) with one extraction fingerprint lives."""
    short = content_hash.split(":", 1)[-1][:16]
    return cache_root() / "exports" / f"{short}-{fingerprint}"


def cached_exports(content_hash: str) -> list[Path]:
    """Complete cached exports of a checkpoint, sorted by path."""
    short = content_hash.split(":", 1)[-1][:16]
    folder = cache_root() / "exports"
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.glob(f"{short}-*") if (p / "manifest.json").is_file())
