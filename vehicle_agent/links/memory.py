"""In-process links: two ends that carry datagrams between two objects of one process, through
the same codec and counters as a UDP link (``vehicle_agent.links.udp``), with no socket.

For driving the agent's core (``vehicle_agent.agent.Agent``) against the socket-free kinematic
autopilot (``sitl.kinematic_autopilot``) on a manual clock: a whole start-up, or a pilot's
takeover, in a fraction of a second, with every byte through the real encoders and decoder.  A memory
link has no descriptor to wait on (``fileno()`` is -1): drive its owner with ``step()``.

    agent_end, autopilot_end = MemoryLink.pair("memory:agent1-autopilot")
"""

from __future__ import annotations

from collections import deque

from vehicle_agent.links.codec import FrameDecoder
from vehicle_agent.links.endpoint import Endpoint
from vehicle_agent.links.link import MAX_DATAGRAMS_PER_READ, READ_BUDGET_S
from vehicle_agent.links.stats import LinkStats
from vehicle_agent.signing import SigningKey


class MemoryLink:
    """One end of an in-process link: :meth:`send_bytes` queues a datagram at the other end,
    :meth:`receive` decodes this end's queue (at most ``max_datagrams`` a call), both counted in
    ``stats`` as a UDP link counts them."""

    def __init__(self, endpoint: Endpoint, signing: SigningKey | None = None) -> None:
        self.endpoint = endpoint
        self.stats = LinkStats()
        self._decoder = FrameDecoder(signing=signing)
        self._inbox: deque[bytes] = deque()
        self._peer: MemoryLink | None = None

    @classmethod
    def pair(cls, name: str = "memory", signing: SigningKey | None = None) -> tuple[MemoryLink, MemoryLink]:
        """Two connected ends, named ``name`` (shown as the link's endpoint in counters)."""
        a, b = cls(Endpoint("memory", name, 0), signing), cls(Endpoint("memory", name, 1), signing)
        a._peer, b._peer = b, a
        return a, b

    def fileno(self) -> int:
        return -1

    def send_bytes(self, data: bytes, frames: int = 1) -> None:
        """Queue ``data`` (holding ``frames`` MAVLink frames) at the other end; nothing once closed."""
        if self._peer is None:
            return
        self._peer._inbox.append(bytes(data))
        self.stats.messages_out += frames
        self.stats.datagrams_out += 1

    def receive(self, budget_s: float = READ_BUDGET_S, max_datagrams: int = MAX_DATAGRAMS_PER_READ) -> list:
        """The messages of the datagrams queued here, oldest first (``budget_s`` is not needed:
        nothing blocks)."""
        messages = []
        for _ in range(max_datagrams):
            if not self._inbox:
                break
            messages.extend(self._decoder.decode_datagram(self._inbox.popleft(), self.stats))
        return messages

    def pending(self) -> int:
        """Datagrams queued here and not read yet."""
        return len(self._inbox)

    def close(self) -> None:
        self._peer = None
        self._inbox.clear()
