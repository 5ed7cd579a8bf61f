"""Signing on the swarm link with real processes (issue 5, item 5): a rogue next to the relay
changes nothing.

One flight like ``test_agent_process.py``'s (its mission, vehicle 1 in the air, speedup 2), but
signed: the mission names a key file (``comms.signing_key_file: team.key``, written by
``write_new_key`` as ``swarmtrack keygen`` does), and the agent's swarm link goes through a real
relay (``python -m sitl.relay_cli``, which is given no key).  The test plays the genuine peer 2,
signed with the team key, at ``TRUE_PEER`` every 0.5 s from t = 0, and an observer that only
listens to the relay.  A rogue process (``tests/vehicle_agent/rogue_peer.py``) on the relay
claims to be peer 2 at ``FAKE_PEER``'s position every 0.5 s from 2.5 s: unsigned, signed with a
key of its own (stamped a day ahead), and replaying a genuine frame of peer 2 it overheard.

Without signing the same lie moves the command (``test_fake_peer_changes_the_command``); here the
agent must fly the law on the true peer 2 throughout, and count every lie as rejected by reason.
"""

from __future__ import annotations

import json
import re
import select
import socket
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml
from pymavlink.dialects.v20 import common as mavlink2

from gcs.tlog import frame_source
from tests.processes import ChildProcesses
from tests.sitl.conftest import Client
from tests.sitl.test_relay import Relay, agent_heartbeat
from tests.vehicle_agent.test_agent_process import (EPOCH_LEAD_S, FAKE_PEER, FLIGHT_END_S, INJECT_EVERY_S,
                                                    INJECT_FROM_S, MISSION_YAML, SPEEDUP, Flight, drain_watch,
                                                    agreement_after, ask_watch_rates, check_flies_the_law,
                                                    free_udp_port, start_vehicle_and_target)
from vehicle_agent.links import FrameDecoder, LinkStats, MavlinkEncoder
from vehicle_agent.mission import load_mission
from vehicle_agent.signing import SigningKey, write_new_key
from vehicle_agent.state_codec import AGENT_COMPONENT_ID, PeerState, encode_odometry

TRUE_PEER = PeerState(2, -4.0 + 2.0j, 0.0, 0.0, 1.0, 0.0)  # neither its mission start nor the fake
PEER2_EVERY_S = 0.5  # mission s
ROGUE_UNTIL_S = FLIGHT_END_S - 0.5  # the rogue stops early, so that none of its lies is still in flight
OBSERVER_SYSID = 240
SIGNED_EPOCH_LEAD_S = EPOCH_LEAD_S + 1.0  # wall s to mission time 0: one process more to start (the rogue)


@dataclass
class SignedFlight:
    """What the signed flight recorded."""

    flight: Flight
    key: SigningKey
    sent_as_peer2: list[bytes] = field(default_factory=list)  # genuine ODOMETRY, as sent to the relay
    observed: list[bytes] = field(default_factory=list)  # every datagram the observer got from the relay
    agent_counters: dict = field(default_factory=dict)
    rogue: dict = field(default_factory=dict)
    relay_stats: dict = field(default_factory=dict)
    logs: str = ""  # the agent's and the relay's stderr


def _udp_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    return sock


def _drain(sock: socket.socket) -> list[bytes]:
    datagrams = []
    while True:
        try:
            datagrams.append(sock.recv(65535))
        except BlockingIOError:
            return datagrams


def _fly_signed(children: ChildProcesses, tmp: Path) -> SignedFlight:
    key = write_new_key(tmp / "team.key")
    mission_data = yaml.safe_load(MISSION_YAML)
    mission_data["comms"]["signing_key_file"] = "team.key"  # relative to the mission file
    mission_path = tmp / "signed.yaml"
    mission_path.write_text(yaml.safe_dump(mission_data))
    mission = load_mission(mission_path)
    relay = Relay(children, tmp, "--delay-s", "0", mission=mission_path)
    relay_address = ("127.0.0.1", relay.port)
    watch, peer2, observer = Client(), _udp_socket(), _udp_socket()
    peer2_encoder = MavlinkEncoder(2, AGENT_COMPONENT_ID, signing=key, link_id=2)
    epoch = round(time.time() + SIGNED_EPOCH_LEAD_S, 6)
    record = SignedFlight(Flight(mission=mission, mission_path=mission_path, epoch=epoch, peer2=TRUE_PEER), key)
    flight = record.flight
    clock = ["--epoch", f"{epoch:.6f}", "--speedup", f"{SPEEDUP:g}"]
    ap_port, sensor_port = free_udp_port(), free_udp_port()
    try:
        # Peer 2 and the observer join the relay first (the observer's hello is signed too).
        peer2.sendto(peer2_encoder.pack(agent_heartbeat()), relay_address)
        observer.sendto(MavlinkEncoder(OBSERVER_SYSID, AGENT_COMPONENT_ID, signing=key, link_id=OBSERVER_SYSID)
                        .pack(agent_heartbeat()), relay_address)
        rogue = children.start("tests.vehicle_agent.rogue_peer", "--relay-port", str(relay.port), *clock,
                               "--position", f"{FAKE_PEER.position_m.real},{FAKE_PEER.position_m.imag}",
                               "--heading-rad", repr(FAKE_PEER.heading_rad), "--from-s", repr(INJECT_FROM_S),
                               "--every-s", repr(INJECT_EVERY_S), "--until-s", repr(ROGUE_UNTIL_S))
        start_vehicle_and_target(children, mission_path, ap_port, sensor_port, watch.port, clock)
        agent = children.start("vehicle_agent", "--sysid", "1", "--mission", str(mission_path),
                               "--autopilot", f"udpin:127.0.0.1:{ap_port}", "--swarm", f"udpout:127.0.0.1:{relay.port}",
                               "--target", f"udpin:127.0.0.1:{sensor_port}", *clock, "-v")
        rates_set = False
        next_peer2_s = 0.0
        end_wall = epoch + FLIGHT_END_S / SPEEDUP
        while time.time() < end_wall and agent.poll() is None:
            readable, _, _ = select.select([watch.conn.port, peer2, observer], [], [], 0.01)
            if watch.conn.port in readable:
                drain_watch(watch, flight)
            _drain(peer2)
            record.observed += _drain(observer)
            if not rates_set and flight.watch:
                ask_watch_rates(watch)
                rates_set = True
            now_s = flight.mission_time(time.time())
            if now_s >= next_peer2_s:
                state = PeerState(2, TRUE_PEER.position_m, TRUE_PEER.heading_rad, 0.0, 1.0, round(now_s, 3))
                data = peer2_encoder.pack(encode_odometry(state, epoch, 50.0))
                peer2.sendto(data, relay_address)
                record.sent_as_peer2.append(data)
                flight.peer2_sent_mission_s.append(now_s)
                next_peer2_s += PEER2_EVERY_S
        # The rogue ends by itself at ROGUE_UNTIL_S (on a loaded machine it may lag behind).
        rogue_out, rogue_err = rogue.communicate(timeout=30)
        assert rogue.returncode == 0, rogue_err
        drain_watch(watch, flight)
        time.sleep(0.05)
        record.observed += _drain(observer)
        _, agent_stderr = children.stop(agent)
        flight.agent_returncode, flight.agent_stderr = agent.returncode, agent_stderr
        record.rogue = json.loads(rogue_out)
        _, record.relay_stats, relay_stderr = relay.stop()
        record.logs = agent_stderr + "\n".join(relay_stderr)
    finally:
        watch.close()
        peer2.close()
        observer.close()
    line = re.search(r"agent 1 stopped: (\{.*\})\s*$", flight.agent_stderr, re.M)
    assert line, flight.agent_stderr
    record.agent_counters = json.loads(line.group(1))
    flight.prepare()
    return record


@pytest.fixture(scope="module")
def signed(tmp_path_factory):
    """One recorded signed flight; every child stopped by pid (SIGTERM, then SIGKILL)."""
    children = ChildProcesses()
    try:
        yield _fly_signed(children, tmp_path_factory.mktemp("signed-flight"))
    finally:
        children.stop_all()


def _swarm_stats(signed: SignedFlight) -> dict:
    (swarm,) = [totals for name, totals in signed.agent_counters["links"].items()
                if name.endswith(f":{signed.relay_stats['relay']['listen'].rsplit(':', 1)[1]}")]
    return swarm


# ---------------------------------------------------------------------------------------------


def test_the_rogue_changes_nothing_in_the_command(signed):
    """After peer 2's first genuine state the vehicle flies the law on the true peer 2 (as the
    unsigned test's 0.01 rad/s), through all the rogue's lies; with the fake peer 2 the law would
    give a command the test can tell apart."""
    flight = signed.flight
    assert flight.agent_returncode == 0, flight.agent_stderr
    times, errors, errors_if_fooled = agreement_after(flight, flight.peer2_sent_mission_s[0],
                                                      (FAKE_PEER.position_m, FAKE_PEER.heading_rad))
    during_lies = times > INJECT_FROM_S + 0.2
    check_flies_the_law(errors, errors_if_fooled, "signed, the rogue on the relay (the other: the fake peer 2)", 100)
    check_flies_the_law(errors[during_lies], errors_if_fooled[during_lies], "... while it lied", 60)


def test_every_lie_is_rejected_and_counted_by_reason(signed):
    counters, rogue = signed.agent_counters, signed.rogue
    swarm = _swarm_stats(signed)
    sent = rogue["sent"]
    print(f"rogue sent {sent}; agent 1's swarm link rejected {swarm['rejected_by_reason']}, used {swarm['used']}, "
          f"ignored {swarm['ignored_by_reason']}; peer states taken {counters['peer_states']} of "
          f"{len(signed.sent_as_peer2)} genuine")
    assert rogue["captured"] and sent["unsigned"] == sent["bad_signature"] == sent["replay"] >= 3  # 9 when on time
    assert swarm["rejected_by_reason"] == sent  # every lie, each by its kind, and nothing genuine
    assert swarm["messages_in"] == swarm["used"] + swarm["ignored"] + swarm["rejected"]
    assert counters["input"]["rejected_by_reason"] == sent  # what reaches the stats file and summary.json
    # Every genuine state of peer 2 was taken (the last may be in flight at SIGTERM); none refused.
    assert len(signed.sent_as_peer2) - 1 <= counters["peer_states"] <= len(signed.sent_as_peer2)
    assert counters["peer_rejected"] == 0 and counters["stale_peer_states"] == 0
    assert counters["signing"] == {"key_file": signed.key.path, "key_id": signed.key.key_id}
    neighbour = counters["neighbours"]["2"]
    assert neighbour["position_m"] == pytest.approx([TRUE_PEER.position_m.real, TRUE_PEER.position_m.imag], abs=1e-4)
    # The lies did reach the network: the relay forwarded them, under a live peer's sysid.
    assert signed.relay_stats["totals"]["sysid_conflicts"] >= sent["unsigned"] + sent["bad_signature"]


def test_the_relay_forwards_signed_frames_unchanged(signed):
    """The relay has no key: what the genuine peer 2 sent arrives byte for byte; agent 1's frames
    arrive signed with the team key as link 1 and verify; another key refuses them all."""
    observed = Counter(signed.observed)
    assert all(observed[frame] >= 1 for frame in signed.sent_as_peer2)
    from_agent = [data for data in signed.observed if frame_source(data) == (1, AGENT_COMPONENT_ID)]
    team, stranger = LinkStats(), LinkStats()
    decoder = FrameDecoder(signing=signed.key)
    verified = [m for data in from_agent for m in decoder.decode_datagram(data, team)]
    for data in from_agent:
        FrameDecoder(signing=SigningKey(bytes(range(1, 33)))).decode_datagram(data, stranger)
    kinds = Counter(m.get_type() for m in verified)
    assert kinds["ODOMETRY"] >= int(FLIGHT_END_S) - 1 and kinds["HEARTBEAT"] >= 2
    assert team.rejected == 0 and len(verified) == len(from_agent)
    assert all(m._signed and m._link_id == 1 for m in verified)
    assert all(data[2] & mavlink2.MAVLINK_IFLAG_SIGNED for data in from_agent)
    assert stranger.rejected_by_reason == {"bad_signature": len(from_agent)}


def test_the_key_never_appears_in_logs_or_stats(signed):
    secret = signed.key.secret
    text = signed.logs + json.dumps(signed.agent_counters) + json.dumps(signed.relay_stats)
    assert secret.hex() not in text.lower() and secret.hex().upper() not in text
    assert signed.key.key_id in signed.flight.agent_stderr  # the id is what the log shows
    assert Path(signed.key.path).stat().st_mode & 0o777 == 0o600
