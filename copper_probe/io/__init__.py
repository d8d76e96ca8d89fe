"""Representation files: the flat feature file and the toolkit's export directory."""

from __future__ import annotations

import os
from pathlib import Path

from copper_probe.errors import UserInputError
from copper_probe.io.export import (
    ExportWriter,
    is_export_dir,
    load_export,
    write_export,
)
from copper_probe.io.features import load_feature_file, save_feature_file
from copper_probe.io.table import (
    PerturbedViews,
    RepresentationTable,
    flatten_rep,
    rep_tokens,
    validate_table,
)


def load_representations(path: str | os.PathLike[str]) -> RepresentationTable:
    """Open a feature file (.npz / .safetensors) or an export directory.

    Raises:
        UserInputError: the path is neither, or its content is invalid.
    """
    p = Path(path)
    if p.is_dir():
        if not is_export_dir(p):
            raise UserInputError(
                f"{p} is a directory but not an export (no manifest.json or shards/); "
                "pass an export directory or a .npz/.safetensors feature file"
            )
        return load_export(p)
    if not p.exists():
        raise UserInputError(f"{p} does not exist; pass a .npz/.safetensors feature file or an export directory")
    return load_feature_file(p)


__all__ = [
    "ExportWriter",
    "PerturbedViews",
    "RepresentationTable",
    "flatten_rep",
    "load_export",
    "load_feature_file",
    "load_representations",
    "rep_tokens",
    "save_feature_file",
    "validate_table",
    "write_export",
]
