"""One convention for what a command prints and writes.

``--json [FILE]`` is the same flag in every command: alone (or ``--json -``) it prints
the command's JSON document on stdout (any text table goes to stderr), with a path it
writes the document there atomically and still prints the text.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from copper_probe.diagnostics.base import document_text, write_json
from copper_probe.errors import UserInputError

STDOUT = "-"


def add_json_flag(p: argparse.ArgumentParser, what: str = "the result document") -> None:
    """``--json [FILE]`` (``dest="json"``)."""
    p.add_argument("--json", nargs="?", const=STDOUT, default=None, metavar="FILE",
                   help=f"print {what} as JSON on stdout; with FILE, write it there instead")  # fmt: skip


def json_file(args: argparse.Namespace) -> str | None:
    """The file ``--json FILE`` names (None for none or stdout), checked before any work.

    An existing file that is not ``.json`` is never replaced: ``inspect --json policy.pt``
    means the checkpoint, not the output.
    """
    dest = getattr(args, "json", None)
    if dest in (None, STDOUT):
        return None
    path = Path(dest)
    if path.exists() and (path.is_dir() or path.suffix.lower() != ".json"):
        raise UserInputError(
            f"--json {dest}: that {'folder' if path.is_dir() else 'file'} exists and is not a .json file; refusing "
            "to replace it (name a new or .json path, or give --json last, after the other arguments)"
        )
    return dest


def emit(doc: Any, text: str | None, args: argparse.Namespace, *, sort_keys: bool = False) -> int:
    """Print ``text``; with ``--json`` print or write ``doc`` too (``-``: JSON on stdout, the text on stderr)."""
    dest = getattr(args, "json", None)
    if dest is not None and dest != STDOUT:
        json_file(args)
    if dest is None:
        if text is not None:
            print(text)
        return 0
    if dest == STDOUT:
        sys.stdout.write(document_text(doc, sort_keys))
        if text is not None:
            print(text, file=sys.stderr)
        return 0
    write_json(doc, dest, sort_keys)
    if text is not None:
        print(text)
    return 0
