"""MAVLink links: connection strings parsed in one place, one small driver per transport.

Connection strings are pymavlink's:

    udpin:HOST:PORT    listen on HOST:PORT; reply to whoever sent the latest packet
    udp:HOST:PORT      same as udpin (pymavlink's meaning)
    udpout:HOST:PORT   send to HOST:PORT from an ephemeral port; accept replies there
    tcp:HOST:PORT      connect to a TCP server (e.g. ArduPilot SITL's 5760)
    /dev/ttyACM0[,BAUD] or serial:/dev/ttyACM0[:BAUD]   a serial device (default 57600 baud)

What goes over the wire is MAVLink 2 (pymavlink's ``v20.common`` dialect does the framing and
the CRCs).  UDP datagrams are decoded one by one: a corrupt or truncated datagram is counted
(``stats.bad_frames``) and dropped, and never desynchronises the next one.  Each link keeps its
own counters (``LinkStats``).  No module-level state, no environment variables.
"""

from __future__ import annotations

import errno
import os
import re
import socket
from dataclasses import dataclass, field
from typing import Protocol

from pymavlink.dialects.v20 import common as mavlink2

DEFAULT_BAUD = 57600
MAX_DATAGRAM = 65535
#: Receive queue per UDP link (the kernel caps it at net.core.rmem_max unless we may force it).
RECEIVE_BUFFER_BYTES = 8 << 20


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


@dataclass
class LinkStats:
    """Counters of one link.  ``bad_frames`` counts undecodable byte runs (bad CRC, bad
    prefix, truncated frame); they are dropped."""

    datagrams_in: int = 0
    bytes_in: int = 0
    messages_in: int = 0
    bad_frames: int = 0
    messages_out: int = 0
    send_errors: int = 0
    by_type_in: dict[str, int] = field(default_factory=dict)

    def totals(self) -> dict[str, int]:
        """The counters without the per-type breakdown (what processes log on exit)."""
        return {k: v for k, v in vars(self).items() if k != "by_type_in"}


class FrameDecoder:
    """MAVLink 2 (and 1) frame decoder around pymavlink's parser, with robust parsing on."""

    def __init__(self) -> None:
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True

    def decode(self, data: bytes, stats: LinkStats) -> list:
        """Decode bytes from a stream; partial frames wait for the next call."""
        messages = []
        for msg in self._mav.parse_buffer(data) or ():
            if isinstance(msg, mavlink2.MAVLink_bad_data):
                stats.bad_frames += 1
                continue
            messages.append(msg)
            stats.messages_in += 1
            name = msg.get_type()
            stats.by_type_in[name] = stats.by_type_in.get(name, 0) + 1
        return messages

    def decode_datagram(self, data: bytes, stats: LinkStats) -> list:
        """Decode one self-contained datagram; leftovers are a truncated frame: counted, dropped."""
        messages = self.decode(data, stats)
        if self._mav.buf_len() > 0:
            stats.bad_frames += 1
        # Reset the parser (pymavlink keeps partial frames across calls; a datagram never
        # continues in the next one).  tests/vehicle_agent/test_links.py guards these names.
        self._mav.buf = bytearray()
        self._mav.buf_index = 0
        self._mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        return messages


class Link(Protocol):
    """What every driver offers (cflib-style: one interface, a driver per transport)."""

    endpoint: Endpoint
    stats: LinkStats

    def fileno(self) -> int: ...
    def send_bytes(self, data: bytes) -> None: ...
    def receive(self) -> list: ...
    def close(self) -> None: ...


class UdpLink:
    """``udpin`` (bind, reply to the latest sender) or ``udpout`` (fixed destination)."""

    def __init__(self, endpoint: Endpoint) -> None:
        if endpoint.kind not in ("udpin", "udpout"):
            raise ConnectionStringError(f"{endpoint} is not a UDP connection string")
        self.endpoint = endpoint
        self.stats = LinkStats()
        self._decoder = FrameDecoder()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        try:  # a deep receive queue rides out a busy receiver; FORCE needs CAP_NET_ADMIN
            self._sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), RECEIVE_BUFFER_BYTES)
        except OSError:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        try:
            if endpoint.kind == "udpin":
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self._sock.bind((endpoint.host, endpoint.port))
                self.remote: tuple[str, int] | None = None
            else:
                self._sock.bind(("0.0.0.0" if endpoint.host != "127.0.0.1" else "127.0.0.1", 0))
                self.remote = (socket.gethostbyname(endpoint.host), endpoint.port)
        except OSError as error:
            self._sock.close()
            raise ConnectionStringError(f"{endpoint}: cannot open ({os.strerror(error.errno) if error.errno else error})") from None

    @property
    def local_address(self) -> tuple[str, int]:
        return self._sock.getsockname()

    def fileno(self) -> int:
        return self._sock.fileno()

    def send_bytes(self, data: bytes) -> None:
        if self.remote is None:
            return  # udpin: nobody has spoken to us yet
        try:
            self._sock.sendto(data, self.remote)
            self.stats.messages_out += 1
        except OSError as error:
            # ECONNREFUSED (nobody listening yet), ENOBUFS, EAGAIN: count, keep going.
            if error.errno not in (errno.ECONNREFUSED, errno.ENOBUFS, errno.EAGAIN, errno.ENETUNREACH, errno.EPERM):
                raise
            self.stats.send_errors += 1

    def receive(self) -> list:
        """Every message waiting on the socket (non-blocking)."""
        messages = []
        while True:
            try:
                data, sender = self._sock.recvfrom(MAX_DATAGRAM)
            except BlockingIOError:
                break
            except ConnectionRefusedError:
                continue  # an ICMP port-unreachable from an earlier send
            self.stats.datagrams_in += 1
            self.stats.bytes_in += len(data)
            decoded = self._decoder.decode_datagram(data, self.stats)
            if decoded:
                if self.endpoint.kind == "udpin":
                    self.remote = sender
                messages.extend(decoded)
        return messages

    def close(self) -> None:
        self._sock.close()


def open_link(text_or_endpoint: str | Endpoint) -> UdpLink:
    """Open a link from a connection string.  UDP today; TCP and serial come with the agent's
    real-autopilot profiles and are refused here with a clear error until then."""
    endpoint = text_or_endpoint if isinstance(text_or_endpoint, Endpoint) else parse_connection(text_or_endpoint)
    if endpoint.kind in ("udpin", "udpout"):
        return UdpLink(endpoint)
    raise ConnectionStringError(f"{endpoint}: {endpoint.kind} links are not supported yet (use udpin/udpout)")


class MavlinkEncoder:
    """Packs messages as one MAVLink 2 system/component (sequence numbers per encoder)."""

    def __init__(self, system_id: int, component_id: int) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self._mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)

    def pack(self, message) -> bytes:
        return message.pack(self._mav)
