"""Faults during a real multi-process mission (issue 5, item 3): every process real, on loopback,
under ``swarmtrack mission run``; the test plays the fault (``kill -9``, SIGSTOP) on a child's pid
from ``processes.json`` and the runner, given ``--restart-after-s``, starts the dead child again.
What happened is read back from ``summary.json`` (deaths, restarts, each agent's peer drops and
rejoins, autopilot link losses), the tlog (vehicle modes, STATUSTEXT) and the relay's stats.

Times are mission seconds; the runner looks at its children every ``POLL_S`` wall seconds, so a
death is recorded up to ``POLL_S * SPEEDUP`` mission seconds after the kill.  ``-s`` prints the
figures of docs/reliability.md.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from pathlib import Path

import pytest

from gcs.mission_runner import POLL_S
from gcs.tlog import mission_time_s, read_tlog
from tests.processes import write_team_mission
from vehicle_agent.conventions import AGENT_REPORT_COMPID, EXIT_CHILD_DOWN, EXIT_J_INCOMPLETE
from vehicle_agent.flight_modes import PX4_AUTO_LOITER as LOITER, PX4_OFFBOARD as OFFBOARD

SPEEDUP = 3.0
SILENCE_TIMEOUT_S = 5.0  # the agents' default --silence-timeout-s (mission s)
AUTOPILOT_TIMEOUT_WALL_S = 3.0  # the agents' default --autopilot-timeout-s (wall s)
SETPOINT_TIMEOUT_S = 3.0  # the SITL's COM_OF_LOSS_T (mission s)
PERIOD_S = 1.0  # comms.period_s of the team mission
STATS_PERIOD_WALL_S = 1.0  # children rewrite their --stats-file this often
#: How late after a kill the runner may record the death (its poll, plus a loaded machine).
DEATH_SLACK_S = POLL_S * SPEEDUP + 0.3
#: From a restart to the restarted process doing its job: interpreter start-up and imports
#: (about 1.5 s of wall time here), its first HEARTBEAT exchange and a broadcast period.
RESTART_TO_WORKING_S = 6.0 * SPEEDUP


def _fly(mission_runs, tmp_path: Path, duration_s: float, fault, *flags: str,
         comms: str | None = None, status: int = 0) -> tuple[dict, dict, list]:
    """Fly the team mission with ``fault(runner)`` played once agent 1 flies; ``(summary, what
    fault returned, the tlog's records up to the mission's end)``.  The mission must complete with
    exit status ``status`` (0; 3 where the fault leaves a gap in the truth that J is computed from).
    (After the end the team stop puts every vehicle in hold: ``tests/gcs/test_mission_run.py``.)"""
    mission = write_team_mission(tmp_path / "mission.yaml", duration_s, *([comms] if comms else []))
    out = tmp_path / "run"
    runner = mission_runs(mission, out, "--speedup", f"{SPEEDUP:g}", "--json", *flags)
    runner.wait_for_log("agent1", "flying")
    played = fault(runner)
    stdout, stderr = runner.reap()
    assert runner.returncode == status, stderr
    summary = json.loads(stdout)
    assert summary["J_complete"] == (status == 0), summary["warnings"]
    assert summary["completed"] and not summary["down_at_end"], summary["died"]
    assert math.isfinite(summary["J"]), summary["cost"]
    epoch = runner.children()["epoch_unix_s"]
    records = [(mission_time_s(r.timestamp_us, epoch), r.message) for r in read_tlog(out / "mission.tlog")]
    return summary, played, [(t, m) for t, m in records if t <= duration_s]


def _kill(name: str, at_s: float):
    """A fault: ``kill -9`` child ``name`` at mission time ``at_s``; returns ``{"kill_s"}``."""
    def fault(runner) -> dict:
        kill_s = runner.wait_until(at_s)
        os.kill(runner.pid_of(name), signal.SIGKILL)
        return {"kill_s": kill_s}

    return fault


def _texts(records: list, sysid: int, compid: int = 1) -> list[tuple[float, str]]:
    """``(mission s, text)`` of every STATUSTEXT from (sysid, compid) in the tlog."""
    return [(t, m.text) for t, m in records
            if m.get_type() == "STATUSTEXT" and m.get_srcSystem() == sysid and m.get_srcComponent() == compid]


def _first(texts: list[tuple[float, str]], fragment: str, after_s: float = -math.inf) -> float:
    times = [t for t, text in texts if fragment in text and t >= after_s]
    assert times, f"no {fragment!r} after {after_s} s in {texts}"
    return times[0]


def _modes(records: list, sysid: int) -> list[tuple[float, int, bool]]:
    """``(mission s, custom_mode, armed)`` of vehicle ``sysid``'s HEARTBEATs in the tlog."""
    return [(t, m.custom_mode, bool(m.base_mode & 128)) for t, m in records
            if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid and m.get_srcComponent() == 1]


def _offboard_throughout(records: list, sysid: int) -> bool:
    """Vehicle ``sysid`` never left OFFBOARD once in it, and said nothing of lost setpoints."""
    modes = [mode for _, mode, _ in _modes(records, sysid)]
    first = modes.index(OFFBOARD)
    return all(mode == OFFBOARD for mode in modes[first:]) and not any(
        "lost" in text for _, text in _texts(records, sysid))


def _events(summary: dict, observer: str, peer: int, event: str, after_s: float) -> list[float]:
    return [e["mission_s"] for e in summary["agents"][observer]["peer_events"]
            if e["peer"] == peer and e["event"] == event and e["mission_s"] >= after_s]


def test_an_agent_killed_is_dropped_after_the_silence_timeout_and_rejoins_when_restarted(mission_runs, tmp_path):
    """``kill -9`` of agent 2 at t = 6 s, restarted by the runner 10 s later: agents 1 and 3 drop
    it from their centroid after their 5 s silence timeout and keep tracking (their vehicles stay
    in OFFBOARD); vehicle 2 loiters after its 3 s setpoint timeout; the restarted agent takes
    vehicle 2 back to OFFBOARD and the others take it back; the summary records the gap."""
    summary, played, records = _fly(mission_runs, tmp_path, 30.0, _kill("agent2", 6.0), "--restart-after-s", "10")
    (death,) = summary["died"]
    died, restarted = death["died_mission_s"], death["restarted_mission_s"]
    assert death["process"] == "agent2" and death["exit_code"] == -signal.SIGKILL
    assert 0.0 <= died - played["kill_s"] <= DEATH_SLACK_S
    assert restarted - died == pytest.approx(10.0, abs=DEATH_SLACK_S)
    for observer in ("agent1", "agent3"):
        dropped = death["dropped_by_peers_mission_s"][observer]
        rejoined = death["rejoined_peers_mission_s"][observer]
        # last heard: the broadcast before the kill (at most a period earlier), half a second
        # later; from the kill, not from the death's record (up to DEATH_SLACK_S after it)
        assert SILENCE_TIMEOUT_S - PERIOD_S <= dropped - played["kill_s"] <= SILENCE_TIMEOUT_S + PERIOD_S, \
            (observer, dropped)
        assert restarted < rejoined <= restarted + RESTART_TO_WORKING_S, (observer, rejoined)
        assert summary["agents"][observer]["peers_dropped"] == summary["agents"][observer]["peers_rejoined"] == 1
    assert _offboard_throughout(records, 1) and _offboard_throughout(records, 3)
    vehicle2 = _texts(records, 2)
    loiter_s = _first(vehicle2, "Setpoints lost", after_s=played["kill_s"])
    assert loiter_s - played["kill_s"] == pytest.approx(SETPOINT_TIMEOUT_S, abs=0.5)
    assert restarted < _first(vehicle2, "Setpoints resumed", after_s=loiter_s) <= restarted + RESTART_TO_WORKING_S
    assert summary["agents"]["agent2"]["phase"] == "flying"
    print(f"\nagent2 killed at {played['kill_s']:.2f} s, death recorded at {died:.2f} s, restarted at {restarted:.2f} s;"
          f" dropped by agents 1/3 at {death['dropped_by_peers_mission_s']}, rejoined at "
          f"{death['rejoined_peers_mission_s']}; vehicle 2 loitered at {loiter_s:.2f} s; J = {summary['J']:.3f}")


def test_the_relay_killed_the_agents_fly_on_what_they_know_then_resume(mission_runs, tmp_path):
    """``kill -9`` of the relay at t = 6 s, restarted 8 s later on its port: no agent stops
    commanding (every vehicle stays in OFFBOARD); each holds its peers' last states for the
    silence timeout, then flies on alone; once the relay is back each takes both peers back."""
    summary, played, records = _fly(mission_runs, tmp_path, 30.0, _kill("relay", 6.0), "--restart-after-s", "8")
    (death,) = summary["died"]
    died, restarted = death["died_mission_s"], death["restarted_mission_s"]
    assert death["process"] == "relay" and restarted - died == pytest.approx(8.0, abs=DEATH_SLACK_S)
    kill_s = played["kill_s"]
    assert 0.0 <= died - kill_s <= DEATH_SLACK_S
    for k in (1, 2, 3):
        agent = f"agent{k}"
        assert summary["agents"][agent]["setpoints_withheld"] == 0
        assert _offboard_throughout(records, k), agent
        for peer in {1, 2, 3} - {k}:
            (dropped,) = _events(summary, agent, peer, "dropped", kill_s)
            (rejoined,) = _events(summary, agent, peer, "rejoined", kill_s)
            # last heard: the copy delivered before the kill (at most a period earlier); from the
            # kill, not from the death's record: a loaded runner records it up to DEATH_SLACK_S
            # later (a run with the record 0.54 s after the kill failed 5 - 1 <= 10.505 - 6.537)
            assert SILENCE_TIMEOUT_S - PERIOD_S <= dropped - kill_s <= SILENCE_TIMEOUT_S + PERIOD_S, (agent, peer)
            assert restarted < rejoined <= restarted + RESTART_TO_WORKING_S, (agent, peer, rejoined)
        # The peer-loss ladder: with both peers dropped it said it flew alone, and when they came back
        # that it was back with the team; the summary has the time alone (from the last drop to the
        # first rejoin).
        texts = [text for _, text in _texts(records, k, 192)]  # (the agent's reports to the logger)
        assert any(text.startswith("flying alone: every peer silent") for text in texts), (agent, texts)
        assert any(text.startswith("back with the team: 1 of 2 peers heard") or text.startswith("back with the team: 2 of 2")
                   for text in texts), (agent, texts)
        last_drop = max(_events(summary, agent, peer, "dropped", kill_s)[0] for peer in {1, 2, 3} - {k})
        first_back = min(_events(summary, agent, peer, "rejoined", kill_s)[0] for peer in {1, 2, 3} - {k})
        assert summary["agents"][agent]["alone_s"] == pytest.approx(first_back - last_drop, abs=0.05), agent
    first_life = json.loads(Path(death["stats"]).read_text())["totals"]
    second_life = summary["relay"]["totals"]
    assert first_life["delivered"] > 0 and second_life["delivered"] > 0
    drops = {k: _events(summary, f"agent{k}", 1 + k % 3, "dropped", kill_s) for k in (1, 2, 3)}
    print(f"\nrelay killed at {played['kill_s']:.2f} s, restarted at {restarted:.2f} s; first life delivered "
          f"{first_life['delivered']}, second {second_life['delivered']}; peer drops {drops}; J = {summary['J']:.3f}")


def test_with_the_team_and_the_target_lost_every_vehicle_holds(mission_runs, tmp_path):
    """The peer-loss ladder's last rung (docs/safety.md, "Flying alone"): ``kill -9`` of the relay at
    6 s, not restarted (``--keep-going``), so every agent flies alone from about 11 s; the target
    sensor quiet from 16 s (its last sample at 15 s), with the ladder's orbit at 3 s and hold at 20 s
    (the mission then ends with the relay down: exit status 1).
    Alone, an agent skips the orbit: it hands its vehicle to AUTO_LOITER at 18 s (15 + 3), not 35 s,
    and says "target and the team lost"; the vehicles' own HEARTBEATs in the tlog say AUTO_LOITER."""
    duration_s = 30.0
    mission = write_team_mission(tmp_path / "mission.yaml", duration_s)
    mission.write_text(mission.read_text().replace("  sensor_period_s: 1.0\n", "  sensor_period_s: 1.0\n"
                                                   "  sensor_outages: [{start_s: 16.0, end_s: 60.0}]\n")
                       + "safety: {target_lost: {orbit_after_s: 3.0, hold_after_s: 20.0, rtl_after_s: null}}\n")
    out = tmp_path / "run"
    runner = mission_runs(mission, out, "--speedup", f"{SPEEDUP:g}", "--json", "--keep-going")
    runner.wait_for_log("agent1", "flying")
    kill_s = _kill("relay", 6.0)(runner)["kill_s"]
    stdout, stderr = runner.reap()
    # (a child down at the mission's end is an error, exit 1, naming it; the summary is complete)
    assert runner.returncode == EXIT_CHILD_DOWN and "relay died (exit -9)" in stderr, stderr
    summary = json.loads(stdout)
    assert [d["process"] for d in summary["died"]] == ["relay"] and summary["down_at_end"] == ["relay"]
    epoch = runner.children()["epoch_unix_s"]
    records = [(mission_time_s(r.timestamp_us, epoch), r.message) for r in read_tlog(out / "mission.tlog")]
    for k in (1, 2, 3):
        agent = summary["agents"][f"agent{k}"]
        said = _texts(records, k, AGENT_REPORT_COMPID)
        alone_s = _first(said, "flying alone: every peer silent")
        assert SILENCE_TIMEOUT_S - PERIOD_S <= alone_s - kill_s <= SILENCE_TIMEOUT_S + PERIOD_S, (k, alone_s)
        events = [(e["step"], e["mission_s"]) for e in agent["target_lost"]["events"]]
        assert [step for step, _ in events] == ["hold"] and events[0][1] == pytest.approx(18.0, abs=0.1), (k, events)
        assert _first(said, "target and the team lost 3 s: AUTO_LOITER") == pytest.approx(18.0, abs=0.5)
        modes = _modes(records, k)
        assert {mode for t, mode, _ in modes if 0.0 <= t < 17.5} == {OFFBOARD}, (k, modes)
        assert {mode for t, mode, _ in modes if 19.0 <= t <= duration_s} == {LOITER}, (k, modes)
        # alone to its stop: the mission's end and then its team stop, confirmed by the next HEARTBEAT
        # (1 Hz of wall time: up to SPEEDUP mission s; 19.5 + 1.2 s in a clean-clone run)
        assert -0.5 <= agent["alone_s"] - (duration_s - alone_s) <= 1.5 * SPEEDUP, (agent["alone_s"], alone_s)
    print(f"\nrelay killed at {kill_s:.2f} s; alone from "
          f"{[_first(_texts(records, k, AGENT_REPORT_COMPID), 'flying alone') for k in (1, 2, 3)]}; "
          f"hold at {[summary['agents'][f'agent{k}']['target_lost']['events'][0]['mission_s'] for k in (1, 2, 3)]}")


def test_the_autopilot_link_lost_the_agent_stops_says_so_and_starts_again_when_it_returns(mission_runs, tmp_path):
    """``kill -9`` of SITL vehicle 3 at t = 6 s, restarted 15 s later (5 s of wall time, over the
    agent's 3 s autopilot timeout) where it last reported itself: agent 3 says "autopilot link
    lost" after 3 s of wall time without HEARTBEAT, withholds setpoints and broadcasts (so the
    others drop it), says "autopilot link back" when the new vehicle speaks, and arms it and puts
    it in OFFBOARD again."""
    summary, played, records = _fly(mission_runs, tmp_path, 45.0, _kill("vehicle3", 6.0), "--restart-after-s", "15",
                                    status=EXIT_J_INCOMPLETE)
    (death,) = summary["died"]
    died, restarted = death["died_mission_s"], death["restarted_mission_s"]
    assert death["process"] == "vehicle3"
    agent3 = summary["agents"]["agent3"]
    assert agent3["autopilot_link_losses"] == agent3["autopilot_link_recoveries"] == 1
    assert agent3["setpoints_withheld"] > 0 and agent3["phase"] == "flying"
    said = _texts(records, 3, AGENT_REPORT_COMPID)  # (what it says to the ground station)
    lost_s = _first(said, "autopilot link lost")
    back_s = _first(said, "autopilot link back")
    # the last HEARTBEAT came at most 1 s (its period) before the kill
    timeout_s = AUTOPILOT_TIMEOUT_WALL_S * SPEEDUP
    assert timeout_s - 1.0 - 0.1 <= lost_s - played["kill_s"] <= timeout_s + 0.5, lost_s
    assert restarted < back_s <= restarted + RESTART_TO_WORKING_S, back_s
    modes = [(t, mode, armed) for t, mode, armed in _modes(records, 3) if t > restarted]
    assert not modes[0][2], "a restarted vehicle starts disarmed"
    flying_again_s = next(t for t, mode, armed in modes if armed and mode == OFFBOARD)
    assert flying_again_s - back_s <= RESTART_TO_WORKING_S
    positions = [(t, m) for t, m in records if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == 3]
    before = [m for t, m in positions if t <= played["kill_s"]][-1]
    after = [m for t, m in positions if t > restarted][0]
    moved_m = math.hypot((after.lat - before.lat) * 0.0111, (after.lon - before.lon) * 0.0111 * math.cos(0.8278))
    assert moved_m <= 1.0 * STATS_PERIOD_WALL_S * SPEEDUP + 0.5, moved_m  # its last stats, <= 1 s of wall old
    for observer in ("agent1", "agent2"):
        assert _events(summary, observer, 3, "dropped", died) and _events(summary, observer, 3, "rejoined", back_s)
    assert _offboard_throughout(records, 1) and _offboard_throughout(records, 2)
    # J is not the mission's: vehicle 3's truth is missing from the kill to the restart (issue 13)
    cost = summary["cost"]
    gap_s = cost["largest_gap_s"]["vehicle_3"]
    assert restarted - played["kill_s"] - DEATH_SLACK_S <= gap_s <= restarted - played["kill_s"] + RESTART_TO_WORKING_S
    assert cost["unsupported_samples"]["vehicle_3"] >= (gap_s - 1.0) * cost["cost_rate_hz"] - 1
    assert all(cost["unsupported_samples"][who] == 0 for who in ("vehicle_1", "vehicle_2", "target")), cost
    assert any(w.startswith("vehicle_3: truth missing") for w in summary["warnings"]), summary["warnings"]
    print(f"\nvehicle3 killed at {played['kill_s']:.2f} s; agent 3: link lost at {lost_s:.2f} s, "
          f"{agent3['setpoints_withheld']} setpoints withheld; vehicle restarted at {restarted:.2f} s, {moved_m:.2f} m "
          f"from where it was; link back at {back_s:.2f} s; armed and OFFBOARD again at {flying_again_s:.2f} s; "
          f"J = {summary['J']:.3f}")


def test_an_agent_suspended_past_the_setpoint_timeout_its_vehicle_loiters_then_resumes(mission_runs, tmp_path):
    """SIGSTOP of agent 1 at t = 6 s for 2.5 s of wall time (7.5 mission s, over the SITL's 3 s
    COM_OF_LOSS_T and the others' 5 s silence timeout), then SIGCONT: vehicle 1 falls back to
    loiter 3 s after the last setpoint (HEARTBEAT and STATUSTEXT) and goes back to OFFBOARD when
    setpoints return; the agent does not take its own pause for a lost autopilot link."""
    def suspend(runner) -> dict:
        pid = runner.pid_of("agent1")
        stop_s = runner.wait_until(6.0)
        os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(2.5)
        finally:
            # read the clock first: a real-time agent runs the instant it is continued, before us
            cont_s = runner.mission_time_s()
            os.kill(pid, signal.SIGCONT)
        return {"stop_s": stop_s, "cont_s": cont_s}

    summary, played, records = _fly(mission_runs, tmp_path, 24.0, suspend)
    assert not summary["died"]
    vehicle1 = _texts(records, 1)
    loiter_s = _first(vehicle1, "Setpoints lost", after_s=played["stop_s"])
    resumed_s = _first(vehicle1, "Setpoints resumed", after_s=loiter_s)
    assert loiter_s - played["stop_s"] == pytest.approx(SETPOINT_TIMEOUT_S, abs=0.5)
    assert 0.0 <= resumed_s - played["cont_s"] <= 1.0
    modes = _modes(records, 1)
    assert any(mode == LOITER and loiter_s <= t < resumed_s for t, mode, _ in modes)
    assert all(mode == OFFBOARD for t, mode, _ in modes if t > resumed_s + 1.0)
    assert summary["agents"]["agent1"]["autopilot_link_losses"] == 0
    for observer in ("agent2", "agent3"):
        assert _events(summary, observer, 1, "dropped", played["stop_s"])
        assert _events(summary, observer, 1, "rejoined", played["cont_s"])
    print(f"\nagent1 stopped at {played['stop_s']:.2f} s, continued at {played['cont_s']:.2f} s; vehicle 1 loitered at "
          f"{loiter_s:.2f} s, OFFBOARD again at {resumed_s:.2f} s; J = {summary['J']:.3f}")


def test_a_mission_at_30_percent_loss_and_jitter_up_to_the_period_completes(mission_runs, tmp_path):
    """Loss 0.3 per receiver and jitter U(0, 1 s) (the broadcast period) on top of the 0.5 s
    delay, 20 s of mission: the mission completes, every broadcast reaches the relay, and its
    drops are the loss rate to within four standard deviations of a binomial draw over its
    copies (each frame to each of the two other agents)."""
    duration_s = 20.0
    summary, _, _ = _fly(mission_runs, tmp_path, duration_s, lambda runner: {},
                         comms="{period_s: 1.0, delay_s: 0.5, jitter_s: 1.0, loss: 0.3}")
    relay = summary["relay"]
    totals, odometry = relay["totals"], relay["by_type"]["ODOMETRY"]
    broadcasts = 3 * (int(duration_s / PERIOD_S) + 1)
    # (the last ones may be cut by the stop; on a loaded machine an agent may still be starting at
    # t = 0 and send its first broadcast a few periods late: seen, 55 of 63)
    assert broadcasts - 3 * 4 <= odometry["received"] <= broadcasts
    copies = totals["delivered"] + totals["dropped_loss"] + totals["pending"] + totals["send_errors"]
    # each frame goes to the two other agents, once they have joined (the first HEARTBEATs: fewer)
    assert 2 * totals["received"] - 6 <= copies <= 2 * totals["received"]
    loss = totals["dropped_loss"] / copies
    sigma = math.sqrt(0.3 * 0.7 / copies)
    assert abs(loss - 0.3) <= 4 * sigma, (totals, loss, sigma)
    dropped = {name: agent["peers_dropped"] for name, agent in summary["agents"].items()}
    print(f"\nloss 0.3, jitter 1 s, {duration_s:g} s: {copies} copies, {totals['dropped_loss']} lost ({loss:.3f}, "
          f"4 sigma = {4 * sigma:.3f}); ODOMETRY received {odometry['received']}, delivered {odometry['delivered']}, "
          f"lost {odometry['dropped_loss']}; delivery error p99 {relay['delay_error_ms']['p99']} ms; peers dropped "
          f"(5 s silence) {dropped}; J = {summary['J']:.3f}")
