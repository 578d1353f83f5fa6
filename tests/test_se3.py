"""The 6-DOF unicycle needle (jneedle.se3) against references that share none of its algebra.

scipy's matrix exponential and DOP853, the exact circle and helix of a screw
motion, the reduced model of jneedle.model, and jax.jacfwd of its rotation.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from jneedle import model, se3
from _reference import fast_jit  # noqa: E402

# Jitted once per module: the tests check values, and op-by-op dispatch would compile every primitive anew.
EXP_TWIST = jax.jit(se3.exp_twist)
UNICYCLE_STEP = jax.jit(se3.unicycle_step)
UNICYCLE_VELOCITY = jax.jit(se3.unicycle_velocity)
BENDING_ANGLE = jax.jit(se3.bending_angle)
REDUCED_BODY_RATES = jax.jit(se3.reduced_body_rates)
ROTATION_MATRIX = jax.jit(model.rotation_matrix)

# Radius of the series branch (se3._series_radius_squared): 0.8 (eps 9!)^(1/8).
RADIUS = {np.float64: 0.8 * (np.finfo(np.float64).eps * 362880.0) ** 0.125,
          np.float32: 0.8 * (np.finfo(np.float32).eps * 362880.0) ** 0.125}


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def twist_matrix(angular, linear):
    """The 4x4 matrix [[hat(w), u], [0, 0]] built by hand (not with se3.hat)."""
    w1, w2, w3 = angular
    matrix = np.zeros((4, 4))
    matrix[:3, :3] = [[0, -w3, w2], [w3, 0, -w1], [-w2, w1, 0]]
    matrix[:3, 3] = linear
    return matrix


@jax.jit
def rollout(position, rotation, v, omegas, kappa, dt):
    """unicycle_step composed over the omegas with one scan; returns every pose after the start."""

    def body(pose, omega):
        pose = UNICYCLE_STEP(*pose, v, omega, kappa, dt)
        return pose, pose

    _, (positions, rotations) = jax.lax.scan(body, (jnp.asarray(position), jnp.asarray(rotation)), omegas)
    return positions, rotations


def pose_ode(v, omega, kappa):
    """The 12-state pose ODE p' = R (v, 0, 0), R' = R hat(w) written with numpy."""
    w_hat = twist_matrix([omega, 0.0, kappa * v], [0, 0, 0])[:3, :3]

    def rhs(_, y):
        rotation = y[3:].reshape(3, 3)
        return np.concatenate([rotation[:, 0] * v, (rotation @ w_hat).ravel()])

    return rhs


# --- 1. the SE(3) exponential -------------------------------------------------------------------------------------


def test_exp_twist_matches_expm(rng):
    worst = 0.0
    # Generic sizes, tiny ones, and just either side of the series switch.
    r = RADIUS[np.float64]
    sizes = [5.0, 2.0, 1.0, 0.3, 1.01 * r, r * (1 + 1e-9), r * (1 - 1e-9), 0.99 * r, 1e-2, 1e-3, 1e-6, 1e-9, 0.0]
    for size in sizes:
        for _ in range(10):
            t = rng.uniform(-2.0, 2.0)
            direction = rng.normal(size=3)
            angular = direction / np.linalg.norm(direction) * size / abs(t)  # |w t| = size
            linear = rng.normal(size=3)
            expected = scipy.linalg.expm(twist_matrix(angular * t, linear * t))
            rotation, translation = EXP_TWIST(angular, linear, t)
            worst = max(worst, np.abs(rotation - expected[:3, :3]).max(), np.abs(translation - expected[:3, 3]).max())
    # Measured 4.4e-15 (at |w t| = 5; below 1e-15 for |w t| <= 1, the series branch included; |u t| up to ~5 mm).
    assert worst < 1e-13, worst


def test_exp_twist_zero_rotation_is_a_translation():
    rotation, translation = EXP_TWIST(jnp.zeros(3), jnp.array([1.0, -2.0, 0.5]), 3.0)
    np.testing.assert_array_equal(rotation, np.eye(3))
    np.testing.assert_array_equal(translation, [3.0, -6.0, 1.5])


def test_hat_is_the_cross_product(rng):
    w, b = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(se3.hat(w) @ b, np.cross(w, b), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(se3.hat(w), -se3.hat(w).T)


# --- 2. the composed step against DOP853 --------------------------------------------------------------------------

TIGHT = dict(method="DOP853", rtol=1e-12, atol=1e-12)


def test_step_matches_solve_ivp_constant_omega(rng):
    position, rotation = rng.normal(size=3), random_rotation(rng)
    v, omega, kappa, dt, steps = 1.5, 1.3, 0.05, 0.1, 100
    positions, rotations = rollout(position, rotation, v, jnp.full(steps, omega), kappa, dt)
    times = dt * np.arange(1, steps + 1)
    solution = scipy.integrate.solve_ivp(pose_ode(v, omega, kappa), (0, times[-1]),
                                         np.concatenate([position, rotation.ravel()]), t_eval=times, **TIGHT)
    position_error = np.abs(positions - solution.y[:3].T).max()
    rotation_error = np.abs(rotations.reshape(steps, 9) - solution.y[3:].T).max()
    # Measured 3.4e-13 mm and 5.1e-12 (DOP853's own error) over 15 mm of insertion.
    assert position_error < 1e-9 and rotation_error < 1e-9, (position_error, rotation_error)


def test_step_matches_solve_ivp_piecewise_constant_omega(rng):
    position, rotation = rng.normal(size=3), random_rotation(rng)
    v, kappa, dt, pieces, steps_per_piece = 1.0, 0.05, 0.1, 20, 5
    omegas = rng.uniform(-3.0, 3.0, pieces)
    positions, rotations = rollout(position, rotation, v, jnp.repeat(omegas, steps_per_piece), kappa, dt)
    # One solve_ivp per piece: the inputs jump between pieces, which DOP853 must not straddle.
    state = np.concatenate([position, rotation.ravel()])
    position_error = rotation_error = 0.0
    for k, omega in enumerate(omegas):
        times = dt * np.arange(1, steps_per_piece + 1)
        solution = scipy.integrate.solve_ivp(pose_ode(v, omega, kappa), (0, times[-1]), state, t_eval=times, **TIGHT)
        rows = slice(k * steps_per_piece, (k + 1) * steps_per_piece)
        position_error = max(position_error, np.abs(positions[rows] - solution.y[:3].T).max())
        rotation_error = max(rotation_error, np.abs(rotations[rows].reshape(-1, 9) - solution.y[3:].T).max())
        state = solution.y[:, -1]
    # Measured 3.6e-13 mm and 5.5e-12.
    assert position_error < 1e-9 and rotation_error < 1e-9, (position_error, rotation_error)


def test_velocity_is_the_derivative_of_the_step(rng):
    position, rotation = rng.normal(size=3), random_rotation(rng)
    v, omega, kappa = 1.2, -0.7, 0.03
    step = fast_jit(jax.jacfwd(lambda t: UNICYCLE_STEP(position, rotation, v, omega, kappa, t)))
    position_rate, rotation_rate = step(0.0)  # the derivative at dt = 0, on the series branch
    expected = UNICYCLE_VELOCITY(position, rotation, v, omega, kappa)
    np.testing.assert_allclose(position_rate, expected[0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(rotation_rate, expected[1], rtol=0, atol=1e-14)
    np.testing.assert_allclose(expected[0], v * rotation[:, 0], rtol=0, atol=1e-15)


# --- 3. closed forms: circle and helix ----------------------------------------------------------------------------


def test_zero_rotation_draws_a_circle_of_radius_one_over_kappa(rng):
    position, rotation = rng.normal(size=3), random_rotation(rng)
    v, kappa, dt, steps = 2.0, 0.02, 0.25, 400  # 200 mm of insertion: 4 rad of arc
    positions, _ = rollout(position, rotation, v, jnp.zeros(steps), kappa, dt)
    angle = kappa * v * dt * np.arange(1, steps + 1)
    # The exact circle in the plane of R e1, R e2, bending toward R e2.
    expected = (position + np.outer(np.sin(angle) / kappa, rotation[:, 0])
                + np.outer((1 - np.cos(angle)) / kappa, rotation[:, 1]))
    error = np.abs(positions - expected).max()
    center = position + rotation[:, 1] / kappa
    radius_error = np.abs(np.linalg.norm(positions - center, axis=1) - 1 / kappa).max()
    out_of_plane = np.abs((positions - position) @ rotation[:, 2]).max()
    # Measured 2.7e-13 mm, 3.3e-13 mm, 2.7e-14 mm (radius 50 mm, 400 steps).
    assert error < 1e-11 and radius_error < 1e-11 and out_of_plane < 1e-11, (error, radius_error, out_of_plane)


def central_derivatives(points, h):
    """First, second and third derivatives at the middle rows by O(h^4) central differences."""
    p = {k: points[3 + k: len(points) - 3 + k] for k in range(-3, 4)}
    first = (p[-2] - 8 * p[-1] + 8 * p[1] - p[2]) / (12 * h)
    second = (-p[-2] + 16 * p[-1] - 30 * p[0] + 16 * p[1] - p[2]) / (12 * h * h)
    third = (p[-3] - 8 * p[-2] + 13 * p[-1] - 13 * p[1] + 8 * p[2] - p[3]) / (8 * h ** 3)
    return first, second, third


def test_constant_rotation_draws_a_helix_of_curvature_kappa_and_torsion_omega_over_v(rng):
    position, rotation = rng.normal(size=3), random_rotation(rng)
    v, omega, kappa, h, steps = 1.0, 0.5, 0.05, 0.01, 3000
    positions, _ = rollout(position, rotation, v, jnp.full(steps, omega), kappa, h)
    positions = np.asarray(positions)
    first, second, third = central_derivatives(positions, h)
    cross = np.cross(first, second)
    curvature = np.linalg.norm(cross, axis=1) / np.linalg.norm(first, axis=1) ** 3
    torsion = np.einsum("ij,ij->i", cross, third) / np.einsum("ij,ij->i", cross, cross)
    curvature_error = np.abs(curvature / kappa - 1).max()
    torsion_error = np.abs(torsion / (omega / v) - 1).max()
    # Measured 1.5e-9 and 2.1e-7 relative (finite-difference error; torsion needs the third derivative).
    assert curvature_error < 1e-7 and torsion_error < 1e-5, (curvature_error, torsion_error)

    # The analytic screw motion (Chasles): the body twist (w, u) is a screw about the axis through
    # w x u / |w|^2 along w, advancing (w.u / |w|) per unit angle-time; radius kappa / (kappa^2 + tau^2).
    w, u = np.array([omega, 0.0, kappa * v]), np.array([v, 0.0, 0.0])
    axis, point = w / np.linalg.norm(w), np.cross(w, u) / (w @ w)
    body = (positions - position) @ rotation  # rows R^T (p - p0): the start's body frame
    relative = body - point
    distance = np.linalg.norm(relative - np.outer(relative @ axis, axis), axis=1)
    tau = omega / v
    radius_error = np.abs(distance - kappa / (kappa ** 2 + tau ** 2)).max()
    times = h * np.arange(1, steps + 1)
    advance_error = np.abs(body @ axis - (w @ u) / np.linalg.norm(w) * times).max()
    # Measured 4.1e-14 mm and 1.2e-12 mm (radius 0.198 mm, 30 mm along the axis in 3000 steps).
    assert radius_error < 1e-12 and advance_error < 1e-11, (radius_error, advance_error)


@pytest.mark.parametrize("omega", [0.0, 0.7, -4.0])
def test_one_big_step_equals_many_small_ones(rng, omega):
    position, rotation = rng.normal(size=3), random_rotation(rng)
    v, kappa, duration, pieces = 1.3, 0.04, 7.0, 1000
    big = UNICYCLE_STEP(position, rotation, v, omega, kappa, duration)
    positions, rotations = rollout(position, rotation, v, jnp.full(pieces, omega), kappa, duration / pieces)
    # Measured up to 1.5e-13 mm and 3.7e-14 over 9.1 mm; back to the start to 2.2e-15 mm.
    assert np.abs(big[0] - positions[-1]).max() < 1e-12
    assert np.abs(big[1] - rotations[-1]).max() < 1e-12
    # Backward in time undoes the step.
    back = UNICYCLE_STEP(*big, v, omega, kappa, -duration)
    np.testing.assert_allclose(back[0], position, rtol=0, atol=1e-13)
    np.testing.assert_allclose(back[1], rotation, rtol=0, atol=1e-13)


# --- 4. NaN safety ------------------------------------------------------------------------------------------------


@jax.jit
def weighted_exp(angular, linear, t):
    """A scalar that depends on every entry of the exponential, with unequal weights."""
    rotation, translation = EXP_TWIST(angular, linear, t)
    weights = jnp.arange(1.0, 10.0, dtype=rotation.dtype).reshape(3, 3)
    return jnp.sum(weights * rotation) + jnp.sum(jnp.array([1.0, -2.0, 3.0], rotation.dtype) * translation)


def flat_weighted_exp(x):
    """weighted_exp of x = (w, u, t), shape (7,)."""
    return weighted_exp(x[:3], x[3:6], x[6])


# Called only at the top level (not under check_grads): cheaply compiled.
FLAT = fast_jit(flat_weighted_exp)
FLAT_GRADIENT = fast_jit(jax.grad(flat_weighted_exp))
FLAT_HESSIAN = fast_jit(jax.hessian(flat_weighted_exp))


# (w, u, t) at w = 0 and either side of the float64 series switch, and a generic point.
SWITCH_POINTS = [np.concatenate([np.array([0.6, -0.8, 0.0]) * size / 0.8, [1.0, 0.3, -0.2], [0.8]])
                 for size in [0.0, RADIUS[np.float64] * (1 - 1e-6), RADIUS[np.float64] * (1 + 1e-6), 0.5]]
FD_STEP = 1e-6


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_exp_twist_values_and_gradients_finite_at_and_near_zero(dtype):
    linear, t = np.array([1.0, 0.3, -0.2], dtype), dtype(0.8)
    direction = np.array([0.6, -0.8, 0.0])
    r = RADIUS[dtype]
    for size in [0.0, 1e-30, 1e-20, 1e-8, 1e-4, r * 0.999, r, r * 1.001, 1.0]:
        angular = (direction * size / t).astype(dtype)
        rotation, translation = EXP_TWIST(angular, linear, t)
        assert rotation.dtype == dtype and translation.dtype == dtype
        assert np.isfinite(rotation).all() and np.isfinite(translation).all(), size
        gradient = FLAT_GRADIENT(np.concatenate([angular, linear, [t]]).astype(dtype))
        assert np.isfinite(gradient).all() and gradient.dtype == dtype, size


def test_exp_twist_gradient_at_zero_is_the_limit():
    # At w = 0: d rotation / d w_i = t hat(e_i) and d translation / d w = -t^2 hat(u) / 2.
    linear, t = np.array([1.0, 0.3, -0.2]), 0.8
    rotation_jacobian, translation_jacobian = fast_jit(jax.jacfwd(se3.exp_twist))(jnp.zeros(3), linear, t)
    for i in range(3):
        np.testing.assert_allclose(rotation_jacobian[..., i], t * np.asarray(se3.hat(np.eye(3)[i])), atol=1e-15)
    np.testing.assert_allclose(translation_jacobian, -0.5 * t * t * np.asarray(se3.hat(linear)), atol=1e-15)
    # The gradient against central differences, at 0 and either side of the series switch.
    for x in SWITCH_POINTS:
        fd_gradient = np.array([(FLAT(x + e) - FLAT(x - e)) / (2 * FD_STEP) for e in np.eye(7) * FD_STEP])
        np.testing.assert_allclose(FLAT_GRADIENT(x), fd_gradient, rtol=0, atol=1e-8)


@pytest.mark.slow
def test_exp_twist_hessian_is_finite_and_right_at_zero():
    # Second order too: the coefficients are series in |w t|^2, smooth at 0 (about 4 s, mostly compiling).
    for x in SWITCH_POINTS:
        fd_hessian = np.array([(FLAT_GRADIENT(x + e) - FLAT_GRADIENT(x - e)) / (2 * FD_STEP)
                               for e in np.eye(7) * FD_STEP])
        np.testing.assert_allclose(FLAT_HESSIAN(x), fd_hessian, rtol=0, atol=1e-7)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_step_jacobian_finite_for_a_straight_insertion(dtype):
    # omega = kappa = 0: the twist's angular part is exactly 0.
    def step(inputs):
        return UNICYCLE_STEP(jnp.zeros(3, dtype), jnp.eye(3, dtype=dtype), *inputs)

    inputs = np.array([2.0, 0.0, 0.0, 0.5], dtype)  # v, omega, kappa, dt
    position_jacobian, rotation_jacobian = fast_jit(jax.jacfwd(step))(inputs)
    assert position_jacobian.dtype == dtype and rotation_jacobian.dtype == dtype
    assert np.isfinite(position_jacobian).all() and np.isfinite(rotation_jacobian).all()
    # d p_y / d kappa = v^2 dt^2 / 2: the bend starts at second order in time.
    np.testing.assert_allclose(position_jacobian[1, 2], 0.5 * 2.0 ** 2 * 0.5 ** 2, rtol=1e-6)
    # d p_x / d v = dt, d R[1, 0] / d kappa = v dt.
    np.testing.assert_allclose(position_jacobian[0, 0], 0.5, rtol=1e-6)
    np.testing.assert_allclose(rotation_jacobian[1, 0, 2], 1.0, rtol=1e-6)


def test_nan_in_any_input_gives_nan():
    angular, linear, t = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), 0.5
    for k in range(3):
        nan_angular = angular.copy()
        nan_angular[k] = np.nan
        rotation, translation = EXP_TWIST(nan_angular, linear, t)
        assert np.isnan(rotation).all() and np.isnan(translation).all()
        nan_linear = linear.copy()
        nan_linear[k] = np.nan
        assert np.isnan(EXP_TWIST(angular, nan_linear, t)[1][k])
    assert all(np.isnan(x).all() for x in EXP_TWIST(angular, linear, np.nan))

    inputs = dict(position=np.zeros(3), rotation=np.eye(3), v=1.0, omega=0.0, kappa=0.0, dt=0.01)
    for name in inputs:
        for value in (np.nan,) if np.ndim(inputs[name]) == 0 else ():
            position, rotation = UNICYCLE_STEP(**{**inputs, name: value})
            assert np.isnan(position).all() and np.isnan(rotation).all(), name
    nan_position = np.array([0.0, np.nan, 0.0])
    assert np.isnan(UNICYCLE_STEP(**{**inputs, "position": nan_position})[0][1])
    nan_rotation = np.eye(3)
    nan_rotation[0, 0] = np.nan
    position, rotation = UNICYCLE_STEP(**{**inputs, "rotation": nan_rotation})
    assert np.isnan(position[0]) and np.isnan(rotation[0, 0])

    assert np.isnan(BENDING_ANGLE(nan_rotation))
    assert np.isnan(BENDING_ANGLE(np.where(np.eye(3, dtype=bool), 1.0, [[0, 0, 0], [np.nan, 0, 0], [0, 0, 0]])))
    assert np.isnan(REDUCED_BODY_RATES(0.0, np.nan, 1.0, 0.002, 1.0)[:2]).all()
    assert np.isnan(UNICYCLE_VELOCITY(nan_position, nan_rotation, 1.0, 0.0, 0.0)[0][0])


def test_bending_angle_and_its_gradient(rng):
    for phi, theta in [(0.3, 0.0), (1.0, 0.4), (-2.0, 1.2), (0.5, 3.0)]:
        np.testing.assert_allclose(BENDING_ANGLE(ROTATION_MATRIX(phi, theta)), theta, rtol=0, atol=1e-15)
    gradient = fast_jit(jax.grad(BENDING_ANGLE))(jnp.eye(3))
    assert np.isfinite(gradient).all()
    # d theta / d theta = 1 away from 0 (through the rotation matrix).
    np.testing.assert_allclose(fast_jit(jax.grad(lambda th: BENDING_ANGLE(ROTATION_MATRIX(0.7, th))))(0.3), 1.0,
                               rtol=1e-14)


# --- 5. orthonormality over long rollouts ----------------------------------------------------------------------------


def orthonormality_drift(dtype, steps, rng):
    omegas = jnp.asarray(rng.uniform(-10.0, 10.0, steps), dtype)

    def body(pose, omega):
        return UNICYCLE_STEP(*pose, dtype(1.0), omega, dtype(0.002), dtype(0.01)), None

    (_, rotation), _ = jax.lax.scan(body, (jnp.zeros(3, dtype), jnp.eye(3, dtype=dtype)), omegas)
    assert rotation.dtype == dtype
    return np.abs(np.asarray(rotation, np.float64).T @ np.asarray(rotation, np.float64) - np.eye(3)).max()


def test_rotation_stays_orthonormal_over_1e5_steps(rng):
    # Measured 1.5e-13 in float64 and 4.6e-5 in float32 (2.4e-5 to 3.7e-5 for three other seeds; asserted loosely:
    # it is round-off's random walk, ~sqrt(steps) eps, with no re-orthonormalization).
    assert orthonormality_drift(np.float64, 100_000, rng) < 1e-10
    assert orthonormality_drift(np.float32, 100_000, rng) < 1e-3


# --- 6. the reduced model agrees to first order in theta -------------------------------------------------------------


REDUCED_ROLLOUT = jax.jit(model.rollout_open_loop)


def position_gap(theta0, omegas, kappa, v=1.0, dt=0.01, phi0=0.3):
    """Max over the rollout of |p_unicycle - p_reduced|, the unicycle spun at the reduced model's omega."""
    q0 = jnp.array([0.0, 0.0, 0.0, phi0, theta0])
    reduced = REDUCED_ROLLOUT(q0, v, omegas, kappa, dt)[1:, :3]
    positions, _ = rollout(jnp.zeros(3), ROTATION_MATRIX(phi0, theta0), v, omegas, kappa, dt)
    return np.linalg.norm(positions - reduced, axis=1).max()


def gap_bound(theta0, omegas, kappa, v=1.0, dt=0.01):
    """docs/plants.md: |dp(T)| <= v int_0^T int_0^s |omega| 2 |sin(theta / 2)| dr ds, maximized over T."""
    steps = len(omegas)
    times = dt * np.arange(steps + 1)
    theta = np.abs(theta0 + kappa * v * times)
    theta_max = np.maximum(theta[:-1], theta[1:])  # theta is linear on each step
    # Inner integral (the orientation gap) at the step ends, then the outer one by the trapezoid rule, which
    # overestimates it: the inner integral is nondecreasing and piecewise linear.
    inner = np.concatenate([[0.0], np.cumsum(np.abs(omegas) * 2 * np.sin(theta_max / 2) * dt)])
    return v * np.sum(0.5 * (inner[:-1] + inner[1:]) * dt)


def test_reduced_model_agrees_to_first_order_in_theta(rng):
    omegas = jnp.asarray(rng.uniform(-10.0, 10.0, 200))  # 200 steps of 0.01 s, |omega| <= omega_max = 10 rad/s
    kappa = 0.002
    thetas = [0.2, 0.1, 0.05, 0.025]
    gaps = [position_gap(theta, omegas, kappa) for theta in thetas]
    ratios = [gaps[i] / gaps[i + 1] for i in range(len(gaps) - 1)]
    # Measured gaps 0.216, 0.110, 0.056, 0.029 mm, ratios 1.97, 1.96, 1.93 (below 2 because theta also grows by
    # kappa v T = 0.004 rad during the 2 s); the bound below is 2.15, 1.08, 0.55, 0.28 mm.
    assert all(1.7 < ratio < 2.3 for ratio in ratios), (gaps, ratios)
    for theta, gap in zip(thetas + [0.0], gaps + [position_gap(0.0, omegas, kappa)]):
        assert gap <= gap_bound(theta, omegas, kappa), (theta, gap)
    # With theta held at theta0 (kappa = 0) the gap is linear in theta0 all the way down and vanishes with it.
    straight = [position_gap(theta, omegas, 0.0) for theta in [0.025, 1e-3, 1e-6, 0.0]]
    np.testing.assert_allclose(straight[1] / straight[0], 1e-3 / 0.025, rtol=1e-3)
    np.testing.assert_allclose(straight[2] / straight[0], 1e-6 / 0.025, rtol=1e-3)
    assert straight[3] < 1e-13, straight  # measured 1.6e-15 mm (and 0.027 mm at theta0 = 0.025)
    # There the unicycle goes straight along e(phi0, theta0) and the reduced model's heading circles the x axis
    # on the cone of half-angle theta0: the gap is at most v sin(theta0) int 2 |sin((phi - phi0) / 2)| dt,
    # hence at most 2 v sin(theta0) T.
    assert straight[0] <= 2 * np.sin(0.025) * 2.0, straight  # 0.027 <= 0.100 mm
    # With kappa > 0 the gap at theta0 = 0 is set by theta's own growth, kappa v T = 0.004 rad (measured 2.1e-3 mm).
    assert position_gap(0.0, omegas, kappa) < 0.05 * gaps[0]


# --- 7. the reduced model's body rates ----------------------------------------------------------------------------


@pytest.mark.parametrize("phi,theta,omega", [(0.3, 0.5, 2.0), (-1.2, 0.0, -7.0), (2.5, 1.4, 0.3)])
def test_reduced_body_rates_match_the_derivative_of_the_rotation(phi, theta, omega):
    kappa, v = 0.002, 1.5

    def orientation(t):
        return ROTATION_MATRIX(phi + omega * t, theta + kappa * v * t)

    rotation, rate = orientation(0.0), jax.jit(jax.jacfwd(orientation))(0.0)
    body = np.asarray(rotation.T @ rate)
    np.testing.assert_allclose(body, -body.T, rtol=0, atol=1e-14)
    vee = np.array([body[2, 1], body[0, 2], body[1, 0]])
    rates = REDUCED_BODY_RATES(phi, theta, omega, kappa, v)
    np.testing.assert_allclose(rates, vee, rtol=0, atol=1e-14)
    np.testing.assert_allclose(rates, [omega * np.cos(theta), -omega * np.sin(theta), kappa * v], rtol=0, atol=1e-15)
    # One step of the reduced model's own rates as a twist reproduces the reduced model's exact step.
    angular = REDUCED_BODY_RATES(phi, theta, omega, kappa, v)
    _, translation = EXP_TWIST(angular, jnp.array([v, 0.0, 0.0]), 1e-3)
    q = jax.jit(model.step)(jnp.array([0.0, 0.0, 0.0, phi, theta]), v, omega, kappa, 1e-3)
    # The rates change with theta within the step, hence only O(dt^3) agreement.
    np.testing.assert_allclose(rotation @ translation, q[:3], rtol=0, atol=1e-8)


class _DtypesOnly:
    """se3's functions under jax.eval_shape (Python floats stay weakly typed there, as in a plain call)."""

    def __getattr__(self, name):
        function = getattr(se3, name)
        return lambda *args: jax.eval_shape(function, *args)


DTYPES_ONLY = _DtypesOnly()


# --- 8. float32, jit and vmap --------------------------------------------------------------------------------------


def test_float32_in_float32_out(rng):
    f32 = np.float32
    # Output dtypes by abstract evaluation (what the plain call returns, without compiling every primitive).
    shapes = DTYPES_ONLY
    position, rotation = rng.normal(size=3).astype(f32), random_rotation(rng).astype(f32)
    assert shapes.hat(position).dtype == f32
    for out in shapes.exp_twist(position, position, 0.3):
        assert out.dtype == f32
    for out in shapes.unicycle_twist(f32(1.0), 0.5, 0.002):
        assert out.dtype == f32
    # Python floats (and float64 scalars) follow the pose's precision.
    for out in shapes.unicycle_step(position, rotation, 1.0, 0.5, np.float64(0.002), 0.01):
        assert out.dtype == f32
    for out in shapes.unicycle_velocity(position, rotation, 1.0, 0.5, 0.002):
        assert out.dtype == f32
    assert shapes.bending_angle(rotation).dtype == f32
    assert shapes.reduced_body_rates(0.1, f32(0.2), 1.0, 0.002, 1.0).dtype == f32
    # Accurate to float32 round-off around its own series switch (0.54).
    for size in [0.0, 1e-3, 0.5, 0.55, 2.0]:
        angular = np.array([0.0, 0.6, 0.8]) * size
        single = EXP_TWIST(angular.astype(f32), np.array([1.0, 2.0, 0.5], f32), f32(1.0))
        double = EXP_TWIST(angular, np.array([1.0, 2.0, 0.5]), 1.0)
        for a, b in zip(single, double):
            assert np.abs(np.asarray(a, np.float64) - b).max() < 1e-6, size


def test_jit_and_vmap_give_the_plain_call(rng):
    positions = rng.normal(size=(4, 3))
    rotations = np.stack([random_rotation(rng) for _ in range(4)])
    omegas = rng.uniform(-10, 10, 4)
    batched = jax.jit(jax.vmap(se3.unicycle_step, in_axes=(0, 0, None, 0, None, None)))(
        positions, rotations, 1.0, omegas, 0.002, 0.01)
    plain = se3.unicycle_step(positions[2], rotations[2], 1.0, omegas[2], 0.002, 0.01)
    for k in range(4):
        once = UNICYCLE_STEP(positions[k], rotations[k], 1.0, omegas[k], 0.002, 0.01)
        for a, b in zip(once, (batched[0][k], batched[1][k])):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
        if k == 2:
            for a, b in zip(once, plain):
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)


def test_wrong_shapes_raise():
    with pytest.raises(ValueError, match="`position` must have shape \\(3,\\)"):
        se3.unicycle_step(np.zeros((2, 3)), np.eye(3), 1.0, 0.0, 0.002, 0.01)
    with pytest.raises(ValueError, match="`omega` must have shape \\(\\)"):
        se3.unicycle_step(np.zeros(3), np.eye(3), 1.0, np.zeros(2), 0.002, 0.01)
    with pytest.raises(ValueError, match="`angular`"):
        se3.exp_twist(np.zeros(4), np.zeros(3), 1.0)
