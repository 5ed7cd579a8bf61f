"""The agent's part of a team stop: leave the vehicle in a safe mode of its own autopilot.

When the agent stops (SIGINT/SIGTERM, the end of the mission, or ``mission run``/``mission stop``
stopping the team), it does not simply go quiet: what each autopilot does when its companion goes
quiet is its own failsafe, configured or not (ArduCopter GUIDED holds; PX4 OFFBOARD falls to its
offboard-loss action after ``COM_OF_LOSS_T``; a plane in GUIDED loiters about its last target).
Instead it asks its autopilot for the mode of ``--on-stop`` through the profile
(:attr:`vehicle_agent.profiles.Profile.stop_modes`):

    hold  (the default) stay where it is: ArduCopter LOITER, ArduPlane LOITER, PX4 AUTO.LOITER
          (our kinematic SITL: AUTO_LOITER).  A team stopped together keeps its spacing and its
          altitude stack, and a pilot then brings the vehicles back one by one.
    rtl   return to launch: ArduCopter/ArduPlane RTL, PX4 AUTO.RTL.  Every vehicle of a team
          heads for the same home at once: only with homes apart or RTL altitudes stacked.
    land  land where it is (copters only: ArduCopter LAND, PX4 AUTO.LAND).
    none  leave the mode as it is (the autopilot's own failsafe decides).

It sends DO_SET_MODE again every ``RETRY_WALL_S`` until a HEARTBEAT from the autopilot shows the
mode, or ``timeout_wall_s`` passes; the result (asked, confirmed, how long it took) goes to the
agent's stats and exit line (``stop``).  It never fights the pilot: a vehicle that a pilot took
(``Phase.PILOT``) is left in the pilot's mode, and a disarmed one is left alone.

:class:`SafeStop` has no socket: the agent feeds it HEARTBEATs and COMMAND_ACKs and sends what it
returns.
"""

from __future__ import annotations

import math
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent.conventions import AUTOPILOT_COMPID

#: ``--on-stop`` choices, the default first.
STOP_ACTIONS = ("hold", "rtl", "land", "none")
DEFAULT_STOP_ACTION = "hold"
#: How long an agent waits for its autopilot to confirm the mode (wall s, ``--stop-timeout-s``).
DEFAULT_STOP_TIMEOUT_WALL_S = 5.0


class SafeStop:
    """Ask for one mode until a HEARTBEAT shows it, or the time is up.

    ``stop_mode``: the profile's :class:`vehicle_agent.profiles.StopMode` (None with ``skipped``
    set: nothing is asked).  ``began_s``: mission time (s) the stop began.  ``wall_s``: mission
    seconds to wall seconds (the clock's speed-up).  ``timeout_wall_s``: how long to wait."""

    RETRY_WALL_S = 0.5

    def __init__(self, action: str, stop_mode, sysid: int, began_s: float, wall_s: Callable[[float], float],
                 timeout_wall_s: float = DEFAULT_STOP_TIMEOUT_WALL_S, skipped: str | None = None) -> None:
        self.action = action
        self.stop_mode = stop_mode
        self.sysid = sysid
        self.began_s = began_s
        self.wall_s = wall_s
        self.timeout_wall_s = timeout_wall_s
        self.skipped = skipped if skipped is not None or stop_mode is not None else "no such mode"
        self.requests = 0
        self.refusals: list[str] = []
        self.confirmed_s: float | None = None
        self.last_mode: int | None = None
        self._next_request_s = began_s
        self._timed_out = False
        self._timeout_taken = False

    @property
    def done(self) -> bool:
        """Confirmed, skipped, or out of time (as of the last call)."""
        return self.skipped is not None or self.confirmed_s is not None or self._timed_out

    @property
    def confirmed(self) -> bool:
        return self.confirmed_s is not None

    def heartbeat(self, custom_mode: int, now_s: float) -> bool:
        """A HEARTBEAT of our autopilot at mission time ``now_s``; True if it confirms the mode now."""
        self.last_mode = custom_mode
        if self.skipped is None and self.confirmed_s is None and custom_mode == self.stop_mode.custom_mode:
            self.confirmed_s = now_s
            return True
        return False

    def ack(self, command: int, result: int, now_s: float) -> str | None:
        """A COMMAND_ACK; the refusal's name if it refused our DO_SET_MODE (it is asked again)."""
        if command != mavlink2.MAV_CMD_DO_SET_MODE or result in (mavlink2.MAV_RESULT_ACCEPTED,
                                                                  mavlink2.MAV_RESULT_IN_PROGRESS):
            return None
        name = mavlink2.enums["MAV_RESULT"][result].name if result in mavlink2.enums["MAV_RESULT"] else str(result)
        self.refusals.append(name)
        return name

    def request_due(self, now_s: float):
        """The DO_SET_MODE to send now (None: nothing due); also notes a timeout."""
        self._timed_out = self._timed_out or self.wall_s(now_s - self.began_s) >= self.timeout_wall_s
        if self.done or now_s < self._next_request_s:
            return None
        self.requests += 1
        self._next_request_s = now_s + self.RETRY_WALL_S / self.wall_s(1.0)  # (wall_s: mission s -> wall s)
        base_mode, custom_mode, sub_mode = self.stop_mode.mode_params
        return mavlink2.MAVLink_command_long_message(self.sysid, AUTOPILOT_COMPID, mavlink2.MAV_CMD_DO_SET_MODE, 0,
                                                     base_mode, custom_mode, sub_mode, 0, 0, 0, 0)

    def take_timeout(self) -> bool:
        """True once, at the first call after the wait ran out unconfirmed (to announce it)."""
        if self._timed_out and self.confirmed_s is None and not self._timeout_taken:
            self._timeout_taken = True
            return True
        return False

    def next_s(self) -> float:
        """Mission time of the next request (inf when done)."""
        return math.inf if self.done else self._next_request_s

    def result(self) -> dict:
        """What the stop did, for the stats: ``action``, ``mode`` (the autopilot's name of it),
        ``confirmed``, ``after_wall_s`` (from the stop's start to the confirming HEARTBEAT),
        ``requests``, ``refusals``, and ``skipped`` (why nothing was asked; else None)."""
        return {"action": self.action, "mode": None if self.stop_mode is None else self.stop_mode.name,
                "confirmed": self.confirmed, "skipped": self.skipped,
                "after_wall_s": None if self.confirmed_s is None else round(self.wall_s(self.confirmed_s - self.began_s), 3),
                "requests": self.requests, "refusals": list(self.refusals), "last_custom_mode": self.last_mode}
