"""Control-period accounting (``vehicle_agent.timing``) and its use in the agent's ticks."""

from __future__ import annotations

import pytest

from tests.vehicle_agent.test_agent_process import in_process_agent
from vehicle_agent.timing import LatenessHistogram, TickAccounting

PERIOD_S = 0.02


def test_on_time_ticks_are_not_missed():
    timing = TickAccounting(PERIOD_S, speedup=1.0)
    for k in range(100):
        timing.record(k * PERIOD_S, k * PERIOD_S + 0.0003, (k + 1) * PERIOD_S)
    counters = timing.counters()
    assert counters["ticks_due"] == 100 and counters["ticks_missed"] == 0
    assert counters["tick_late_ms"]["median"] == pytest.approx(0.3, abs=0.011)  # 20 us bins, centres
    assert counters["tick_late_ms"]["max"] == pytest.approx(0.3)


def test_a_tick_served_over_a_period_late_and_the_ticks_skipped_are_misses():
    """Tick 1.00 served 50 ms late: the loop goes on at 1.06, skipping 1.02 and 1.04."""
    timing = TickAccounting(PERIOD_S, speedup=1.0)
    timing.record(1.00, 1.05, 1.06)
    counters = timing.counters()
    assert (counters["ticks_due"], counters["ticks_missed"], counters["ticks_late"], counters["ticks_skipped"]) \
        == (3, 3, 1, 2)
    assert counters["ticks_missed_by_tenth_s"] == [3] + [0] * 9


def test_missed_ticks_are_counted_by_the_tenth_of_the_second_they_fall_in():
    """Tick 2.56 served 70 ms late skips 2.58, 2.60, 2.62: two misses in the sixth tenth of the
    second (2.56 and 2.58: 0.5-0.6 s), two in the seventh; on-time ticks count nowhere."""
    timing = TickAccounting(PERIOD_S, speedup=1.0)
    timing.record(2.54, 2.5401, 2.56)
    timing.record(2.56, 2.63, 2.64)
    assert timing.counters()["ticks_missed_by_tenth_s"] == [0, 0, 0, 0, 0, 2, 2, 0, 0, 0]


def test_a_tick_late_by_less_than_a_period_is_served_not_missed():
    timing = TickAccounting(PERIOD_S, speedup=1.0)
    timing.record(1.00, 1.019, 1.02)
    assert timing.counters()["ticks_missed"] == 0


def test_only_instants_of_the_mission_count():
    """Tick -0.04 s (pre-flight) served at 0.01 s: not accounted; of the instants it skips,
    -0.02 s is pre-flight, 0 s is the mission's (a miss)."""
    timing = TickAccounting(PERIOD_S, speedup=1.0)
    timing.record(-0.04, 0.01, 0.02)
    counters = timing.counters()
    assert (counters["ticks_due"], counters["ticks_missed"], counters["tick_late_ms"]["count"]) == (1, 1, 0)


def test_lateness_is_kept_in_wall_time():
    """At speedup 10, 10 ms of mission time late is 1 ms of wall time (the period is 2 ms wall)."""
    timing = TickAccounting(PERIOD_S, speedup=10.0)
    timing.record(1.00, 1.01, 1.02)
    assert timing.counters()["tick_late_ms"]["max"] == pytest.approx(1.0)


def test_histogram_overflow_keeps_the_exact_maximum():
    histogram = LatenessHistogram(bin_s=1e-3, range_s=0.01)
    for value_s in (0.001, 0.002, 5.0):
        histogram.add(value_s)
    summary = histogram.summary_ms()
    assert summary["count"] == 3 and summary["max"] == pytest.approx(5000.0)
    assert summary["p99"] == pytest.approx(5000.0)


def test_the_agent_counts_mission_ticks_late_and_skipped(tmp_path):
    """Pre-flight ticks (t < 0) are not accounted; a tick taken 50 ms late is a miss with the two
    it skips; the first setpoint's mission time is kept."""
    agent = in_process_agent(tmp_path, -PERIOD_S)
    try:
        agent.status.phase = "flying"  # (its links lead nowhere: setpoints go unanswered)
        agent.step()  # the pre-flight tick at -0.02 s
        assert agent.counters()["ticks_due"] == 0
        assert agent.counters()["first_setpoint_s"] == pytest.approx(-PERIOD_S)
        agent.clock.advance(PERIOD_S)
        agent.step()  # the tick at 0, on time
        agent.clock.advance(PERIOD_S + 0.05)
        agent.step()  # the tick at 0.02 s, 50 ms late: 0.04 and 0.06 skipped, next at 0.08
        counters = agent.counters()
    finally:
        agent.close()
    assert (counters["ticks_due"], counters["ticks_missed"], counters["ticks_skipped"]) == (4, 3, 2)
    assert agent.next_tick_s == pytest.approx(0.08)
    assert counters["tick_late_ms"]["max"] == pytest.approx(50.0)


def test_tick_cost_counts_mission_ticks_only():
    timing = TickAccounting(PERIOD_S, speedup=1.0)
    timing.record_cost(-0.02, 0.5)  # pre-flight: not counted
    for cost_s in (100e-6, 200e-6, 300e-6):
        timing.record_cost(0.0, cost_s)
    cost = timing.counters()["tick_cost_ms"]
    assert cost["count"] == 3 and cost["median"] == pytest.approx(0.2, abs=0.001)  # 1 us bins
    assert cost["max"] == pytest.approx(0.3)


def test_the_agent_reports_the_cpu_cost_of_its_mission_ticks(tmp_path):
    """Every tick of the mission (t >= 0) has its CPU cost counted, from reading inputs to the
    setpoint: positive, and below the control period (an idle in-process agent)."""
    agent = in_process_agent(tmp_path, -PERIOD_S)
    try:
        agent.status.phase = "flying"
        for _ in range(11):  # the ticks at -0.02 (not counted) and 0 .. 0.18 s
            agent.step()
            agent.clock.advance(PERIOD_S)
        cost = agent.counters()["tick_cost_ms"]
    finally:
        agent.close()
    assert cost["count"] == 10
    assert 0.0 < cost["median"] <= cost["max"] < PERIOD_S * 1e3
