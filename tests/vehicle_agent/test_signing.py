"""vehicle_agent/signing.py and signing in vehicle_agent/links.py: key files (formats, permission
and format errors, one line each, never the key), ``swarmtrack keygen``, signed frames both ways,
and what a signing link refuses and counts (unsigned, wrong key, replays, a forged timestamp).
The mission key and the runner's handling of it are here too."""

from __future__ import annotations

import os
import stat
import time

import pytest
import yaml
from pymavlink.dialects.v20 import common as mavlink2

from gcs.cli import main as swarmtrack
from gcs.mission_plan import plan_mission, signing_summary, with_signing_key
from tests.vehicle_agent.test_agent_process import MISSION_YAML
from vehicle_agent.links import FrameDecoder, LinkStats, MavlinkEncoder, ignored
from vehicle_agent.mission import load_mission
from vehicle_agent.signing import (SIGNING_EPOCH_UNIX_S, SigningKey, SigningKeyError, SigningMAVLink,
                                   load_signing_key, signing_timestamp)
from vehicle_agent.state_codec import AGENT_COMPONENT_ID, PeerState, encode_odometry

SECRET = bytes(range(100, 132))
TEAM = SigningKey(SECRET, "team.key")
OTHER = SigningKey(bytes(range(1, 33)), "other.key")


def _key_file(tmp_path, content: bytes, mode: int = 0o600):
    path = tmp_path / "team.key"
    path.write_bytes(content)
    path.chmod(mode)
    return path


def _odometry(x_m: float = 1.0, stamp_s: float = 10.0):
    return encode_odometry(PeerState(2, x_m + 2.0j, 0.5, 0.0, 1.0, stamp_s), 1.7e9, 50.0)


def _decode(decoder: FrameDecoder, frames, stats: LinkStats) -> list:
    return [m for data in frames for m in decoder.decode_datagram(data, stats)]


# -- key files --------------------------------------------------------------------------------


@pytest.mark.parametrize("content", [SECRET, SECRET.hex().encode(), SECRET.hex().upper().encode() + b"\n",
                                     b"  " + SECRET.hex().encode() + b"\r\n"], ids=["raw", "hex", "HEX-newline", "spaces"])
def test_a_key_file_holds_32_raw_bytes_or_64_hex_digits(tmp_path, content):
    key = load_signing_key(_key_file(tmp_path, content))
    assert key.secret == SECRET and key.path == str(tmp_path / "team.key")
    assert SECRET.hex() not in repr(key) and "secret" not in repr(key)
    assert len(key.key_id) == 8 and key.key_id not in SECRET.hex()


@pytest.mark.parametrize("content, mode, says", [
    (SECRET.hex().encode(), 0o644, "may be read or changed by group or others (mode 0644); run: chmod 600"),
    (SECRET.hex().encode(), 0o640, "(mode 0640)"),
    (SECRET.hex().encode(), 0o604, "(mode 0604)"),
    (SECRET.hex().encode(), 0o620, "(mode 0620)"),
    (SECRET[:31], 0o600, "must hold 32 raw bytes or 64 hex digits, got 31 bytes"),
    (SECRET.hex().encode()[:-2], 0o600, "got 62 bytes"),
    (SECRET.hex().encode()[:-1] + b"g", 0o600, "got 64 bytes"),
    (SECRET + SECRET, 0o600, "got 64 bytes"),
    (b"", 0o600, "got 0 bytes"),
    (bytes(32), 0o600, "all zeros"),
], ids=["0644", "0640", "0604", "0620", "31-raw", "62-hex", "not-hex", "64-raw", "empty", "zeros"])
def test_an_unusable_key_file_is_a_one_line_error_without_the_key(tmp_path, content, mode, says):
    path = _key_file(tmp_path, content, mode)
    with pytest.raises(SigningKeyError) as error:
        load_signing_key(path)
    message = str(error.value)
    assert message.startswith(f"signing key {path}: ") and says in message and "\n" not in message
    assert SECRET.hex() not in message.lower() and SECRET.hex()[:16] not in message.lower()


def test_a_missing_key_file_or_a_folder_is_a_one_line_error(tmp_path):
    with pytest.raises(SigningKeyError, match=r"absent\.key: no such file \(make one with: swarmtrack keygen FILE\)$"):
        load_signing_key(tmp_path / "absent.key")
    folder = tmp_path / "folder"
    folder.mkdir(mode=0o700)
    with pytest.raises(SigningKeyError, match="is not a regular file$"):
        load_signing_key(folder)


def test_keygen_writes_a_fresh_key_readable_by_its_owner_only(tmp_path, capsys):
    old_umask = os.umask(0o002)  # a permissive umask must not matter
    try:
        path = tmp_path / "team.key"
        assert swarmtrack(["keygen", str(path)]) == 0
        first = path.read_bytes()
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        assert len(first) == 65 and first.endswith(b"\n") and bytes.fromhex(first[:64].decode())
        key = load_signing_key(path)
        out = capsys.readouterr()
        assert out.out.strip() == f"wrote a new signing key to {path} (mode 0600), key id {key.key_id}"
        assert first[:64].decode() not in out.out + out.err
        assert swarmtrack(["keygen", str(path)]) == 2  # never overwrites by accident
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "exists already (give --force to replace it)" in err
        assert path.read_bytes() == first
        assert swarmtrack(["keygen", "--force", str(path)]) == 0
        assert path.read_bytes() != first and stat.S_IMODE(path.stat().st_mode) == 0o600
        assert [p.name for p in tmp_path.iterdir()] == ["team.key"]  # no temporary left behind
    finally:
        os.umask(old_umask)


# -- signed frames ----------------------------------------------------------------------------


def test_signed_frames_round_trip_with_spec_timestamps():
    wall_s = [float(round(time.time()))]
    mav = SigningMAVLink(TEAM, link_id=2, srcSystem=2, srcComponent=AGENT_COMPONENT_ID, wall_clock=lambda: wall_s[0])
    mav.stamp_now()
    first = bytes(_odometry().pack(mav))
    wall_s[0] -= 5.0  # the wall clock steps back: timestamps still increase
    mav.stamp_now()
    second = bytes(_odometry(stamp_s=11.0).pack(mav))
    stamps = [int.from_bytes(frame[-12:-6], "little") for frame in (first, second)]
    assert stamps[0] == signing_timestamp(wall_s[0] + 5.0) == (round(wall_s[0]) + 5 - SIGNING_EPOCH_UNIX_S) * 100_000
    assert stamps[1] == stamps[0] + 1
    assert all(frame[2] & mavlink2.MAVLINK_IFLAG_SIGNED and frame[-13] == 2 for frame in (first, second))
    stats = LinkStats()
    decoded = _decode(FrameDecoder(signing=TEAM), [first, second], stats)
    assert [m.time_usec for m in decoded] == [int((1.7e9 + 10.0) * 1e6), int((1.7e9 + 11.0) * 1e6)]
    assert all(m._signed and m._link_id == 2 for m in decoded) and stats.rejected == 0
    # a decoder with no key reads them too (the relay, the logger), bytes unchanged
    plain = _decode(FrameDecoder(), [first], LinkStats())
    assert plain[0].get_msgbuf() == first
    # the encoder signs every frame it packs, stamped from the wall clock now
    before = signing_timestamp(time.time())
    frame = MavlinkEncoder(3, AGENT_COMPONENT_ID, signing=TEAM, link_id=3).pack(_odometry())
    assert frame[-13] == 3 and before <= int.from_bytes(frame[-12:-6], "little") <= signing_timestamp(time.time())


def test_unsigned_wrongly_signed_and_replayed_frames_are_rejected_and_counted():
    team = MavlinkEncoder(2, AGENT_COMPONENT_ID, signing=TEAM, link_id=2)
    genuine = [team.pack(_odometry(stamp_s=10.0 + k)) for k in range(3)]
    unsigned = MavlinkEncoder(2, AGENT_COMPONENT_ID).pack(_odometry(x_m=500.0))
    mavlink1 = bytes(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(
        mavlink2.MAVLink(None, 2, AGENT_COMPONENT_ID), force_mavlink1=True))  # MAVLink 1 cannot be signed
    wrong = MavlinkEncoder(2, AGENT_COMPONENT_ID, signing=OTHER, link_id=2).pack(_odometry(x_m=500.0))
    tampered = bytearray(genuine[1])
    tampered[-1] ^= 0x01  # one bit of the signature
    stats = LinkStats()
    decoder = FrameDecoder(signing=TEAM)
    taken = _decode(decoder, [genuine[0], unsigned, mavlink1, wrong, bytes(tampered), genuine[1], genuine[0],
                              genuine[1], genuine[2]], stats)
    assert [m.time_usec for m in taken] == [int((1.7e9 + s) * 1e6) for s in (10.0, 11.0, 12.0)]
    assert stats.rejected_by_reason == {"unsigned": 2, "bad_signature": 2, "replay": 2}
    assert stats.messages_in == 9 and stats.mavlink1_in == 0 and stats.bad_frames == 0
    for _ in taken:
        stats.count(ignored("test"))
    assert stats.messages_in == stats.used + stats.ignored + stats.rejected


def test_a_forged_frame_stamped_in_the_future_does_not_lock_the_genuine_stream_out():
    """pymavlink records a frame's timestamp before checking its signature: alone, one forged
    frame stamped a day ahead makes every later genuine frame of that stream a "replay"."""
    team = MavlinkEncoder(2, AGENT_COMPONENT_ID, signing=TEAM, link_id=2)
    forger = mavlink2.MAVLink(None, 2, AGENT_COMPONENT_ID)
    forger.signing.secret_key, forger.signing.link_id, forger.signing.sign_outgoing = OTHER.secret, 2, True
    forger.signing.timestamp = signing_timestamp(2e9)
    forged = [bytes(_odometry(x_m=500.0).pack(forger))]
    genuine = [team.pack(_odometry(stamp_s=10.0 + k)) for k in range(3)]
    stats = LinkStats()
    taken = _decode(FrameDecoder(signing=TEAM), [genuine[0], *forged, genuine[1], *forged, genuine[2]], stats)
    assert len(taken) == 3 and stats.rejected_by_reason == {"bad_signature": 2}
    plain = mavlink2.MAVLink(None)  # the same sequence on pymavlink's parser alone
    plain.robust_parsing, plain.signing.secret_key = True, TEAM.secret
    results = [plain.parse_buffer(frame)[0] for frame in (genuine[0], forged[0], genuine[1])]
    assert isinstance(results[2], mavlink2.MAVLink_bad_data)  # genuine frame 2 locked out


def test_a_frame_recorded_over_a_minute_before_the_receiver_started_is_a_replay():
    old = SigningMAVLink(TEAM, link_id=2, srcSystem=2, srcComponent=AGENT_COMPONENT_ID, wall_clock=lambda: 1.7e9)
    old.stamp_now()
    recorded = bytes(_odometry().pack(old))
    stats = LinkStats()
    decoder = FrameDecoder(signing=TEAM)  # started now, years later: the stream is new to it
    assert _decode(decoder, [recorded], stats) == [] and stats.rejected_by_reason == {"replay": 1}


# -- the mission and the runner ----------------------------------------------------------------


def _mission_file(tmp_path, key_file: str | None) -> os.PathLike:
    data = yaml.safe_load(MISSION_YAML)
    if key_file is not None:
        data["comms"]["signing_key_file"] = key_file
    path = tmp_path / "missions" / "m.yaml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(yaml.safe_dump(data))
    return path


def test_the_mission_key_file_is_relative_to_the_mission_and_only_a_path(tmp_path):
    assert load_mission(_mission_file(tmp_path, None)).comms.signing_key_file is None
    mission = load_mission(_mission_file(tmp_path, "../keys/team.key"))
    assert mission.comms.signing_key_file == str(tmp_path / "keys" / "team.key")
    assert mission.to_dict()["comms"]["signing_key_file"] == str(tmp_path / "keys" / "team.key")
    with pytest.raises(ValueError, match=r"comms\.signing_key_file: must be a non-empty string"):
        load_mission(_mission_file(tmp_path, ""))


def test_the_runner_checks_the_key_and_gives_agents_its_path_never_the_key(tmp_path):
    (tmp_path / "keys").mkdir()
    key_path = _key_file(tmp_path / "keys", SECRET.hex().encode())
    mission = with_signing_key(load_mission(_mission_file(tmp_path, "../keys/team.key")), None)
    plan = plan_mission(mission, tmp_path / "run" / "mission.yaml", tmp_path / "run", 1.0)
    argvs = {child.name: child.argv for child in plan.children}
    for name, argv in argvs.items():
        assert SECRET.hex() not in " ".join(argv).lower()
        assert ("--signing-key" in argv) == name.startswith("agent"), name
        if name.startswith("agent"):
            assert argv[argv.index("--signing-key") + 1] == str(key_path)
    assert plan.signing == signing_summary(mission) == {"key_file": str(key_path), "key_id": TEAM.key_id}
    # --signing-key overrides the mission's; an unusable one stops the runner before anything starts
    other = tmp_path / "other.key"
    other.write_bytes(OTHER.secret)
    other.chmod(0o600)
    assert with_signing_key(mission, str(other)).comms.signing_key_file == str(other)
    other.chmod(0o644)
    with pytest.raises(SigningKeyError, match=r"\(mode 0644\)"):
        with_signing_key(mission, str(other))
    unsigned = with_signing_key(load_mission(_mission_file(tmp_path, None)), None)
    assert signing_summary(unsigned) is None
    assert not any("--signing-key" in c.argv for c in plan_mission(unsigned, tmp_path / "m.yaml", tmp_path, 1.0).children)
