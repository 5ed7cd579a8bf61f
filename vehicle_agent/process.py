"""What every swarmtrack process needs to run as a process: a stop flag set by SIGINT/SIGTERM,
logging to stderr, and a fine timer slack for on-time wake-ups.  (Installed by each program's ``main``, never at import.)"""

from __future__ import annotations

import logging
import signal
import sys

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
