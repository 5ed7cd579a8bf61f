"""Command line of the SITL processes: ``swarmtrack sitl vehicle|fleet|target`` and ``python -m sitl``.

Bad flags, connection strings or mission files print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
from typing import Sequence

from sitl.kinematic_autopilot import VehicleConfig
from sitl.vehicle_process import SITL_ALTITUDE_STEP_M, SITL_BASE_ALTITUDE_M
from vehicle_agent import arguments
from vehicle_agent.command_line import (
    OneLineParser,
    add_clock_flags,
    add_rt_priority_flag,
    add_stats_file_flag,
    enter_loop,
    mission_clock,
    run_program,
)
from vehicle_agent.mission import MissionError, load_mission


def _add_airframe_flags(parser: argparse.ArgumentParser) -> None:
    """The flags of the emulated autopilot itself, for ``vehicle`` and ``fleet`` alike."""
    parser.add_argument("--turn-max-rad-s", type=arguments.positive, default=3.0, help="turn-rate limit (default: 3.0)")
    parser.add_argument("--setpoint-timeout-s", type=arguments.positive, default=3.0,
                        help="setpoint silence before falling back to loiter (default: 3.0)")
    parser.add_argument("--rate-hz", type=float, default=100.0, help="physics rate, Hz of mission time (>= 100)")


def add_sitl_commands(sub) -> None:
    """Add ``vehicle``, ``fleet`` and ``target`` to a subparsers object."""
    vehicle = sub.add_parser(
        "vehicle", help="one simulated aircraft (kinematic autopilot emulator speaking MAVLink 2)",
        description="One simulated constant-speed aircraft: unicycle with a first-order steering lag, "
        "stepped at 100 Hz of mission time, speaking MAVLink 2 like a PX4 autopilot (HEARTBEAT, SYS_STATUS, "
        "SYSTEM_TIME, ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT; commands, parameters, "
        "SET_POSITION_TARGET_LOCAL_NED yaw-rate and SET_ATTITUDE_TARGET bank setpoints). Speed is constant: "
        "setpoints steer, they never change speed. By default vehicle k sends to udpout:127.0.0.1:14540+k-1 "
        "(its agent or MAVSDK) and udpout:127.0.0.1:14550 (a ground station), as PX4 SITL instances do.",
    )
    vehicle.add_argument("--sysid", type=arguments.sysid, default=None, help="MAVLink system id (default: --vehicle, or 1)")
    vehicle.add_argument("--out", action="append", type=arguments.connection, metavar="CONNECTION",
                         help="where to send telemetry and accept commands from; repeatable "
                         "(default: udpout:127.0.0.1:14540+sysid-1 and udpout:127.0.0.1:14550)")
    vehicle.add_argument("--mission", metavar="FILE", help="take speed, lag, home and start from a mission file")
    vehicle.add_argument("--vehicle", type=int, default=None, metavar="K",
                         help="with --mission: which vehicle of the mission this is (1-based)")
    vehicle.add_argument("--speed-m-s", type=arguments.positive, default=None, help="airspeed (default: mission, or 1.0)")
    vehicle.add_argument("--tau-s", type=arguments.non_negative, default=None, help="steering lag (default: mission, or 0)")
    vehicle.add_argument("--home", type=arguments.floats(2, "LAT,LON in degrees"), default=None, metavar="LAT,LON",
                         help="mission-frame origin (default: mission, or 47.397742,8.545594)")
    vehicle.add_argument("--start", type=arguments.floats(3, "X,Y,HEADING (m, m, rad)"), default=None, metavar="X,Y,HEADING",
                         help="start in the mission frame: x east, y north (m), heading CCW from east (rad)")
    vehicle.add_argument("--alt-m", type=arguments.non_negative, default=50.0, help="flight altitude above home (default: 50)")
    _add_airframe_flags(vehicle)
    add_clock_flags(vehicle)
    add_stats_file_flag(vehicle)
    add_rt_priority_flag(vehicle, "its physics steps and telemetry")
    vehicle.set_defaults(run=_cmd_vehicle)

    fleet = sub.add_parser(
        "fleet", help="many simulated aircraft in one process, each on its own links and sysid",
        description="Fly vehicles of a mission as `sitl vehicle` does, all in this one process: each on its own "
        "links, sysid, MAVLink sessions and stats file (to every client the same aircraft as in a process of its "
        "own), sharing one wake-up. Vehicle k sends to its agent's port (--agent-ports, in order; default "
        "udpout:127.0.0.1:14540+k-1) and to every --out (default udpout:127.0.0.1:14550, a ground station).",
    )
    fleet.add_argument("--mission", metavar="FILE", required=True, help="mission file: speed, lag, home and starts")
    fleet.add_argument("--vehicles", type=_vehicle_range, default=None, metavar="K-L",
                       help="which vehicles of the mission (1-based, e.g. 1-40 or 3; default: all)")
    fleet.add_argument("--agent-ports", type=arguments.ports, default=None, metavar="P1,P2,...",
                       help="each vehicle's first link, udpout:127.0.0.1:P (one port per vehicle, in order)")
    fleet.add_argument("--out", action="append", type=arguments.connection, metavar="CONNECTION",
                       help="a link every vehicle also sends to; repeatable (default: udpout:127.0.0.1:14550)")
    fleet.add_argument("--alt-m", type=arguments.non_negative, default=SITL_BASE_ALTITUDE_M,
                       help="vehicle k flies at ALT + STEP k metres above home (default: %(default)s)")
    fleet.add_argument("--alt-step-m", type=arguments.non_negative, default=SITL_ALTITUDE_STEP_M,
                       help="(default: %(default)s)")
    _add_airframe_flags(fleet)
    fleet.add_argument("--stats-dir", metavar="DIR", default=None,
                       help="keep each vehicle's counters in DIR/vehicle<k>.json (as `sitl vehicle --stats-file`)")
    add_clock_flags(fleet)
    add_rt_priority_flag(fleet, "its physics steps and telemetry")
    fleet.set_defaults(run=_cmd_fleet)

    target = sub.add_parser(
        "target", help="the mission's ground target: FOLLOW_TARGET sensor feed and its position",
        description="Play the mission's ground target: FOLLOW_TARGET at the mission's sensor period to every "
        "--out (the agents' sensor connections) and GLOBAL_POSITION_INT under its own sysid for ground stations.",
    )
    target.add_argument("--mission", metavar="FILE", required=True, help="mission file (target and home)")
    target.add_argument("--out", action="append", type=arguments.connection, required=True, metavar="CONNECTION",
                        help="an agent's sensor connection; repeatable")
    target.add_argument("--sysid", type=arguments.sysid, default=200, help="the target's system id (default: %(default)s)")
    add_clock_flags(target)
    add_stats_file_flag(target)
    add_rt_priority_flag(target, "its sensor samples")
    target.set_defaults(run=_cmd_target)


def vehicle_config_from_args(args: argparse.Namespace) -> VehicleConfig:
    """Flags over mission over defaults."""
    config = VehicleConfig()
    if args.vehicle is not None and not args.mission:
        raise MissionError("--vehicle", "", "needs --mission FILE")
    if args.mission:
        mission = load_mission(args.mission)
        index = args.vehicle if args.vehicle is not None else (args.sysid or 1)
        if not 1 <= index <= mission.vehicle_count:
            raise MissionError("--vehicle", "", f"must be 1-{mission.vehicle_count} for {args.mission}, got {index}")
        if args.vehicle is not None and args.sysid is not None and args.sysid != args.vehicle:
            # Agents and the logger know vehicle k of a mission as sysid k: another sysid would
            # be another vehicle's (a clash) or nobody's.
            raise MissionError("--sysid", "", f"vehicle {args.vehicle} of {args.mission} is sysid {args.vehicle}, "
                               f"got --sysid {args.sysid}")
        positions, headings = mission.initial_states()
        config.sysid = index
        config.speed_m_s = mission.vehicles.speed_m_s
        config.tau_s = mission.vehicles.steering_tau_s
        config.home_lat_deg, config.home_lon_deg = mission.home.lat_deg, mission.home.lon_deg
        config.start_position_m = complex(positions[index - 1])
        config.start_heading_rad = float(headings[index - 1])
    if args.sysid is not None:
        config.sysid = args.sysid
    if args.speed_m_s is not None:
        config.speed_m_s = args.speed_m_s
    if args.tau_s is not None:
        config.tau_s = args.tau_s
    if args.home is not None:
        config.home_lat_deg, config.home_lon_deg = args.home
        if not (-90 <= args.home[0] <= 90 and -180 <= args.home[1] <= 180):
            raise MissionError("--home", "", f"latitude must be in [-90, 90] and longitude in [-180, 180], got {args.home}")
    if args.start is not None:
        config.start_position_m = complex(args.start[0], args.start[1])
        config.start_heading_rad = args.start[2]
    if not 100.0 <= args.rate_hz <= 1000.0:
        raise MissionError("--rate-hz", "", f"must be in [100, 1000], got {args.rate_hz:g}")
    config.physics_rate_hz = args.rate_hz
    config.altitude_m = args.alt_m
    config.max_turn_rate_rad_s = args.turn_max_rad_s
    config.setpoint_timeout_s = args.setpoint_timeout_s
    return config


def _cmd_vehicle(args: argparse.Namespace) -> int:
    from sitl.vehicle_process import default_outs, run_vehicle
    from vehicle_agent.process import configure_logging

    clock = mission_clock(args)
    configure_logging(args.verbose)
    config = vehicle_config_from_args(args)
    stop = enter_loop(args, f"sitl vehicle {config.sysid}")
    run_vehicle(config, args.out or default_outs(config.sysid), clock,
                duration_s=args.duration_s, stop=stop, stats_file=args.stats_file)
    return 0


def _vehicle_range(text: str) -> tuple[int, int]:
    """``K-L`` or ``K``: a range of vehicles, 1-based, inclusive."""
    first, sep, last = text.partition("-")
    try:
        low, high = int(first), int(last) if sep else int(first)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K-L or K (vehicle numbers), got {text!r}") from None
    if not 1 <= low <= high:
        raise argparse.ArgumentTypeError(f"expected 1 <= K <= L, got {text!r}")
    return low, high


def _cmd_fleet(args: argparse.Namespace) -> int:
    from sitl.vehicle_process import run_fleet
    from vehicle_agent.conventions import GCS_PORT, OFFBOARD_BASE_PORT
    from vehicle_agent.process import configure_logging

    clock = mission_clock(args)
    configure_logging(args.verbose)
    mission = load_mission(args.mission)
    low, high = args.vehicles or (1, mission.vehicle_count)
    if high > mission.vehicle_count:
        raise MissionError("--vehicles", "", f"must be within 1-{mission.vehicle_count} for {args.mission}, "
                           f"got {low}-{high}")
    numbers = list(range(low, high + 1))
    if args.agent_ports is not None and len(args.agent_ports) != len(numbers):
        raise MissionError("--agent-ports", "", f"one port per vehicle: {len(numbers)} vehicles, "
                           f"{len(args.agent_ports)} ports")
    ports = args.agent_ports or [OFFBOARD_BASE_PORT + k - 1 for k in numbers]
    shared = args.out or [f"udpout:127.0.0.1:{GCS_PORT}"]
    members = []
    for k, port in zip(numbers, ports):
        one = argparse.Namespace(**vars(args))
        one.vehicle, one.sysid, one.speed_m_s, one.tau_s, one.home, one.start = k, None, None, None, None, None
        one.alt_m = args.alt_m + args.alt_step_m * k
        stats = None if args.stats_dir is None else f"{args.stats_dir}/vehicle{k}.json"
        members.append((vehicle_config_from_args(one), [f"udpout:127.0.0.1:{port}", *shared], stats))
    stop = enter_loop(args, f"sitl fleet {low}-{high}")
    run_fleet(members, clock, duration_s=args.duration_s, stop=stop)
    return 0


def _cmd_target(args: argparse.Namespace) -> int:
    from sitl.target_emulator import run_target
    from vehicle_agent.process import configure_logging

    clock = mission_clock(args)
    configure_logging(args.verbose)
    mission = load_mission(args.mission)
    if args.sysid <= mission.vehicle_count:
        raise MissionError("--sysid", "", f"{args.sysid} is a vehicle's sysid in {args.mission} (vehicles are 1-"
                           f"{mission.vehicle_count}); the target needs its own")
    stop = enter_loop(args, "sitl target")
    run_target(mission, args.out, clock, sysid=args.sysid,
               duration_s=args.duration_s, stop=stop, stats_file=args.stats_file)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    def add_commands(parser: argparse.ArgumentParser) -> None:
        sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
        sub.required = True
        add_sitl_commands(sub)

    return run_program(argv, "python -m sitl", "swarmtrack SITL processes", add_commands)
