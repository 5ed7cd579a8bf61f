"""What every swarmtrack process needs to run as a process: a stop flag set by SIGINT/SIGTERM,
logging to stderr, a fine timer slack for on-time wake-ups, its ``--stats-file``, and its stacks
on demand (``kill -USR1 PID`` prints where every thread of it is, to its stderr) (installed by
each program's ``main``, never at import)."""

from __future__ import annotations

import faulthandler
import json
import logging
import os
import signal
import sys
import threading
import time
from typing import Callable

#: --stats-file rewrite period (wall seconds).
STATS_PERIOD_S = 1.0

PR_SET_TIMERSLACK = 29  # prctl option (linux/prctl.h)


class StopFlag:
    """Set by SIGINT/SIGTERM once :meth:`install` has been called; loops check ``stopped``."""

    def __init__(self) -> None:
        self.stopped = False

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._stop)

    def _stop(self, signum, frame) -> None:
        self.stopped = True


#: ``kill -USR1 PID``: the process prints every thread's stack to its stderr and carries on.
STACKS_SIGNAL = signal.SIGUSR1


def enable_stack_dumps() -> None:
    """Print every thread's stack to stderr on ``STACKS_SIGNAL`` (Python's faulthandler, which
    works even when the process is stuck in a system call or holds a lock): what a hung
    process was doing, without a debugger.  Best effort (no-op where the signal is missing)."""
    try:
        faulthandler.register(STACKS_SIGNAL, file=sys.stderr, all_threads=True, chain=False)
    except (AttributeError, ValueError, RuntimeError, OSError):
        pass


def configure_logging(verbose: bool) -> None:
    """INFO to stderr with ``-v``, WARNING otherwise."""
    logging.basicConfig(stream=sys.stderr, level=logging.INFO if verbose else logging.WARNING,
                        format="%(asctime)s %(message)s")


def reduce_timer_slack() -> bool:
    """Ask Linux for 1 ns timer slack on this thread (default 50 us), so ``select`` wakes closer
    to its timeout.  Best effort: False where unavailable."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True).prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def set_realtime_priority(priority: int, who: str = "process") -> bool:
    """Run this thread under SCHED_FIFO at ``priority`` (1-99), so that a busy machine does not
    delay its wake-ups by milliseconds.  Needs root or CAP_SYS_NICE; False (and a warning) if
    refused or unavailable.  Our loops sleep between events (a spin lasts at most 1 ms before a
    scheduled transmission), so none hogs a core."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (AttributeError, OSError) as error:
        reason = os.strerror(error.errno) if isinstance(error, OSError) and error.errno else str(error)
        logging.getLogger("swarmtrack").warning("%s: cannot run at real-time priority %d (%s); normal scheduling",
                                                who, priority, reason)
        return False


def write_stats_file(path: str, stats: dict) -> None:
    """Replace ``path`` atomically with ``stats`` as one line of JSON (tmp file, then os.replace):
    a reader sees the old file or the new one, never half of one."""
    replace_file(path, json.dumps(stats) + "\n")


def replace_file(path: str | os.PathLike, text: str) -> None:
    """Replace ``path`` atomically with ``text`` (tmp file, then os.replace): a reader sees the
    old file or the new one, never half of one."""
    tmp = f"{os.fspath(path)}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


PR_SET_PDEATHSIG = 1  # prctl option (linux/prctl.h)


def die_with_parent(signum: int, parent_pid: int | None = None) -> Callable[[], None] | None:
    """A ``preexec_fn`` for a child process: the kernel sends it ``signum`` when the thread that
    started it dies (Linux's PR_SET_PDEATHSIG; elsewhere None: no such thing).  With
    ``parent_pid``, a child whose parent died before the call (nobody would tell it) exits at once
    with status 1.  prctl is looked up here, in the parent, not after the fork."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    prctl = ctypes.CDLL(None, use_errno=True).prctl

    def preexec() -> None:
        prctl(PR_SET_PDEATHSIG, int(signum), 0, 0, 0)
        if parent_pid is not None and os.getppid() != parent_pid:
            os._exit(1)

    return preexec


class StatsFile:
    """A process's ``--stats-file``: its counters as one JSON line, rewritten atomically about
    every ``period_s`` wall seconds while it runs (when the loop asks, :meth:`due`) and at exit.
    With no path it does nothing.  A failed first write is a usage error; a failed rewrite is
    logged, never fatal.

    Periodic rewrites (:meth:`write`) go to the disk from a background thread: renaming over a
    file makes ext4 write its data out first (``auto_da_alloc``), which took 15 ms a rewrite with
    40 processes of a mission doing it (cProfile of an agent, ``bench/realtime_scale.py
    --profile``), inside a loop with a 20 ms period.  The loop only serialises the counters; the
    newest snapshot not yet written replaces an older one.  :meth:`final_write` waits for the
    thread, then writes in the caller, so the file holds the final counters when the process
    exits.  (The thread inherits the process's SCHED_FIFO priority on purpose: at a lower one it
    could be preempted holding the interpreter lock that the control loop needs.)"""

    def __init__(self, path: str | os.PathLike | None, period_s: float = STATS_PERIOD_S,
                 timer: Callable[[], float] = time.monotonic, log: logging.Logger | None = None,
                 dumps: Callable[[dict], str] = json.dumps) -> None:
        self.path = path
        self.period_s = period_s
        self.timer = timer
        self.log = log or logging.getLogger("swarmtrack")
        self.dumps = dumps
        self._next_s = timer() + period_s
        self._pending: str | None = None
        self._closing = False
        self._wake = threading.Condition()
        self._thread: threading.Thread | None = None

    @property
    def next_s(self) -> float:
        """When the next periodic rewrite is due (on ``timer``)."""
        return self._next_s

    def first_write(self, stats: dict) -> None:
        """The write at start, in the caller: an unwritable path is a usage error
        (``MissionError``, exit 2)."""
        from vehicle_agent.mission import MissionError

        text = self._restart_period(stats)
        reason = None if text is None else self._replace(text)
        if reason is not None:
            raise MissionError("--stats-file", "", f"cannot write {self.path!r} ({reason})")

    def due(self) -> bool:
        """True when a periodic rewrite is due."""
        return self.path is not None and self.timer() >= self._next_s

    def write(self, stats: dict) -> None:
        """Rewrite the file soon, from the background thread (and restart the period); a failure
        is logged."""
        text = self._restart_period(stats)
        if text is None:
            return
        with self._wake:
            self._pending = text
            self._wake.notify()
        if self._thread is None:
            self._thread = threading.Thread(target=self._writer, name="stats-file", daemon=True)
            self._thread.start()

    def final_write(self, stats: dict) -> None:
        """The last rewrite, at exit: after any pending background one, in the caller."""
        if self._thread is not None:
            with self._wake:
                self._closing = True
                self._pending = None  # superseded by this one
                self._wake.notify()
            self._thread.join()
            self._thread = None
        text = self._restart_period(stats)
        if text is not None:
            self._replace_or_warn(text)

    def _writer(self) -> None:
        while True:
            with self._wake:
                while self._pending is None and not self._closing:
                    self._wake.wait()
                if self._closing:
                    return
                text, self._pending = self._pending, None
            self._replace_or_warn(text)

    def _restart_period(self, stats: dict) -> str | None:
        """Restart the period; ``stats`` as the file's text (None without a path)."""
        self._next_s = self.timer() + self.period_s
        return None if self.path is None else self.dumps(stats) + "\n"


    def _replace_or_warn(self, text: str) -> None:
        reason = self._replace(text)
        if reason is not None:
            self.log.warning("cannot write %s (%s)", self.path, reason)

    def _replace(self, text: str) -> str | None:
        """Replace the file with ``text``; why it failed, or None."""
        try:
            replace_file(self.path, text)
        except OSError as error:
            return os.strerror(error.errno) if error.errno else str(error)
        return None


class ProcessLoop:
    """What every long-running process does around its own loop, written once: the agent, the
    relay, the target emulator, the SITL vehicle and fleet, the logger and the autopilot tap.

    Use as a context manager::

        with ProcessLoop("sitl target", counters, clock=clock, stats_file=path, stop=stop,
                         duration_s=duration_s, close=close_links) as loop:
            while loop.running():
                ...                        # the process's own work
                loop.write_stats_if_due()
        return loop.final

    On entry: the first ``--stats-file`` write (an unwritable path is a usage error, and then
    ``close`` runs before the error goes on) and a fine timer slack (:func:`reduce_timer_slack`).
    :meth:`running` is False once ``stop`` is set (SIGINT/SIGTERM, :class:`StopFlag`) or mission
    time (``clock.now_s()``, s) reaches ``duration_s``.  On exit, however the loop ended (an
    exception included): ``close`` (the links, files, recordings: what the final counters
    count); the final counters (``final_counters``, default ``counters``); the final stats write;
    and the line ``"<who> stopped: <counters as JSON>"`` at INFO (``exit_line=False`` for a
    process that writes its own).  The final counters are :attr:`final`.

    The stop flag's signal handlers and the real-time priority are the command line's
    (``vehicle_agent.command_line.enter_loop``), so that a loop run from a test or a bench
    installs nothing."""

    def __init__(self, who: str, counters: Callable[[], dict], *, clock, stats_file: str | os.PathLike | None = None,
                 stop: StopFlag | None = None, duration_s: float | None = None,
                 close: Callable[[], object] | None = None, final_counters: Callable[[], dict] | None = None,
                 timer: Callable[[], float] = time.monotonic, log: logging.Logger | None = None,
                 dumps: Callable[[dict], str] = json.dumps, exit_line: bool = True) -> None:
        self.who = who
        self.counters = counters
        self.clock = clock
        self.stop = stop if stop is not None else StopFlag()
        self.duration_s = duration_s
        self.log = log or logging.getLogger("swarmtrack")
        self.stats = StatsFile(stats_file, timer=timer, log=self.log, dumps=dumps)
        self.final: dict | None = None
        self._close = close
        self._final_counters = final_counters or counters
        self._exit_line = exit_line

    def __enter__(self) -> ProcessLoop:
        try:
            self.stats.first_write(self.counters())
        except BaseException:
            if self._close is not None:
                self._close()
            raise
        reduce_timer_slack()
        return self

    def running(self) -> bool:
        """False once stopped or past ``duration_s`` of mission time."""
        return not self.stop.stopped and (self.duration_s is None or self.clock.now_s() < self.duration_s)

    def write_stats(self) -> None:
        """Rewrite the stats file now (from the background writer; :meth:`StatsFile.write`)."""
        self.stats.write(self.counters())

    def write_stats_if_due(self) -> None:
        """Rewrite the stats file if its period has passed."""
        if self.stats.due():
            self.stats.write(self.counters())

    def __exit__(self, *exc_info) -> bool:
        try:
            if self._close is not None:
                self._close()
        finally:
            self.final = self._final_counters()
            self.stats.final_write(self.final)
            if self._exit_line:
                self.log.info("%s stopped: %s", self.who, json.dumps(self.final))
        return False
