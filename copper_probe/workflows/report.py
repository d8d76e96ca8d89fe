"""``copper-probe report``: the comparison report, with patch masking rerun from each export's checkpoint.

:func:`copper_probe.reports.report.build_report` renders the comparison of the
exports; patch masking needs each export's checkpoint run again on masked frames,
which is extraction, so it is planned here (:func:`masking_job`) and handed to the
report as a runner.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from copper_probe.diagnostics.base import provenance_of
from copper_probe.diagnostics.masking import mask_patches_document
from copper_probe.errors import UserInputError
from copper_probe.extractors.cache import cached_checkpoint_hash
from copper_probe.extractors.masking import MaskingConfig
from copper_probe.extractors.sampling import SamplingConfig
from copper_probe.io.table import RepresentationTable
from copper_probe.models.shipped import local_path
from copper_probe.reports.report import ReportConfig, build_report


# ---------------------------------------------------------------------- patch masking
def masking_job(label: str, table: RepresentationTable, base: Any) -> tuple[Path, list[str], Any]:
    """(checkpoint, dataset roots, MaskingConfig) that repeat an export's extraction for patch masking.

    Raises:
        UserInputError: the input records no checkpoint or datasets, or the checkpoint is gone or changed.
    """

    prov = provenance_of(table)
    ck = prov.get("checkpoint") if isinstance(prov.get("checkpoint"), Mapping) else None
    where = table.source.get("path", label)
    if not ck or not ck.get("path"):
        raise UserInputError(
            f"--patch-masking runs each input's checkpoint, but {where} records none (a feature file or a foreign "
            "export); pass exports written by 'copper-probe extract' or drop --patch-masking"
        )

    path = local_path(str(ck["path"]))
    if not path.exists():
        raise UserInputError(
            f"{where} was extracted from {path}, which is not here; put the checkpoint back or drop --patch-masking"
        )
    recorded = ck.get("content_hash")
    if recorded and cached_checkpoint_hash(path) != recorded:
        raise UserInputError(
            f"the checkpoint {path} has changed since {where} was extracted (content hash differs from the recorded "
            f"{str(recorded)[:23]}…); extract again or drop --patch-masking"
        )
    datasets = [str(d.get("path")) for d in prov.get("dataset") or [] if isinstance(d, Mapping) and d.get("path")]
    ext = prov.get("extraction") if isinstance(prov.get("extraction"), Mapping) else {}
    if not datasets or not ext.get("sampling"):
        raise UserInputError(f"{where} records no datasets or sampling in its provenance; extract it again")
    samp = dict(ext["sampling"])
    samp["tasks"] = tuple(samp["tasks"]) if samp.get("tasks") is not None else None
    world = ext.get("world_encoder") or {}
    text = ext.get("text") or {}
    cameras = ext.get("cameras") or [None]
    cfg = dataclasses.replace(
        base,
        sampling=SamplingConfig(**samp),
        resize=str(ext.get("resize") or "direct"),
        cameras=tuple(cameras[0]) if cameras[0] else None,
        dtype=ext.get("dtype") or base.dtype,
        world_encoder=str(world.get("path")) if world.get("kind") == "vjepa2_1" and world.get("path") else
        ("pixels" if world.get("kind") == "pixels" else base.world_encoder),
        text_embeddings=str(local_path(str(text["path"]))) if text.get("source") == "precomputed" and text.get("path")
        else None,
        text_encoder=str(text["path"]) if text.get("source") == "umt5" and text.get("path") else None,
    )  # fmt: skip
    return path, datasets, cfg


def masking_section(variants: Sequence[Any], masks: Sequence[str] | None, device: str) -> dict[str, Any]:
    """The ``mask-patches`` document of every input's checkpoint, keyed by the report's labels.

    Raises:
        UserInputError: an input without a usable checkpoint, inputs of different datasets, bad masks.
    """

    base = MaskingConfig(device=device)
    jobs = [masking_job(v.label, v.table, base) for v in variants]
    roots = jobs[0][1]
    for v, (_, ds, _) in zip(variants, jobs, strict=True):
        if [str(Path(d).resolve()) for d in ds] != [str(Path(d).resolve()) for d in roots]:
            raise UserInputError(
                f"--patch-masking needs every input extracted from the same datasets; {v.label} names "
                f"{', '.join(ds)}, {variants[0].label} {', '.join(roots)}"
            )
    return mask_patches_document([j[0] for j in jobs], roots, base, masks=masks, names=[v.label for v in variants],
                                 configs=[j[2] for j in jobs])  # fmt: skip


def run_report(inputs: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str],
               cfg: ReportConfig = ReportConfig()) -> dict[str, Any]:  # fmt: skip
    """:func:`copper_probe.reports.report.build_report`, with patch masking when ``cfg.patch_masking``."""
    return build_report(inputs, out, cfg, patch_masking=masking_section)
