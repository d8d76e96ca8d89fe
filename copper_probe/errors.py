"""The one exception type for a user's mistake.

Anything raised as :class:`UserInputError` is shown by the CLI as a single line on
stderr with exit code 2; every other exception is an internal failure (exit code 1).
The message must say what was expected, what arrived and how to fix it.
"""

from __future__ import annotations


class UserInputError(ValueError):
    """Bad input from the user: a file, a key, a shape, an argument."""
