"""Free loopback UDP ports for a mission's links.

Ports are free loopback ports picked at start (so missions can run side by side), below the
kernel's ephemeral range (so that no child's ``udpout`` link takes one before its listener binds
it: a port in use is an error, ``vehicle_agent.links``).
"""

from __future__ import annotations

import random
import socket



#: Planned ports are drawn from below the kernel's ephemeral range, from here up.
PLANNED_PORT_MIN = 20000
EPHEMERAL_RANGE_FILE = "/proc/sys/net/ipv4/ip_local_port_range"


def ephemeral_port_min() -> int | None:
    """The lowest port the kernel hands out for ``bind(port 0)`` (Linux), or None."""
    try:
        with open(EPHEMERAL_RANGE_FILE, encoding="ascii") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def free_udp_ports(count: int, rng: random.Random | None = None) -> list[int]:
    """``count`` distinct free UDP ports on 127.0.0.1 (held open together, then released).

    They are picked below the kernel's ephemeral range (Linux), drawn at random from
    ``PLANNED_PORT_MIN`` up (sparse, so that two missions planned at once seldom pick the same),
    then, if draws keep hitting ports in use, taken in order: every ``udpout`` link of the mission
    binds an ephemeral port as its children start, and one that took a port planned for a
    listener not yet started would make that listener fail (Address already in use).  Only
    where there is no such range, or it is too small for ``count``, does the kernel pick them.
    (This used to hand the choice to the kernel from 128 ports on, inside the ephemeral range, and
    a team of 100 did not start: an agent's planned port was taken by another's udpout link.)"""
    rng = rng or random.Random()
    top = ephemeral_port_min()
    sockets: list[socket.socket] = []

    def take(port: int) -> bool:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:  # in use (or already ours)
            s.close()
            return False
        sockets.append(s)
        return True

    try:
        if top is None or top - PLANNED_PORT_MIN < 2 * count:
            while len(sockets) < count:
                take(0)
        else:
            draws = 0
            while len(sockets) < count and draws < 20 * count:
                draws += 1
                take(rng.randrange(PLANNED_PORT_MIN, top))
            port = rng.randrange(PLANNED_PORT_MIN, top)
            for _ in range(top - PLANNED_PORT_MIN):  # (the rest in order, wrapping round)
                if len(sockets) >= count:
                    break
                take(port)
                port = PLANNED_PORT_MIN if port + 1 >= top else port + 1
            if len(sockets) < count:
                raise OSError(f"fewer than {count} free UDP ports below {top} on 127.0.0.1")
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()
