"""The radio-network relay (sitl/relay.py), as a real ``python -m sitl.relay_cli`` process on
127.0.0.1, with plain UDP sockets as fake agents (distinct sysids, frames from pymavlink).

Delays are measured as receive time minus send time: the send time is ``time.time()`` just
before ``sendto``, the receive time the kernel's SO_TIMESTAMPNS stamp of the datagram (the same
clock), so the test process's own scheduling does not blur the figures.  Bounds are loose
(tens of ms): the machine is shared; bench/relay_delay.py measures the sub-millisecond figure.
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import socket
import struct
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl import relay as relay_module
from sitl.relay import DelayErrorHistogram, RelayComms, RelayCore
from vehicle_agent.clock import ManualClock
from vehicle_agent.links import FrameDecoder, LinkStats, MavlinkEncoder
from vehicle_agent.signing import SigningKey
from vehicle_agent.state_codec import AGENT_COMPONENT_ID, PeerState, encode_odometry
from tests.processes import free_udp_port

MISSION = "missions/paper/beacon-both.yaml"  # comms: delay 0.5 s, no jitter, no loss, seed 0
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
TOL_S = 0.02  # loose: the machine is shared


def _odometry(stamp_us: int, x: float = 1.0):
    nan_cov = [math.nan] + [0.0] * 20
    return mavlink2.MAVLink_odometry_message(stamp_us, mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD,
                                             x, 2.0, -50.0, [1.0, 0.0, 0.0, 0.0], 1.0, 0.0, 0.0, 0.0, 0.0, 0.1,
                                             nan_cov, nan_cov, 0, mavlink2.MAV_ESTIMATOR_TYPE_GPS, 100)


def agent_heartbeat():
    return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID,
                                              0, 0, mavlink2.MAV_STATE_ACTIVE, 3)


class Endpoint:
    """A plain UDP socket on 127.0.0.1 that keeps (bytes, kernel receive UNIX time) of what arrives."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.stamped = SO_TIMESTAMPNS is not None
        if self.stamped:
            self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.inbox: list[tuple[bytes, float]] = []

    def pump(self) -> None:
        while True:
            try:
                data, ancillary, _, _ = self.sock.recvmsg(65535, 64)
            except BlockingIOError:
                return
            stamp = time.time()
            for level, kind, payload in ancillary:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
                    seconds, nanoseconds = struct.unpack("qq", payload[:16])
                    stamp = seconds + nanoseconds * 1e-9
            self.inbox.append((data, stamp))

    def take(self) -> list[tuple[bytes, float]]:
        out, self.inbox = self.inbox, []
        return out

    def close(self) -> None:
        self.sock.close()


class Agent(Endpoint):
    """A fake vehicle agent: sysid ``sysid``, compid 191, sending to the relay."""

    def __init__(self, sysid: int, relay_port: int) -> None:
        super().__init__()
        self.sysid = sysid
        self.relay = ("127.0.0.1", relay_port)
        self.encoder = MavlinkEncoder(sysid, 191)

    def send_bytes(self, data: bytes) -> float:
        stamp = time.time()
        self.sock.sendto(data, self.relay)
        return stamp

    def send(self, message) -> tuple[bytes, float]:
        data = self.encoder.pack(message)
        return data, self.send_bytes(data)


def pump(endpoints, duration_s: float) -> None:
    """Receive on every endpoint for ``duration_s``."""
    deadline = time.monotonic() + duration_s
    socks = {e.sock: e for e in endpoints}
    while (left := deadline - time.monotonic()) > 0:
        readable, _, _ = select.select(list(socks), [], [], left)
        for sock in readable:
            socks[sock].pump()


def wait_for(endpoint: Endpoint, data: bytes, timeout_s: float, others=()) -> float:
    """Pump ``endpoint`` (and ``others``) until ``data`` arrives; its receive time."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pump([endpoint, *others], 0.01)
        for got, stamp in endpoint.inbox:
            if got == data:
                return stamp
    raise AssertionError(f"{data[:12].hex()}... did not arrive within {timeout_s} s")


def paced_send(agent: Agent, frames: list[bytes], period_s: float, receivers) -> list[float]:
    """Send ``frames`` every ``period_s`` while receiving; the send times (UNIX s)."""
    stamps = []
    for data in frames:
        stamps.append(agent.send_bytes(data))
        pump(receivers, period_s)
    return stamps


class Relay:
    """A ``python -m sitl.relay_cli`` child with a stats file; :meth:`stop` sends a signal.  It runs
    at SCHED_FIFO 10, as in a mission (``gcs/mission_plan.py``), where allowed: the delay checks
    are about the relay, not about how busy the shared test machine is."""

    def __init__(self, processes, tmp_path: Path, *flags: str, mission: str | Path = MISSION) -> None:
        self.processes = processes
        self.port = free_udp_port()
        self.stats_path = tmp_path / f"relay-{self.port}.json"
        self.child = processes.start("sitl.relay_cli", "--listen", f"udpin:127.0.0.1:{self.port}",
                                     "--mission", str(mission), "--stats-file", str(self.stats_path),
                                     "--rt-priority", "10", *flags)
        deadline = time.monotonic() + 15.0
        while not self.stats_path.exists():  # written right after the socket is bound
            if self.child.poll() is not None:
                raise AssertionError(f"relay exited {self.child.returncode}: {self.child.communicate()[1]}")
            if time.monotonic() > deadline:
                raise AssertionError("relay did not start within 15 s")
            time.sleep(0.02)

    def stats(self) -> dict:
        return json.loads(self.stats_path.read_text())

    def stop(self, sig: int = signal.SIGTERM) -> tuple[int, dict, list[str]]:
        """Stop; (exit status, final stats file, stderr lines)."""
        os.kill(self.child.pid, sig)
        _, err = self.processes.stop(self.child)
        return self.child.returncode, self.stats(), err.strip().splitlines()


def join(agents: list[Agent], timeout_s: float = 5.0) -> None:
    """Each agent says hello in turn; wait until the last hello reached the first agent (so the
    relay knows them all), then forget what has arrived (with the jitter still to come)."""
    last = b""
    for agent in agents:
        last, _ = agent.send(agent_heartbeat())
        time.sleep(0.01)
    wait_for(agents[0], last, timeout_s, others=agents[1:])
    pump(agents, 0.05)
    for agent in agents:
        agent.take()


# -- the process ------------------------------------------------------------------------------


def test_a_frame_reaches_every_other_agent_and_a_late_peer_only_gets_later_frames(processes, tmp_path, endpoints):
    relay = Relay(processes, tmp_path, "--delay-s", "0.3")
    a1, a2 = (endpoints(Agent, k, relay.port) for k in (1, 2))
    join([a1, a2])

    before, _ = a1.send(_odometry(1))
    time.sleep(0.05)                                   # the relay has it, 0.25 s before delivery
    a3 = endpoints(Agent, 3, relay.port)
    hello3, _ = a3.send(agent_heartbeat())
    wait_for(a1, hello3, 2.0, others=[a2, a3])         # agent 3 is known now
    after, _ = a1.send(_odometry(2))
    pump([a1, a2, a3], 0.45)

    got = {agent.sysid: [data for data, _ in agent.take()] for agent in (a1, a2, a3)}
    assert got[2].count(before) == 1 and got[2].count(after) == 1
    assert before not in got[1] and after not in got[1]    # never back to the sender
    assert got[1] == [hello3]
    assert got[3] == [after]                               # joined after `before` was sent

    status, stats, stderr = relay.stop()
    assert status == 0
    assert json.loads(stderr[-1]) == stats               # one JSON line at exit, as the file
    assert stats["relay"]["running"] is False
    radio_drops = {"dropped_queue": 0, "dropped_range": 0}  # (no comms.radio: none)
    assert stats["by_sysid"]["1"] == {"received": 3, "bytes": 2 * 245 + 21, "delivered": 0 + 1 + 2, "dropped_loss": 0,
                                      "bad_frames": 0, **radio_drops,   # two ODOMETRY of 245 bytes and a HEARTBEAT of 21
                                      "received_from_t0": 3, "bytes_from_t0": 2 * 245 + 21}  # (a relay on its own: t >= 0)
    assert stats["by_type"]["ODOMETRY"] == {"received": 2, "bytes": 2 * 245, "delivered": 3, "dropped_loss": 0,
                                            **radio_drops, "received_from_t0": 2, "bytes_from_t0": 2 * 245}
    assert sorted(tuple(p["sysids"]) for p in stats["peers"]) == [(1,), (2,), (3,)]
    assert stats["totals"]["send_errors"] == 0 and stats["totals"]["pending"] == 0
    assert stats["team_sysids"] == [1, 2, 3] and stats["totals"]["foreign_frames"] == 0


def test_frames_of_systems_outside_the_team_are_counted_not_carried(processes, tmp_path, endpoints):
    # The relay plays the team's link (the mission's vehicles 1..3): a ground station or a
    # stranger on its port is counted, by sysid, and none of its frames reaches an agent or a tap.
    tap = endpoints(Endpoint)
    relay = Relay(processes, tmp_path, "--delay-s", "0.1", "--tap", f"udpout:127.0.0.1:{tap.sock.getsockname()[1]}")
    a1, a2 = (endpoints(Agent, k, relay.port) for k in (1, 2))
    join([a1, a2])
    stranger = endpoints(Agent, 77, relay.port)
    for i in range(5):
        stranger.send(_odometry(i))
    hello, _ = a1.send(agent_heartbeat())
    wait_for(a2, hello, 2.0, others=[a1, stranger, tap])
    pump([a1, a2, stranger, tap], 0.2)
    assert [data for data, _ in a1.take()] == [] and [data for data, _ in a2.take()] == [hello]
    tapped = [data for data, _ in tap.take()]
    assert hello in tapped and not any(data[5] == 77 for data in tapped)
    status, stats, _ = relay.stop()
    assert status == 0
    assert stats["foreign_by_sysid"] == {"77": {"received": 5, "bytes": 5 * 245}}
    assert stats["totals"]["foreign_frames"] == 5 and "77" not in stats["by_sysid"]
    assert stats["input"]["ignored_by_reason"] == {"not_in_team": 5}
    assert stats["input"]["used"] + stats["input"]["ignored"] == stats["input"]["messages_in"]


def test_the_achieved_delay_is_the_configured_delay(processes, tmp_path, endpoints):
    relay = Relay(processes, tmp_path, "--delay-s", "0.2")
    agents = [endpoints(Agent, k, relay.port) for k in (1, 2, 3)]
    join(agents)
    frames = [agents[0].encoder.pack(_odometry(i)) for i in range(15)]
    sent = dict(zip(frames, paced_send(agents[0], frames, 0.03, agents)))
    pump(agents, 0.3)
    delays = [stamp - sent[data] for agent in agents[1:] for data, stamp in agent.take()]
    assert len(delays) == 30
    assert min(delays) >= 0.2 - 1e-3
    assert max(delays) <= 0.2 + TOL_S
    assert np.median(delays) == pytest.approx(0.2, abs=5e-3)
    _, stats, _ = relay.stop()
    error = stats["delay_error_ms"]
    assert error["count"] >= 30 and error["early"] == 0
    assert 0.0 <= error["median"] <= error["p99"] <= error["max"] < 1e3 * TOL_S


def test_frames_pass_byte_identical_signed_ones_included(processes, tmp_path, endpoints):
    relay = Relay(processes, tmp_path, "--delay-s", "0")
    a1, a2 = endpoints(Agent, 1, relay.port), endpoints(Agent, 2, relay.port)
    join([a1, a2])
    signer = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.link_id = 7
    signer.signing.timestamp = 123456789
    signer.signing.sign_outgoing = True
    signed = _odometry(42).pack(signer)
    assert signed[2] & mavlink2.MAVLINK_IFLAG_SIGNED and len(signed) > 13 + 2 + 13
    plain = a1.encoder.pack(agent_heartbeat())
    a1.send_bytes(signed + plain)                     # two frames in one datagram
    pump([a1, a2], 0.3)
    assert [data for data, _ in a2.take()] == [signed, plain]   # one frame per datagram, bytes as sent
    checker = mavlink2.MAVLink(None)
    checker.signing.secret_key = bytes(range(32))
    assert checker.parse_buffer(signed)[0].time_usec == 42      # the signature still verifies
    relay.stop()


def test_loss_drops_about_half_and_is_counted(processes, tmp_path, endpoints):
    relay = Relay(processes, tmp_path, "--delay-s", "0", "--loss", "0.5", "--seed", "7")
    agents = [endpoints(Agent, k, relay.port) for k in (1, 2, 3)]
    for agent in agents:                              # join without relying on delivery
        agent.send(agent_heartbeat())
        time.sleep(0.02)
    time.sleep(0.1)
    frames = [agents[0].encoder.pack(_odometry(i)) for i in range(300)]
    paced_send(agents[0], frames, 0.002, agents)
    pump(agents, 0.2)
    sent = set(frames)
    got = [sum(data in sent for data, _ in agent.take()) for agent in agents]
    assert got[0] == 0
    copies = 2 * len(frames)                           # binomial(600, 0.5): sd 12.2
    assert abs(got[1] + got[2] - copies / 2) < 5 * math.sqrt(copies / 4)
    assert all(abs(g - 150) < 5 * math.sqrt(75) for g in got[1:])
    _, stats, _ = relay.stop()
    odometry = stats["by_type"]["ODOMETRY"]
    assert odometry["received"] == 300
    assert odometry["delivered"] == got[1] + got[2]
    assert odometry["delivered"] + odometry["dropped_loss"] == copies
    assert stats["comms"]["loss"] == 0.5 and stats["comms"]["seed"] == 7


def test_jitter_spreads_delays_over_delay_to_delay_plus_jitter(processes, tmp_path, endpoints):
    relay = Relay(processes, tmp_path, "--delay-s", "0.05", "--jitter-s", "0.1")
    agents = [endpoints(Agent, k, relay.port) for k in (1, 2, 3)]
    join(agents)
    frames = [agents[0].encoder.pack(_odometry(i)) for i in range(60)]
    sent = dict(zip(frames, paced_send(agents[0], frames, 0.01, agents)))
    pump(agents, 0.25)
    delays = np.array([stamp - sent[data] for agent in agents[1:] for data, stamp in agent.take()])
    assert len(delays) == 120
    assert delays.min() >= 0.05 - 1e-3 and delays.max() <= 0.15 + TOL_S
    assert delays.min() < 0.07 and delays.max() > 0.13                  # spread over the interval
    assert np.std(delays) == pytest.approx(0.1 / math.sqrt(12), rel=0.3)  # uniform: sd = jitter / sqrt(12)
    deadline = time.monotonic() + 3.0                  # the stats file is rewritten while it runs
    while (live := relay.stats())["by_type"].get("ODOMETRY", {}).get("delivered") != 120:
        assert time.monotonic() < deadline, live["totals"]
        time.sleep(0.1)
    assert live["relay"]["running"] is True
    relay.stop()


def test_garbage_is_counted_as_bad_and_relaying_goes_on(processes, tmp_path, endpoints):
    relay = Relay(processes, tmp_path, "--delay-s", "0")
    a1, a2, a3 = (endpoints(Agent, k, relay.port) for k in (1, 2, 3))
    join([a1, a2, a3])
    stranger = endpoints(Agent, 9, relay.port)
    valid = a1.encoder.pack(_odometry(5))
    corrupt = bytearray(valid)
    corrupt[-1] ^= 0xFF
    stranger.send_bytes(b"\x00not mavlink at all")     # bad prefix: 1 bad, from an unknown sysid
    a1.send_bytes(valid[: len(valid) // 2])            # truncated: 1 bad, from sysid 1
    a1.send_bytes(bytes(corrupt))                      # bad CRC: 1 bad
    mixed = a1.encoder.pack(_odometry(6))
    a1.send_bytes(b"\x01\x02\x03" + mixed)             # junk prefix (1 bad), then a valid frame
    after = a1.encoder.pack(_odometry(7))
    a1.send_bytes(after)
    pump([a1, a2, a3, stranger], 0.3)
    for agent in (a2, a3):
        assert [data for data, _ in agent.take()] == [mixed, after]
    _, stats, _ = relay.stop()
    assert stats["totals"]["bad_frames"] == 4
    assert stats["by_sysid"]["1"]["bad_frames"] == 3 and stats["by_sysid"]["unknown"]["bad_frames"] == 1
    assert stats["by_type"]["ODOMETRY"]["received"] == 2


def test_the_tap_gets_every_valid_frame_undelayed(processes, tmp_path, endpoints):
    tap = endpoints()
    relay = Relay(processes, tmp_path, "--delay-s", "0.3", "--tap", f"udpout:127.0.0.1:{tap.sock.getsockname()[1]}")
    a1, a2 = endpoints(Agent, 1, relay.port), endpoints(Agent, 2, relay.port)
    hellos = [a1.send(agent_heartbeat())[0], a2.send(agent_heartbeat())[0]]
    time.sleep(0.05)
    frame, sent_s = a1.send(_odometry(3))
    a2.send_bytes(b"\x00garbage")
    reply, reply_s = a2.send(_odometry(4))
    tapped_s = wait_for(tap, reply, 1.0, others=[a1, a2])
    delivered_s = wait_for(a2, frame, 1.0, others=[a1, tap])
    assert [data for data, _ in tap.inbox] == hellos + [frame, reply]   # valid frames only, as sent
    assert tapped_s - reply_s < TOL_S
    assert tap.inbox[2][1] - sent_s < TOL_S
    assert delivered_s - sent_s == pytest.approx(0.3, abs=TOL_S)
    _, stats, _ = relay.stop()
    assert stats["totals"]["tapped"] == 4 and stats["totals"]["bad_frames"] == 1


def test_speedup_divides_the_wall_delay(processes, tmp_path, endpoints):
    relay = Relay(processes, tmp_path, "--delay-s", "0.4", "--speedup", "4")
    agents = [endpoints(Agent, k, relay.port) for k in (1, 2)]
    join(agents)
    frames = [agents[0].encoder.pack(_odometry(i)) for i in range(5)]
    sent = dict(zip(frames, paced_send(agents[0], frames, 0.02, agents)))
    pump(agents, 0.2)
    delays = [stamp - sent[data] for data, stamp in agents[1].take()]
    assert len(delays) == 5
    assert all(0.1 - 1e-3 <= d <= 0.1 + TOL_S for d in delays)
    _, stats, _ = relay.stop(signal.SIGINT)             # SIGINT stops it as cleanly as SIGTERM
    assert stats["relay"]["running"] is False and stats["comms"]["speedup"] == 4.0


@pytest.mark.parametrize("flags, expected", [
    (["--loss", "2"], "--loss: expected a probability in [0, 1)"),
    (["--listen", "bogus:1"], "unknown transport 'bogus'"),
    (["--listen", "udpout:127.0.0.1:14600"], "the relay listens on udpin"),
    (["--jitter-s", "-1"], "--jitter-s: expected a number >= 0"),
    (["--tap", "/dev/ttyNOPE0"], "no such device '/dev/ttyNOPE0'"),
    (["--stats-file", "/nonexistent-dir/relay.json"], "--stats-file: cannot write"),
    (["--mission", "no-such-mission.yaml"], "no-such-mission.yaml: no such file"),
    (["--listen", "udpin:127.0.0.1:{busy}"], "cannot open"),
])
def test_bad_flags_exit_2_with_one_line(processes, flags, expected):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        flags = [f.format(busy=busy.getsockname()[1]) for f in flags]
        args = ["--mission", MISSION, *flags] if "--mission" not in flags else flags
        child = processes.start("sitl.relay_cli", *args)
        _, err = child.communicate(timeout=30)
    assert child.returncode == 2
    assert len(err.strip().splitlines()) == 1 and expected in err, err


# -- the logic, without processes -------------------------------------------------------------


def test_the_core_schedules_per_copy_draws_from_the_seed_stream():
    """Same seed, same arrivals -> same schedule; draws from default_rng([seed, 2]), loss first
    then jitter, per receiver in join order."""
    comms = RelayComms(delay_s=1.0, jitter_s=0.5, loss=0.3, seed=11)
    clock = ManualClock(speedup=2.0)
    encoder = MavlinkEncoder(1, 191)
    frame = encoder.pack(agent_heartbeat())
    core = RelayCore(comms, clock)
    for port in (2, 3, 4):
        core.receive(b"\x00", ("127.0.0.1", port), 0.0)   # address-only peers
    core.receive(frame, ("127.0.0.1", 1), 10.0)
    rng = np.random.default_rng([11, 2])
    expected = []
    for port in (2, 3, 4):
        if rng.random() >= 0.3:
            expected.append((10.0 + (1.0 + rng.uniform(0.0, 0.5)) / 2.0, port))
    expected.sort()
    due = core.pop_due(math.inf)                        # earliest first
    assert [d.address[1] for d in due] == [port for _, port in expected]
    assert [d.due_wall_s for d in due] == pytest.approx([t for t, _ in expected], abs=1e-12)
    assert all(d.data == frame and d.sysid == 1 and d.msg_type == "HEARTBEAT" for d in due)
    assert core.stats()["by_sysid"]["1"]["dropped_loss"] == 3 - len(expected)
    assert core.stats()["by_sysid"]["unknown"]["bad_frames"] == 3


def test_one_senders_frames_leave_in_the_order_they_came_whatever_their_arrival_stamps():
    """An agent sends its broadcast and its HEARTBEAT microseconds apart; a relay preempted
    between its two clock reads gives the second an arrival stamp up to the preemption too early.
    Without jitter its copies still leave after the first's, so a signed receiver takes both
    (the older would be a replay); another sender's frames keep their own times."""
    key = SigningKey(bytes(range(32)), "team.key")
    core = RelayCore(RelayComms(delay_s=0.1), ManualClock())
    sender, receiver, other = ("127.0.0.1", 5001), ("127.0.0.1", 5002), ("127.0.0.1", 5003)
    core.receive(MavlinkEncoder(2, AGENT_COMPONENT_ID).pack(agent_heartbeat()), receiver, 0.0)
    core.receive(MavlinkEncoder(3, AGENT_COMPONENT_ID).pack(agent_heartbeat()), other, 0.0)
    core.pop_due(math.inf)
    encoder = MavlinkEncoder(1, AGENT_COMPONENT_ID, signing=key, link_id=1)
    broadcast = encoder.pack(encode_odometry(PeerState(1, 3.0 + 4.0j, 0.5, 0.0, 1.0, 10.0), 0.0))
    heartbeat = encoder.pack(agent_heartbeat())
    core.receive(broadcast, sender, 10.000)
    core.receive(heartbeat, sender, 9.995)      # stamped 5 ms early: read after a preemption
    core.receive(MavlinkEncoder(3, AGENT_COMPONENT_ID).pack(agent_heartbeat()), other, 9.996)
    to_receiver = [d for d in core.pop_due(math.inf) if d.address == receiver]
    assert [(d.sysid, d.msg_type) for d in to_receiver] == [(3, "HEARTBEAT"), (1, "ODOMETRY"), (1, "HEARTBEAT")]
    assert [d.due_wall_s for d in to_receiver] == pytest.approx([10.096, 10.1, 10.1], abs=1e-12)
    decoder, stats = FrameDecoder(signing=key), LinkStats()
    decoded = [m.get_type() for d in to_receiver if d.sysid == 1 for m in decoder.decode_datagram(d.data, stats)]
    assert decoded == ["ODOMETRY", "HEARTBEAT"] and stats.rejected_by_reason == {}


def test_a_sysid_seen_from_a_new_address_replaces_the_old_one():
    core = RelayCore(RelayComms(), ManualClock())
    old, new, other = ("127.0.0.1", 5001), ("127.0.0.1", 5002), ("127.0.0.1", 5003)
    core.receive(MavlinkEncoder(2, 191).pack(agent_heartbeat()), other, 0.0)
    core.receive(MavlinkEncoder(1, 191).pack(agent_heartbeat()), old, 0.0)
    core.receive(MavlinkEncoder(1, 191).pack(agent_heartbeat()), new, 3.0)   # agent 1 restarted (old one silent 3 s)
    assert set(core.peers) == {new, other}
    assert core.address_of[1] == new
    destinations = [d.address for d in core.pop_due(math.inf)]
    assert destinations == [other, other]        # never to the sender, nor to the forgotten address


def test_a_stranger_under_a_live_agents_sysid_does_not_take_its_place():
    """Agent 1 spoke 1 s ago (within SYSID_MOVE_SILENCE_S): a frame under sysid 1 from another
    address is forwarded but does not move sysid 1 there; agent 1 keeps getting its copies."""
    core = RelayCore(RelayComms(), ManualClock())
    agent, stranger, other = ("127.0.0.1", 5001), ("127.0.0.1", 5009), ("127.0.0.1", 5002)
    core.receive(MavlinkEncoder(2, 191).pack(agent_heartbeat()), other, 0.0)
    core.receive(MavlinkEncoder(1, 191).pack(agent_heartbeat()), agent, 0.0)
    core.pop_due(math.inf)
    core.receive(MavlinkEncoder(1, 191).pack(agent_heartbeat()), stranger, 1.0)
    assert core.address_of[1] == agent and core.peers[agent].sysids == {1} and core.peers[stranger].sysids == set()
    assert core.stats()["totals"]["sysid_conflicts"] == 1
    assert sorted(d.address for d in core.pop_due(math.inf)) == [agent, other]  # forwarded all the same
    core.receive(MavlinkEncoder(2, 191).pack(agent_heartbeat()), other, 1.5)
    assert sorted(d.address for d in core.pop_due(math.inf)) == [agent, stranger]


def test_the_delay_error_histogram_quantiles():
    histogram = DelayErrorHistogram()
    for error_us in range(1, 1001):                # 1 ... 1000 us
        histogram.add(error_us * 1e-6 - 1e-9)
    histogram.add(0.5)                             # beyond the 100 ms range: the max stays exact
    summary = histogram.summary_ms()
    assert summary["count"] == 1001
    assert summary["median"] == pytest.approx(0.5005, abs=2e-3)
    assert summary["p99"] == pytest.approx(0.991, abs=2e-3)
    assert summary["max"] == 500.0


def test_a_refused_real_time_priority_falls_back_with_a_warning(monkeypatch, caplog):
    def refuse(pid, policy, param):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(relay_module.os, "sched_setscheduler", refuse)
    assert relay_module.set_realtime_priority(10, "relay") is False
    assert "cannot run at real-time priority 10 (Operation not permitted)" in caplog.text


def test_relay_comms_come_from_the_mission_with_overrides():
    from vehicle_agent.mission import load_mission

    mission = load_mission(MISSION)
    assert RelayComms.from_mission(mission) == RelayComms(delay_s=0.5, jitter_s=0.0, loss=0.0, seed=0)
    assert RelayComms.from_mission(mission, delay_s=0.2, loss=0.1, seed=3) == RelayComms(0.2, 0.0, 0.1, 3)
    with pytest.raises(ValueError, match="loss must be in"):
        RelayComms(loss=1.0)
