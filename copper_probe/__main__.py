from copper_probe.cli import entry

entry()
