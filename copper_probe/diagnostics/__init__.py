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

The four table diagnostics also say what a comparison of variants (``copper-probe
report``) builds and pairs against the baseline (:class:`~copper_probe.diagnostics.base.Compared`)
and render the report's section; :data:`COMPARED` lists those documents in the report's order.

The pure tensor functions they compute with are in :mod:`copper_probe.metrics`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

from copper_probe.diagnostics import (
    focus,
    geometry,
    masking,
    paired,
    probes,
    similarity,
    temporal,
)
from copper_probe.diagnostics.base import Compared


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
    # What the diagnostic needs from an export, as (what, keys of a shard or manifest facts any of which suffices).
    needs: tuple[tuple[str, tuple[str, ...]], ...] = ()
    # A comparison of variants (``copper-probe report``): the documents it builds and pairs per variant,
    # its section of the report (documents by label, the comparison) and the plot shown under it.
    compared: tuple[Compared, ...] = ()
    report_markdown: Callable[[Mapping[str, Mapping[str, Any]], Mapping[str, Any]], list[str]] | None = None
    report_plot: tuple[str, str] | None = None  # (plot name, its alt text)


def unmet_needs(diag: Diagnostic, available: set[str]) -> list[str]:
    """What ``diag`` needs that an export offering ``available`` (shard keys and manifest facts) lacks."""
    return [what for what, any_of in diag.needs if not any(k in available for k in any_of)]


_REPS = ("representations z or v", ("z", "v"))
_PERTURBED = ("perturbed views (extract samples frames with the five perturbations)", ("perturbed.z", "perturbed.v"))
TABLE_DIAGNOSTICS: tuple[Diagnostic, ...] = (
    Diagnostic(temporal.NAME, temporal.HELP, temporal.TemporalOptions, temporal.run, temporal.text, needs=(_REPS,),
               compared=temporal.COMPARED, report_markdown=temporal.report_markdown,
               report_plot=("temporal_cosine", "temporal cosine against horizon")),
    Diagnostic(geometry.NAME, geometry.HELP, geometry.GeometryOptions, geometry.run, geometry.text,
               needs=(("z", ("z",)), _PERTURBED), compared=geometry.COMPARED, report_markdown=geometry.report_markdown,
               report_plot=("geometry_rank", "overlap and energy against rank")),
    Diagnostic(paired.NAME, paired.HELP, paired.PairedOptions, paired.run, paired.text, needs=(_PERTURBED,),
               compared=paired.COMPARED, report_markdown=paired.report_markdown),
    Diagnostic(probes.NAME, probes.HELP, probes.ProbeOptions, probes.run, probes.text,
               needs=(_REPS, ("action chunks (the action probe) or perturbed views (the nuisance probe)",
                              ("action", "perturbed.z", "perturbed.v"))),
               compared=probes.COMPARED, report_markdown=probes.report_markdown,
               report_plot=("probe_r2", "action-probe R² per representation")),
)  # fmt: skip
# Every document a comparison of variants builds, in the report's order.
COMPARED: tuple[Compared, ...] = tuple(c for d in TABLE_DIAGNOSTICS for c in d.compared)
DIAGNOSTICS: dict[str, Diagnostic] = {
    **{d.name: d for d in TABLE_DIAGNOSTICS},
    similarity.NAME: Diagnostic(similarity.NAME, similarity.HELP, similarity.SimilarityOptions, similarity.run,
                                similarity.text, inputs="pair", needs=(_REPS,)),  # fmt: skip
    focus.NAME: Diagnostic(focus.NAME, focus.HELP, focus.FocusConfig, focus.focus_document, focus.text,
                           focus.markdown, inputs="attention",
                           needs=(("attention frames (extract --attention-frames)", ("extra.attn_rows",)),)),  # fmt: skip
    masking.NAME: Diagnostic(masking.NAME, masking.HELP, masking.MaskingOptions, masking.mask_patches_document,
                             masking.text, masking.markdown, inputs="checkpoints",
                             needs=(("the checkpoint it was extracted from, in its provenance", ("checkpoint",)),)),  # fmt: skip
}

__all__ = ["COMPARED", "DIAGNOSTICS", "TABLE_DIAGNOSTICS", "Compared", "Diagnostic", "unmet_needs", "focus", "geometry", "masking", "paired", "probes",
           "similarity", "temporal"]  # fmt: skip
