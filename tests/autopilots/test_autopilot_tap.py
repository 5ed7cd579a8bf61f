"""The logger's tap on a real autopilot (``gcs.autopilot_tap``): a real ArduCopter and a real PX4
SITL, the tap as a real process, the logger's side a UDP socket on loopback.  The tap must get the
truth the logger computes J from (GLOBAL_POSITION_INT) at the rate it asks for, forward frames
unchanged, and never command the vehicle."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs.autopilot_tap import FORWARDED, TRUTH_RATE_HZ
from gcs.ports import free_udp_ports
from sitl.real_autopilots import start_ardupilot, start_px4
from vehicle_agent.links import open_link

REPO = Path(__file__).resolve().parents[2]
LISTEN_S = 12.0


def _tap_and_listen(sitl, keep_agent_link: bool) -> tuple[dict[str, int], list[float], set[tuple[int, int]]]:
    """Run the tap on ``sitl``'s ground-station port for LISTEN_S wall seconds; what reached the
    'logger': counts by message type, GLOBAL_POSITION_INT arrival times, (sysid, compid) seen."""
    (port,) = free_udp_ports(1)
    logger = open_link(f"udpin:127.0.0.1:{port}")
    agent = open_link(sitl.agent_connection) if keep_agent_link else None  # ArduPilot boots on SERIAL0's client
    tap = subprocess.Popen([sys.executable, "-m", "gcs.autopilot_tap", "--from", sitl.observer_connection,
                            "--to", f"udpout:127.0.0.1:{port}", "--duration-s", str(LISTEN_S + 20)], cwd=REPO,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    counts: dict[str, int] = {}
    positions: list[float] = []
    sources: set[tuple[int, int]] = set()
    try:
        deadline = time.monotonic() + LISTEN_S + 10.0
        while time.monotonic() < deadline and (not positions or positions[-1] - positions[0] < LISTEN_S):
            if agent is not None:
                agent.receive()
            for message in logger.receive():
                counts[message.get_type()] = counts.get(message.get_type(), 0) + 1
                sources.add((message.get_srcSystem(), message.get_srcComponent()))
                if message.get_type() == "GLOBAL_POSITION_INT":
                    positions.append(time.monotonic())
            time.sleep(0.01)
    finally:
        tap.terminate()
        _, stderr = tap.communicate(timeout=10)
        logger.close()
        if agent is not None:
            agent.close()
    assert tap.returncode == 0, stderr.decode()
    return counts, positions, sources


def _rate_after_request_hz(positions: list[float]) -> float:
    """GLOBAL_POSITION_INT rate over the last half of the listening (after the tap's request)."""
    half = [t for t in positions if t >= positions[-1] - LISTEN_S / 2]
    return (len(half) - 1) / (half[-1] - half[0])


def test_the_tap_brings_an_arducopters_truth_to_the_logger(ardupilot_dir, sitl_instances):
    sitl = start_ardupilot("copter", instance=7, directory=ardupilot_dir)
    sitl_instances.append(sitl)
    counts, positions, sources = _tap_and_listen(sitl, keep_agent_link=True)
    assert counts.get("HEARTBEAT", 0) >= 5 and counts.get("SYSTEM_TIME", 0) >= 3, counts
    assert _rate_after_request_hz(positions) == pytest.approx(TRUTH_RATE_HZ, rel=0.3), counts
    assert (8, 1) in sources  # the autopilot itself (SYSID_THISMAV = instance + 1), nothing of ours
    assert all(sysid != 255 for sysid, _ in sources)


def test_the_tap_brings_a_px4s_truth_to_the_logger(px4_dir, sitl_instances):
    sitl = start_px4("quadx", instance=7, directory=px4_dir)
    sitl_instances.append(sitl)
    counts, positions, sources = _tap_and_listen(sitl, keep_agent_link=False)
    assert counts.get("HEARTBEAT", 0) >= 5, counts
    # PX4 sends it at 6-10 Hz of the 10 asked for (its link's budget; 6.2 Hz seen under load): the
    # tap asks again below half, and the recording needs a report every MAX_SUPPORT_GAP_S (1 s)
    assert _rate_after_request_hz(positions) >= 0.5 * TRUTH_RATE_HZ, counts
    assert set(counts) <= FORWARDED, set(counts) - FORWARDED  # the state the logger needs, not PX4's whole stream
    assert (8, 1) in sources
