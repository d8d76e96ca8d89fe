"""One convention for what a command prints and writes.

``--json [FILE]`` is the same flag in every command: alone (or ``--json -``) it prints
the command's JSON document on stdout (any text table goes to stderr), with a path it
writes the document there atomically and still prints the text.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from typing import Any

from copper_probe.diagnostics.base import document_text, write_json

STDOUT = "-"


def add_json_flag(p: argparse.ArgumentParser, what: str = "the result document") -> None:
    """``--json [FILE]`` (``dest="json"``)."""
    p.add_argument("--json", nargs="?", const=STDOUT, default=None, metavar="FILE",
                   help=f"print {what} as JSON on stdout; with FILE, write it there instead")  # fmt: skip


def emit(doc: Mapping[str, Any], text: str | None, args: argparse.Namespace) -> int:
    """Print ``text``; with ``--json`` print or write ``doc`` too (``-``: JSON on stdout, the text on stderr)."""
    dest = getattr(args, "json", None)
    if dest is None:
        if text is not None:
            print(text)
        return 0
    if dest == STDOUT:
        sys.stdout.write(document_text(doc))
        if text is not None:
            print(text, file=sys.stderr)
        return 0
    write_json(doc, dest)
    if text is not None:
        print(text)
    return 0
