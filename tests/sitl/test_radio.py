"""The radio model (sitl/radio.py): airtime, the shared first-come-first-served channel, transmit
buffers and range loss; as the relay flies it (RelayCore on a manual clock, and a real relay
process on loopback) and as the simulator flies it."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import yaml

from sitl.radio import RadioChannel, airtime_s, link_loss_probability, range_loss_probability
from sitl.relay import RelayComms, RelayCore
from sitl.simulator import engine_refusal, simulate
from tests.sitl.test_relay import Agent, Relay, join, pump, _odometry
from vehicle_agent.clock import ManualClock
from vehicle_agent.links import MavlinkEncoder
from vehicle_agent.mission import Radio, load_mission, with_overrides
from vehicle_agent.state_codec import PeerState, encode_compact_state, swarm_frame_bytes, swarm_heartbeat

ODOMETRY_BYTES = 245   # an agent's ODOMETRY on the wire, unsigned
HEARTBEAT_BYTES = 21


def test_airtime_is_bytes_plus_overhead_over_the_air_rate():
    radio = Radio(air_rate_bps=64000.0, frame_overhead_bytes=17.0)
    assert airtime_s(radio, ODOMETRY_BYTES) == pytest.approx((245 + 17) * 8 / 64000.0, rel=1e-12)
    assert swarm_frame_bytes("odometry", signed=False) == (ODOMETRY_BYTES, HEARTBEAT_BYTES)
    assert swarm_frame_bytes("compact", signed=False) == (40, HEARTBEAT_BYTES)
    assert swarm_frame_bytes("compact", signed=True) == (40 + 13, HEARTBEAT_BYTES + 13)  # the signature block


def test_the_channel_carries_one_frame_at_a_time_first_come_first_served():
    channel = RadioChannel(queue_bytes=10_000)
    assert channel.transmit("a", 100, 0.0, 0.5) == 0.5
    assert channel.transmit("b", 100, 0.1, 0.5) == 1.0      # waits for a's frame: one channel for all
    assert channel.transmit("a", 100, 0.2, 0.25) == 1.25
    assert channel.transmit("b", 100, 5.0, 0.5) == 5.5      # an idle channel sends at once
    assert channel.max_wait_s == pytest.approx(0.8)          # a's second frame: handed at 0.2, sent at 1.0
    assert channel.total.aired == 4 and channel.total.airtime_s == pytest.approx(1.75)


def test_a_frame_that_does_not_fit_its_radios_buffer_is_dropped_and_counted():
    channel = RadioChannel(queue_bytes=500)
    assert channel.transmit(1, 245, 0.0, 1.0) == 1.0
    assert channel.transmit(1, 245, 0.0, 1.0) == 2.0          # 490 bytes held
    assert channel.transmit(1, 245, 0.5, 1.0) is None         # 735 > 500: dropped
    assert channel.transmit(2, 245, 0.5, 1.0) == 3.0          # another radio's buffer is its own
    assert channel.transmit(1, 245, 1.0, 1.0) == 4.0          # the first frame has left: room again
    assert channel.by_sender[1].dropped_queue == 1 and channel.total.dropped_queue == 1
    assert channel.by_sender[1].frames == 4 and channel.by_sender[1].bytes == 4 * 245


def test_range_loss_is_log_distance_path_loss_with_log_normal_shadowing():
    """p(d) = Phi(10 n log10(d / range_m) / sigma) (Rappaport, sections 4.9.1-4.9.2)."""
    radio = Radio(range_m=1000.0, path_loss_exponent=2.0, shadowing_db=4.0)
    assert float(range_loss_probability(radio, 1000.0)) == pytest.approx(0.5, abs=1e-12)
    one_sigma_m = 1000.0 * 10 ** (4.0 / 20.0)              # 10 n log10(d / R) = sigma
    assert float(range_loss_probability(radio, one_sigma_m)) == pytest.approx(0.841345, abs=1e-6)  # Phi(1)
    assert float(range_loss_probability(radio, 1000.0 / 10 ** (4.0 / 20.0))) == pytest.approx(0.158655, abs=1e-6)
    assert float(range_loss_probability(radio, 0.0)) == 0.0
    p = range_loss_probability(radio, np.linspace(1.0, 5000.0, 50))
    assert np.all(np.diff(p) > 0)                          # farther, more loss
    assert float(range_loss_probability(Radio(range_m=None), 1e6)) == 0.0
    assert float(link_loss_probability(radio, 0.2, 1000.0)) == pytest.approx(1 - 0.8 * 0.5, abs=1e-12)


def _core(radio: Radio, **comms) -> RelayCore:
    return RelayCore(RelayComms(radio=radio, **comms), ManualClock(speedup=1.0))


def test_the_relay_sends_a_burst_one_airtime_apart_and_drops_what_a_full_buffer_cannot_hold():
    radio = Radio(air_rate_bps=8000.0, frame_overhead_bytes=17.0, queue_bytes=600)
    core = _core(radio, delay_s=0.5)
    core.receive(MavlinkEncoder(2, 191).pack(swarm_heartbeat()), ("127.0.0.1", 2), 0.0)
    core.pop_due(math.inf)
    sender = MavlinkEncoder(1, 191)
    for i in range(3):
        core.receive(sender.pack(_odometry(i + 1)), ("127.0.0.1", 1), 10.0)
    due = core.pop_due(math.inf)
    airtime = (245 + 17) * 8 / 8000.0
    assert [d.due_wall_s for d in due] == pytest.approx([10.0 + airtime + 0.5, 10.0 + 2 * airtime + 0.5], abs=1e-9)
    stats = core.stats()
    assert stats["by_sysid"]["1"]["dropped_queue"] == 1 and stats["radio"]["dropped_queue"] == 1  # 3 x 245 > 600
    assert stats["by_sysid"]["1"]["bytes"] == 3 * 245


def test_the_relay_loses_half_the_copies_at_the_median_range_where_the_states_placed_them():
    radio = Radio(range_m=100.0, shadowing_db=4.0)
    core = _core(radio, seed=3)
    near, far, sender = ("127.0.0.1", 2), ("127.0.0.1", 3), ("127.0.0.1", 1)
    state = PeerState(0, 0j, 0.0, 0.0, 1.0, 0.0)
    core.receive(MavlinkEncoder(2, 191).pack(encode_compact_state(state, 0.0)), near, 0.0)   # at home
    far_state = PeerState(0, complex(0.0, 100.0), 0.0, 0.0, 1.0, 0.0)                       # 100 m north
    core.receive(MavlinkEncoder(3, 191).pack(encode_compact_state(far_state, 0.0)), far, 0.0)
    core.pop_due(math.inf)
    encoder, copies = MavlinkEncoder(1, 191), 2000
    for i in range(copies):                    # sysid 1 at 1 m east of home: 1 m from 2, ~100 m from 3
        core.receive(encoder.pack(encode_compact_state(PeerState(0, 1 + 0j, 0.0, 0.0, 1.0, i * 1e-3), 0.0)),
                     sender, 1.0 + i)
    got = [d.address for d in core.pop_due(math.inf)]
    p_far = float(range_loss_probability(radio, abs(complex(0.0, 100.0) - 1)))
    assert got.count(near) == copies           # 1 m: p = Phi(-40/4) ~ 1e-23
    share = got.count(far) / copies
    sigma = math.sqrt(p_far * (1 - p_far) / copies)
    assert abs((1 - share) - p_far) < 4 * sigma, (share, p_far)
    assert core.stats()["by_sysid"]["1"]["dropped_range"] == copies - got.count(far)


def test_a_relay_process_spaces_a_burst_by_its_airtime_on_the_wire(processes, tmp_path, endpoints):
    mission = with_overrides(load_mission("missions/default.yaml"), {
        "comms.delay_s": 0.0, "comms.radio": {"air_rate_bps": 8000.0, "frame_overhead_bytes": 17.0}})
    path = tmp_path / "radio.yaml"
    path.write_text(yaml.safe_dump(mission.to_dict()))
    relay = Relay(processes, tmp_path, mission=path)
    agents = [endpoints(Agent, k, relay.port) for k in (1, 2)]
    join(agents)
    time.sleep(0.2)                                    # the hellos' airtime is over
    sent = [agents[0].send(_odometry(i + 1))[0] for i in range(4)]
    pump(agents, 1.6)
    arrivals = [stamp for data, stamp in agents[1].take() if data in sent]
    airtime = (245 + 17) * 8 / 8000.0                  # 0.262 s
    assert len(arrivals) == 4
    assert np.diff(arrivals) == pytest.approx([airtime] * 3, abs=0.02)
    status, stats, _ = relay.stop()
    assert status == 0 and stats["radio"]["aired"] == stats["radio"]["frames"]
    assert stats["comms"]["radio"]["air_rate_bps"] == 8000.0


def _team(n: int, **overrides):
    base = load_mission("missions/default.yaml")
    return with_overrides(base, {"vehicles.initial": {"random": {"count": n, "within_m": 5.0}}, "duration_s": 60.0,
                                 **overrides})


def test_a_radio_too_fast_to_matter_flies_the_mission_without_one():
    """Airtimes under the simulator's time tolerance (1e-9 s) and no range: every state arrives
    when it would without the radio, so J (29) is the same to rounding."""
    plain = _team(5, **{"comms.jitter_s": 0.2, "comms.loss": 0.1})
    fast = with_overrides(plain, {"comms.radio": {"air_rate_bps": 1e15}})
    without, with_radio = simulate([plain, fast], record=False, engine="numpy")
    assert with_radio.J == pytest.approx(without.J, rel=1e-12)
    assert with_radio.messages == without.messages
    assert with_radio.extra["radio"]["dropped_queue"] == 0


def test_a_saturated_channel_is_busy_all_the_time_and_drops_what_it_cannot_carry():
    """20 vehicles of ODOMETRY at 1 Hz on 32 kbit/s ask for (245 + 17 + 21 + 17) * 8 * 20 / 32000
    = 150 % of the airtime (61 broadcasts in 60 s: 152.5 %): from the first broadcast on, the channel never idles (the airtime it
    aired is the whole span to its last frame's end, past the mission's end) and the buffers
    drop about a third of the frames."""
    mission = _team(20, **{"comms.radio": {"air_rate_bps": 32000.0}})
    (result,) = simulate([mission], record=False)
    radio = result.extra["radio"]
    assert radio["offered_airtime_share"] == pytest.approx(1.5 * 61 / 60, rel=1e-9)
    assert radio["busy_until_s"] > mission.duration_s
    assert radio["aired_airtime_s"] == pytest.approx(radio["busy_until_s"], rel=1e-9)   # never idle from t = 0
    assert radio["dropped_queue"] / radio["frames"] == pytest.approx(1 - 1 / 1.5, abs=0.08)
    assert result.messages["delivered"] + result.messages["stale"] < 19 * 20 * 61 * 0.8


def test_the_compact_message_fits_four_times_the_team_and_only_numpy_flies_a_radio():
    odometry, compact = simulate([_team(20, **{"comms.radio": {}}),
                                  _team(20, **{"comms.radio": {}, "comms.state_message": "compact"})], record=False)
    # per vehicle and second: (245 + 17) + (21 + 17) bytes against (40 + 17) + (21 + 17), 61 times in 60 s
    assert odometry.extra["radio"]["offered_airtime_share"] == pytest.approx(20 * 300 * 8 / 64000 * 61 / 60, rel=1e-9)
    assert compact.extra["radio"]["offered_airtime_share"] == pytest.approx(20 * 95 * 8 / 64000 * 61 / 60, rel=1e-9)
    assert engine_refusal("numba", [_team(3, **{"comms.radio": {}})]) is not None
    assert engine_refusal("auto", [_team(3, **{"comms.radio": {}})]) is None
