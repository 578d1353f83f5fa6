"""Scenario files: the schema round-trips, and every bad file is rejected with one line naming the field."""

import json
import math

import jax
import numpy as np
import pytest

import jneedle
from jneedle import obstacles, objectives, scenario_file, scenarios, tuning

EXAMPLE = "examples/scenarios/obstacle.json"


def _valid():
    with open(EXAMPLE) as handle:
        return json.load(handle)


def test_example_file_is_the_built_in_default():
    setup = jneedle.load_scenario(EXAMPLE)
    built_in = scenarios.obstacle()
    for name in ("kappa", "kappa_hat", "v", "dt", "omega_max", "k1", "k2", "target_depth"):
        np.testing.assert_allclose(float(getattr(setup.scenario, name)), float(getattr(built_in, name)), rtol=1e-15)
    np.testing.assert_allclose(setup.scenario.q0, built_in.q0, rtol=1e-15)
    np.testing.assert_allclose(setup.scenario.target, built_in.target)
    assert setup.scenario.num_steps == built_in.num_steps
    assert isinstance(setup.scenario.path, jneedle.Arc)
    for field in ("start", "tangent", "bend", "radius", "length"):
        np.testing.assert_allclose(getattr(setup.scenario.path, field), getattr(built_in.path, field), rtol=1e-15)
    (sphere,) = setup.scenario.obstacles
    np.testing.assert_allclose(sphere.center, built_in.obstacles[0].center)
    assert setup.uncertainty == tuning.Uncertainty()
    assert setup.weights == objectives.LossWeights()


@pytest.mark.parametrize("name", ["obstacle", "vessel", "two_obstacles", "line_sphere"])
def test_round_trip_through_the_schema(name, tmp_path):
    setup = jneedle.load_scenario(f"examples/scenarios/{name}.json")
    data = scenario_file.scenario_to_dict(setup.scenario, setup.uncertainty, setup.weights)
    again = scenario_file.parse_scenario(json.loads(json.dumps(data)), "again.json")
    assert scenario_file.scenario_to_dict(again.scenario, again.uncertainty, again.weights) == data


def test_optional_fields_take_their_defaults():
    data = _valid()
    for name in ("phi0", "v", "dt", "omega_max"):
        del data["needle"][name]
    for name in ("target_depth", "num_steps", "uncertainty", "weights", "name"):
        del data[name]
    setup = scenario_file.parse_scenario(data, "dir/my_case.json")
    assert setup.scenario.name == "my_case"
    assert float(setup.scenario.v) == 1.0 and float(setup.scenario.dt) == 0.01
    assert float(setup.scenario.target_depth) == 140.0
    assert setup.scenario.num_steps == scenarios.required_steps(0.5686103108399597, 140.0)


def test_cylinder_obstacles_finite_and_infinite():
    data = _valid()
    data["obstacles"].append({"type": "cylinder", "center": [70, 40, 0], "axis": [0, 0, 1], "radius": 1.0})
    data["obstacles"].append({"type": "cylinder", "center": [30, -20, 0], "axis": [1, 0, 0], "radius": 2.0,
                              "length": 10.0})
    setup = scenario_file.parse_scenario(data, "f.json")
    infinite, finite = setup.scenario.obstacles[1:]
    assert isinstance(infinite, obstacles.Cylinder) and math.isinf(float(infinite.length))
    assert float(finite.length) == 10.0


def _mutations():
    """(description, mutate(data), the text the message must contain)."""

    def delete(*keys):
        def apply(data):
            node = data
            for key in keys[:-1]:
                node = node[key]
            del node[keys[-1]]
        return apply

    def assign(value, *keys):
        def apply(data):
            node = data
            for key in keys[:-1]:
                node = node[key]
            node[keys[-1]] = value
        return apply

    return [
        ("missing needle", delete("needle"), "`needle`: missing"),
        ("missing kappa", delete("needle", "kappa"), "`needle.kappa`: missing"),
        ("missing k2", delete("needle", "k2"), "`needle.k2`: missing"),
        ("missing path field", delete("path", "radius"), "`path.radius`: missing"),
        ("missing target", delete("target"), "`target`: missing"),
        ("missing obstacle radius", delete("obstacles", 0, "radius"), "`obstacles[0].radius`: missing"),
        ("unknown top field", assign(1, "colour"), "`colour`: unknown field"),
        ("unknown needle field", assign(1.0, "needle", "gain"), "`needle.gain`: unknown field"),
        ("unknown path type", assign("spline", "path", "type"), "`path.type`: must be one of"),
        ("wrong type", assign("fast", "needle", "v"), "`needle.v`: must be a number"),
        ("bool as number", assign(True, "needle", "k1"), "`needle.k1`: must be a number"),
        ("NaN kappa", assign(float("nan"), "needle", "kappa"), "`needle.kappa`: must be finite"),
        ("inf gain", assign(float("inf"), "needle", "k1"), "`needle.k1`: must be finite"),
        ("NaN in a vector", assign([0, float("nan"), 0], "path", "start"), "`path.start[1]`: must be finite"),
        ("inf obstacle centre", assign([70, 0, float("inf")], "obstacles", 0, "center"),
         "`obstacles[0].center[2]`: must be finite"),
        ("negative radius", assign(-5.0, "obstacles", 0, "radius"),
         "`obstacles[0].radius`: must be in [1e-3, 1e4] (mm), got -5.0"),
        ("negative path radius", assign(-130.0, "path", "radius"),
         "`path.radius`: must be in [1e-3, 1e6] (mm), got -130.0"),
        ("zero kappa", assign(0.0, "needle", "kappa"), "`needle.kappa`: must be in [1e-6, 1] (1/mm), got 0.0"),
        ("negative speed", assign(-1.0, "needle", "v"), "`needle.v`: must be in [1e-3, 1000] (mm/s), got -1.0"),
        ("zero dt", assign(0.0, "needle", "dt"), "`needle.dt`: must be in [1e-5, 1] (s), got 0.0"),
        ("zero omega_max", assign(0.0, "needle", "omega_max"),
         "`needle.omega_max`: must be in [1e-3, 1e4] (rad/s), got 0.0"),
        ("theta0 zero", assign(0.0, "needle", "theta0"), "`needle.theta0`: must be in (0, pi/2)"),
        ("wrong vector shape", assign([1, 0], "path", "tangent"), "`path.tangent`: must have shape (3,)"),
        ("zero vector", assign([0, 0, 0], "path", "tangent"), "`path.tangent`: must be a nonzero vector"),
        ("obstacle contains the entry", assign([1.0, 0.0, 0.0], "obstacles", 0, "center"),
         "`obstacles[0]`: contains the entry point"),
        ("obstacle contains the target", assign([139.0, 0.0, 0.0], "obstacles", 0, "center"),
         "`obstacles[0]`: contains the target"),
        ("unreachable depth", assign(900.0, "target_depth"), "`target_depth`: 900 mm is beyond"),
        ("target off the path", assign([140, -5, 0], "target"), "`target`: [140.0, -5.0, 0.0] is 5 mm from the path"),
        ("steps not an integer", assign(10.5, "num_steps"), "`num_steps`: must be an integer"),
        ("zero clearance bias", assign({"clearance_bias": 0.0}, "weights"),
         "`weights.clearance_bias`: must be in [1e-6, 100] (mm), got 0.0"),
        ("reach margin of 1", assign({"reach_margin": 1.0}, "weights"), "`weights.reach_margin`: must be in [0, 1)"),
        ("uncertainty spread", assign({"kappa_spread": 1.5}, "uncertainty"), "`uncertainty.kappa_spread`"),
        ("negative weight", assign({"target": -1.0}, "weights"), "`weights.target`: must be in [0, 1e6], got -1.0"),
        ("unknown weight", assign({"speed": 1.0}, "weights"), "`weights.speed`: unknown field"),
        ("obstacles not a list", assign({"type": "sphere"}, "obstacles"), "`obstacles`: must be a JSON array"),
    ]


@pytest.mark.parametrize("description, mutate, expected", _mutations(), ids=[m[0] for m in _mutations()])
def test_bad_fields_are_rejected_with_the_field_named(description, mutate, expected, tmp_path, monkeypatch):
    data = _valid()
    mutate(data)
    filename = tmp_path / "bad.json"
    filename.write_text(json.dumps(data))
    # No JAX computation may run: a tracing hook would fire on jit.
    traced = []
    monkeypatch.setattr(jax, "jit", lambda *a, **k: traced.append(a) or (lambda *x, **y: None))
    with pytest.raises(jneedle.ScenarioFileError) as error:
        jneedle.load_scenario(filename)
    message = str(error.value)
    assert message.startswith(str(filename) + ": ")
    assert expected in message, message
    assert "\n" not in message
    assert not traced


def test_bad_bezier_control_points():
    data = _valid()
    data["path"] = {"type": "bezier", "control_points": [[0, 0, 0], [0, 0, 0], [10, 1, 0]]}
    with pytest.raises(jneedle.ScenarioFileError, match="first two coincide"):
        scenario_file.parse_scenario(data, "f.json")
    data["path"]["control_points"] = [[0, 0, 0]]
    with pytest.raises(jneedle.ScenarioFileError, match=r"`path.control_points`: must have shape \(M, 3\)"):
        scenario_file.parse_scenario(data, "f.json")


def test_missing_file_and_invalid_json(tmp_path):
    with pytest.raises(jneedle.ScenarioFileError, match="cannot read the scenario file"):
        jneedle.load_scenario(tmp_path / "nope.json")
    broken = tmp_path / "broken.json"
    broken.write_text('{\n  "needle": {"kappa": 0.002,,}\n}\n')
    with pytest.raises(jneedle.ScenarioFileError, match=r"broken.json: invalid JSON at line 2, column 29"):
        jneedle.load_scenario(broken)
    top = tmp_path / "list.json"
    top.write_text("[1, 2]")
    with pytest.raises(jneedle.ScenarioFileError, match="must be a JSON object"):
        jneedle.load_scenario(top)


def test_two_obstacles_file_is_the_built_in_tuning_default():
    setup = jneedle.load_scenario("examples/scenarios/two_obstacles.json")
    built_in = scenarios.two_obstacles()
    assert setup.scenario.num_steps == built_in.num_steps and len(setup.scenario.obstacles) == 2
    for got, want in zip(setup.scenario.obstacles, built_in.obstacles):
        np.testing.assert_allclose(got.center, want.center, rtol=1e-15)
        np.testing.assert_allclose(float(got.radius), float(want.radius))
    # the second sphere's surface is 1 mm from the arc: inside the 2 mm margin
    samples = np.asarray(built_in.path.sample(20001))
    gap = np.min(np.linalg.norm(samples - np.asarray(built_in.obstacles[1].center), axis=1)) - 3.0
    np.testing.assert_allclose(gap, 1.0, atol=1e-3)


def test_a_file_without_a_path_is_a_planning_problem_from_the_straight_start():
    data = _valid()
    del data["path"]
    data["entry"] = [1.0, 0.0, 0.0]
    data["obstacles"] = []
    setup = scenario_file.parse_scenario(data, "plan.json")
    assert not setup.path_given
    points = np.asarray(setup.scenario.path.control_points)
    np.testing.assert_allclose(points[0], [1.0, 0, 0])
    np.testing.assert_allclose(points[-1], data["target"])
    heading = (points[1] - points[0]) / np.linalg.norm(points[1] - points[0])
    np.testing.assert_allclose(heading, np.asarray(jneedle.tip_direction(setup.scenario.q0)), atol=1e-12)
    assert scenario_file.parse_scenario(_valid(), "given.json").path_given
    both = dict(_valid(), entry=[0.0, 0, 0])
    with pytest.raises(scenario_file.ScenarioFileError, match="`entry`: give either"):
        scenario_file.parse_scenario(both, "both.json")
