"""The tuner can be trusted: validation selection never ends worse than the start, infeasible paths are never
returned, the uncertainty is centred on the scenario's plant, planning problems are feasible by construction."""

import dataclasses
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jneedle
from jneedle import checkpoints, objectives, planning, scenarios, tuning


def _state(params, objective=math.inf):
    return checkpoints.TuningState(step=0, params=params, opt_state=(), best_params=params, best_step=-1,
                                   best_objective=objective)


def test_selection_keeps_the_start_when_every_step_is_worse():
    """A synthetic run whose every step raises the validation objective returns its start (ties keep the earlier)."""
    def update(params, opt_state, key):
        return params + 1.0, opt_state, {"loss": params}

    def validate(params, step):
        return {"objective": float(params) ** 2, "feasible": True}

    state = tuning.optimize(update, _state(jnp.asarray(0.0), objective=0.0), steps=6, key=jax.random.key(0),
                            validate_fn=validate, validate_every=1)
    assert state.step == 6 and float(state.params) == 6.0
    assert state.best_step == -1 and state.best_objective == 0.0  # the untuned candidate, seeded by the caller
    state = tuning.optimize(update, _state(jnp.asarray(0.0)), steps=6, key=jax.random.key(0), validate_fn=validate,
                            validate_every=2)
    assert state.best_step == 0 and float(state.best_params) == 0.0
    assert [record["step"] for record in state.validation] == [0, 2, 4, 6]


def test_selection_picks_the_best_feasible_iterate_and_skips_infeasible_ones():
    def update(params, opt_state, key):
        return params + 1.0, opt_state, {"loss": params}

    def validate(params, step):  # better and better, but steps 3 to 5 are infeasible
        feasible = step not in (3, 4, 5)
        return {"objective": 10.0 - step if feasible else math.inf, "feasible": feasible}

    state = tuning.optimize(update, _state(jnp.asarray(0.0), objective=9.5), steps=5, key=jax.random.key(0),
                            validate_fn=validate)
    assert state.best_step == 2 and state.best_objective == 8.0


def _short_two_obstacles(num_steps=300):
    """The default scenario cut to 3 mm of insertion (a straight-ish start near the first obstacle: none binds)."""
    return dataclasses.replace(scenarios.two_obstacles(), num_steps=num_steps)


@pytest.mark.slow
def test_a_run_that_only_gets_worse_returns_the_untuned_setup():
    """The real validation, a run forced to get worse (each step pulls the path's first free control point 4 mm
    further off the needles' heading, in +y, so they track it worse): the untuned scenario is returned, and the
    test batch sees exactly its numbers."""
    scenario = _short_two_obstacles()
    problem, params = tuning.problem_from_scenario(scenario, batch=2, weights=objectives.LossWeights(target=0.0))

    def update(params, opt_state, key):
        return dict(params, path=params["path"].at[0, 1].add(4.0)), opt_state, {"loss": 0.0}

    needles = tuning.sample_conditions(jax.random.key(1), scenario, problem.uncertainty, 8)
    start = tuning.validate(problem, tuning.untuned_setup(problem), needles)
    state = checkpoints.TuningState(step=0, params=params, opt_state=(), best_params=params, best_step=-1,
                                    best_objective=start["objective"])
    state = tuning.optimize(
        update, state, steps=3, key=jax.random.key(0), validate_every=1,
        validate_fn=lambda p, step: tuning.validate(problem, tuning.params_setup(problem, p), needles))
    fit = next(record["objective"] for record in state.validation if record["step"] == 0)
    later = [record["objective"] for record in state.validation if record["step"] >= 1]
    # Every step really is worse, than the start and than the step before, by far more than round-off
    # (measured: +4.5 %, +9.3 %, +14 % over the untuned objective; the step-0 Bezier fit is within 5e-5 of it).
    assert len(later) == 3 and all(b > 1.02 * a for a, b in zip([fit] + later, later))
    assert later[0] > 1.02 * start["objective"]
    selected = tuning.selected_setup(problem, state)
    assert state.best_step <= 0 and state.best_objective <= start["objective"]
    assert selected.gains == pytest.approx({"k1": float(scenario.k1), "k2": float(scenario.k2)})
    if state.best_step == -1:
        assert selected.path is scenario.path
        # The needles and rows of test_evaluate_thins_the_rows_it_keeps_and_nothing_else: its program, compiled once.
        before, _ = tuning.evaluate(problem, tuning.untuned_setup(problem), jax.random.key(2), 3, keep_every=5)
        after, _ = tuning.evaluate(problem, selected, jax.random.key(2), 3, keep_every=5)
        np.testing.assert_array_equal(after.objective, before.objective)


def test_infeasibility_names_an_out_of_reach_path_and_accepts_the_scenarios_own():
    scenario = scenarios.two_obstacles()
    problem, _ = tuning.problem_from_scenario(scenario, batch=2)
    assert tuning.infeasibility(problem, scenario.path) is None
    hooked = np.asarray(tuning.bezier_from_path(scenario.path).control_points).copy()
    hooked[2] += [0.0, 0.0, 80.0]  # a hook up: the path turns faster than the needle can
    reason = tuning.infeasibility(problem, jneedle.Bezier(jnp.asarray(hooked)))
    assert reason is not None and "out of reach of the stiffest plant" in reason
    nan_path = jneedle.Bezier(jnp.asarray(hooked).at[2, 0].set(jnp.nan))
    assert "non-finite" in tuning.infeasibility(problem, nan_path)


def test_uncertainty_is_centred_on_the_scenarios_plant_not_the_controllers_belief():
    scenario = scenarios.two_obstacles()  # kappa 0.002, kappa_hat 0.0022
    uncertainty = tuning.Uncertainty(kappa_spread=0.1)
    kappa = np.asarray(tuning.sample_conditions(jax.random.key(0), scenario, uncertainty, 4096)["kappa"])
    assert 0.0018 <= kappa.min() and kappa.max() <= 0.0022
    np.testing.assert_allclose(kappa.mean(), 0.002, rtol=0.005)
    assert tuning.kappa_range(scenario, uncertainty) == pytest.approx((0.0018, 0.0022))


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_straight_planning_start_leaves_along_the_heading_and_ends_at_the_target():
    problem = planning.planning_problem(3)
    bezier = tuning.straight_bezier(problem.scenario.q0, problem.scenario.target, degree=5)
    points = np.asarray(bezier.control_points)
    heading = np.asarray(jneedle.tip_direction(problem.scenario.q0))
    np.testing.assert_allclose(points[0], np.asarray(problem.scenario.q0[:3]), atol=1e-12)
    np.testing.assert_allclose((points[1] - points[0]) / np.linalg.norm(points[1] - points[0]), heading, atol=1e-12)
    np.testing.assert_allclose(points[-1], np.asarray(problem.scenario.target), atol=1e-12)
    # points 1 .. 5 on one segment
    segment = points[-1] - points[1]
    for point in points[2:-1]:
        offset = point - points[1]
        np.testing.assert_allclose(np.linalg.norm(np.cross(offset, segment)), 0.0, atol=1e-9)


# Jitted: one program per path kind, not a compile per eager operation (72 of them for the penalty).
_sample = jax.jit(lambda path: path.sample(4001))
_reach_penalty = jax.jit(objectives.reach_penalty)


def _assert_start_is_hard_and_detour_clear(problem, straight_gap):
    """1 to 3 spheres, each within ``straight_gap`` mm of the straight start, each cleared by the detour."""
    scenario = problem.scenario
    assert 1 <= len(scenario.obstacles) <= 3
    straight = np.asarray(_sample(scenario.path))
    detour = np.asarray(_sample(problem.detour))
    for sphere in scenario.obstacles:
        centre, radius = np.asarray(sphere.center), float(sphere.radius)
        assert np.min(np.linalg.norm(straight - centre, axis=1)) - radius <= straight_gap + 1e-9
        assert np.min(np.linalg.norm(detour - centre, axis=1)) - radius >= planning.DETOUR_CLEARANCE - 1e-3


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
@pytest.mark.parametrize("seed", range(8))
def test_planning_problems_are_hard_for_the_straight_start_and_have_a_feasible_detour(seed):
    problem = planning.planning_problem(seed)
    scenario = problem.scenario
    _assert_start_is_hard_and_detour_clear(problem, straight_gap=1.0)
    tuner, _ = tuning.problem_from_scenario(scenario, batch=2, init="straight")
    assert tuning.infeasibility(tuner, problem.detour) is None
    # the detour is within the tuner's reach constraint, margin included
    kappa_min = tuning.kappa_range(scenario, tuner.uncertainty)[0]
    assert float(_reach_penalty(problem.detour, scenario.q0, kappa_min, margin=0.1)) < 1e-20  # round-off at the entry
    again = planning.planning_problem(seed)
    np.testing.assert_array_equal(np.asarray(again.detour.control_points), np.asarray(problem.detour.control_points))


@pytest.mark.parametrize("seed", range(4))
def test_6dof_planning_problems_have_a_detour_a_real_needle_can_follow(seed):
    """reach="6dof": the detour bends less than the stiffest needle (less the reach margin), clears by 3 mm."""
    problem = planning.planning_problem(seed, reach="6dof")
    scenario = problem.scenario
    assert scenario.name == f"planning-6dof-{seed}"
    kappa_min = float(scenario.kappa) * 0.9 * 0.9  # kappa_spread and reach_margin, 10 % each
    assert jneedle.curvature_limit(problem.detour, kappa_min) is None
    _assert_start_is_hard_and_detour_clear(problem, straight_gap=0.5)
    # Within the 6-DOF tuner's reach; the reduced model's (much wider elsewhere) is not guaranteed here.
    tuner, _ = tuning.problem_from_scenario(dataclasses.replace(scenario, path=problem.detour), tune="gains",
                                            batch=2, plant=jneedle.Unicycle())
    assert tuning.infeasibility(tuner, problem.detour) is None
    # The reduced-model problems' detours are not: they bend 6 to 15 times more.
    reduced = planning.planning_problem(seed)
    assert jneedle.curvature_limit(reduced.detour, kappa_min) is not None


def test_planning_problem_rejects_a_bad_seed():
    for seed in (-1, 1.5, True):
        with pytest.raises(ValueError, match="`seed`"):
            planning.planning_problem(seed)
    with pytest.raises(ValueError, match=r"`reach` must be one of \('reduced', '6dof'\), got 'unicycle'"):
        planning.planning_problem(0, reach="unicycle")


def test_straight_init_needs_a_path_to_tune():
    with pytest.raises(ValueError, match="init='straight'"):
        tuning.problem_from_scenario(planning.planning_problem(0).scenario, tune="gains", init="straight")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tuning.problem_from_scenario(planning.planning_problem(0).scenario, init="straight")


def test_no_feasible_candidate_is_refused_not_returned():
    """An out-of-reach untuned path that no step repaired: selection has nothing to return, and says why."""
    scenario = _short_two_obstacles()
    problem, params = tuning.problem_from_scenario(scenario, batch=2)
    state = checkpoints.TuningState(step=3, params=params, opt_state=(), best_params=params, best_step=-1,
                                    best_objective=math.inf,
                                    validation=({"step": -1, "objective": math.inf, "reason": "out of reach"},))
    with pytest.raises(tuning.NoFeasibleCandidate, match="out of reach"):
        tuning.selected_setup(problem, state)
    # Without selection (no best tracked) the last iterate is the answer, labelled so.
    unselected = dataclasses.replace(state, best_params=None)
    assert "not validated" in tuning.selected_setup(problem, unselected).label


def test_a_non_finite_gradient_skips_its_step_instead_of_poisoning_adam():
    optimizer = tuning.make_optimizer("both")
    params = {"gains": {"log_k1": jnp.asarray(1.0), "log_k2": jnp.asarray(2.0)}, "path": jnp.ones((3, 3))}
    state = optimizer.init(params)
    update = jax.jit(optimizer.update)  # as the tuner runs it; one program for both steps
    bad = jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), params)
    updates, state = update(bad, state, params)
    assert all(float(jnp.max(jnp.abs(u))) == 0.0 for u in jax.tree.leaves(updates))
    good = jax.tree.map(jnp.ones_like, params)
    updates, state = update(good, state, params)
    assert all(np.all(np.isfinite(u)) and float(jnp.max(jnp.abs(u))) > 0 for u in jax.tree.leaves(updates))
    assert int(state.total_notfinite) == 1


def test_evaluate_thins_the_rows_it_keeps_and_nothing_else():
    """keep_every thins the row fields only: the final state, the status and the totals stay whole."""
    problem, _ = tuning.problem_from_scenario(_short_two_obstacles(), batch=2)
    _, kept = tuning.evaluate(problem, tuning.untuned_setup(problem), jax.random.key(2), 3, keep_every=5)
    _, every = tuning.evaluate(problem, tuning.untuned_setup(problem), jax.random.key(2), 3, keep_every=1)
    assert kept.last_state.shape == (3, 5) and kept.status.shape == (3,) and kept.rotation.shape == (3,)
    np.testing.assert_array_equal(kept.state, every.state[:, ::5])
    np.testing.assert_array_equal(kept.last_state, every.last_state)
    np.testing.assert_array_equal(kept.final_state, every.state[:, -1])
