"""vehicle_agent/links/codec.py: the datagram framer gives what pymavlink's own parser gives.

The reference (``tests.fuzz.PymavlinkDatagrams``) is pymavlink's ``MAVLink.parse_buffer`` with robust parsing on a fresh buffer
(what every datagram went through before the framer): the framer and the decoder built on it must
find the same messages (type, fields, frame bytes, header), count the same bad frames by reason
and the same datagrams, on the fuzz corpus of the reliability tests (every category: noise,
truncated, oversized, bit flips, unknown ids, MAVLink 1, absurd values), on datagrams of several
frames with noise between them, on signed frames, and with a signing key (refusals by kind).
"""

from __future__ import annotations

import random

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from tests.fuzz import (PymavlinkDatagrams, autopilot_templates, build_corpus, follow_target_templates,
                        odometry_templates, vehicle_templates)
from vehicle_agent.links.stats import LinkStats
from vehicle_agent.links.codec import FrameDecoder, MavlinkEncoder, decode_plain_v2, pack_plain_v2
from vehicle_agent.signing import SigningKey, SigningMAVLink
from vehicle_agent.state_codec import PeerState, encode_odometry

EPOCH_UNIX_S = 1.7e9
HOME = (47.397742, 8.545594)


def _same(got: list, expected: list) -> None:
    assert [m.get_type() for m in got] == [m.get_type() for m in expected]
    for a, b in zip(got, expected):
        assert bytes(a.get_msgbuf()) == bytes(b.get_msgbuf())
        assert {k: repr(getattr(a, k)) for k in b.get_fieldnames()} == {k: repr(getattr(b, k)) for k in b.get_fieldnames()}
        assert (a.get_srcSystem(), a.get_srcComponent(), a.get_seq(), a.get_msgId()) == \
            (b.get_srcSystem(), b.get_srcComponent(), b.get_seq(), b.get_msgId())
        assert a._signed == b._signed


def _corpus() -> list[bytes]:
    templates = (vehicle_templates(1) + autopilot_templates(1, *HOME, EPOCH_UNIX_S)
                 + odometry_templates([1, 2, 3], EPOCH_UNIX_S) + follow_target_templates(*HOME))
    single = [bytes(d) for d in build_corpus(templates, 20_000, seed=11).datagrams]
    rng = random.Random(12)
    joined = [b"".join(rng.sample(single, rng.randint(2, 5))) for _ in range(3000)]  # frames, noise, cut frames in one
    return single + joined


def test_the_framer_finds_what_pymavlinks_parser_finds_on_the_fuzz_corpus():
    corpus = _corpus()
    for keep_unknown_ids in (False, True):
        ours, reference = FrameDecoder(keep_unknown_ids=keep_unknown_ids), PymavlinkDatagrams(keep_unknown_ids)
        split_decoder = FrameDecoder(keep_unknown_ids=keep_unknown_ids)
        our_stats, reference_stats, split_stats = LinkStats(), LinkStats(), LinkStats()
        for datagram in corpus:
            expected = reference.decode_datagram(datagram, reference_stats)
            _same(ours.decode_datagram(datagram, our_stats), expected)
            frames = split_decoder.split(datagram, split_stats)
            assert [f.data for f in frames] == [bytes(m.get_msgbuf()) for m in expected]
            assert [(f.msg_type, f.mavlink1) for f in frames] == \
                [(m.get_type(), m.get_msgbuf()[0] == mavlink2.PROTOCOL_MARKER_V1) for m in expected]
            for f, m in zip(frames, expected):  # (pymavlink gives an unknown id's message no header)
                if not isinstance(m, mavlink2.MAVLink_unknown):
                    assert (f.sysid, f.compid, f.msgid) == (m.get_srcSystem(), m.get_srcComponent(), m.get_msgId())
            _same([split_decoder.decode_frame(f) for f in frames], expected)
        assert vars(our_stats) == vars(reference_stats) == vars(split_stats)
        # the corpus reaches every reason and both protocol versions
        assert {"prefix", "crc", "truncated"} <= set(reference_stats.bad_by_reason)
        assert ("unknown_id" in reference_stats.bad_by_reason) != keep_unknown_ids
        assert reference_stats.mavlink1_in > 1000 and reference_stats.oversized > 100


def _signed_frames(key: SigningKey, sysid: int) -> list[bytes]:
    mav = SigningMAVLink(key, srcSystem=sysid, srcComponent=191)
    frames = []
    for i in range(20):
        mav.stamp_now()
        state = PeerState(sysid, complex(i, 2.0), 0.1 * i, 0.0, 1.0, float(i))
        frames.append(bytes(encode_odometry(state, EPOCH_UNIX_S, 50.0).pack(mav)))
    return frames


def test_signed_frames_and_a_signing_decoder_agree_with_pymavlink():
    key, other = SigningKey(b"k" * 32), SigningKey(b"o" * 32)
    good, forged = _signed_frames(key, 2), _signed_frames(other, 2)
    unsigned = [MavlinkEncoder(2, 191).pack(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))]
    corrupt = [f[:20] + bytes([f[20] ^ 4]) + f[21:] for f in good[:3]]
    rng = random.Random(5)
    sequence = good[:10] + forged + unsigned * 3 + corrupt + good[:4] + good[10:]  # (good[:4] again: replays)
    sequence += [b"".join(rng.sample(sequence, 3)) for _ in range(40)] + [good[-1] + b"\x00\x01" + good[-1][:9]]
    for signing in (None, key):
        ours, reference = FrameDecoder(signing=signing), PymavlinkDatagrams(signing=signing)
        our_stats, reference_stats = LinkStats(), LinkStats()
        for datagram in sequence:
            _same(ours.decode_datagram(datagram, our_stats), reference.decode_datagram(datagram, reference_stats))
        assert vars(our_stats) == vars(reference_stats)
    assert {"unsigned", "bad_signature", "replay"} <= set(reference_stats.rejected_by_reason)


@pytest.mark.parametrize("datagram, reason", [
    (b"\xfd", "truncated"), (b"\xfe\x05", "truncated"), (b"\x00\x01\x02", "prefix"),
    (bytes([0xFD, 0, 0x80, 0, 0, 1, 1, 0, 0, 0, 0, 0]), "incompat_flags")])
def test_edge_datagrams_are_counted_as_pymavlink_counts_them(datagram, reason):
    ours, reference = LinkStats(), LinkStats()
    assert FrameDecoder().decode_datagram(datagram, ours) == PymavlinkDatagrams().decode_datagram(datagram, reference) == []
    assert vars(ours) == vars(reference) and ours.bad_by_reason == {reason: 1}


def test_the_lean_paths_stand_for_pymavlinks_packer_and_decoder():
    message = mavlink2.MAVLink_attitude_message(1000, 0.1, 0.2, 0.3, 0.0, 0.0, 0.25)
    frame = pack_plain_v2(message, 7, 3, 1)
    mav = mavlink2.MAVLink(None, srcSystem=3, srcComponent=1)
    mav.seq = 7
    assert frame == bytes(message.pack(mav))
    (decoded,) = decode_plain_v2(frame)
    assert decoded.yawspeed == 0.25 and decoded.get_seq() == 7 and decoded.get_srcSystem() == 3
    assert decode_plain_v2(frame + b"\x00") is None and decode_plain_v2(frame[:-1]) is None
