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
    text = str(name_or_path)
    if text.startswith(SHIPPED_PREFIX):
        return local_path(text)
    path = Path(name_or_path)
    if path.exists():
        return path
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


SHIPPED_PREFIX = "shipped:"


def portable_path(path: str | os.PathLike[str]) -> str:
    """How a document records a path: ``shipped:<name>[/file]`` inside the shipped variants, else as given."""
    try:
        rel = Path(path).resolve().relative_to(variants_root().resolve())
    except (OSError, ValueError):
        return str(path)
    return SHIPPED_PREFIX + rel.as_posix()


def local_path(recorded: str) -> Path:
    """The file a recorded path names on this machine (``shipped:`` paths in this installation)."""
    if recorded.startswith(SHIPPED_PREFIX):
        return variants_root() / recorded[len(SHIPPED_PREFIX) :]
    return Path(recorded)
