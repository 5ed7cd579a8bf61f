"""Lateness accounting for on-time loops: a fixed-bin histogram of lateness (the relay's
delay error, an agent's control ticks) and the agent's control-period accounting.

Both are cheap enough to run on every event: one integer bin increment and a few float
operations, no allocation per event (the bins are allocated once).
"""

from __future__ import annotations

import array
import math

import numpy as np

HISTOGRAM_BIN_S = 1e-6           # default resolution (the relay's delay error)
HISTOGRAM_RANGE_S = 0.1          # beyond this a value goes to the overflow bin (max stays exact)
#: An agent's control-tick lateness: 20 us bins up to 200 ms (10 000 bins, 80 kB).
TICK_LATENESS_BIN_S = 20e-6
TICK_LATENESS_RANGE_S = 0.2
#: An agent's control-tick cost (CPU): 1 us bins up to 20 ms (20 000 bins, 160 kB).
TICK_COST_BIN_S = 1e-6
TICK_COST_RANGE_S = 0.02


class LatenessHistogram:
    """Lateness values (seconds, >= 0) in ``bin_s`` bins up to ``range_s``, plus an overflow
    bin; the count, sum and exact maximum.  A negative value (early) is counted in ``early``
    and binned as 0."""

    def __init__(self, bin_s: float = HISTOGRAM_BIN_S, range_s: float = HISTOGRAM_RANGE_S) -> None:
        self.bin_s = bin_s
        self.bins = int(round(range_s / bin_s))
        # (an array.array, not numpy: ``add`` runs every control tick, where indexing a numpy array
        # costs tens of microseconds after the loop's sleep; numpy reads it in place for quantiles)
        self.counts = array.array("q", bytes(8 * (self.bins + 1)))  # int64 per bin; last bin: overflow
        self.count = 0
        self.sum_s = 0.0
        self.max_s = 0.0
        self.early = 0

    def add(self, error_s: float) -> None:
        if error_s < 0.0:
            self.early += 1
            error_s = 0.0
        index = int(error_s / self.bin_s)
        self.counts[index if index < self.bins else self.bins] += 1
        self.count += 1
        self.sum_s += error_s
        if error_s > self.max_s:
            self.max_s = error_s

    def cumulative_counts(self) -> np.ndarray:
        """(bins + 1,) int64: how many values fell in each bin or an earlier one."""
        return np.cumsum(np.frombuffer(self.counts, dtype=np.int64))

    def quantile_s(self, q: float, cumulative: np.ndarray | None = None) -> float:
        """The q-quantile (0..1), to the bin's centre (never above the exact max).
        ``cumulative``: the bins' cumulative counts (:meth:`cumulative_counts`) if the caller has
        them (several quantiles)."""
        if self.count == 0:
            return math.nan
        rank = max(1, math.ceil(q * self.count))
        index = int(np.searchsorted(self.cumulative_counts() if cumulative is None else cumulative, rank))
        return self.max_s if index >= self.bins else min((index + 0.5) * self.bin_s, self.max_s)

    def summary_ms(self) -> dict:
        """``{"count", "median", "p99", "max", "mean", "early"}``, times in milliseconds."""
        if self.count == 0:
            return {"count": 0, "median": None, "p99": None, "max": None, "mean": None, "early": 0}
        cumulative = self.cumulative_counts()  # (once for both quantiles: the stats file has it every second)
        return {"count": self.count,
                "median": round(self.quantile_s(0.5, cumulative) * 1e3, 4),
                "p99": round(self.quantile_s(0.99, cumulative) * 1e3, 4),
                "max": round(self.max_s * 1e3, 4),
                "mean": round(self.sum_s / self.count * 1e3, 4),
                "early": self.early}


class TickAccounting:
    """Whether a periodic control loop met its period, tick by tick.

    The loop's schedule is the instants k P (``period_s``, mission seconds).  A tick is
    *served* when the loop computes a command for it: its lateness is the mission time at
    which that computation starts minus the tick's instant, kept in wall seconds (mission
    seconds / ``speedup``) in a :class:`LatenessHistogram`.  A tick is *missed* if it was
    served more than one period late (``ticks_late``) or never served (``ticks_skipped``: a
    loop that wakes past the next instant goes on from the next instant still ahead, so the
    instants in between are skipped).  ``ticks_due`` = served + skipped; the miss fraction is
    ``ticks_missed / ticks_due``.  Only instants from ``from_s`` on count (the agent: the
    mission, t >= 0, not the pre-flight).
    """

    def __init__(self, period_s: float, speedup: float = 1.0, from_s: float = 0.0) -> None:
        self.period_s = period_s
        self.speedup = speedup
        self.from_s = from_s
        self.lateness = LatenessHistogram(TICK_LATENESS_BIN_S, TICK_LATENESS_RANGE_S)
        self.cost = LatenessHistogram(TICK_COST_BIN_S, TICK_COST_RANGE_S)
        self.served = 0
        self.late = 0
        self.skipped = 0
        #: Missed ticks by the tenth of the mission second their instant falls in (where in the
        #: second the loop falls behind: a once-a-second burst shows as one tenth)
        self.missed_by_tenth_s = [0] * 10

    def record(self, tick_s: float, started_s: float, next_tick_s: float) -> None:
        """Tick ``tick_s`` served from ``started_s``; the loop's next tick is ``next_tick_s``
        (mission seconds); the instants in between were skipped."""
        if tick_s >= self.from_s:
            late_s = started_s - tick_s
            self.lateness.add(late_s / self.speedup)
            self.served += 1
            if late_s > self.period_s:
                self.late += 1
                self._missed_at(tick_s)
        first_skipped_s = max(tick_s + self.period_s, self.from_s)
        if next_tick_s > first_skipped_s:
            skipped = round((next_tick_s - first_skipped_s) / self.period_s)
            self.skipped += skipped
            for i in range(skipped):
                self._missed_at(first_skipped_s + i * self.period_s)

    def _missed_at(self, tick_s: float) -> None:
        self.missed_by_tenth_s[min(int(tick_s % 1.0 * 10.0 + 1e-9), 9)] += 1  # (1e-9: k P in floats)

    def record_cost(self, tick_s: float, cost_s: float) -> None:
        """The CPU seconds the loop spent on tick ``tick_s``, from reading its inputs to sending its
        setpoint (counted, like the lateness, from ``from_s`` on)."""
        if tick_s >= self.from_s:
            self.cost.add(cost_s)

    def counters(self) -> dict:
        """``ticks_due``, ``ticks_missed`` (late + skipped), ``ticks_late``, ``ticks_skipped``,
        ``ticks_missed_by_tenth_s`` (10 counts: the missed ticks whose instant is in each tenth of
        a mission second),
        ``tick_late_ms`` (the lateness summary, wall milliseconds) and ``tick_cost_ms`` (the CPU
        cost summary of a tick, milliseconds)."""
        return {"ticks_due": self.served + self.skipped, "ticks_missed": self.late + self.skipped,
                "ticks_late": self.late, "ticks_skipped": self.skipped,
                "ticks_missed_by_tenth_s": list(self.missed_by_tenth_s), "tick_late_ms": self.lateness.summary_ms(),
                "tick_cost_ms": self.cost.summary_ms()}
