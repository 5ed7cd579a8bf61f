"""The benches' steal-time meter (bench/machine.py) reads /proc/stat's cpu line right."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

from machine import StealMeter, cpu_times  # noqa: E402

STAT = """cpu  2411461 1 441887 5754094 14793 0 31142 302691 0 0
cpu0 1205730 0 220943 2877047 7396 0 15571 151345 0 0
intr 123 0 0
"""


def test_steal_and_total_come_from_the_all_cpus_line():
    steal, total = cpu_times(STAT)
    assert steal == 302691
    assert total == 2411461 + 1 + 441887 + 5754094 + 14793 + 0 + 31142 + 302691  # guest time is inside user


@pytest.mark.parametrize("text", ["intr 1 2 3\n", "cpu  1 2 3 4\n"])
def test_a_stat_without_steal_time_is_an_error(text):
    with pytest.raises(ValueError):
        cpu_times(text)


def test_the_share_stolen_between_two_reads(tmp_path):
    stat = tmp_path / "stat"
    stat.write_text("cpu  100 0 100 700 0 0 0 100 0 0\n")
    meter = StealMeter(stat).start()
    stat.write_text("cpu  150 0 150 1000 0 0 0 200 0 0\n")   # 500 ticks more, 100 of them stolen
    assert meter.percent() == pytest.approx(20.0, abs=1e-12)
    stat.unlink()
    assert math.isnan(meter.percent())


@pytest.mark.skipif(not Path("/proc/stat").exists(), reason="Linux /proc only")
def test_this_machines_steal_is_a_share():
    meter = StealMeter().start()
    time.sleep(0.1)  # 10 clock ticks a CPU at the usual 100 Hz
    assert 0.0 <= meter.percent() <= 100.0
