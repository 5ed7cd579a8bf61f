"""MAVLink telemetry logs (``.tlog``): the format MAVProxy, QGroundControl, MAVExplorer and
pymavlink's ``mavlogdump.py`` read and write.

On disk a tlog is a plain concatenation of records, with no file header::

    record = timestamp (8 bytes, big-endian uint64, UNIX microseconds) + one MAVLink frame

where the frame is the raw MAVLink 1 (``0xFE``) or MAVLink 2 (``0xFD``) packet exactly as it was
received (header, payload, CRC and, when signed, the 13-byte signature).  swarmtrack stamps each
frame with the *mission clock's* simulated UNIX time at reception (``epoch + mission time``), so
a faster-than-real-time mission plays back at its own pace in those tools and ``timestamp -
epoch`` is the mission time.

:class:`TlogWriter` appends records and flushes them to the operating system at least every
``flush_period_s`` (so a ``kill -9`` loses at most that much); timestamps it writes never go
backwards.  :func:`read_tlog` iterates the records back with pymavlink's MAVLink 2 parser
(``pymavlink.dialects.v20.common``: no ``mavutil``, no environment variables).  A file cut
mid-record (a killed writer) yields every complete record before the cut; undecodable bytes
are skipped, counted in :class:`TlogReadStats`, and never stop the reader.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Callable, Iterator

from pymavlink.dialects.v20 import common as mavlink2

TIMESTAMP = struct.Struct(">Q")
MAGIC_V1 = mavlink2.PROTOCOL_MARKER_V1  # 0xFE
MAGIC_V2 = mavlink2.PROTOCOL_MARKER_V2  # 0xFD
SIGNATURE_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN  # 13
#: While re-synchronising after bad bytes, a candidate record whose timestamp is further than
#: this from the last good one is taken for garbage (mavutil's tlog reader uses the same bound).
RESYNC_WINDOW_US = 3 * 24 * 3600 * 1_000_000
READ_BLOCK = 1 << 20


class TlogError(ValueError):
    """A tlog that cannot be opened or read; the message is one line naming the file."""


def frame_length(header: bytes | bytearray | memoryview) -> int | None:
    """Total length in bytes of the MAVLink frame starting at ``header[0]`` (needs 3 bytes),
    or None if ``header[0]`` is not a MAVLink magic byte."""
    magic = header[0]
    if magic == MAGIC_V2:
        return mavlink2.HEADER_LEN_V2 + header[1] + 2 + (SIGNATURE_LEN if header[2] & mavlink2.MAVLINK_IFLAG_SIGNED else 0)
    if magic == MAGIC_V1:
        return mavlink2.HEADER_LEN_V1 + header[1] + 2
    return None


def frame_source(frame: bytes | bytearray) -> tuple[int, int]:
    """``(sysid, compid)`` from a raw frame's header (works for message ids pymavlink does not
    know, whose decoded objects carry no source)."""
    if frame[0] == MAGIC_V2 and len(frame) >= 7:
        return frame[5], frame[6]
    if frame[0] == MAGIC_V1 and len(frame) >= 5:
        return frame[3], frame[4]
    return 0, 0


class TlogWriter:
    """Append ``timestamp + frame`` records to a tlog.

    ``path``: the file (created, or truncated unless ``append``).  ``flush_period_s``: the
    longest time (wall seconds, read from ``monotonic``) that written records stay in this
    process's buffer.  Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, path: str | Path, *, append: bool = False, flush_period_s: float = 1.0,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self.path = Path(path)
        self.flush_period_s = float(flush_period_s)
        self._monotonic = monotonic
        try:
            self._file: BinaryIO | None = open(self.path, "ab" if append else "wb")  # noqa: SIM115
        except OSError as error:
            raise TlogError(f"{self.path}: cannot open for writing ({error.strerror or error})") from None
        self.frames = 0
        self.bytes = 0
        self.last_timestamp_us = 0
        self._last_flush = monotonic()

    def write(self, timestamp_us: int, frame: bytes | bytearray) -> int:
        """Append one record; returns the timestamp written (``timestamp_us``, or the previous
        record's if the clock stepped backwards: a tlog's timestamps never decrease)."""
        if self._file is None:
            raise TlogError(f"{self.path}: writer is closed")
        stamp = max(int(timestamp_us), self.last_timestamp_us)
        record = TIMESTAMP.pack(stamp) + bytes(frame)
        self._file.write(record)
        self.frames += 1
        self.bytes += len(record)
        self.last_timestamp_us = stamp
        self.maybe_flush()
        return stamp

    def maybe_flush(self) -> None:
        """Flush if ``flush_period_s`` has passed since the last flush (call it from idle loops)."""
        if self._monotonic() - self._last_flush >= self.flush_period_s:
            self.flush()

    def flush(self) -> None:
        """Hand every buffered record to the operating system (it then survives a kill -9)."""
        if self._file is not None:
            self._file.flush()
        self._last_flush = self._monotonic()

    def close(self) -> None:
        if self._file is not None:
            self._file.flush()
            self._file.close()
            self._file = None

    @property
    def closed(self) -> bool:
        return self._file is None

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class TlogRecord:
    """One record: ``timestamp_us`` (UNIX µs as written), the decoded ``message`` (pymavlink;
    ``UNKNOWN_<id>`` for ids outside the common dialect) and the raw ``frame`` bytes."""

    timestamp_us: int
    message: object
    frame: bytes

    @property
    def timestamp_s(self) -> float:
        return self.timestamp_us / 1e6


@dataclass
class TlogReadStats:
    """What :func:`read_tlog` saw: good ``records``, ``bad_regions`` (runs of undecodable
    bytes skipped), ``bad_bytes`` in them, and ``truncated_bytes`` (an incomplete last record)."""

    records: int = 0
    bad_regions: int = 0
    bad_bytes: int = 0
    truncated_bytes: int = 0
    by_type: dict[str, int] = field(default_factory=dict)


class _Buffer:
    """A read-ahead window over a binary file."""

    def __init__(self, file: BinaryIO) -> None:
        self._file = file
        self.data = bytearray()
        self.start = 0  # file offset of data[0]
        self.eof = False

    def ensure(self, offset: int, count: int) -> bool:
        """Make bytes ``[offset, offset + count)`` (file offsets) available; False at EOF."""
        if offset - self.start > READ_BLOCK:  # drop consumed bytes now and then
            del self.data[: offset - self.start]
            self.start = offset
        while offset + count > self.start + len(self.data):
            if self.eof:
                return False
            block = self._file.read(max(READ_BLOCK, count))
            if not block:
                self.eof = True
                return False
            self.data += block
        return True

    def view(self, offset: int, count: int) -> bytes:
        i = offset - self.start
        return bytes(self.data[i:i + count])

    @property
    def end(self) -> int:
        return self.start + len(self.data)


def read_tlog(path: str | Path, stats: TlogReadStats | None = None) -> Iterator[TlogRecord]:
    """Iterate the records of a tlog in file order.

    Decoding uses pymavlink's MAVLink 2 parser (which also decodes MAVLink 1 frames) with CRC
    checks; a record that does not decode is skipped by scanning forward byte by byte for the
    next record that does (counted in ``stats.bad_regions``/``bad_bytes``).  An incomplete last
    record (``stats.truncated_bytes``) ends the iteration quietly.  Raises :class:`TlogError` if
    the file cannot be opened.
    """
    stats = stats if stats is not None else TlogReadStats()
    path = Path(path)
    try:
        file = open(path, "rb")  # noqa: SIM115
    except FileNotFoundError:
        raise TlogError(f"{path}: no such file") from None
    except OSError as error:
        raise TlogError(f"{path}: cannot be read ({error.strerror or error})") from None
    with file:
        yield from _records(_Buffer(file), stats)


def _records(buf: _Buffer, stats: TlogReadStats) -> Iterator[TlogRecord]:
    parser = mavlink2.MAVLink(None)
    offset = 0
    last_stamp: int | None = None
    bad_since: int | None = None  # start offset of the current run of bad bytes
    while True:
        if not buf.ensure(offset, TIMESTAMP.size + 3):
            if bad_since is None:
                stats.truncated_bytes = buf.end - offset
            break
        head = buf.view(offset, TIMESTAMP.size + 3)
        (stamp,) = TIMESTAMP.unpack_from(head)
        length = frame_length(head[TIMESTAMP.size:])
        message = None
        if length is not None:
            if not buf.ensure(offset, TIMESTAMP.size + length):
                if bad_since is None:
                    stats.truncated_bytes = buf.end - offset
                    break
                length = None  # a bogus length while re-synchronising: keep scanning
            else:
                frame = buf.view(offset + TIMESTAMP.size, length)
                message = _decode(parser, frame)
                if message is not None and bad_since is not None:
                    # While re-synchronising, trust only known messages with a plausible stamp.
                    plausible = last_stamp is None or abs(stamp - last_stamp) <= RESYNC_WINDOW_US
                    if not plausible or message.get_type().startswith("UNKNOWN_"):
                        message = None
        if message is None:
            if bad_since is None:
                bad_since = offset
                stats.bad_regions += 1
            offset += 1
            continue
        if bad_since is not None:
            stats.bad_bytes += offset - bad_since
            bad_since = None
        offset += TIMESTAMP.size + length
        last_stamp = stamp
        stats.records += 1
        name = message.get_type()
        stats.by_type[name] = stats.by_type.get(name, 0) + 1
        yield TlogRecord(timestamp_us=stamp, message=message, frame=frame)
    if bad_since is not None:
        stats.bad_bytes += buf.end - bad_since


def _decode(parser: mavlink2.MAVLink, frame: bytes):
    """One whole frame -> message, or None if it does not decode (bad CRC, length, flags)."""
    if frame[0] == MAGIC_V2 and frame[2] & ~mavlink2.MAVLINK_IFLAG_SIGNED:
        return None  # unknown incompatibility flags: not a frame we may interpret
    try:
        return parser.decode(bytearray(frame))
    except (mavlink2.MAVError, struct.error, IndexError, ValueError, TypeError):
        return None


def mission_time_s(timestamp_us: int, epoch_unix_s: float) -> float:
    """Mission time (s) of a tlog timestamp written on the mission clock.  The live logger and
    the replay both use this one expression, so they compute identical times."""
    return timestamp_us / 1e6 - epoch_unix_s
