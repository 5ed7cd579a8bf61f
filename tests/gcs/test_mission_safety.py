"""The mission file's ``safety`` section (``vehicle_agent.mission.Safety``, docs/safety.md) and
what ``mission run`` checks with it before anything starts: starts inside the fence, the team's
altitude stack between floor and ceiling (``gcs.mission_plan.altitude_stack_m``)."""

from __future__ import annotations

import pytest

from gcs.mission_plan import altitude_stack_m, check_runnable
from vehicle_agent.mission import MissionError, mission_from_dict


def _mission(n: int = 3, safety: dict | None = None, initial=None) -> object:
    data = {"control": {"law": "beacon"},
            "vehicles": {"initial": initial or [{"position_m": [3.0 * k, 0.0], "heading_rad": 0.0} for k in range(n)]}}
    if safety is not None:
        data["safety"] = safety
    return mission_from_dict(data, "m.yaml")


def test_the_defaults_are_no_fence_a_120_m_ceiling_and_a_5_m_floor():
    safety = _mission().safety
    assert (safety.fence, safety.ceiling_m, safety.floor_m) == (None, 120.0, 5.0)
    assert _mission(safety={"fence": {"radius_m": 50}}).safety.fence.radius_m == 50.0


@pytest.mark.parametrize("safety, initial, message", [
    ({"fence": {"radius_m": -5}}, None, "m.yaml: safety.fence.radius_m: must be > 0, got -5"),
    ({"ceiling_m": 20, "floor_m": 30}, None, "m.yaml: safety.ceiling_m: must be above safety.floor_m (30 m), got 20 m"),
    ({"fence": {"radius_m": 5, "margin_m": 1}}, None, "m.yaml: vehicles.initial[2].position_m: starts 6.0 m from home, outside "
                                       "safety.fence.radius_m (5 m)"),
    ({"fence": {"radius_m": 4, "margin_m": 1}}, {"random": {"count": 3, "within_m": 5}},
     "m.yaml: vehicles.initial.random.within_m: 5 m reaches outside safety.fence.radius_m (4 m)"),
    ({"fence": {"raduis_m": 4}}, None, "m.yaml: safety.fence.raduis_m: unknown key; did you mean 'radius_m'?"),
    ({"ceiling": 100}, None, "m.yaml: safety.ceiling: unknown key; did you mean 'ceiling_m'?"),
    ({"fence": {"radius_m": 8}}, None, "m.yaml: safety.fence.margin_m: must be less than safety.fence.radius_m "
                                        "(8 m), got 10 m"),
    ({"target_lost": {"orbit_after_s": 20, "hold_after_s": 15}}, None,
     "m.yaml: safety.target_lost.hold_after_s: must come after orbit_after_s (20 s), got 15 s"),
    ({"target_lost": {"orbit_after_s": 0.5}}, None,
     "m.yaml: safety.target_lost.orbit_after_s: must exceed target.sensor_period_s (1 s): every gap between "
     "samples would be a loss"),
    ({"target_lost": {"resume_after_hold": "yes"}}, None,
     "m.yaml: safety.target_lost.resume_after_hold: must be true or false, got 'yes'"),
])
def test_a_bad_safety_section_is_one_line(safety, initial, message):
    with pytest.raises(MissionError) as error:
        _mission(safety=safety, initial=initial)
    assert str(error.value) == message and "\n" not in str(error.value)


def test_a_real_team_whose_altitude_stack_passes_the_ceiling_is_refused_saying_what_fits(tmp_path):
    """The issue's case: 40 copters 3 m apart from 10 m would climb to 127 m."""
    forty = _mission(40, initial={"random": {"count": 40, "within_m": 5.0}})
    with pytest.raises(MissionError, match=r"^m.yaml: safety.ceiling_m: 40 ardupilot-copter vehicles 3 m apart from "
                                           r"10 m reach 127 m, above the ceiling of 120 m: at most 37 fit$"):
        altitude_stack_m(forty, "ardupilot-copter")
    with pytest.raises(MissionError, match="above the ceiling"):
        check_runnable(forty, tmp_path / "run", "ardupilot-copter")  # (before anything else: no build needed)
    assert not (tmp_path / "run").exists()
    assert altitude_stack_m(_mission(37, initial={"random": {"count": 37, "within_m": 5.0}}),
                            "ardupilot-copter") == (10.0, 3.0)
    with pytest.raises(MissionError, match=r"safety.floor_m: ardupilot-plane vehicles fly from 60 m, below the floor "
                                           r"of 70 m"):
        altitude_stack_m(_mission(safety={"floor_m": 70}), "ardupilot-plane")


def test_the_kinematic_stack_is_40_plus_5_k_and_is_squeezed_between_floor_and_ceiling():
    assert altitude_stack_m(_mission(3), "kinematic") == (45.0, 5.0)  # vehicle k at 40 + 5 k m, as before
    for n in (16, 17, 40, 100):
        base_m, step_m = altitude_stack_m(_mission(n, initial={"random": {"count": n, "within_m": 5.0}}), "kinematic")
        top_m = base_m + step_m * (n - 1)
        assert 5.0 <= base_m and top_m <= 120.0 + 1e-9 and step_m > 0.0, (n, base_m, step_m)
    low = _mission(3, safety={"ceiling_m": 30, "floor_m": 10})
    base_m, step_m = altitude_stack_m(low, "kinematic")
    assert 10.0 <= base_m and base_m + 2 * step_m <= 30.0 and step_m == 5.0, (base_m, step_m)
