"""Command-line conventions shared by every swarmtrack program: one-line errors, the clock flags,
the real-time priority and stats-file flags, and how a command runs.

Conventions: a usage error, a bad connection string or a bad mission file is one line on
stderr (``prog: error: ...``) and exit status 2; Ctrl-C exits 130.  Clock flags are the same
in every process: ``--speedup``, ``--epoch`` (UNIX time of mission time 0) and ``--duration-s``.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Callable, Sequence
from dataclasses import dataclass

from vehicle_agent import arguments
from vehicle_agent.clock import MissionClock, wait_for_epoch
from vehicle_agent.conventions import EXIT_USAGE
from vehicle_agent.links import ConnectionStringError
from vehicle_agent.mission import MissionError
from vehicle_agent.process import StopFlag, enable_stack_dumps, set_realtime_priority


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (``prog: error: ...``), status 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


@dataclass(frozen=True)
class EpochFile:
    """``--epoch @FILE``: the epoch comes later, through FILE (``vehicle_agent.clock.wait_for_epoch``)."""

    path: str


def _epoch(text: str) -> float | EpochFile:
    if text.startswith("@") and len(text) > 1:
        return EpochFile(text[1:])
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected UNIX seconds or @FILE, got {text!r}") from None


def mission_clock(args: argparse.Namespace, wall: Callable[[], float] = time.time) -> MissionClock:
    """The mission clock of ``--epoch`` and ``--speedup`` on ``wall`` (UNIX s: the host's clock,
    or one corrected to a reference, ``vehicle_agent.clock.CorrectedWall``); with ``--epoch @FILE``
    this waits for the epoch (call it once the program's code is loaded, before it opens anything)."""
    epoch = args.epoch
    if isinstance(epoch, EpochFile):
        epoch = wait_for_epoch(epoch.path)
    return MissionClock(epoch, args.speedup, wall=wall)


def add_clock_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--speedup", type=arguments.positive, default=1.0,
                        help="mission time runs this many times faster than real time (default: %(default)s)")
    parser.add_argument("--epoch", type=_epoch, default=None, metavar="UNIX_S",
                        help="UNIX time of mission time 0, shared by every process of a mission (default: now); "
                        "@FILE: say ready (FILE.<pid>.ready) once loaded, then wait for FILE to hold it")
    parser.add_argument("--duration-s", type=arguments.positive, default=None,
                        help="stop at this mission time (default: run until SIGINT/SIGTERM)")
    parser.add_argument("-v", "--verbose", action="store_true", help="log start, events and counters to stderr")


def _rt_priority(text: str) -> int:
    if not text.isdigit() or not 0 <= int(text) <= 99:
        raise argparse.ArgumentTypeError(f"expected a priority 1-99 (0 = normal scheduling), got {text!r}")
    return int(text)


def add_rt_priority_flag(parser: argparse.ArgumentParser, what: str) -> None:
    """``--rt-priority PRIO``, the same in every process (``vehicle_agent.process.set_realtime_priority``)."""
    parser.add_argument("--rt-priority", type=_rt_priority, default=0, metavar="PRIO",
                        help=f"run under SCHED_FIFO at this priority (1-99) so a busy machine does not delay {what} "
                        "by milliseconds; needs root or CAP_SYS_NICE, falls back with a warning "
                        "(default: 0, normal scheduling)")


def add_stats_file_flag(parser: argparse.ArgumentParser) -> None:
    """``--stats-file PATH``, the same in every process (``vehicle_agent.process.StatsFile``)."""
    parser.add_argument("--stats-file", metavar="PATH", default=None,
                        help="rewrite this JSON file (atomically) about once a second and at exit with the "
                        "process's counters, what it received and dropped included (its 'input' entry)")


def run_command(args: argparse.Namespace, prog: str) -> int:
    """Run a parsed command with the project's error conventions (and its stacks on
    ``kill -USR1``, ``vehicle_agent.process.enable_stack_dumps``)."""
    enable_stack_dumps()
    try:
        return args.run(args)
    except (MissionError, ConnectionStringError, ValueError) as error:
        print(f"{prog}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


def run_program(argv: Sequence[str] | None, prog: str, description: str,
                add_arguments: Callable[[argparse.ArgumentParser], None],
                run: Callable[[argparse.Namespace], int] | None = None) -> int:
    """A program's whole ``main``: a :class:`OneLineParser` named ``prog``, its arguments
    (``add_arguments(parser)``; ``run``, if given, is what they run, else ``add_arguments`` set
    it), ``argv`` parsed (None: ``sys.argv``) and :func:`run_command`.  ``args.error_prog`` is
    ``prog``, for a command that prints its own one-line errors."""
    parser = OneLineParser(prog=prog, description=description)
    add_arguments(parser)
    parser.set_defaults(error_prog=parser.prog, **({} if run is None else {"run": run}))
    return run_command(parser.parse_args(argv), parser.prog)


def enter_loop(args: argparse.Namespace, who: str) -> StopFlag:
    """What a flight-side command does just before its loop: the real-time priority of its
    ``--rt-priority`` (if given; ``who`` names the process in the one-line warning when it is
    refused) and the stop flag that SIGINT/SIGTERM set, installed."""
    if getattr(args, "rt_priority", 0):
        set_realtime_priority(args.rt_priority, who)
    stop = StopFlag()
    stop.install()
    return stop
