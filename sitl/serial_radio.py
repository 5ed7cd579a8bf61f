"""``python -m sitl.serial_radio``: a multipoint serial radio (an RFD900x multipoint network, a
SiK mesh) as pseudo-terminals, so that agents can fly with a serial device as their swarm link.

Each member of the team gets a serial port (``/dev/pts/N``); what one member writes goes on the
air and comes out of every other member's port, never its own.  The air is shared: writes are
sent whole, one after the other in the order they came, at ``air_rate_bytes_s`` for all members
together (a radio's air data rate, not its serial baud), so a team that writes more than the air
carries falls behind and, past ``queue_limit_bytes`` waiting, loses whole writes (counted).
:class:`SerialRadioCore` is that air without file descriptors; :func:`run_serial_radio` puts it
between the pseudo-terminals.

    python -m sitl.serial_radio --members 3 --links-dir radio   # then --swarm radio/member1,57600

``--links-dir DIR`` names each member's port DIR/member1, DIR/member2 ... (symbolic links to the
pseudo-terminals, made once every port exists and removed at the end), so that a mission can
name the ports before the radio runs; ``--paths-file`` writes ``{"ports": [...]}`` (JSON).  The
radio stops on SIGINT/SIGTERM and prints its counters.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import select
import sys
import time
import tty
from collections import deque
from dataclasses import dataclass, field
from typing import Sequence

from vehicle_agent import arguments
from vehicle_agent.command_line import OneLineParser, enter_loop, run_command

#: 64 kbit/s of air (SiK's default AIR_SPEED), in bytes per second.
DEFAULT_AIR_RATE_BYTES_S = 8000.0
#: Bytes waiting for the air beyond which a write is dropped whole.
DEFAULT_QUEUE_LIMIT_BYTES = 16 << 10
#: Longest read from one port at a time.
READ_BYTES = 4096


@dataclass
class SerialRadioCore:
    """The shared air of ``members`` radios (no file descriptors, no clock of its own).

    :meth:`write` puts a member's bytes on the air's queue at ``now_s`` (s); :meth:`due` gives
    what has finished its air time by ``now_s`` as ``(from_member, data)`` in order, for every
    member but ``from_member``."""

    members: int
    air_rate_bytes_s: float = DEFAULT_AIR_RATE_BYTES_S
    queue_limit_bytes: int = DEFAULT_QUEUE_LIMIT_BYTES
    bytes_in: list[int] = field(default_factory=list)
    writes_dropped: int = 0
    bytes_dropped: int = 0
    _queue: deque = field(default_factory=deque)  # (done_s, member, data)
    _queued_bytes: int = 0
    _air_free_s: float = -float("inf")  # when the air is free again

    def __post_init__(self) -> None:
        if self.members < 2 or not self.air_rate_bytes_s > 0:
            raise ValueError("a radio network needs at least 2 members and a positive air rate")
        self.bytes_in = [0] * self.members

    def write(self, member: int, data: bytes, now_s: float) -> bool:
        """Queue ``data`` from ``member``; False (and counted) if the queue is full."""
        self.bytes_in[member] += len(data)
        if self._queued_bytes + len(data) > self.queue_limit_bytes:
            self.writes_dropped += 1
            self.bytes_dropped += len(data)
            return False
        start_s = max(now_s, self._air_free_s)
        self._air_free_s = start_s + len(data) / self.air_rate_bytes_s
        self._queue.append((self._air_free_s, member, data))
        self._queued_bytes += len(data)
        return True

    def due(self, now_s: float) -> list[tuple[int, bytes]]:
        out = []
        while self._queue and self._queue[0][0] <= now_s:
            _, member, data = self._queue.popleft()
            self._queued_bytes -= len(data)
            out.append((member, data))
        return out

    def next_due_s(self) -> float | None:
        return self._queue[0][0] if self._queue else None


def member_port(links_dir: str | os.PathLike, member: int) -> str:
    """Member ``member``'s port (1-based) in a ``--links-dir``."""
    return os.path.join(links_dir, f"member{member}")


def run_serial_radio(core: SerialRadioCore, paths_file: str | None, stop, links_dir: str | None = None) -> dict:
    """Open one pseudo-terminal per member, name them (``links_dir``, ``paths_file``), carry
    bytes until ``stop``; the counters."""
    masters, ports = [], []
    for _ in range(core.members):
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: bytes in, bytes out
        os.set_blocking(master, False)
        masters.append(master)
        ports.append(os.ttyname(slave))
        # the slave end stays open here too, so the port keeps its settings between users
    if paths_file:
        from vehicle_agent.process import replace_file

        replace_file(paths_file, json.dumps({"ports": ports}))
    named = []
    if links_dir:
        os.makedirs(links_dir, exist_ok=True)
        for member, port in enumerate(ports, 1):
            name = member_port(links_dir, member)
            os.symlink(port, f"{name}.tmp")
            os.replace(f"{name}.tmp", name)  # (atomic: a reader sees no link or the whole link)
            named.append(name)
    print(json.dumps({"ports": ports}), flush=True)
    overflows = [0] * core.members
    bytes_out = [0] * core.members
    while not stop.stopped:
        next_s = core.next_due_s()
        timeout_s = 0.05 if next_s is None else min(0.05, max(0.0, next_s - time.monotonic()))
        readable, _, _ = select.select(masters, [], [], timeout_s)
        now_s = time.monotonic()
        for fd in readable:
            try:
                data = os.read(fd, READ_BYTES)
            except OSError as error:
                if error.errno in (errno.EAGAIN, errno.EIO):  # EIO: nobody has the port open
                    continue
                raise
            if data:
                core.write(masters.index(fd), data, now_s)
        for member, data in core.due(time.monotonic()):
            for other, fd in enumerate(masters):
                if other == member:
                    continue
                try:
                    os.write(fd, data)
                    bytes_out[other] += len(data)
                except BlockingIOError:
                    overflows[other] += 1  # that member does not read: its port's buffer is full
    for fd in masters:
        os.close(fd)
    for name in named:
        os.unlink(name)
    return {"ports": ports, "bytes_in": core.bytes_in, "bytes_out": bytes_out, "writes_dropped": core.writes_dropped,
            "bytes_dropped": core.bytes_dropped, "port_overflows": overflows}


def _command(args: argparse.Namespace) -> int:
    # The air rate is per mission second: a mission flown faster than real time has a radio as fast.
    core = SerialRadioCore(args.members, args.air_rate_bytes_s * args.speedup, args.queue_limit_bytes)
    stop = enter_loop(args, "serial radio")
    stats = run_serial_radio(core, args.paths_file, stop, args.links_dir)
    print(json.dumps(stats), file=sys.stderr, flush=True)
    return 0


def _count(minimum: int):
    def convert(text: str) -> int:
        if not text.isdigit() or int(text) < minimum:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {text!r}")
        return int(text)
    return convert


def main(argv: Sequence[str] | None = None) -> int:
    parser = OneLineParser(prog="python -m sitl.serial_radio", description=__doc__.split("\n\n")[0])
    parser.add_argument("--members", type=_count(2), default=3, help="radios on the network (default: 3)")
    parser.add_argument("--air-rate-bytes-s", type=arguments.positive, default=DEFAULT_AIR_RATE_BYTES_S,
                        help="air data rate shared by every member, bytes/s (default: 8000, SiK's 64 kbit/s)")
    parser.add_argument("--queue-limit-bytes", type=_count(1), default=DEFAULT_QUEUE_LIMIT_BYTES,
                        help="bytes waiting for the air beyond which a write is dropped (default: 16384)")
    parser.add_argument("--speedup", type=arguments.positive, default=1.0,
                        help="the mission's speed-up: the air carries AIR_RATE_BYTES_S per mission second (default: 1)")
    parser.add_argument("--paths-file", metavar="FILE", help="write {\"ports\": [device, ...]} here once open")
    parser.add_argument("--links-dir", metavar="DIR", help="name the ports DIR/member1, DIR/member2 ... once open")
    parser.set_defaults(run=_command, error_prog=parser.prog)
    return run_command(parser.parse_args(argv), parser.prog)


if __name__ == "__main__":
    sys.exit(main())
