"""One agent flying one real SITL instance, watched the way a ground station would: the agent as a
child process (its stats file, its log, and its ``--log`` link, where it reports ``cmd_rate`` stamped
in mission ms), and an observer on the instance's second link (ArduPilot SERIAL1, PX4's GCS port)
that records HEARTBEAT, ATTITUDE, GLOBAL_POSITION_INT and LOCAL_POSITION_NED (and the simulator's
truth: ArduPilot's SIMSTATE, PX4 SIH's HIL_STATE_QUATERNION) with their arrival in mission time."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega

from sitl.real_autopilots import SitlInstance, listening_tcp_ports
from tests.processes import REPO, free_udp_port

OBSERVER_SYSID = 245  # a ground station's own system id (not a vehicle of the mission)
#: A beacon mission at V = 1 m/s whose last vehicle is the one flown (its sysid is the SITL's; the
#: others never speak and drop out after the silence timeout): the law's command sweeps about
#: -0.6..0 rad/s as the vehicle circles the target, so the yaw rate is checked over a range.  No
#: target sensor feeds these agents (they fly on the mission file's target): no target-loss ladder.
SOLO_MISSION = """
name: autopilot-solo
duration_s: 600.0
home: {{lat_deg: {lat}, lon_deg: {lon}}}
target: {{start_m: [5.0, 5.0], speed_m_s: 0.3, sensor_period_s: 1.0}}
vehicles:
  speed_m_s: {speed}
  steering_tau_s: 1.0
  initial: [{initial}]
control: {{law: beacon, rate_hz: 20}}
comms: {{period_s: 1.0}}
safety: {{fence: {{radius_m: 300.0}}, target_lost: null}}
"""


def pair_mission(path: Path, duration_s: float, extra_yaml: str = "") -> Path:
    """The shipped copter team (``missions/autopilots/copter-team.yaml``, copter scale), two
    vehicles, ``duration_s``, written to ``path``; ``extra_yaml`` replaces or adds top-level
    sections (later keys win in YAML)."""
    text = (REPO / "missions" / "autopilots" / "copter-team.yaml").read_text()
    text = text.replace("duration_s: 150.0", f"duration_s: {duration_s}").replace("name: copter-team", "name: pair")
    text = "\n".join(line for line in text.splitlines() if "[0.0, 6.0]" not in line)  # two vehicles
    path.write_text(text + "\n" + extra_yaml)
    return path


def solo_mission(sitl: SitlInstance, speed_m_s: float, extra_yaml: str = "") -> str:
    """``SOLO_MISSION`` for ``sitl``'s home and sysid; ``extra_yaml`` replaces or adds top-level
    sections (later keys win in YAML)."""
    initial = ", ".join(f"{{position_m: [{-3.0 * k:.1f}, 0.0], heading_rad: 1.5708}}" for k in range(sitl.sysid))
    text = SOLO_MISSION.format(lat=sitl.home.lat_deg, lon=sitl.home.lon_deg, speed=speed_m_s, initial=initial)
    return text + extra_yaml


@dataclass
class Series:
    """Samples ``(mission s of arrival, message)`` of one kind."""

    samples: list = field(default_factory=list)

    def between(self, start_s: float, end_s: float) -> list:
        return [(t, m) for t, m in self.samples if start_s <= t <= end_s]


class Observer:
    """A ground station on ``connection``: asks for telemetry on its own link, records it (a thread),
    and can send commands (a pilot switching the mode).  PX4's GCS link answers where it hears from:
    the observer sends a HEARTBEAT every second."""

    KINDS = ("HEARTBEAT", "ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "SIMSTATE", "HIL_STATE_QUATERNION",
             "STATUSTEXT", "COMMAND_ACK", "PARAM_VALUE")

    def __init__(self, connection: str, sysid: int, epoch_unix_s: float, truth: str | None = None) -> None:
        self.sysid = sysid
        self.epoch_unix_s = epoch_unix_s
        self.link = mavutil.mavlink_connection(connection, source_system=OBSERVER_SYSID, source_component=190)
        self.truth = mavutil.mavlink_connection(truth) if truth else None
        self.series: dict[str, Series] = {kind: Series() for kind in self.KINDS}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.failure: BaseException | None = None
        self._threads = [threading.Thread(target=self._run, args=(self.link, True), daemon=True)]
        if self.truth is not None:
            self._threads.append(threading.Thread(target=self._run, args=(self.truth, False), daemon=True))
        for thread in self._threads:
            thread.start()

    def mission_now_s(self) -> float:
        return time.time() - self.epoch_unix_s

    def _run(self, link, main: bool) -> None:
        try:
            self._record(link, main)
        except BaseException as failure:  # (a dead observer must fail the test that reads it, not pass silently)
            self.failure = failure
            raise

    def _record(self, link, main: bool) -> None:
        # (ids from ArduPilot's dialect by name, not from mavutil.mavlink: that is whichever dialect the
        # session last set, and tests/sitl's conftest sets "common", which has no SIMSTATE)
        next_beat = 0.0
        asked = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if main and now >= next_beat:
                self.send(mavutil.mavlink.MAVLink_heartbeat_message(mavutil.mavlink.MAV_TYPE_GCS,
                                                                    mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
                next_beat = now + 1.0
            if main and now >= asked:  # (again every 5 s: an autopilot that booted late missed the first)
                for msg_id, hz in ((mavutil.mavlink.MAVLINK_MSG_ID_ATTITUDE, 25), (mavutil.mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10),
                                   (mavutil.mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10), (ardupilotmega.MAVLINK_MSG_ID_SIMSTATE, 10)):
                    self.command(mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
                asked = now + 5.0
            try:
                msg = link.recv_match(blocking=True, timeout=0.2)
            except (OSError, ConnectionError):
                time.sleep(0.2)
                continue
            if msg is None or msg.get_type() not in self.series:
                continue
            if msg.get_srcSystem() != self.sysid:
                continue
            with self._lock:
                self.series[msg.get_type()].samples.append((self.mission_now_s(), msg))

    def send(self, message) -> None:
        with self._lock:
            try:
                self.link.mav.send(message)
            except (OSError, ConnectionError):
                pass

    def command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mavutil.mavlink.MAVLink_command_long_message(self.sysid, 1, command, 0, *p))

    def get(self, kind: str) -> list:
        if self.failure is not None:
            raise AssertionError(f"the observer's thread died: {self.failure!r}")
        with self._lock:
            return list(self.series[kind].samples)

    def latest(self, kind: str):
        samples = self.get(kind)
        return samples[-1][1] if samples else None

    def close(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self.link.close()
        if self.truth is not None:
            self.truth.close()


class AgentFlight:
    """``swarmtrack agent --profile PROFILE`` on ``sitl`` (sysid = the instance's), with the solo
    mission at ``speed_m_s`` (or ``mission_text``), watched by an :class:`Observer`; :meth:`stop`
    ends the agent by pid."""

    def __init__(self, sitl: SitlInstance, profile: str, folder: Path, alt_m: float = 10.0, speed_m_s: float = 1.0,
                 extra: tuple[str, ...] = (), mission_text: str | None = None) -> None:
        self.sitl = sitl
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.mission = folder / "mission.yaml"
        self.mission.write_text(mission_text if mission_text is not None else solo_mission(sitl, speed_m_s))
        self.stats_path = folder / "stats.json"
        self.log_path = folder / "agent.log"
        self.epoch_unix_s = time.time()
        self.report = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.report.bind(("127.0.0.1", 0))
        self.report.settimeout(0.2)
        self.swarm = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # (plays the radio: what the agent says to peers)
        self.swarm.bind(("127.0.0.1", 0))
        self.swarm.settimeout(0.2)
        self.reports: list[tuple[float, str, float]] = []  # (mission s, name, value)
        self.statustexts: list[str] = []  # to the logger
        self.swarm_statustexts: list[str] = []  # to the peers
        self._stop = threading.Event()
        self._readers = [threading.Thread(target=self._read_reports, args=(self.report, self.statustexts), daemon=True),
                         threading.Thread(target=self._read_reports, args=(self.swarm, self.swarm_statustexts), daemon=True)]
        for reader in self._readers:
            reader.start()
        argv = [sys.executable, "-m", "vehicle_agent", "--sysid", str(sitl.sysid), "--mission", str(self.mission),
                "--profile", profile, "--autopilot", sitl.agent_connection,
                "--swarm", f"udpout:127.0.0.1:{self.swarm.getsockname()[1]}", "--target", f"udpin:127.0.0.1:{free_udp_port()}",
                "--log", f"udpout:127.0.0.1:{self.report.getsockname()[1]}", "--alt-m", f"{alt_m:g}",
                "--epoch", f"{self.epoch_unix_s:.6f}", "--stats-file", str(self.stats_path), "-v", *extra]
        with open(self.log_path, "w") as log:
            self.agent = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=log)
        try:
            if sitl.autopilot == "ardupilot":  # (SERIAL1 listens once the agent's connection has booted it)
                port = int(sitl.observer_connection.rsplit(":", 1)[1])
                deadline = time.monotonic() + 60.0
                while port not in listening_tcp_ports() and time.monotonic() < deadline and self.agent.poll() is None:
                    time.sleep(0.1)
            self.observer = Observer(sitl.observer_connection, sitl.sysid, self.epoch_unix_s, sitl.truth_connection)
        except BaseException:
            self._kill_agent()  # (the caller never gets this object to stop)
            self._stop.set()
            raise

    def _read_reports(self, sock: socket.socket, texts: list[str]) -> None:
        parser = mavutil.mavlink.MAVLink(None)
        parser.robust_parsing = True
        while not self._stop.is_set():
            try:
                data = sock.recv(65535)
            except (socket.timeout, OSError):
                continue
            for msg in parser.parse_buffer(data) or ():
                if msg.get_type() == "NAMED_VALUE_FLOAT":
                    name = msg.name if isinstance(msg.name, str) else msg.name.decode()
                    self.reports.append((msg.time_boot_ms / 1e3, name.rstrip("\x00"), msg.value))
                elif msg.get_type() == "STATUSTEXT":
                    texts.append(msg.text if isinstance(msg.text, str) else msg.text.decode())

    def stats(self) -> dict:
        try:
            return json.loads(self.stats_path.read_text())
        except (OSError, ValueError):
            return {}

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def wait_for_phase(self, phase: str, timeout_s: float) -> float:
        """Wait until the agent's stats say ``phase``; the mission time then."""
        deadline = time.monotonic() + timeout_s
        while self.stats().get("phase") != phase:
            if self.agent.poll() is not None:
                raise AssertionError(f"agent exited ({self.agent.returncode}):\n{self.log_text()[-3000:]}")
            if time.monotonic() > deadline:
                raise AssertionError(f"agent never reached {phase!r} in {timeout_s:.0f} s (phase "
                                     f"{self.stats().get('phase')!r}); its log ends:\n{self.log_text()[-3000:]}")
            time.sleep(0.1)
        return self.observer.mission_now_s()

    def commands(self, start_s: float, end_s: float) -> list[tuple[float, float]]:
        return [(t, v) for t, name, v in self.reports if name == "cmd_rate" and start_s <= t <= end_s]

    def _kill_agent(self) -> None:
        if self.agent.poll() is None:
            os.kill(self.agent.pid, signal.SIGTERM)
            try:
                self.agent.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.kill(self.agent.pid, signal.SIGKILL)
                self.agent.wait()

    def stop(self) -> dict:
        if self._stop.is_set():
            return self.stats()
        self._kill_agent()
        self._stop.set()
        for reader in self._readers:
            reader.join(timeout=2.0)
        self.report.close()
        self.swarm.close()
        self.observer.close()
        return self.stats()


def heading_rate_rad_s(attitude) -> float:
    """The NED heading (Euler yaw) rate of an ATTITUDE message from its body rates."""
    return (attitude.pitchspeed * math.sin(attitude.roll) + attitude.yawspeed * math.cos(attitude.roll)) / \
        math.cos(attitude.pitch)


def interpolate(series: list[tuple[float, float]], t: float) -> float | None:
    """Linear interpolation of ``(t, value)`` samples (sorted) at ``t``; None outside them."""
    if not series or t < series[0][0] or t > series[-1][0]:
        return None
    lo, hi = 0, len(series) - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if series[mid][0] <= t:
            lo = mid
        else:
            hi = mid
    (t0, v0), (t1, v1) = series[lo], series[hi]
    return v0 if t1 == t0 else v0 + (v1 - v0) * (t - t0) / (t1 - t0)
