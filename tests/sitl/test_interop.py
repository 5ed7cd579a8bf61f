"""Third-party clients, unmodified, driving the SITL vehicle as they would drive PX4 SITL:
MAVSDK-Python 4 (asyncio API, in-process C++ core) and MAVProxy (headless)."""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.processes import free_udp_port
from tests.sitl.conftest import Client, mavlink
from vehicle_agent import frames

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio", reason="MAVSDK-Python 4 is in the test extra")
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityBodyYawspeed  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402


async def _first_finite(stream, is_finite, timeout_s: float = 10.0):
    async def first():
        async for item in stream:
            if is_finite(item):
                return item

    return await asyncio.wait_for(first(), timeout_s)


async def _fly_with_mavsdk(port: int, yawspeed_deg_s: float, seconds: float):
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=15.0)
        assert system is not None and await system.is_connected()
        telemetry, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        position = await _first_finite(telemetry.subscribe_position(), lambda p: math.isfinite(p.latitude_deg))
        attitude = await _first_finite(telemetry.subscribe_attitude_euler(), lambda a: math.isfinite(a.yaw_deg))
        await action.arm()
        await _first_finite(telemetry.subscribe_armed(), bool)
        await offboard.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, yawspeed_deg_s))
        await offboard.start()
        assert await offboard.is_active()
        samples = []

        async def record():
            async for a in telemetry.subscribe_attitude_euler():
                samples.append((a.timestamp_us / 1e6, a.yaw_deg))
                if samples[-1][0] - samples[0][0] > seconds:
                    return

        await asyncio.wait_for(record(), seconds + 10.0)
        mode = await telemetry.flight_mode()
        await offboard.stop()
        return position, attitude, samples, mode


def test_mavsdk_connects_arms_and_turns_at_the_commanded_rate_through_the_lag(processes):
    """MAVSDK: connected, position and attitude read, arm, offboard, set_velocity_body with a
    yaw rate of -20 deg/s.  The heading in telemetry turns at that rate through the lag (31):
    omega(t) = u (1 - exp(-(t - t0)/tau)), tau = 1 s."""
    port = free_udp_port()
    processes.start("sitl", "vehicle", "--out", f"udpout:127.0.0.1:{port}", "--tau-s", "1.0",
                    "--start", "100,50,1.5708", "-v")
    position, attitude, samples, mode = asyncio.run(_fly_with_mavsdk(port, -20.0, 6.0))

    lat, lon = frames.local_to_global(100 + 50j, 47.397742, 8.545594)
    assert position.latitude_deg == pytest.approx(float(lat), abs=1e-6)
    assert position.longitude_deg == pytest.approx(float(lon), abs=1e-6)
    assert position.relative_altitude_m == pytest.approx(50.0, abs=0.01)
    assert attitude.yaw_deg == pytest.approx(0.0, abs=0.1)  # heading north
    assert mode.name == "OFFBOARD"

    t = np.array([s[0] for s in samples])
    yaw = np.degrees(np.unwrap(np.radians([s[1] for s in samples])))
    rate = np.gradient(yaw, t)
    t0 = t[np.argmax(rate < -0.5)]  # the turn has started (first sample past 0.5 deg/s)
    model = -20.0 * (1.0 - np.exp(-(t - t0) / 1.0))
    settled = t > t0 + 0.3
    # Measured rate against the first-order model; the telemetry is 10 Hz with 1 ms stamps.
    assert np.max(np.abs(rate[settled] - model[settled])) < 2.5
    late = t > t0 + 4.0
    assert np.mean(rate[late]) == pytest.approx(-20.0, abs=0.6)  # within 3 % after 4 tau


def _mavproxy(cwd, port: int, command: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:127.0.0.1:{port}", "--non-interactive",
         "--mav20", f"--cmd={command}"],
        cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )


def test_a_ground_station_counts_no_loss_on_a_clean_link(processes):
    """pymavlink's own loss counter (what MAVProxy's link status and MAVExplorer show, and how
    QGroundControl rates a link) on a loopback link to a SITL vehicle: no frame lost.  When every
    frame went out with sequence number 0, it counted 99.6 % loss (345 received, 87 720 "lost")."""
    client = Client()
    processes.start("sitl", "vehicle", "--out", f"udpout:127.0.0.1:{client.port}")
    try:
        client.recv("HEARTBEAT", timeout_s=15.0)
        client.collect("ATTITUDE", 3.0)
        assert client.conn.mav_count > 100 and client.conn.mav_loss == 0, (client.conn.mav_count, client.conn.mav_loss)
        assert client.conn.packet_loss() == 0.0
    finally:
        client.close()


def test_mavproxy_lists_parameters_sets_one_and_the_simulation_changes(processes, tmp_path):
    """MAVProxy, headless: it sees the vehicle and its mode, fetches the parameter list (saved
    to mav.parm), and a parameter it sets changes the running simulation's speed."""
    mavproxy_port = free_udp_port()
    client = Client()
    processes.start("sitl", "vehicle", "--out", f"udpout:127.0.0.1:{mavproxy_port}",
                    "--out", f"udpout:127.0.0.1:{client.port}")
    try:
        client.recv("HEARTBEAT", timeout_s=15.0)
        (tmp_path / "set.parm").write_text("SIM_SPEED 2.5\n")
        proxy = _mavproxy(tmp_path, mavproxy_port, f"param forceload {tmp_path / 'set.parm'}; param fetch")
        processes.children.append(proxy)  # stopped by pid even if the test fails
        saved = tmp_path / "mav.parm"
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and not (saved.exists() and "SIM_TURN_MAX" in saved.read_text()):
            time.sleep(0.2)
        out, _ = processes.stop(proxy)
        assert "online system 1" in out
        assert "Mode LOITER" in out  # MAVProxy decodes our PX4 custom mode
        names = {line.split()[0] for line in saved.read_text().splitlines() if line.strip()}
        assert {"SIM_SPEED", "SIM_TAU", "SIM_TURN_MAX", "COM_OF_LOSS_T", "NAV_LOITER_RAD"} <= names

        client.drain()  # a minute of telemetry queued up while MAVProxy worked
        client.conn.mav.param_request_read_send(1, 1, b"SIM_SPEED", -1)
        assert client.recv("PARAM_VALUE", condition=lambda m: m.param_id == "SIM_SPEED").param_value == 2.5
        client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        client.collect("GLOBAL_POSITION_INT", 0.5)
        client.drain()
        fix = client.recv("GLOBAL_POSITION_INT")
        assert math.hypot(fix.vx, fix.vy) / 100.0 == pytest.approx(2.5, abs=0.02)
    finally:
        client.close()


def test_the_readme_mavsdk_snippet_flies_a_sitl_vehicle(processes, tmp_path):
    """docs/sitl.md's snippet, verbatim but for its port, against ``swarmtrack sitl vehicle``."""
    from tests.processes import REPO

    page = (REPO / "docs" / "sitl.md").read_text()
    snippet = page.split("<!-- mavsdk-snippet -->", 1)[1].split("```python", 1)[1].split("```", 1)[0]
    port = free_udp_port()
    assert "PORT = 14540" in snippet
    script = tmp_path / "snippet.py"
    script.write_text(snippet.replace("PORT = 14540", f"PORT = {port}").replace("0.0.0.0", "127.0.0.1"))
    processes.start("gcs", "sitl", "vehicle", "--out", f"udpout:127.0.0.1:{port}", "--tau-s", "1.0")
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    yaws = [float(line.split()[1]) for line in run.stdout.splitlines() if line.startswith("yaw")]
    assert len(yaws) > 30
    assert yaws[-1] < yaws[0] - 60.0  # turned left (yaw decreasing) by well over 60 degrees
