"""copper-probe: open frozen robot-policy checkpoints and measure their representations."""

__version__ = "0.1.0"

from copper_probe.errors import UserInputError

__all__ = ["UserInputError", "__version__"]
