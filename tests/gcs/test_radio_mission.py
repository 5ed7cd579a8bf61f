"""Missions with the radio model (comms.radio) and the compact state message, flown as processes
(``swarmtrack mission run``: SITL vehicles, agents, the relay playing the radio channel, target,
logger) and compared with the in-process simulator on the same file: the fidelity check of
docs/fidelity.md, extended to the radio (docs/radio.md)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml

from gcs.recording_reader import read_recording
from gcs.tlog import read_tlog
from sitl.simulator import simulate
from vehicle_agent.mission import load_mission, with_overrides


#: Draws of the channel's order the simulator flies for the saturated mission's J distribution.
DRAWS = 32


def _fly(mission_runs, mission, tmp_path, speedup: float) -> tuple[dict, object]:
    """Write ``mission`` and fly it as processes at ``speedup``: (summary, the run's folder)."""
    path = tmp_path / "mission.yaml"
    path.write_text(yaml.safe_dump(mission.to_dict(), sort_keys=False))
    out = tmp_path / "run"
    runner = mission_runs(path, out, "--speedup", str(speedup), "--json")
    stdout, stderr = runner.reap()
    assert runner.returncode == 0, stderr
    return json.loads(stdout), out


def test_a_compact_team_on_the_radio_flies_as_the_simulator_does_and_logs_its_bytes(mission_runs, tmp_path):
    """Three vehicles, SWARM_STATE on a 64 kbit/s channel (3 % of its airtime: no queueing to
    speak of), beacon law, tau = 1 s: J within 2 % of the simulator's, as the default mission
    (docs/fidelity.md); every agent puts 40 + 21 bytes a second on the swarm link (a
    SWARM_STATE and a HEARTBEAT), which the recording shows per vehicle."""
    mission = with_overrides(load_mission("missions/default.yaml"), {
        "duration_s": 40.0, "comms.state_message": "compact", "comms.radio": {}})
    summary, out = _fly(mission_runs, mission, tmp_path, 2)
    (expected,) = simulate([mission], record=False)
    print(f"J stack {summary['J']:.4f}, simulator {expected.J:.4f}: ratio {summary['J'] / expected.J:.4f}")
    assert summary["J"] == pytest.approx(expected.J, rel=0.02)
    assert summary["swarm_link"]["state_message"] == "compact"
    assert summary["swarm_link"]["radio"]["dropped_queue"] == 0
    assert summary["relay"]["by_type"]["SWARM_STATE"]["received"] >= 3 * 40
    assert "ODOMETRY" not in summary["relay"]["by_type"]
    for k in (1, 2, 3):
        agent = json.loads((out / "processes" / f"agent{k}.json").read_text())
        assert agent["peer_states"] >= 2 * 38  # SWARM_STATE from both peers, decoded and used
    assert any(f.message.get_type() == "SWARM_STATE" for f in read_tlog(out / "mission.tlog"))
    recording = read_recording(out / "mission.rrd")
    for k in (1, 2, 3):
        per_second = recording[f"/radio/bytes_per_s/vehicle_{k}"]
        inside = per_second.scalars()[(per_second.times_s > 2.0) & (per_second.times_s < 38.0)]
        assert len(inside) >= 30 and np.median(inside) == 40 + 21


def test_a_saturated_channel_flown_as_processes_agrees_with_the_simulator(mission_runs, tmp_path):
    """Six vehicles of SWARM_STATE on a 4 kbit/s channel with 300-byte buffers ask for 6 (57 +
    38) * 8 / 4000 = 114 % of the airtime: the channel is full from the start, waits grow to the
    buffers' depth and the buffers drop frames.  Which frames drop depends on the order frames
    reach the channel, so at saturation J is a random variable even in the simulator (its order
    is drawn): the stack's J must lie within 3 standard deviations of the simulator's over 32 draws
    of that order (seeds; the starts are fixed), and the channel's figures, which do not depend on
    the order, must agree closely.  (Over 8 draws the reference was too rough: their mean 12.92 ±
    0.36 against 13.18 ± 0.51 over 64, where 7 draws in 64 are above 14; a stack run at 14.02
    failed it.)"""
    starts = [{"position_m": [3.0 * math.cos(a), 3.0 * math.sin(a)], "heading_rad": a + 1.5708}
              for a in np.linspace(0.0, 2 * math.pi, 6, endpoint=False)]
    mission = with_overrides(load_mission("missions/default.yaml"), {
        "duration_s": 60.0, "vehicles.initial": starts, "comms.delay_s": 0.1, "comms.state_message": "compact",
        "comms.radio": {"air_rate_bps": 4000.0, "queue_bytes": 300}})
    summary, _ = _fly(mission_runs, mission, tmp_path, 3)
    draws = simulate([with_overrides(mission, {"seed": seed}) for seed in range(DRAWS)], record=False)
    J = np.array([r.J for r in draws])
    radio = draws[0].extra["radio"]
    stack = summary["swarm_link"]["radio"]
    print(f"J stack {summary['J']:.4f}, simulator {J.mean():.4f} ± {J.std(ddof=1):.4f} over {DRAWS} draws; waits "
          f"{stack['max_wait_s']:.2f} / {radio['max_wait_s']:.2f} s; dropped {stack['dropped_queue']}/{stack['frames']}"
          f" / {radio['dropped_queue']}/{radio['frames']}")
    assert summary["J_complete"]
    assert abs(summary["J"] - J.mean()) < 3 * J.std(ddof=1)
    assert stack["max_wait_s"] == pytest.approx(radio["max_wait_s"], rel=0.1)
    # from t = 0, the same frames ask for the same airtime (the stack's last ones may miss the end)
    assert stack["offered_airtime_share"] == pytest.approx(radio["offered_airtime_share"], rel=0.02)
    # (the stack's frames also count the heartbeats from before t = 0, when the channel is idle)
    assert stack["dropped_queue"] / stack["frames"] == pytest.approx(radio["dropped_queue"] / radio["frames"], abs=0.03)
