"""``swarmtrack logger``: the mission logger process.

It listens on one UDP socket (``--listen``, default ``udpin:127.0.0.1:14700``) where everything
of a mission arrives as raw MAVLink 2 datagrams: the SITL vehicles' telemetry (sysid k, compid
1), the target emulator (sysid 200), the relay's undelayed tap of the agents' ``ODOMETRY`` and
the agents' ``NAMED_VALUE_FLOAT`` diagnostics (sysid k, compid 192).  It never sends anything.

Outputs, in ``--out DIR`` (default ``logs/<mission name>``):

* ``mission.tlog``: every valid frame, unchanged, each after an 8-byte big-endian timestamp in
  UNIX microseconds of the *mission clock* at reception (``epoch + mission time``; each datagram
  its own arrival: the kernel's receive stamp, SO_TIMESTAMPNS, on Linux, else the time it was
  read, all waiting datagrams being read before any is handled), so
  ``mavlogdump.py``, MAVExplorer and MAVProxy read it and ``timestamp - epoch`` is mission time
  (``gcs.tlog``).  Flushed at least every 0.5 s of wall time: a ``kill -9`` loses at most that.
* ``mission.rrd``: the rerun recording (``gcs.recording``: map, distances, running cost J(t) of
  eq. (29) from truth, turn rates, delays and neighbour ages, STATUSTEXT), with a default
  blueprint; ``swarmtrack view RUN`` opens it following the newest data (``rerun mission.rrd`` at its start).  Flushed about once a second; after a kill -9 it has
  no footer but rerun still reads it.  ``--spawn`` also opens a viewer on it live (the one that
  comes with rerun-sdk), ``--connect [URL]`` streams to a running one.
* ``cost.json`` (or ``--stats-file``): ``{"J", "J_centroid", "J_vehicles", "J_by_vehicle",
  "samples", "frames", "bad_frames", "kernel_drops", "by_type", "by_sysid", ...}`` (``kernel_drops``:
  datagrams the kernel dropped on the logger's full receive queue, SO_RXQ_OVFL), rewritten atomically (temporary
  file + ``os.replace``) about once a second and at exit (``"running": false`` then).

Undecodable bytes (bad CRC, bad prefix, truncated frames) are counted in ``bad_frames`` and
dropped; unknown message ids are valid frames (logged to the tlog, ignored by the recording).
SIGINT and SIGTERM stop it cleanly: what is already queued on its socket is still logged (for up
to ``DRAIN_BUDGET_S``: a logger that fell behind during the flight catches up), then the tlog,
the recording and the stats are flushed and closed.
Give it the mission's ``--epoch`` and ``--speedup``, as every other process of the mission.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import select
import socket
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from gcs.recording import DEFAULT_COST_RATE_HZ, DEFAULT_GRPC_URL, TARGET_SYSID, MissionRecording
from gcs.tlog import TlogError, TlogWriter, frame_source, mission_time_s
from vehicle_agent.command_line import add_clock_flags, enter_loop, mission_clock, run_program
from vehicle_agent.conventions import EXIT_USAGE
from vehicle_agent import arguments
from vehicle_agent.clock import MissionClock
from vehicle_agent.conventions import LOGGER_PORT
from vehicle_agent.links import ConnectionStringError, DatagramReader, Endpoint, FrameDecoder, UdpLink, open_link, \
    parse_connection
from vehicle_agent.mission import Mission, load_mission
from vehicle_agent.process import STATS_PERIOD_S, ProcessLoop, StopFlag, configure_logging, replace_file  # noqa: F401 (STATS_PERIOD_S: cost.json's period, for its readers)

DEFAULT_LISTEN = f"udpin:127.0.0.1:{LOGGER_PORT}"
TLOG_NAME = "mission.tlog"
RRD_NAME = "mission.rrd"
STATS_NAME = "cost.json"
TLOG_FLUSH_PERIOD_S = 0.5
IDLE_WAIT_S = 0.05
#: After a wake-up, wait this long (wall s) before reading, so that one read takes everything a
#: moment brings: each datagram keeps its own kernel arrival stamp, so a late read changes nothing
#: in the log, while a wake-up per datagram costs ~0.1 ms of CPU on these machines (a team of 20
#: sends ~260 datagrams a second).  At most this long behind a live viewer.
BATCH_WAIT_S = 0.03
#: On stop, datagrams already queued are still logged, for at most this long (wall s).
DRAIN_BUDGET_S = 60.0
#: Datagrams read (and stamped) at most per batch before they are handled.
MAX_BATCH = 2000
log = logging.getLogger("swarmtrack.gcs.logger")


class LoggerError(RuntimeError):
    """The logger cannot start (output folder, files); the message is one line."""


def _pretty_json(data: dict[str, Any]) -> str:
    """``cost.json``'s layout: indented, keys sorted (a file people read)."""
    return json.dumps(data, indent=2, sort_keys=True)


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` as JSON to ``path`` through a temporary file and ``os.replace``: readers
    see the old file or the new one, never half of one."""
    replace_file(path, _pretty_json(data) + "\n")


class StampedReader:
    """Reads every waiting datagram of a ``udpin`` link, each with its own arrival on the
    mission clock, and decodes it (counting into ``link.stats`` as ``link.receive()`` does).

    The arrival is the kernel's receive stamp where there is one (``vehicle_agent.links.
    DatagramReader``, on the mission clock at its speed-up), else the time of the read.  It reads
    through its own duplicate of the link's socket (the same socket, not a second one).
    """

    def __init__(self, link: UdpLink, clock: MissionClock, realtime: Callable[[], float] = time.time,
                 kernel_stamps: bool = True) -> None:
        self.link = link
        self.sock = socket.socket(fileno=os.dup(link.fileno()))
        self.sock.setblocking(False)
        self.decoder = FrameDecoder(keep_unknown_ids=True)  # unknown ids go to the tlog too
        # (the drop count, SO_RXQ_OVFL, is the link socket's own: set on it already, counted here)
        self.reader = DatagramReader(self.sock, clock.now_s, realtime, timer_rate=clock.speedup,
                                     kernel_stamps=kernel_stamps)

    @property
    def kernel_stamps(self) -> bool:
        return self.reader.kernel_stamps

    @property
    def stamped(self) -> int:
        """Datagrams whose arrival came from a kernel stamp."""
        return self.reader.stamped

    def read(self, limit: int = MAX_BATCH) -> list[tuple[float, list]]:
        """The waiting datagrams (at most ``limit``) as (arrival mission time s, messages)."""
        batch: list[tuple[float, list]] = []
        stats = self.link.stats
        reader = self.reader
        while len(batch) < limit:
            datagram = reader.read()
            if datagram is None:
                break
            data, _, arrival_s = datagram
            stats.kernel_drops = reader.kernel_drops  # datagrams the kernel dropped on our full queue so far
            messages = self.decoder.decode_datagram(data, stats)  # (counts the datagram too)
            if messages:
                batch.append((arrival_s, messages))
        return batch

    def close(self) -> None:
        self.sock.close()


class _Counters:
    def __init__(self) -> None:
        self.frames = 0
        self.recording_errors = 0
        self.by_type: dict[str, int] = {}
        self.by_sysid: dict[str, int] = {}

    def count(self, name: str, sysid: int) -> None:
        self.frames += 1
        self.by_type[name] = self.by_type.get(name, 0) + 1
        key = str(sysid)
        self.by_sysid[key] = self.by_sysid.get(key, 0) + 1


def run_logger(mission: Mission, listen: str, out_dir: str | Path, clock: MissionClock, *,
               target_sysid: int = TARGET_SYSID, stats_file: str | Path | None = None,
               duration_s: float | None = None, stop: StopFlag | None = None, spawn: bool = False,
               connect_url: str | None = None, cost_rate_hz: float = DEFAULT_COST_RATE_HZ,
               monotonic: Callable[[], float] = time.monotonic, vehicle_clocks: str = "mission",
               swarm: str | None = None) -> dict[str, Any]:
    """Log until ``stop`` is set (or mission time passes ``duration_s``); returns the final stats.

    ``listen``: a ``udpin:`` connection string.  ``swarm``: a group link to record too (a team
    with no relay: ``udpbcast:``/``mcast:``, which the agents' broadcasts reach as they reach
    each other).  ``out_dir`` must exist.  ``clock``: the
    mission clock (its epoch stamps the tlog).  ``monotonic``: wall seconds for the flush and
    stats periods.
    """
    out = Path(out_dir)
    tlog_path, rrd_path = out / TLOG_NAME, out / RRD_NAME
    stats_path = Path(stats_file) if stats_file is not None else out / STATS_NAME
    for folder in {out, stats_path.parent}:
        if not folder.is_dir():
            raise LoggerError(f"{folder}: no such folder")
    link = open_link(listen)
    try:
        swarm_link = open_link(swarm) if swarm else None
    except ConnectionStringError:
        link.close()
        raise
    links = [link] if swarm_link is None else [link, swarm_link]
    try:
        tlog = TlogWriter(tlog_path, flush_period_s=TLOG_FLUSH_PERIOD_S, monotonic=monotonic)
    except TlogError as error:
        for each in links:
            each.close()
        raise LoggerError(str(error)) from None
    try:
        recording = MissionRecording(mission, rrd_path, target_sysid=target_sysid, cost_rate_hz=cost_rate_hz,
                                     epoch_unix_s=clock.epoch_unix_s, spawn=spawn, connect_url=connect_url,
                                     vehicle_clocks_on_mission_time=vehicle_clocks == "mission")
    except (OSError, RuntimeError, ValueError) as error:
        tlog.close()
        for each in links:
            each.close()
        raise LoggerError(f"cannot record ({str(error).splitlines()[0]})") from None
    for warning in recording.warnings:
        log.warning("logger: %s", warning)
    warned = len(recording.warnings)
    counters = _Counters()
    readers = [StampedReader(each, clock) for each in links]
    started_s = clock.now_s()

    def stats(running: bool) -> dict[str, Any]:
        data: dict[str, Any] = recording.summary().to_dict()
        data.update(
            running=running, mission=mission.source, mission_name=mission.name, vehicles=mission.vehicle_count,
            target_sysid=target_sysid, rho_t0_m=mission.cost.rho_t0_m, cost_rate_hz=cost_rate_hz,
            listen=str(link.endpoint), tlog=str(tlog_path), rrd=str(rrd_path),
            epoch_unix_s=clock.epoch_unix_s, speedup=clock.speedup,
            started_mission_time_s=round(started_s, 6), mission_time_s=round(clock.now_s(), 6),
            last_frame_mission_time_s=recording.last_time_s,
            frames=counters.frames, bad_frames=link.stats.bad_frames, datagrams=link.stats.datagrams_in,
            kernel_drops=sum(each.stats.kernel_drops for each in links),
            swarm=None if swarm_link is None else {"link": str(swarm_link.endpoint), **{
                name: getattr(swarm_link.stats, name) for name in ("datagrams_in", "bad_frames", "kernel_drops")}},
            recording_errors=counters.recording_errors,
            bytes=link.stats.bytes_in, tlog_bytes=tlog.bytes, kernel_stamped=sum(r.stamped for r in readers),
            by_type=dict(sorted(counters.by_type.items())), by_sysid=dict(sorted(counters.by_sysid.items(), key=lambda kv: int(kv[0]))),
            warnings=list(recording.warnings),
            separation=recording.separation.to_dict(),
        )
        return data

    log.info("logger: %s -> %s (%s, %s, %s); mission %s, %d vehicles, target sysid %d, speedup %g",
             link.endpoint, out, TLOG_NAME, RRD_NAME, stats_path.name, mission.name, mission.vehicle_count,
             target_sysid, clock.speedup)
    def take(batch: list[tuple[float, list]]) -> None:
        for arrival_s, messages in batch:
            stamp_us = int(round(clock.unix_time_s(arrival_s) * 1e6))
            for message in messages:
                frame = bytes(message.get_msgbuf())
                written_us = tlog.write(stamp_us, frame)
                counters.count(message.get_type(), frame_source(frame)[0])
                try:
                    recording.handle(message, mission_time_s(written_us, clock.epoch_unix_s))
                except Exception:  # noqa: BLE001 (the tlog is the record: keep logging it)
                    counters.recording_errors += 1
                    if counters.recording_errors == 1:
                        log.exception("logger: recording failed on %s (counted, logging goes on)",
                                      message.get_type())

    def close() -> None:
        try:
            tlog.close()
        finally:
            try:
                recording.close()
            finally:
                for each in (*readers, *links):
                    each.close()

    fds = [each.fileno() for each in links]
    with ProcessLoop("logger", lambda: stats(True), clock=clock, stats_file=stats_path, stop=stop,
                     duration_s=duration_s, close=close, final_counters=lambda: stats(False), timer=monotonic,
                     log=log, dumps=_pretty_json, exit_line=False) as loop:
        while loop.running():
            if select.select(fds, [], [], IDLE_WAIT_S)[0]:
                time.sleep(BATCH_WAIT_S)
            for each in readers:
                take(each.read())
            tlog.maybe_flush()
            if loop.stats.due():
                recording.flush()  # to the file itself: rerun's file sink buffers until told
                loop.write_stats()
        # What arrived before the stop is part of the mission: a logger short of CPU during the
        # flight (normal scheduling, under the others' SCHED_FIFO) is behind, not done.
        drain_until = monotonic() + DRAIN_BUDGET_S
        for each in readers:
            while monotonic() < drain_until and (batch := each.read()):
                take(batch)
    final = loop.final
    for warning in recording.warnings[warned:]:
        log.warning("logger: %s", warning)
    for gap in final["gaps"]:
        log.warning("logger: %s", gap)
    if final["kernel_drops"]:
        log.warning("logger: %d datagrams lost in the kernel (the logger fell behind): the recording has gaps",
                    final["kernel_drops"])
    log.info("logger stopped: %d frames (%d bad), J = %s over %d samples", final["frames"], final["bad_frames"],
             final["J"], final["samples"])
    return final


# ---------------------------------------------------------------------- command line


def _listen_endpoint(text: str) -> Endpoint:
    """``--listen``: a ``udpin`` connection string."""
    endpoint = parse_connection(text)
    if endpoint.kind != "udpin":
        raise ConnectionStringError(f"the logger listens: expected udpin:HOST:PORT, got {text!r}")
    return endpoint


def _group_endpoint(text: str) -> Endpoint:
    """``--swarm``: a group connection string (``vehicle_agent.links.group``)."""
    endpoint = parse_connection(text)
    if endpoint.kind not in ("udpbcast", "mcast"):
        raise ConnectionStringError(f"the logger hears a group swarm link: expected udpbcast: or mcast:, got {text!r}")
    return endpoint


def viewer_url(text: str) -> str:
    """A rerun viewer address: a full ``rerun+http://HOST:PORT/proxy`` URL, or ``HOST:PORT``."""
    if "://" in text:
        if not text.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise argparse.ArgumentTypeError(f"expected rerun+http://HOST:PORT/proxy or HOST:PORT, got {text!r}")
        return text
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected rerun+http://HOST:PORT/proxy or HOST:PORT, got {text!r}")
    return f"rerun+http://{host or '127.0.0.1'}:{port}/proxy"


def add_recording_flags(parser: argparse.ArgumentParser) -> None:
    """How a recording reads a mission's traffic, the same for the live logger and ``replay``:
    ``--target-sysid``, ``--cost-rate-hz``, ``--vehicle-clocks``."""
    parser.add_argument("--target-sysid", type=arguments.sysid, default=TARGET_SYSID,
                        help="the target emulator's system id (default: %(default)s)")
    parser.add_argument("--cost-rate-hz", type=arguments.positive, default=DEFAULT_COST_RATE_HZ,
                        help="cost samples per second of mission time (default: %(default)s)")
    parser.add_argument("--vehicle-clocks", choices=("mission", "arrival"), default="mission",
                        help="mission: the vehicles' SYSTEM_TIME is the mission clock (our SITL, the default); "
                        "arrival: real autopilots, whose UTC is their GPS's: their truth is stamped at reception")


def add_logger_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", type=arguments.connection_of(_listen_endpoint), default=DEFAULT_LISTEN, metavar="CONNECTION",
                        help="where the mission's MAVLink arrives (default: %(default)s)")
    parser.add_argument("--swarm", type=arguments.connection_of(_group_endpoint), default=None, metavar="CONNECTION",
                        help="also record this group swarm link (a team with no relay: udpbcast:ADDRESS:PORT "
                        "or mcast:GROUP:PORT)")
    parser.add_argument("--mission", required=True, metavar="FILE",
                        help="mission file: home, team size, rho_t0 and duration of the cost")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="output folder, created if needed (default: logs/<mission name>)")
    parser.add_argument("--stats-file", default=None, metavar="FILE",
                        help="where to keep the running cost and counters (default: DIR/cost.json)")
    add_recording_flags(parser)
    parser.add_argument("--spawn", action="store_true", help="also open a rerun viewer on the live recording")
    parser.add_argument("--connect", nargs="?", const=DEFAULT_GRPC_URL, default=None, type=viewer_url, metavar="URL",
                        help=f"also stream to a running rerun viewer (default URL: {DEFAULT_GRPC_URL})")
    add_clock_flags(parser)


def _cmd_logger(args: argparse.Namespace) -> int:
    clock = mission_clock(args)
    configure_logging(args.verbose)
    mission = load_mission(args.mission)
    out = Path(args.out) if args.out else Path("logs") / mission.name
    try:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise LoggerError(f"{out}: cannot create the output folder ({error.strerror or error})") from None
        stop = enter_loop(args, "logger")
        run_logger(mission, args.listen, out, clock, target_sysid=args.target_sysid,
                   stats_file=args.stats_file, duration_s=args.duration_s, stop=stop, spawn=args.spawn,
                   connect_url=args.connect, cost_rate_hz=args.cost_rate_hz, vehicle_clocks=args.vehicle_clocks,
                   swarm=args.swarm)
    except (LoggerError, TlogError) as error:
        print(f"{args.error_prog}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    return 0


DESCRIPTION = ("Log a mission: listen for its MAVLink (SITL vehicles, target emulator, the relay's tap of the "
               "agents' traffic) and write mission.tlog (every frame, mission-clock timestamps), mission.rrd (rerun "
               "recording: map, distances, running cost J(t) of eq. (29), turn rates, delays) and cost.json.")


def main(argv: Sequence[str] | None = None, prog: str = "python -m gcs.logger_process") -> int:
    """The logger's command line; ``prog`` names it in usage and errors (``swarmtrack logger``)."""
    return run_program(argv, prog, DESCRIPTION, add_logger_arguments, _cmd_logger)


if __name__ == "__main__":
    sys.exit(main())
