"""vehicle_agent/links.py: connection strings; what the frame decoder counts, by category; verdict
counters; bounded reads; the kernel's drop count; a live udpin remote keeping its place; and the
TCP and serial drivers (real sockets on 127.0.0.1, and a pseudo-terminal standing in for a USB
serial autopilot: the same tty layer a /dev/ttyACM0 goes through)."""

from __future__ import annotations

import os
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent import links
from vehicle_agent.links import (MAX_PARSED_DATAGRAM_BYTES, USED, ConnectionStringError, Endpoint, FrameDecoder,
                                 LinkStats, MavlinkEncoder, SerialLink, TcpLink, UdpLink, ignored, input_summary,
                                 open_link, parse_connection, rejected)
from vehicle_agent.signing import SigningKey, SigningMAVLink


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
    monkeypatch.setattr(links.udp, "REMOTE_HOLD_S", 0.2)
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


def heartbeat_bytes(sysid: int = 1, seq_from: int = 0) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    mav.seq = seq_from
    return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 3, 3).pack(mav)


def receive_until(link, count: int, timeout_s: float = 3.0) -> list:
    """Call ``receive`` until ``count`` messages came (or, with count 0, for ``timeout_s``)."""
    messages, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline and (count == 0 or len(messages) < count):
        messages += link.receive()
        time.sleep(0.005)
    return messages


@pytest.mark.parametrize("text, expected", [
    ("udpin:127.0.0.1:14540", Endpoint("udpin", "127.0.0.1", 14540)),
    ("udp::14550", Endpoint("udpin", "0.0.0.0", 14550)),
    ("udpout:localhost:14550", Endpoint("udpout", "localhost", 14550)),
    ("tcp:127.0.0.1:5760", Endpoint("tcp", "127.0.0.1", 5760)),
    ("/dev/ttyACM0", Endpoint("serial", device="/dev/ttyACM0", baud=57600)),
    ("/dev/ttyUSB1,921600", Endpoint("serial", device="/dev/ttyUSB1", baud=921600)),
    ("serial:/dev/ttyS0:115200", Endpoint("serial", device="/dev/ttyS0", baud=115200)),
])
def test_connection_strings(text, expected):
    assert parse_connection(text) == expected


@pytest.mark.parametrize("text, says", [
    ("14540", "no transport"),
    ("127.0.0.1:14540", "unknown transport"),
    ("udpx:127.0.0.1:1", "unknown transport"),
    ("udpout:127.0.0.1", "expected udpout:HOST:PORT"),
    ("udpin:127.0.0.1:70000", "out of range"),
    ("udpout:0.0.0.0:14550", "needs a destination host"),
    ("/dev/ttyACM0,fast", "not a number"),
])
def test_bad_connection_strings_are_one_line_errors(text, says):
    with pytest.raises(ConnectionStringError, match=says) as error:
        parse_connection(text)
    assert "\n" not in str(error.value)


def test_udpin_on_a_port_in_use_is_a_one_line_error():
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    try:
        with pytest.raises(ConnectionStringError, match="cannot open") as error:
            open_link(f"udpin:127.0.0.1:{taken.getsockname()[1]}")
    finally:
        taken.close()
    assert "\n" not in str(error.value)


def test_tcp_link_talks_both_ways_survives_the_server_going_away_and_reconnects():
    """As against ArduPilot SITL's TCP port: frames split across reads are reassembled; when the
    server closes, the link counts a disconnect, keeps its descriptor number, drops what is sent
    meanwhile, and connects again when the server is back."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    clock = [0.0]
    link = open_link(f"tcp:127.0.0.1:{port}")
    assert isinstance(link, TcpLink)
    link._clock = lambda: clock[0]
    fd = link.fileno()
    try:
        peer, _ = server.accept()
        receive_until(link, 0, 0.1)  # completes the connect
        assert link.connected and link.stats.connects == 1
        frames = heartbeat_bytes(seq_from=0) + heartbeat_bytes(seq_from=1)
        peer.sendall(frames[:5])
        time.sleep(0.05)
        assert link.receive() == []  # half a frame waits for the rest
        peer.sendall(frames[5:])
        assert len(receive_until(link, 2)) == 2
        link.send_bytes(heartbeat_bytes(sysid=7))
        peer.settimeout(2.0)
        echoed = mavlink2.MAVLink(None).parse_buffer(peer.recv(4096))
        assert echoed[0].get_srcSystem() == 7
        peer.close()  # the autopilot reboots
        receive_until(link, 1, 0.3)
        assert not link.connected and link.stats.disconnects == 1 and link.fileno() == fd
        link.send_bytes(heartbeat_bytes())
        assert link.stats.send_errors == 1
        clock[0] += 1.5  # past the retry interval
        receive_until(link, 0, 0.1)
        peer, _ = server.accept()
        receive_until(link, 0, 0.1)
        assert link.connected and link.stats.connects == 2 and link.fileno() == fd
        peer.sendall(heartbeat_bytes(seq_from=9))
        assert len(receive_until(link, 1)) == 1
        peer.close()
    finally:
        link.close()
        server.close()


def test_tcp_link_to_nobody_waits_and_retries_without_raising():
    closed = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    closed.bind(("127.0.0.1", 0))
    port = closed.getsockname()[1]
    closed.close()
    link = open_link(f"tcp:127.0.0.1:{port}")
    try:
        assert receive_until(link, 1, 0.2) == [] and not link.connected
        link.send_bytes(b"x")
        assert link.stats.send_errors == 1
    finally:
        link.close()


def test_serial_link_on_a_pseudo_terminal_is_raw_both_ways():
    """Raw mode matters: a cooked tty would translate 0x0d/0x0a bytes and eat 0x03, 0x1a."""
    master, slave = os.openpty()
    device = os.ttyname(slave)
    link = open_link(f"{device},115200")
    assert isinstance(link, SerialLink) and link.connected
    try:
        frames = b"".join(heartbeat_bytes(seq_from=k) for k in range(3))
        os.write(master, b"\x0d\x0a\x03 garbage " + frames)
        messages = receive_until(link, 3)
        assert [m.get_seq() for m in messages] == [0, 1, 2]
        payload = heartbeat_bytes(sysid=13)
        link.send_bytes(payload)
        time.sleep(0.05)
        assert os.read(master, 4096) == payload  # byte for byte: no output translation
    finally:
        link.close()
        os.close(master)
        os.close(slave)


def test_serial_errors_are_one_line():
    with pytest.raises(ConnectionStringError, match="no such device"):
        open_link("/dev/ttyDOES_NOT_EXIST0,57600")
    with pytest.raises(ConnectionStringError, match="baud rate 12345"):
        open_link("/dev/null,12345")
    with pytest.raises(ConnectionStringError, match="not a terminal"):
        open_link("/dev/null,57600")


def test_serial_device_that_vanishes_is_counted_and_retried_without_raising():
    """A USB autopilot unplugged: the tty's reads fail with EIO; the link says so once, keeps its
    descriptor number for the caller's select, drops (and counts) what is sent meanwhile, and
    retries every RETRY_S."""
    master, slave = os.openpty()
    link = open_link(f"{os.ttyname(slave)},57600")
    fd = link.fileno()
    os.close(slave)
    try:
        os.write(master, heartbeat_bytes())
        assert len(receive_until(link, 1)) == 1
        os.close(master)
        master = None
        receive_until(link, 0, 0.1)
        assert not link.connected and link.stats.disconnects == 1 and link.fileno() == fd
        link.send_bytes(heartbeat_bytes())
        assert link.stats.send_errors == 1
    finally:
        link.close()
        if master is not None:
            os.close(master)


def _telemetry_and_more() -> list:
    """Messages of every shape an agent hears: scalars, arrays (ODOMETRY, FOLLOW_TARGET), char
    arrays (STATUSTEXT, NAMED_VALUE_FLOAT), a payload MAVLink 2 truncates (zero trailing fields)."""
    return [mavlink2.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3),
            mavlink2.MAVLink_attitude_message(1234, 0.01, -0.02, 1.5, 0.0, 0.1, -0.25),
            mavlink2.MAVLink_local_position_ned_message(1234, 10.5, -20.25, -50.0, 12.0, 0.0, 0.0),
            mavlink2.MAVLink_global_position_int_message(1234, 473977420, 85455940, 600000, 50000, 0, 0, 0, 0),
            mavlink2.MAVLink_system_time_message(1_766_000_000_000_000, 1234),
            mavlink2.MAVLink_statustext_message(4, b"autopilot says hi", 0, 0),
            mavlink2.MAVLink_named_value_float_message(99, b"cmd_rate", -0.125),
            mavlink2.MAVLink_odometry_message(5_000_000, 1, 8, 1.0, 2.0, -3.0, [1.0, 0.0, 0.0, 0.5], 12.0, 0.5, 0.0,
                                              0.0, 0.0, 0.2, [float("nan")] * 21, [0.0] * 21, 3, 0, 100),
            mavlink2.MAVLink_follow_target_message(77, 0, 473977420, 85455940, 0.0, [1.0, 2.0, 0.0], [0.0] * 3,
                                                   [1.0, 0.0, 0.0, 0.0], [0.0] * 3, [0.0] * 3, 0),
            mavlink2.MAVLink_command_ack_message(400, 0, 0, 0, 0, 0)]


def _fields(message) -> dict:
    return {name: repr(getattr(message, name)) for name in message.get_fieldnames()}  # (repr: NaN == NaN)


def test_plain_mavlink2_datagrams_decode_as_pymavlink_decodes_them():
    # The lean path (links.decode_plain_v2) must hand over what pymavlink's parser would: the
    # same message types, fields, header, frame bytes and checksum, and count them alike.
    frames = [MavlinkEncoder(3, 7).pack(message) for message in _telemetry_and_more()]
    for datagram in [b"".join(frames), *frames]:
        lean_stats, parsed_stats = LinkStats(), LinkStats()
        lean = FrameDecoder().decode_datagram(datagram, lean_stats)
        reference = FrameDecoder()
        reference._plain = False  # (pymavlink's parser only)
        parsed = reference.decode_datagram(datagram, parsed_stats)
        assert links.decode_plain_v2(datagram) is not None and len(lean) == len(parsed) >= 1
        for got, expected in zip(lean, parsed):
            assert type(got) is type(expected) and _fields(got) == _fields(expected)
            assert vars(got._header) == vars(expected._header) and got.get_msgbuf() == expected.get_msgbuf()
            assert got._crc == expected._crc and got._payload == expected._payload and got._signed is False
            # every attribute the constructor and pymavlink's decoder set, and nothing else
            assert {k: repr(v) for k, v in vars(got).items() if k != "_header"} == \
                {k: repr(v) for k, v in vars(expected).items() if k != "_header"}
            assert got.to_dict().keys() == expected.to_dict().keys()
            assert (got.get_srcSystem(), got.get_srcComponent(), got.get_seq()) == (3, 7, 0)
        assert vars(lean_stats) == vars(parsed_stats)


def test_anything_but_plain_mavlink2_goes_to_pymavlink():
    # A bad checksum, stray bytes after a good frame, MAVLink 1, an unknown id, a signed frame:
    # not the lean path's to judge (and the undecodable ones still counted by reason, above).
    good = MavlinkEncoder(1, 1).pack(_telemetry_and_more()[1])
    bad_crc = good[:-1] + bytes([good[-1] ^ 0x01])
    signed = SigningMAVLink(SigningKey(b"k" * 32), srcSystem=1, srcComponent=1)
    for datagram in (bad_crc, good + b"\x00", good + good[:5], _heartbeat(mavlink1=True), _unknown_id_frame(),
                     bytes(_telemetry_and_more()[1].pack(signed))):
        assert links.decode_plain_v2(datagram) is None
    stats = LinkStats()
    assert len(FrameDecoder().decode_datagram(good + good[:5], stats)) == 1 and stats.bad_by_reason == {"truncated": 1}


def test_the_encoder_packs_the_frames_pymavlink_packs():
    # links.pack_plain_v2 (an unsigned encoder's path) must put pymavlink's bytes on the wire:
    # every kind of message the agent, the SITL and the ground station send, every setpoint.
    from vehicle_agent.profiles import PROFILES
    from vehicle_agent.state_codec import PeerState, encode_odometry

    messages = _telemetry_and_more() + [
        mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3),
        mavlink2.MAVLink_set_mode_message(1, 1, 6 << 16),
        encode_odometry(PeerState(4, 10 - 3j, 0.4, -0.02, 12.0, 31.5), 1_766_000_000.0, 50.0),
        mavlink2.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)]  # (all zero: one payload byte kept)
    for profile in PROFILES.values():
        messages.append(profile.setpoint(0.15, 1.2, 12.0, 2, altitude_m=50.0, measured_altitude_m=48.0))
        if profile.hold_setpoint is not None:
            messages.append(profile.hold_setpoint(1.2, 50.0, 2, speed_m_s=12.0, measured_altitude_m=48.0,
                                                  hold_ned_m=(3.0, -4.0)))
    for message in messages:
        expected = bytes(message.pack(mavlink2.MAVLink(None, srcSystem=9, srcComponent=191)))
        assert MavlinkEncoder(9, 191).pack(message) == expected, message.get_type()
    assert links.pack_plain_v2(mavlink2.MAVLink_statustext_message(4, b"hi"), 0, 9, 191) is None  # (char arrays)
