"""vehicle_agent/links.py: what the frame decoder counts, by category; verdict counters; bounded
reads; the kernel's drop count; a live udpin remote keeping its place (real sockets on 127.0.0.1)."""

from __future__ import annotations

import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent import links
from vehicle_agent.links import (MAX_PARSED_DATAGRAM_BYTES, USED, FrameDecoder, LinkStats, MavlinkEncoder, UdpLink,
                                 ignored, input_summary, parse_connection, rejected)


def _heartbeat(sysid: int = 1, mavlink1: bool = False) -> bytes:
    message = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    return bytes(message.pack(mav, force_mavlink1=mavlink1))


def _unknown_id_frame() -> bytes:
    msg_id = next(i for i in range(256, 1 << 16) if i not in mavlink2.mavlink_map)
    return bytes([0xFD, 3, 0, 0, 0, 9, 1]) + msg_id.to_bytes(3, "little") + b"\x01\x02\x03\xaa\xbb"


@pytest.mark.parametrize("datagram, reason", [
    (b"\x00not mavlink", "prefix"),
    (_heartbeat()[:-1] + bytes([_heartbeat()[-1] ^ 0xFF]), "crc"),
    (_heartbeat()[:7], "truncated"),
    (_unknown_id_frame(), "unknown_id"),
    (bytes([0xFD, 0, 0x80, 0, 0, 1, 1, 0, 0, 0, 0, 0]), "incompat_flags"),
])
def test_an_undecodable_datagram_is_counted_by_reason(datagram, reason):
    stats = LinkStats()
    assert FrameDecoder().decode_datagram(datagram, stats) == []
    assert stats.bad_by_reason == {reason: 1} and stats.bad_frames == 1
    assert stats.datagrams_in == stats.datagrams_unusable == 1 and stats.messages_in == 0


def test_unknown_ids_are_kept_when_asked():
    stats = LinkStats()
    (message,) = FrameDecoder(keep_unknown_ids=True).decode_datagram(_unknown_id_frame(), stats)
    assert message.get_type().startswith("UNKNOWN_") and stats.bad_frames == 0


def test_an_oversized_datagram_is_dropped_unparsed():
    stats = LinkStats()
    decoder = FrameDecoder()
    assert decoder.decode_datagram(_heartbeat() * (MAX_PARSED_DATAGRAM_BYTES // 21 + 1), stats) == []
    assert stats.oversized == stats.datagrams_unusable == 1 and stats.bad_frames == 0 and stats.messages_in == 0
    assert len(decoder.decode_datagram(_heartbeat() * 3, stats)) == 3  # several frames in one datagram still fine


def test_mavlink1_frames_are_decoded_and_counted():
    stats = LinkStats()
    (message,) = FrameDecoder().decode_datagram(_heartbeat(7, mavlink1=True), stats)
    assert message.get_type() == "HEARTBEAT" and message.get_srcSystem() == 7
    assert stats.mavlink1_in == 1 and stats.messages_in == 1 and stats.by_type_in == {"HEARTBEAT": 1}


def test_verdicts_are_counted_and_summed_over_links():
    a, b = LinkStats(), LinkStats()
    for stats, verdict in ((a, USED), (a, ignored("other_target")), (b, rejected("non_finite")),
                           (b, rejected("non_finite")), (b, ignored("other_target"))):
        stats.count(verdict)
    a.bad("crc")
    assert (a.used, a.ignored, a.rejected) == (1, 1, 0) and b.rejected_by_reason == {"non_finite": 2}
    summary = input_summary([a, b])
    assert summary["used"] == 1 and summary["ignored"] == 2 and summary["rejected"] == 2 and summary["bad_frames"] == 1
    assert summary["ignored_by_reason"] == {"other_target": 2} and summary["bad_by_reason"] == {"crc": 1}
    assert "by_type_in" not in a.totals() and a.totals()["bad_by_reason"] == {"crc": 1}


@pytest.fixture
def udpin():
    """A udpin link on a free port and a sender socket (both closed at the end)."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    link = UdpLink(parse_connection(f"udpin:127.0.0.1:{port}"))
    senders: list[socket.socket] = []

    def sender() -> socket.socket:
        senders.append(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
        senders[-1].bind(("127.0.0.1", 0))
        return senders[-1]

    yield link, ("127.0.0.1", port), sender
    link.close()
    for s in senders:
        s.close()


def _receive_all(link: UdpLink, expected: int, timeout_s: float = 5.0) -> list[int]:
    """Call ``receive`` until ``expected`` messages came; the batch sizes."""
    batches: list[int] = []
    deadline = time.monotonic() + timeout_s
    while sum(batches) < expected and time.monotonic() < deadline:
        batch = len(link.receive())
        if batch:
            batches.append(batch)
    return batches


def test_one_receive_reads_a_bounded_batch(udpin):
    link, address, sender = udpin
    s = sender()
    for _ in range(600):
        s.sendto(_heartbeat(), address)
    time.sleep(0.05)
    batches = _receive_all(link, 600)
    assert sum(batches) == 600 and max(batches) <= links.MAX_DATAGRAMS_PER_READ and len(batches) >= 3
    for _ in range(5):
        s.sendto(_heartbeat(), address)
    time.sleep(0.05)
    assert len(link.receive(budget_s=0.0)) == 1  # a spent budget still reads one datagram


def _drain(link: UdpLink) -> None:
    """Read until a call reads nothing (garbage yields no messages: watch the datagram count)."""
    while True:
        before = link.stats.datagrams_in
        link.receive()
        if link.stats.datagrams_in == before:
            return


def test_the_kernel_drop_count_is_reported(udpin):
    link, address, sender = udpin
    s = sender()
    sent = 0
    while sent < 60_000:  # well over what a 16 MiB queue holds of 1-byte datagrams
        s.sendto(b"\x00", address)
        sent += 1
    _drain(link)
    s.sendto(b"\x00", address)  # the kernel reports its count with the next datagram it queues
    sent += 1
    time.sleep(0.05)
    _drain(link)
    stats = link.stats
    assert stats.kernel_drops > 0
    assert stats.datagrams_in + stats.kernel_drops == sent


def test_a_live_udpin_remote_keeps_its_place(udpin, monkeypatch):
    monkeypatch.setattr(links, "REMOTE_HOLD_S", 0.2)
    link, address, sender = udpin
    autopilot, stranger = sender(), sender()
    autopilot.sendto(_heartbeat(1), address)
    time.sleep(0.02)
    link.receive()
    assert link.remote == autopilot.getsockname()
    stranger.sendto(_heartbeat(1), address)
    time.sleep(0.02)
    assert len(link.receive()) == 1  # its messages are still read ...
    assert link.remote == autopilot.getsockname() and link.stats.other_senders == 1  # ... but it is not answered
    time.sleep(0.3)  # the autopilot has gone quiet: the next sender takes over
    stranger.sendto(_heartbeat(1), address)
    time.sleep(0.02)
    link.receive()
    assert link.remote == stranger.getsockname()


def test_the_encoder_packs_for_its_system():
    (message,) = FrameDecoder().decode_datagram(MavlinkEncoder(9, 191).pack(
        mavlink2.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3)), LinkStats())
    assert (message.get_srcSystem(), message.get_srcComponent()) == (9, 191)
