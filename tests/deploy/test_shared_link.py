"""Sharing the autopilot's link with a ground station through MAVProxy on the companion, the
guide's command (docs/deploy.md, block ``mavproxy``) with loopback ports in place of the serial
port and the ground station's address.

On the kinematic SITL: the agent (the unit's ExecStart, ``AUTOPILOT=udpin:127.0.0.1:PORT``)
flies through MAVProxy while a ground station on MAVProxy's other output sees the vehicle in the
agent's OFFBOARD, and when the ground station switches it to AUTO_LOITER the agent yields (the
pilot stays in charge through the shared link).

On ArduCopter SITL (skipped without ``SWARMTRACK_ARDUPILOT_DIR``): why the guide's
``--streamrate=-1`` matters.  A client on MAVProxy's output asks for ATTITUDE at 50 Hz as the
agent's start-up does (SET_MESSAGE_INTERVAL); with MAVProxy's default stream rate ArduCopter soon
sends it at MAVProxy's 4 Hz instead, with ``--streamrate=-1`` it keeps 50 Hz."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

from tests.autopilots.conftest import require_sitl
from tests.deploy.board import INSTANCE, heartbeat_of_vehicle_1, phase_is, read_stats, start_as_the_unit, unit_for, \
    unit_user_flags, wait_until
from tests.deploy.guide import guide_block, start_block, stop_block
from tests.processes import free_udp_port
from tests.sitl.conftest import Client, mavlink
from vehicle_agent.flight_modes import PX4_AUTO_LOITER, PX4_MAIN_AUTO, PX4_OFFBOARD, PX4_SUB_AUTO_LOITER, \
    set_mode_params

DEV_BIN = str(Path(sys.executable).parent)  # MAVProxy of the lock, installed with the test extra


def _mavproxy_ports(master: str, agent_port: int, gcs_port: int) -> dict[str, str]:
    """The guide's serial port, agent port and ground station address, as loopback stand-ins."""
    return {"/dev/serial0,921600": master, "udpout:127.0.0.1:14540": f"udpout:127.0.0.1:{agent_port}",
            "GCS_IP=192.168.10.1": "GCS_IP=127.0.0.1", "$GCS_IP:14550": f"$GCS_IP:{gcs_port}"}


def test_the_guides_mavproxy_command_keeps_the_agents_stream_rates():
    assert "--streamrate=-1" in guide_block("mavproxy").split()


def test_a_ground_station_shares_the_link_through_mavproxy_and_keeps_charge(agent_install, vehicle1, processes,
                                                                              tmp_path):
    unit = unit_for(agent_install, vehicle1.etc)
    master_port, agent_port = free_udp_port(), free_udp_port()
    gcs = Client()
    router = None
    epoch = round(time.time() + 2.0)
    settings = vehicle1.write_kinematic(f"udpin:127.0.0.1:{agent_port}", f"udpout:127.0.0.1:{free_udp_port()}",
                                        f"udpin:127.0.0.1:{free_udp_port()}", epoch)
    stats = vehicle1.run / "swarmtrack" / INSTANCE / "stats.json"
    journal = vehicle1.run / "journal.log"
    try:
        processes.start("sitl", "vehicle", "--mission", str(vehicle1.etc / "mission.yaml"), "--vehicle", "1",
                        "--out", f"udpout:127.0.0.1:{master_port}", "--epoch", str(epoch))
        router = start_block("mavproxy", tmp_path, tmp_path / "mavproxy.log",
                             _mavproxy_ports(f"udpin:127.0.0.1:{master_port}", agent_port, gcs.port), path_first=DEV_BIN)
        agent = start_as_the_unit(unit, settings, INSTANCE, vehicle1.run, journal, unit_user_flags(unit))
        processes.children.append(agent)
        wait_until(phase_is(stats, "flying"), 60.0, f"the agent flying through MAVProxy (journal: {journal})")
        heartbeat_of_vehicle_1(gcs, PX4_OFFBOARD, 10.0)  # the ground station sees what the agent did

        gcs.drain()
        gcs.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                       *set_mode_params(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER), 0, 0, 0, 0)
        heartbeat_of_vehicle_1(gcs, PX4_AUTO_LOITER, 10.0)
        taken = wait_until(phase_is(stats, "pilot in charge"), 10.0, "the agent yielding to the ground station")
        assert taken["pilot_takeovers"] == 1
        time.sleep(2.0)
        gcs.drain()
        heartbeat_of_vehicle_1(gcs, PX4_AUTO_LOITER, 5.0)  # the agent has not taken it back
        assert "pilot took over: LOITER (50593792); setpoints stop" in journal.read_text()
        print(f"\nthrough MAVProxy: the agent flew OFFBOARD, the ground station's AUTO_LOITER was the pilot's "
              f"(agent phase {read_stats(stats)['phase']!r}, takeovers {taken['pilot_takeovers']})")
    finally:
        if router is not None:
            stop_block(router)
        gcs.close()


def _attitude_rate_through_mavproxy(folder: Path, master: str, keep_rates: bool, window_s: tuple[float, float],
                                    result: dict, key: str) -> None:
    """ATTITUDE's rate (Hz) at a client on the guide's MAVProxy's agent output (without
    ``--streamrate=-1`` unless ``keep_rates``), in ``window_s`` (seconds from the first
    HEARTBEAT), after asking for 50 Hz as the agent's start-up does; ``result[key]`` (an error's
    text if it failed)."""
    from pymavlink import mavutil

    agent_port = free_udp_port()
    replace = _mavproxy_ports(master, agent_port, free_udp_port())
    if not keep_rates:
        replace[" --streamrate=-1"] = ""
    folder.mkdir()
    router = start_block("mavproxy", folder, folder / "mavproxy.log", replace, path_first=DEV_BIN)
    conn = None
    try:
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{agent_port}", source_system=1, source_component=191)
        if conn.wait_heartbeat(timeout=60) is None:
            raise AssertionError("no HEARTBEAT through MAVProxy")
        first = time.monotonic()
        for _ in range(3):
            conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                       mavlink.MAVLINK_MSG_ID_ATTITUDE, 20_000, 0, 0, 0, 0, 0)
            time.sleep(0.5)
        count = 0
        while (now := time.monotonic() - first) < window_s[1]:
            msg = conn.recv_match(type="ATTITUDE", blocking=True, timeout=0.5)
            if msg is not None and now >= window_s[0]:
                count += 1
        result[key] = count / (window_s[1] - window_s[0])
    except Exception as error:  # reported by the test: a thread cannot fail it
        result[key] = f"{type(error).__name__}: {error}"
    finally:
        if conn is not None:
            conn.close()
        stop_block(router)


def test_mavproxy_without_streamrate_minus_1_overrides_the_agents_rates_on_arducopter(tmp_path):
    from sitl.real_autopilots import ARDUPILOT_DIR_VARIABLE, free_instance, start_ardupilot

    require_sitl(ARDUPILOT_DIR_VARIABLE, ("arducopter",))
    window_s = (18.0, 24.0)  # MAVProxy asks every 15 s from its start; here it came 13-15 s after the connection
    instances = []
    rates: dict[str, float | str] = {}
    try:
        first = free_instance("ardupilot")
        instances.append(start_ardupilot("copter", instance=first, sysid=1))
        instances.append(start_ardupilot("copter", instance=free_instance("ardupilot", first + 1), sysid=1))
        runs = [threading.Thread(target=_attitude_rate_through_mavproxy,
                                 args=(tmp_path / key, instance.agent_connection, keep, window_s, rates, key))
                for instance, keep, key in ((instances[0], True, "with --streamrate=-1"),
                                            (instances[1], False, "MAVProxy's default"))]
        for run in runs:
            run.start()
        for run in runs:
            run.join(timeout=120)
    finally:
        for instance in instances:
            instance.stop()
    print(f"\nArduCopter SITL through MAVProxy, ATTITUDE asked at 50 Hz, {window_s[0]:g}-{window_s[1]:g} s after "
          f"connecting: {rates}")
    assert isinstance(rates.get("with --streamrate=-1"), float) and isinstance(rates.get("MAVProxy's default"), float), rates
    assert rates["with --streamrate=-1"] > 40.0
    assert rates["MAVProxy's default"] < 10.0
