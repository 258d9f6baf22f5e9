"""argparse value types that refuse what no command can use (NaN, inf, a zero or negative
count or gain) with a message naming the value, before anything runs: argparse prints
"nctf CMD: error: argument --beta: -5: must be a finite number > 0" and exits 2."""

from __future__ import annotations

import argparse
import math
import re
from typing import Callable

#: argparse reads "-1e-3" as an option (its own pattern knows only -1 and -1.5): a target
#: written as the docs write numbers must be a value (tools.cli sets it on every parser)
NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def positive_float(text: str) -> float:
    x = _number(text)
    if not (math.isfinite(x) and x > 0.0):
        raise argparse.ArgumentTypeError(f"{text}: must be a finite number > 0")
    return x


def fraction(text: str) -> float:
    x = _number(text)
    if not 0.0 <= x <= 1.0:           # False for NaN
        raise argparse.ArgumentTypeError(f"{text}: must be a number from 0 to 1")
    return x


def int_at_least(low: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if n < low:
            raise argparse.ArgumentTypeError(f"{text}: must be at least {low}")
        return n
    parse.__name__ = f"int_at_least_{low}"
    return parse


def allow_negative_numbers(parser: argparse.ArgumentParser) -> None:
    """This parser and all its subparsers take "-1e-3" as a value (NEGATIVE_NUMBER)."""
    parser._negative_number_matcher = NEGATIVE_NUMBER            # noqa: SLF001 - argparse has no public hook
    for action in parser._actions:                               # noqa: SLF001
        if isinstance(action, argparse._SubParsersAction):       # noqa: SLF001
            for sub in action.choices.values():
                allow_negative_numbers(sub)
