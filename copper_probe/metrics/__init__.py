"""The paper's representation diagnostics as pure functions over tensors (PROTOCOL.md 2-6).

============================  ==============================================
PROTOCOL.md                   function
============================  ==============================================
§2 temporal stability         :func:`temporal.episode_temporal`, :func:`temporal.temporal_rows`
§4, §8 episode-level splits   :func:`splits.episode_splits`, :func:`splits.grouped_folds`
§5 geometry at rank k         :func:`geometry.geometry`, :func:`subspace.top_singular_subspace`,
                              :func:`subspace.overlap_sweep`, :func:`subspace.energy_sweep`,
                              :func:`subspace.haar_subspaces`
§5 bases for surgery          :func:`geometry.surgery_bases`, :func:`surgery.apply_surgery`
§6 paired perturbation        :func:`paired.paired`, :func:`paired.pair_distances`
§6 action probe (ridge)       :func:`probes.action_probe`, :func:`probes.ridge_path`, :func:`probes.r2_scores`
§6 nuisance probe (logistic)  :func:`probes.nuisance_probe`, :func:`probes.balanced_accuracy`
CI, sd, Student t             :func:`stats.summarize`, :func:`stats.ci95_halfwidth`, :func:`stats.student_t_ppf`
============================  ==============================================
"""

from copper_probe.metrics.geometry import GeometryConfig, geometry, surgery_bases
from copper_probe.metrics.paired import pair_distances, paired
from copper_probe.metrics.probes import (
    ProbeConfig,
    action_probe,
    balanced_accuracy,
    nuisance_probe,
    r2_scores,
    ridge_path,
)
from copper_probe.metrics.splits import Split, episode_splits, grouped_folds
from copper_probe.metrics.stats import ci95_halfwidth, student_t_ppf, summarize
from copper_probe.metrics.subspace import (
    energy_sweep,
    haar_subspaces,
    overlap_sweep,
    project_out,
    top_singular_subspace,
)
from copper_probe.metrics.surgery import apply_surgery, load_bases, save_bases
from copper_probe.metrics.temporal import episode_temporal, temporal_rows

__all__ = [
    "GeometryConfig", "ProbeConfig", "Split", "action_probe", "apply_surgery", "balanced_accuracy", "ci95_halfwidth",
    "energy_sweep", "episode_splits", "episode_temporal", "geometry", "grouped_folds", "haar_subspaces", "load_bases",
    "nuisance_probe", "overlap_sweep", "pair_distances", "paired", "project_out", "r2_scores", "ridge_path",
    "save_bases", "student_t_ppf", "summarize", "surgery_bases", "temporal_rows", "top_singular_subspace",
]
