"""A team with no relay (``gcs.hosts``): agents that broadcast to each other on one host, and a
team across network namespaces (``--hosts netns``: a host per vehicle, the ground station on its
own host, a bridge between), flown as real processes by ``mission run``.

With no delay on the swarm link, the stack's J (eq. (29)) lies in the simulator's J for the same
file from starts moved by 1 cm and 2 mrad (64 draws; for this 30 s mission p5-p95 is 6.875-6.949,
±0.5 %, around 6.914 unmoved), widened by ``J_MARGIN`` for the stack's own timing."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from gcs.hosts import host_layout
from gcs.mission_plan import plan_mission
from gcs.fidelity import start_spread
from sitl.netns import namespaces
from tests.processes import REPO, write_team_mission
from vehicle_agent.mission import MissionError, load_mission, with_overrides

NO_DELAY = "{period_s: 1.0, delay_s: 0.0}"
#: The simulator's start spread (``gcs.mission_summary.start_spread``) of 1 cm and 2 mrad, widened
#: by this fraction of J on each side: the kinematic stack at zero delay gave J 0.05 % from the
#: simulator's on missions/no-relay.yaml, inside its spread (6.602-6.647).
SPREAD_POSITION_M, SPREAD_HEADING_RAD, J_MARGIN = 0.01, 0.002, 0.01
root_only = pytest.mark.skipif(os.geteuid() != 0, reason="network namespaces need root (CI is root)")


@pytest.mark.parametrize("hosts, swarm_link, comms, says", [
    ("one", "broadcast", "{period_s: 1.0, delay_s: 0.5}", "no relay to add the mission's delay_s 0.5"),
    ("one", "broadcast", "{period_s: 1.0, loss: 0.1}", "loss 0.1"),
    ("one", "multicast", NO_DELAY, "would go out on this machine's own network"),
    ("lan", "relay", NO_DELAY, "--hosts: expected one of one, netns"),
])
def test_a_layout_that_cannot_fly_the_mission_is_one_line(tmp_path, hosts, swarm_link, comms, says):
    mission = load_mission(write_team_mission(tmp_path / "m.yaml", 10.0, comms))
    with pytest.raises(MissionError) as error:
        host_layout(mission, hosts, swarm_link)
    assert says in str(error.value) and "\n" not in str(error.value)


@root_only
def test_a_netns_plan_puts_each_vehicle_and_its_agent_on_its_own_host(tmp_path):
    mission = load_mission(write_team_mission(tmp_path / "m.yaml", 10.0, NO_DELAY))
    layout = host_layout(mission, "netns", "multicast", tag="plan1")
    plan = plan_mission(mission, tmp_path / "m.yaml", tmp_path, 1.0, layout=layout)
    by_name = {child.name: child for child in plan.children}
    assert "relay" not in by_name  # no relay: the agents reach each other on the network
    assert by_name["logger"].argv[:4] == ["ip", "netns", "exec", "st-plan1-ground"]
    for k in (1, 2, 3):
        agent, vehicle = by_name[f"agent{k}"].argv, by_name[f"vehicle{k}"].argv
        assert agent[:4] == vehicle[:4] == ["ip", "netns", "exec", f"st-plan1-v{k}"]
        assert agent[agent.index("--swarm") + 1] == f"mcast:239.255.77.1:{plan.ports['swarm']}"
        assert agent[agent.index("--log") + 1] == f"udpout:10.201.0.1:{plan.ports['logger']}"  # the ground host
    assert not [name for name in namespaces() if name.startswith("st-plan1-")]  # planned, not made


def _fly(tmp_path, mission_path, *flags):
    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "gcs", "mission", "run", str(mission_path), "--out", str(out), "-q",
                           "--speedup", "3", *flags], cwd=REPO, capture_output=True, text=True, timeout=240)
    return done, out


@pytest.mark.parametrize("hosts, swarm_link", [
    pytest.param("one", "broadcast", id="one-host-broadcast"),
    pytest.param("netns", "multicast", id="netns-multicast", marks=root_only),
    pytest.param("netns", "broadcast", id="netns-broadcast", marks=root_only),
])
def test_a_team_with_no_relay_tracks_as_the_simulator_says(tmp_path, hosts, swarm_link):
    mission_path = write_team_mission(tmp_path / "m.yaml", 30.0, NO_DELAY)
    before = set(namespaces())
    done, out = _fly(tmp_path, mission_path, "--hosts", hosts, "--swarm-link", swarm_link)
    assert set(namespaces()) <= before, "the run left network namespaces behind"
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    spread = start_spread(load_mission(mission_path), position_sigma_m=SPREAD_POSITION_M,
                          heading_sigma_rad=SPREAD_HEADING_RAD)
    low, high = spread["J_p5"] * (1 - J_MARGIN), spread["J_p95"] * (1 + J_MARGIN)
    assert summary["J_complete"] and low <= summary["J"] <= high, (summary["J"], spread)
    group = summary["group_link"]
    assert group["agents_reporting"] == 3 and group["messages_out"] > 0
    # Each agent hears its own every frame back and drops it; the peers' frames are all heard
    # (a lossless network: every frame of the two others, less those sent before a peer listened).
    assert group["echoes"] == group["messages_out"]
    assert 0.95 * 2 * group["messages_out"] <= group["messages_in"] <= 2 * group["messages_out"]
    assert group["rejected"] == group["bad_frames"] == group["kernel_drops"] == 0
    assert "relay" not in json.loads((out / "processes.json").read_text())["children"]
    cost = json.loads((out / "cost.json").read_text())
    assert cost["swarm"]["datagrams_in"] >= group["messages_out"] * 0.95  # the logger heard the group too
    assert cost["by_type"]["ODOMETRY"] > 0
    hosts_figures = summary["hosts"]
    assert hosts_figures["layout"] == hosts and hosts_figures["swarm_link"] == swarm_link
    if hosts == "netns":
        argv = json.loads((out / "processes.json").read_text())["children"]["agent2"]["argv"]
        assert argv[:3] == ["ip", "netns", "exec"] and argv[3].endswith("-v2")
        assert hosts_figures["hosts"]["v2"] == "10.201.0.3"
    assert "messages: no relay" in done.stdout


def test_a_team_on_a_serial_radio_tracks_within_the_simulator_spread_of_the_radio_s_delay(tmp_path):
    """Each agent's swarm link a serial port of a multipoint radio (``sitl.serial_radio``, 64
    kbit/s of air shared): nothing is lost, nobody hears itself, and J (eq. (29)) lies between
    the simulator's for no delay and for 0.15 s, what the air takes for three state broadcasts
    sent at once (measured 44, 75 and 108 ms on missions/no-relay.yaml)."""
    mission_path = write_team_mission(tmp_path / "m.yaml", 30.0, NO_DELAY)
    done, out = _fly(tmp_path, mission_path, "--swarm-link", "serial-radio")
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    group = summary["group_link"]
    assert group["agents_reporting"] == 3 and group["echoes"] == 0
    assert 0.95 * 2 * group["messages_out"] <= group["messages_in"] <= 2 * group["messages_out"]
    assert group["rejected"] == group["bad_frames"] == 0
    mission = load_mission(mission_path)
    spreads = [start_spread(with_overrides(mission, {"comms.delay_s": delay_s}), position_sigma_m=SPREAD_POSITION_M,
                            heading_sigma_rad=SPREAD_HEADING_RAD) for delay_s in (0.0, 0.15)]
    low = min(s["J_p5"] for s in spreads) * (1 - J_MARGIN)
    high = max(s["J_p95"] for s in spreads) * (1 + J_MARGIN)
    assert summary["J_complete"] and low <= summary["J"] <= high, (summary["J"], spreads)
    agent = json.loads((out / "processes" / "agent1.json").read_text())
    delays_s = [entry["heard_s"] - entry["stamp_s"] for entry in agent["neighbours"].values()]
    assert all(0.0 < d < 0.3 for d in delays_s), delays_s  # the air's delay, not the relay's
    assert "messages: no relay, serial-radio" in done.stdout


@root_only
def test_a_team_across_hosts_through_the_relay_on_a_radio_host(tmp_path):
    """``--hosts netns --swarm-link relay``: the relay on a host of its own, between the vehicles'
    hosts, with the mission's 0.5 s delay; J (eq. (29)) inside the simulator's 1 cm start spread
    of the same file (widened 1 %), and the relay's delivery as on one host."""
    mission_path = write_team_mission(tmp_path / "m.yaml", 30.0)  # (TEAM_COMMS: delay 0.5 s)
    before = set(namespaces())
    done, out = _fly(tmp_path, mission_path, "--hosts", "netns", "--swarm-link", "relay")
    assert set(namespaces()) <= before, "the run left network namespaces behind"
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    children = json.loads((out / "processes.json").read_text())["children"]
    assert children["relay"]["argv"][3].endswith("-radio")
    assert summary["hosts"]["hosts"]["radio"] == "10.201.0.2" and summary["group_link"] is None
    spread = start_spread(load_mission(mission_path), position_sigma_m=SPREAD_POSITION_M,
                          heading_sigma_rad=SPREAD_HEADING_RAD)
    assert summary["J_complete"] and summary["warnings"] == [], summary["warnings"]
    assert spread["J_p5"] * (1 - J_MARGIN) <= summary["J"] <= spread["J_p95"] * (1 + J_MARGIN), (summary["J"], spread)
    totals = summary["relay"]["totals"]
    # every frame to both other agents, but for the first few: the relay learns an agent's address
    # from its first frame (417 of 420 measured)
    assert 2 * totals["received"] - 6 <= totals["delivered"] <= 2 * totals["received"] and totals["received"] > 0


@root_only
def test_the_namespaces_of_a_killed_runner_are_removed_by_the_next_netns_run(tmp_path):
    """A runner killed by SIGKILL cannot remove its namespaces; they are named after its pid, and
    the next ``--hosts netns`` mission removes those whose runner is gone (``remove_orphans``)."""
    from sitl.netns import VirtualNetwork, remove_orphans

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid that no longer runs (and is not reused within the test)
    orphan = VirtualNetwork(str(dead.pid), ["ground", "v1"]).create()
    alive = VirtualNetwork(str(os.getpid()), ["ground"]).create()  # this test's own: left alone
    try:
        removed = remove_orphans()
        assert set(removed) == {orphan.namespace("ground"), orphan.namespace("v1"), orphan.switch}
        assert alive.namespace("ground") in namespaces()
    finally:
        orphan.remove()
        alive.remove()
