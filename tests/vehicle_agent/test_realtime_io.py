"""Input and output for real time at scale: several MAVLink frames per datagram
(``vehicle_agent.links.pack_frames``, ``send_frames``: fewer system calls and wake-ups per process), agents that
do not wake for their autopilot's telemetry once flying, and arrivals from the kernel's receive
stamps (a SITL vehicle takes a setpoint at the instant it came, however late it wakes)."""

from __future__ import annotations

import socket
import sys
import time

import pytest

from pymavlink.dialects.v20 import common as mavlink2

from tests.vehicle_agent.test_agent_process import in_process_agent
from vehicle_agent.state_codec import decode_neighbour_ages
from gcs.ports import free_udp_ports
from sitl.kinematic_autopilot import LinkSession
from sitl.vehicle_process import VehicleChannel
from vehicle_agent.clock import MissionClock
from vehicle_agent.links import MAX_PARSED_DATAGRAM_BYTES, FrameDecoder, LinkStats, MavlinkEncoder, open_link, \
    pack_frames, send_frames


def pack_datagrams(frames: list[bytes], **limit) -> list[bytes]:
    """The datagrams ``send_frames`` would send."""
    return [b"".join(group) for group in pack_frames(frames, **limit)]


def _frames(count: int) -> list[bytes]:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    return [mavlink2.MAVLink_named_value_float_message(k, f"v{k}".encode(), float(k)).pack(mav) for k in range(count)]


def test_frames_are_joined_in_order_up_to_the_receivers_limit():
    frames = _frames(200)
    datagrams = pack_datagrams(frames)
    assert b"".join(datagrams) == b"".join(frames)
    assert all(len(d) <= MAX_PARSED_DATAGRAM_BYTES for d in datagrams)
    assert len(datagrams) == -(-sum(map(len, frames)) // MAX_PARSED_DATAGRAM_BYTES)  # as few as fit
    stats = LinkStats()
    decoded = [m for d in datagrams for m in FrameDecoder().decode_datagram(d, stats)]
    assert [m.time_boot_ms for m in decoded] == list(range(200)) and stats.bad_frames == 0


def test_nothing_to_send_is_no_datagram_and_a_large_frame_goes_alone():
    assert pack_datagrams([]) == []
    assert pack_datagrams([b"x" * 10, b"y" * 30, b"z" * 10], limit_bytes=20) == [b"x" * 10, b"y" * 30, b"z" * 10]


def test_a_link_counts_the_frames_and_the_datagrams_it_sends():
    """``messages_out`` counts frames, ``datagrams_out`` sends, so a receiver's ``messages_in``
    (frames) and ``datagrams_in`` can both be checked against the sender's counters."""
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(2.0)
    link = open_link(f"udpout:127.0.0.1:{receiver.getsockname()[1]}")
    try:
        frames = _frames(200)
        send_frames(link, frames)
        expected = len(pack_datagrams(frames))
        got = [receiver.recv(65535) for _ in range(expected)]
        assert b"".join(got) == b"".join(frames)
        assert link.stats.messages_out == 200 and link.stats.datagrams_out == expected > 1
        link.send_bytes(frames[0])
        assert link.stats.messages_out == 201 and link.stats.datagrams_out == expected + 1
    finally:
        link.close()
        receiver.close()


def test_an_agent_report_is_one_datagram_and_a_flying_agent_does_not_wake_for_telemetry(tmp_path):
    logger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    logger.bind(("127.0.0.1", 0))
    logger.settimeout(2.0)
    agent = in_process_agent(tmp_path, 1.0, log_link=f"udpout:127.0.0.1:{logger.getsockname()[1]}")
    try:
        agent._report(1.0)
        logger.recv(65535)  # SYSTEM_TIME first (once a second), then the values:
        messages = mavlink2.MAVLink(None).parse_buffer(logger.recv(65535))
        names = [m.name for m in messages]
        assert names == ["cmd_rate", "nbr_age"]  # the neighbour ages in one DEBUG_FLOAT_ARRAY
        ages = decode_neighbour_ages(messages[1], 3)
        assert sorted(ages) == [2, 3] and all(age >= 0.0 for age in ages.values())  # peers 2 and 3
        assert agent.autopilot.fileno() in agent.wake_fds()
        agent.status.phase = "flying"
        assert agent.autopilot.fileno() not in agent.wake_fds() and agent.swarm.fileno() in agent.wake_fds()
    finally:
        agent.close()
        logger.close()


def _wait_for_kernel_stamps(link, sender: socket.socket, timeout_s: float = 10.0) -> None:
    """Until datagrams are stamped as they arrive.  Linux turns its software receive stamps on
    for the whole system when the first socket asks (``net_enable_timestamp``), from a workqueue:
    until that has run, a datagram gets its stamp when it is read.  A fresh machine, such as CI's,
    has no socket asking yet; a mission's vehicle asks seconds before its first setpoint."""
    deadline = time.monotonic() + timeout_s
    while True:
        sent_unix_s = time.time()
        sender.sendto(_frames(1)[0], link.local_address)
        time.sleep(0.05)
        arrivals: list[float] = []
        link.receive(arrivals=arrivals)
        if arrivals and arrivals[-1] - sent_unix_s < 0.025:
            return
        assert time.monotonic() < deadline, f"datagrams still stamped when read after {timeout_s} s: {arrivals}"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SO_TIMESTAMPNS is Linux's")
def test_a_vehicle_channel_dates_each_message_by_its_kernel_receive_stamp():
    """A setpoint read 100 ms after it came is dated when it came (mission time, speedup 10)."""
    link = open_link(f"udpin:127.0.0.1:{free_udp_ports(1)[0]}")
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert link.enable_kernel_stamps()
        _wait_for_kernel_stamps(link, sender)
        channel = VehicleChannel(link, LinkSession(), MavlinkEncoder(1, 1))
        clock = MissionClock(epoch_unix_s=time.time() - 5.0, speedup=10.0)
        sent_s = clock.now_s()
        sender.sendto(b"".join(_frames(2)), link.local_address)
        time.sleep(0.1)
        received = channel.receive(clock)
        read_s = clock.now_s()
    finally:
        link.close()
        sender.close()
    assert [message.get_type() for _, _, message in received] == ["NAMED_VALUE_FLOAT"] * 2
    for arrival_s, owner, _ in received:
        assert owner is channel
        assert sent_s <= arrival_s < sent_s + 0.2 < read_s - 0.5  # within 20 ms of wall time of the send
