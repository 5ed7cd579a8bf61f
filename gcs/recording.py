"""The rerun recording of a mission (``mission.rrd``), built from the MAVLink traffic.

:class:`MissionRecording` is fed decoded pymavlink messages with the mission time at which each
was received (``handle(msg, mission_time_s)``); the live logger (``gcs.logger_process``) and the
replay of a tlog (``gcs.replay``) both drive it, so they build the same recording.  Everything
is logged on one timeline, ``mission_time`` (a duration, seconds from mission time 0); the
wall-clock ``log_time`` timeline is turned off (it would be meaningless in a replay).

Truth, in the mission frame (x east, y north, metres; ``vehicle_agent.frames``):

* vehicle k (sysid k = 1..N, autopilot compid 1): ``GLOBAL_POSITION_INT`` -> position through
  ``global_to_local`` about the mission home (never LOCAL_POSITION_NED, whose origin is the
  autopilot's own); ``ATTITUDE.yawspeed`` -> actual turn rate ``u = -yawspeed``;
  ``POSITION_TARGET_LOCAL_NED.yaw_rate`` -> the autopilot's active turn-rate setpoint;
* the target (``target_sysid``, default 200): ``GLOBAL_POSITION_INT`` (or, until one arrives,
  ``FOLLOW_TARGET``); every ``FOLLOW_TARGET`` is also drawn as what the agents' sensor saw;
* agent k (sysid k; compid 191 on the swarm link, 192 for its reports, 191 in tlogs before the
  reports had their own): ``ODOMETRY`` or ``SWARM_STATE`` (the state it broadcast) and ``NAMED_VALUE_FLOAT``
  ``cmd_rate`` (its commanded turn rate, rad/s, mission frame), ``msg_delay`` (s) and
  ``nbr_age_<j>`` (age of its latest state of peer j, s); other names go to ``named_values/``;
  ``DEBUG_FLOAT_ARRAY`` ``nbr_age`` (``vehicle_agent.state_codec.encode_neighbour_ages``): every peer's age in one frame,
  ``data[i]`` for peer ``58 array_id + i + 1`` (NaN: none), recorded as ``nbr_age_<j>`` is.

Times.  Truth is stamped with the *source's* time, not its reception: each source's SYSTEM_TIME
places its boot clock on mission time (``gcs.source_clocks``; ``epoch_unix_s`` is needed), so a
late logger records the same truth as a prompt one.

The running cost J(t) of eq. (29) is sampled by ``gcs.cost_sampler.CostSampler`` (on a fixed
grid of mission time, from the truth reports above, interpolated; its docstring says how), and
each sample is drawn here (distances, the cost so far, the centroid).  Other message types (and
unknown ids) are ignored.

Cost.  rerun costs ~0.1-0.3 ms per ``log`` call, about what a mission's telemetry leaves a logger
on a busy machine; so map entities (points, arrows, trails' ``recent``, the rho_t0 circle) are
throttled to ``MAP_RATE_HZ`` (5 Hz of mission time per entity; a trail's ``history`` keeps every
point), per-message scalar series to ``SERIES_RATE_HZ`` (10 Hz per entity), and the newest row an
entity's throttle held back is logged at close.  Rows are not logged one by one: each entity's
are buffered and sent as one column chunk (``rr.send_columns``, ~0.2 ms whatever its length,
against ~0.1 ms for one ``log``): map rows every ``MAP_FLUSH_S`` (4 s) of mission time, scalar
rows (the cost series at every sample) about once per mission second, or less often when there
are many series (the neighbour ages of a team of N are N (N - 1) series): at most
``SERIES_FLUSHES_PER_S`` entity chunks per mission second, e.g. every 19 s at N = 20, and at
least every ``SERIES_MAX_FLUSH_S`` (30 s: N = 40 would otherwise wait 69 s).  A live viewer
gets them sooner (``LIVE_MAP_FLUSH_S``, ``LIVE_SERIES_FLUSHES_PER_S``).  What a killed logger
had not sent is in its tlog (``swarmtrack replay`` records it again).

Entity paths (``k`` = 1..N; ``who`` = ``vehicle_k``, ``target`` or ``sysid_<s>``)::

    map                                  static Transform3D scale (1, -1, 1): north up on screen
    map/home                             static point at the origin (the mission home)
    map/target/position|path|rho_t0      Points2D, LineStrips2D path, circle of radius rho_t0
    map/target/sensed                    Points2D, FOLLOW_TARGET samples
    map/vehicles/k/position|velocity     Points2D (label "UAV k"), Arrows2D (m/s)
    map/vehicles/k/trail/history|recent  LineStrips2D: the path (re-logged every few seconds)
                                         and its last stretch (5 Hz), together the trail
    map/vehicles/k/broadcast             Points2D, the agent's ODOMETRY position
    map/centroid/position, map/centroid/trail/history|recent
    distance/centroid, distance/vehicle_k, distance/rho_t0      Scalars, m (at the cost samples)
    cost/J, cost/J_centroid, cost/J_vehicles                    Scalars, eq. (29) so far
    turn_rate/vehicle_k/actual|setpoint|commanded               Scalars, rad/s, left positive
    comms/msg_delay/vehicle_k, comms/nbr_age/vehicle_k/peer_j   Scalars, s
    comms/odometry_age/vehicle_k         Scalars, s: reception time - state stamp (ODOMETRY or SWARM_STATE;
                                         needs epoch)
    radio/bytes_per_s/vehicle_k    Scalars, bytes the agent put on the swarm link in each mission
                                         second (state broadcasts and HEARTBEATs, as the relay's tap saw them)
    named_values/who/NAME                Scalars, other NAMED_VALUE_FLOAT
    log/who                              TextLog: STATUSTEXT, first heartbeat, arming/mode changes
    log/recording                        TextLog: the final cost

rerun's 2-D views draw y downwards; the static transform on ``map`` flips the view so north is
up, while every logged value stays in mission coordinates.  The default blueprint
(``gcs.blueprint.mission_blueprint``) opens the map beside time-series views of distances, cost, turn
rates (a tab per vehicle) and delays/ages, with the text log under the map.
"""

from __future__ import annotations

import array
import math
import os
import re
import sys
import uuid
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import rerun as rr
from pymavlink.dialects.v20 import common as mavlink2

from gcs.blueprint import TIMELINE, mission_blueprint
from gcs.separation import Separation
from gcs.cost_sampler import CostSample, CostSampler, CostSummary, Report
from gcs.source_clocks import SourceClocks
from vehicle_agent import frames
from vehicle_agent.flight_modes import px4_mode_name
from vehicle_agent.mission import Mission
from vehicle_agent.state_codec import AGENT_COMPONENT_ID, STATE_TYPES, char_field, decode_follow_target, \
    decode_neighbour_ages, decode_odometry
from vehicle_agent.conventions import AUTOPILOT_COMPID, TARGET_SYSID

DEFAULT_COST_RATE_HZ = 10.0
#: Vehicle colours (RGB), the paper's blue, green, cyan first.
PALETTE = [(31, 119, 180), (44, 160, 44), (23, 190, 207), (255, 127, 14), (148, 103, 189),
           (140, 86, 75), (227, 119, 194), (188, 189, 34), (127, 127, 127), (174, 199, 232)]
TARGET_COLOR = (214, 39, 40)
CENTROID_COLOR = (230, 230, 230)
CIRCLE_POINTS = 96
TRAIL_MIN_SPACING_M = 0.05
TRAIL_HISTORY_PERIOD_S = 5.0
#: GLOBAL_POSITION_INT.hdg when the heading is not known (UINT16_MAX).
UNKNOWN_HEADING_CDEG = 65535
#: Map entities (points, arrows, trails' ``recent``) at most this often per entity (mission time).
MAP_RATE_HZ = 5.0
#: Per-message scalar series (turn rates, NAMED_VALUE_FLOAT, ODOMETRY age) at most this often.
SERIES_RATE_HZ = 10.0
#: Scalar series are buffered and sent as columns (``rr.send_columns``) every this much mission time,
SERIES_FLUSH_S = 1.0
#: or less often, so that at most this many entity chunks go out per mission second on average.
#: (To a file only: what is not flushed yet is in the tlog, which ``swarmtrack replay`` turns into
#: a recording again if the logger is killed; a live viewer gets ``LIVE_SERIES_FLUSHES_PER_S``.)
SERIES_FLUSHES_PER_S = 25.0
#: ... but at least this often, which bounds the rows held back (N = 100: 9 900 neighbour-age
#: series, 1.4 MB of rows a mission second).
SERIES_MAX_FLUSH_S = 30.0
LIVE_SERIES_FLUSHES_PER_S = 100.0
#: Map rows are buffered too and sent as one chunk per entity every ``MAP_FLUSH_S`` of mission
#: time to a file, every ``LIVE_MAP_FLUSH_S`` when a viewer watches live: a chunk of 20 rows
#: costs what three ``log`` calls do.
MAP_FLUSH_S = 4.0
LIVE_MAP_FLUSH_S = 0.2
FILE_FLUSH_TICK_S = 1.0
CLOSE_FLUSH_TIMEOUT_S = 5.0
DEFAULT_VIEWER_PORT = 9876
DEFAULT_GRPC_URL = f"rerun+http://127.0.0.1:{DEFAULT_VIEWER_PORT}/proxy"
_ENTITY_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]")


def vehicle_color(k: int) -> tuple[int, int, int]:
    """RGB colour of vehicle ``k`` (1-based)."""
    return PALETTE[(k - 1) % len(PALETTE)]


def _dim(color: tuple[int, int, int], factor: float = 0.6) -> tuple[int, int, int]:
    return tuple(int(c * factor) for c in color)  # type: ignore[return-value]


class _Trail:
    """A growing path drawn as two line strips: ``history`` (every kept point, re-logged every
    ``history_period_s``) and ``recent`` (from the last history point to now, at most
    ``MAP_RATE_HZ``).  Logging the whole path on every update would make the recording
    quadratic in its length."""

    def __init__(self, owner: MissionRecording, path: str, color: tuple[int, int, int]) -> None:
        self.owner = owner
        self.path = path
        self.color = color
        self.style = {"colors": [color], "radii": rr.Radius.ui_points(1.5)}
        self.points: list[tuple[float, float]] = []
        self.history_count = 0
        self.next_history_s = -math.inf
        self.current: tuple[float, float] | None = None

    def add(self, time_s: float, position_m: complex) -> None:
        """A new point at ``time_s`` (the recording's time is already set to it)."""
        xy = (float(position_m.real), float(position_m.imag))
        self.current = xy
        if not self.points or math.hypot(xy[0] - self.points[-1][0], xy[1] - self.points[-1][1]) >= TRAIL_MIN_SPACING_M:
            self.points.append(xy)
        if time_s >= self.next_history_s:
            self._log_history()
            self.next_history_s = time_s + TRAIL_HISTORY_PERIOD_S
            self.owner._throttled(f"{self.path}/recent", time_s, self._log_recent(), force=True)
        else:
            self.owner._throttled(f"{self.path}/recent", time_s, self._log_recent())

    def _log_recent(self) -> Callable[[], None]:
        recent = self.points[max(self.history_count - 1, 0):]
        if recent[-1] != self.current:
            recent = recent + [self.current]
        return lambda: self.owner._log_styled(f"{self.path}/recent", rr.LineStrips2D, self.style, strips=[recent])

    def _log_history(self) -> None:
        self.history_count = len(self.points)
        self.owner._log_styled(f"{self.path}/history", rr.LineStrips2D, self.style, strips=[list(self.points)])

    def finish(self) -> None:
        """Log the complete path as ``history`` and clear ``recent`` (at the current time)."""
        if not self.points:
            return
        if self.current is not None and self.points[-1] != self.current:
            self.points.append(self.current)
        self._log_history()
        self.owner._log(f"{self.path}/recent", rr.Clear(recursive=False))


class _MapRows:
    """The map rows of one entity not sent yet (:meth:`MissionRecording._flush_map` sends them
    as one column chunk): their mission times and each field's instances, rows after rows."""

    def __init__(self, archetype: type) -> None:
        self.archetype = archetype
        self.times_s: list[float] = []
        self.fields: dict[str, list] = {}  # field name -> the instances of every row, in order
        self.lengths: list[int] = []  # instances per row

    def add(self, time_s: float, fields: dict[str, list]) -> None:
        self.times_s.append(time_s)
        count = 0
        for name, instances in fields.items():
            self.fields.setdefault(name, []).extend(instances)
            count = len(instances)
        self.lengths.append(count)

    def send(self, path: str, rec: rr.RecordingStream) -> None:
        # (as float32 numpy arrays, rerun's own type: its conversion of Python lists is slower)
        columns = self.archetype.columns(**{
            name: [np.asarray(strip, dtype=np.float32) for strip in instances] if name == "strips"
            else np.array(instances, dtype=np.float32) for name, instances in self.fields.items()})
        if any(count != 1 for count in self.lengths):
            columns = columns.partition(self.lengths)
        rr.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=np.array(self.times_s))],
                        columns=columns, recording=rec)
        self.times_s, self.fields, self.lengths = [], {}, []


class _Throttle:
    """At most one row per entity per ``period_s`` of mission time (per grid bucket, so jittered
    arrivals still give the full rate); rows older than the entity's last one are dropped."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.bucket: dict[str, int] = {}

    def bucket_of(self, time_s: float) -> int:
        """The grid bucket of ``time_s``."""
        return math.floor(time_s / self.period_s + 1e-9)

    def due(self, key: str, time_s: float) -> bool | None:
        """True: log it now; False: the bucket has its row (keep this one pending); None: older
        than the last row (drop it)."""
        bucket = self.bucket_of(time_s)
        last = self.bucket.get(key)
        if last is not None and bucket <= last:
            return False if bucket == last else None
        self.bucket[key] = bucket
        return True


class MissionRecording:
    """A mission's rerun recording, fed decoded MAVLink messages.

    ``mission``: home, team size N, ``cost.rho_t0_m`` and ``duration_s`` come from it.
    ``rrd_path``: the ``.rrd`` file (overwritten), or None with ``connect_url``/``spawn`` only,
    or when ``stream`` is given (a caller-made ``rr.RecordingStream`` with its own sinks).
    ``epoch_unix_s``: UNIX time of mission time 0; needed to map the sources' SYSTEM_TIME onto
    mission time (truth stamped at the source) and for the ODOMETRY age series; without it,
    everything is stamped at reception.
    ``spawn``: also start a rerun viewer (if one is installed) and stream to it;
    ``connect_url``: also stream to a running viewer (``rerun+http://HOST:PORT/proxy``).
    ``vehicle_clocks_on_mission_time``: the vehicles' SYSTEM_TIME is the mission clock (our SITL);
    False for real autopilots, whose UTC is their GPS's (ArduPilot SITL's ran 6-9 s behind the
    host's, and slower than it on a loaded machine): their truth is then stamped at reception
    (the kernel's receive stamp), the target's and the agents' still by their own clocks.
    """

    def __init__(self, mission: Mission, rrd_path: str | Path | None = None, *, target_sysid: int = TARGET_SYSID,
                 cost_rate_hz: float = DEFAULT_COST_RATE_HZ, epoch_unix_s: float | None = None,
                 stream: rr.RecordingStream | None = None, spawn: bool = False, connect_url: str | None = None,
                 application_id: str = "swarmtrack", vehicle_clocks_on_mission_time: bool = True) -> None:
        self.mission = mission
        self.vehicle_count = mission.vehicle_count
        self.target_sysid = target_sysid
        self.rho_t0_m = float(mission.cost.rho_t0_m)
        self._sampler = CostSampler(mission, target_sysid, cost_rate_hz, self.who, self._log_sample)
        #: How close the vehicles came to each other, at the cost samples (``gcs.separation``).
        self.separation = Separation(self.vehicle_count, mission.safety.min_separation_m)
        self._altitude_m = np.full(self.vehicle_count, np.nan)  # each vehicle's latest altitude above home
        self.epoch_unix_s = epoch_unix_s
        self.rrd_path = Path(rrd_path) if rrd_path is not None else None
        self.warnings: list[str] = []
        self.rec = stream if stream is not None else self._open_stream(application_id, spawn, connect_url)
        self.rec.send_recording_name(mission.name)
        self._clocks = SourceClocks(epoch_unix_s)  # (sysid, compid) -> its clock on mission time
        self.vehicle_clocks_on_mission_time = vehicle_clocks_on_mission_time
        self._target_from_gpi = False
        self._trails: dict[str, _Trail] = {}
        self._map_throttle = _Throttle(1.0 / MAP_RATE_HZ)
        self._series_throttle = _Throttle(1.0 / SERIES_RATE_HZ)
        self._pending: dict[str, tuple[float, Callable[[], None]]] = {}  # throttled map rows not logged (yet)
        self._pending_series: dict[str, tuple[float, float]] = {}
        #: Per agent sysid: (the mission second being counted, swarm-link bytes in it so far).
        self._swarm_bytes: dict[int, tuple[int, int]] = {}
        #: Buffered scalar rows per entity: mission time s, value, time, value, ...
        self._series: dict[str, array.array] = {}
        self._next_series_flush_s = -math.inf
        self._map_rows: dict[str, _MapRows] = {}  # buffered map rows per entity
        self._age_series: dict[tuple[int, int], tuple[str, tuple[int, ...], str]] = {}
        self._next_map_flush_s = -math.inf
        live = spawn or connect_url is not None
        self._map_flush_s = LIVE_MAP_FLUSH_S if live else MAP_FLUSH_S
        self._series_flushes_per_s = LIVE_SERIES_FLUSHES_PER_S if live else SERIES_FLUSHES_PER_S
        self._styled: set[str] = set()
        self._heartbeat_state: dict[tuple[int, int], tuple] = {}
        self._now_s: float | None = None
        self._rr_time_s: float | None = None  # the time rerun was last given
        self.last_time_s: float | None = None
        self.messages = 0
        self.closed = False
        self._log_static()

    # ------------------------------------------------------------------ set-up

    def _open_stream(self, application_id: str, spawn: bool, connect_url: str | None) -> rr.RecordingStream:
        if self.rrd_path is not None and not self.rrd_path.parent.is_dir():
            raise ValueError(f"{self.rrd_path}: no such folder {str(self.rrd_path.parent)!r}")
        live_viewer = spawn or connect_url is not None
        # rerun writes one chunk per entity per batcher flush, each with ~1.7 kB of Arrow schema:
        # for a file alone, flush once a second (rerun's default, 0.2 s, is for live viewers).
        batcher = None if live_viewer else rr.ChunkBatcherConfig(flush_tick=FILE_FLUSH_TICK_S)
        rec = rr.RecordingStream(application_id, recording_id=uuid.uuid4(), batcher_config=batcher)
        rec.set_log_time_enabled(False)
        sinks: list = []
        if self.rrd_path is not None:
            sinks.append(rr.FileSink(str(self.rrd_path)))
        urls: list[str] = []
        if spawn and not has_display():
            self.warnings.append("not spawning a rerun viewer: no display (DISPLAY or WAYLAND_DISPLAY); "
                                 "recording to the file only")
        elif spawn:
            try:
                # the viewer ships with rerun-sdk, beside this interpreter (a venv need not be on PATH)
                viewer = Path(sys.executable).with_name("rerun")
                rr.spawn(port=DEFAULT_VIEWER_PORT, connect=False, recording=rec,
                         executable_path=str(viewer) if viewer.exists() else None)
                urls.append(DEFAULT_GRPC_URL)
            except Exception as error:  # noqa: BLE001 (no viewer installed: keep the file)
                self.warnings.append(f"cannot spawn a rerun viewer ({_first_line(error)}); recording to the file only")
        if connect_url is not None and connect_url not in urls:
            urls.append(connect_url)
        sinks.extend(rr.GrpcSink(url) for url in urls)
        if not sinks:
            raise ValueError("a recording needs an rrd_path, connect_url or spawn")
        rec.set_sinks(*sinks, default_blueprint=mission_blueprint(self.mission))
        return rec

    def _log_static(self) -> None:
        rec = self.rec
        rec.log("map", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        rec.log("map/home", rr.Points2D([[0.0, 0.0]], colors=[(120, 120, 120)], radii=rr.Radius.ui_points(2.0)),
                static=True)

    def _style(self, path: str, color: tuple[int, ...], name: str, width: float = 1.5) -> None:
        self._static_once(path, lambda: rr.SeriesLines(colors=[color], names=[name], widths=[width]))

    def _static_once(self, path: str, style: Callable[[], Any]) -> None:
        """Log ``style()`` on ``path`` as static, the first time only (a series' or a map entity's
        look, which no row needs to carry again)."""
        if path not in self._styled:
            self._styled.add(path)
            self._log(path, style(), static=True)

    def _scalar(self, path: str, value: float, color: tuple[int, ...], name: str, time_s: float | None = None,
                throttle: bool = True) -> None:
        """A row of a scalar series at ``time_s`` (default: the current time), at most
        ``SERIES_RATE_HZ`` if ``throttle`` (the newest skipped row is logged at close)."""
        t = self._now_s if time_s is None else time_s
        if throttle:
            due = self._series_throttle.due(path, t)
            if not due:
                if due is False:
                    self._style(path, color, name)
                    self._pending_series[path] = (t, float(value))
                return
            self._pending_series.pop(path, None)
        self._style(path, color, name)
        self._series_row(path, t, value)

    def _series_row(self, path: str, t: float, value: float) -> None:
        """Buffer one row of ``path``'s scalar series (sent by :meth:`_flush_series`)."""
        rows = self._series.get(path)
        if rows is None:
            rows = self._series[path] = array.array("d")
        rows.append(t)
        rows.append(value)

    def _scalars_at(self, t: float, rows: Iterable[tuple[tuple[str, tuple[int, ...], str], float]]) -> None:
        """Several throttled rows at one time ``t``: each ``((path, color, name), value)``, as
        :meth:`_scalar` logs them one by one (the throttle's bucket worked out once: the
        neighbour ages of a team of N are N - 1 rows a report)."""
        bucket = self._series_throttle.bucket_of(t)
        buckets, pending, styled = self._series_throttle.bucket, self._pending_series, self._styled
        for (path, color, name), value in rows:
            last = buckets.get(path)
            if path not in styled:
                self._style(path, color, name)
            if last is not None and bucket <= last:
                if bucket == last:
                    pending[path] = (t, float(value))
                continue
            buckets[path] = bucket
            if pending:
                pending.pop(path, None)
            self._series_row(path, t, value)

    def _flush_series(self) -> None:
        """Send the buffered scalar rows, one column chunk per entity (times and values as numpy
        arrays: rerun converts a list's times one by one in Python, 2.4 times slower)."""
        for path, rows in self._series.items():
            if rows:
                table = np.array(rows).reshape(-1, 2)  # (R, 2): mission time s, value
                rr.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=table[:, 0])],
                                columns=rr.Scalars.columns(scalars=table[:, 1]), recording=self.rec)
                del rows[:]

    def _flush_map(self) -> None:
        """Send the buffered map rows, one column chunk per entity."""
        for path, rows in self._map_rows.items():
            if rows.times_s:
                rows.send(path, self.rec)

    def _throttled(self, key: str, time_s: float, log: Callable[[], None], force: bool = False) -> None:
        """Log a map row (``log()`` at ``time_s``) at most ``MAP_RATE_HZ``; the newest row
        skipped is kept and logged at close, so the map ends where everything was last."""
        due = self._map_throttle.due(key, time_s)
        if due or (force and due is not None):
            self._set_time(time_s)
            log()
            self._pending.pop(key, None)
        elif due is False:
            self._pending[key] = (time_s, log)

    def _trail(self, path: str, color: tuple[int, int, int]) -> _Trail:
        trail = self._trails.get(path)
        if trail is None:
            trail = self._trails[path] = _Trail(self, path, color)
        return trail

    def _set_time(self, time_s: float) -> None:
        """The time of the next rows (given to rerun only when a row is logged: most messages
        log nothing, now that the map and the series are throttled)."""
        self._now_s = time_s

    def _log(self, path: str, entity: Any, static: bool = False) -> None:
        if not static and self._now_s != self._rr_time_s:
            self._rr_time_s = self._now_s
            self.rec.set_time(TIMELINE, duration=self._now_s)
        self.rec.log(path, entity, static=static)

    def _log_styled(self, path: str, archetype: type, style: dict[str, Any], **fields: Any) -> None:
        """A map row of ``archetype`` (``rr.Points2D``, ...) with only ``fields`` (positions,
        strips, vectors: lists of instances) at the current time, buffered until the next
        :meth:`_flush_map`; its ``style`` (colors, radii, labels) is logged once, static, the
        first time.  A row costs a third of one carrying its style (measured: ~40 against
        ~140 µs for a point), and it looks the same."""
        self._static_once(path, lambda: archetype.from_fields(**style))
        rows = self._map_rows.get(path)
        if rows is None:
            rows = self._map_rows[path] = _MapRows(archetype)
        rows.add(self._now_s, fields)

    def who(self, sysid: int) -> str:
        """Entity name of a system: ``vehicle_k``, ``target`` or ``sysid_<s>``."""
        if sysid == self.target_sysid:
            return "target"
        if 1 <= sysid <= self.vehicle_count:
            return f"vehicle_{sysid}"
        return f"sysid_{sysid}"

    # ------------------------------------------------------------------ input

    def handle(self, msg, mission_time_s: float) -> None:
        """Record one decoded message received at ``mission_time_s`` (seconds)."""
        if self.closed or not math.isfinite(mission_time_s):
            return
        self.last_time_s = mission_time_s if self.last_time_s is None else max(self.last_time_s, mission_time_s)
        msg_type = msg.get_type()
        if msg.get_srcComponent() == AGENT_COMPONENT_ID and (msg_type in STATE_TYPES or msg_type == "HEARTBEAT"):
            self._count_swarm_bytes(msg.get_srcSystem(), len(msg.get_msgbuf()), mission_time_s)
        handler = getattr(self, f"_on_{msg_type.lower()}", None)
        if handler is None:
            return
        self.messages += 1
        self._set_time(mission_time_s)
        handler(msg, msg.get_srcSystem(), msg.get_srcComponent(), mission_time_s)
        if mission_time_s >= self._next_map_flush_s:
            self._flush_map()
            self._next_map_flush_s = mission_time_s + self._map_flush_s
        if mission_time_s >= self._next_series_flush_s:
            self._flush_series()
            self._next_series_flush_s = mission_time_s + min(
                max(SERIES_FLUSH_S, len(self._series) / self._series_flushes_per_s), SERIES_MAX_FLUSH_S)

    def _count_swarm_bytes(self, sysid: int, frame_bytes: int, t: float) -> None:
        """Add one swarm-link frame (an agent's state broadcast or HEARTBEAT) to its sender's
        bytes of the current mission second; a finished second becomes a row of
        ``radio/bytes_per_s/vehicle_k`` at its end."""
        if not self._is_vehicle(sysid) or t < 0.0:
            return
        second = int(t)
        counted_second, counted = self._swarm_bytes.get(sysid, (second, 0))
        if second != counted_second:
            self._scalar(f"radio/bytes_per_s/vehicle_{sysid}", counted, vehicle_color(sysid),
                         f"swarm link bytes/s UAV {sysid}", time_s=float(counted_second + 1), throttle=False)
            counted = 0
        self._swarm_bytes[sysid] = (second, counted + frame_bytes)

    def _is_vehicle(self, sysid: int) -> bool:
        return 1 <= sysid <= self.vehicle_count and sysid != self.target_sysid

    def _source_time(self, sysid: int, compid: int, time_boot_ms: int, t: float) -> float:
        """The mission time of a message stamped ``time_boot_ms`` by (sysid, compid): through its
        source's clock (``gcs.source_clocks``), or at its reception ``t``; a real autopilot's
        (not on the mission clock: its UTC is its GPS's) always at reception."""
        if not self.vehicle_clocks_on_mission_time and compid == AUTOPILOT_COMPID and self._is_vehicle(sysid):
            return t
        return self._clocks.mission_time_s(sysid, compid, time_boot_ms, t)

    def _on_system_time(self, msg, sysid: int, compid: int, t: float) -> None:
        mission_s = self._clocks.take_system_time(msg, sysid, compid, t)
        if mission_s is not None and sysid in self._sampler.tracks and (sysid == self.target_sysid
                                                                        or compid == AUTOPILOT_COMPID):
            self._sampler.drop_after(sysid, mission_s)  # (its reports stamped at reception before)

    def _global_position(self, lat_e7: int, lon_e7: int) -> complex | None:
        if not (-90e7 <= lat_e7 <= 90e7 and -180e7 <= lon_e7 <= 180e7):
            return None
        home = self.mission.home
        if lat_e7 == 0 and lon_e7 == 0 and (abs(home.lat_deg) > 1.0 or abs(home.lon_deg) > 1.0):
            return None  # (0, 0): an autopilot without a position fix
        return frames.global_to_local_one(lat_e7 / 1e7, lon_e7 / 1e7, home.lat_deg, home.lon_deg)

    def _on_global_position_int(self, msg, sysid: int, compid: int, t: float) -> None:
        if sysid == self.target_sysid:
            pass
        elif not (self._is_vehicle(sysid) and compid == AUTOPILOT_COMPID):
            return
        position = self._global_position(msg.lat, msg.lon)
        if position is None:
            return
        if sysid != self.target_sysid:
            self._altitude_m[sysid - 1] = msg.relative_alt / 1000.0
        velocity = frames.ned_to_mission_one(msg.vx / 100.0, msg.vy / 100.0)  # cm/s NED -> m/s mission
        heading = None if msg.hdg == UNKNOWN_HEADING_CDEG else frames.yaw_to_heading_one(math.radians(msg.hdg / 100.0))
        report = Report(position, velocity, self._source_time(sysid, compid, msg.time_boot_ms, t), heading)
        if sysid == self.target_sysid and not self._target_from_gpi:
            self._target_from_gpi = True
            self._sampler.forget(sysid)  # from now on the target's own truth, not FOLLOW_TARGET samples
        self._update_truth(sysid, report)

    def _update_truth(self, sysid: int, report: Report) -> None:
        """A truth report of vehicle ``sysid`` or the target: onto the map (at the report's
        time, if it is the newest), then to the cost sampler, which takes the samples it
        completes (:meth:`_log_sample` draws each)."""
        if self._sampler.insert(sysid, report):
            if sysid == self.target_sysid:
                self._map_target(report)
            else:
                self._map_vehicle(sysid, report)
        self._sampler.advance(sysid, report)

    def _map_vehicle(self, sysid: int, report: Report) -> None:
        t, position, velocity = report.time_s, report.position_m, report.velocity_m_s
        color = vehicle_color(sysid)
        base = f"map/vehicles/{sysid}"
        xy = [[position.real, position.imag]]
        self._set_time(t)
        self._throttled(f"{base}/position", t, lambda: self._log_styled(
            f"{base}/position", rr.Points2D, {"colors": [color], "radii": rr.Radius.ui_points(5.0),
                                              "labels": [f"UAV {sysid}"]}, positions=xy))
        self._throttled(f"{base}/velocity", t, lambda: self._log_styled(
            f"{base}/velocity", rr.Arrows2D, {"colors": [color], "radii": rr.Radius.ui_points(1.0)},
            origins=xy, vectors=[[velocity.real, velocity.imag]]))
        self._trail(f"{base}/trail", color).add(t, position)

    def _map_target(self, report: Report) -> None:
        t, position = report.time_s, report.position_m
        xy = [[position.real, position.imag]]
        self._set_time(t)
        self._throttled("map/target/position", t, lambda: self._log_styled(
            "map/target/position", rr.Points2D, {"colors": [TARGET_COLOR], "radii": rr.Radius.ui_points(6.0),
                                                 "labels": ["target"]}, positions=xy))
        self._trail("map/target/path", TARGET_COLOR).add(t, position)

        def circle() -> None:
            angle = np.linspace(0.0, 2.0 * np.pi, CIRCLE_POINTS + 1)
            points = np.stack([position.real + self.rho_t0_m * np.cos(angle),
                               position.imag + self.rho_t0_m * np.sin(angle)], axis=-1)
            self._log_styled("map/target/rho_t0", rr.LineStrips2D,
                             {"colors": [TARGET_COLOR + (110,)], "radii": rr.Radius.ui_points(1.0)}, strips=[points])

        self._throttled("map/target/rho_t0", t, circle)

    def _on_follow_target(self, msg, sysid: int, compid: int, t: float) -> None:
        if sysid != self.target_sysid:
            return
        home = self.mission.home
        sample = decode_follow_target(msg, home.lat_deg, home.lon_deg)
        if sample is None:
            return
        stamp_s = min(sample.stamp_s, t)
        xy = [[sample.position_m.real, sample.position_m.imag]]
        self._throttled("map/target/sensed", stamp_s, lambda: self._log_styled(
            "map/target/sensed", rr.Points2D, {"colors": [_dim(TARGET_COLOR, 0.8)], "radii": rr.Radius.ui_points(3.0)},
            positions=xy))
        if not self._target_from_gpi:
            self._update_truth(sysid, Report(sample.position_m, sample.velocity_m_s, stamp_s))

    def _on_attitude(self, msg, sysid: int, compid: int, t: float) -> None:
        if self._is_vehicle(sysid) and compid == AUTOPILOT_COMPID and math.isfinite(msg.yawspeed):
            self._scalar(f"turn_rate/vehicle_{sysid}/actual", frames.yaw_rate_to_turn_rate_one(msg.yawspeed),
                         vehicle_color(sysid), "actual", self._source_time(sysid, compid, msg.time_boot_ms, t))

    def _on_position_target_local_ned(self, msg, sysid: int, compid: int, t: float) -> None:
        if not self._is_vehicle(sysid) or msg.type_mask & mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE:
            return
        if math.isfinite(msg.yaw_rate):
            self._scalar(f"turn_rate/vehicle_{sysid}/setpoint", frames.yaw_rate_to_turn_rate_one(msg.yaw_rate),
                         (240, 240, 240), "autopilot setpoint", self._source_time(sysid, compid, msg.time_boot_ms, t))

    def _on_named_value_float(self, msg, sysid: int, compid: int, t: float) -> None:
        name = char_field(msg.name)
        value = float(msg.value)
        if not name or not math.isfinite(value):
            return
        who = self.who(sysid)
        at_s = self._source_time(sysid, compid, msg.time_boot_ms, t)  # agents send SYSTEM_TIME too
        if self._is_vehicle(sysid):
            color = vehicle_color(sysid)
            if name == "cmd_rate":
                return self._scalar(f"turn_rate/{who}/commanded", value, (255, 127, 14), "agent command", at_s)
            if name == "msg_delay":
                return self._scalar(f"comms/msg_delay/{who}", value, color, f"delay at UAV {sysid}", at_s)
            peer = name[len("nbr_age_"):] if name.startswith("nbr_age_") else ""
            if peer.isdigit():
                return self._neighbour_age(sysid, int(peer), value, at_s)
        self._scalar(f"named_values/{who}/{_ENTITY_UNSAFE.sub('_', name)}", value, (200, 200, 200), name, at_s)

    def _neighbour_age_series(self, sysid: int, peer: int) -> tuple[str, tuple[int, ...], str]:
        """(path, color, name) of the series of ``sysid``'s age of ``peer`` (made once)."""
        key = (sysid, peer)
        series = self._age_series.get(key)
        if series is None:
            series = self._age_series[key] = (f"comms/nbr_age/{self.who(sysid)}/peer_{peer}", vehicle_color(peer),
                                              f"UAV {sysid}: age of {peer}")
        return series

    def _neighbour_age(self, sysid: int, peer: int, age_s: float, at_s: float) -> None:
        path, color, name = self._neighbour_age_series(sysid, peer)
        self._scalar(path, age_s, color, name, at_s)

    def _on_debug_float_array(self, msg, sysid: int, compid: int, t: float) -> None:
        ages = decode_neighbour_ages(msg, self.vehicle_count) if self._is_vehicle(sysid) else None
        if not ages:
            return
        at_s = self._source_time(sysid, compid, (msg.time_usec // 1000) & 0xFFFFFFFF, t)
        self._scalars_at(at_s, [(self._neighbour_age_series(sysid, peer), age_s)
                                for peer, age_s in ages.items() if peer != sysid])

    def _on_odometry(self, msg, sysid: int, compid: int, t: float) -> None:
        if not self._is_vehicle(sysid):
            return
        state = decode_odometry(msg, self.epoch_unix_s if self.epoch_unix_s is not None else 0.0)
        if state is None:
            return
        color = vehicle_color(sysid)
        xy = [[state.position_m.real, state.position_m.imag]]
        self._throttled(f"map/vehicles/{sysid}/broadcast", t, lambda: self._log_styled(
            f"map/vehicles/{sysid}/broadcast", rr.Points2D, {"colors": [_dim(color)], "radii": rr.Radius.ui_points(3.0)},
            positions=xy))
        if self.epoch_unix_s is not None:
            self._scalar(f"comms/odometry_age/vehicle_{sysid}", t - state.stamp_s, _dim(color),
                         f"ODOMETRY age UAV {sysid}")

    _on_swarm_state = _on_odometry  # (the compact state message, comms.state_message: compact)

    def _on_statustext(self, msg, sysid: int, compid: int, t: float) -> None:
        text = msg.text.decode("utf-8", "replace") if isinstance(msg.text, bytes) else str(msg.text)
        text = text.split("\x00", 1)[0]
        self._log(f"log/{self.who(sysid)}", rr.TextLog(f"[{sysid}.{compid}] {text}", level=_level(msg.severity)))

    def _on_heartbeat(self, msg, sysid: int, compid: int, t: float) -> None:
        armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
        if msg.autopilot == mavlink2.MAV_AUTOPILOT_PX4:
            mode = px4_mode_name(msg.custom_mode)
        else:
            mode = f"custom mode {msg.custom_mode}"
        state = (armed, mode, msg.type, msg.autopilot)
        key = (sysid, compid)
        previous = self._heartbeat_state.get(key)
        if previous == state:
            return
        self._heartbeat_state[key] = state
        what = "first heartbeat" if previous is None else "heartbeat"
        detail = f"{'armed' if armed else 'disarmed'}, {mode}" if msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID else \
            f"type {msg.type}"
        self._log(f"log/{self.who(sysid)}", rr.TextLog(f"[{sysid}.{compid}] {what}: {detail}",
                                                          level=rr.TextLogLevel.INFO))

    # ------------------------------------------------------------------ the cost

    def _log_sample(self, sample: CostSample) -> None:
        """Draw one cost sample: the distances and the cost so far as scalars at its time, the
        centroid on the map."""
        time_s, terms, vehicle_distance = sample.time_s, sample.terms, sample.vehicle_distance_m
        self._set_time(time_s)
        self._scalar("distance/centroid", sample.centroid_distance_m, CENTROID_COLOR, "centroid", throttle=False)
        for k in range(1, self.vehicle_count + 1):
            self._scalar(f"distance/vehicle_{k}", vehicle_distance[k - 1], vehicle_color(k), f"UAV {k}", throttle=False)
        self._scalar("distance/rho_t0", self.rho_t0_m, TARGET_COLOR, "rho_t0", throttle=False)
        self._scalar("cost/J", float(terms.J), (250, 250, 250), "J", throttle=False)
        self._scalar("cost/J_centroid", float(terms.J_centroid), (140, 140, 140), "J centroid", throttle=False)
        self._scalar("cost/J_vehicles", float(terms.J_vehicles), (255, 127, 14), "J vehicles", throttle=False)
        closest_m = self.separation.add(time_s, sample.positions_m, self._altitude_m)
        if math.isfinite(closest_m):
            self._scalar("separation/closest", closest_m, (250, 250, 250), "closest pair (3D)", throttle=False)
            self._scalar("separation/minimum", self.separation.min_separation_m, (214, 39, 40), "safety.min_separation_m",
                         throttle=False)
        centroid = sample.centroid_m
        xy = [[centroid.real, centroid.imag]]
        self._throttled("map/centroid/position", time_s, lambda: self._log_styled(
            "map/centroid/position", rr.Points2D, {"colors": [CENTROID_COLOR], "radii": rr.Radius.ui_points(4.0),
                                                   "labels": ["centroid"]}, positions=xy))
        self._trail("map/centroid/trail", CENTROID_COLOR).add(time_s, centroid)

    def summary(self) -> CostSummary:
        """The cost so far (a copy)."""
        return self._sampler.summary()

    # ------------------------------------------------------------------ output

    def flush(self) -> None:
        """Push what rerun has batched towards the sinks (non-blocking).  The buffered scalar
        series keep their own schedule (at most ``SERIES_FLUSHES_PER_S`` chunks a mission
        second, :meth:`handle`): flushing them all here too, once a wall second, sent a team of
        20's 400-odd series every second, 4.5 times the budget (measured)."""
        if not self.closed:
            self.rec.flush(timeout_sec=0.0)

    def close(self) -> CostSummary:
        """Take the cost samples due up to the last message, log the complete trails and the
        final cost, and finish the file (rerun writes its footer).  Idempotent."""
        if self.closed:
            return self.summary()
        try:
            self._sampler.finish(self.last_time_s)
            for key, (time_s, log) in self._pending.items():  # the newest rows the throttle held back
                self._set_time(time_s)
                log()
            self._pending.clear()
            for path, (time_s, value) in self._pending_series.items():
                self._series_row(path, time_s, value)
            self._pending_series.clear()
            self._flush_series()
            self._flush_map()  # (before the trails' Clear of their recent stretch, at the last time)
            self._set_time(self.last_time_s if self.last_time_s is not None else 0.0)
            for trail in self._trails.values():
                trail.finish()
            self._flush_map()
            s = self._sampler.summary()
            if s.samples:
                text = (f"final cost J = {s.J:.4f} (centroid {s.J_centroid:.4f} + vehicles {s.J_vehicles:.4f}) "
                        f"over {s.samples} samples, t = {s.first_sample_s:g} .. {s.last_sample_s:g} s")
            else:
                text = "no cost: not every vehicle and the target were seen"
            if s.samples and not s.complete:
                text += "; not the mission's J: " + "; ".join(s.gaps())
            self._log("log/recording", rr.TextLog(text, level=rr.TextLogLevel.INFO if s.complete
                                                     else rr.TextLogLevel.WARN))
        finally:
            self.closed = True
            try:
                # A viewer that went away (or never came) makes rerun's flush raise; the file
                # sink is flushed all the same, and disconnect() writes its footer.
                self.rec.flush(timeout_sec=CLOSE_FLUSH_TIMEOUT_S)
            except Exception as error:  # noqa: BLE001 (rerun raises bare RuntimeErrors)
                self.warnings.append(f"recording not fully delivered to the viewer ({_first_line(error)})")
            self.rec.disconnect()
        return self.summary()

    def __enter__(self) -> MissionRecording:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def has_display() -> bool:
    """Whether a viewer window can open (always assumed off Linux/BSD)."""
    if not sys.platform.startswith(("linux", "freebsd", "openbsd")):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _level(severity: int) -> str:
    """MAV_SEVERITY -> rerun text-log level."""
    if severity <= mavlink2.MAV_SEVERITY_CRITICAL:
        return rr.TextLogLevel.CRITICAL
    if severity == mavlink2.MAV_SEVERITY_ERROR:
        return rr.TextLogLevel.ERROR
    if severity == mavlink2.MAV_SEVERITY_WARNING:
        return rr.TextLogLevel.WARN
    if severity <= mavlink2.MAV_SEVERITY_INFO:
        return rr.TextLogLevel.INFO
    return rr.TextLogLevel.DEBUG


# ---------------------------------------------------------------------- reading recordings back
