"""The mission clock, shared by every process of a mission.

Mission time is ``(wall_time - epoch) * speedup`` seconds: every process of one mission is
given the same ``epoch`` (UNIX seconds, the instant mission time is 0) and ``speedup``, so they
agree on mission time without talking to each other.  Before the epoch mission time is
negative: the pre-flight phase (connect, set rates, arm, stream setpoints).  Logic never reads
the wall clock itself; it is handed a clock.  ``ManualClock`` is a clock a test advances.

An epoch may also come later, through a file (``--epoch @FILE``, :func:`wait_for_epoch`): a
process that has loaded its code says so (creates ``FILE.<pid>.ready``) and waits for ``FILE`` to
hold the epoch.  The mission runner writes it once every process is ready, so the pre-flight
starts when the slowest process can take part, whatever the team size or the machine's load.
"""

from __future__ import annotations

import math
import os
import select
import time
from collections import deque
from pathlib import Path
from typing import Callable, Protocol, Sequence

#: Before an event that must happen on time, poll instead of sleeping for this long (wall s):
#: ``select`` wakes 0.1-0.7 ms late in Python on a busy machine, a spin to the deadline does not.
SPIN_WALL_S = 0.001
#: Longest single sleep (wall s), so that signals and stop flags are seen promptly.
MAX_SLEEP_WALL_S = 0.05
#: How long a process waits for its epoch file before giving up (wall s), and how often it looks.
EPOCH_WAIT_TIMEOUT_S = 120.0
EPOCH_POLL_S = 0.005


class EpochTimeout(ValueError):
    """No epoch came through the epoch file in time."""


def ready_marker(epoch_file: str | Path, pid: int) -> Path:
    """The file process ``pid`` creates once it is ready for its epoch."""
    return Path(f"{epoch_file}.{pid}.ready")


def wait_for_epoch(epoch_file: str | Path, timeout_s: float = EPOCH_WAIT_TIMEOUT_S, poll_s: float = EPOCH_POLL_S) -> float:
    """Say this process is ready (:func:`ready_marker`), then wait for ``epoch_file`` to hold the
    epoch (UNIX seconds, as text; written atomically by the runner) and return it."""
    ready_marker(epoch_file, os.getpid()).touch()
    deadline = time.monotonic() + timeout_s
    path = Path(epoch_file)
    while True:
        try:
            return float(path.read_text())
        except (OSError, ValueError):
            if time.monotonic() > deadline:
                raise EpochTimeout(f"--epoch: no epoch in {epoch_file} after {timeout_s:g} s") from None
            time.sleep(poll_s)


def release_epoch(epoch_file: str | Path, epoch_unix_s: float) -> None:
    """Write the epoch for every process waiting on ``epoch_file`` (atomically: tmp, then rename)."""
    from vehicle_agent.process import replace_file

    replace_file(epoch_file, repr(epoch_unix_s))


#: A corrected clock takes its offset from the latest this many readings of its reference ...
CLOCK_SYNC_WINDOW = 30
#: ... once this many of them agree to within ``CLOCK_AGREEMENT_S`` (wall s): locked.  Locked, a
#: reading more than ``CLOCK_GATE_S`` from the offset is refused (counted), never followed: one
#: absurd or forged SYSTEM_TIME must not move a team's mission clock, nor many of them in flight.
CLOCK_LOCK_READINGS = 3
CLOCK_AGREEMENT_S = 0.05
CLOCK_GATE_S = 0.05
#: A reference reading outside these UNIX times (2015 .. 2100) is no clock's.
PLAUSIBLE_UNIX_S = (1.42e9, 4.1e9)


class CorrectedWall:
    """A host's clock corrected to a reference clock it hears: on a companion computer, its
    autopilot's GPS time (SYSTEM_TIME), which every vehicle of a team shares to microseconds
    whatever the companions' own clocks say (a companion without NTP is seconds off).

    Called, it gives the corrected UNIX time: ``host() + offset_s``.  :meth:`observe` takes one
    reading of the reference, ``reference_s`` as it was sent, and the host time it arrived at; the
    reading is late by the link's latency, never early, so the offset is the largest candidate
    ``reference - arrival`` of the last ``window`` readings.  It locks (``locked``) once
    ``CLOCK_LOCK_READINGS`` candidates agree to ``CLOCK_AGREEMENT_S``; until then the offset is
    0, the host's own clock (NTP assumed).  Locked, it follows only readings within
    ``CLOCK_GATE_S`` of its offset (it slews, never steps: the lock comes in the pre-flight);
    the others are counted in ``refused``, as are implausible ones.  ``host``: the host's clock,
    UNIX s."""

    def __init__(self, host: Callable[[], float] = time.time, window: int = CLOCK_SYNC_WINDOW) -> None:
        self.host = host
        self.offset_s = 0.0
        self.samples = 0  # readings followed
        self.refused = 0  # readings refused: implausible, or (locked) outside the gate
        self.locked = False
        self._candidates: deque[float] = deque(maxlen=window)

    def __call__(self) -> float:
        return self.host() + self.offset_s

    def observe(self, reference_s: float, arrival_host_s: float) -> bool:
        """One reading of the reference clock; whether it was followed."""
        low, high = PLAUSIBLE_UNIX_S
        candidate = reference_s - arrival_host_s
        if not (low <= reference_s <= high and math.isfinite(candidate)):
            self.refused += 1
            return False
        if self.locked and abs(candidate - self.offset_s) > CLOCK_GATE_S:
            self.refused += 1
            return False
        self._candidates.append(candidate)
        self.samples += 1
        if not self.locked:
            agreeing = [c for c in self._candidates if abs(c - candidate) <= CLOCK_AGREEMENT_S]
            if len(agreeing) < CLOCK_LOCK_READINGS:
                return True
            self.locked = True
            self._candidates = deque(agreeing, maxlen=self._candidates.maxlen)
        self.offset_s = max(self._candidates)
        return True


class Clock(Protocol):
    speedup: float

    def now_s(self) -> float:
        """Mission time, seconds."""

    def wall_delay_s(self, mission_s: float) -> float:
        """Wall seconds that ``mission_s`` of mission time take."""


class MissionClock:
    """Real time times ``speedup``, from ``epoch_unix_s`` (default: now)."""

    def __init__(self, epoch_unix_s: float | None = None, speedup: float = 1.0,
                 wall: Callable[[], float] = time.time) -> None:
        if not speedup > 0.0:
            raise ValueError(f"speedup must be > 0, got {speedup}")
        self._wall = wall
        self.epoch_unix_s = wall() if epoch_unix_s is None else float(epoch_unix_s)
        self.speedup = float(speedup)

    def now_s(self) -> float:
        return (self._wall() - self.epoch_unix_s) * self.speedup

    def wall_delay_s(self, mission_s: float) -> float:
        return mission_s / self.speedup

    def unix_time_s(self, mission_s: float) -> float:
        """The simulated UNIX time of a mission instant (epoch + mission time)."""
        return self.epoch_unix_s + mission_s


class ManualClock:
    """A clock that only moves when told to (tests, in-process replays)."""

    def __init__(self, start_s: float = 0.0, speedup: float = 1.0) -> None:
        self.t_s = float(start_s)
        self.speedup = speedup
        self.epoch_unix_s = 0.0

    def now_s(self) -> float:
        return self.t_s

    def advance(self, dt_s: float) -> None:
        self.t_s += dt_s

    def wall_delay_s(self, mission_s: float) -> float:
        return mission_s / self.speedup

    def unix_time_s(self, mission_s: float) -> float:
        return self.epoch_unix_s + mission_s


def wait_for_input_or(clock: Clock, due_s: float, fds: Sequence[int], on_time: bool = False) -> list[int]:
    """Return when one of ``fds`` is readable or mission time reaches ``due_s`` (or after
    :data:`MAX_SLEEP_WALL_S`): the ``fds`` found readable (empty: the time came).  With
    ``on_time``, sleep only until :data:`SPIN_WALL_S` before the deadline and poll from there, so
    that the caller acts within tens of microseconds of it: for scheduled transmissions (a
    broadcast at k P, a sensor sample), whose lateness would otherwise add to the network's
    delay."""
    wait_s = clock.wall_delay_s(due_s - clock.now_s())
    if not on_time or wait_s > SPIN_WALL_S:
        sleep_s = wait_s - SPIN_WALL_S if on_time else wait_s
        return select.select(fds, [], [], min(max(sleep_s, 0.0), MAX_SLEEP_WALL_S))[0]
    while clock.now_s() < due_s:
        readable = select.select(fds, [], [], 0.0)[0]
        if readable:
            return readable
    return []
