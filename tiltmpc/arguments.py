"""Command-line values checked at parse time, shared by tiltmpc's and the drivers' parsers.

argparse calls a ``type`` with the flag's text; an ``ArgumentTypeError`` becomes a usage error
(exit 2) that names the flag, the value and the bound, where a bare ``int`` would let a value
through that fails later with a traceback (a negative numpy seed, an int32 overflow in struct).
"""
from __future__ import annotations

import argparse
from typing import Callable


def whole_number(flag: str, lo: int, hi: int | None = None, note: str = "") -> Callable[[str], int]:
    """An argparse ``type`` for ``flag``: a whole number in [lo, hi] (no upper bound if ``hi`` is
    None); ``note`` says what the bound is, after the message."""
    tail = f" ({note})" if note else ""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} {text!r} is not a whole number{tail}") from None
        if hi is None and v < lo:
            raise argparse.ArgumentTypeError(f"{flag} {v} must be a whole number >= {lo}{tail}")
        if hi is not None and not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{flag} {v} must lie in [{lo}, {hi}]{tail}")
        return v
    return parse


#: a noise seed (numpy's generators take no negative seed)
SEED = whole_number("--seed", 0, note="numpy takes no negative seed")
