"""The systemd unit of docs/deploy.md (deploy/swarmtrack-agent@.service and its settings file
deploy/vehicle.env): systemd's own checker on it, and the agent started exactly as the unit's
ExecStart says (the settings file's variables, in ``/``, a service's environment, an unprivileged
user with CAP_SYS_NICE only and group dialout, the agent-alone install) against a kinematic SITL
vehicle whose UART is a pseudo-terminal at 921600 baud: it flies, a SIGKILL and a start again
play a crash and ``Restart=on-failure``, SIGTERM plays ``systemctl stop``.  There is no running
systemd in this container, so ``systemctl`` itself is not run: what it would do is played from
the unit's own lines (``Unit.restarts_after``, ``RestartSec``, ``TimeoutStopSec``)."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

from tests.deploy.board import INSTANCE, SerialBridge, heartbeat_of_vehicle_1, phase_is, read_stats, \
    start_as_the_unit, unit_for, unit_user_flags, wait_until
from tests.deploy.guide import BOARD_VENV, SETTINGS, UNIT, Unit, read_environment_file, run_block
from tests.processes import free_udp_port
from tests.sitl.conftest import Client
from vehicle_agent.flight_modes import PX4_AUTO_LOITER, PX4_OFFBOARD

RT_PRIORITY = 20  # AGENT_FLAGS' --rt-priority in deploy/vehicle.env


# ------------------------------------------------------------------------------- the unit file

def test_the_unit_runs_the_installed_agent_with_every_setting_and_cannot_be_enabled():
    unit = Unit.read()
    argv = unit.exec_start({}, INSTANCE)
    assert argv[:2] == [f"{BOARD_VENV}/bin/swarmtrack", "agent"]
    shipped = read_environment_file(SETTINGS)
    assert unit.variables() == set(shipped), "the unit and deploy/vehicle.env name different settings"
    assert unit.get("Service", "EnvironmentFile") == "/etc/swarmtrack/%i.env"
    assert "Install" not in unit.sections, "starting the agent is the take-off: no start at boot"
    assert unit.get("Service", "User") == "swarmtrack" and unit.get("Service", "Restart") == "on-failure"
    # systemd's restart rule as the unit sets it: a crash restarts, a bad setting or a stop does not
    assert unit.restarts_after(1) and unit.restarts_after(-signal.SIGKILL) and unit.restarts_after(-signal.SIGSEGV)
    assert not unit.restarts_after(0) and not unit.restarts_after(2) and not unit.restarts_after(130)
    assert not unit.restarts_after(-signal.SIGTERM)
    # the stop: the agent's hold and its wait for the HEARTBEAT fit within systemd's patience
    from vehicle_agent.safe_stop import DEFAULT_STOP_TIMEOUT_WALL_S

    assert float(unit.get("Service", "TimeoutStopSec")) >= DEFAULT_STOP_TIMEOUT_WALL_S + 5


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze on this machine")
def test_systemd_analyze_verifies_the_unit_and_reports_a_misspelt_key(agent_install, tmp_path):
    system = tmp_path / "system"
    system.mkdir()
    text = UNIT.read_text().replace(BOARD_VENV, str(agent_install))
    (system / UNIT.name).write_text(text)
    done = run_block("verify", tmp_path, {"/etc/systemd/system/": f"{system}/"})
    assert done.stdout + done.stderr == "", done.stdout + done.stderr
    # the checker checks: a misspelt key, and a program that is not there, are reported
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / UNIT.name).write_text(text.replace("RestartSec=", "RestartSecs="))
    misspelt = subprocess.run(["systemd-analyze", "verify", str(broken / UNIT.name)], capture_output=True, text=True,
                              timeout=60)
    assert "Unknown key 'RestartSecs'" in misspelt.stderr, misspelt.stderr
    (broken / UNIT.name).write_text(UNIT.read_text().replace(BOARD_VENV, str(tmp_path / "no-venv")))
    missing = subprocess.run(["systemd-analyze", "verify", str(broken / UNIT.name)], capture_output=True, text=True,
                             timeout=60)
    assert missing.returncode != 0 and "is not executable" in missing.stderr, missing.stderr


# ------------------------------------------------------------------------------- the agent as the unit runs it

def test_the_settings_file_as_shipped_stops_the_agent_at_once_with_status_2(agent_install, vehicle1):
    """SWARM and EPOCH are empty in deploy/vehicle.env: the agent refuses them in one line, exit
    status 2, which the unit does not restart."""
    settings = vehicle1.write(MISSION=str(vehicle1.etc / "mission.yaml"))
    assert settings["SWARM"] == "" and settings["EPOCH"] == ""
    unit = unit_for(agent_install, vehicle1.etc)
    log = vehicle1.run / "journal.log"
    agent = start_as_the_unit(unit, settings, INSTANCE, vehicle1.run, log, unit_user_flags(unit))
    try:
        returncode = agent.wait(timeout=30)
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait()
    journal = log.read_text()
    assert returncode == 2, journal
    assert journal.strip().count("\n") == 0 and "error: argument --swarm" in journal, journal
    assert not unit.restarts_after(returncode)


def test_the_unit_flies_its_vehicle_comes_back_after_a_crash_and_stops_it_in_hold(agent_install, vehicle1, processes):
    unit = unit_for(agent_install, vehicle1.etc)
    user_flags = unit_user_flags(unit)
    # the guide's epoch step on the settings file, then an epoch 2 s ahead (the test cannot wait 2 min)
    vehicle1.write()
    run_block("epoch", vehicle1.etc, {"/etc/swarmtrack/vehicle1.env": str(vehicle1.env_file)})
    ahead_s = float(read_environment_file(vehicle1.env_file)["EPOCH"]) - time.time()
    assert 115 < ahead_s <= 120, ahead_s
    epoch = round(time.time() + 2.0)
    bridge = SerialBridge()
    watch = Client()
    swarm = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    swarm.bind(("127.0.0.1", 0))
    swarm.settimeout(5.0)
    target_port = free_udp_port()
    settings = vehicle1.write_kinematic(f"{bridge.device},921600", f"udpout:127.0.0.1:{swarm.getsockname()[1]}",
                                        f"udpin:127.0.0.1:{target_port}", epoch)
    stats = vehicle1.run / "swarmtrack" / INSTANCE / "stats.json"
    journal = vehicle1.run / "journal.log"
    mission = str(vehicle1.etc / "mission.yaml")
    try:
        processes.start("sitl", "vehicle", "--mission", mission, "--vehicle", "1", "--out",
                        f"udpout:127.0.0.1:{bridge.port}", "--out", f"udpout:127.0.0.1:{watch.port}",
                        "--epoch", str(epoch))
        processes.start("sitl", "target", "--mission", mission, "--out", f"udpout:127.0.0.1:{target_port}",
                        "--epoch", str(epoch))
        started = time.monotonic()
        agent = start_as_the_unit(unit, settings, INSTANCE, vehicle1.run, journal, user_flags)
        processes.children.append(agent)
        flying = wait_until(phase_is(stats, "flying"), 30.0, f"the agent flying (journal: {journal})")
        first_flight_s = time.monotonic() - started
        heartbeat_of_vehicle_1(watch, PX4_OFFBOARD, 10.0)

        # the guide's look at the stats file
        look = run_block("stats", vehicle1.etc, {"/run/": f"{vehicle1.run}/"})
        assert look.stdout.startswith("flying "), look.stdout
        # it runs as the unit says: its user, SCHED_FIFO at AGENT_FLAGS' priority, signed with the key
        if user_flags is not None:
            status = Path(f"/proc/{agent.pid}/status").read_text()
            assert "\nUid:\t65534\t65534\t65534\t65534\n" in status, status
            assert os.sched_getscheduler(agent.pid) == os.SCHED_FIFO
            assert os.sched_getparam(agent.pid).sched_priority == RT_PRIORITY
        text = journal.read_text()
        assert f"(signed, key {vehicle1.etc / 'team.key'} id {vehicle1.key_id})" in text, text
        assert "cannot run at real-time priority" not in text, text
        frame, _ = swarm.recvfrom(65535)
        assert frame[0] == 0xFD and frame[2] & 0x01, "the agent's state on the swarm link is not signed"
        assert flying["links"][f"{bridge.device},921600"]["connects"] == 1

        # a crash: SIGKILL (systemd would restart it); the vehicle falls back to its loiter
        time.sleep(1.0)
        watch.drain()
        agent.kill()
        assert agent.wait(timeout=10) == -signal.SIGKILL and unit.restarts_after(agent.returncode)
        killed = time.monotonic()
        heartbeat_of_vehicle_1(watch, PX4_AUTO_LOITER, 10.0)
        fell_back_s = time.monotonic() - killed
        time.sleep(float(unit.get("Service", "RestartSec")))
        stats.unlink()
        bridge.port_closed()
        watch.drain()
        restarted = time.monotonic()
        restarted_mission_s = time.time() - epoch
        agent = start_as_the_unit(unit, settings, INSTANCE, vehicle1.run, journal, user_flags)
        processes.children.append(agent)
        heartbeat_of_vehicle_1(watch, PX4_OFFBOARD, 20.0)
        back_s = time.monotonic() - restarted
        again = wait_until(phase_is(stats, "flying"), 10.0, "the restarted agent flying")
        assert again["pilot_takeovers"] == 0, journal.read_text()
        # on the team's mission clock (the same EPOCH), not a new one from 0
        assert restarted_mission_s < again["flying_since_s"] <= time.time() - epoch, again["flying_since_s"]

        # systemctl stop: SIGTERM; the agent leaves its vehicle in hold, confirmed, and exits 0
        time.sleep(1.0)
        watch.drain()
        agent.send_signal(signal.SIGTERM)
        stopping = time.monotonic()
        returncode = agent.wait(timeout=float(unit.get("Service", "TimeoutStopSec")))
        stop_s = time.monotonic() - stopping
        lifetime_s = time.monotonic() - restarted
        assert returncode == 0 and not unit.restarts_after(returncode), journal.read_text()
        final = read_stats(stats)
        assert final["stop"]["confirmed"] and final["stop"]["mode"] == "AUTO_LOITER", final["stop"]
        assert "stop: AUTO_LOITER confirmed after" in journal.read_text()
        heartbeat_of_vehicle_1(watch, PX4_AUTO_LOITER, 5.0)
        link = final["links"][f"{bridge.device},921600"]
        print(f"\nthe unit's agent: flying {first_flight_s:.1f} s after its start (mission time "
              f"{flying['flying_since_s']:.1f} s); killed, the vehicle left OFFBOARD for AUTO_LOITER {fell_back_s:.1f} s "
              f"later; restarted {unit.get('Service', 'RestartSec')} s after that, OFFBOARD again {back_s:.1f} s after "
              f"its start; SIGTERM: hold confirmed after {final['stop']['after_wall_s']:.2f} s, exit 0 after "
              f"{stop_s:.1f} s; tick cost median {final['tick_cost_ms']['median']:.2f} ms (p99 "
              f"{final['tick_cost_ms']['p99']:.2f}); its serial link {link['bytes_in'] / lifetime_s / 1e3:.1f} kB/s in, "
              f"{link['messages_out'] / lifetime_s:.0f} messages/s out over its {lifetime_s:.1f} s")
    finally:
        watch.close()
        swarm.close()
        bridge.close()


def test_without_cap_sys_nice_the_agent_says_so_and_runs_at_normal_priority(agent_install, vehicle1, processes):
    """The unit without AmbientCapabilities=CAP_SYS_NICE: the agent warns once and goes on."""
    unit = unit_for(agent_install, vehicle1.etc)
    if unit_user_flags(unit) is None:
        pytest.skip("cannot run the agent as an unprivileged user here (needs root, setpriv and a board Python "
                    "outside root's home)")
    del unit.sections["Service"]["AmbientCapabilities"]
    settings = vehicle1.write(MISSION=str(vehicle1.etc / "mission.yaml"), PROFILE="kinematic",
                              AUTOPILOT=f"udpin:127.0.0.1:{free_udp_port()}", SWARM=f"udpout:127.0.0.1:{free_udp_port()}",
                              TARGET=f"udpin:127.0.0.1:{free_udp_port()}", SIGNING_KEY=str(vehicle1.etc / "team.key"),
                              EPOCH=str(round(time.time())))
    journal = vehicle1.run / "journal.log"
    agent = start_as_the_unit(unit, settings, INSTANCE, vehicle1.run, journal, unit_user_flags(unit))
    processes.children.append(agent)
    wait_until(lambda: "cannot run at real-time priority" in journal.read_text(), 20.0, "the priority warning")
    assert agent.poll() is None and os.sched_getscheduler(agent.pid) == os.SCHED_OTHER
    warning = [line for line in journal.read_text().splitlines() if "real-time" in line]
    print(f"\nwithout CAP_SYS_NICE: {warning[0]}")
    assert warning[0].endswith(f"cannot run at real-time priority {RT_PRIORITY} (Operation not permitted); "
                               "normal scheduling")
