"""Command-line values shared by the benchmarks."""

from __future__ import annotations

import argparse
from typing import Callable, TypeVar

T = TypeVar("T")


def comma_separated(convert: Callable[[str], T], what: str, valid: Callable[[T], bool],
                    requirement: str) -> Callable[[str], tuple[T, ...]]:
    """An argparse ``type``: ``"a,b,c"`` -> ``(convert(a), ...)``, at least one, each ``valid``
    (else ``"WHAT must be REQUIREMENT"``)."""
    def parse(text: str) -> tuple[T, ...]:
        try:
            values = tuple(convert(part) for part in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated {what}, got {text!r}") from None
        if not values or not all(valid(v) for v in values):
            raise argparse.ArgumentTypeError(f"{what} must be {requirement}, got {text!r}")
        return values
    return parse
