"""argparse value types shared by ``ieha-emu`` and ``ieha-ctl``, so both reject the same bad input with the
same one-line message (argparse turns an ``ArgumentTypeError`` into ``prog: error: …``, exit 2)."""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import NoReturn

from .transport import BIT_RATE_RANGE, DATA_BIT_RATE_RANGE, parse_nodes

__all__ = [
    "EXIT_USAGE",
    "IMAGE_SUFFIXES",
    "TRACE_SUFFIXES",
    "OneLineParser",
    "bit_rate",
    "check_output",
    "data_bit_rate",
    "finite_float",
    "nodes",
    "nonneg_float",
    "nonneg_int",
    "positive_float",
    "positive_int",
]


EXIT_USAGE = 2


class OneLineParser(argparse.ArgumentParser):
    """A usage error is one line that names ``--help`` (exit 2), not argparse's usage block."""

    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def _number(text: str, kind: type) -> float | int:
    try:
        return int(text, 0) if kind is int else float(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None


def positive_float(text: str) -> float:
    v = _number(text, float)
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive finite number")
    return v


def nonneg_float(text: str) -> float:
    v = _number(text, float)
    if not (v >= 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number >= 0")
    return v


def positive_int(text: str) -> int:
    v = _number(text, int)
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 1")
    return v


def nonneg_int(text: str) -> int:
    v = _number(text, int)
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return v


def nodes(text: str) -> list[int]:
    """``1-4`` / ``1,3`` / ``1-3,7`` -> sorted node IDs 1..16."""
    try:
        return parse_nodes(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def finite_float(text: str) -> float:
    v = _number(text, float)
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number")
    return v


def _rate_in(text: str, lo: int, hi: int, what: str) -> int:
    v = _number(text, int)
    if not lo <= v <= hi:
        raise argparse.ArgumentTypeError(f"{text!r}: a CAN {what} must be {lo}..{hi} bit/s")
    return v


def bit_rate(text: str) -> int:
    """Nominal (arbitration) bit rate in bit/s, within what CAN buses run."""
    return _rate_in(text, *BIT_RATE_RANGE, "nominal bit rate")


def data_bit_rate(text: str) -> int:
    """CAN FD data-phase bit rate in bit/s."""
    return _rate_in(text, *DATA_BIT_RATE_RANGE, "FD data bit rate")


#: what python-can's ``can.Logger`` writes (a ``.gz`` may follow a text format)
TRACE_SUFFIXES = (".asc", ".blf", ".csv", ".db", ".log", ".mf4", ".trc", ".txt")
#: what matplotlib's Agg/PDF/SVG/PS backends write without extra packages
IMAGE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".eps", ".ps", ".tif", ".tiff", ".webp")


def check_output(path: str | os.PathLike, suffixes: Iterable[str] | None, what: str) -> Path:
    """ValueError (one line) unless ``path`` can be written as a file: not a folder, in an existing writable
    folder, not a read-only file, with one of ``suffixes`` (None: any). Checked before a run, so a long
    run never ends in "cannot write". Creates nothing."""
    p = Path(path)
    if str(path) == "" or p.is_dir():
        raise ValueError(f"{what} {path}: is a folder; give a file name")
    if suffixes is not None:
        known = tuple(suffixes)
        parts = [x.lower() for x in p.suffixes]
        suffix = parts[-2] if len(parts) > 1 and parts[-1] == ".gz" else (parts[-1] if parts else "")
        if suffix not in known:
            raise ValueError(
                f"{what} {path}: unknown file type {suffix or '(none)'!r} (use {', '.join(known)})"
            )
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"{what} {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {path}: folder {parent} is not writable")
    if p.exists() and not os.access(p, os.W_OK):
        raise ValueError(f"{what} {path}: file is not writable")
    return p
