"""Representation files: the flat feature file and the toolkit's export directory."""
