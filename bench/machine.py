"""What the machine itself did during a bench: the share of its CPU time the hypervisor took.

On a virtual machine, "steal" is time a virtual CPU was ready to run but the host ran something
else (``/proc/stat``, the eighth value of the ``cpu`` line). The load average does not show it:
a bench can run at a load of 0.05 and still lose a quarter of the machine (28 % was measured
here during one fuzz test). Every figure a real-time bench prints is worth reading beside it.
"""

from __future__ import annotations

import math
from pathlib import Path

PROC_STAT = Path("/proc/stat")


def cpu_times(stat_text: str) -> tuple[int, int]:
    """``(steal, total)`` clock ticks of all CPUs from the ``cpu`` line of ``/proc/stat`` text;
    ValueError if there is none. Total is user + nice + system + idle + iowait + irq + softirq +
    steal (guest time is already inside user and nice)."""
    for line in stat_text.splitlines():
        fields = line.split()
        if fields and fields[0] == "cpu":
            ticks = [int(value) for value in fields[1:9]]
            if len(ticks) < 8:
                raise ValueError(f"a cpu line without steal time: {line!r}")
            return ticks[7], sum(ticks)
    raise ValueError("no cpu line")


class StealMeter:
    """The share of the machine's CPU time stolen by the host between ``start()`` and
    ``percent()`` (0-100 %; NaN where ``/proc/stat`` cannot be read)."""

    def __init__(self, stat_path: Path = PROC_STAT) -> None:
        self.stat_path = stat_path
        self._start: tuple[int, int] | None = None

    def _read(self) -> tuple[int, int] | None:
        try:
            return cpu_times(self.stat_path.read_text())
        except (OSError, ValueError):
            return None

    def start(self) -> "StealMeter":
        self._start = self._read()
        return self

    def percent(self) -> float:
        end = self._read()
        if self._start is None or end is None or end[1] <= self._start[1]:
            return math.nan
        return 100.0 * (end[0] - self._start[0]) / (end[1] - self._start[1])
