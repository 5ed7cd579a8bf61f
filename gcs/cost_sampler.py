"""The cost of a flown mission from its truth reports: eq. (29) of "Cooperative tracking of a
moving target under limited communication" sampled on a fixed grid of mission time, with no
rerun in it (``gcs.recording`` draws each sample it takes).

:class:`CostSampler` is given each system's truth reports (vehicles 1..N and the target:
position and velocity in the mission frame, stamped with the source's mission time) and samples
the running cost J(t) (``sitl.cost.RunningCost``) at t = 0, 1/``cost_rate_hz``, ... up to the
mission's ``duration_s``, from the time every vehicle and the target have reported.  The sample
at grid time g is taken once every one of them has a report stamped at or after g (so it never
extrapolates; a system ``STALE_S`` behind the newest is taken as silent and dead-reckoned), and
uses each system's position at g interpolated linearly between its last report at or before g
and its first after g (a short history per system, :class:`Track`; reports arriving out of order
are put in their place).  At :meth:`CostSampler.finish`, the remaining grid times up to the last
message (and ``duration_s``) are sampled by dead-reckoning the newest reports with their
velocity (at most ``MAX_EXTRAPOLATION_S``).  :class:`CostSummary` says whether the J so far is
the mission's.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from sitl.cost import CostTerms, RunningCost
from vehicle_agent.mission import Mission

#: A cost sample dead-reckons each system's latest report with its velocity this far at most
#: (a silent vehicle is then held where it was last going, not flown off to infinity).
MAX_EXTRAPOLATION_S = 0.5
#: A system whose newest report is this much (source time) behind the newest report of any
#: system is taken as silent: the cost samples go on without waiting for it (dead-reckoning it).
STALE_S = 3.0
#: A cost sample whose truth for some system rests on reports further apart than this (mission
#: seconds), or this far from its nearest report, is *unsupported* for that system: the J of a
#: recording with such samples is not the mission's J (a logger that fell behind and lost datagrams
#: in the kernel, a silent vehicle).  Truth comes at 10 Hz or more: 1 s is ten lost in a row.
MAX_SUPPORT_GAP_S = 1.0
#: Reports kept per system at most (a few seconds at 10 Hz are needed; this bounds a silent peer).
MAX_TRACK_REPORTS = 600
#: The summary keeps each vehicle's track over this long from the first cost sample (mission s):
#: ``gcs.fidelity`` measures how far the stack strayed from the simulator over it.
EARLY_TRACK_S = 3.0
#: Below this ground speed (m/s) a report's course is not its velocity's direction but its heading.
COURSE_MIN_SPEED_M_S = 0.05


@dataclass(frozen=True)
class Report:
    """One truth report of a system: position (m) and velocity (m/s), mission frame, as of
    ``time_s`` (the source's mission time of the state, or its reception when the source's
    clock is unknown)."""

    position_m: complex
    velocity_m_s: complex
    time_s: float
    #: the heading it reported (GLOBAL_POSITION_INT.hdg, mission frame), None if unknown
    heading_rad: float | None = None

    def at(self, time_s: float) -> complex:
        """The position dead-reckoned to ``time_s`` (at most ``MAX_EXTRAPOLATION_S`` ahead)."""
        return self.position_m + self.velocity_m_s * min(max(time_s - self.time_s, 0.0), MAX_EXTRAPOLATION_S)


class Track:
    """The recent truth reports of one system, sorted by stamp (out-of-order arrivals are
    inserted in place; a second report with the same stamp replaces the first)."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self.reports: list[Report] = []
        self.first_s = math.inf

    @property
    def latest(self) -> Report:
        return self.reports[-1]

    def add(self, report: Report) -> bool:
        """Insert ``report``; True if it is the newest."""
        self.first_s = min(self.first_s, report.time_s)
        i = bisect.bisect_left(self.times, report.time_s)
        if i < len(self.times) and self.times[i] == report.time_s:
            self.reports[i] = report
        else:
            self.times.insert(i, report.time_s)
            self.reports.insert(i, report)
        return i == len(self.times) - 1

    def position_at(self, time_s: float) -> complex:
        """Linear interpolation between the last report at or before ``time_s`` and the first
        after it; past the newest, its dead-reckoning; before the oldest, the oldest."""
        i = bisect.bisect_right(self.times, time_s)
        if i == 0:
            return self.reports[0].position_m
        a = self.reports[i - 1]
        if i == len(self.reports) or a.time_s == time_s:
            return a.at(time_s)
        b = self.reports[i]
        return a.position_m + (b.position_m - a.position_m) * ((time_s - a.time_s) / (b.time_s - a.time_s))

    def heading_at(self, time_s: float) -> float | None:
        """The heading (rad, mission frame) of the report nearest ``time_s``: its own, or else
        the direction of its velocity; None if neither is known."""
        i = min(range(len(self.times)), key=lambda j: abs(self.times[j] - time_s))
        report = self.reports[i]
        if report.heading_rad is not None:
            return report.heading_rad
        return math.atan2(report.velocity_m_s.imag, report.velocity_m_s.real) if report.velocity_m_s else None

    def course_at(self, time_s: float) -> float | None:
        """The direction of motion (rad, mission frame: the laws' heading) at ``time_s``: that of
        the velocity interpolated linearly between the reports either side (the nearest report's
        outside them), or the reported heading when the vehicle is all but still."""
        i = bisect.bisect_right(self.times, time_s)
        if i == 0 or i == len(self.reports):
            report = self.reports[min(i, len(self.reports) - 1)]
            velocity = report.velocity_m_s
        else:
            a, b = self.reports[i - 1], self.reports[i]
            share = (time_s - a.time_s) / (b.time_s - a.time_s) if b.time_s > a.time_s else 0.0
            velocity = a.velocity_m_s + (b.velocity_m_s - a.velocity_m_s) * share
            report = a if share < 0.5 else b
        if abs(velocity) >= COURSE_MIN_SPEED_M_S:
            return math.atan2(velocity.imag, velocity.real)
        return report.heading_rad

    def support_gap_s(self, time_s: float) -> float:
        """How far the position at ``time_s`` is from the data: the span between the two reports
        it is interpolated from, or its distance from the one report it is taken or
        dead-reckoned from (0 on a report)."""
        i = bisect.bisect_right(self.times, time_s)
        if i == 0:
            return self.times[0] - time_s
        if i == len(self.times) or self.times[i - 1] == time_s:
            return time_s - self.times[i - 1]
        return self.times[i] - self.times[i - 1]

    def drop_after(self, time_s: float) -> list[Report]:
        """Remove (and return) the reports stamped after ``time_s``."""
        i = bisect.bisect_right(self.times, time_s)
        dropped = self.reports[i:]
        del self.times[i:]
        del self.reports[i:]
        return dropped

    def prune(self, horizon_s: float) -> None:
        """Drop the reports that no sample at or after ``horizon_s`` needs (all before the last
        one at or before it), and keep at most ``MAX_TRACK_REPORTS``."""
        i = bisect.bisect_right(self.times, horizon_s) - 1
        i = max(i, len(self.times) - MAX_TRACK_REPORTS)
        if i > 0:
            del self.times[:i]
            del self.reports[:i]


@dataclass
class CostSummary:
    """J of eq. (29) over the samples so far; None before the first sample.

    Whether it is the mission's J: ``expected_samples`` is the grid's size (t = 0 ..
    ``duration_s``), ``unsupported_samples`` counts, per system (``vehicle_k``, ``target``), the
    samples whose truth for it was more than ``MAX_SUPPORT_GAP_S`` from its reports, and
    ``largest_gap_s`` is the widest such gap per system (mission s)."""

    J: float | None = None
    J_centroid: float | None = None
    J_vehicles: float | None = None
    J_by_vehicle: dict[str, float] = field(default_factory=dict)
    samples: int = 0
    first_sample_s: float | None = None
    last_sample_s: float | None = None
    expected_samples: int = 0
    unsupported_samples: dict[str, int] = field(default_factory=dict)
    largest_gap_s: dict[str, float] = field(default_factory=dict)
    #: Where each vehicle really was at the first sample: ``{"vehicle_k": {"time_s", "position_m":
    #: [x, y], "heading_rad"}}`` (mission frame): the mission as flown starts there.
    start_states: dict[str, dict] = field(default_factory=dict)
    #: Each vehicle's track over the first ``EARLY_TRACK_S`` from the first sample: ``{"vehicle_k":
    #: [[time_s, x_m, y_m, course_rad or None], ...]}`` at every cost sample (mission frame).
    early_track: dict[str, list] = field(default_factory=dict)

    def gaps(self) -> list[str]:
        """One line per way in which J falls short of the mission's (empty: it is the mission's J)."""
        lines = []
        if self.samples < self.expected_samples:
            span = ("no sample" if self.first_sample_s is None
                    else f"t = {self.first_sample_s:g} .. {self.last_sample_s:g} s")
            lines.append(f"J covers {self.samples} of the {self.expected_samples} cost samples of the mission ({span})")
        for who, count in sorted(self.unsupported_samples.items()):
            if count:
                lines.append(f"{who}: truth missing at {count} of {self.samples} cost samples (gaps over "
                             f"{MAX_SUPPORT_GAP_S:g} s; the largest {self.largest_gap_s.get(who, 0.0):.1f} s)")
        return lines

    @property
    def complete(self) -> bool:
        """Every sample of the mission taken, each from truth at most ``MAX_SUPPORT_GAP_S`` away."""
        return self.samples > 0 and not self.gaps()

    def to_dict(self) -> dict[str, Any]:
        return {**vars(self), "complete": self.complete, "gaps": self.gaps(),
                "max_support_gap_s": MAX_SUPPORT_GAP_S}


@dataclass(frozen=True)
class CostSample:
    """One sample of the cost at grid time ``time_s`` (mission s): the vehicles' positions
    (``positions_m``, complex, shape (N,)), the target's and the team's centroid (m, mission
    frame), their distances (m: ``centroid_distance_m``, ``vehicle_distance_m`` shape (N,)), and
    eq. (29)'s terms over the samples so far."""

    time_s: float
    positions_m: np.ndarray
    target_m: complex
    centroid_m: complex
    centroid_distance_m: float
    vehicle_distance_m: np.ndarray
    terms: CostTerms


class CostSampler:
    """J of eq. (29) sampled from truth reports (the module's docstring says how).

    ``who(sysid)`` names a system in the summary (``vehicle_k``, ``target``); ``on_sample`` is
    called with each :class:`CostSample` as it is taken, in grid order."""

    def __init__(self, mission: Mission, target_sysid: int, cost_rate_hz: float, who: Callable[[int], str],
                 on_sample: Callable[[CostSample], None] = lambda sample: None) -> None:
        if not cost_rate_hz > 0:
            raise ValueError(f"cost_rate_hz must be > 0, got {cost_rate_hz}")
        self.vehicle_count = mission.vehicle_count
        self.target_sysid = target_sysid
        self.duration_s = mission.duration_s
        self.sample_period_s = 1.0 / float(cost_rate_hz)
        self.who = who
        self.on_sample = on_sample
        self._cost = RunningCost(np.asarray(float(mission.cost.rho_t0_m)), self.vehicle_count)
        self._summary = CostSummary(
            expected_samples=int(math.floor(mission.duration_s * cost_rate_hz + 1e-9)) + 1,
            unsupported_samples={who(k): 0 for k in [*range(1, self.vehicle_count + 1), target_sysid]})
        #: sysid -> truth reports (vehicles 1..N, the target)
        self.tracks: dict[int, Track] = {}
        self._next_sample: int | None = None  # grid index of the next cost sample, once all are seen

    def insert(self, sysid: int, report: Report) -> bool:
        """Put a truth report of vehicle ``sysid`` or the target into its track; True if it is
        that system's newest.  Then :meth:`advance` takes the samples it completes."""
        track = self.tracks.get(sysid)
        if track is None:
            track = self.tracks[sysid] = Track()
        return track.add(report)

    def advance(self, sysid: int, report: Report) -> None:
        """Take the cost samples that ``report`` (just inserted for ``sysid``) completes."""
        track = self.tracks[sysid]
        if self._next_sample is None:
            track.prune(track.latest.time_s - STALE_S - 1.0)
            self._check_all_seen()
        if self._next_sample is not None and report.time_s >= self._next_sample * self.sample_period_s:
            # (an older report completes no sample: the next one needs every system at or past
            # its grid time, or one STALE_S past it)
            self._sample_ready(final=False, last_time_s=None)

    def forget(self, sysid: int) -> None:
        """Drop a system's track (its truth comes from another source from now on)."""
        self.tracks.pop(sysid, None)

    def drop_after(self, sysid: int, now_s: float) -> None:
        """The source's clock just became known: its reports stamped (at reception) after the
        time the source itself says it is now are dropped (they would hold the samples back)."""
        track = self.tracks[sysid]
        dropped = track.drop_after(now_s)
        if not dropped:
            return
        if self._cost.samples == 0:  # no sample yet: when they start is decided again
            self._next_sample = None
            if not track.reports:
                del self.tracks[sysid]
            self._check_all_seen()
        elif not track.reports:  # the samples have started: keep the newest, as of now
            track.add(Report(dropped[-1].position_m, dropped[-1].velocity_m_s, now_s))

    def finish(self, last_time_s: float | None) -> None:
        """Take the samples due up to ``last_time_s`` (the last message, mission s) and the
        mission's end, dead-reckoning the newest reports."""
        if self._next_sample is not None:
            self._sample_ready(final=True, last_time_s=last_time_s)

    def _check_all_seen(self) -> None:
        if self._next_sample is not None or self.target_sysid not in self.tracks:
            return
        if all(k in self.tracks for k in range(1, self.vehicle_count + 1)):
            start_s = max(track.first_s for track in self._cost_tracks())
            self._next_sample = max(0, math.ceil(start_s / self.sample_period_s - 1e-9))

    def _cost_tracks(self) -> list[Track]:
        """The tracks of vehicles 1..N, then the target's."""
        return [self.tracks[k] for k in range(1, self.vehicle_count + 1)] + [self.tracks[self.target_sysid]]

    def _sample_ready(self, final: bool, last_time_s: float | None) -> None:
        """Take the cost samples on the grid whose truth is known: every system has a report at
        or after the grid time (or is silent, ``STALE_S``); at the end (``final``) all the rest up
        to the last message, dead-reckoning from the newest reports."""
        tracks = self._cost_tracks()
        latest = [track.latest.time_s for track in tracks]
        oldest, newest = min(latest), max(latest)
        end_s = self.duration_s + 1e-9
        if final:
            end_s = min(end_s, max(newest, last_time_s if last_time_s is not None else newest) + 1e-9)
        taken = False
        while True:
            grid_s = self._next_sample * self.sample_period_s
            if grid_s > end_s or not (final or oldest >= grid_s or newest >= grid_s + STALE_S):
                break
            self._take_sample(grid_s, tracks)
            self._next_sample += 1
            taken = True
        if taken:
            horizon_s = self._next_sample * self.sample_period_s
            for track in tracks:
                track.prune(horizon_s)

    def _take_sample(self, time_s: float, tracks: list[Track]) -> None:
        summary = self._summary
        for sysid, track in zip([*range(1, self.vehicle_count + 1), self.target_sysid], tracks):
            gap_s = track.support_gap_s(time_s)
            who = self.who(sysid)
            if gap_s > summary.largest_gap_s.get(who, 0.0):
                summary.largest_gap_s[who] = gap_s
            if gap_s > MAX_SUPPORT_GAP_S:
                summary.unsupported_samples[who] += 1
        positions = np.array([track.position_at(time_s) for track in tracks[:-1]])
        if not summary.start_states:
            for k, track in enumerate(tracks[:-1], 1):
                heading = track.heading_at(time_s)
                summary.start_states[self.who(k)] = {"time_s": time_s, "position_m": [float(positions[k - 1].real),
                                                                                      float(positions[k - 1].imag)],
                                                     "heading_rad": heading}
        if time_s <= summary.start_states[self.who(1)]["time_s"] + EARLY_TRACK_S + 1e-9:
            for k, track in enumerate(tracks[:-1], 1):
                summary.early_track.setdefault(self.who(k), []).append(
                    [time_s, float(positions[k - 1].real), float(positions[k - 1].imag), track.course_at(time_s)])
        target = tracks[-1].position_at(time_s)
        centroid = complex(positions.mean())
        centroid_distance = abs(centroid - target)
        vehicle_distance = np.abs(positions - target)
        self._cost.add(np.asarray(centroid_distance), vehicle_distance)
        terms = self._cost.terms()
        self.on_sample(CostSample(time_s, positions, target, centroid, centroid_distance, vehicle_distance, terms))
        summary.J, summary.J_centroid, summary.J_vehicles = float(terms.J), float(terms.J_centroid), float(terms.J_vehicles)
        per_vehicle = np.sqrt(self._cost.vehicle_sum / self._cost.samples)
        summary.J_by_vehicle = {str(k): float(per_vehicle[k - 1]) for k in range(1, self.vehicle_count + 1)}
        summary.samples = self._cost.samples
        summary.first_sample_s = time_s if summary.first_sample_s is None else summary.first_sample_s
        summary.last_sample_s = time_s

    def summary(self) -> CostSummary:
        """The cost so far (a copy)."""
        s = self._summary
        return CostSummary(s.J, s.J_centroid, s.J_vehicles, dict(s.J_by_vehicle), s.samples, s.first_sample_s,
                           s.last_sample_s, s.expected_samples, dict(s.unsupported_samples), dict(s.largest_gap_s),
                           dict(s.start_states), {who: list(points) for who, points in s.early_track.items()})
