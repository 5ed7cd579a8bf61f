"""Free loopback UDP ports for a mission's links, and the slots of missions run side by side.

Ports are free loopback ports picked at start (so missions can run side by side), below the
kernel's ephemeral range (so that no child's ``udpout`` link takes one before its listener binds
it: a port in use is an error, ``vehicle_agent.links``).

Missions started at once on one machine (``swarmtrack campaign``: a Dask worker each) could still
draw the same free port before either binds it.  Each such mission gets a *slot* of its own
(:func:`claim_slot`: the lowest number whose lock file no live process holds on this machine) and
flies in it through two environment variables that ``mission run`` reads here:
``SWARMTRACK_PORT_RANGE=LO-HI`` (its UDP ports from ``[LO, HI)``: :func:`slot_ports`) and
``SWARMTRACK_FIRST_INSTANCE=I`` (real autopilots' SITL instances from I up, whose TCP/UDP ports
are fixed by the instance number: ``sitl.real_autopilots``).
"""

from __future__ import annotations

import fcntl
import os
import random
import socket
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from vehicle_agent.mission import MissionError

#: Planned ports are drawn from below the kernel's ephemeral range, from here up.
PLANNED_PORT_MIN = 20000
EPHEMERAL_RANGE_FILE = "/proc/sys/net/ipv4/ip_local_port_range"
#: ``LO-HI``: draw a mission's planned UDP ports from [LO, HI) (a campaign slot's range).
PORT_RANGE_VARIABLE = "SWARMTRACK_PORT_RANGE"
#: ``I``: a real-autopilot team's SITL instances are I, I+1, ... (default 0).
FIRST_INSTANCE_VARIABLE = "SWARMTRACK_FIRST_INSTANCE"
#: Ports of one slot: a team of N plans 2 N + 2, so up to 499 vehicles a slot.
SLOT_PORTS = 1000
#: Where the slots' lock files are (one folder per user, on this machine).
SLOT_LOCK_DIR = Path(tempfile.gettempdir()) / f"swarmtrack-slots-{os.getuid() if hasattr(os, 'getuid') else 0}"


def ephemeral_port_min() -> int | None:
    """The lowest port the kernel hands out for ``bind(port 0)`` (Linux), or None."""
    try:
        with open(EPHEMERAL_RANGE_FILE, encoding="ascii") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def port_range_from_environment() -> tuple[int, int] | None:
    """``SWARMTRACK_PORT_RANGE`` as ``(lo, hi)``, or None when unset; a bad value is a one-line
    :class:`MissionError`."""
    value = os.environ.get(PORT_RANGE_VARIABLE, "").strip()
    if not value:
        return None
    lo_text, _, hi_text = value.partition("-")
    if not (lo_text.isdigit() and hi_text.isdigit() and 1024 <= int(lo_text) < int(hi_text) <= 65536):
        raise MissionError(PORT_RANGE_VARIABLE, "", f"expected LO-HI with 1024 <= LO < HI <= 65536, got {value!r}")
    return int(lo_text), int(hi_text)


def first_instance() -> int:
    """``SWARMTRACK_FIRST_INSTANCE`` (real autopilots' first SITL instance number), default 0."""
    value = os.environ.get(FIRST_INSTANCE_VARIABLE, "").strip()
    if not value:
        return 0
    if not value.isdigit():
        raise MissionError(FIRST_INSTANCE_VARIABLE, "", f"expected a whole number >= 0, got {value!r}")
    return int(value)


def slot_count() -> int:
    """How many slots fit below the ephemeral range (at least 1)."""
    top = ephemeral_port_min() or 32768
    return max(1, (top - PLANNED_PORT_MIN) // SLOT_PORTS)


def slot_ports(slot: int) -> tuple[int, int]:
    """Slot ``slot``'s UDP ports, ``[lo, hi)``."""
    if not 0 <= slot < slot_count():
        raise ValueError(f"slot {slot} outside 0..{slot_count() - 1}")
    lo = PLANNED_PORT_MIN + SLOT_PORTS * slot
    return lo, lo + SLOT_PORTS


def slot_environment(slot: int, vehicles: int) -> dict[str, str]:
    """The environment variables of a mission flown in slot ``slot``: its port range and its
    real autopilots' first instance (``slot * vehicles``: slots' instances never overlap)."""
    lo, hi = slot_ports(slot)
    return {PORT_RANGE_VARIABLE: f"{lo}-{hi}", FIRST_INSTANCE_VARIABLE: str(slot * vehicles)}


@contextmanager
def claim_slot(lock_dir: Path | None = None) -> Iterator[int]:
    """Hold the lowest free slot of this machine meanwhile: an exclusive ``flock`` on
    ``slot-K.lock``, which the kernel releases when its holder exits, however it exits (so a
    killed campaign leaves no slot taken).  ``OSError`` when every slot is held."""
    folder = lock_dir or SLOT_LOCK_DIR
    folder.mkdir(parents=True, exist_ok=True)
    for slot in range(slot_count()):
        stream = open(folder / f"slot-{slot}.lock", "a+b")
        try:
            fcntl.flock(stream, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            stream.close()
            continue
        try:
            yield slot
        finally:
            fcntl.flock(stream, fcntl.LOCK_UN)
            stream.close()
        return
    raise OSError(f"all {slot_count()} mission slots of this machine are in use ({folder})")


def free_udp_ports(count: int, rng: random.Random | None = None,
                   port_range: tuple[int, int] | None = None) -> list[int]:
    """``count`` distinct free UDP ports on 127.0.0.1 (held open together, then released).

    ``port_range`` ``(lo, hi)`` (default: ``SWARMTRACK_PORT_RANGE``, when set): only from
    ``[lo, hi)``, drawn as below; ``OSError`` if fewer than ``count`` are free there.

    They are picked below the kernel's ephemeral range (Linux), drawn at random from
    ``PLANNED_PORT_MIN`` up (sparse, so that two missions planned at once seldom pick the same),
    then, if draws keep hitting ports in use, taken in order: every ``udpout`` link of the mission
    binds an ephemeral port as its children start, and one that took a port planned for a
    listener not yet started would make that listener fail (Address already in use).  Only
    where there is no such range, or it is too small for ``count``, does the kernel pick them.
    (This used to hand the choice to the kernel from 128 ports on, inside the ephemeral range, and
    a team of 100 did not start: an agent's planned port was taken by another's udpout link.)"""
    rng = rng or random.Random()
    port_range = port_range or port_range_from_environment()
    low, top = port_range if port_range else (PLANNED_PORT_MIN, ephemeral_port_min())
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
        if port_range is None and (top is None or top - low < 2 * count):
            while len(sockets) < count:
                take(0)
        else:
            draws = 0
            while len(sockets) < count and draws < 20 * count:
                draws += 1
                take(rng.randrange(low, top))
            port = rng.randrange(low, top)
            for _ in range(top - low):  # (the rest in order, wrapping round)
                if len(sockets) >= count:
                    break
                take(port)
                port = low if port + 1 >= top else port + 1
            if len(sockets) < count:
                raise OSError(f"fewer than {count} free UDP ports in {low}-{top} on 127.0.0.1")
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()
