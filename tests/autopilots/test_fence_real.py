"""Both layers of the fence on real autopilots (PX4 SIH quadcopter, ArduCopter SITL;
docs/safety.md), with a target that drives out of a 25 m fence at 0.6 m/s:

* the agent's soft fence on (margin 15 m: it turns back at 10 m): the vehicle stays inside (from the
  autopilot's own LOCAL_POSITION_NED, on a ground station's link), the agent says it turned back,
  and the autopilot never leaves OFFBOARD / GUIDED (its own fence, 10 m further out at 35 m, never fires).
  The margin is wide because the quad goes far beyond where the fence takes over: 5.3 m with a
  5 m margin, 3.0 and 8.6 m in two runs with 8 m (the fence judges "moving away" by the heading,
  and the quad's course lags its heading by about 2.8 s at 1 m/s);
* the soft fence off (``--no-soft-fence``, for this test): the vehicle follows the target out until
  the autopilot's own fence (PX4 GF_MAX_HOR_DIST 35 m, GF_ACTION Return; ArduCopter FENCE_RADIUS
  35 m, FENCE_ACTION RTL) fires: the HEARTBEAT says AUTO.RTL / RTL and the vehicle comes back, and
  the agent yields to it as to a pilot.  ArduCopter first stops at its fence: its avoidance
  (AC_Avoid, AVOID_ENABLE on by default) holds a GUIDED velocity short of the circle by
  FENCE_MARGIN (measured: 32.9 m from home, still in GUIDED, for minutes); the test checks that
  stand, then switches the avoidance off from the ground station (PARAM_SET AVOID_ENABLE 0) and
  the fence itself fires.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl.real_autopilots import Home, free_instance, start_ardupilot, start_px4
from tests.autopilots.flight import AgentFlight, solo_mission

HOME = Home(47.397742, 8.545594, 488.0, 0.0)


@dataclass(frozen=True)
class Autopilot:
    """One autopilot under test: its profile, the fixture that finds its build, how to start it, and
    its HEARTBEAT custom_mode in the guided mode and in its own fence's return."""

    profile: str
    build_fixture: str
    guided_mode: int
    return_mode: int
    startup_timeout_s: float
    #: The parameter of its own avoidance that stops a guided vehicle short of its fence (ArduCopter's
    #: AC_Avoid, AVOID_ENABLE bit 0, on by default: it holds the vehicle FENCE_MARGIN, 2 m, inside
    #: FENCE_RADIUS, and the fence never fires), or None (PX4: its geofence fires).
    avoidance_param: str | None = None

    def start(self, directory, run_dir):
        # (instance 0: the solo mission starts sysid k at 3 (k - 1) m from home, inside the 15 m turn-back radius up to 5)
        if self.profile == "px4-copter":
            return start_px4("quadx", free_instance("px4", 0), home=HOME, directory=directory, run_dir=run_dir)
        return start_ardupilot("copter", free_instance("ardupilot", 0), home=HOME, sysid=1, directory=directory,
                               run_dir=run_dir)


AUTOPILOTS = [Autopilot("px4-copter", "px4_dir", 6 << 16, (4 << 16) | (5 << 24), 90.0),  # OFFBOARD, AUTO.RTL
              # GUIDED (4), RTL (6); ArduCopter's EKF takes about 45 s to use its GPS
              Autopilot("ardupilot-copter", "ardupilot_dir", 4, 6, 150.0, avoidance_param="AVOID_ENABLE")]
#: No sensor feeds the agent: with the predict estimator its target estimate, from the mission
#: file's t = 0 state, drives east at 0.6 m/s for good (and no target-loss ladder).
FENCE = """
target: {start_m: [5.0, 5.0], speed_m_s: 0.6, heading_rad: 0.0, sensor_period_s: 1.0}
control: {law: beacon, rate_hz: 20, estimator: predict}
safety: {fence: {radius_m: 25.0, margin_m: 15.0}, target_lost: null}
"""


def _keep_figures(tmp_path, **figures) -> None:
    """What the test measured, as ``figures.json`` in its folder (read after a CI run, without ``-s``)."""
    (tmp_path / "figures.json").write_text(json.dumps(figures))


def _distances_m(flight: AgentFlight, after_s: float) -> list[tuple[float, float]]:
    """``(mission s, horizontal distance from home in m)`` from the autopilot's own LOCAL_POSITION_NED."""
    return [(t, math.hypot(m.x, m.y)) for t, m in flight.observer.get("LOCAL_POSITION_NED") if t >= after_s]


def _fly(autopilot: Autopilot, request, tmp_path, name: str, extra: tuple[str, ...] = ()) -> AgentFlight:
    directory = request.getfixturevalue(autopilot.build_fixture)  # (skips or fails as its conftest says)
    sitl = autopilot.start(directory, tmp_path / name / "sitl")
    try:
        return AgentFlight(sitl, autopilot.profile, tmp_path / name, alt_m=10.0, speed_m_s=1.0, extra=extra,
                           mission_text=solo_mission(sitl, 1.0, FENCE))
    except BaseException:
        sitl.stop()
        raise


@pytest.mark.parametrize("autopilot", AUTOPILOTS, ids=lambda a: a.profile)
def test_the_soft_fence_keeps_a_quad_inside_and_its_own_fence_never_fires(autopilot, request, tmp_path):
    flight = _fly(autopilot, request, tmp_path, "soft")
    try:
        flying_s = flight.wait_for_phase("flying", autopilot.startup_timeout_s)
        start = max(flying_s, 0.0)
        deadline = time.monotonic() + 120.0
        while flight.stats().get("fence_turns", 0) < 2 and time.monotonic() < deadline:
            time.sleep(0.5)
        time.sleep(10.0)  # (and on along the boundary)
        distances = _distances_m(flight, start)
        modes = {m.custom_mode for t, m in flight.observer.get("HEARTBEAT") if t >= start}
        stats = flight.stats()
        farthest = max(d for _, d in distances)
        _keep_figures(tmp_path, farthest_m=farthest, fence_turns=stats.get("fence_turns"), modes=sorted(modes))
        print(f"{autopilot.profile} soft fence: farthest {farthest:.1f} m from home (fence 25 m), fence turns {stats['fence_turns']}, "
              f"HEARTBEAT modes {sorted(modes)}")
        assert stats["fence_turns"] >= 2, flight.log_text()[-2000:]
        assert 10.0 < farthest < 25.0, farthest
        assert modes == {autopilot.guided_mode}  # (its own fence never fired: no return mode)
        assert "fence: turning back at" in flight.log_text()
    finally:
        flight.stop()
        flight.sitl.stop()


#: ArduCopter "standing at its fence": this long (mission s) beyond 30 m from home, moving under 0.3 m/s,
#: still in its guided mode.
STAND_S = 10.0


def _standing_at_the_fence(flight: AgentFlight, after_s: float, guided_mode: int) -> tuple[float, float, float] | None:
    """``(mission s, nearest m, farthest m)`` of the last ``STAND_S`` if the vehicle stood still
    beyond 30 m from home for all of it (LOCAL_POSITION_NED) in ``guided_mode`` (HEARTBEAT), else None."""
    now = flight.observer.mission_now_s()
    recent = [(t, m) for t, m in flight.observer.get("LOCAL_POSITION_NED") if t >= max(after_s, now - STAND_S)]
    if not recent or recent[0][0] > now - STAND_S + 1.0:
        return None
    distances = [math.hypot(m.x, m.y) for _, m in recent]
    modes = {m.custom_mode for t, m in flight.observer.get("HEARTBEAT") if t >= now - STAND_S}
    if min(distances) > 30.0 and all(math.hypot(m.vx, m.vy) < 0.3 for _, m in recent) and modes == {guided_mode}:
        return now, min(distances), max(distances)
    return None


@pytest.mark.parametrize("autopilot", AUTOPILOTS, ids=lambda a: a.profile)
def test_without_the_soft_fence_the_autopilots_own_fence_fires_and_brings_it_back(autopilot, request, tmp_path):
    flight = _fly(autopilot, request, tmp_path, "own", extra=("--no-soft-fence",))
    try:
        flying_s = flight.wait_for_phase("flying", autopilot.startup_timeout_s)
        deadline = time.monotonic() + 180.0
        fired = None
        stand = None  # (where and since when ArduCopter's avoidance held it; then switched off)
        while fired is None and time.monotonic() < deadline:
            fired = next((t for t, m in flight.observer.get("HEARTBEAT")
                          if t >= flying_s and m.custom_mode == autopilot.return_mode), None)
            if autopilot.avoidance_param and stand is None:
                stand = _standing_at_the_fence(flight, flying_s, autopilot.guided_mode)
                if stand is not None:
                    flight.observer.send(mavlink.MAVLink_param_set_message(
                        flight.sitl.sysid, 1, autopilot.avoidance_param.encode(), 0.0, mavlink.MAV_PARAM_TYPE_INT8))
            time.sleep(0.5)
        if autopilot.avoidance_param:
            assert stand is not None, f"{autopilot.profile} never stood at its fence: {_distances_m(flight, flying_s)[-5:]}"
            print(f"{autopilot.profile}: its avoidance held it {stand[1]:.1f}-{stand[2]:.1f} m from home for "
                  f"{STAND_S:g} s in its guided mode before {autopilot.avoidance_param} 0")
            assert 30.0 < stand[1] <= stand[2] < 35.0, stand  # (FENCE_RADIUS 35 less FENCE_MARGIN 2, and its braking)
        assert fired is not None, f"{autopilot.profile}'s own fence never fired: {flight.log_text()[-2000:]}"
        at_fire = max(d for t, d in _distances_m(flight, flying_s) if t <= fired + 1.0)
        deadline = time.monotonic() + 90.0  # (the return climbs to its return altitude first)
        while min([d for t, d in _distances_m(flight, fired)] + [math.inf]) > 5.0 and time.monotonic() < deadline:
            time.sleep(1.0)
        home = [(t, d) for t, d in _distances_m(flight, fired) if d <= 5.0]
        stats = flight.stats()
        _keep_figures(tmp_path, return_mission_s=fired, at_return_m=at_fire, stood_m=stand and stand[1:],
                      home_after_s=home[0][0] - fired if home else None, fence_turns=stats.get("fence_turns"))
        print(f"{autopilot.profile} own fence: its return at mission time {fired:.1f} s, {at_fire:.1f} m from home (35 m fence); "
              f"back within 5 m of home {home[0][0] - fired:.0f} s later; agent phase {stats.get('phase')!r}, "
              f"fence turns {stats.get('fence_turns')}" if home else f"own fence: its return at {fired:.1f} s, not back")
        assert stats["fence_turns"] == 0  # (the soft fence was off)
        assert 30.0 < at_fire < 40.0, at_fire
        assert home, "it never came back within 5 m of home"
        assert stats["phase"] == "pilot in charge"  # the agent yields to the autopilot's own failsafe
    finally:
        flight.stop()
        flight.sitl.stop()
