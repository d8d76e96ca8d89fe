"""One module per analysis, and the registry that the CLI, the report and the demo loop over.

Each module holds a frozen options class whose fields carry their command-line flags
(:func:`copper_probe.diagnostics.base.option`), a ``run`` that builds the result
document, the per-unit values that paired comparisons of variants need, and the
document's text (and, where the report shows it, Markdown) rendering:

============  ==========================================  ===============================
module        command                                     input
============  ==========================================  ===============================
temporal      ``temporal``                                one export / feature file
geometry      ``geometry``                                one export / feature file
paired        ``paired``                                  one export / feature file
probes        ``probe``                                   one export / feature file
similarity    ``similarity``                              two exports of the same frames
focus         ``focus``                                   exports with attention + masks
masking       ``mask-patches``                            checkpoints + a dataset + masks
============  ==========================================  ===============================

The pure tensor functions they compute with are in :mod:`copper_probe.metrics`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

from copper_probe.diagnostics import focus, geometry, masking, paired, probes, similarity, temporal


@dataclasses.dataclass(frozen=True)
class Diagnostic:
    """One analysis as the CLI, the report and the demo see it."""

    name: str  # the command
    help: str  # its one-line help
    options: type  # the frozen options class (its fields carry the flags)
    run: Callable[..., dict[str, Any]]  # (input(s), options[, variant]) -> result document
    text: Callable[[Mapping[str, Any]], str]  # the terminal table
    markdown: Callable[[Mapping[str, Any]], list[str]] | None = None  # the report's section
    inputs: str = "table"  # "table" (one input), "pair", "attention" or "checkpoints"


TABLE_DIAGNOSTICS: tuple[Diagnostic, ...] = (
    Diagnostic(temporal.NAME, temporal.HELP, temporal.TemporalOptions, temporal.run, temporal.text),
    Diagnostic(geometry.NAME, geometry.HELP, geometry.GeometryOptions, geometry.run, geometry.text),
    Diagnostic(paired.NAME, paired.HELP, paired.PairedOptions, paired.run, paired.text),
    Diagnostic(probes.NAME, probes.HELP, probes.ProbeOptions, probes.run, probes.text),
)
DIAGNOSTICS: dict[str, Diagnostic] = {
    **{d.name: d for d in TABLE_DIAGNOSTICS},
    similarity.NAME: Diagnostic(similarity.NAME, similarity.HELP, similarity.SimilarityOptions, similarity.run,
                                similarity.text, inputs="pair"),  # fmt: skip
    focus.NAME: Diagnostic(focus.NAME, focus.HELP, focus.FocusConfig, focus.focus_document, focus.text,
                           focus.markdown, inputs="attention"),  # fmt: skip
    masking.NAME: Diagnostic(masking.NAME, masking.HELP, masking.MaskingOptions, masking.mask_patches_document,
                             masking.text, masking.markdown, inputs="checkpoints"),  # fmt: skip
}

__all__ = ["DIAGNOSTICS", "TABLE_DIAGNOSTICS", "Diagnostic", "focus", "geometry", "masking", "paired", "probes",
           "similarity", "temporal"]  # fmt: skip
