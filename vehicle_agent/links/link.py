"""What every link driver offers (one interface, a driver per transport), and sending several
frames in as few datagrams or writes as they fit."""

from __future__ import annotations

from typing import Iterable, Protocol

from vehicle_agent.links.codec import MAX_PARSED_DATAGRAM_BYTES
from vehicle_agent.links.endpoint import Endpoint
from vehicle_agent.links.stats import LinkStats

MAX_DATAGRAM = 65535
#: One ``receive()`` reads at most this many datagrams ...
MAX_DATAGRAMS_PER_READ = 256
#: ... or for at most this long (wall seconds), whichever comes first.
READ_BUDGET_S = 0.002


class Link(Protocol):
    """What every driver offers (cflib-style: one interface, a driver per transport)."""

    endpoint: Endpoint
    stats: LinkStats

    def fileno(self) -> int: ...
    def send_bytes(self, data: bytes, frames: int = 1) -> None:
        """Send ``data``, which holds ``frames`` MAVLink frames (counted as such)."""
    def receive(self, budget_s: float = READ_BUDGET_S, max_datagrams: int = MAX_DATAGRAMS_PER_READ) -> list: ...
    def close(self) -> None: ...


def pack_frames(frames: Iterable[bytes], limit_bytes: int = MAX_PARSED_DATAGRAM_BYTES) -> list[list[bytes]]:
    """``frames`` grouped, in order, into as few datagrams as possible of at most ``limit_bytes``
    each (what every receiver here parses; a frame is never split): the frames of each datagram.
    MAVLink over UDP may carry several frames in a datagram (PX4 does so; pymavlink, MAVSDK and
    QGroundControl read them), and each datagram costs a system call and a wake-up at both ends."""
    groups: list[list[bytes]] = []
    pending: list[bytes] = []
    size = 0
    for frame in frames:
        if pending and size + len(frame) > limit_bytes:
            groups.append(pending)
            pending, size = [], 0
        pending.append(frame)
        size += len(frame)
    if pending:
        groups.append(pending)
    return groups


def send_frames(link: Link, frames: Iterable[bytes]) -> None:
    """Send ``frames`` on ``link`` together, in as few datagrams as they fit (:func:`pack_frames`);
    the link counts the frames (``messages_out``) and the datagrams (``datagrams_out``)."""
    for group in pack_frames(frames):
        link.send_bytes(b"".join(group), frames=len(group))
