"""Command line of the radio-network relay: ``swarmtrack relay`` and ``python -m sitl.relay_cli``.

Bad flags, connection strings or mission files print one line and exit with status 2 (the
conventions of ``vehicle_agent.command_line``, which ``sitl.cli`` re-exports).  This module imports
nothing from ``sitl.cli``, so ``sitl.cli`` and ``gcs.cli`` may import it at their top.

    python -m sitl.relay_cli --mission missions/paper/beacon-both.yaml --tap udpout:127.0.0.1:14700
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Sequence

from sitl.relay import DEFAULT_LISTEN, RelayComms, listen_endpoint, run_relay
from vehicle_agent import arguments
from vehicle_agent.command_line import add_clock_flags, add_rt_priority_flag, add_stats_file_flag, mission_clock, \
    run_program
from vehicle_agent.mission import load_mission
from vehicle_agent.process import StopFlag, configure_logging

DESCRIPTION = (
    "Play the radio network between vehicle agents: a UDP relay that learns each agent's address from "
    "its traffic (agents send to it with --swarm udpout:HOST:PORT), frames every datagram as MAVLink, and "
    "delivers each frame of a team vehicle (the mission's sysids; other systems' frames are counted, not carried) as its original bytes to every other agent after delay_s + U(0, jitter_s) mission "
    "seconds, or drops it with probability loss per receiver (the mission's comms section; flags override). "
    "Taps get an undelayed copy of every valid frame. Counters (per sysid, per message type) and the "
    "achieved delay error go to --stats-file about once a second and, as one JSON line, to stderr at exit "
    "(SIGINT/SIGTERM)."
)


def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1), got {text!r}")
    return value


def _seed(text: str) -> int:
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return int(text)


def add_relay_command(sub) -> None:
    """Add ``relay`` to a subparsers object."""
    relay = sub.add_parser("relay", help="the radio network: a delaying, lossy MAVLink-aware UDP relay",
                           description=DESCRIPTION)
    add_relay_arguments(relay)


def add_relay_arguments(parser: argparse.ArgumentParser) -> None:
    """The relay's flags (and the shared clock flags) on ``parser``; ``run`` is set to the command."""
    parser.add_argument("--listen", type=arguments.connection_of(listen_endpoint), default=DEFAULT_LISTEN, metavar="CONNECTION",
                        help="udpin:HOST:PORT the agents send to (default: %(default)s)")
    parser.add_argument("--mission", metavar="FILE", required=True,
                        help="mission file: comms.delay_s, comms.jitter_s, comms.loss and seed")
    parser.add_argument("--delay-s", type=arguments.non_negative, default=None,
                        help="delivery delay, mission seconds (default: the mission's comms.delay_s)")
    parser.add_argument("--jitter-s", type=arguments.non_negative, default=None,
                        help="extra uniform delay in [0, JITTER_S], mission seconds (default: comms.jitter_s)")
    parser.add_argument("--loss", type=_probability, default=None,
                        help="probability in [0, 1) that one copy to one receiver is lost (default: comms.loss)")
    parser.add_argument("--seed", type=_seed, default=None,
                        help="seed of the loss and jitter draws, stream default_rng([seed, 2]) "
                        "(default: the mission's seed)")
    parser.add_argument("--tap", action="append", type=arguments.connection, default=[], metavar="CONNECTION",
                        help="send an undelayed copy of every valid frame here (e.g. the logger's "
                        "udpout:127.0.0.1:14700); repeatable")
    add_stats_file_flag(parser)
    add_rt_priority_flag(parser, "deliveries")
    add_clock_flags(parser)
    parser.set_defaults(run=_cmd_relay)


def _cmd_relay(args: argparse.Namespace) -> int:
    clock = mission_clock(args)
    configure_logging(args.verbose)
    mission = load_mission(args.mission)
    comms = RelayComms.from_mission(mission, delay_s=args.delay_s, jitter_s=args.jitter_s, loss=args.loss,
                                    seed=args.seed)
    stop = StopFlag()
    stop.install()
    stats = run_relay(comms, clock, listen=args.listen, taps=args.tap,
                      stats_file=args.stats_file, duration_s=args.duration_s, stop=stop, rt_priority=args.rt_priority,
                      team_sysids=mission.vehicle_sysids)
    print(json.dumps(stats), file=sys.stderr, flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_program(argv, "python -m sitl.relay_cli", DESCRIPTION, add_relay_arguments)


if __name__ == "__main__":
    sys.exit(main())
