"""The tuner tunes any of the three laws (FL, sliding mode, duty cycling) with the same objectives and checks."""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jneedle
from jneedle import objectives, scenarios, tunable, tuning
from jneedle.duty_cycling import DutyCycling
from jneedle.sliding_mode import SlidingMode


def _short(num_steps=250):
    return dataclasses.replace(scenarios.obstacle(), num_steps=num_steps)


@pytest.mark.parametrize("transform, values", [("log", [1e-3, 0.2, 5.0, 300.0]), ("logit", [0.01, 0.5, 0.93])])
def test_parameter_transforms_round_trip(transform, values):
    parameter = tunable.Parameter("x", "mm", transform)
    for value in values:
        leaf = parameter.unconstrain(value, jnp.float64)
        np.testing.assert_allclose(float(parameter.constrain(leaf)), value, rtol=1e-13)
        assert tunable.physical_values({parameter.leaf: leaf})["x"] == pytest.approx(value, rel=1e-13)
    with pytest.raises(ValueError, match=r"untuned `x` must be finite and"):
        parameter.check_value(-1.0 if transform == "log" else 1.0, "owner")
    with pytest.raises(ValueError, match="transform"):
        tunable.Parameter("x", "mm", "tanh")


def test_untuned_controllers_are_the_documented_defaults():
    """What the tuner calls untuned is what needlebench runs: FL with the scenario's gains, the others' defaults."""
    scenario = scenarios.obstacle()
    fl = tunable.get_tunable("fl")
    assert fl.build(scenario, fl.initial(scenario), surrogate=False) == scenario.controller()
    smc = tunable.get_tunable("smc")
    assert smc.build(scenario, smc.initial(scenario), surrogate=False) == SlidingMode(
        kappa_hat=scenario.kappa_hat, omega_max=scenario.omega_max)
    duty = tunable.get_tunable("duty")
    assert duty.build(scenario, duty.initial(scenario), surrogate=False) == DutyCycling(
        kappa_hat=scenario.kappa_hat, omega_max=scenario.omega_max)
    # The surrogates are the same laws made smooth.
    assert smc.build(scenario, smc.initial(scenario), surrogate=True).switching == "smooth"
    assert duty.build(scenario, duty.initial(scenario), surrogate=True).switching == "smooth"
    surrogate_fl = fl.build(scenario, fl.initial(scenario), surrogate=True, damping=0.01)
    assert surrogate_fl.saturation == "smooth" and float(surrogate_fl.damping) == 0.01
    with pytest.raises(ValueError, match=r"`controller` must be one of \('fl', 'smc', 'duty'\), got 'pid'"):
        tunable.get_tunable("pid")


@pytest.mark.parametrize("controller, leaves", [("fl", {"log_k1", "log_k2"}),
                                                ("smc", {"log_lookahead", "log_tolerance"}),
                                                ("duty", {"log_gain", "log_lookahead", "logit_heading_gain"})])
def test_problem_parameters_and_setups_per_controller(controller, leaves):
    scenario = _short()
    problem, params = tuning.problem_from_scenario(scenario, controller=controller, tune="gains", batch=2)
    assert set(params["gains"]) == leaves
    untuned = tuning.untuned_setup(problem)
    assert untuned.gains == problem.tunable.initial(scenario)
    # The start parameters are the untuned values (to the float rounding of log/exp).
    start = tuning.params_setup(problem, params)
    for name, value in untuned.gains.items():
        assert start.gains[name] == pytest.approx(value, rel=1e-12)
    assert tuning.deployed_controller(problem, params).check() is not None
    # Another family's parameters are refused by name.
    other = {"fl": "smc", "smc": "duty", "duty": "fl"}[controller]
    _, foreign = tuning.problem_from_scenario(scenario, controller=other, tune="gains", batch=2)
    with pytest.raises(ValueError, match="parameters of another controller"):
        tuning.params_setup(problem, foreign)
    # The optimizer partitions any family's gains.
    optimizer = tuning.make_optimizer("both")
    updates, _ = optimizer.update(jax.tree.map(jnp.ones_like, params), optimizer.init(params), params)
    assert set(updates["gains"]) == leaves


def test_an_invalid_controller_makes_a_candidate_infeasible():
    """Sliding mode's hold band must stay below pi: a candidate past it is never returned."""
    scenario = _short()
    problem, _ = tuning.problem_from_scenario(scenario, controller="smc", tune="gains", batch=2)
    assert tuning.infeasibility(problem, scenario.path, {"lookahead": 5.0, "tolerance": 0.1}) is None
    reason = tuning.infeasibility(problem, scenario.path, {"lookahead": 5.0, "tolerance": 3.5})
    assert reason is not None and "`tolerance` must be in [0, pi)" in reason
    reason = tuning.infeasibility(problem, scenario.path, {"lookahead": float("nan"), "tolerance": 0.1})
    assert reason is not None and "not finite" in reason


def test_a_6dof_plant_judges_reach_by_the_path_curvature():
    """The paper's obstacle arc (3.8 kappa) is within the reduced model's reach, not the 6-DOF needle's."""
    scenario = scenarios.obstacle()
    reduced, _ = tuning.problem_from_scenario(scenario, tune="gains", batch=2)
    assert tuning.infeasibility(reduced, scenario.path) is None
    problem, _ = tuning.problem_from_scenario(scenario, tune="gains", batch=2, plant=jneedle.Unicycle())
    reason = tuning.infeasibility(problem, scenario.path)
    assert reason is not None and "out of reach" in reason and "curvature" in reason
    lagged, _ = tuning.problem_from_scenario(scenario, tune="gains", batch=2,
                                             plant=jneedle.TorsionalLag(jneedle.Unicycle(), 0.1))
    assert tuning.infeasibility(lagged, scenario.path) == reason
    with pytest.raises(ValueError, match=r"Unicycle plant tunes the controller only .*tune='both'"):
        tuning.problem_from_scenario(scenario, tune="both", plant=jneedle.Unicycle())


@pytest.mark.parametrize("controller", ["smc", "duty"])
def test_surrogate_gradient_matches_central_differences(controller):
    """The smooth laws' pathwise gradient in every tuned parameter, against central differences (float64)."""
    scenario = _short(300)
    # Without the target term (~1e4 here, the needle is far from it): its rounding would swamp the differences.
    problem, params = tuning.problem_from_scenario(scenario, controller=controller, tune="gains", batch=1,
                                                   truncate_gradient=0, checkpoint=False,
                                                   weights=objectives.LossWeights(target=0.0))
    condition = jax.tree.map(lambda x: x[0], tuning.sample_conditions(jax.random.key(1), scenario,
                                                                      problem.uncertainty, 1))

    def loss(gains):
        return tuning.surrogate_loss(dict(params, gains=gains), condition, problem)[0]

    # One program: the differences take the loss from the gradient's (a separate forward one costs a compile).
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    gradient = value_and_grad(params["gains"])[1]

    def value(gains):
        return value_and_grad(gains)[0]

    assert all(bool(jnp.isfinite(g)) for g in gradient.values())
    assert any(abs(float(g)) > 1e-6 for g in gradient.values())  # the loss does depend on them
    h = 1e-5
    for name, leaf in params["gains"].items():
        plus = float(value(dict(params["gains"], **{name: leaf + h})))
        minus = float(value(dict(params["gains"], **{name: leaf - h})))
        central = (plus - minus) / (2 * h)
        assert float(gradient[name]) == pytest.approx(central, rel=1e-4, abs=1e-7), name


@pytest.mark.slow
def test_cli_tunes_duty_cycling_and_refuses_to_resume_it_as_another_law(tmp_path, capsys):
    from jneedle import scenario_file
    from jneedle.cli import tune

    data = json.loads(open("examples/scenarios/obstacle.json").read())
    # The arc as the tuner's Bezier: the untuned setup and the candidates then share the validation and the
    # test programs (an arc path compiles a pair of its own); the law, not the path's kind, is under test.
    arc = scenario_file.load_scenario("examples/scenarios/obstacle.json").scenario.path
    data.update(num_steps=300, name="short", path=scenario_file.path_to_dict(tuning.bezier_from_path(arc)))
    scenario = tmp_path / "short.json"
    scenario.write_text(json.dumps(data))
    out = tmp_path / "run"
    flags = ["--scenario", str(scenario), "--steps", "2", "--batch", "2", "--val-batch", "2", "--test-batch", "2",
             "--validate-every", "1", "--no-plots", "--x64", "--estimator", "random_search", "--pairs", "1",
             "--out", str(out)]
    assert tune.main([*flags, "--controller", "duty"]) == 0
    result = json.loads((out / "result.json").read_text())
    parameters = result["parameters"]
    assert parameters["controller"] == "duty" and result["config"]["controller"] == "duty"
    assert set(parameters["untuned"]) == {"gain", "lookahead", "heading_gain", "path"}
    assert parameters["untuned"]["gain"] == 0.2 and parameters["untuned"]["lookahead"] == 20.0
    # Never worse than its start on validation (the untuned candidate is the first).
    selection = result["selection"]
    assert selection["validation_objective"]["tuned"] <= selection["validation_objective"]["untuned"]
    assert "duty-cycled" in result["test"]["tuned"]["controller"]
    tuned = json.loads((out / "tuned_scenario.json").read_text())
    assert tuned["needle"]["k1"] == data["needle"]["k1"]  # a scenario file holds FL's gains: left as they were
    output = capsys.readouterr().out
    assert "controller duty" in output and "at gain " in output and "heading_gain" in output
    # The checkpoint is duty cycling's: resuming it as sliding mode is refused before anything compiles.
    with pytest.raises(SystemExit) as exit_info:
        tune.main([*flags, "--controller", "smc", "--resume"])
    assert exit_info.value.code == 2
    assert "optimize_gains: error:" in capsys.readouterr().err
    assert not math.isnan(selection["validation_objective"]["tuned"])
