"""Test-side tools for flooding real processes on loopback: a listening endpoint with kernel
receive stamps, a paced-then-burst sender, the settle step that waits until a process's
counters account for every datagram sent to it, and the accounting checks."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

from tests.fuzz import DECODABLE, UNUSABLE, Corpus
from vehicle_agent.links import (ANCILLARY_BYTES, MAX_DATAGRAM, FrameDecoder, LinkStats, MavlinkEncoder,
                                 enable_receive_metadata, receive_metadata)

#: Paced rate of a flood (datagrams per wall second) ...
FLOOD_RATE_PER_S = 10_000.0
#: ... and the share of it sent at the end as one burst, as fast as the socket takes it.
BURST_FRACTION = 0.2
SERVICE_PERIOD_S = 0.01
#: Noise may contain a valid frame by chance (a CRC-16 matches once in 65 536 tries): the share
#: of a corpus allowed to decode other than its category says.
CHANCE_FRACTION = 0.001
Address = tuple[str, int]


class Endpoint:
    """A UDP socket on 127.0.0.1 that keeps what arrives: ``inbox`` of (kernel receive stamp in
    UNIX s, message, sender), decoded with the project's ``FrameDecoder``; or, with ``keep``
    ``"raw"``, of (stamp, datagram bytes, sender); or nothing (``"none"``: read and dropped)."""

    def __init__(self, sysid: int = 255, compid: int = 190, keep: str = "messages") -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        enable_receive_metadata(self.sock)
        self.port = self.sock.getsockname()[1]
        self.encoder = MavlinkEncoder(sysid, compid)
        self.decoder = FrameDecoder()
        self.stats = LinkStats()
        self.keep = keep
        self.inbox: list[tuple[float, object, Address]] = []
        self.sent = 0

    def pump(self) -> None:
        """Read everything waiting (and keep it as ``keep`` says)."""
        while True:
            try:
                data, ancillary, _, sender = self.sock.recvmsg(MAX_DATAGRAM, ANCILLARY_BYTES)
            except BlockingIOError:
                return
            if self.keep == "none":
                continue
            stamp_s, _ = receive_metadata(ancillary)
            stamp_s = stamp_s if stamp_s is not None else time.time()
            if self.keep == "raw":
                self.inbox.append((stamp_s, data, sender))
                continue
            for msg in self.decoder.decode_datagram(data, self.stats):
                self.inbox.append((stamp_s, msg, sender))

    def wait_for(self, condition: Callable[[object], bool], timeout_s: float, *, pump_others=()) -> tuple:
        """The first (stamp, msg, sender) in the inbox meeting ``condition``, pumping until it comes."""
        deadline = time.monotonic() + timeout_s
        while True:
            for item in self.inbox:
                if condition(item[1]):
                    return item
            if time.monotonic() > deadline:
                raise AssertionError(f"nothing matching arrived on port {self.port} within {timeout_s} s")
            time.sleep(0.01)
            self.pump()
            for other in pump_others:
                other.pump()

    def of_type(self, kind: str, sysid: int | None = None, between: tuple[float, float] | None = None) -> list:
        """(stamp, msg) of ``kind`` (from ``sysid``), received within ``between`` (UNIX s)."""
        return [(t, m) for t, m, _ in self.inbox if m.get_type() == kind
                and (sysid is None or m.get_srcSystem() == sysid)
                and (between is None or between[0] <= t <= between[1])]

    def send(self, message, address: Address) -> bytes:
        data = self.encoder.pack(message)
        self.sendto(data, address)
        return data

    def sendto(self, data, address: Address) -> None:
        self.sock.sendto(data, address)
        self.sent += 1

    def close(self) -> None:
        self.sock.close()


@dataclass
class FloodTarget:
    """Datagrams for one address, and how many of them (and of the settle markers) went out."""

    address: Address
    corpus: Corpus
    sent: int = 0
    markers: int = 0


@dataclass
class FloodReport:
    """When a flood ran (UNIX s), how many datagrams it sent and how many in its final burst."""

    start_unix_s: float
    end_unix_s: float
    datagrams: int
    burst: int
    burst_start_unix_s: float = math.nan

    @property
    def wall_s(self) -> float:
        return self.end_unix_s - self.start_unix_s


def _interleaved(targets: list[FloodTarget]) -> Iterator[tuple[FloodTarget, object]]:
    longest = max(len(t.corpus) for t in targets)
    for i in range(longest):
        for target in targets:
            if i < len(target.corpus):
                yield target, target.corpus.datagrams[i]


def flood(sock: socket.socket, targets: list[FloodTarget], service: Callable[[], None],
          rate_per_s: float = FLOOD_RATE_PER_S, burst_fraction: float = BURST_FRACTION) -> FloodReport:
    """Send every target's corpus (interleaved) from ``sock``: paced at ``rate_per_s``, then the
    last ``burst_fraction`` as one burst; ``service()`` (the test's own traffic) runs about every
    ``SERVICE_PERIOD_S`` throughout."""
    total = sum(len(t.corpus) for t in targets)
    paced = int(total * (1.0 - burst_fraction))
    start_unix_s, start = time.time(), time.monotonic()
    burst_start_unix_s = math.nan
    next_service = start
    for i, (target, data) in enumerate(_interleaved(targets)):
        if i == paced:
            burst_start_unix_s = time.time()
        if i < paced and i % 64 == 0:
            while (ahead_s := start + i / rate_per_s - time.monotonic()) > 0:
                service()
                next_service = time.monotonic() + SERVICE_PERIOD_S
                time.sleep(min(ahead_s, 0.002))
        sock.sendto(data, target.address)
        target.sent += 1
        if i % 64 == 0 and time.monotonic() >= next_service:
            service()
            next_service = time.monotonic() + SERVICE_PERIOD_S
    service()
    return FloodReport(start_unix_s, time.time(), total, total - paced, burst_start_unix_s)


def read_stats(path: Path) -> dict | None:
    """A process's ``--stats-file`` (None until it exists)."""
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, ValueError):
        return None


def wait_for_stats(path: Path, child: subprocess.Popen, timeout_s: float) -> dict:
    """The first ``--stats-file`` snapshot of ``child`` (written once its sockets are open)."""
    deadline = time.monotonic() + timeout_s
    while (stats := read_stats(path)) is None:
        assert child.poll() is None, f"{child.args} exited {child.returncode}"
        assert time.monotonic() < deadline, f"{child.args} wrote no {path} within {timeout_s} s"
        time.sleep(0.02)
    return stats


def settle(sock: socket.socket, target: FloodTarget, marker: bytes, link_totals: Callable[[], dict | None],
           expected_datagrams: Callable[[], int], timeout_s: float = 20.0, service: Callable[[], None] = lambda: None,
           ) -> dict:
    """Send ``marker`` to the target every 0.1 s until the process's counters for that link
    (``link_totals()``, from its stats file) account for every datagram sent there:
    ``datagrams_in + kernel_drops == expected_datagrams()`` (the kernel reports its drop count
    with the next datagram it does queue: hence the markers).  Returns those counters."""
    deadline = time.monotonic() + timeout_s
    totals: dict | None = None
    while time.monotonic() < deadline:
        sock.sendto(marker, target.address)
        target.markers += 1
        time.sleep(0.1)
        service()
        totals = link_totals()
        if totals is not None and totals["datagrams_in"] + totals["kernel_drops"] == expected_datagrams():
            return totals
    raise AssertionError(f"counters never accounted for the {expected_datagrams()} datagrams sent to "
                         f"{target.address}: {totals}")


def check_accounting(totals: dict, corpus: Corpus, markers: int, legit: int = 0, legit_frames: int | None = None) -> None:
    """The counters of one link account for what was sent there: ``corpus`` (by category),
    ``markers`` and ``legit`` datagrams holding ``legit_frames`` valid frames (default: one
    each), within what the kernel dropped (``kernel_drops``) and what noise may hold by chance
    (``CHANCE_FRACTION``)."""
    legit_frames = legit if legit_frames is None else legit_frames
    sent = len(corpus) + markers + legit
    kernel = totals["kernel_drops"]
    assert totals["datagrams_in"] + kernel == sent
    assert totals["messages_in"] == totals["used"] + totals["ignored"] + totals["rejected"], totals
    chance = math.ceil(CHANCE_FRACTION * len(corpus))
    unusable = corpus.count_of(UNUSABLE)
    decodable = corpus.count_of(DECODABLE) + markers + legit_frames
    assert unusable - kernel - chance <= totals["datagrams_unusable"] <= unusable + chance, (unusable, totals)
    assert decodable - kernel - chance <= totals["messages_in"] <= decodable + chance, (decodable, totals)
    oversized = corpus.counts().get("oversized", 0)
    assert oversized - kernel <= totals["oversized"] <= oversized


def summary_line(name: str, report: FloodReport, target: FloodTarget, totals: dict) -> str:
    """One line of figures for the log (and docs/reliability.md)."""
    keys = ("datagrams_in", "kernel_drops", "datagrams_unusable", "oversized", "bad_frames", "mavlink1_in",
            "messages_in", "used", "ignored", "rejected")
    figures = ", ".join(f"{k} {totals[k]}" for k in keys)
    share = len(target.corpus) / report.datagrams
    return (f"{name}: {len(target.corpus)} fuzz datagrams (+{target.markers} markers) in {report.wall_s:.1f} s "
            f"({round(report.burst * share)} in the final burst); "
            f"{figures}; bad {totals['bad_by_reason']}; rejected {totals['rejected_by_reason']}; "
            f"ignored {totals['ignored_by_reason']}")
