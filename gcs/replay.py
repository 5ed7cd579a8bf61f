"""``swarmtrack replay mission.tlog -o mission.rrd --mission FILE``: rebuild a rerun recording
(and the cost of eq. (29)) from a telemetry log.

Every record of the tlog is fed, in file order, to the same :class:`gcs.recording.MissionRecording`
the live logger uses, at mission time ``timestamp - epoch``.  A tlog written by ``swarmtrack
logger`` is stamped on the mission clock (``epoch + mission time``), so with the mission's epoch
the replay reproduces the live recording and its cost exactly.

The epoch: ``--epoch UNIX_S`` if given (the live run's ``epoch_unix_s``, which ``cost.json``
records).  Otherwise it is inferred from the target emulator, whose boot time is mission time:
its ``SYSTEM_TIME`` gives epoch = time_unix_usec - time_boot_ms directly (to the millisecond it
truncates to; the minimum over its first few is taken), however late the logger received it.
A tlog without the target's SYSTEM_TIME falls back on its ``FOLLOW_TARGET`` messages, whose
``timestamp`` is the mission time of the sample in milliseconds: epoch = min over them of
(record time - sample time), late by the soonest delivery latency (well under a millisecond of
wall time on one machine, times the speed-up, when the logger keeps up).  A tlog with neither
needs ``--epoch``.

The epoch also maps every source's ``SYSTEM_TIME`` onto mission time, so the recording stamps
truth with the time the source measured it (``gcs.recording``), not when the logger got it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

from gcs.logger_process import add_recording_flags, write_json_atomic
from gcs.recording import DEFAULT_COST_RATE_HZ, TARGET_SYSID, MissionRecording
from gcs.tlog import TlogError, TlogReadStats, frame_source, mission_time_s, read_tlog
from vehicle_agent.command_line import run_program
from vehicle_agent.conventions import EXIT_USAGE
from vehicle_agent.mission import Mission, load_mission


class ReplayError(ValueError):
    """A tlog that cannot be replayed; the message is one line naming the file."""


#: infer_epoch stops after this many SYSTEM_TIME messages from the target (each is exact to 1 ms).
EPOCH_SYSTEM_TIMES = 10


def infer_epoch_with_source(tlog_path: str | Path, target_sysid: int = TARGET_SYSID) -> tuple[float, str]:
    """The mission epoch (UNIX s) of a tlog stamped on the mission clock and where it came from
    (``"SYSTEM_TIME"`` or ``"FOLLOW_TARGET"``; see the module docstring).  Raises
    :class:`ReplayError` if neither is there."""
    from_system_time: list[float] = []
    from_follow: float | None = None
    stats = TlogReadStats()
    for record in read_tlog(tlog_path, stats):
        message = record.message
        if message.get_srcSystem() != target_sysid:
            continue
        kind = message.get_type()
        if kind == "SYSTEM_TIME" and message.time_unix_usec > 0:
            from_system_time.append(message.time_unix_usec / 1e6 - message.time_boot_ms / 1000.0)
            if len(from_system_time) >= EPOCH_SYSTEM_TIMES:
                break
        elif kind == "FOLLOW_TARGET":
            estimate = record.timestamp_us / 1e6 - message.timestamp / 1000.0
            from_follow = estimate if from_follow is None else min(from_follow, estimate)
    if stats.records == 0:
        raise ReplayError(f"{tlog_path}: no MAVLink records (not a tlog?)")
    if from_system_time:
        return min(from_system_time), "SYSTEM_TIME"
    if from_follow is None:
        raise ReplayError(f"{tlog_path}: no SYSTEM_TIME or FOLLOW_TARGET from sysid {target_sysid} to infer the "
                          "epoch from; give --epoch UNIX_S")
    return from_follow, "FOLLOW_TARGET"


def infer_epoch(tlog_path: str | Path, target_sysid: int = TARGET_SYSID) -> float:
    """The mission epoch (UNIX s) of a tlog stamped on the mission clock, from the target's
    SYSTEM_TIME or else its FOLLOW_TARGET samples (see the module docstring).  Raises
    :class:`ReplayError` if none."""
    return infer_epoch_with_source(tlog_path, target_sysid)[0]


def replay(tlog_path: str | Path, rrd_path: str | Path, mission: Mission, *, epoch_unix_s: float | None = None,
           target_sysid: int = TARGET_SYSID, cost_rate_hz: float = DEFAULT_COST_RATE_HZ,
           vehicle_clocks: str = "mission") -> dict[str, Any]:
    """Write the recording of ``tlog_path`` to ``rrd_path``; returns the cost and counters (the
    keys of the live logger's ``cost.json``)."""
    tlog_path = Path(tlog_path)
    epoch_source = "--epoch"
    if epoch_unix_s is None:
        epoch_unix_s, epoch_source = infer_epoch_with_source(tlog_path, target_sysid)
    read_stats = TlogReadStats()
    try:
        recording = MissionRecording(mission, rrd_path, target_sysid=target_sysid, cost_rate_hz=cost_rate_hz,
                                     epoch_unix_s=epoch_unix_s, vehicle_clocks_on_mission_time=vehicle_clocks == "mission")
    except (OSError, RuntimeError, ValueError) as error:
        raise ReplayError(f"cannot record ({str(error).splitlines()[0]})") from None
    by_sysid: dict[str, int] = {}
    first_s = last_s = None
    try:
        for record in read_tlog(tlog_path, read_stats):
            t = mission_time_s(record.timestamp_us, epoch_unix_s)
            first_s = t if first_s is None else first_s
            last_s = t
            key = str(frame_source(record.frame)[0])
            by_sysid[key] = by_sysid.get(key, 0) + 1
            recording.handle(record.message, t)
    finally:
        summary = recording.close()
    if read_stats.records == 0:
        raise ReplayError(f"{tlog_path}: no MAVLink records (not a tlog?)")
    data: dict[str, Any] = summary.to_dict()
    data.update(
        tlog=str(tlog_path), rrd=str(rrd_path), mission=mission.source, mission_name=mission.name,
        vehicles=mission.vehicle_count, target_sysid=target_sysid, rho_t0_m=mission.cost.rho_t0_m,
        cost_rate_hz=cost_rate_hz, epoch_unix_s=epoch_unix_s, epoch_source=epoch_source,
        first_frame_mission_time_s=first_s, last_frame_mission_time_s=last_s,
        frames=read_stats.records, bad_frames=read_stats.bad_regions, bad_bytes=read_stats.bad_bytes,
        truncated_bytes=read_stats.truncated_bytes, by_type=dict(sorted(read_stats.by_type.items())),
        by_sysid=dict(sorted(by_sysid.items(), key=lambda kv: int(kv[0]))),
        separation=recording.separation.to_dict(),
    )
    return data


# ---------------------------------------------------------------------- command line


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("tlog", metavar="MISSION.tlog", help="a telemetry log (e.g. from swarmtrack logger)")
    parser.add_argument("-o", "--output", default=None, metavar="FILE.rrd",
                        help="the recording to write (default: the tlog's name with .rrd); an existing file is "
                             "kept unless --force (next to a mission's tlog is that mission's own recording)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing output file")
    parser.add_argument("--mission", required=True, metavar="FILE", help="the mission file the tlog was flown with")
    parser.add_argument("--epoch", type=float, default=None, metavar="UNIX_S",
                        help="UNIX time of mission time 0 (default: inferred from the target's SYSTEM_TIME or "
                             "FOLLOW_TARGET)")
    add_recording_flags(parser)
    parser.add_argument("--stats-file", default=None, metavar="FILE", help="also write the cost and counters as JSON")
    parser.add_argument("--json", action="store_true", help="print the cost and counters as JSON")


def _cmd_replay(args: argparse.Namespace) -> int:
    mission = load_mission(args.mission)
    tlog = Path(args.tlog)
    output = Path(args.output) if args.output else tlog.with_suffix(".rrd")
    try:
        if not tlog.is_file():
            raise ReplayError(f"{tlog}: no such file")
        if output.resolve() == tlog.resolve():
            raise ReplayError(f"{output}: would overwrite the tlog")
        if output.exists() and not args.force:
            raise ReplayError(f"{output}: exists (the mission's own recording?); give -o NEW.rrd, or --force")
        data = replay(tlog, output, mission, epoch_unix_s=args.epoch, target_sysid=args.target_sysid,
                      cost_rate_hz=args.cost_rate_hz, vehicle_clocks=args.vehicle_clocks)
    except (ReplayError, TlogError) as error:
        print(f"{args.error_prog}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    if args.stats_file:
        write_json_atomic(Path(args.stats_file), data)
    if args.json:
        print(json.dumps(data, indent=2, sort_keys=True))
    else:
        cost = (f"J = {data['J']:.4f} (centroid {data['J_centroid']:.4f} + vehicles {data['J_vehicles']:.4f}) over "
                f"{data['samples']} samples" if data["samples"] else "no cost (not every vehicle and the target seen)")
        print(f"{tlog}: {data['frames']} frames, mission time {data['first_frame_mission_time_s']:.2f} .. "
              f"{data['last_frame_mission_time_s']:.2f} s -> {output}; {cost}")
    return 0


DESCRIPTION = ("Rebuild a mission's rerun recording and its cost (29) from a telemetry log: every frame in order, at "
               "mission time = tlog timestamp - epoch.")


def main(argv: Sequence[str] | None = None, prog: str = "python -m gcs.replay") -> int:
    """``replay``'s command line; ``prog`` names it in usage and errors (``swarmtrack replay``)."""
    return run_program(argv, prog, DESCRIPTION, add_replay_arguments, _cmd_replay)


if __name__ == "__main__":
    sys.exit(main())
