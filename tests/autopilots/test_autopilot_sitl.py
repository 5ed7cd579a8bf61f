"""The SITL launcher (``sitl.real_autopilots``) on the real binaries: each instance boots, speaks
MAVLink with its own system id on the agent link and on the observer link, lives in its own run
directory with the loopback shim, and stop() ends its process group."""

from __future__ import annotations

import os
import time

import pytest
from pymavlink import mavutil

from sitl.real_autopilots import ARDUPILOT_DIR_VARIABLE, PX4_DIR_VARIABLE, Home, SitlNotFound, SitlPortsInUse, \
    free_instance, sitl_directory, start_ardupilot, start_px4
from tests.processes import alive


def _heartbeat(connection: str, sysid: int, timeout_s: float, announce: bool = False):
    """The first HEARTBEAT from (sysid, compid 1) on ``connection`` (None if none in time)."""
    link = mavutil.mavlink_connection(connection, source_system=250, source_component=190)
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if announce:  # PX4's GCS link answers where it hears from
                link.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            msg = link.recv_match(type="HEARTBEAT", blocking=True, timeout=0.3)
            if msg is not None and msg.get_srcSystem() == sysid and msg.get_srcComponent() == 1:
                return msg
        return None
    finally:
        link.close()


def _preload(pid: int) -> str:
    with open(f"/proc/{pid}/environ", "rb") as environ:
        entries = dict(e.split(b"=", 1) for e in environ.read().split(b"\0") if b"=" in e)
    return entries.get(b"LD_PRELOAD", b"").decode()


def test_missing_variable_names_it(monkeypatch):
    monkeypatch.delenv(ARDUPILOT_DIR_VARIABLE, raising=False)
    with pytest.raises(SitlNotFound, match=f"^{ARDUPILOT_DIR_VARIABLE} is not set.*waf configure --board sitl"):
        start_ardupilot("copter")
    monkeypatch.delenv(PX4_DIR_VARIABLE, raising=False)
    with pytest.raises(SitlNotFound, match=f"^{PX4_DIR_VARIABLE} is not set.*make px4_sitl_default"):
        start_px4("quadx")


def test_folder_without_binaries_is_refused(tmp_path):
    (tmp_path / "bindlo.so").write_bytes(b"")
    with pytest.raises(SitlNotFound, match="has no arducopter, copter.parm"):
        sitl_directory(ARDUPILOT_DIR_VARIABLE, tmp_path, needs=("arducopter", "copter.parm"))


def test_ardupilot_instance_boots_with_its_sysid(ardupilot_dir, sitl_instances, tmp_path):
    instance = free_instance("ardupilot", 7)
    sitl = start_ardupilot("copter", instance=instance, home=Home(-35.36, 149.16, 584.0, 90.0), sysid=5,
                           directory=ardupilot_dir, run_dir=tmp_path / "run")
    sitl_instances.append(sitl)
    base = 5760 + 10 * instance
    assert sitl.agent_connection == f"tcp:127.0.0.1:{base}"
    assert sitl.observer_connections == [f"tcp:127.0.0.1:{base + 2}", f"tcp:127.0.0.1:{base + 3}"]
    with pytest.raises(SitlPortsInUse, match=f"ardupilot instance {instance}: ports {base} .* in use"):
        start_ardupilot("copter", instance=instance, directory=ardupilot_dir, run_dir=tmp_path / "second")
    assert _preload(sitl.pid) == str(ardupilot_dir / "bindlo.so")
    heartbeat = _heartbeat(sitl.agent_connection, 5, timeout_s=15.0)  # (connecting SERIAL0 boots it)
    assert heartbeat is not None and heartbeat.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert heartbeat.type == mavutil.mavlink.MAV_TYPE_QUADROTOR
    assert _heartbeat(sitl.observer_connection, 5, timeout_s=10.0) is not None
    assert (tmp_path / "run" / "eeprom.bin").exists()  # its files in its run directory, not the cwd
    assert sitl.stop() is not None
    assert not alive(sitl.pid)


def test_px4_instance_boots_with_its_sysid(px4_dir, sitl_instances):
    instance = free_instance("px4", 4)
    sitl = start_px4("quadx", instance=instance, directory=px4_dir)
    sitl_instances.append(sitl)
    assert sitl.agent_connection == f"udpin:127.0.0.1:{14540 + instance}" and sitl.sysid == instance + 1
    assert _preload(sitl.pid) == str(px4_dir / "bindlo.so")
    with pytest.raises(SitlPortsInUse, match=f"px4 instance {instance}: ports"):
        start_px4("quadx", instance=instance, directory=px4_dir)
    heartbeat = _heartbeat(sitl.agent_connection, sitl.sysid, timeout_s=15.0)
    assert heartbeat is not None and heartbeat.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
    assert _heartbeat(sitl.observer_connection, sitl.sysid, timeout_s=10.0, announce=True) is not None
    assert "Startup script returned successfully" in sitl.log_text()
    sitl.stop()
    assert not alive(sitl.pid)
    assert sitl.run_dir.name.startswith(f"swarmtrack-px4-quadx-{instance}-") and os.path.isdir(sitl.run_dir / "tmp")


def test_the_exec_entry_point_runs_an_instance_from_a_relative_run_directory(px4_dir, tmp_path):
    """``python -m sitl.real_autopilots`` (what ``mission run --autopilot`` starts, with the run
    folder under ``--out``, often relative): the instance it becomes answers with its sysid."""
    import signal
    import subprocess
    import sys

    from sitl.real_autopilots import free_instance
    from tests.processes import REPO

    instance = free_instance("px4", first=6)
    child = subprocess.Popen([sys.executable, "-m", "sitl.real_autopilots", "px4", "quadx", "--instance", str(instance),
                              "--home", "47.397742,8.545594,488.0,0.0", "--run-dir", "rel/vehicle1"],
                             cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, start_new_session=True)
    try:
        heartbeat = _heartbeat(f"udpin:127.0.0.1:{14540 + instance}", instance + 1, timeout_s=30.0)
        assert child.poll() is None, child.stderr.read().decode()[-2000:]  # it is that instance, running
        assert heartbeat is not None
        assert (tmp_path / "rel" / "vehicle1" / "sitl.log").exists() or any((tmp_path / "rel" / "vehicle1").iterdir())
    finally:
        os.killpg(child.pid, signal.SIGTERM)
        try:
            child.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(child.pid, signal.SIGKILL)
            child.wait()
