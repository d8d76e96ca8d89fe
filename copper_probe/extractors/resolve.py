"""What a diagnostic's input is: a feature file, an export directory, or a checkpoint.

A checkpoint is extracted, or a matching export is reused: the one given with
``--export-dir``, or the cached one of the checkpoint's content hash and the
extraction settings (``copper_probe.extractors.cache``). Without ``--dataset`` the
dataset the checkpoint's config records is used, else its only cached export;
otherwise the error says exactly what to pass.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from copper_probe.errors import UserInputError
from copper_probe.extractors.cache import cached_checkpoint_hash, cached_exports
from copper_probe.extractors.copper import extract_checkpoint
from copper_probe.io.export import load_export
from copper_probe.io.table import RepresentationTable
from copper_probe.models.checkpoint import CONFIG_FILE, WEIGHTS_FILE, read_checkpoint

logger = logging.getLogger(__name__)

CHECKPOINT_SUFFIXES = (".pt", ".pth")
# Config keys of a released payload that may name its training dataset.
_DATASET_KEYS = ("dataset_path", "dataset", "data_root")


def is_checkpoint(path: str | os.PathLike[str]) -> bool:
    """A toolkit checkpoint folder (config.json + model.safetensors) or a torch ``.pt`` file."""

    p = Path(path)
    if p.is_dir():
        return (p / CONFIG_FILE).is_file() and (p / WEIGHTS_FILE).is_file()
    return p.is_file() and p.suffix in CHECKPOINT_SUFFIXES


def recorded_datasets(checkpoint: str | os.PathLike[str]) -> list[str]:
    """Dataset roots the checkpoint's config names and that exist here (may be empty)."""

    raw = read_checkpoint(checkpoint)
    merged = {**raw.model_config, **raw.config_overrides}
    if raw.config is not None and raw.config.dataset_path:
        merged.setdefault("dataset_path", raw.config.dataset_path)
    found = []
    for key in _DATASET_KEYS:
        value = merged.get(key)
        values = value if isinstance(value, (list, tuple)) else [value]
        found += [str(v) for v in values if isinstance(v, str) and v and (Path(v) / "meta" / "info.json").is_file()]
    return found


def checkpoint_representations(checkpoint: str | os.PathLike[str], datasets: Sequence[str] | None,
                               export_dir: str | os.PathLike[str] | None, opts: Any) -> RepresentationTable:  # fmt: skip
    """The table of a checkpoint on datasets: extracted now, or read from a matching export.

    Without ``datasets`` the export named by ``export_dir`` or the one cached export of
    this checkpoint is used, else the dataset recorded in the checkpoint is extracted.

    Raises:
        UserInputError: no dataset known, several cached exports to choose from, or
            any extraction error.
    """

    content = cached_checkpoint_hash(checkpoint, opts.preset)
    if not datasets:
        # Without --dataset: an export named or cached for this checkpoint, else the
        # dataset the checkpoint records (extracted now), else say what to pass.
        if export_dir is not None and (Path(export_dir) / "manifest.json").is_file():
            return _matching(load_export(export_dir), content, export_dir)
        cached = cached_exports(content)
        if len(cached) == 1:
            logger.info("using the cached export %s of %s", cached[0], checkpoint)
            return _matching(load_export(cached[0]), content, cached[0])
        if len(cached) > 1:
            raise UserInputError(
                f"{checkpoint} has {len(cached)} cached exports ({', '.join(p.name for p in cached)}); pass "
                "--dataset DS (and the extraction options) or --export-dir with the one to use"
            )
        datasets = recorded_datasets(checkpoint)
        if not datasets:
            raise UserInputError(
                f"{checkpoint} records no dataset and has no cached export; pass --dataset DS (a LeRobot dataset "
                "root, repeat for several) or --export-dir EXPORT"
            )
        logger.info("extracting on the dataset %s recorded in %s", ", ".join(datasets), checkpoint)
    summary = extract_checkpoint(checkpoint, datasets, export_dir, opts, content_hash=content)
    return _matching(load_export(summary["out"]), content, summary["out"])


def _matching(table: RepresentationTable, content: str, where: Any) -> RepresentationTable:
    made_by = (table.source.get("provenance", {}).get("checkpoint") or {}).get("content_hash")
    if made_by != content:
        raise UserInputError(
            f"{where} was extracted from checkpoint {made_by}, not this one ({content}); "
            "pass another --export-dir or none"
        )
    return table
