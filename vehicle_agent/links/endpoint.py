"""Connection strings, parsed in one place: pymavlink's spellings.

    udpin:HOST:PORT    listen on HOST:PORT; reply to whoever sent the latest packet
    udp:HOST:PORT      same as udpin (pymavlink's meaning)
    udpout:HOST:PORT   send to HOST:PORT from an ephemeral port; accept replies there
    udpbcast:ADDRESS:PORT  a broadcast group link: send every frame to ADDRESS:PORT (a broadcast
                       address such as 192.168.1.255), hear every sender on PORT, drop own echoes
                       (``vehicle_agent.links.group``; pymavlink's udpbcast instead narrows to
                       the first peer that answers)
    mcast:GROUP:PORT   a multicast group link (join GROUP, send to it, hear it); ``mcast:PORT``
                       and ``mcast:`` take pymavlink's defaults (group 239.255.145.50, port 14550)
    tcp:HOST:PORT      connect to a TCP server (e.g. ArduPilot SITL's 5760); reconnects
    /dev/ttyACM0[,BAUD] or serial:/dev/ttyACM0[:BAUD]   a serial device (default 57600 baud),
                       raw 8N1; reopened if it goes away (a USB autopilot rebooting)
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass

DEFAULT_BAUD = 57600
#: pymavlink's ``mcast:`` defaults.
DEFAULT_MULTICAST_GROUP = "239.255.145.50"
DEFAULT_MULTICAST_PORT = 14550


class ConnectionStringError(ValueError):
    """A connection string that no driver accepts; the message is one line."""


@dataclass(frozen=True)
class Endpoint:
    """A parsed connection string."""

    kind: str  # "udpin" | "udpout" | "udpbcast" | "mcast" | "tcp" | "serial"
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
    if kind == "mcast" and sep and not _HOST_PORT.match(rest):  # pymavlink's short forms
        rest = f"{DEFAULT_MULTICAST_GROUP}:{rest or DEFAULT_MULTICAST_PORT}"
    if not sep:
        raise ConnectionStringError(
            f"connection string {original!r} has no transport; use udpin:HOST:PORT, udpout:HOST:PORT, "
            "tcp:HOST:PORT or a serial device such as /dev/ttyACM0,57600"
        )
    kind = {"udp": "udpin"}.get(kind, kind)
    if kind not in ("udpin", "udpout", "udpbcast", "mcast", "tcp"):
        raise ConnectionStringError(
            f"connection string {original!r}: unknown transport {kind!r} "
            "(expected udpin, udpout, udp, udpbcast, mcast, tcp or a serial device)"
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
    if kind in ("udpbcast", "mcast"):
        check_group_address(kind, match["host"], original)
    return Endpoint(kind=kind, host=host, port=port)


def _serial(device: str, baud: str, original: str) -> Endpoint:
    if not device:
        raise ConnectionStringError(f"connection string {original!r}: no serial device")
    if baud and not baud.isdigit():
        raise ConnectionStringError(f"connection string {original!r}: baud rate {baud!r} is not a number")
    return Endpoint(kind="serial", device=device, baud=int(baud) if baud else DEFAULT_BAUD)


def check_group_address(kind: str, host: str, original: str) -> None:
    """Raise :class:`ConnectionStringError` unless ``host`` (an IPv4 literal) suits ``kind``:
    a multicast group (224.0.0.0/4) for ``mcast``; for ``udpbcast`` any address but the
    unspecified one and a multicast group.  A host name is left for the link to resolve."""
    if not host:
        raise ConnectionStringError(f"connection string {original!r}: {kind} needs an address, {kind}:ADDRESS:PORT")
    try:
        address = ipaddress.IPv4Address(host)
    except ValueError:
        return
    if kind == "mcast" and not address.is_multicast:
        raise ConnectionStringError(f"connection string {original!r}: {host} is not a multicast group (224.0.0.0/4)")
    if kind == "udpbcast" and (address.is_multicast or address.is_unspecified):
        raise ConnectionStringError(
            f"connection string {original!r}: udpbcast needs a broadcast address such as 192.168.1.255 "
            f"or 255.255.255.255, not {host}")
