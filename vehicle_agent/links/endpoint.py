"""Connection strings, parsed in one place: pymavlink's spellings.

    udpin:HOST:PORT    listen on HOST:PORT; reply to whoever sent the latest packet
    udp:HOST:PORT      same as udpin (pymavlink's meaning)
    udpout:HOST:PORT   send to HOST:PORT from an ephemeral port; accept replies there
    tcp:HOST:PORT      connect to a TCP server (e.g. ArduPilot SITL's 5760); reconnects
    /dev/ttyACM0[,BAUD] or serial:/dev/ttyACM0[:BAUD]   a serial device (default 57600 baud),
                       raw 8N1; reopened if it goes away (a USB autopilot rebooting)
"""

from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_BAUD = 57600


class ConnectionStringError(ValueError):
    """A connection string that no driver accepts; the message is one line."""


@dataclass(frozen=True)
class Endpoint:
    """A parsed connection string."""

    kind: str  # "udpin" | "udpout" | "tcp" | "serial"
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


_HOST_PORT = re.compile(r"^(?P<host>[^:\s]*):(?P<port>\d{1,5})$")


def parse_connection(text: str) -> Endpoint:
    """Parse a pymavlink-style connection string, or raise :class:`ConnectionStringError`."""
    original = text
    text = text.strip()
    if text.startswith("serial:"):
        rest = text[len("serial:"):]
        device, _, baud = rest.rpartition(":") if ":" in rest else (rest, "", "")
        return _serial(device, baud, original)
    if text.startswith("/") or text.upper().startswith("COM"):
        device, _, baud = text.partition(",")
        return _serial(device, baud, original)
    kind, sep, rest = text.partition(":")
    if not sep:
        raise ConnectionStringError(
            f"connection string {original!r} has no transport; use udpin:HOST:PORT, udpout:HOST:PORT, "
            "tcp:HOST:PORT or a serial device such as /dev/ttyACM0,57600"
        )
    kind = {"udp": "udpin"}.get(kind, kind)
    if kind not in ("udpin", "udpout", "tcp"):
        raise ConnectionStringError(
            f"connection string {original!r}: unknown transport {kind!r} (expected udpin, udpout, udp, tcp or a serial device)"
        )
    match = _HOST_PORT.match(rest)
    if not match:
        raise ConnectionStringError(f"connection string {original!r}: expected {kind}:HOST:PORT")
    port = int(match["port"])
    if not 0 < port < 65536:
        raise ConnectionStringError(f"connection string {original!r}: port {port} is out of range 1-65535")
    host = match["host"] or ("0.0.0.0" if kind == "udpin" else "127.0.0.1")
    if kind != "udpin" and host == "0.0.0.0":
        raise ConnectionStringError(f"connection string {original!r}: {kind} needs a destination host, not 0.0.0.0")
    return Endpoint(kind=kind, host=host, port=port)


def _serial(device: str, baud: str, original: str) -> Endpoint:
    if not device:
        raise ConnectionStringError(f"connection string {original!r}: no serial device")
    if baud and not baud.isdigit():
        raise ConnectionStringError(f"connection string {original!r}: baud rate {baud!r} is not a number")
    return Endpoint(kind="serial", device=device, baud=int(baud) if baud else DEFAULT_BAUD)
