"""The trained variants shipped inside the package, named by their variant name.

Wherever a checkpoint folder is taken, a shipped variant's name (``full``,
``no_future``, ...) is accepted too; a path that exists wins over a name.
"""

from __future__ import annotations

import os
from pathlib import Path

from copper_probe.errors import UserInputError

SHIPPED_ORDER = ("full", "no_future", "no_vision", "no_future_no_vision", "no_world", "state_only")


def variants_root() -> Path:
    """The folder of the shipped variants (inside the installed package)."""
    return Path(__file__).resolve().parents[1] / "assets" / "variants"


def shipped_names() -> tuple[str, ...]:
    """Names of the variants shipped with this installation, in the paper's order."""
    base = variants_root()
    return tuple(n for n in SHIPPED_ORDER if (base / n / "config.json").is_file())


def resolve_checkpoint(name_or_path: str | os.PathLike[str]) -> Path:
    """A checkpoint folder: the path when it exists, else the shipped variant of that name."""
    path = Path(name_or_path)
    if path.exists():
        return path
    text = str(name_or_path)
    if text in shipped_names():
        return variants_root() / text
    if os.sep not in text and "/" not in text:
        raise UserInputError(
            f"{text!r} is neither a path nor a shipped variant; expected a checkpoint folder or one of "
            f"{', '.join(shipped_names()) or '(none shipped)'}"
        )
    return path


def shipped_name(path: str | os.PathLike[str]) -> str | None:
    """The shipped variant's name when ``path`` is one of the shipped folders, else None."""
    try:
        resolved = Path(path).resolve()
    except OSError:
        return None
    base = variants_root().resolve()
    if resolved.parent == base and resolved.name in SHIPPED_ORDER:
        return resolved.name
    return None
