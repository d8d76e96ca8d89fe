"""The one exception type for a user's mistake.

Anything raised as :class:`UserInputError` is shown by the CLI as a single line on
stderr with exit code 2; every other exception is an internal failure (exit code 1).
The message must say what was expected, what arrived and how to fix it.

A setting outside its limits names its *field* (``UserInputError.setting``): the
library says ``GeometryConfig.rank: expected an integer >= 1, got 0``, and the CLI,
which knows which flag fills that field, says ``--rank: expected an integer >= 1,
got 0`` instead. Library code therefore never names a command-line flag for a
setting.
"""

from __future__ import annotations

from typing import Any


class UserInputError(ValueError):
    """Bad input from the user: a file, a key, a shape, an argument."""

    def __init__(self, message: str = "", *, field: str | None = None, value: Any = None,
                 expected: str | None = None, owner: str | None = None, fix: str | None = None) -> None:  # fmt: skip
        self.field = field
        self.value = value
        self.expected = expected
        self.owner = owner
        self.fix = fix
        super().__init__(message or self.describe())

    @classmethod
    def setting(cls, owner: str, field: str, value: Any, expected: str, fix: str | None = None) -> UserInputError:
        """A setting ``owner.field`` whose ``value`` is not what ``expected`` says."""
        return cls(field=field, value=value, expected=expected, owner=owner, fix=fix)

    def describe(self, name: str | None = None) -> str:
        """The one-line message, naming the setting as ``name`` (a flag) or ``owner.field``."""
        if self.field is None:
            return str(self.args[0]) if self.args else ""
        who = name or (f"{self.owner}.{self.field}" if self.owner else self.field)
        text = f"{who}: expected {self.expected}, got {self.value!r}"
        return f"{text}; {self.fix}" if self.fix else text
