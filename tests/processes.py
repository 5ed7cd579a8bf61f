"""Helpers for tests that start real child processes: start, and always stop by pid."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


class ChildProcesses:
    """Starts ``python -m MODULE ARGS`` children; :meth:`stop_all` terminates each by pid
    (SIGTERM, then SIGKILL after a grace period) and is safe to call twice."""

    def __init__(self) -> None:
        self.children: list[subprocess.Popen] = []

    def start(self, module: str, *args: str, env: dict | None = None) -> subprocess.Popen:
        child = subprocess.Popen(
            [sys.executable, "-m", module, *args], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True, env={**os.environ, **(env or {})},
        )
        self.children.append(child)
        return child

    def stop(self, child: subprocess.Popen, grace_s: float = 5.0) -> tuple[str, str]:
        if child.poll() is None:
            os.kill(child.pid, signal.SIGTERM)
        try:
            out, err = child.communicate(timeout=grace_s)
        except subprocess.TimeoutExpired:
            os.kill(child.pid, signal.SIGKILL)
            out, err = child.communicate()
        return out, err

    def stop_all(self) -> None:
        for child in self.children:
            self.stop(child)
        self.children.clear()
