"""argparse types shared by the flags of every swarmtrack program (the agent, the SITL
processes, the relay, the logger and the ``swarmtrack`` command line).

Each turns one flag's text into its value, or raises ``argparse.ArgumentTypeError`` with a
one-line reason, which ``vehicle_agent.command_line.OneLineParser`` prints as
``prog: error: argument --flag: reason`` (exit status 2).
"""

from __future__ import annotations

import argparse
import math
from typing import Callable, TypeVar

from vehicle_agent.links import ConnectionStringError, Endpoint, parse_connection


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


#: ``P1,P2,...``: UDP ports.
ports = comma_separated(int, "ports", lambda port: 0 < port < 65536, "1-65535")


def floats(count: int, what: str) -> Callable[[str], tuple[float, ...]]:
    """A type: ``count`` finite comma-separated floats (``"52.1,4.3"``); ``what`` names them in the error."""

    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(p) for p in text.split(","))
        except ValueError:
            values = ()
        if len(values) != count or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return values

    return parse


def connection_of(parse: Callable[[str], Endpoint]) -> Callable[[str], str]:
    """A type: a connection string that ``parse`` accepts (it raises ``ConnectionStringError``
    otherwise: ``vehicle_agent.links.parse_connection``, or a stricter one such as the relay's
    ``udpin``-only ``listen_endpoint``), kept as text."""

    def check(text: str) -> str:
        try:
            parse(text)
        except ConnectionStringError as error:
            raise argparse.ArgumentTypeError(str(error)) from None
        return text

    return check


#: A type: any connection string (``vehicle_agent.links.parse_connection``), kept as text.
connection = connection_of(parse_connection)


def _number_above(minimum: float, inclusive: bool, what: str) -> Callable[[str], float]:
    """A type: a finite float above ``minimum`` (or from it, if ``inclusive``); ``what`` for the error."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        ok = value >= minimum if inclusive else value > minimum
        if not ok or value == math.inf:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    return parse


#: A type: a finite number > 0 (seconds, rates, speeds).
positive = _number_above(0.0, False, "a positive number")
#: A type: a finite number >= 0.
non_negative = _number_above(0.0, True, "a number >= 0")


def sysid(text: str) -> int:
    """A type: a MAVLink system id, 1-254."""
    if not text.isdigit() or not 1 <= int(text) <= 254:
        raise argparse.ArgumentTypeError(f"expected a system id 1-254, got {text!r}")
    return int(text)
