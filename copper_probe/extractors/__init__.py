"""From a checkpoint and a dataset to representations in an export directory.

* :mod:`~copper_probe.extractors.sampling`: episodes per task and seed, recorded,
  sampled and attention frames;
* :mod:`~copper_probe.extractors.pipeline`: the shared loop (decode, perturb, batch,
  model, write), resume and torchrun ranks;
* :mod:`~copper_probe.extractors.copper`: Copper-Policy checkpoints;
* :mod:`~copper_probe.extractors.generic`: any torch policy through forward hooks;
* :mod:`~copper_probe.extractors.resolve`: checkpoint inputs of the diagnostics;
* :mod:`~copper_probe.extractors.cache`: content hashes and cached exports;
* :mod:`~copper_probe.extractors.export_layout`: what extraction adds to an export.
"""
