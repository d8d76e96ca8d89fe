"""Parsing a command-line value: the comma lists, ids, ports and sizes the flags take.

Each function is an argparse ``type``: it returns the parsed value or raises
``argparse.ArgumentTypeError`` with what was expected and what arrived, which the
parser turns into one line and exit code 2. Lists come back as tuples, so options
that hold them stay immutable and hashable.
"""

from __future__ import annotations

import argparse
import re


def str_list(text: str) -> tuple[str, ...]:
    """``z,v`` -> ("z", "v"); blanks around and between commas are dropped."""
    values = tuple(x.strip() for x in text.split(",") if x.strip())
    if not values:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got '{text}'")
    return values


def int_list(text: str) -> tuple[int, ...]:
    """``1,2,4`` -> (1, 2, 4)."""
    try:
        values = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got '{text}'") from None
    if not values:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got '{text}'")
    return values


def episode_list(text: str) -> tuple[int, ...]:
    """``3`` or ``3,7,12`` (commas or blanks) -> non-negative episode ids."""
    try:
        values = tuple(int(p) for p in text.replace(",", " ").split())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected episode ids like '3' or '3,7,12', got {text!r}") from None
    if not values or any(v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected non-negative episode ids like '3,7', got {text!r}")
    return values


def port(text: str) -> int:
    """A TCP port, 0..65535."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number 0..65535, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 0..65535, got {value}")
    return value


def image_size(text: str) -> tuple[str, int, int]:
    """``cam_high=64x80`` -> ("cam_high", 64, 80)."""
    match = re.fullmatch(r"([A-Za-z_][A-Za-z0-9_]*)=(\d+)x(\d+)", text)
    if not match:
        raise argparse.ArgumentTypeError(f"expected CAMERA=HEIGHTxWIDTH such as cam_high=64x80, got {text!r}")
    return match.group(1), int(match.group(2)), int(match.group(3))
