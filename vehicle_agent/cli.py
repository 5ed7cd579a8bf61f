"""``swarmtrack agent`` (also ``python -m vehicle_agent``) and ``swarmtrack keygen``: their flags,
built on the conventions every program shares (``vehicle_agent.command_line``)."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Sequence

from vehicle_agent import arguments
from vehicle_agent.command_line import OneLineParser, add_clock_flags, add_rt_priority_flag, add_stats_file_flag, \
    enter_loop, mission_clock, run_command
from vehicle_agent.mission import MissionError
from vehicle_agent.profiles import PROFILES
from vehicle_agent.signing import SigningKey, load_signing_key, write_new_key


def add_agent_command(sub) -> None:
    agent = sub.add_parser(
        "agent", help="the vehicle agent: control law, neighbour table, MAVLink to its autopilot and peers",
        description="Run one vehicle's agent: wait for its autopilot, arm and enter the profile's guided/offboard "
        "mode, stream turn-rate setpoints at the mission's control rate, broadcast its state (ODOMETRY, or "
        "SWARM_STATE with comms.state_message: compact) every comms.period_s on the swarm link, and track the "
        "target from the FOLLOW_TARGET feed.",
    )
    agent.add_argument("--sysid", type=arguments.sysid, required=True, help="this vehicle's system id (1..N, its index in the mission)")
    agent.add_argument("--mission", required=True, metavar="FILE", help="mission file (law, gains, periods, initial states)")
    agent.add_argument("--autopilot", type=arguments.connection, required=True, metavar="CONNECTION",
                       help="the autopilot, e.g. udpin:127.0.0.1:14540 (SITL), /dev/ttyACM0,57600")
    agent.add_argument("--swarm", type=arguments.connection, required=True, metavar="CONNECTION",
                       help="the radio network, e.g. udpout:127.0.0.1:14600 (the relay)")
    agent.add_argument("--target", type=arguments.connection, required=True, metavar="CONNECTION",
                       help="the target sensor feed (FOLLOW_TARGET), e.g. udpin:127.0.0.1:14800")
    agent.add_argument("--log", type=arguments.connection, default=None, metavar="CONNECTION",
                       help="optional: the mission logger (NAMED_VALUE_FLOAT cmd_rate, msg_delay; DEBUG_FLOAT_ARRAY nbr_age)")
    agent.add_argument("--profile", default="kinematic", choices=list(PROFILES),
                       help="how to command the autopilot (default: %(default)s, our SITL; px4 is px4-copter); "
                       "docs/autopilots.md says what each start-up waits for")
    agent.add_argument("--retake-after-pilot", type=arguments.positive, default=None, metavar="SECONDS",
                       help="after a pilot or ground station took the vehicle out of its guided mode, take it back "
                       "once their mode has lasted this long (wall s; default: never, the pilot stays in charge "
                       "until they switch back to the guided mode)")
    add_on_stop_flags(agent)
    agent.add_argument("--no-soft-fence", action="store_true", help=argparse.SUPPRESS)  # (tests: the autopilot's own fence)
    agent.add_argument("--silence-timeout-s", type=arguments.positive, default=5.0,
                       help="drop a peer silent this long from the centroid (mission s, default: %(default)s)")
    agent.add_argument("--autopilot-timeout-s", type=arguments.positive, default=3.0,
                       help="no HEARTBEAT from the autopilot for this long (wall s) and the link is lost: setpoints "
                       "and broadcasts stop until it is back, then the start-up is redone (default: %(default)s)")
    agent.add_argument("--alt-m", type=arguments.non_negative, default=50.0, help="altitude reported in ODOMETRY (m)")
    agent.add_argument("--input-guard-ms", type=arguments.non_negative, default=1.0,
                       help="a message arriving this many ms of wall time after a control tick at t revises that "
                            "tick's command, so a message due at t is used at t (capped at a quarter of the control "
                            "period; default 1)")
    add_mission_clock_flag(agent)
    agent.add_argument("--test-clock-offset-s", type=float, default=0.0, help=argparse.SUPPRESS)  # (tests: a wrong host clock)
    add_signing_key_flag(agent)
    add_clock_flags(agent)
    add_stats_file_flag(agent)
    add_rt_priority_flag(agent, "its control ticks and broadcasts")
    agent.set_defaults(run=_cmd_agent)


def add_on_stop_flags(parser: argparse.ArgumentParser) -> None:
    """``--on-stop`` and ``--stop-timeout-s``: what an agent leaves its vehicle in when it stops
    (``vehicle_agent.safe_stop``), for ``agent`` and ``mission run`` alike."""
    from vehicle_agent.safe_stop import DEFAULT_STOP_ACTION, DEFAULT_STOP_TIMEOUT_WALL_S, STOP_ACTIONS

    parser.add_argument("--on-stop", choices=STOP_ACTIONS, default=DEFAULT_STOP_ACTION,
                        help="when the agent stops (Ctrl-C, SIGTERM, the mission's end), put the vehicle in this mode "
                        "of its autopilot and wait for its HEARTBEAT to show it: hold (LOITER / AUTO.LOITER where "
                        "it is: a team keeps its spacing and altitudes), rtl (every vehicle heads for home at "
                        "once), land (copters), none (leave the mode; the autopilot's failsafe decides). A vehicle "
                        "a pilot has taken is left alone (default: %(default)s)")
    parser.add_argument("--stop-timeout-s", type=arguments.positive, default=DEFAULT_STOP_TIMEOUT_WALL_S,
                        metavar="SECONDS", help="how long to wait for the autopilot to confirm that mode "
                        "(wall s, default: %(default)s)")


def add_mission_clock_flag(parser: argparse.ArgumentParser) -> None:
    """``--clock``: where agents take mission time from, for ``agent`` and ``mission run``."""
    parser.add_argument("--clock", choices=("autopilot", "host"), default=None,
                        help="mission time from the autopilot's clock (SYSTEM_TIME: GPS time on a real vehicle; our "
                        "SITL's mission clock), so that companions whose own clocks disagree still fly one mission "
                        "time, or from this host's clock as it is (NTP or chrony assumed) (default: autopilot for "
                        "the kinematic profile, host for the real autopilots, whose SITL UTC lags the host's)")


def add_signing_key_flag(parser: argparse.ArgumentParser) -> None:
    """``--signing-key FILE``, the same for the agent and the mission runner."""
    parser.add_argument("--signing-key", metavar="FILE", default=None,
                        help="MAVLink 2 signing on the swarm link with this key file (32 raw bytes or 64 hex digits, "
                        "mode 0600; make one with 'swarmtrack keygen FILE'); overrides the mission's "
                        "comms.signing_key_file (default: that, or unsigned)")


def signing_key_of(flag: str | None, mission) -> SigningKey | None:
    """The key to sign with: the ``--signing-key`` file, else the mission's
    ``comms.signing_key_file``, else None; loaded and checked (a one-line error if unusable)."""
    path = flag if flag is not None else mission.comms.signing_key_file
    return None if path is None else load_signing_key(path)


def add_keygen_command(sub) -> None:
    """``swarmtrack keygen FILE``: a fresh signing key."""
    keygen = sub.add_parser("keygen", help="write a fresh MAVLink 2 signing key file (mode 0600)",
                            description="Write a new random 32-byte MAVLink 2 signing key to FILE as 64 hex digits, "
                            "readable by its owner only (mode 0600), for comms.signing_key_file or --signing-key. "
                            "One key per mission or team; copy it to each companion computer with "
                            "'install -m 600', never over the radio. Prints the file and the key id (8 hex digits "
                            "of the key's SHA-256, to compare vehicles), never the key.")
    keygen.add_argument("file", metavar="FILE", help="the key file to create")
    keygen.add_argument("--force", action="store_true", help="replace FILE if it exists")
    keygen.set_defaults(run=_cmd_keygen)


def _cmd_keygen(args: argparse.Namespace) -> int:
    key = write_new_key(args.file, force=args.force)
    print(f"wrote a new signing key to {key.path} (mode 0600), key id {key.key_id}")
    return 0


def _cmd_agent(args: argparse.Namespace) -> int:
    from vehicle_agent.agent import AgentConfig, run_agent
    from vehicle_agent.clock import CorrectedWall
    from vehicle_agent.mission import load_mission
    from vehicle_agent.process import configure_logging
    from vehicle_agent.profiles import get_profile

    profile = get_profile(args.profile)
    source = args.clock or profile.mission_clock
    host = (lambda: time.time() + args.test_clock_offset_s) if args.test_clock_offset_s else time.time
    clock_sync = CorrectedWall(host) if source == "autopilot" else None
    clock = mission_clock(args, wall=clock_sync or host)  # (waits for the epoch first, with @FILE)
    configure_logging(args.verbose)
    mission = load_mission(args.mission)
    if args.sysid > mission.vehicle_count:
        raise MissionError("--sysid", "", f"{args.mission} has {mission.vehicle_count} vehicles, got sysid {args.sysid}")
    config = AgentConfig(sysid=args.sysid, mission=mission, profile=profile, autopilot=args.autopilot,
                         swarm=args.swarm, target=args.target, log_link=args.log,
                         silence_timeout_s=args.silence_timeout_s, altitude_m=args.alt_m,
                         autopilot_timeout_wall_s=args.autopilot_timeout_s,
                         input_guard_wall_s=args.input_guard_ms / 1e3,
                         signing_key=signing_key_of(args.signing_key, mission),
                         retake_after_pilot_s=args.retake_after_pilot, on_stop=args.on_stop,
                         stop_timeout_wall_s=args.stop_timeout_s, soft_fence=not args.no_soft_fence,
                         clock_source=source, host_clock_offset_s=args.test_clock_offset_s)
    if args.on_stop != "none" and args.on_stop not in config.profile.stop_modes:
        raise MissionError("--on-stop", "", f"{config.profile.name} has no {args.on_stop} mode; "
                           f"choose one of {', '.join([*config.profile.stop_modes, 'none'])}")
    stop = enter_loop(args, f"agent {args.sysid}")
    run_agent(config, clock, stop, duration_s=args.duration_s,
              stats_file=args.stats_file, clock_sync=clock_sync)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = OneLineParser(prog="python -m vehicle_agent", description="swarmtrack vehicle agent")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    add_agent_command(sub)
    args = parser.parse_args(["agent", *(argv if argv is not None else sys.argv[1:])])
    return run_command(args, "swarmtrack agent")
