"""Both layers of the fence on a real autopilot (PX4 SIH quadcopter; docs/safety.md), with a
target that drives out of a 25 m fence at 0.6 m/s:

* the agent's soft fence on (margin 15 m: it turns back at 10 m): the vehicle stays inside (from the
  autopilot's own LOCAL_POSITION_NED, on a ground station's link), the agent says it turned back,
  and the autopilot never leaves OFFBOARD (its own fence, 10 m further out at 35 m, never fires).
  The margin is wide because the quad goes far beyond where the fence takes over: 5.3 m with a
  5 m margin, 3.0 and 8.6 m in two runs with 8 m (the fence judges "moving away" by the heading,
  and the quad's course lags its heading by about 2.8 s at 1 m/s);
* the soft fence off (``--no-soft-fence``, for this test): the vehicle follows the target out until
  PX4's own geofence (GF_MAX_HOR_DIST 35 m, GF_ACTION Return) fires: the HEARTBEAT says AUTO.RTL
  and the vehicle comes back, and the agent yields to it as to a pilot.
"""

from __future__ import annotations

import math
import time


from sitl.real_autopilots import Home, free_instance, start_px4
from tests.autopilots.flight import AgentFlight, solo_mission

HOME = Home(47.397742, 8.545594, 488.0, 0.0)
PX4_OFFBOARD = 6 << 16
PX4_AUTO_RTL = (4 << 16) | (5 << 24)
#: No sensor feeds the agent: with the predict estimator its target estimate, from the mission
#: file's t = 0 state, drives east at 0.6 m/s for good (and no target-loss ladder).
FENCE = """
target: {start_m: [5.0, 5.0], speed_m_s: 0.6, heading_rad: 0.0, sensor_period_s: 1.0}
control: {law: beacon, rate_hz: 20, estimator: predict}
safety: {fence: {radius_m: 25.0, margin_m: 15.0}, target_lost: null}
"""
STARTUP_TIMEOUT_S = 90.0


def _distances_m(flight: AgentFlight, after_s: float) -> list[tuple[float, float]]:
    """``(mission s, horizontal distance from home in m)`` from the autopilot's own LOCAL_POSITION_NED."""
    return [(t, math.hypot(m.x, m.y)) for t, m in flight.observer.get("LOCAL_POSITION_NED") if t >= after_s]


def _fly(px4_dir, tmp_path, name: str, extra: tuple[str, ...] = ()) -> AgentFlight:
    # (from instance 0: the solo mission starts sysid k at 3 (k - 1) m from home, inside the 15 m fence up to 5)
    sitl = start_px4("quadx", free_instance("px4", 0), home=HOME, directory=px4_dir, run_dir=tmp_path / name / "px4")
    try:
        return AgentFlight(sitl, "px4-copter", tmp_path / name, alt_m=10.0, speed_m_s=1.0, extra=extra,
                           mission_text=solo_mission(sitl, 1.0, FENCE))
    except BaseException:
        sitl.stop()
        raise


def test_the_soft_fence_keeps_a_px4_quad_inside_and_its_own_fence_never_fires(px4_dir, tmp_path):
    flight = _fly(px4_dir, tmp_path, "soft")
    try:
        flying_s = flight.wait_for_phase("flying", STARTUP_TIMEOUT_S)
        start = max(flying_s, 0.0)
        deadline = time.monotonic() + 120.0
        while flight.stats().get("fence_turns", 0) < 2 and time.monotonic() < deadline:
            time.sleep(0.5)
        time.sleep(10.0)  # (and on along the boundary)
        distances = _distances_m(flight, start)
        modes = {m.custom_mode for t, m in flight.observer.get("HEARTBEAT") if t >= start}
        stats = flight.stats()
        farthest = max(d for _, d in distances)
        print(f"soft fence: farthest {farthest:.1f} m from home (fence 25 m), fence turns {stats['fence_turns']}, "
              f"HEARTBEAT modes {sorted(modes)}")
        assert stats["fence_turns"] >= 2, flight.log_text()[-2000:]
        assert 10.0 < farthest < 25.0, farthest
        assert modes == {PX4_OFFBOARD}  # (its own fence never fired: no AUTO.RTL)
        assert "fence: turning back at" in flight.log_text()
    finally:
        flight.stop()
        flight.sitl.stop()


def test_without_the_soft_fence_px4s_own_geofence_fires_and_brings_it_back(px4_dir, tmp_path):
    flight = _fly(px4_dir, tmp_path, "own", extra=("--no-soft-fence",))
    try:
        flying_s = flight.wait_for_phase("flying", STARTUP_TIMEOUT_S)
        deadline = time.monotonic() + 180.0
        fired = None
        while fired is None and time.monotonic() < deadline:
            fired = next((t for t, m in flight.observer.get("HEARTBEAT")
                          if t >= flying_s and m.custom_mode == PX4_AUTO_RTL), None)
            time.sleep(0.5)
        assert fired is not None, f"PX4's geofence never fired: {flight.log_text()[-2000:]}"
        at_fire = max(d for t, d in _distances_m(flight, flying_s) if t <= fired + 1.0)
        deadline = time.monotonic() + 90.0  # (PX4's Return climbs to its return altitude first)
        while min([d for t, d in _distances_m(flight, fired)] + [math.inf]) > 5.0 and time.monotonic() < deadline:
            time.sleep(1.0)
        home = [(t, d) for t, d in _distances_m(flight, fired) if d <= 5.0]
        stats = flight.stats()
        print(f"own fence: AUTO.RTL at mission time {fired:.1f} s, {at_fire:.1f} m from home (GF_MAX_HOR_DIST 35 m); "
              f"back within 5 m of home {home[0][0] - fired:.0f} s later; agent phase {stats.get('phase')!r}, "
              f"fence turns {stats.get('fence_turns')}" if home else f"own fence: AUTO.RTL at {fired:.1f} s, not back")
        assert stats["fence_turns"] == 0  # (the soft fence was off)
        assert 30.0 < at_fire < 40.0, at_fire
        assert home, "it never came back within 5 m of home"
        assert stats["phase"] == "pilot in charge"  # the agent yields to the autopilot's own failsafe
    finally:
        flight.stop()
        flight.sitl.stop()
