"""The safety ladders and the team stop on real autopilot teams (``swarmtrack mission run
--autopilot ...``: the real SITL instances, the agents, the relay, the target emulator, a tap per
autopilot and the logger, every one a real process; docs/safety.md).  What the vehicles did is read
from the autopilots' own HEARTBEATs, which the taps bring to the logger's tlog from each autopilot's
ground-station link: an observer that is not the agents.

* target loss (PX4 SIH pair): the sensor goes quiet twice; the agents orbit the last estimate 3 s
  after the last sample, take the law up again when samples come back, and on the second, longer
  outage hand each vehicle to PX4's hold (AUTO.LOITER) 12 s after the last sample, at the instants
  the in-process simulator gives for the same mission;
* peer loss and Ctrl-C (ArduCopter pair): the relay killed (and not restarted) at 5 s, each agent
  says it flies alone once its peer has been silent for the silence timeout and flies on in GUIDED;
  SIGINT to ``mission run`` then puts both in LOITER, confirmed by their HEARTBEATs before anything
  stops, and the summary has the time each flew alone.
"""

from __future__ import annotations

import json
import os
import signal

import pytest

from gcs.tlog import mission_time_s, read_tlog
from sitl.simulator import simulate
from tests.autopilots.flight import pair_mission
from vehicle_agent.agent import AgentConfig
from vehicle_agent.conventions import AGENT_REPORT_COMPID
from vehicle_agent.mission import load_mission

PX4_OFFBOARD = 6 << 16
PX4_AUTO_LOITER = (4 << 16) | (3 << 24)
ARDUCOPTER_GUIDED, ARDUCOPTER_LOITER = 4, 5
SAFETY_ARMED = 128
SILENCE_TIMEOUT_S = AgentConfig.silence_timeout_s  # (the agents' default --silence-timeout-s, mission s)
#: The two outages and the ladder (sensor every 1 s): the last sample before the first is at 7 s,
#: so the orbit begins at 10 s and samples are back at 14 s (4 s quiet: no hold); the second's last
#: sample is at 19 s: orbit at 22 s, hold at 31 s, and the vehicles stay in hold (resume_after_hold false).
OUTAGES = """
target:
  start_m: [10.0, 10.0]
  speed_m_s: 0.6
  heading_rad: 0.0
  sensor_period_s: 1.0
  sensor_outages: [{start_s: 8.0, end_s: 14.0}, {start_s: 20.0, end_s: 60.0}]
safety:
  target_lost: {orbit_after_s: 3.0, hold_after_s: 12.0, rtl_after_s: null}
"""
OUTAGE_DURATION_S = 38.0


def _records(out) -> list[tuple[float, object]]:
    """``(mission s, message)`` of every frame of ``out``'s tlog."""
    epoch = json.loads((out / "processes.json").read_text())["epoch_unix_s"]
    return [(mission_time_s(r.timestamp_us, epoch), r.message) for r in read_tlog(out / "mission.tlog")]


def _heartbeats(records, sysid: int) -> list[tuple[float, int, bool]]:
    """``(mission s, custom_mode, armed)`` of the autopilot ``sysid``'s own HEARTBEATs (compid 1)."""
    return [(t, m.custom_mode, bool(m.base_mode & SAFETY_ARMED)) for t, m in records
            if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid and m.get_srcComponent() == 1]


def _said(records, sysid: int) -> list[tuple[float, str]]:
    """What agent ``sysid`` said to the ground station (its STATUSTEXTs to the logger)."""
    return [(t, m.text) for t, m in records if m.get_type() == "STATUSTEXT" and m.get_srcSystem() == sysid
            and m.get_srcComponent() == AGENT_REPORT_COMPID]


def test_a_px4_pair_climbs_the_target_loss_ladder_at_the_simulators_instants(px4_dir, mission_runs, tmp_path):
    path = pair_mission(tmp_path / "outages.yaml", OUTAGE_DURATION_S, OUTAGES)
    (expected,) = simulate([load_mission(path)], record=False, engine="numpy")
    simulated = [(e["step"], e["mission_s"]) for e in expected.extra["target_lost"]]
    assert [s for s, _ in simulated] == ["orbit", "track", "orbit", "hold"], simulated
    out = tmp_path / "run"
    runner = mission_runs(path, out, "--autopilot", "px4-copter", "--json")
    stdout, stderr = runner.reap(timeout_s=240.0)
    assert runner.returncode == 0, (runner.returncode, stderr[-3000:], stdout[-3000:])
    summary = json.loads(stdout)
    target = json.loads((out / "processes" / "target.json").read_text())
    # 8 .. 13 s and 20 .. 37 s of the mission, and those of the team stop's seconds after it: the target
    # runs on while the agents confirm their stop (here 1.0 s) and STOP_SETTLE_S after (withheld 25-27 here)
    assert 6 + 18 <= target["samples_withheld_by_outages"] <= 6 + 18 + 8, target
    records = _records(out)
    hold_s = dict(simulated[3:])["hold"]
    for k in (1, 2):
        agent = summary["agents"][f"agent{k}"]
        flown = [(e["step"], e["mission_s"]) for e in agent["target_lost"]["events"]]
        print(f"agent{k}: ladder {flown} (simulator {simulated})")
        assert [s for s, _ in flown] == [s for s, _ in simulated], (k, flown)
        # (each step at its sample's age: the agent's own clock, whatever the autopilot does)
        assert all(abs(t - t_sim) <= 0.1 for (_, t), (_, t_sim) in zip(flown, simulated)), (k, flown, simulated)
        assert agent["target_lost"]["mode"]["confirmed"] and agent["phase"] == "holding: target lost", agent
        modes = _heartbeats(records, k)
        assert {mode for t, mode, _ in modes if 0.0 <= t <= hold_s - 0.5} == {PX4_OFFBOARD}, (k, modes)
        held = [(t, armed) for t, mode, armed in modes if mode == PX4_AUTO_LOITER and t >= hold_s]
        assert held and held[0][0] - hold_s <= 2.0, (k, modes)  # (PX4 reports its mode at 1 Hz on that link)
        assert {mode for t, mode, _ in modes if t >= held[0][0]} == {PX4_AUTO_LOITER}  # it stays in hold
        assert all(armed for _, armed in held)
        said = [text for _, text in _said(records, k)]
        assert any(text.startswith("target lost 3 s: orbiting") for text in said), said
        assert any(text.startswith("target lost 12 s: AUTO.LOITER") for text in said), said
        print(f"vehicle {k}: AUTO.LOITER in its HEARTBEAT {held[0][0] - hold_s:.2f} s after the hold step")


def test_an_arducopter_pair_flies_alone_without_the_relay_and_ctrl_c_leaves_both_in_loiter(ardupilot_dir, mission_runs,
                                                                                            tmp_path):
    path = pair_mission(tmp_path / "pair.yaml", 300.0, "safety: {target_lost: null}\n")
    out = tmp_path / "run"
    runner = mission_runs(path, out, "--autopilot", "ardupilot-copter", "--keep-going", "--json")
    kill_s = runner.wait_until(5.0, timeout_s=240.0)  # (ArduCopter's EKF takes about 45 s to use its GPS)
    os.kill(runner.pid_of("relay"), signal.SIGKILL)
    runner.wait_until(kill_s + SILENCE_TIMEOUT_S + 8.0, timeout_s=60.0)
    interrupted_s = runner.mission_time_s()
    runner.process.send_signal(signal.SIGINT)
    stdout, stderr = runner.reap(timeout_s=60.0)
    assert runner.returncode == 130, (runner.returncode, stderr[-3000:])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and [d["process"] for d in summary["died"]] == ["relay"]
    team = summary["team_stop"]
    assert team["confirmed"] == 2 and team["actions"] == ["hold"] and team["slowest_wall_s"] <= 5.0, team
    records = _records(out)
    for k in (1, 2):
        agent = summary["agents"][f"agent{k}"]
        (dropped,) = [e["mission_s"] for e in agent["peer_events"] if e["event"] == "dropped"]
        # (its peer's last state came at most a broadcast period, 1 s, before the kill)
        assert SILENCE_TIMEOUT_S - 1.0 <= dropped - kill_s <= SILENCE_TIMEOUT_S + 0.5, (k, dropped, kill_s)
        alone = [t for t, text in _said(records, k) if text.startswith("flying alone: every peer silent")]
        assert alone and abs(alone[0] - dropped) <= 0.5, (k, alone, dropped)
        # alone from the drop to its stop (the runner stops the agents just after the Ctrl-C)
        assert agent["alone_s"] == pytest.approx(interrupted_s - dropped, abs=1.5), agent
        modes = _heartbeats(records, k)
        # in GUIDED and armed from t = 0 to the Ctrl-C, alone or not: the agent flew on without its peer
        assert {(mode, armed) for t, mode, armed in modes if 0.0 <= t <= interrupted_s - 0.5} == \
            {(ARDUCOPTER_GUIDED, True)}, (k, modes)
        # and its own autopilot's last word is LOITER, armed: in hold where it was
        t_last, mode_last, armed_last = modes[-1]
        assert mode_last == ARDUCOPTER_LOITER and armed_last and t_last > interrupted_s, (k, modes[-5:])
        print(f"vehicle {k}: peer dropped {dropped - kill_s:.2f} s after the relay's kill, alone "
              f"{agent['alone_s']:.1f} s, stop confirmed {team['vehicles'][f'agent{k}']['after_wall_s']:.3f} s after it was asked")
    print(f"team stop: {team}")
