"""What every diagnostic shares: its options as flags, its document's envelope, its JSON.

A diagnostic's options are a frozen dataclass whose fields carry their command-line
flag in ``metadata["flag"]`` (:func:`option`). :func:`add_flags` generates the
parser's arguments from it and :func:`from_args` builds the options back, so a default
is written once, in the dataclass (or in the metrics config it takes its default from).

A result document (PROTOCOL.md sections 8 and 9)::

    {"command", "toolkit": {"name", "version"}, "input": {"path", "format", "sha256"},
     "checkpoint", "dataset", "variant", "episodes", "settings", "readings", "results"}

No timestamps or host names enter a document, so two runs on the same inputs give
byte-identical JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

from copper_probe import __version__
from copper_probe._atomic import atomic_write_text
from copper_probe.errors import UserInputError
from copper_probe.formatting import scale_format
from copper_probe.io.table import POOLED_REPS, RepresentationTable
from copper_probe.metrics.probes import parse_rep


# ---------------------------------------------------------------------- options as flags
@dataclasses.dataclass(frozen=True)
class Flag:
    """How one option field appears on the command line."""

    names: tuple[str, ...]  # e.g. ("--splits",)
    help: str  # may hold "{default}", replaced by the field's default as the flag writes it
    parse: Callable[[str], Any] | None = None  # argparse ``type``
    choices: tuple[Any, ...] | None = None
    metavar: str | None = None
    switch: bool = False  # a store_true flag (the default is False)
    show: Callable[[Any], str] | None = None  # how the default is written into the help
    action: str | None = None  # another argparse action ("extend", "append", "store_false")


def option(default: Any, *names: str, help: str, parse: Callable[[str], Any] | None = None,
           choices: Sequence[Any] | None = None, metavar: str | None = None,
           show: Callable[[Any], str] | None = None, action: str | None = None) -> Any:  # fmt: skip
    """A dataclass field with its flag; ``names`` empty keeps it off the command line.

    A ``False`` default makes a switch (``store_true``); ``action="store_false"`` with a
    ``True`` default makes a ``--no-…`` switch.
    """
    flag = Flag(tuple(names), help, parse, tuple(choices) if choices is not None else None, metavar,
                switch=isinstance(default, bool) and default is False and parse is None and action is None,
                show=show, action=action)  # fmt: skip
    if isinstance(default, (list, dict, set)):
        raise TypeError("option defaults must be immutable (use a tuple)")
    return dataclasses.field(default=default, metadata={"flag": flag})


def _shown(value: Any, flag: Flag) -> str:
    if flag.show is not None:
        return flag.show(value)
    if isinstance(value, (tuple, list)):
        return ",".join(str(v) for v in value)
    return str(value)


def flag_fields(cls: type) -> list[tuple[dataclasses.Field[Any], Flag]]:
    """The fields of an options class that have a flag, in declaration order."""
    return [(f, f.metadata["flag"]) for f in dataclasses.fields(cls) if "flag" in f.metadata and f.metadata["flag"].names]


def add_flags(parser: argparse.ArgumentParser, cls: type, skip: Sequence[str] = ()) -> None:
    """Add one argument per flagged field of ``cls`` (its default and help from the field)."""
    for field, flag in flag_fields(cls):
        if field.name in skip:
            continue
        text = flag.help.replace("{default}", _shown(field.default, flag)).replace("%", "%%")
        kwargs: dict[str, Any] = {"dest": field.name, "help": text}
        if flag.switch or flag.action == "store_false":
            parser.add_argument(*flag.names, action="store_true" if flag.switch else "store_false", **kwargs)
            continue
        kwargs["default"] = field.default
        if flag.action is not None:
            kwargs["action"] = flag.action
        if flag.parse is not None:
            kwargs["type"] = flag.parse
        elif field.default is not None and not isinstance(field.default, (tuple, str)):
            kwargs["type"] = type(field.default)
        if flag.choices is not None:
            kwargs["choices"] = flag.choices
        if flag.metavar is not None:
            kwargs["metavar"] = flag.metavar
        elif flag.choices is None:  # as argparse names it from the flag, not from the field
            kwargs["metavar"] = flag.names[0].lstrip("-").replace("-", "_").upper()
        parser.add_argument(*flag.names, **kwargs)


def from_args(cls: type, args: argparse.Namespace, **overrides: Any) -> Any:
    """The options of ``cls`` that ``args`` holds (lists become tuples); ``overrides`` win."""
    values: dict[str, Any] = {}
    for field in dataclasses.fields(cls):
        if field.name in overrides:
            values[field.name] = overrides[field.name]
        elif hasattr(args, field.name):
            value = getattr(args, field.name)
            values[field.name] = tuple(value) if isinstance(value, list) else value
    return cls(**values)


def flag_of(cls: type, field_name: str) -> str:
    """The command-line flag of an options field (for messages that name it)."""
    for field, flag in flag_fields(cls):
        if field.name == field_name:
            return flag.names[0]
    return field_name


# ---------------------------------------------------------------------- the document's envelope
def provenance(table: RepresentationTable, command: str, variant: str | None) -> dict[str, Any]:
    """The envelope of a document on one input table."""
    prov = dict(table.source.get("provenance", {}) or {})
    return {
        "command": command,
        "toolkit": {"name": "copper-probe", "version": __version__},
        "input": {k: table.source[k] for k in ("path", "format", "sha256") if k in table.source},
        "checkpoint": prov.get("checkpoint"),
        "dataset": prov.get("dataset"),
        "variant": variant if variant is not None else table.variant,
        "episodes": table.episodes(),
    }


def pooling(reps: Sequence[str]) -> dict[str, str]:
    """How each representation becomes one vector per frame."""
    return {r: ("mean over tokens" if r in POOLED_REPS else "flattened token-major") for r in reps}


def resolve_reps(
    table: RepresentationTable, requested: Sequence[str] | None, default: Sequence[str], perturbed: bool = False
) -> list[str]:
    """The representations to analyse: explicit ones must exist; defaults keep those present.

    With ``perturbed``, a default representation must also have perturbed views.
    """
    if requested:
        for rep in requested:
            for part in parse_rep(rep):
                table.require_rep(part)
                if perturbed:
                    table.require_perturbed(part)
        return list(requested)
    p_reps = table.perturbed.reps if table.perturbed is not None else {}
    have = [
        r for r in default
        if all(p in table.reps and (not perturbed or p in p_reps) for p in parse_rep(r))
    ]
    if perturbed and not p_reps:
        table.require_perturbed(default[0])
    if not have:
        raise UserInputError(
            f"none of the default representations {', '.join(default)} is in the input "
            f"(it holds {', '.join(sorted(table.reps))}); pass --rep"
        )
    return have


def title(doc: Mapping[str, Any], what: str) -> str:
    """The first line of a diagnostic's text table."""
    variant = doc.get("variant") or "unnamed variant"
    return f"{what} — {doc['input'].get('path', '')} ({variant}, {len(doc['episodes'])} episodes)"


def document_text(doc: Any, sort_keys: bool = False) -> str:
    """The document as the toolkit writes it: deterministic, indented, no NaN."""
    return json.dumps(doc, indent=2, allow_nan=False, sort_keys=sort_keys) + "\n"


def write_json(doc: Any, dest: str | os.PathLike[str], sort_keys: bool = False) -> str:
    """Serialise ``doc`` deterministically; ``-`` returns the text for stdout, else writes atomically."""
    text = document_text(doc, sort_keys)
    if str(dest) != "-":
        try:
            atomic_write_text(Path(dest), text)
        except OSError as exc:
            raise UserInputError(f"cannot write {dest}: {exc.strerror}; choose a writable --json path") from exc
    return text


def provenance_of(table: RepresentationTable) -> Mapping[str, Any]:
    """The provenance an input records (an export's manifest), or an empty mapping."""
    prov = table.source.get("provenance") or {}
    return prov if isinstance(prov, Mapping) else {}


# ---------------------------------------------------------------------- comparisons of variants
class ComparisonSettings(Protocol):
    """What a comparison of variants fixes for every diagnostic (``reports.report.ReportConfig`` is one)."""

    horizons: tuple[int, ...]
    stride: int

    def geometry_config(self) -> Any: ...

    def probe_config(self) -> Any: ...


@dataclasses.dataclass(frozen=True)
class Compared:
    """One document that a comparison of variants builds per variant and pairs against the baseline.

    ``unit`` says what is paired: ``"episodes"`` (by episode id: ``unit_values`` gives
    episode -> statistic -> value, or -> horizon -> value when ``per_horizon``) or
    ``"splits"`` (by split index: ``refit`` recomputes the result on a subset of
    episodes, whose splits are deterministic, so two variants on the same episodes
    share them).
    """

    key: str  # the document's name in the report (``temporal``, ``probe_action``, ...)
    stats: tuple[str, ...]  # the statistics paired against the baseline
    unit: str  # "episodes" or "splits"
    default_reps: tuple[str, ...]  # the representations compared, each where the input has it
    document: Callable[[RepresentationTable, Any, Sequence[str], str], dict[str, Any]]  # (table, settings, reps, label)
    needs: str | None = None  # what else the input must hold: None, "action" or "perturbed" (views)
    joint: bool = False  # whether a '+' joint of representations (z+v) is accepted
    unit_values: Callable[[RepresentationTable, str, Any], dict[int, Any]] | None = None  # episodes
    refit: Callable[[RepresentationTable, str, Any], dict[str, Any]] | None = None  # splits
    per_horizon: bool = False
    overview: Callable[[Mapping[str, Mapping[str, Any]]], list[str]] | None = None  # the demo's short section

    def applies(self, table: RepresentationTable, rep: str) -> bool:
        """Whether ``table`` holds what this document needs for ``rep``."""
        parts = parse_rep(rep)
        if any(p not in table.reps for p in parts) or ("+" in rep and not self.joint):
            return False
        if self.needs == "action":
            return table.action is not None
        if self.needs == "perturbed":
            p_reps = table.perturbed.reps if table.perturbed is not None and table.perturbed.count else {}
            return all(p in p_reps for p in parts)
        return True

    def lacking(self) -> str:
        """What an input without any of the representations lacks, after "none of <reps>"."""
        return {None: "", "action": " and actions", "perturbed": " with perturbed views"}[self.needs]


def split_values(result: Mapping[str, Any], key: str) -> list[float]:
    """One value per split of a split-based result: the units a comparison pairs (splits match across
    variants on the same episodes)."""
    return [float(s[key]) for s in result["splits"]]


# The four columns that state one paired difference in a report table.
DIFFERENCE_HEAD = ("n", "mean difference", "95% CI", "excludes 0")


def difference_cells(d: Mapping[str, Any] | None) -> list[str]:
    """n, mean, 95% interval, whether it excludes 0 (dashes when there is no difference)."""
    if not d:
        return ["—", "—", "—", "—"]
    write = scale_format(d["mean"], d.get("low"), d.get("high"))  # one style for the mean and its interval
    interval = "—" if d["low"] is None else f"[{write(d['low'])}, {write(d['high'])}]"
    excl = "—" if d["excludes_zero"] is None else ("yes" if d["excludes_zero"] else "no")
    return [f"{d['n']} {d.get('unit', '')}".strip(), write(d["mean"]), interval, excl]


def differences_of(comparison: Mapping[str, Any], key: str) -> list[tuple[str, str, Any]]:
    """(label, rep, value) of every difference from the baseline that ``comparison`` holds for document ``key``."""
    return [(lb, rep, res) for lb, d in comparison["differences"].items() for rep, res in d.get(key, {}).items()]
