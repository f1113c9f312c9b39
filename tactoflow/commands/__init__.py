"""CLI verbs beyond the core ones. Each module defines ``add_commands(subparsers)``.

Keep imports at the top of these modules light (argparse only); import the science
inside the verb's function.
"""

from __future__ import annotations

import argparse
import math
from typing import Callable


def number(tp: type, low: float, *, strict: bool = False) -> Callable[[str], float]:
    """An argparse ``type``: a finite ``tp(text)`` that must be >= ``low`` (> ``low`` when ``strict``)."""

    def parse(text: str) -> float:
        try:
            value = tp(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if tp is int else 'a number'}") from None
        if not math.isfinite(value) or (value <= low if strict else value < low):
            kind = "an integer" if tp is int else "a finite number"
            raise argparse.ArgumentTypeError(f"{text!r}: give {kind} {'>' if strict else '>='} {low:g}")
        return value

    return parse
