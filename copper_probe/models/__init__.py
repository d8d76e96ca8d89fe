"""Bundled Copper-Policy model code (configs, modules, checkpoint I/O)."""
