"""Several MAVLink frames per datagram (``vehicle_agent.links.pack_datagrams``) and what uses it:
fewer system calls and wake-ups per process, so that more vehicles fly in real time."""

from __future__ import annotations

import socket

from pymavlink.dialects.v20 import common as mavlink2

from tests.vehicle_agent.test_agent_process import _in_process_agent
from vehicle_agent.links import MAX_PARSED_DATAGRAM_BYTES, FrameDecoder, LinkStats, pack_datagrams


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


def test_an_agent_report_is_one_datagram_and_a_flying_agent_does_not_wake_for_telemetry(tmp_path):
    logger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    logger.bind(("127.0.0.1", 0))
    logger.settimeout(2.0)
    agent = _in_process_agent(tmp_path, 1.0, log_link=f"udpout:127.0.0.1:{logger.getsockname()[1]}")
    try:
        agent._report(1.0)
        logger.recv(65535)  # SYSTEM_TIME first (once a second), then the values:
        messages = mavlink2.MAVLink(None).parse_buffer(logger.recv(65535))
        names = [m.name for m in messages]
        assert "cmd_rate" in names and sum(n.startswith("nbr_age_") for n in names) == 2  # peers 2 and 3
        assert agent.autopilot.fileno() in agent.wake_fds()
        agent.status.phase = "flying"
        assert agent.autopilot.fileno() not in agent.wake_fds() and agent.swarm.fileno() in agent.wake_fds()
    finally:
        agent.close()
        logger.close()
