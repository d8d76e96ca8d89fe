"""The report's measurements beyond the paper's tables: similarity, attention focus, patch masking.

* **Similarity** (on by default, ``ReportConfig.similarity``): linear CKA (plain and
  debiased) and the orthogonal Procrustes distance of each variant's z and v against
  the baseline's (:func:`copper_probe.metrics.similarity.table_similarity`, flat
  space), on the clean frames both hold: rows matched by (dataset, episode, frame),
  so exports of different episode sets are compared on their shared frames.
* **Attention focus** (whenever an input is an export with attention and masks are
  found): :func:`copper_probe.diagnostics.focus.focus_document` with its defaults (top 10%,
  the resized map), the masks from ``--masks DIR`` (one per dataset) or the
  ``masks/`` folder beside each dataset the export's provenance names. An input
  without attention or masks is named in the report's notes.
* **Patch masking** (only with ``--patch-masking``: it runs the checkpoints again):
  :func:`copper_probe.extractors.masking.mask_patches_document` on each export's
  checkpoint, datasets and sampling as its provenance records them (world encoder,
  text embeddings, cameras, resize and dtype too), so the frames are the export's
  sampled frames. The checkpoint must still be at the recorded path with the
  recorded content hash.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from copper_probe.data.masks import open_masks
from copper_probe.diagnostics.focus import FocusConfig, focus_document
from copper_probe.errors import UserInputError
from copper_probe.extractors.attention import (
    _datasets_from_provenance,
    load_attention_export,
)
from copper_probe.formatting import markdown_table, num
from copper_probe.io.table import RepresentationTable
from copper_probe.metrics.similarity import (
    SimilarityConfig,
    _dataset_names,
    frame_keys,
    table_similarity,
)

logger = logging.getLogger(__name__)

SIMILARITY_REPS = ("z", "v")
FOCUS_JSON = "focus.json"
MASKING_JSON = "masking.json"


# ---------------------------------------------------------------------- similarity
def shared_frame_tables(a: RepresentationTable, b: RepresentationTable
                        ) -> tuple[RepresentationTable, RepresentationTable]:  # fmt: skip
    """a and b cut to the clean frames both hold (matched as the similarity command matches them), in a's order."""

    by_name = _dataset_names(a) is not None and _dataset_names(b) is not None
    ka, kb = frame_keys(a, by_name), frame_keys(b, by_name)
    where_b = {k: i for i, k in enumerate(kb)}
    pairs = [(i, where_b[k]) for i, k in enumerate(ka) if k in where_b]
    rows_a = torch.tensor([p[0] for p in pairs], dtype=torch.int64)
    rows_b = torch.tensor([p[1] for p in pairs], dtype=torch.int64)
    return _rows(a, rows_a), _rows(b, rows_b)


def _rows(t: RepresentationTable, rows: torch.Tensor) -> RepresentationTable:
    if rows.numel() == t.num_rows and bool((rows == torch.arange(t.num_rows)).all()):
        return t
    return dataclasses.replace(
        t, reps={k: x[rows] for k, x in t.reps.items()}, episode=t.episode[rows], frame=t.frame[rows],
        task=None if t.task is None else t.task[rows], action=None if t.action is None else t.action[rows],
        perturbed=None,
    )  # fmt: skip


def similarity_section(variants: Sequence[Any], baseline: str, notes: list[str]) -> dict[str, Any] | None:
    """``comparison["similarity"]``: each variant's z and v against the baseline's on their shared frames.

    A representation one side lacks is skipped; one that cannot be compared (too few
    shared frames, a constant representation) is named in ``not_computed`` and the notes.
    """

    by_label = {v.label: v for v in variants}
    others = [v for v in variants if v.label != baseline]
    if not others:
        return None
    cfg = SimilarityConfig()
    base = by_label[baseline].table
    results: dict[str, dict[str, Any]] = {}
    failed: dict[str, dict[str, str]] = {}
    for v in others:
        reps = [r for r in SIMILARITY_REPS if r in v.table.reps and r in base.reps]
        if not reps:
            continue
        a, b = shared_frame_tables(v.table, base)
        for rep in reps:
            try:
                results.setdefault(v.label, {})[rep] = table_similarity(a, b, rep, cfg)
            except UserInputError as exc:
                failed.setdefault(v.label, {})[rep] = str(exc)
                notes.append(f"{v.label}: no similarity of {rep} to {baseline} ({exc})")
    return {
        "baseline": baseline,
        "settings": dataclasses.asdict(cfg),
        "readings": {
            "frames": "clean rows both inputs hold, matched by (dataset, episode, frame); perturbed views are not "
            "compared",
            "pooling": "z flattened token-major, v mean-pooled over its tokens (flat space)",
            "cka": "linear kernel, centred; cka_debiased: the unbiased HSIC estimator",
            "procrustes": "2 - 2 ||X^T Y||_* for centred X, Y scaled to unit Frobenius norm (0: a rotated copy)",
        },
        "results": results,
        "not_computed": failed,
    }


def similarity_markdown(section: Mapping[str, Any] | None) -> list[str]:
    """Markdown lines of the similarity section (nothing when there is none)."""
    if not section or not section["results"]:
        return []

    base = section["baseline"]
    out = [f"## Representation similarity to {base} (on the shared frames)", "",
           "Linear CKA and debiased CKA (1: the same representation up to rotation and scale; debiased near 0: "
           "unrelated) and the orthogonal Procrustes distance (0: a rotated copy, at most 2); z flattened, v "
           "mean-pooled.", ""]  # fmt: skip
    rows = [[f"{label} vs {base}", rep, str(res["frames"]), f"{res['dims'][0]} / {res['dims'][1]}", num(res["cka"], 4),
             num(res["cka_debiased"], 4), num(res["procrustes"], 4)]
            for label, reps in section["results"].items() for rep, res in reps.items()]  # fmt: skip
    return out + markdown_table(["comparison", "rep", "frames", "D (variant / baseline)", "CKA", "debiased CKA",
                         "Procrustes"], rows) + [""]  # fmt: skip


# ---------------------------------------------------------------------- attention focus
def _export_path(table: RepresentationTable) -> Path | None:
    path = table.source.get("path")
    if not path or not Path(path).is_dir() or not (Path(path) / "manifest.json").is_file():
        return None
    return Path(path)


def focus_section(variants: Sequence[Any], masks: Sequence[str] | None, notes: list[str]) -> dict[str, Any] | None:
    """The focus document of every input that is an export with attention (None when none is).

    Raises:
        UserInputError: ``masks`` given but unreadable, or masks that do not fit the frames.
    """

    sources = []
    for v in variants:
        path = _export_path(v.table)
        if path is None:
            continue
        if not masks:  # look for the masks before reading any attention map
            roots = _datasets_from_provenance(provenance_of(v.table))
            missing = [str(Path(d) / "masks") for d in roots if not (Path(d) / "masks" / "info.json").is_file()]
            if not roots or missing:
                where = missing[0] if missing else "(the provenance names no dataset)"
                notes.append(f"{v.label}: no mask folder at {where}: no attention focus (pass --masks DIR)")
                continue
        src = load_attention_export(path)
        if src.layout is None or not any(src.attention_frames(e) for e in src.episodes):
            notes.append(f"{v.label}: the export holds no attention maps: no attention focus")
            continue
        sources.append(dataclasses.replace(src, name=v.label))
    if not sources:
        return None
    mask_sets = [open_masks(m) for m in masks] if masks else None
    return focus_document(sources, FocusConfig(), masks=mask_sets)


def provenance_of(table: RepresentationTable) -> Mapping[str, Any]:
    prov = table.source.get("provenance") or {}
    return prov if isinstance(prov, Mapping) else {}
