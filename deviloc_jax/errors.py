"""The package's own error type, and checked value types for command-line flags.

Every error this package raises for bad input or a step that cannot go on derives from
`DevilocError` (as well as from the builtin type it always was: MapError is still a
ValueError). `deviloc-jax` prints such an error as one line `deviloc-jax: error: ...` and
exits 1 (2 for `UsageError`); anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import math


class DevilocError(Exception):
    """Bad input or an impossible step, explained in the message (no traceback needed)."""


class MapError(DevilocError, ValueError):
    """A map (or its inputs) is unusable: missing files, unknown names, bad cameras or poses."""


class UsageError(DevilocError):
    """Command-line arguments that do not fit together (found after parsing; exit status 2)."""


def _number(kind, text: str, test, what: str):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if (isinstance(value, float) and not math.isfinite(value)) or not test(value):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _number(int, text, lambda v: v >= 1, "an integer >= 1")


def nonnegative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _number(int, text, lambda v: v >= 0, "an integer >= 0")


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    return _number(float, text, lambda v: v > 0, "a finite number > 0")


def unit_interval(text: str) -> float:
    """argparse type: a number in [0, 1)."""
    return _number(float, text, lambda v: 0 <= v < 1, "a number in [0, 1)")


def fraction(text: str) -> float:
    """argparse type: a number in (0, 1]."""
    return _number(float, text, lambda v: 0 < v <= 1, "a number in (0, 1]")


def shard(text: str) -> tuple[int, int]:
    """argparse type: "K/N" with 1 <= K <= N -> (K, N)."""
    try:
        k, n = map(int, text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K/N (e.g. 2/4), got {text!r}") from None
    if not 1 <= k <= n:
        raise argparse.ArgumentTypeError(f"{text}: need 1 <= K <= N")
    return k, n
