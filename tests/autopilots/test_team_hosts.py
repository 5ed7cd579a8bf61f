"""A real ArduCopter pair across hosts with no relay (``mission run --hosts netns --swarm-link
multicast``): each vehicle's ArduCopter SITL, its tap and its agent in a network namespace of
its own (the SITL kept on that host's loopback by its shim; the tap forwards its ground-station
stream to the logger on the ground host), the agents' states by multicast on the bridge."""

from __future__ import annotations

import json

from sitl.netns import namespaces
from tests.autopilots.flight import pair_mission

DURATION_S = 25.0


def test_an_ardupilot_copter_pair_flies_across_hosts_with_no_relay(ardupilot_dir, mission_runs, tmp_path):
    out = tmp_path / "run"
    before = set(namespaces())
    mission = pair_mission(tmp_path / "pair.yaml", DURATION_S, "comms: {period_s: 1.0, delay_s: 0.0}\n")
    runner = mission_runs(mission, out, "--autopilot", "ardupilot-copter", "--hosts", "netns",
                          "--swarm-link", "multicast", "--json")
    stdout, stderr = runner.reap(timeout_s=300.0)
    assert set(namespaces()) <= before, "the run left network namespaces behind"
    assert runner.returncode == 0, (runner.returncode, stderr[-3000:], stdout[-3000:])
    summary = json.loads(stdout)
    assert summary["completed"] and summary["J_complete"] and summary["warnings"] == [], summary["warnings"]
    children = json.loads((out / "processes.json").read_text())["children"]
    assert "relay" not in children
    for k in (1, 2):
        namespace = f"st-{runner.process.pid}-v{k}"
        for name in (f"vehicle{k}", f"tap{k}", f"agent{k}"):
            assert children[name]["argv"][:4] == ["ip", "netns", "exec", namespace], name
        assert summary["agents"][f"agent{k}"]["phase"] == "flying"
    group = summary["group_link"]
    # Each agent's every frame came back to it as an echo and went to the other: 2 agents, each
    # heard what the other sent (less what it sent before the first listened).
    assert group["agents_reporting"] == 2 and group["echoes"] == group["messages_out"] > 0
    assert 0.95 * group["messages_out"] <= group["messages_in"] <= group["messages_out"]
    assert group["rejected"] == group["bad_frames"] == group["kernel_drops"] == 0
    # The peer's state reached each agent once a second through the network (52 used in 25 s
    # measured: the broadcasts from t = 0), and neither agent ever lost its peer.
    assert group["used"] >= 2 * (DURATION_S - 3)
    for k in (1, 2):
        assert summary["agents"][f"agent{k}"]["peers_dropped"] == 0
    # The stack's J (eq. (29)) inside the simulator's spread on the mission as flown (starts
    # moved as much as the run moved them, gcs.fidelity): measured 8.360 in 7.218-8.667 with starts
    # scattered 0.5 m and 0.05 rad before the perturbation was measured.
    assert summary["fidelity"]["J_within"] is True, summary["fidelity"]
