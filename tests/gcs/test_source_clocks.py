"""The clock mapping (``gcs.source_clocks``): a source's SYSTEM_TIME places its boot clock on
mission time, so a message is stamped with the time of the state it carries, not its reception."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

from gcs.source_clocks import SOURCE_LAG_S, SOURCE_LEAD_S, SourceClocks

EPOCH_S = 1_798_000_000.0


def _system_time(mission_s: float, boot_ms: int):
    return mavlink2.MAVLink_system_time_message(int((EPOCH_S + mission_s) * 1e6), boot_ms)


def test_a_source_clock_maps_boot_time_onto_mission_time_from_its_first_system_time():
    clocks = SourceClocks(EPOCH_S)
    assert clocks.mission_time_s(1, 1, 5_000, t=7.0) == 7.0  # unknown clock: at reception
    assert clocks.take_system_time(_system_time(10.0, 12_000), 1, 1, t=10.2) == 10.0  # now known
    assert clocks.take_system_time(_system_time(11.0, 13_000), 1, 1, t=11.2) is None  # known before
    # boot 12.5 s is mission 10.5 s: a message received 3 s late (a busy logger) keeps its time
    assert abs(clocks.mission_time_s(1, 1, 12_500, t=13.5) - 10.5) < 1e-9
    assert clocks.mission_time_s(1, 191, 12_500, t=13.5) == 13.5  # another component: its own clock


def test_an_implausible_clock_is_not_believed():
    clocks = SourceClocks(EPOCH_S)
    # a SYSTEM_TIME ahead of its reception by more than SOURCE_LEAD_S: not the mission clock
    assert clocks.take_system_time(_system_time(10.0 + SOURCE_LEAD_S + 1.0, 1_000), 2, 1, t=10.0) is None
    assert clocks.mission_time_s(2, 1, 1_000, t=10.0) == 10.0
    clocks.take_system_time(_system_time(10.0, 1_000), 2, 1, t=10.0)
    # a message whose mapped time is more than SOURCE_LAG_S before its reception: at reception
    assert clocks.mission_time_s(2, 1, 1_000, t=10.0 + SOURCE_LAG_S + 5.0) == 10.0 + SOURCE_LAG_S + 5.0
    assert SourceClocks(None).take_system_time(_system_time(1.0, 1_000), 3, 1, t=1.0) is None  # no epoch
