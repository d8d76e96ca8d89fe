"""How numbers, statistics and tables are written, in the terminal and in reports.

Every table and number the toolkit prints goes through these functions, so one kind of
value reads the same everywhere: a missing value is an em dash, a statistic is
``mean ± spread``, a difference that would round to ±0.0000 keeps four significant
digits, and a ``|`` inside a Markdown cell cannot start a new column.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

MISSING = "—"


def num(x: float | None, digits: int = 3) -> str:
    """``x`` with ``digits`` decimals; ``—`` for a missing value."""
    return MISSING if x is None else f"{x:.{digits}f}"


def scale_format(*values: float | None) -> Any:
    """One format for a number and its spread or interval, chosen by the largest magnitude among them:
    four decimals, or three-decimal scientific notation when every value is below 1e-3 (so a tiny effect
    does not print as ±0.0000). A statistic never mixes the two styles."""
    present = [abs(v) for v in values if v is not None]
    tiny = bool(present) and 0 < max(present) < 1e-3
    return (lambda x: MISSING if x is None else f"{x:.3e}") if tiny else (lambda x: num(x, 4))


def small(x: float | None) -> str:
    """Four decimals, or four significant digits where that would print ±0.0000 (differences, tiny effects)."""
    if x is None:
        return MISSING
    return f"{x:.3e}" if 0 < abs(x) < 1e-3 else f"{x:.4f}"


def pm(s: Mapping[str, Any] | None, digits: int = 3, spread: str = "sd", *, fmt: Any = None, n: bool = False) -> str:
    """A summary ``{"mean", spread, "n"}`` as ``mean ± spread`` (``mean`` alone without a spread; ``—`` if missing).

    ``spread`` names the key (``sd`` or ``ci95``); ``fmt`` replaces :func:`num` for the
    numbers; ``n`` appends ``(n=…)`` where the summary has a count.
    """
    if not s or s.get("mean") is None:
        return MISSING
    if fmt is small:  # the mean and its spread in one style (see scale_format)
        fmt = scale_format(s["mean"], s.get(spread))
    write = fmt if fmt is not None else (lambda x: num(x, digits))
    body = write(s["mean"]) if s.get(spread) is None else f"{write(s['mean'])} ± {write(s[spread])}"
    return f"{body} (n={s['n']})" if n and "n" in s else body


def mean_pm(mean: float | None, ci: float | None, digits: int = 4) -> str:
    """``mean ± ci`` from two numbers (``mean`` alone without an interval)."""
    if mean is None:
        return MISSING
    return num(mean, digits) if ci is None else f"{num(mean, digits)} ± {num(ci, digits)}"


def signed_interval(s: Mapping[str, Any] | None) -> str:
    """A paired difference ``{"mean", "low", "high", "n", "unit"}`` as ``+m [+lo, +hi] (n = N unit)``."""
    if s is None:
        return "n/a"
    present = [abs(v) for v in (s["mean"], s.get("low"), s.get("high")) if v is not None]
    style = "+.3e" if present and 0 < max(present) < 1e-3 else "+.4f"  # the rule of scale_format, with signs
    if s.get("low") is None:
        return f"{s['mean']:{style}} (n = {s['n']})"
    return f"{s['mean']:{style}} [{s['low']:{style}}, {s['high']:{style}}] (n = {s['n']} {s.get('unit', '')})"


def text_table(headers: Sequence[str], rows: Sequence[Sequence[str]], *, numbers_right: bool = True) -> str:
    """A plain-text table with a rule under the header.

    The first column is left-aligned; the others are right-aligned (``numbers_right``)
    or left-aligned.
    """
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)]

    def line(cells: Sequence[str]) -> str:
        return "  ".join(
            c.ljust(w) if i == 0 or not numbers_right else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths))
        )

    return "\n".join([line(headers), "  ".join("-" * w for w in widths), *(line(r) for r in rows)])


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """The lines of a Markdown table; a ``|`` inside a cell (a path, a variant name) is escaped."""

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"

    return [line(headers), "|" + "|".join("---" for _ in headers) + "|", *(line(r) for r in rows)]
