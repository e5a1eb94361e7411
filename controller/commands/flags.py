"""Argument types that check a flag's value where it is parsed, so the error names the flag.

``type=number_in(0, 600)`` makes argparse refuse ``--minutes nan`` or ``--minutes 1e308`` as
``argument --minutes: 1e308 is not within 0 .. 600`` (one line, exit 2) before any work
starts, instead of a run that never ends or a result made of nothing.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable


def number_in(low: float, high: float, *, kind: type = float, low_open: bool = False
              ) -> Callable[[str], float]:
    """An argparse ``type`` accepting a ``kind`` number in ``[low, high]`` (``(low, high]``).

    NaN and infinities are refused like any value outside the range.
    """
    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a {kind.__name__}") from None
        above_low = value > low if low_open else value >= low
        if not (above_low and value <= high):  # also false for NaN
            bracket = "(" if low_open else "["
            raise argparse.ArgumentTypeError(f"{text} is not within {bracket}{low:g}, {high:g}]")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its own messages
    return parse
