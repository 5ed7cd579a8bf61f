"""``python -m gcs.autopilot_tap --from CONN --to CONN``: a real autopilot's telemetry for the
mission logger, as a ground station's telemetry link would hear it.

Our SITL vehicles send their truth to the logger themselves; a real autopilot (ArduPilot or PX4
SITL, or a vehicle's telemetry radio) talks to whoever connects to its ground-station port.  The
tap is that ground station: it connects to the autopilot's GCS port (``--from``; ArduPilot
SITL's SERIAL1, ``tcp:127.0.0.1:5762+10·I``; PX4's GCS link, ``udpout:127.0.0.1:18570+I``, which
answers the address it hears from), says who it is, asks for the telemetry the logger needs, and
forwards every MAVLink frame it decodes, byte for byte, to the logger (``--to``,
``udpout:127.0.0.1:LOG``), several frames to a datagram.

On the wire, towards the autopilot (sysid ``--sysid``, default 255, compid 190 =
MAV_COMP_ID_MISSIONPLANNER, as a ground station):

* ``HEARTBEAT`` (MAV_TYPE_GCS) once a second of wall time;
* ``COMMAND_LONG`` MAV_CMD_SET_MESSAGE_INTERVAL for ``GLOBAL_POSITION_INT`` and ``ATTITUDE`` at
  ``TRUTH_RATE_HZ``, ``SYSTEM_TIME`` at 1 Hz, at start and again every ``RATE_REQUEST_PERIOD_S``
  until positions come at least at half that rate (an autopilot that reboots forgets them).

It never commands the vehicle.  It forwards the messages of ``FORWARDED`` (what the recording
uses and what a ground station's log shows: state, position, attitude, setpoints, status, text),
unless ``--all``: PX4's GCS link alone streams about 280 frames a second, and three of them
starved a logger on a loaded machine (4 847 datagrams lost in its kernel queue).  Frames of
messages outside MAVLink's common dialect (ArduPilot's own, e.g. ``SIMSTATE``) cannot be checked
and are counted, not forwarded.  A TCP
link that drops is retried every second (``vehicle_agent.links``).  Counters (frames in and out,
datagrams out, positions per second) go to ``--stats-file``.
"""

from __future__ import annotations

import argparse
import logging
import select
import sys
import time
from typing import Sequence

from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent import arguments
from vehicle_agent.command_line import OneLineParser, add_clock_flags, add_stats_file_flag, enter_loop, mission_clock, \
    run_command
from vehicle_agent.links import MavlinkEncoder, input_summary, open_link, send_frames
from vehicle_agent.process import ProcessLoop, configure_logging
from vehicle_agent.conventions import GCS_COMPID, GCS_SYSID

log = logging.getLogger("swarmtrack.tap")

TRUTH_RATE_HZ = 10.0
#: Messages asked for, and their rate (Hz).
REQUESTED_RATES_HZ = {mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: TRUTH_RATE_HZ,
                      mavlink2.MAVLINK_MSG_ID_ATTITUDE: TRUTH_RATE_HZ,
                      mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0}
#: Forwarded to the logger (without --all).
FORWARDED = frozenset({"HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME", "STATUSTEXT", "COMMAND_ACK", "GPS_RAW_INT",
                       "GLOBAL_POSITION_INT", "ATTITUDE", "POSITION_TARGET_LOCAL_NED", "HOME_POSITION",
                       "GPS_GLOBAL_ORIGIN", "EXTENDED_SYS_STATE", "VFR_HUD"})
RATE_REQUEST_PERIOD_S = 5.0
HEARTBEAT_PERIOD_S = 1.0
IDLE_WAIT_S = 0.05


class Tap:
    """Forwards one autopilot's frames to the logger.  ``step(now_wall_s)`` does what is due."""

    def __init__(self, source: str, sink: str, sysid: int = GCS_SYSID, forward_all: bool = False) -> None:
        self.source = open_link(source)
        self.sink = open_link(sink)
        self.encoder = MavlinkEncoder(sysid, GCS_COMPID)
        self.autopilot_sysid: int | None = None
        self.frames_forwarded = 0
        self.frames_not_forwarded = 0
        self.forward_all = forward_all
        self.positions: list[float] = []  # wall times of the latest GLOBAL_POSITION_INTs (for the rate)
        self._next_heartbeat_s = 0.0
        self._next_request_s = 0.0

    def fileno(self) -> int:
        return self.source.fileno()

    def position_rate_hz(self, now_s: float) -> float:
        recent = [t for t in self.positions if t > now_s - RATE_REQUEST_PERIOD_S]
        self.positions = recent
        return len(recent) / RATE_REQUEST_PERIOD_S

    def step(self, now_s: float) -> None:
        frames = []
        for message in self.source.receive():
            if self.forward_all or message.get_type() in FORWARDED:
                frames.append(bytes(message.get_msgbuf()))
            else:
                self.frames_not_forwarded += 1
            if message.get_type() == "HEARTBEAT" and message.get_srcComponent() == 1 \
                    and message.autopilot != mavlink2.MAV_AUTOPILOT_INVALID:
                if self.autopilot_sysid != message.get_srcSystem():
                    log.info("tap: autopilot sysid %d heard", message.get_srcSystem())
                self.autopilot_sysid = message.get_srcSystem()
            elif message.get_type() == "GLOBAL_POSITION_INT":
                self.positions.append(now_s)
        if frames:
            send_frames(self.sink, frames)
            self.frames_forwarded += len(frames)
        if now_s >= self._next_heartbeat_s:
            self._send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID,
                                                          0, 0, mavlink2.MAV_STATE_ACTIVE, 3))
            self._next_heartbeat_s = now_s + HEARTBEAT_PERIOD_S
        if self.autopilot_sysid is not None and now_s >= self._next_request_s:
            if self.position_rate_hz(now_s) < 0.5 * TRUTH_RATE_HZ:
                for message_id, rate_hz in REQUESTED_RATES_HZ.items():
                    self._send(mavlink2.MAVLink_command_long_message(
                        self.autopilot_sysid, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, message_id,
                        1e6 / rate_hz, 0, 0, 0, 0, 0))
            self._next_request_s = now_s + RATE_REQUEST_PERIOD_S

    def _send(self, message) -> None:
        self.source.send_bytes(self.encoder.pack(message))

    def counters(self) -> dict:
        return {"autopilot_sysid": self.autopilot_sysid, "frames_forwarded": self.frames_forwarded,
                "frames_not_forwarded": self.frames_not_forwarded,
                "input": input_summary([self.source.stats]), "output": input_summary([self.sink.stats])}

    def close(self) -> None:
        self.source.close()
        self.sink.close()


def run_tap(args: argparse.Namespace) -> int:
    configure_logging(args.verbose)
    clock = mission_clock(args)
    stop = enter_loop(args, "tap")
    tap = Tap(args.source, args.sink, args.sysid, forward_all=args.all)
    with ProcessLoop("tap", tap.counters, clock=clock, stats_file=args.stats_file, stop=stop,
                     duration_s=args.duration_s, close=tap.close, log=log) as loop:
        log.info("tap: %s -> %s", args.source, args.sink)
        while loop.running():
            select.select([tap.fileno()], [], [], IDLE_WAIT_S)
            tap.step(time.monotonic())
            loop.write_stats_if_due()
    return 0


def build_parser(prog: str = "python -m gcs.autopilot_tap") -> argparse.ArgumentParser:
    parser = OneLineParser(prog=prog, description=__doc__.split("\n\n")[0].replace("``", ""))
    parser.add_argument("--from", dest="source", type=arguments.connection, required=True, metavar="CONN",
                        help="the autopilot's ground-station port (tcp:127.0.0.1:5762, udpout:127.0.0.1:18570)")
    parser.add_argument("--to", dest="sink", type=arguments.connection, required=True, metavar="CONN",
                        help="the logger (udpout:127.0.0.1:PORT)")
    parser.add_argument("--sysid", type=int, default=GCS_SYSID, help="our system id (default: %(default)s)")
    parser.add_argument("--all", action="store_true",
                        help="forward every frame, not only the state, position, attitude, setpoint and status messages")
    add_clock_flags(parser)
    add_stats_file_flag(parser)
    parser.set_defaults(run=run_tap)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    return run_command(parser.parse_args(argv), parser.prog)


if __name__ == "__main__":
    sys.exit(main())
