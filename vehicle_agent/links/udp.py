"""UDP links (``udpin``, ``udpout``) and the kernel-stamped datagram read every process uses.

UDP datagrams are decoded one by one: a corrupt or truncated datagram is counted
(``stats.bad_frames``, by reason) and dropped, and never desynchronises the next one.  Reading is
bounded (``vehicle_agent.links.link``: ``MAX_DATAGRAMS_PER_READ``, ``READ_BUDGET_S``); what
overflows the kernel's receive queue is counted by the kernel (SO_RXQ_OVFL, Linux) and reported
as ``stats.kernel_drops``.
"""

from __future__ import annotations

import errno
import os
import socket
import struct
import sys
import time
from typing import Callable

from vehicle_agent.links.codec import FrameDecoder
from vehicle_agent.links.endpoint import ConnectionStringError, Endpoint
from vehicle_agent.links.link import MAX_DATAGRAM, MAX_DATAGRAMS_PER_READ, READ_BUDGET_S
from vehicle_agent.links.stats import LinkStats
from vehicle_agent.signing import SigningKey

#: udpin: a live remote (heard within this many wall seconds) is not replaced by a new sender.
REMOTE_HOLD_S = 2.0
#: Receive queue per UDP link (the kernel caps it at net.core.rmem_max unless we may force it).
RECEIVE_BUFFER_BYTES = 8 << 20
_LINUX = sys.platform.startswith("linux")
#: SO_TIMESTAMPNS (Linux): the kernel stamps each datagram's arrival (CLOCK_REALTIME, timespec).
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if _LINUX else None)
#: SO_RXQ_OVFL (Linux): each datagram carries the socket's count of datagrams dropped so far.
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if _LINUX else None)
ANCILLARY_BYTES = 256
#: A kernel receive stamp older than this (wall s), or in the future, is not believed.  A logger
#: that falls seconds behind (or drains its queue at a stop) still dates each datagram by its stamp.
MAX_STAMP_AGE_S = 30.0


def enable_receive_metadata(sock: socket.socket, kernel_stamps: bool = True) -> tuple[bool, bool]:
    """Ask the kernel to attach, to each datagram, its receive stamp (SO_TIMESTAMPNS, if
    ``kernel_stamps``) and the socket's drop count (SO_RXQ_OVFL); ``(stamps, drops)`` granted."""
    granted = []
    for option, wanted in ((SO_TIMESTAMPNS, kernel_stamps), (SO_RXQ_OVFL, True)):
        ok = False
        if wanted and option is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, option, 1)
                ok = True
            except OSError:
                pass
        granted.append(ok)
    return granted[0], granted[1]


def receive_metadata(ancillary) -> tuple[float | None, int | None]:
    """``(kernel receive stamp in UNIX s, cumulative kernel drop count)`` from ``recvmsg``'s
    ancillary data (None for what is not there)."""
    stamp_s = drops = None
    for level, kind, payload in ancillary:
        if level != socket.SOL_SOCKET:
            continue
        if kind == SO_TIMESTAMPNS and len(payload) >= 16:
            seconds, nanoseconds = struct.unpack("qq", payload[:16])
            stamp_s = seconds + nanoseconds * 1e-9
        elif kind == SO_RXQ_OVFL and len(payload) >= 4:
            drops = struct.unpack("I", payload[:4])[0]
    return stamp_s, drops


class DatagramReader:
    """Non-blocking reads of one UDP socket, each datagram with its sender and its arrival on the
    caller's ``timer``: the one kernel-stamped read of every process (agents' links, the relay,
    the logger).

    With kernel stamps (SO_TIMESTAMPNS, Linux) the arrival is the kernel's: the stamp's age on the
    real-time clock (``realtime() - stamp``, both clocks read together right after the read) times
    ``timer_rate`` (the timer's seconds per wall second: a mission clock's speed-up) is taken off
    the timer's reading, so that a reader that wakes up late, or is busy, still dates each datagram
    by when it came.  A stamp older than ``MAX_STAMP_AGE_S`` or in the future (the real-time
    clock was stepped) is not believed; then, and without stamps, the arrival is the read's.  The
    kernel's count of datagrams dropped on a full receive queue (SO_RXQ_OVFL) is kept in
    ``kernel_drops``; ``stamped`` counts the arrivals that came from a stamp."""

    def __init__(self, sock: socket.socket, timer: Callable[[], float] = time.time,
                 realtime: Callable[[], float] = time.time, timer_rate: float = 1.0, kernel_stamps: bool = True) -> None:
        self.sock = sock
        self.timer = timer
        self.realtime = realtime
        self.timer_rate = timer_rate
        self.kernel_stamps, _ = enable_receive_metadata(sock, kernel_stamps)
        self.stamped = 0
        self.kernel_drops = 0
        #: One receive buffer for the reader's life (``recvmsg`` would allocate 64 KiB a call, and
        #: once more for the call that finds the queue empty).
        self._buffer = memoryview(bytearray(MAX_DATAGRAM))
        self._into = [self._buffer]

    def enable_kernel_stamps(self) -> bool:
        """Turn kernel receive stamps on; whether they were granted."""
        self.kernel_stamps, _ = enable_receive_metadata(self.sock, kernel_stamps=True)
        return self.kernel_stamps

    def read(self) -> tuple[bytes, tuple[str, int], float] | None:
        """The next waiting datagram as (data, sender, arrival on ``timer``), or None."""
        while True:
            try:
                size, ancillary, _, sender = self.sock.recvmsg_into(self._into, ANCILLARY_BYTES)
            except BlockingIOError:
                return None
            except ConnectionRefusedError:
                continue  # an ICMP port-unreachable for an earlier send
            arrival, realtime_s = self.timer(), self.realtime()  # together: a preemption between skews the age
            stamp_s, drops = receive_metadata(ancillary)
            if drops is not None:
                self.kernel_drops = drops
            if stamp_s is not None and self.kernel_stamps:
                age_s = realtime_s - stamp_s
                if 0.0 <= age_s < MAX_STAMP_AGE_S:
                    arrival -= age_s * self.timer_rate
                    self.stamped += 1
            return self._buffer[:size].tobytes(), sender, arrival


class UdpLink:
    """``udpin`` (bind, reply to the latest sender of a valid frame; a live one, heard within
    ``REMOTE_HOLD_S``, keeps its place, so a stranger cannot take the link over) or ``udpout``
    (fixed destination)."""

    KINDS: tuple[str, ...] = ("udpin", "udpout")

    def __init__(self, endpoint: Endpoint, signing: SigningKey | None = None) -> None:
        if endpoint.kind not in self.KINDS:
            raise ConnectionStringError(f"{endpoint} is not a {' or '.join(self.KINDS)} connection string")
        self.endpoint = endpoint
        self.stats = LinkStats()
        self._decoder = FrameDecoder(signing=signing)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        try:  # a deep receive queue rides out a busy receiver; FORCE needs CAP_NET_ADMIN
            self._sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), RECEIVE_BUFFER_BYTES)
        except OSError:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        self._reader = DatagramReader(self._sock, kernel_stamps=False)  # arrivals in UNIX s
        self._remote_heard_s = -float("inf")
        #: The address our own sends come from, where the link hears them back (a group link's
        #: own echoes); None: a point-to-point link, which never hears itself.
        self.own_address: tuple[str, int] | None = None
        self.remote: tuple[str, int] | None = None  # where sends go (udpin: the latest live sender)
        self._open(endpoint)

    def _open(self, endpoint: Endpoint) -> None:
        """Bind (and for ``udpout`` aim) the socket; a one-line :class:`ConnectionStringError`."""
        try:
            if endpoint.kind == "udpin":
                # No SO_REUSEADDR: on Linux it lets a second UDP socket bind a port in use and
                # silently take its traffic; a port in use is an error ("Address already in use").
                self._sock.bind((endpoint.host, endpoint.port))
            else:
                self._sock.bind(("0.0.0.0" if endpoint.host != "127.0.0.1" else "127.0.0.1", 0))
                self.remote = (socket.gethostbyname(endpoint.host), endpoint.port)
        except socket.gaierror as error:
            self._sock.close()
            raise ConnectionStringError(f"{endpoint}: cannot resolve host {endpoint.host!r} ({error.strerror})") from None
        except OSError as error:
            self._sock.close()
            raise ConnectionStringError(f"{endpoint}: cannot open ({os.strerror(error.errno) if error.errno else error})") from None

    @property
    def local_address(self) -> tuple[str, int]:
        return self._sock.getsockname()

    @property
    def kernel_stamps(self) -> bool:
        """Whether :meth:`receive`'s ``arrivals`` are the kernel's receive stamps."""
        return self._reader.kernel_stamps

    def enable_kernel_stamps(self) -> bool:
        """Have the kernel stamp each datagram's arrival (SO_TIMESTAMPNS, Linux), for
        :meth:`receive`'s ``arrivals``; whether it was granted."""
        return self._reader.enable_kernel_stamps()

    def fileno(self) -> int:
        return self._sock.fileno()

    def send_bytes(self, data: bytes, frames: int = 1) -> None:
        self._send(self._sock, data, frames)

    def _send(self, sock: socket.socket, data: bytes, frames: int) -> None:
        """Send ``data`` (``frames`` frames) to ``remote`` from ``sock``, counting it (or the error)."""
        if self.remote is None:
            return  # udpin: nobody has spoken to us yet
        try:
            sock.sendto(data, self.remote)
            self.stats.messages_out += frames
            self.stats.datagrams_out += 1
        except OSError as error:
            # ECONNREFUSED (nobody listening yet), ENOBUFS, EAGAIN: count, keep going.
            if error.errno not in (errno.ECONNREFUSED, errno.ENOBUFS, errno.EAGAIN, errno.ENETUNREACH, errno.EPERM):
                raise
            self.stats.send_errors += 1

    def receive(self, budget_s: float = READ_BUDGET_S, max_datagrams: int = MAX_DATAGRAMS_PER_READ,
                arrivals: list[float] | None = None) -> list:
        """The messages of the datagrams waiting on the socket (non-blocking): at most
        ``max_datagrams`` datagrams, and no more once ``budget_s`` wall seconds have passed; the
        rest stay queued for the next call.  With ``arrivals``, each message's arrival (UNIX s:
        its datagram's kernel stamp after :meth:`enable_kernel_stamps`, else the read time) is
        appended to it."""
        messages = []
        deadline_s = time.monotonic() + budget_s
        reader = self._reader
        for _ in range(max_datagrams):
            datagram = reader.read()
            if datagram is None:
                break
            data, sender, arrival_unix_s = datagram
            self.stats.kernel_drops = reader.kernel_drops
            if sender == self.own_address:
                self.stats.echoes += 1  # a group link hears its own sends: not decoded, not a message
                continue
            decoded = self._decoder.decode_datagram(data, self.stats)
            if decoded and self.endpoint.kind == "udpin":
                self._follow(sender)
            messages.extend(decoded)
            if arrivals is not None:
                arrivals.extend([arrival_unix_s] * len(decoded))
            if time.monotonic() >= deadline_s:
                break
        return messages

    def _follow(self, sender: tuple[str, int]) -> None:
        """udpin: reply to ``sender`` from now on, unless the current remote is still live."""
        now_s = time.monotonic()
        if sender != self.remote and self.remote is not None and now_s - self._remote_heard_s <= REMOTE_HOLD_S:
            self.stats.other_senders += 1
            return
        self.remote = sender
        self._remote_heard_s = now_s

    def close(self) -> None:
        self._sock.close()
