"""Companions whose clocks disagree (issue 23): each agent takes mission time from its autopilot's
clock (``vehicle_agent.clock.CorrectedWall`` on SYSTEM_TIME: GPS time on a real vehicle, our
SITL's mission clock here), so a team whose hosts' clocks are 50 ms and 2 s apart still flies
one mission time, signed; the summary says what each agent corrected and how old its peers'
states were when they came.  With the host clocks as they are, the same team does not track,
and the summary says why."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from gcs.fidelity import start_spread
from tests.processes import REPO, write_team_mission
from vehicle_agent.clock import CorrectedWall
from vehicle_agent.mission import load_mission
from vehicle_agent.signing import write_new_key

OFFSETS_S = (0.0, 0.05, -2.0)  # agent k's host clock this wrong (wall s)
SPEEDUP = 3.0
DELAY_S = 0.5  # the relay's (TEAM_COMMS)


def test_a_corrected_wall_locks_on_agreeing_readings_and_takes_the_quickest():
    host_s = [1.7e9]
    wall = CorrectedWall(lambda: host_s[0], window=5)
    assert wall() == 1.7e9 and not wall.locked  # the host's clock until it locks
    # The reference is 2 s behind the host; readings arrive 5, 1 and 3 ms after they were sent.
    for latency_s in (0.005, 0.001, 0.003):
        assert wall.observe(reference_s=host_s[0] - 2.0 - latency_s, arrival_host_s=host_s[0])
    assert wall.locked and wall.offset_s == pytest.approx(-2.001) and wall() == pytest.approx(1.7e9 - 2.001)
    for latency_s in (0.004,) * 5:  # the 1 ms reading falls out of the window
        wall.observe(host_s[0] - 2.0 - latency_s, host_s[0])
    assert wall.offset_s == pytest.approx(-2.004) and wall.samples == 8


def test_absurd_or_forged_readings_never_move_a_corrected_wall():
    """What the fuzz test sends on the autopilot link (``tests/fuzz.py``): SYSTEM_TIME 1e9 s
    ahead, 1e6 s behind, 2**63 us; before the lock they cannot make one (they disagree with each
    other), after it they are outside the gate."""
    host_s = 1.7e9
    wall = CorrectedWall(lambda: host_s)
    absurd = (host_s + 1e9, host_s - 1e6, 2 ** 63 / 1e6, math.nan, 0.0)
    for reference_s in absurd:
        wall.observe(reference_s, host_s)
    assert not wall.locked and wall.offset_s == 0.0
    for _ in range(3):
        wall.observe(host_s + 0.25, host_s)  # the autopilot's clock, 0.25 s ahead
    assert wall.locked and wall.offset_s == pytest.approx(0.25)
    refused = wall.refused
    for _ in range(1000):  # a flood of one forged reading, in flight
        for reference_s in absurd + (host_s + 0.4,):
            assert not wall.observe(reference_s, host_s)
    assert wall.offset_s == pytest.approx(0.25) and wall.refused == refused + 6000


def _fly(tmp_path, *flags):
    mission_path = write_team_mission(tmp_path / "m.yaml", 30.0)
    key = write_new_key(tmp_path / "team.key")
    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "gcs", "mission", "run", str(mission_path), "--out", str(out), "-q",
                           "--speedup", repr(SPEEDUP), "--signing-key", key.path,
                           "--test-clock-offsets-s", ",".join(map(repr, OFFSETS_S)), *flags],
                          cwd=REPO, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    return done, json.loads((out / "summary.json").read_text()), load_mission(mission_path)


def test_a_team_whose_host_clocks_are_50_ms_and_2_s_apart_tracks_on_its_autopilots_time(tmp_path):
    done, summary, mission = _fly(tmp_path)
    for k, offset_s in enumerate(OFFSETS_S, 1):
        clock = summary["clocks"][f"agent{k}"]
        assert clock["source"] == "autopilot" and clock["host_offset_s"] == offset_s and clock["readings"] > 10
        # The correction undoes the host's error to the SYSTEM_TIME link's latency and the SITL's
        # step (measured within 1 ms).
        assert clock["correction_s"] == pytest.approx(-offset_s, abs=0.005), clock
        # Each peer's quickest state came after the relay's delay, as on one clock (measured
        # 0.490-0.493 s: within 10 ms of mission time).
        assert set(clock["peer_delay_min_s"]) == {str(j) for j in (1, 2, 3) if j != k}
        for delay_s in clock["peer_delay_min_s"].values():
            assert delay_s == pytest.approx(DELAY_S, abs=0.03), clock
    assert summary["signing"] is not None
    refused = [summary["processes"][f"agent{k}"]["input"]["rejected_by_reason"] for k in (1, 2, 3)]
    assert not any(r.get(reason) for r in refused for reason in ("unsigned", "bad_signature", "replay")), refused
    assert summary["warnings"] == [] and summary["J_complete"]
    # J (eq. (29)) inside the simulator's spread from starts moved 1 cm and 2 mrad, widened 1 %.
    spread = start_spread(mission, position_sigma_m=0.01, heading_sigma_rad=0.002)
    assert spread["J_p5"] * 0.99 <= summary["J"] <= spread["J_p95"] * 1.01, (summary["J"], spread)
    assert "clocks (from autopilot): agent1 corrected by" in done.stdout


def test_on_the_host_clocks_as_they_are_the_same_team_does_not_track_and_the_summary_says_why(tmp_path):
    done, summary, mission = _fly(tmp_path, "--clock", "host")
    clocks = summary["clocks"]
    assert {c["source"] for c in clocks.values()} == {"host"}
    # Agent 3's clock is 2 s (6 mission s) behind: every peer state is from its future, and its
    # own are too old for the others.
    assert clocks["agent3"]["peer_delay_min_s"] == {}
    warnings = "\n".join(summary["warnings"])
    assert "agent3 used no state of peers 1, 2" in warnings
    # Agents 1 and 2 are 50 ms (0.15 mission s) apart: each sees the other's states that much off.
    assert clocks["agent1"]["peer_delay_min_s"]["2"] == pytest.approx(DELAY_S - 0.15, abs=0.03)
    assert "agent2: the states of peer 1 came at least 0.6" in warnings
    spread = start_spread(mission, position_sigma_m=0.01, heading_sigma_rad=0.002)
    assert summary["J"] > 1.5 * spread["J_p95"], (summary["J"], spread)  # measured 27.6 against 6.9
