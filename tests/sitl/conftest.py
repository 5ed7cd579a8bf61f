"""Fixtures for SITL process tests: a real ``python -m sitl vehicle`` child on loopback, and a
pymavlink (``mavutil``) client that listens where the vehicle sends, as a ground station would."""

from __future__ import annotations

import math
import os
import time

import pytest

# pymavlink's mavutil chooses MAVLink 1 or 2 from this variable when it is imported; the SITL
# speaks MAVLink 2 only.  (Our own code never reads environment variables.)
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402



mavutil.set_dialect("common")
mavlink = mavutil.mavlink


class Client:
    """A pymavlink ground station bound to an ephemeral loopback port."""

    def __init__(self) -> None:
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
        self.port = self.conn.port.getsockname()[1]
        self.pending: list = []

    def _matches(self, msg, types, condition) -> bool:
        if msg.get_type() == "BAD_DATA":
            return False
        if types is not None and msg.get_type() not in ([types] if isinstance(types, str) else types):
            return False
        return condition is None or bool(condition(msg))

    def _read(self, timeout_s: float) -> None:
        msg = self.conn.recv_match(blocking=True, timeout=max(0.005, timeout_s))
        if msg is not None:
            self.pending.append(msg)
            del self.pending[:-5000]

    def recv(self, types=None, timeout_s: float = 5.0, condition=None):
        """The oldest unread message of one of ``types`` meeting ``condition`` (messages of
        other kinds stay unread for later calls), or fail after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        scanned = 0
        while True:
            for i in range(scanned, len(self.pending)):
                if self._matches(self.pending[i], types, condition):
                    return self.pending.pop(i)
            scanned = len(self.pending)
            if time.monotonic() >= deadline:
                raise AssertionError(f"no {types} within {timeout_s} s")
            self._read(deadline - time.monotonic())

    def collect(self, types, duration_s: float) -> list:
        """Every message of ``types`` arriving within ``duration_s`` (unread ones first)."""
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            self._read(deadline - time.monotonic())
        out = [m for m in self.pending if self._matches(m, types, None)]
        self.pending = [m for m in self.pending if not self._matches(m, types, None)]
        return out

    def drain(self, max_messages: int = 200_000) -> None:
        """Forget everything unread, queued in the socket too (start a measurement afresh)."""
        for _ in range(max_messages):
            if self.conn.recv_match(blocking=False) is None:
                break
        self.pending.clear()

    def command(self, command: int, *params: float, sysid: int = 1, use_int: bool = False, timeout_s: float = 3.0):
        """Send COMMAND_LONG (or COMMAND_INT) and return its COMMAND_ACK."""
        p = list(params) + [0.0] * (7 - len(params))
        if use_int:
            self.conn.mav.command_int_send(sysid, 1, mavlink.MAV_FRAME_GLOBAL, command, 0, 0,
                                           p[0], p[1], p[2], p[3], int(p[4]), int(p[5]), p[6])
        else:
            self.conn.mav.command_long_send(sysid, 1, command, 0, *p)
        return self.recv("COMMAND_ACK", timeout_s, condition=lambda m: m.command == command)

    def yaw_rate_setpoint(self, yaw_rate_rad_s: float, frame: int = mavlink.MAV_FRAME_LOCAL_NED,
                          type_mask: int = 1479, sysid: int = 1) -> None:
        self.conn.mav.set_position_target_local_ned_send(0, sysid, 1, frame, type_mask, 0, 0, 0, 1.0, 0, 0,
                                                         0, 0, 0, 0, yaw_rate_rad_s)

    def close(self) -> None:
        self.conn.close()


def px4_mode(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def unwrap_rate(times_s, yaws_rad) -> float:
    """Least-squares slope of unwrapped yaw against time (rad/s)."""
    import numpy as np

    t = np.asarray(times_s)
    y = np.unwrap(np.asarray(yaws_rad))
    return float(np.polyfit(t, y, 1)[0]) if len(t) > 2 else math.nan


@pytest.fixture
def sitl(processes):
    """``sitl(*flags)`` -> (client, child): a vehicle sending to a fresh pymavlink client."""
    clients = []

    def start(*flags: str):
        client = Client()
        clients.append(client)
        child = processes.start("sitl", "vehicle", "--out", f"udpout:127.0.0.1:{client.port}", *flags)
        client.recv("HEARTBEAT", timeout_s=15.0)  # up and talking
        return client, child

    yield start
    for client in clients:
        client.close()


@pytest.fixture
def endpoints():
    """``endpoints(cls=Endpoint, *args)`` makes a relay test endpoint (``tests.sitl.test_relay``'s
    ``Endpoint`` or ``Agent``) and closes every one it made after the test."""
    from tests.sitl.test_relay import Endpoint

    made: list[Endpoint] = []

    def make(cls=Endpoint, *args):
        made.append(cls(*args))
        return made[-1]

    yield make
    for e in made:
        e.close()
