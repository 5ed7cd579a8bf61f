"""``swarmtrack view RUN``: open a mission's recording in the rerun viewer, on the whole mission,
following the newest data.

Why a command and not only ``rerun mission.rrd``: up to rerun 0.45 the recording's blueprint
could ask for this itself (``TimePanel(play_state="following")``); rerun 0.46 dropped the time
panel's play state from blueprints, and a viewer opened on a file starts at its first time and
plays from there, with the trails still empty.  What 0.46 offers instead is its viewer-control
API (``rerun.Viewer``): this module starts the viewer that comes with the installed rerun-sdk
(the same version as the SDK that wrote the file, which rerun requires), opens the file, selects
the ``mission_time`` timeline and sets it *following*.  On a finished mission that is its end,
every trail and plot drawn; on a file that is still being written it keeps up with it.  The
blueprint still frames the map and puts the whole mission on the plots' time axes.

The viewer's own server listens on 127.0.0.1 only (``--bind``), on a free port.  Its log goes to
``viewer.log`` beside the recording.  ``--headless --screenshot FILE`` renders without a screen
(it needs a Vulkan driver; on a machine without a GPU, Mesa's lavapipe:
``apt-get install mesa-vulkan-drivers``), saves the picture and quits: that is how
``docs/viewer.png`` is made.  Otherwise the window stays open after this command exits.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from vehicle_agent.command_line import OneLineParser
from vehicle_agent.conventions import EXIT_USAGE

EXIT_VIEWER_FAILED = 1
TIMELINE = "mission_time"
DEFAULT_LOAD_TIMEOUT_S = 60.0
DEFAULT_HEADLESS_WINDOW = "1600x1000"
SCREENSHOT_MAX_SHOTS = 12


class ViewerError(Exception):
    """A one-line reason the viewer could not show the recording (exit status 1)."""


class ViewerInputError(ViewerError):
    """A bad argument: no such recording, no screen for a window (exit status 2)."""


@dataclass(frozen=True)
class ViewerReport:
    """Where the viewer was left: ``time_s`` its time cursor and ``start_s``..``end_s`` the
    recording's span on the mission-time timeline (mission seconds), ``pid`` the viewer process
    (``None`` once it has quit), ``version`` the viewer's own version string."""

    rrd_path: Path
    time_s: float
    start_s: float
    end_s: float
    pid: int | None
    version: str | None
    screenshot: Path | None


def viewer_executable() -> Path:
    """The viewer binary of the installed rerun-sdk (``rerun_cli/rerun``; the ``rerun`` script in
    a venv's ``bin`` is a Python wrapper that forks it, which would hide its pid)."""
    import rerun_cli

    path = Path(rerun_cli.__file__).with_name("rerun")
    if not path.is_file():
        raise ViewerError(f"{path}: the rerun viewer that comes with rerun-sdk is missing (reinstall rerun-sdk)")
    return path


def recording_path(run: str | Path) -> Path:
    """``run`` is a run folder (holding ``mission.rrd``) or an ``.rrd`` file."""
    path = Path(run)
    if path.is_dir():
        path = path / "mission.rrd"
    if not path.is_file():
        raise ViewerInputError(f"{path}: no such recording (give a run folder from `swarmtrack mission run` or an .rrd file)")
    return path


def _free_loopback_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _connect(url: str, viewer: subprocess.Popen, log_path: Path, timeout_s: float, sleep: Callable[[float], None]):
    """A ``rerun.Viewer`` client on ``url`` once the viewer answers (it takes about a second to start)."""
    import rerun as rr

    deadline = time.monotonic() + timeout_s
    while True:
        if viewer.poll() is not None:
            raise ViewerError(f"the viewer exited (status {viewer.returncode}) before it answered; see {log_path}: "
                              f"{_last_line(log_path)}")
        try:
            client = rr.Viewer.connect(url)
            client.get_state()
            return client
        except Exception as error:  # noqa: BLE001 (rerun raises bare RuntimeErrors while it starts)
            if time.monotonic() > deadline:
                raise ViewerError(f"the viewer did not answer on {url} within {timeout_s:g} s ({error})") from None
            sleep(0.2)


def _last_line(path: Path) -> str:
    try:
        lines = [line for line in path.read_text(errors="replace").splitlines() if line.strip()]
    except OSError:
        return "(no log)"
    return lines[-1][-200:] if lines else "(empty log)"


def _mission_timeline(client, rrd_path: Path, timeout_s: float, sleep: Callable[[float], None]):
    """(recording, its mission-time timeline) once the viewer has loaded the file."""
    deadline = time.monotonic() + timeout_s
    while True:
        state = client.get_state()
        if not state.loading:
            for recording in state.recordings:
                for timeline in recording.timelines:
                    if timeline.name == TIMELINE and timeline.end is not None:
                        return recording, timeline
        if time.monotonic() > deadline:
            raise ViewerError(f"{rrd_path}: the viewer loaded no '{TIMELINE}' timeline within {timeout_s:g} s "
                              "(not a swarmtrack recording?)")
        sleep(0.2)


def _settled_screenshot(client, path: Path, max_shots: int = SCREENSHOT_MAX_SHOTS) -> None:
    """Save the viewer's picture to ``path`` once it has stopped changing: the viewer fetches a
    file's chunks after it reports the file loaded, and paints "Loading..." until then, so take
    pictures until two in a row are the same (at most ``max_shots``; the last one is kept)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    previous: bytes | None = None
    for shot in range(max_shots):
        client.save_screenshot(str(path))
        picture = path.read_bytes()
        if picture == previous:
            return
        previous = picture


def show_recording(rrd_path: Path, *, headless: bool = False, screenshot: Path | None = None,
                   window_size: str | None = None, load_timeout_s: float = DEFAULT_LOAD_TIMEOUT_S,
                   sleep: Callable[[float], None] = time.sleep) -> ViewerReport:
    """Start a viewer on ``rrd_path``, set it following the newest data on mission time, and save
    ``screenshot`` (PNG) if given.  A headless viewer quits at the end; a windowed one is left
    running, in a session of its own.  Raises :class:`ViewerError` with a one-line reason."""
    from gcs.recording import has_display

    if not headless and not has_display():
        raise ViewerInputError("no display (DISPLAY or WAYLAND_DISPLAY) for a viewer window: use --headless --screenshot "
                          "FILE.png, or open the file on a machine with a screen (`rerun mission.rrd`, same version)")
    rrd_path = rrd_path.resolve()
    port = _free_loopback_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    log_path = rrd_path.with_name("viewer.log")
    command = [str(viewer_executable()), "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen"]
    if headless:
        command += ["--headless", "--window-size", window_size or DEFAULT_HEADLESS_WINDOW]
    elif window_size:
        command += ["--window-size", window_size]
    with open(log_path, "ab") as log:
        viewer = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                  start_new_session=not headless)
    try:
        client = _connect(url, viewer, log_path, timeout_s=30.0, sleep=sleep)
        client.open(str(rrd_path))
        recording, timeline = _mission_timeline(client, rrd_path, load_timeout_s, sleep)
        client.set_time(TIMELINE, play_state="following", recording=recording.store_id)
        if screenshot is not None:
            screenshot = screenshot.resolve()
            _settled_screenshot(client, screenshot)
        state = client.get_state()
        now = next((r for r in state.recordings if r.store_id == recording.store_id), recording)
        report = ViewerReport(rrd_path=rrd_path, time_s=(now.current_time or 0) / 1e9, start_s=timeline.start / 1e9,
                              end_s=timeline.end / 1e9, pid=None if headless else viewer.pid,
                              version=state.viewer_version, screenshot=screenshot)
    except Exception:
        _stop(viewer)
        raise
    if headless:
        _stop(viewer)
    return report


def _stop(viewer: subprocess.Popen) -> None:
    if viewer.poll() is None:
        viewer.terminate()
        try:
            viewer.wait(10)
        except subprocess.TimeoutExpired:
            viewer.kill()
            viewer.wait()


DESCRIPTION = ("Open a mission's recording in the rerun viewer of the installed rerun-sdk, on the whole mission and "
               "following the newest data (the end of a finished mission, every trail drawn). --headless "
               "--screenshot FILE.png renders it without a screen, saves the picture and quits.")


def build_parser(prog: str = "swarmtrack view") -> argparse.ArgumentParser:
    parser = OneLineParser(prog=prog, description=DESCRIPTION)
    parser.add_argument("run", metavar="RUN", help="a run folder (logs/<mission>-<time>/) or an .rrd file")
    parser.add_argument("--screenshot", type=Path, metavar="FILE.png", help="save a picture of the viewer")
    parser.add_argument("--headless", action="store_true",
                        help="no window: render off-screen (needs a Vulkan driver, e.g. Mesa's lavapipe), then quit")
    parser.add_argument("--window-size", metavar="WxH", default=None,
                        help=f"viewer size in points (default: the screen's; headless {DEFAULT_HEADLESS_WINDOW})")
    parser.add_argument("--load-timeout-s", type=float, default=DEFAULT_LOAD_TIMEOUT_S, metavar="S",
                        help="how long to wait for the viewer to load the file (default: %(default)s)")
    return parser


def main(argv: Sequence[str] | None = None, prog: str = "swarmtrack view") -> int:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    if args.headless and args.screenshot is None:
        parser.error("--headless shows nothing: give --screenshot FILE.png too")
    if args.window_size is not None:
        width, _, height = args.window_size.partition("x")
        if not (width.isdigit() and height.isdigit()):
            parser.error(f"--window-size: expected WxH, e.g. 1600x1000, got {args.window_size!r}")
    try:
        report = show_recording(recording_path(args.run), headless=args.headless, screenshot=args.screenshot,
                                window_size=args.window_size, load_timeout_s=args.load_timeout_s)
    except ViewerError as error:
        print(f"{prog}: error: {error}", file=sys.stderr)
        return EXIT_USAGE if isinstance(error, ViewerInputError) else EXIT_VIEWER_FAILED
    where = f"viewer {report.version or '?'}" + (f" (pid {report.pid})" if report.pid else "")
    print(f"{report.rrd_path}: {where} following mission time, at {report.time_s:.3f} s of "
          f"{report.start_s:.3f} .. {report.end_s:.3f} s"
          + (f"; screenshot {report.screenshot}" if report.screenshot else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main(prog="python -m gcs.viewer"))
