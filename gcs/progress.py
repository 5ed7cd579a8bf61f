"""Progress of one long piece of work (a simulation phase, a sweep, a mission) on stderr.

On a terminal it is tqdm's bar, redrawn in place.  Anywhere else (CI, ``| tee``, a file) a
redraw per update would fill the log with copies of the bar, so it prints a plain line
instead, at most one each time the work crosses another tenth of its total or
:data:`LINE_EVERY_S` of wall time pass since the last line, whichever comes first, and a last
line at :meth:`Progress.close` for where the work stopped::

    mission default-beacon: mission time 45.0 / 150.0 s (30 %), 16 s wall
"""

from __future__ import annotations

import math
import sys
import time
from types import TracebackType
from typing import Callable, TextIO

#: Wall seconds after which a log (non-terminal) gets a line even if no tenth was crossed.
LINE_EVERY_S = 10.0
#: A log gets a line each time the work crosses another this fraction of its total.
LINE_EVERY_FRACTION = 0.1
#: A changed status (:meth:`Progress.set_status`) gets a log line at most this often (wall s).
STATUS_LINE_EVERY_S = 5.0


class Progress:
    """Work done out of ``total`` (in ``unit``), shown on ``stream`` (default: stderr).

    ``label`` names the work ("sweep", "mission default-beacon"); ``quantity``, if given, names
    what is counted ("mission time"); ``decimals`` is how the counts are printed in log lines.
    ``terminal``: draw tqdm's bar (default: whether ``stream`` is a terminal).  ``clock``: wall
    seconds, for the log lines' pacing and their "s wall" figure.  Nothing is shown when
    ``enabled`` is False.  Use it as a context manager, or call :meth:`close`.
    """

    def __init__(self, total: float, label: str, unit: str, *, quantity: str | None = None, decimals: int = 0,
                 enabled: bool = True, stream: TextIO | None = None, terminal: bool | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.total = total
        self.label = label
        self.unit = unit
        self.quantity = quantity
        self.decimals = decimals
        self.enabled = enabled
        self.stream = sys.stderr if stream is None else stream
        self.terminal = _is_terminal(self.stream) if terminal is None else terminal
        self.clock = clock
        self.done: float = 0
        self._started_s = clock()
        self._last_line_s = self._started_s
        self._last_line_done: float | None = None
        self._closed = False
        self.status = ""
        self._status_line_s = -math.inf
        self._status_logged = ""
        self._bar = self._make_bar() if enabled and self.terminal else None

    def _make_bar(self):
        from tqdm import tqdm

        class Bar(tqdm):
            monitor_interval = 0  # no monitor thread: the mission runner forks children while a bar runs

        desc = f"{self.label} ({self.quantity})" if self.quantity else self.label
        counts = f"{{n:.{self.decimals}f}}/{{total:.{self.decimals}f}}"
        return Bar(total=self.total, desc=desc, unit=self.unit, file=self.stream, dynamic_ncols=True, mininterval=0.5,
                   bar_format="{l_bar}{bar}| " + counts + " {unit} [{elapsed}<{remaining}]")

    def update(self, amount: float) -> None:
        """``amount`` more work done."""
        self.set(self.done + amount)

    def set(self, done: float) -> None:
        """``done`` work done so far (it may go back: a mission clock is whatever it reads)."""
        if self._closed:
            return
        self.done = done
        if self._bar is not None:
            self._bar.update(self.done - self._bar.n)  # tqdm redraws at most every mininterval
            return
        if not self.enabled:
            return
        now_s = self.clock()
        if (now_s - self._last_line_s >= LINE_EVERY_S
                or self._tenth(self.done) > self._tenth(self._last_line_done or 0.0)):
            self._line(now_s)

    def set_status(self, text: str) -> None:
        """What the work is doing besides its count ("start-up: 2 flying, 1 climbing"; "" for
        nothing): after the bar on a terminal; in a log, a line when it changed, at most every
        :data:`STATUS_LINE_EVERY_S`."""
        if self._closed or text == self.status:
            return
        self.status = text
        if self._bar is not None:
            self._bar.set_postfix_str(text, refresh=False)
            return
        now_s = self.clock()
        if self.enabled and text and text != self._status_logged and now_s - self._status_line_s >= STATUS_LINE_EVERY_S:
            print(f"{self.label}: {text}, {now_s - self._started_s:.0f} s wall", file=self.stream, flush=True)
            self._status_line_s, self._status_logged = now_s, text

    def close(self) -> None:
        """The work ended (done or not): a terminal keeps the bar; a log gets its last line."""
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.close()
        elif self.enabled and self.done != self._last_line_done:
            self._line(self.clock())

    def _tenth(self, done: float) -> int:
        """How many tenths (:data:`LINE_EVERY_FRACTION`) of the total ``done`` has crossed."""
        if self.total <= 0:
            return 0
        return math.floor(done / self.total / LINE_EVERY_FRACTION + 1e-9)

    def _line(self, now_s: float) -> None:
        what = f"{self.quantity} " if self.quantity else ""
        percent = 100.0 * self.done / self.total if self.total > 0 else 100.0
        print(f"{self.label}: {what}{self.done:.{self.decimals}f} / {self.total:.{self.decimals}f} {self.unit} "
              f"({percent:.0f} %), {now_s - self._started_s:.0f} s wall", file=self.stream, flush=True)
        self._last_line_s = now_s
        self._last_line_done = self.done

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: TracebackType | None) -> None:
        self.close()


def _is_terminal(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or closed
        return False
