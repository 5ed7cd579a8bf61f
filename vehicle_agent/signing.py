"""MAVLink 2 message signing on the swarm links: the key file, and pymavlink's signing with the
reasons a frame is refused.

Key file.  One secret shared by the whole team (one key per mission or team), 32 bytes, stored
either as the 32 raw bytes or as 64 hexadecimal digits (surrounding whitespace, e.g. a final
newline, is allowed).  ``swarmtrack keygen FILE`` writes a fresh one (hex, mode 0600).  Like
ssh with a private key, :func:`load_signing_key` refuses a file that the group or others may
access at all (``mode & 0o077``), that is not a regular file, that is not 32 bytes or 64 hex
digits, or that is all zeros (to an autopilot, a zero key means "signing off").  Each refusal is
one line (:class:`SigningKeyError`, a ``MissionError``: exit status 2) that names the file and
never shows its content.  The key is kept in :class:`SigningKey`, whose ``repr`` hides it; what
may be printed is its path and its key id (:attr:`SigningKey.key_id`: the first 8 hex digits of
the SHA-256 of the key, so operators can check that two vehicles hold the same key without
showing it; it reveals nothing usable about the key).

Signing itself is pymavlink's (``MAVLink.signing``: ``secret_key``, ``link_id``, ``timestamp``,
``sign_outgoing``; the parser checks the 48-bit SHA-256 signature and refuses timestamps that
are not newer than the last one of the same ``(link_id, sysid, compid)`` stream, and a new
stream more than a minute older than the newest timestamp it has seen).  :class:`SigningMAVLink`
adds three things pymavlink lacks:

* timestamps per the MAVLink spec: units of 10 us since 2015-01-01 00:00 UTC, from the wall
  clock, never going back (``stamp_now`` before each frame; pymavlink only adds 1 per frame);
  a receiver starts its own "newest seen" at its wall clock too, so a frame recorded more than a
  minute before the receiver started is a replay even to a freshly started agent;
* the reason a frame is refused, in the bad-data reason (``Invalid signature: REASON``, with
  REASON ``unsigned``, ``bad_signature`` or ``replay``; ``vehicle_agent.links`` counts these as
  rejected messages);
* a forged frame no longer moves the stream's timestamp: pymavlink records a frame's timestamp
  before it checks the signature, so one forged frame stamped far in the future would make every
  genuine frame of that stream a "replay" (a denial of service by anyone on the radio).  The
  previous timestamp is put back when the signature fails.

What signing guarantees, and what it does not: a frame is accepted only if it was signed with
the team key, and only once per stream and timestamp.  A genuine frame that an intruder relays
sooner than the network would is still accepted (it is genuine; the network's own copy is then
the replay), and within a minute of a receiver's start a genuine frame of a stream it has not
heard yet is accepted once (the spec's rule).  A network that reorders one sender's frames
(``comms.jitter_s`` larger than the gap between two of its frames) makes the older of the two a
replay, which the neighbour table would have ignored as not newer anyway.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import stat
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent.mission import MissionError

KEY_BYTES = 32
#: A key file longer than this cannot be a key (read no further).
MAX_KEY_FILE_BYTES = 256
#: MAVLink signing timestamps count 10 us units from 2015-01-01 00:00:00 UTC.
SIGNING_EPOCH_UNIX_S = 1_420_070_400
SIGNING_TICKS_PER_S = 100_000
#: The bad-data reason pymavlink gives a frame whose signature it refuses (we add ": REASON").
INVALID_SIGNATURE = "Invalid signature"
SIGNATURE_REASONS = ("unsigned", "bad_signature", "replay")


class SigningKeyError(MissionError):
    """A key file that cannot be used; one line naming the file, never its content."""

    def __init__(self, path: str | os.PathLike, problem: str) -> None:
        super().__init__(f"signing key {path}", "", problem)


@dataclass(frozen=True)
class SigningKey:
    """The team's secret (``secret``, 32 bytes, never printed) and the file it came from."""

    secret: bytes = field(repr=False)
    path: str = ""

    def __post_init__(self) -> None:
        if len(self.secret) != KEY_BYTES:
            raise ValueError(f"a signing key is {KEY_BYTES} bytes, got {len(self.secret)}")

    @property
    def key_id(self) -> str:
        """8 hex digits that tell keys apart (a truncated SHA-256 of the key, not the key)."""
        return hashlib.sha256(self.secret).hexdigest()[:8]


def parse_key_bytes(data: bytes, path: str | os.PathLike = "<key>") -> bytes:
    """The 32-byte key in a key file's content: 32 raw bytes, or 64 hex digits (whitespace
    around them allowed); :class:`SigningKeyError` otherwise."""
    if len(data) == KEY_BYTES:
        key = bytes(data)
    else:
        text = data.strip()
        try:
            key = bytes.fromhex(text.decode("ascii")) if len(text) == 2 * KEY_BYTES else b""
        except (UnicodeDecodeError, ValueError):
            key = b""
        if len(key) != KEY_BYTES:
            raise SigningKeyError(path, f"must hold {KEY_BYTES} raw bytes or {2 * KEY_BYTES} hex digits, got "
                                  f"{len(data)} bytes (make one with: swarmtrack keygen FILE)")
    if not any(key):
        raise SigningKeyError(path, "is all zeros, which autopilots take as 'signing off'; make a new key with "
                              "swarmtrack keygen FILE")
    return key


def load_signing_key(path: str | os.PathLike) -> SigningKey:
    """Read and check a key file (see the module docstring); :class:`SigningKeyError` if it
    cannot be used."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise SigningKeyError(path, "no such file (make one with: swarmtrack keygen FILE)") from None
    except OSError as error:
        raise SigningKeyError(path, f"cannot be read ({os.strerror(error.errno) if error.errno else error})") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise SigningKeyError(path, "is not a regular file")
        if info.st_mode & 0o077:
            raise SigningKeyError(path, f"may be read or changed by group or others (mode {stat.S_IMODE(info.st_mode):04o}); "
                                  f"run: chmod 600 {path}")
        data = os.read(fd, MAX_KEY_FILE_BYTES + 1)
    except OSError as error:
        raise SigningKeyError(path, f"cannot be read ({os.strerror(error.errno) if error.errno else error})") from None
    finally:
        os.close(fd)
    return SigningKey(parse_key_bytes(data, path), str(path))


def write_new_key(path: str | os.PathLike, force: bool = False) -> SigningKey:
    """Write a fresh random key to ``path`` as 64 hex digits and a newline, mode 0600, and
    return it.  An existing file is an error unless ``force`` (then it is replaced)."""
    secret = secrets.token_bytes(KEY_BYTES)
    target = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp") if force else target
    try:
        fd = os.open(tmp, flags, 0o600)
    except FileExistsError:
        raise SigningKeyError(path, "exists already (give --force to replace it)") from None
    except OSError as error:
        raise SigningKeyError(path, f"cannot be written ({os.strerror(error.errno) if error.errno else error})") from None
    try:
        os.fchmod(fd, 0o600)  # whatever the umask
        os.write(fd, (secret.hex() + "\n").encode("ascii"))
        os.fsync(fd)
    finally:
        os.close(fd)
    if force:
        os.replace(tmp, target)
    return SigningKey(secret, str(path))


def signing_timestamp(unix_s: float) -> int:
    """A MAVLink signing timestamp (10 us units since 2015-01-01 UTC) for UNIX time ``unix_s``."""
    return int((unix_s - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S)


def signature_reason(bad_data_reason: str) -> str | None:
    """``unsigned``, ``bad_signature`` or ``replay`` for a frame :class:`SigningMAVLink` refused
    (from its bad-data reason); None for any other bad data."""
    prefix = INVALID_SIGNATURE + ": "
    if bad_data_reason.startswith(prefix) and bad_data_reason[len(prefix):] in SIGNATURE_REASONS:
        return bad_data_reason[len(prefix):]
    return None


class SigningMAVLink(mavlink2.MAVLink):
    """pymavlink's MAVLink with signing on: it signs what it packs (as link ``link_id``) and
    decodes only frames signed with ``key`` and newer than the last of their stream.  A refused
    frame is bad data whose reason says why (:func:`signature_reason`)."""

    def __init__(self, key: SigningKey, link_id: int = 0, srcSystem: int = 0, srcComponent: int = 0,
                 wall_clock: Callable[[], float] = time.time) -> None:
        super().__init__(None, srcSystem=srcSystem, srcComponent=srcComponent)
        self.wall_clock = wall_clock
        self.signing.secret_key = key.secret
        self.signing.link_id = link_id
        self.signing.sign_outgoing = True
        self.signing.allow_unsigned_callback = None  # unsigned frames are refused
        self.signing.timestamp = signing_timestamp(wall_clock())
        # Tells a bad signature from a replay: the same check on a parser with no history.
        self._verifier = mavlink2.MAVLink(None)
        self._verifier.signing.secret_key = key.secret
        self._refusal = "unsigned"

    def stamp_now(self) -> None:
        """Before packing: the next timestamp is the wall clock's, or one more than the last."""
        self.signing.timestamp = max(self.signing.timestamp, signing_timestamp(self.wall_clock()))

    def decode(self, msgbuf: bytearray):
        self._refusal = "unsigned"  # unless check_signature says otherwise
        try:
            return super().decode(msgbuf)
        except mavlink2.MAVError as error:
            if error.message == INVALID_SIGNATURE:
                raise mavlink2.MAVError(f"{INVALID_SIGNATURE}: {self._refusal}") from None
            raise

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        streams = self.signing.stream_timestamps
        stream = (msgbuf[-13], srcSystem, srcComponent)
        previous = streams.get(stream)
        if super().check_signature(msgbuf, srcSystem, srcComponent):
            return True
        if previous is None:  # a forged frame must not move the stream's timestamp
            streams.pop(stream, None)
        else:
            streams[stream] = previous
        self._verifier.signing.stream_timestamps.clear()
        self._verifier.signing.timestamp = 0
        genuine = self._verifier.check_signature(msgbuf, srcSystem, srcComponent)
        self._refusal = "replay" if genuine else "bad_signature"
        return False
