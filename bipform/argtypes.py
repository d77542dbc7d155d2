"""Argument types for the command lines: numbers checked when the options are parsed.

argparse turns the ``ArgumentTypeError`` these raise into ``error: argument --steps: ...`` and
exit status 2 (a usage error), so ``--steps -3`` or ``--timeout -1`` never reaches the run.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

__all__ = ["count", "positive_int", "positive_float", "nonnegative_float", "nonnegative_int"]


def _number(text: str, kind: type) -> float:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected {'an integer' if kind is int else 'a number'}, got {text!r}"
        ) from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _bounded(kind: type, low: float, strict: bool, what: str) -> Callable[[str], float]:
    def parse(text: str) -> float:
        value = _number(text, kind)
        if value < low or (strict and value == low):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text}")
        return value

    parse.__name__ = what.replace(" ", "_")
    return parse


#: an integer >= 1 (steps, agents, processes)
positive_int: Callable[[str], int] = _bounded(int, 0, True, "a positive integer")  # type: ignore[assignment]
#: an integer >= 0 (seeds, counts that may be zero)
nonnegative_int: Callable[[str], int] = _bounded(int, 0, False, "an integer >= 0")  # type: ignore[assignment]
count = nonnegative_int
#: a finite number > 0 (timeouts, tolerances)
positive_float: Callable[[str], float] = _bounded(float, 0.0, True, "a positive number")
#: a finite number >= 0 (margins, rates that may be zero)
nonnegative_float: Callable[[str], float] = _bounded(float, 0.0, False, "a number >= 0")
