"""Orchestration: what extracts, runs the diagnostics and then renders.

The demo (:mod:`.demo` on the shipped variants, :mod:`.synthetic_demo` on planted
representations) and the report with patch masking (:mod:`.report`, which reruns
each export's checkpoint) sit here, above :mod:`copper_probe.reports`, which only
renders documents.
"""
