"""The ``copper-probe`` command line.

Each subcommand lives in its own module of this package, which exposes
``register(subparsers)``; the module adds its parser and sets ``func`` to a function
``(args) -> int``. Subcommands parse, call one library function and write results:
the work itself is importable from the library.

Exit codes (PROTOCOL.md section 8): 0 success, 2 a user's input or arguments are
wrong (one line on stderr, nothing written), 1 an internal failure.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path

from copper_probe import __version__
from copper_probe._atomic import place_failure
from copper_probe._device import check_device
from copper_probe.errors import UserInputError
from copper_probe.models.shipped import shipped_names, variants_root

# One module per group of subcommands; each adds its parsers in ``register``.
COMMAND_MODULES: tuple[str, ...] = (
    "copper_probe.cli.diagnostics",
    "copper_probe.cli.demo",
    "copper_probe.cli.dataset",
    "copper_probe.cli.simulate",
    "copper_probe.cli.models",
    "copper_probe.cli.extract",
    "copper_probe.cli.viz",
    "copper_probe.cli.report",
    "copper_probe.cli.similarity",
    "copper_probe.cli.doctor",
    "copper_probe.cli.focus",
    "copper_probe.cli.train",
    "copper_probe.cli.masking",
)


# Arguments that take a checkpoint: a shipped variant's name is accepted there too.
CHECKPOINT_ARGS: tuple[str, ...] = ("checkpoint", "checkpoints", "input")


def _shipped_or_given(value: object) -> object:
    """A shipped variant's folder for its bare name when no such path exists; anything else as given."""

    if isinstance(value, list):
        return [_shipped_or_given(v) for v in value]
    if isinstance(value, str) and value in shipped_names() and not Path(value).exists():
        return str(variants_root() / value)
    return value


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


class _OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line, exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UserInputError(f"{self.prog}: {message} (see '{self.prog} --help')")


def build_parser() -> argparse.ArgumentParser:
    """The full parser with every registered subcommand."""
    parser = _OneLineParser(
        prog="copper-probe",
        description="Measure what a frozen robot policy's representations have learned.",
    )
    parser.add_argument("--version", action="version", version=f"copper-probe {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_OneLineParser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    parser.set_defaults(_commands=sub.choices)
    return parser


def flag_names(args: argparse.Namespace) -> dict[str, str]:
    """field (argparse ``dest``) -> the flag that fills it, for the command ``args`` parsed."""
    command = getattr(args, "_commands", {}).get(getattr(args, "command", None))
    if command is None:
        return {}
    out = {}
    for action in command._actions:
        if action.option_strings:
            longs = [o for o in action.option_strings if o.startswith("--")]
            out[action.dest] = (longs or action.option_strings)[0]
    return out


def _user_message(exc: UserInputError, args: argparse.Namespace | None) -> str:
    if exc.field is not None and args is not None:
        return exc.describe(flag_names(args).get(exc.field))
    return str(exc)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the process exit code."""
    args: argparse.Namespace | None = None
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help(sys.stderr)
            return 2
        if isinstance(getattr(args, "device", None), str) and args.command != "doctor":
            # doctor reports an unusable device as one of its checks; every other command stops here.
            check_device(args.device)
        for name in CHECKPOINT_ARGS:
            if getattr(args, name, None) is not None:
                setattr(args, name, _shipped_or_given(getattr(args, name)))
        # SIGTERM stops a command as Ctrl-C does, so every command's cleanup (servers it started,
        # temporary files) runs on either signal.
        signal.signal(signal.SIGTERM, _terminate)
        if args.command == "explore" or getattr(args, "serve", False):
            # A server stops on Ctrl-C, even when started from a context that ignores SIGINT (a script's
            # background job inherits SIG_IGN for it).
            signal.signal(signal.SIGINT, signal.default_int_handler)
        level = logging.WARNING - 10 * min(args.verbose, 2)
        logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
        return int(args.func(args) or 0)
    except UserInputError as exc:
        print(f"copper-probe: error: {_user_message(exc, args)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("copper-probe: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # an internal failure, not the user's: exit 1 (PROTOCOL.md section 8)
        reason = place_failure(exc)
        if reason is not None:  # the place written to or read from (full, read-only, no permission)
            where = getattr(exc, "filename", None)
            print(f"copper-probe: error: {where + ': ' if where else ''}{reason}; free space, or choose a place "
                  "this user can write and read", file=sys.stderr)  # fmt: skip
            return 2
        verbose = bool(args is not None and getattr(args, "verbose", 0))
        if verbose:
            traceback.print_exc()
        where = f" in '{args.command}'" if args is not None and getattr(args, "command", None) else ""
        first = next((line.strip() for line in str(exc).splitlines() if line.strip()), "")
        print(f"copper-probe: internal error{where}: {type(exc).__name__}: {first} — this is a bug in copper-probe, "
              f"not in your input; {'the traceback is above' if verbose else 'rerun with -v for the traceback'} "
              "and report it", file=sys.stderr)  # fmt: skip
        return 1


def entry() -> None:
    sys.exit(main())
