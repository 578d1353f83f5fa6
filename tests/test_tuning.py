"""Objectives, obstacles and the tuning library: gradients against finite differences, descent."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import jax.flatten_util
import optax
import pytest

import jneedle
from jneedle import objectives, obstacles, scenarios, tuning


def test_cylinder_signed_distance_against_brute_force(rng):
    center, axis, radius, length = np.array([1.0, -2.0, 0.5]), np.array([0.3, 1.0, -0.2]), 2.0, 6.0
    unit = axis / np.linalg.norm(axis)
    finite = obstacles.Cylinder(center, axis, radius, length).check()
    infinite = obstacles.Cylinder(center, axis, radius).check()
    # Dense samples of the finite cylinder's surface (side and caps).
    basis = np.linalg.svd(unit[None])[2][1:]
    angles = np.linspace(0, 2 * np.pi, 181)
    ring = np.cos(angles)[:, None] * basis[0] + np.sin(angles)[:, None] * basis[1]
    side = [center + h * unit + radius * ring for h in np.linspace(-length / 2, length / 2, 121)]
    caps = [center + s * length / 2 * unit + r * ring for s in (-1, 1) for r in np.linspace(0, radius, 41)]
    surface = np.concatenate(side + caps)
    queries = np.stack([center + rng.normal(size=3) * 4 for _ in range(20)])
    # All 20 points in one jitted call per cylinder (one program for both: they differ only in values); point
    # by point, the first eager call compiled every op of the distance (0.9 s).
    signed_distances = jax.jit(lambda cylinder, points: jax.vmap(cylinder.signed_distance)(points))
    finite_distances = np.asarray(signed_distances(finite, queries))
    infinite_distances = np.asarray(signed_distances(infinite, queries))
    for p, finite_distance, infinite_distance in zip(queries, finite_distances, infinite_distances):
        brute = np.min(np.linalg.norm(surface - p, axis=1))
        offset = p - center
        along = offset @ unit
        inside = abs(along) < length / 2 and np.linalg.norm(offset - along * unit) < radius
        np.testing.assert_allclose(finite_distance, -brute if inside else brute, atol=0.05)
        radial = np.linalg.norm(offset - along * unit) - radius
        np.testing.assert_allclose(infinite_distance, radial, atol=1e-12)
    with pytest.raises(ValueError, match="`radius`"):
        obstacles.Cylinder(center, axis, -1.0).check()
    with pytest.raises(ValueError, match="`axis`"):
        obstacles.Cylinder(center, np.zeros(3), 1.0).check()


def _trajectory_through(points):
    """A Trajectory-like object with given tip positions, all rows active."""
    points = jnp.asarray(points)
    n = points.shape[0]
    zeros = jnp.zeros(n)
    state = jnp.concatenate([points, jnp.zeros((n, 2))], axis=1)
    return jneedle.Trajectory(time=zeros, state=state, state_estimate=state, omega=zeros, omega_raw=zeros, u=zeros,
                              s=zeros, dn=zeros, db=zeros, distance=zeros, z2=zeros, z3=zeros, u1=zeros, u2=zeros,
                              a11=zeros, a12=zeros, alignment=zeros + 1, active=jnp.ones(n, bool), status=jnp.asarray(1))


def test_soft_clearance_bounds_the_true_minimum_within_its_bias():
    sphere = obstacles.Sphere(jnp.array([70.0, 0.0, 0.0]), 5.0)
    xs = np.linspace(0, 140, 141)
    points = np.stack([xs, 8 + 0.01 * (xs - 70) ** 2, 0 * xs], axis=1)
    trajectory = _trajectory_through(points)
    true = float(np.min(np.linalg.norm(points - [70, 0, 0], axis=1)) - 5)
    # Jitted: one program for the three biases (eager, each op of the first call compiled a program of its own).
    soft_clearance = jax.jit(objectives.soft_clearance)
    for bias in (0.01, 0.05, 0.5):
        soft = float(soft_clearance(trajectory, (sphere,), bias))
        assert true - bias - 1e-12 <= soft <= true + 1e-12
    assert float(soft_clearance(trajectory, (), 0.05)) >= 1e5


@pytest.mark.parametrize("rows", [141, 20_000])
def test_clearance_penalty_bias_at_the_margin_is_below_a_tenth_of_a_mm(rows):
    """The issue's bar: penalty at margin + 0.2 mm <= 1e-3 of its value at margin - 1 mm, whatever the row count.

    Worst case for a soft minimum: every row at the same distance (its
    ``T log(rows)`` bias is largest); and a realistic pass, a shaft whose
    closest approach is one point.
    """
    weights = objectives.LossWeights()
    margin = float(weights.margin)
    sphere = obstacles.Sphere(jnp.array([0.0, 0.0, 0.0]), 3.0)

    @jax.jit  # one program for the four calls below (eager, every op compiled a program of its own: 2-3 s)
    def terms_through(points):
        return objectives.loss_terms(jneedle.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=1.0),
                                     _trajectory_through(points), target=jnp.zeros(3), obstacles=(sphere,),
                                     omega_max=10.0, weights=weights)

    def penalty(clearance, shape):
        offset = 3.0 + clearance  # from the centre: the closest row is `clearance` from the surface
        xs = np.zeros(rows) if shape == "flat" else np.linspace(-70, 70, rows)
        points = np.stack([xs, np.full(rows, offset), np.zeros(rows)], axis=1)
        terms = terms_through(points)
        return float(terms["clearance_penalty"]), float(terms["soft_clearance"])

    for shape in ("flat", "pass"):
        above, soft_above = penalty(margin + 0.2, shape)
        below, soft_below = penalty(margin - 1.0, shape)
        assert below > 0.9  # linear in the violation (~1 mm)
        assert above <= 1e-3 * below, (shape, above, below)
        # the soft minimum sits at most the configured 0.05 mm below the exact one
        assert margin + 0.2 - 0.05 - 1e-9 <= soft_above <= margin + 0.2 + 1e-9
        assert margin - 1.0 - 0.05 - 1e-9 <= soft_below <= margin - 1.0 + 1e-9
    clearance_penalty = jax.jit(objectives.clearance_penalty)  # one program for both calls
    assert float(clearance_penalty(2.0 + 10 * 0.02, 2.0, 0.02)) < 1e-5  # clear by 10 h
    np.testing.assert_allclose(float(clearance_penalty(-1.0, 2.0, 0.02)), 3.0, rtol=1e-6)


def _reaching_bezier(bend):
    """A Bezier along the needle's entry heading (theta0 = 0.3) that turns by `bend` mm in y."""
    heading = np.array([math.cos(0.3), math.sin(0.3), 0.0])
    points = np.array([[0, 0, 0], 16 * heading, 32 * heading + [0, bend, 0], [60, 18 + 2 * bend, 0],
                       [80, 22 + 2 * bend, 0]], dtype=float)
    return jneedle.Bezier(jnp.asarray(points))


def test_reach_penalty_is_zero_when_reachable_and_matches_the_exact_check():
    start = jnp.array([0.0, 0, 0, 0, 0.3])
    # Jitted: one program for both paths (eager, every op of the penalty compiled a program of its own: 3 s).
    reach_penalty = jax.jit(objectives.reach_penalty)
    for bend, reachable in ((-2.0, True), (8.0, False)):
        path = _reaching_bezier(bend)
        exact = scenarios.turning_limit(path, start, 0.0018 * 0.9)
        assert (exact is None) == reachable
        value = float(reach_penalty(path, start, 0.0018, margin=0.1))
        assert (value == 0.0) == reachable, (bend, value)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_reach_penalty_gradient_matches_finite_differences():
    start = jnp.array([0.0, 0, 0, 0, 0.3])
    points = _reaching_bezier(8.0).control_points

    def penalty(free):
        return objectives.reach_penalty(jneedle.Bezier(points.at[2:4].set(free)), start, 0.0018, margin=0.1)

    free = points[2:4]
    # One compiled program for the gradient and the differences (op by op, ~100 small ones).
    value_and_grad = jax.jit(jax.value_and_grad(penalty))
    gradient = np.asarray(value_and_grad(free)[1])
    assert np.abs(gradient).max() > 1e-3
    h = 1e-6
    for index in np.ndindex(free.shape):
        fd = (float(value_and_grad(free.at[index].add(h))[0])
              - float(value_and_grad(free.at[index].add(-h))[0])) / (2 * h)
        np.testing.assert_allclose(gradient[index], fd, rtol=1e-5, atol=1e-9)


def test_bezier_from_arc_keeps_entry_and_fits():
    scenario = scenarios.obstacle()
    bezier = tuning.bezier_from_path(scenario.path, degree=6)
    points = np.asarray(bezier.control_points)
    np.testing.assert_allclose(points[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(points[-1], [140.0, 0.0, 0.0], atol=1e-9)
    tangent = (points[1] - points[0]) / np.linalg.norm(points[1] - points[0])
    np.testing.assert_allclose(tangent, np.asarray(scenario.path.geometry(0.0).tangent), atol=1e-12)
    samples = np.asarray(jax.jit(lambda curve: curve.sample(101))(bezier))  # one program (eager: 1.2 s of them)
    centre = np.array([70.0, -math.sqrt(130**2 - 70**2), 0.0])
    assert np.max(np.abs(np.linalg.norm(samples - centre, axis=1) - 130.0)) < 0.05  # mm


def _small_problem(batch=2, num_steps=200, k1=0.04, k2=0.4, offset_std=0.5, heading_std=0.05, checkpoint=True):
    """A short insertion (2 mm) along the line scenario, as a quintic Bezier.

    Soft gains and perturbed headings keep the closed loop out of its chaotic
    regime (stiff gains spin the needle at the limit, where gradients explode
    and finite differences cannot resolve them).
    """
    scenario = scenarios.straight_line()
    bezier = tuning.bezier_from_path(scenario.path, degree=5)
    # The plant is centred on the controller's belief: a 10 % curvature mismatch would set a tracking floor
    # that soft gains cannot beat, and these tests are about the gradients.
    scenario = jneedle.Scenario(name="short", path=bezier, q0=scenario.q0, kappa=scenario.kappa_hat,
                                kappa_hat=scenario.kappa_hat, v=scenario.v, dt=scenario.dt,
                                omega_max=scenario.omega_max, k1=k1, k2=k2, target=scenario.target,
                                target_depth=scenario.target_depth,
                                obstacles=(obstacles.Sphere(jnp.array([70.0, 3.0, 0.0]), 2.0),), num_steps=num_steps)
    points = bezier.control_points
    problem = tuning.TuningProblem(scenario=scenario, head=points[:2], tail=points[-1:],
                                   uncertainty=tuning.Uncertainty(offset_std=offset_std, heading_std=heading_std),
                                   weights=objectives.LossWeights(target=0.0), tune="both", batch=batch,
                                   checkpoint=checkpoint)
    return problem, tuning.initial_params(bezier, {"k1": k1, "k2": k2})


#: ``((loss, aux), grad)`` of the batch loss; the problem is an argument, so problems that differ only in values
#: (uncertainty, damping) share one compilation (`checkpoint`, `batch` and the horizon are static).
_loss_value_and_grad = jax.jit(jax.value_and_grad(tuning.loss_and_metrics, has_aux=True))


@pytest.mark.slow
def test_loss_gradient_matches_finite_differences_with_and_without_checkpoint():
    key = jax.random.key(3)
    gradients = []
    for checkpoint in (True, False):
        problem, params = _small_problem(checkpoint=checkpoint)
        gradients.append(_loss_value_and_grad(params, key, problem)[1])
    # The forward pass does not depend on `checkpoint`: one finite-difference
    # check, and the two gradients must agree. The differences take the loss
    # from the program already compiled (no separate forward one).
    def loss(p):
        return _loss_value_and_grad(p, key, problem)[0][0]

    flat, unravel = jax.flatten_util.ravel_pytree(params)
    flat_grad = jax.flatten_util.ravel_pytree(gradients[0])[0]
    assert np.all(np.isfinite(flat_grad))
    for index in (0, 1, 2, 5, len(flat) - 1):
        h = 1e-5 * max(1.0, abs(float(flat[index])))
        plus = loss(unravel(flat.at[index].add(h)))
        minus = loss(unravel(flat.at[index].add(-h)))
        fd = (float(plus) - float(minus)) / (2 * h)
        np.testing.assert_allclose(float(flat_grad[index]), fd, rtol=1e-4, atol=1e-9)
    for a, b in zip(jax.tree.leaves(gradients[0]), jax.tree.leaves(gradients[1])):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)


@pytest.mark.slow
def test_gradients_finite_at_singular_points():
    """Needle exactly on a straight (collinear-Bezier) path, rotation saturated (exact law, no damping)."""
    problem, params = _small_problem(offset_std=0.0)
    problem = tuning.TuningProblem(scenario=problem.scenario, head=problem.head, tail=problem.tail,
                                   uncertainty=tuning.Uncertainty(offset_std=0.0, heading_std=0.0),
                                   weights=problem.weights, damping=0.0, tune="both", batch=2)
    # The same static structure as the finite-difference test's checkpointed problem: one program for both.
    (value, aux), grad = _loss_value_and_grad(params, jax.random.key(0), problem)
    assert np.isfinite(float(value))
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(grad))
    assert float(aux["w_effort"]) > 0.1 * float(problem.weights.effort)  # the rotation saturates (duty cycling)


@pytest.mark.slow
def test_a_few_dozen_steps_lower_the_loss_and_usually_halve_it():
    """Soft starting gains converge slowly from 0.5 mm off; 30 Adam steps on log-gains help.

    The landscape is not convex: from these gains, on some batches Adam finds
    the well-damped basin (loss / 10), on others it drifts to an underdamped
    one (k2 -> 0, loss - 20 %). Over four batches every run descends and at
    least two halve the loss (measured: 4 of 4 descend, 2 halve).
    """
    problem, params0 = _small_problem(batch=2, num_steps=1000, k1=0.002, k2=0.1, offset_std=0.5)
    start_path = params0["path"]
    optimizer = tuning.make_optimizer("gains", lr_gains=0.2)
    update = tuning.make_update(problem, optimizer)
    ratios = []
    for seed in range(4):
        params, state, key = params0, optimizer.init(params0), jax.random.key(seed)
        losses = []
        for _ in range(31):
            params, state, metrics = update(params, state, key)
            losses.append(float(metrics["loss"]))
        # The loss an update reports is that of the parameters it starts from: the
        # 31st reports the loss after 30 steps (no extra compilation).
        assert np.all(np.isfinite(losses))
        ratios.append(losses[-1] / losses[0])
        np.testing.assert_array_equal(params["path"], start_path)  # the path group is frozen
    assert max(ratios) < 1.0, ratios
    assert sum(ratio < 0.5 for ratio in ratios) >= 2, ratios


def test_optimizer_rejects_unknown_choice():
    with pytest.raises(ValueError, match="`tune`"):
        tuning.make_optimizer("everything")
    assert isinstance(tuning.make_optimizer("both"), optax.GradientTransformation)


def test_curvature_penalty_is_a_hinge_at_the_limit():
    arc = jneedle.Arc(start=[0.0, 0, 0], tangent=[1.0, 0, 0], bend=[0.0, 1, 0], radius=100.0, length=50.0)  # c = 0.01
    curvature_penalty = jax.jit(objectives.curvature_penalty)  # one program for the three limits
    assert float(curvature_penalty(arc, 0.02)) < 1e-5
    np.testing.assert_allclose(float(curvature_penalty(arc, 0.005)), 1.0, rtol=1e-6)  # c / c_max - 1
    np.testing.assert_allclose(float(curvature_penalty(arc, 0.01)), 0.05 * math.log(2), rtol=1e-9)
