"""Tests of vehicle_agent.mission: the YAML schema, defaults, validation and loading.

Every problem must raise MissionError whose str() is one line "source: key: problem"."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import yaml

from vehicle_agent.mission import (
    Comms,
    Control,
    Cost,
    Home,
    InitialState,
    MissionError,
    RandomInitial,
    Target,
    TurnSegment,
    apply_overrides,
    load_mission,
    mission_from_dict,
    with_overrides,
)

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "missions" / "paper"
EXAMPLE = PAPER / "beacon-both.yaml"

THREE = [
    {"position_m": [0.0, 0.0], "heading_rad": 0.0},
    {"position_m": [3.0, 0.0], "heading_rad": 1.5708},
    {"position_m": [0.0, 3.0], "heading_rad": 3.1416},
]


def minimal(**extra):
    """The smallest valid mission: only the two required keys."""
    data = {"vehicles": {"initial": [dict(s) for s in THREE]}, "control": {"law": "beacon"}}
    for dotted, value in extra.items():
        node = data
        *parents, last = dotted.split("__")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    return data


def error_of(data, source="<test>") -> MissionError:
    with pytest.raises(MissionError) as info:
        mission_from_dict(data, source)
    message = str(info.value)
    assert "\n" not in message, message
    assert message.startswith(f"{source}: "), message
    return info.value


# ---------------------------------------------------------------------------------------------
# The example file


def test_every_key_of_beacon_both_is_parsed():
    m = load_mission(EXAMPLE)
    assert m.source == str(EXAMPLE)
    assert m.name == "paper-beacon-both"
    assert m.duration_s == 300.0 and m.dt_s == 0.01 and m.seed == 0
    assert m.home == Home(lat_deg=47.397742, lon_deg=8.545594)
    assert m.target.start_m == (5.0, 5.0)
    assert m.target.speed_m_s == 0.3 and m.target.heading_rad == 0.0
    assert m.target.turns == (TurnSegment(start_s=100.0, end_s=150.0, rate_rad_s=0.05),)
    assert m.target.sensor_period_s == 1.0
    assert m.vehicles.speed_m_s == 1.0 and m.vehicles.steering_tau_s == 1.0
    assert m.vehicles.initial == (
        InitialState(position_m=(0.0, 0.0), heading_rad=0.0),
        InitialState(position_m=(3.0, 0.0), heading_rad=1.5708),
        InitialState(position_m=(0.0, 3.0), heading_rad=3.1416),
    )
    assert m.vehicle_count == 3
    assert m.control == Control(
        law="beacon", K=0.5, alpha=0.3, omega0=0.2, Ks=0.1, rate_hz=50.0, estimator="hold"
    )
    assert m.comms == Comms(period_s=1.0, delay_s=0.5, jitter_s=0.0, loss=0.0)
    assert m.cost == Cost(rho_t0_m=10.0)


def _leaves(data, prefix=""):
    if isinstance(data, dict):
        for k, v in data.items():
            yield from _leaves(v, f"{prefix}.{k}" if prefix else k)
    elif isinstance(data, list):
        for i, v in enumerate(data):
            yield from _leaves(v, f"{prefix}[{i}]")
    else:
        yield prefix, data


@pytest.mark.parametrize("path", sorted(PAPER.glob("*.yaml")), ids=lambda p: p.stem)
def test_paper_missions_load_and_keep_every_value(path):
    # Every value written in the file survives into the resolved mission.
    raw = yaml.safe_load(path.read_text())
    m = load_mission(path)
    resolved = dict(_leaves(m.to_dict()))
    for key, value in _leaves(raw):
        assert key in resolved, key
        assert resolved[key] == value, key


def test_initial_states_of_listed_vehicles():
    position, heading = load_mission(EXAMPLE).initial_states()
    np.testing.assert_array_equal(position, [0 + 0j, 3 + 0j, 0 + 3j])
    np.testing.assert_array_equal(heading, [0.0, 1.5708, 3.1416])


# ---------------------------------------------------------------------------------------------
# Defaults


def test_defaults_when_keys_are_omitted():
    # The defaults documented in the module docstring.
    m = mission_from_dict(minimal())
    assert m.name == "mission"
    assert m.duration_s == 300.0 and m.dt_s == 0.01 and m.seed == 0
    assert m.home.lat_deg == 47.397742 and m.home.lon_deg == 8.545594
    t = m.target
    assert t.start_m == (5.0, 5.0) and t.speed_m_s == 0.3 and t.heading_rad == 0.0
    assert t.turns == () and t.sensor_period_s == 1.0
    assert m.vehicles.speed_m_s == 1.0 and m.vehicles.steering_tau_s == 1.0
    c = m.control
    assert (c.law, c.K, c.alpha, c.omega0, c.Ks, c.rate_hz, c.estimator) == (
        "beacon", 0.5, 0.3, 0.2, 0.1, 50.0, "hold",
    )
    assert (m.comms.period_s, m.comms.delay_s, m.comms.jitter_s, m.comms.loss) == (1.0, 0.0, 0.0, 0.0)
    assert m.cost.rho_t0_m == 10.0


def test_partial_section_keeps_other_defaults():
    m = mission_from_dict(minimal(comms__delay_s=2.0, target__speed_m_s=0.1))
    assert m.comms.delay_s == 2.0 and m.comms.period_s == 1.0 and m.comms.loss == 0.0
    assert m.target.speed_m_s == 0.1 and m.target.start_m == (5.0, 5.0)


def test_missing_vehicles_initial_is_an_error_naming_it():
    data = minimal()
    del data["vehicles"]["initial"]
    e = error_of(data)
    assert e.key == "vehicles.initial"
    assert "vehicles.initial" in str(e) and "required" in str(e)


def test_missing_control_law_is_an_error_naming_it():
    data = minimal()
    del data["control"]["law"]
    e = error_of(data)
    assert e.key == "control.law"
    assert "control.law" in str(e) and "required" in str(e)


@pytest.mark.parametrize("section", ["vehicles", "control"])
def test_missing_required_section(section):
    data = minimal()
    del data[section]
    assert error_of(data).key == section


# ---------------------------------------------------------------------------------------------
# Unknown keys and suggestions


@pytest.mark.parametrize(
    "path, wrong, suggestion",
    [
        ("comms", "delay", "delay_s"),
        ("comms", "dealy_s", "delay_s"),
        ("comms", "period", "period_s"),
        ("control", "omega_0", "omega0"),
        ("target", "speed", "speed_m_s"),
        ("", "duration", "duration_s"),
        ("vehicles", "steering_tau", "steering_tau_s"),
    ],
)
def test_unknown_key_names_it_and_suggests_nearest(path, wrong, suggestion):
    data = minimal()
    node = data.setdefault(path, {}) if path else data
    node[wrong] = 1.0
    e = error_of(data)
    dotted = f"{path}.{wrong}" if path else wrong
    assert e.key == dotted
    assert f"{dotted}:" in str(e)
    assert "unknown key" in str(e)
    assert repr(suggestion) in str(e)


def test_unknown_key_far_from_everything_lists_known_keys():
    data = minimal(comms__zzzzzz=1)
    message = str(error_of(data))
    assert "comms.zzzzzz" in message
    for known in ("period_s", "delay_s", "jitter_s", "loss"):
        assert known in message


def test_unknown_key_inside_list_item():
    data = minimal()
    data["vehicles"]["initial"][1]["headng_rad"] = 0.0
    e = error_of(data)
    assert e.key == "vehicles.initial[1].headng_rad"
    assert "'heading_rad'" in str(e)


def test_unknown_law_value_suggests():
    e = error_of(minimal(control__law="beakon"))
    assert e.key == "control.law" and "'beacon'" in str(e)


# ---------------------------------------------------------------------------------------------
# Wrong types and values


@pytest.mark.parametrize(
    "dotted, value",
    [
        ("control__K", "fast"),
        ("control__K", True),  # bools are not numbers here
        ("control__K", None),
        ("comms__delay_s", [0.5]),
        ("duration_s", "300"),
        ("seed", 1.5),
        ("seed", True),
        ("name", 42),
        ("name", ""),
        ("target__start_m", [1.0]),
        ("target__start_m", "5,5"),
        ("target__turns", {"start_s": 1}),
        ("home", [47.0, 8.0]),
        ("comms", None),
        ("control__estimator", "kalman"),
        ("vehicles__initial", 3),
        ("vehicles__initial", []),
    ],
)
def test_wrong_types_are_errors_naming_the_key(dotted, value):
    e = error_of(minimal(**{dotted: value}))
    assert e.key.startswith(dotted.replace("__", "."))


def test_wrong_type_inside_pair_names_the_element():
    e = error_of(minimal(target__start_m=[1.0, "north"]))
    assert e.key == "target.start_m[1]"


@pytest.mark.parametrize(
    "dotted, value",
    [
        ("comms__delay_s", -0.1),
        ("comms__jitter_s", -1.0),
        ("comms__period_s", -1.0),
        ("comms__loss", 1.0),
        ("comms__loss", 1.5),
        ("comms__loss", -0.1),
        ("control__K", 0.0),
        ("control__omega0", -0.2),
        ("vehicles__speed_m_s", 0.0),
        ("vehicles__steering_tau_s", -1.0),
        ("duration_s", 0.0),
        ("dt_s", 0.0),
        ("seed", -1),
        ("home__lat_deg", 91.0),
        ("home__lon_deg", -181.0),
        ("control__K", float("inf")),
        ("control__K", float("nan")),
        ("cost__rho_t0_m", -5.0),
    ],
)
def test_out_of_range_values_are_errors(dotted, value):
    e = error_of(minimal(**{dotted: value}))
    assert e.key == dotted.replace("__", ".")


def test_loss_just_below_one_and_zero_delay_are_fine():
    m = mission_from_dict(minimal(comms__loss=0.999, comms__delay_s=0.0))
    assert m.comms.loss == 0.999 and m.comms.delay_s == 0.0


def test_negative_delay_message():
    message = str(error_of(minimal(comms__delay_s=-0.5)))
    assert message == "<test>: comms.delay_s: must be >= 0, got -0.5"


# ---------------------------------------------------------------------------------------------
# Checks across keys


def test_klein_with_four_vehicles_is_an_error():
    data = minimal(control__law="klein")
    data["vehicles"]["initial"].append({"position_m": [1.0, 1.0], "heading_rad": 0.0})
    e = error_of(data)
    assert e.key == "control.law" and "3" in str(e)


def test_klein_with_random_four_vehicles_is_an_error():
    data = minimal(control__law="klein", vehicles__initial={"random": {"count": 4}})
    assert error_of(data).key == "control.law"


def test_klein_with_three_vehicles_is_fine():
    assert mission_from_dict(minimal(control__law="klein")).control.law == "klein"


@pytest.mark.parametrize("key", ["delay_s", "jitter_s", "loss"])
def test_continuous_comms_with_delay_jitter_or_loss_is_an_error(key):
    data = minimal(comms__period_s=0.0, comms__delay_s=0.0)
    data["comms"][key] = 0.2
    assert error_of(data).key == "comms.period_s"


def test_continuous_comms_with_zero_delay_is_fine():
    m = mission_from_dict(minimal(comms__period_s=0.0, comms__delay_s=0.0))
    assert m.comms.period_s == 0.0


def test_turn_segment_must_end_after_it_starts():
    data = minimal(target__turns=[{"start_s": 10.0, "end_s": 10.0, "rate_rad_s": 0.1}])
    assert error_of(data).key == "target.turns[0]"


def test_dt_longer_than_duration_and_control_faster_than_dt():
    assert error_of(minimal(dt_s=2.0, duration_s=1.0)).key == "dt_s"
    assert error_of(minimal(dt_s=0.1, control__rate_hz=50.0)).key == "control.rate_hz"
    assert mission_from_dict(minimal(dt_s=0.02, control__rate_hz=50.0)).dt_s == 0.02


# ---------------------------------------------------------------------------------------------
# Files


def _write(tmp_path, text, name="m.yaml"):
    path = tmp_path / name
    path.write_bytes(text.encode("utf-8") if isinstance(text, str) else text)
    return path


@pytest.mark.parametrize(
    "text",
    [
        "name: [unclosed\nseed: 1\n",
        "vehicles:\n  initial: x\n   bad: 1\n",
        "a:\n\t- b\n",
        "control: {law: beacon\n",
        "key: 'unterminated\n",
    ],
)
def test_malformed_yaml_is_one_line_naming_the_file(tmp_path, text):
    path = _write(tmp_path, text)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: ")
    assert "YAML" in message


def test_missing_file(tmp_path):
    with pytest.raises(MissionError) as info:
        load_mission(tmp_path / "nope.yaml")
    assert str(info.value).startswith(str(tmp_path / "nope.yaml") + ": ")


@pytest.mark.parametrize("text", ["", "- 1\n- 2\n", "just a string\n"])
def test_file_that_is_not_a_mapping(tmp_path, text):
    path = _write(tmp_path, text)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert "\n" not in str(info.value) and str(info.value).startswith(f"{path}: ")


def test_non_utf8_file(tmp_path):
    path = _write(tmp_path, b"\xff\xfe name: x\n")
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert "\n" not in str(info.value) and str(info.value).startswith(f"{path}: ")


def test_validation_error_from_file_names_file_and_key(tmp_path):
    text = EXAMPLE.read_text().replace("delay_s: 0.5", "dealy_s: 0.5")
    path = _write(tmp_path, text)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert str(info.value).startswith(f"{path}: comms.dealy_s: unknown key")
    assert "'delay_s'" in str(info.value)


def test_load_with_overrides():
    m = load_mission(EXAMPLE, {"comms.delay_s": 1.25, "control.law": "klein", "seed": 4})
    assert m.comms.delay_s == 1.25 and m.control.law == "klein" and m.seed == 4
    assert m.comms.period_s == 1.0  # untouched siblings kept


def test_load_with_bad_override_is_validated():
    with pytest.raises(MissionError) as info:
        load_mission(EXAMPLE, {"comms.loss": 1.0})
    assert info.value.key == "comms.loss"


# ---------------------------------------------------------------------------------------------
# Random initial states


def _random_mission(seed, count=7, within=12.0):
    return mission_from_dict(
        minimal(seed=seed, vehicles__initial={"random": {"count": count, "within_m": within}})
    )


def test_random_initial_states_reproducible_count_and_in_disc():
    a = _random_mission(3)
    assert a.vehicles.initial == RandomInitial(count=7, within_m=12.0)
    assert a.vehicle_count == 7
    pa, ha = a.initial_states()
    pb, hb = _random_mission(3).initial_states()
    assert pa.shape == (7,) and ha.shape == (7,)
    np.testing.assert_array_equal(pa, pb)
    np.testing.assert_array_equal(ha, hb)
    assert np.all(np.abs(pa) <= 12.0)
    assert np.all((ha >= -np.pi) & (ha <= np.pi))
    pc, hc = _random_mission(4).initial_states()
    assert not np.allclose(pa, pc) and not np.allclose(ha, hc)


def test_random_initial_states_fill_the_disc_uniformly():
    # Uniform in the disc: P(|r| < R/sqrt(2)) = 1/2; P(|r| < R/2) = 1/4.
    p, h = _random_mission(11, count=4000, within=5.0).initial_states()
    assert np.all(np.abs(p) <= 5.0)
    # Binomial(4000, 1/2) sd ~ 0.008; 5 sd tolerance.
    assert np.mean(np.abs(p) < 5.0 / np.sqrt(2)) == pytest.approx(0.5, abs=0.04)
    assert np.mean(np.abs(p) < 2.5) == pytest.approx(0.25, abs=0.035)
    assert np.mean(np.real(p) > 0) == pytest.approx(0.5, abs=0.04)
    assert np.mean(np.cos(h) > 0) == pytest.approx(0.5, abs=0.04)


def test_random_within_defaults_to_5m():
    m = mission_from_dict(minimal(vehicles__initial={"random": {"count": 50}}))
    assert m.vehicles.initial.within_m == 5.0
    assert np.all(np.abs(m.initial_states()[0]) <= 5.0)


@pytest.mark.parametrize(
    "initial",
    [{"random": {"count": 0}}, {"random": {"within_m": 3.0}}, {"random": {"count": 3, "radius": 2}}, {"rand": {}}],
)
def test_bad_random_initial(initial):
    assert error_of(minimal(vehicles__initial=initial)).key.startswith("vehicles.initial")


# ---------------------------------------------------------------------------------------------
# Overrides and round trips


def test_with_overrides_changes_and_revalidates():
    m = load_mission(EXAMPLE)
    changed = with_overrides(m, {"comms.delay_s": 2.0, "vehicles.steering_tau_s": 0.0})
    assert changed.comms.delay_s == 2.0 and changed.vehicles.steering_tau_s == 0.0
    assert changed.control == m.control and changed.target == m.target
    assert m.comms.delay_s == 0.5  # the original is untouched
    assert changed.source == m.source
    with pytest.raises(MissionError) as info:
        with_overrides(m, {"comms.delay_s": -1.0})
    assert info.value.key == "comms.delay_s"
    with pytest.raises(MissionError) as info:
        with_overrides(m, {"comms.dealy_s": 1.0})
    assert info.value.key == "comms.dealy_s" and "'delay_s'" in str(info.value)
    with pytest.raises(MissionError) as info:
        with_overrides(m, {"vehicles.initial": {"random": {"count": 4}}, "control.law": "klein"})
    assert info.value.key == "control.law"
    with pytest.raises(MissionError):
        with_overrides(m, {"comms.period_s": 0.0})  # delay 0.5 is still there


def test_continuous_comms_needs_only_period_zero():
    """The network's defaults are lossless and undelayed, so ``period_s: 0`` alone is valid."""
    data = minimal()
    data["comms"] = {"period_s": 0}
    m = mission_from_dict(data, "<test>")
    assert (m.comms.period_s, m.comms.delay_s) == (0.0, 0.0)


def test_with_overrides_replaces_whole_sections():
    m = with_overrides(load_mission(EXAMPLE), {"vehicles.initial": {"random": {"count": 5}}, "target.turns": []})
    assert m.vehicle_count == 5 and m.target.turns == ()


def test_apply_overrides_deep_copies():
    data = minimal()
    out = apply_overrides(data, {"comms.delay_s": 1.0, "control.K": 2.0}, "<test>")
    assert out["comms"] == {"delay_s": 1.0} and out["control"]["K"] == 2.0
    assert "comms" not in data and "K" not in data["control"]
    out["vehicles"]["initial"][0]["heading_rad"] = 9.0
    assert data["vehicles"]["initial"][0]["heading_rad"] == 0.0
    with pytest.raises(MissionError) as info:
        apply_overrides({**data, "name": "x"}, {"name.sub": 1}, "<test>")  # 'name' is a string
    assert info.value.key == "name.sub"
    with pytest.raises(MissionError):
        apply_overrides([1, 2], {"seed": 1}, "<test>")


@pytest.mark.parametrize("path", sorted(PAPER.glob("*.yaml")), ids=lambda p: p.stem)
def test_to_dict_round_trips(path):
    m = load_mission(path)
    again = mission_from_dict(m.to_dict(), m.source)
    assert again == m
    # ... and through YAML text, as the GCS writes resolved missions into run folders.
    assert mission_from_dict(yaml.safe_load(yaml.safe_dump(m.to_dict())), "x") == m


def test_to_dict_round_trips_random_initial_and_turns():
    m = mission_from_dict(
        minimal(
            seed=9,
            vehicles__initial={"random": {"count": 6, "within_m": 3.0}},
            target__turns=[
                {"start_s": 5.0, "end_s": 9.0, "rate_rad_s": -0.1},
                {"start_s": 7.0, "end_s": 20.0, "rate_rad_s": 0.02},
            ],
        )
    )
    again = mission_from_dict(m.to_dict())
    assert again == m
    np.testing.assert_array_equal(again.initial_states()[0], m.initial_states()[0])
    assert m.to_dict()["vehicles"]["initial"] == {"random": {"count": 6, "within_m": 3.0}}


def test_mission_equality_ignores_source():
    a = mission_from_dict(minimal(), "a.yaml")
    b = mission_from_dict(minimal(), "b.yaml")
    assert a == b and a.source == "a.yaml" and b.source == "b.yaml"
    assert a != mission_from_dict(minimal(seed=1))


def test_missions_are_hashable_and_frozen():
    # The simulator groups identical targets by using Target as a dict key.
    m = mission_from_dict(minimal())
    assert hash(m.target) == hash(Target())
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.seed = 3  # type: ignore[misc]


# ---------------------------------------------------------------------------------------------
# Numbers as users and sweeps write them


@pytest.mark.parametrize("text, value", [("1e-3", 1e-3), ("5E-2", 5e-2), ("1e3", 1000.0), ("2.5e-1", 0.25)])
def test_scientific_notation_in_yaml_is_a_number(tmp_path, text, value):
    # PyYAML's YAML 1.1 resolver reads "1e-3" (no dot) as a *string*; a mission file saying
    # `jitter_s: 1e-3` means the number 0.001 and must load as such.
    path = _write(tmp_path, f"vehicles:\n  initial: {{random: {{count: 3}}}}\ncontrol: {{law: beacon}}\ncomms: {{jitter_s: {text}}}\n")
    assert load_mission(path).comms.jitter_s == pytest.approx(value, rel=1e-15)


@pytest.mark.parametrize(
    "value", [np.float64(0.25), np.float32(0.5), np.int64(2)], ids=["float64", "float32", "int64"]
)
def test_numpy_scalars_are_numbers_in_overrides(value):
    # A parameter sweep (the paper's Fig. 8) builds overrides from numpy arrays.
    m = with_overrides(load_mission(EXAMPLE), {"comms.delay_s": value})
    assert m.comms.delay_s == pytest.approx(float(value), rel=1e-7)
    assert isinstance(m.comms.delay_s, float)


def test_numpy_integer_seed_in_overrides():
    # e.g. a study flying seeds from np.arange(20).
    m = with_overrides(load_mission(EXAMPLE), {"seed": np.arange(20)[4]})
    assert m.seed == 4 and isinstance(m.seed, int)
