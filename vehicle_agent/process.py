"""What every swarmtrack process needs to run as a process: a stop flag set by SIGINT/SIGTERM
and logging to stderr.  (Installed by each program's ``main``, never at import.)"""

from __future__ import annotations

import logging
import signal
import sys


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
