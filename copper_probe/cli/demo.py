"""``copper-probe demo``: placeholder registration, filled in by the demo module."""
