"""Tests of the reduced needle model (:mod:`jneedle.model`) and :mod:`jneedle.numerics`.

Every reference here is independent of the library: a NumPy right-hand side
integrated by SciPy's DOP853, closed forms written out by hand, NumPy rotation
matrices and Taylor series. Nothing is compared against the code itself except
where the point is an identity of the code (jit/vmap/round trips).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads
from scipy.integrate import solve_ivp

from jneedle import model, numerics
from _reference import fast_jit  # noqa: E402

# ---------------------------------------------------------------------------
# Independent references
# ---------------------------------------------------------------------------

POS_TOL_MM = 1e-6  # required agreement with DOP853 in position (mm)
ANG_TOL_RAD = 1e-9  # required agreement with DOP853 in phi, theta (rad)


def rhs_np(_t, q, v, omega, kappa):
    """Reduced model (paper eq. 6) in plain NumPy."""
    _, _, _, phi, theta = q
    st_ = math.sin(theta)
    return np.array(
        [v * math.cos(theta), v * st_ * math.cos(phi), v * st_ * math.sin(phi), omega, kappa * v]
    )


def dop853_pieces(q0, speeds, omegas, durations, kappa):
    """Integrates piecewise-constant inputs with DOP853, restarting at each change.

    Returns the states at the end of every piece, shape ``(n_pieces, 5)``.
    """
    q = np.asarray(q0, dtype=float)
    out = np.empty((len(durations), 5))
    for i, (v, w, h) in enumerate(zip(speeds, omegas, durations)):
        sol = solve_ivp(
            rhs_np, (0.0, h), q, method="DOP853", rtol=1e-12, atol=1e-12, args=(float(v), float(w), kappa)
        )
        assert sol.success, sol.message
        q = sol.y[:, -1]
        out[i] = q
    return out


def rot_x_np(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z_np(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def direction_np(phi, theta):
    return np.array([math.cos(theta), math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi)])


def sinc_series(x, terms=30):
    """sin(x)/x summed as its Taylor series (no sin/x division, no cancellation for small x)."""
    total, term = 0.0, 1.0
    for n in range(terms):
        total += term
        term *= -x * x / ((2 * n + 2) * (2 * n + 3))
    return total


def dsinc_series(x, terms=30):
    """d/dx sin(x)/x = (x cos x - sin x)/x^2 = sum_{n>=1} (-1)^n 2n x^(2n-1) / (2n+1)!."""
    total = 0.0
    for n in range(1, terms):
        total += (-1) ** n * 2 * n * x ** (2 * n - 1) / math.factorial(2 * n + 1)
    return total


def d2sinc_series(x, terms=30):
    """Second derivative of sin(x)/x as a series."""
    total = 0.0
    for n in range(1, terms):
        total += (-1) ** n * 2 * n * (2 * n - 1) * x ** (2 * n - 2) / math.factorial(2 * n + 1)
    return total


def piecewise_inputs(rng, dt, length_mm, hold_s, v_range, omega_range):
    """Random piecewise-constant (v, omega), each held for a random whole number of steps.

    Returns per-piece arrays (v, omega, n_steps) covering at least ``length_mm`` of insertion.
    """
    speeds, omegas, counts = [], [], []
    inserted = 0.0
    while inserted < length_mm:
        n = max(1, int(round(rng.uniform(*hold_s) / dt)))
        v = rng.uniform(*v_range)
        speeds.append(v)
        omegas.append(rng.uniform(*omega_range))
        counts.append(n)
        inserted += v * n * dt
    return np.array(speeds), np.array(omegas), np.array(counts)


def compare_with_dop853(q0, speeds, omegas, counts, kappa, dt):
    """Rolls out per-step inputs; returns (max position error, max angle error, states) at piece ends."""
    v_steps = np.repeat(speeds, counts)
    w_steps = np.repeat(omegas, counts)
    states = np.asarray(model.rollout_open_loop(jnp.asarray(q0), jnp.asarray(v_steps), jnp.asarray(w_steps), kappa, dt))
    assert states.shape == (len(w_steps) + 1, 5)
    np.testing.assert_array_equal(states[0], q0)
    reference = dop853_pieces(q0, speeds, omegas, counts * dt, kappa)
    at_boundaries = states[np.cumsum(counts)]
    pos_err = np.max(np.abs(at_boundaries[:, :3] - reference[:, :3]))
    ang_err = np.max(np.abs(at_boundaries[:, 3:] - reference[:, 3:]))
    return pos_err, ang_err, states


# ---------------------------------------------------------------------------
# 1. Open loop vs DOP853
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("dt", [0.001, 0.01, 0.05])
def test_open_loop_matches_dop853_piecewise(rng, dt):
    q0 = np.array([0.0, 0.0, 0.0, 0.3, 0.1])
    kappa = 0.002
    # 145 mm of needle inserted reaches a depth x of at least 140 mm.
    speeds, omegas, counts = piecewise_inputs(rng, dt, 145.0, (0.5, 1.0), (1.0, 2.0), (-10.0, 10.0))
    assert 100 <= len(counts) <= 300
    pos_err, ang_err, states = compare_with_dop853(q0, speeds, omegas, counts, kappa, dt)
    assert states[-1, 0] >= 140.0
    assert pos_err < POS_TOL_MM, pos_err
    assert ang_err < ANG_TOL_RAD, ang_err


def test_open_loop_matches_dop853_large_curvature_negative_rotation(rng):
    """kappa = 0.02 /mm (radius 50 mm, theta passes pi/2), only negative omegas."""
    q0 = np.array([1.0, -2.0, 0.5, -0.7, 0.1])
    kappa, dt = 0.02, 0.01
    speeds, omegas, counts = piecewise_inputs(rng, dt, 140.0, (0.5, 1.0), (1.0, 2.0), (-10.0, -0.5))
    pos_err, ang_err, states = compare_with_dop853(q0, speeds, omegas, counts, kappa, dt)
    assert states[-1, 4] > math.pi / 2  # bent past perpendicular: sin/cos branches all exercised
    assert pos_err < POS_TOL_MM, pos_err
    assert ang_err < ANG_TOL_RAD, ang_err


def test_open_loop_matches_dop853_new_omega_every_step(rng):
    """A fresh random omega (and speed) at every step of 0.05 s."""
    q0 = np.array([0.0, 0.0, 0.0, 0.0, 0.1])
    kappa, dt = 0.002, 0.05
    speeds, omegas, counts = piecewise_inputs(rng, dt, 145.0, (dt, dt), (3.0, 5.0), (-10.0, 10.0))
    assert np.all(counts == 1)
    pos_err, ang_err, states = compare_with_dop853(q0, speeds, omegas, counts, kappa, dt)
    assert states[-1, 0] >= 140.0
    assert pos_err < POS_TOL_MM, pos_err
    assert ang_err < ANG_TOL_RAD, ang_err


@pytest.mark.parametrize(
    "v, omega, kappa",
    [
        (2.0, 3.0, 0.002),  # generic constant rotation
        (2.0, 0.04, 0.02),  # resonance kappa v = omega: one sinc argument is 0
        (2.0, -0.04, 0.02),  # resonance kappa v = -omega
        (1.5, -10.0, 0.02),
    ],
)
def test_constant_rotation_one_long_piece(v, omega, kappa):
    """A single exact `step` over 40 s and a 4000-step rollout agree with one DOP853 piece."""
    q0 = np.array([0.5, -1.0, 2.0, 0.4, 0.1])
    total = 40.0
    reference = dop853_pieces(q0, [v], [omega], [total], kappa)[0]
    one_step = np.asarray(model.step(jnp.asarray(q0), v, omega, kappa, total))
    np.testing.assert_allclose(one_step[:3], reference[:3], rtol=0, atol=POS_TOL_MM)
    np.testing.assert_allclose(one_step[3:], reference[3:], rtol=0, atol=ANG_TOL_RAD)
    rollout = np.asarray(model.rollout_open_loop(jnp.asarray(q0), v, jnp.full(4000, omega), kappa, total / 4000))
    np.testing.assert_allclose(rollout[-1, :3], reference[:3], rtol=0, atol=POS_TOL_MM)
    np.testing.assert_allclose(rollout[-1, 3:], reference[3:], rtol=0, atol=ANG_TOL_RAD)


# ---------------------------------------------------------------------------
# 2. Invariant sin(theta) - kappa x
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("kappa", [0.002, 0.02])
def test_invariant_sin_theta_minus_kappa_x(rng, kappa):
    n = 14_000
    dt = 0.01
    q0 = jnp.array([3.0, 1.0, -2.0, 0.2, 0.1])
    omegas = rng.uniform(-10.0, 10.0, n)
    speeds = rng.uniform(0.5, 1.5, n)  # about 140 mm of insertion
    states = np.asarray(model.rollout_open_loop(q0, jnp.asarray(speeds), jnp.asarray(omegas), kappa, dt))
    invariant = np.sin(states[:, 4]) - kappa * states[:, 0]
    drift = np.max(np.abs(invariant - invariant[0]))
    assert drift < 1e-12, drift
    # theta is linear in the inserted length, phi is the integral of omega.
    theta_expected = 0.1 + kappa * np.concatenate([[0.0], np.cumsum(speeds * dt)])
    np.testing.assert_allclose(states[:, 4], theta_expected, rtol=0, atol=1e-12)
    phi_expected = 0.2 + np.concatenate([[0.0], np.cumsum(omegas * dt)])
    np.testing.assert_allclose(states[:, 3], phi_expected, rtol=0, atol=1e-11)


# ---------------------------------------------------------------------------
# 3. Closed forms
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("phi0, theta0", [(0.0, 0.1), (1.1, 0.1), (-2.5, 0.7), (0.4, 0.0)])
def test_zero_rotation_traces_circle(phi0, theta0):
    kappa, v, dt, n = 0.002, 2.0, 0.05, 2000  # 200 mm of arc on a 500 mm radius
    p0 = np.array([1.0, -3.0, 2.0])
    q0 = jnp.array([*p0, phi0, theta0])
    states = np.asarray(model.rollout_open_loop(q0, v, jnp.zeros(n), kappa, dt))
    p = states[:, :3]
    e0 = direction_np(phi0, theta0)
    bend = np.array([-math.sin(theta0), math.cos(theta0) * math.cos(phi0), math.cos(theta0) * math.sin(phi0)])
    binormal = np.cross(e0, bend)
    centre = p0 + bend / kappa
    np.testing.assert_allclose(np.linalg.norm(p - centre, axis=1), 1 / kappa, rtol=0, atol=1e-10)
    np.testing.assert_allclose((p - p0) @ binormal, 0.0, rtol=0, atol=1e-10)
    # Closed form of the arc, angles.
    t = dt * np.arange(n + 1)
    theta = theta0 + kappa * v * t
    radial = (math.cos(theta0) - np.cos(theta)) / kappa
    expected = np.stack(
        [
            p0[0] + (np.sin(theta) - math.sin(theta0)) / kappa,
            p0[1] + radial * math.cos(phi0),
            p0[2] + radial * math.sin(phi0),
        ],
        axis=1,
    )
    np.testing.assert_allclose(p, expected, rtol=0, atol=1e-10)
    np.testing.assert_allclose(states[:, 4], theta, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(states[:, 3], phi0)
    # One exact step over the whole arc lands on the same point.
    one = np.asarray(model.step(q0, v, 0.0, kappa, n * dt))
    np.testing.assert_allclose(one[:3], expected[-1], rtol=0, atol=1e-10)


def test_phi_is_linear_in_time_for_constant_rotation():
    q0 = jnp.array([0.0, 0.0, 0.0, 0.3, 0.1])
    omega, dt, n = 7.3, 0.01, 1000
    states = np.asarray(model.rollout_open_loop(q0, 1.0, jnp.full(n, omega), 0.002, dt))
    np.testing.assert_allclose(states[:, 3], 0.3 + omega * dt * np.arange(n + 1), rtol=1e-13, atol=1e-13)
    one = np.asarray(model.step(q0, 1.0, omega, 0.002, n * dt))
    np.testing.assert_allclose(one[3], 0.3 + omega * n * dt, rtol=1e-15, atol=0)


def test_zero_speed_only_rotates():
    q0 = jnp.array([1.0, 2.0, 3.0, 0.3, 0.4])
    q1 = np.asarray(model.step(q0, 0.0, 5.0, 0.02, 0.7))
    np.testing.assert_array_equal(q1[:3], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(q1[3:], [0.3 + 3.5, 0.4], rtol=1e-15)


def test_rollout_empty_and_row_zero():
    q0 = jnp.array([1.0, 2.0, 3.0, 0.3, 0.4])
    states = model.rollout_open_loop(q0, 1.0, jnp.zeros(0), 0.002, 0.01)
    assert states.shape == (1, 5)
    np.testing.assert_array_equal(states[0], q0)
    states = model.rollout_open_loop(q0, jnp.ones(3), [0.0, 1.0, 2.0], 0.002, 0.01)
    assert states.shape == (4, 5)
    np.testing.assert_array_equal(states[0], q0)


# ---------------------------------------------------------------------------
# 4. Exactness identities of `step`
# ---------------------------------------------------------------------------


def _random_step_inputs(rng, n):
    q = np.column_stack(
        [rng.uniform(-50, 50, (n, 3)), rng.uniform(-10, 10, n), rng.uniform(-3, 3, n)]
    )
    v = rng.uniform(0, 5, n)
    kappa = rng.uniform(0, 0.05, n)
    omega = rng.uniform(-10, 10, n)
    # Force the sinc singularities on some rows: omega = 0, kappa v = +-omega, kappa = 0.
    omega[:4] = 0.0
    omega[4:8] = kappa[4:8] * v[4:8]
    omega[8:12] = -kappa[8:12] * v[8:12]
    kappa[12:16] = 0.0
    dt = rng.uniform(-2, 2, n)
    return q, v, omega, kappa, dt


_batched_step = fast_jit(jax.vmap(model.step))


def test_negative_dt_inverts_step(rng):
    q, v, omega, kappa, dt = _random_step_inputs(rng, 200)
    forward = _batched_step(q, v, omega, kappa, dt)
    back = np.asarray(_batched_step(forward, v, omega, kappa, -dt))
    np.testing.assert_allclose(back, q, rtol=0, atol=1e-12)


def test_two_half_steps_equal_one_step(rng):
    q, v, omega, kappa, dt = _random_step_inputs(rng, 200)
    one = np.asarray(_batched_step(q, v, omega, kappa, dt))
    half = _batched_step(q, v, omega, kappa, dt / 2)
    two = np.asarray(_batched_step(half, v, omega, kappa, dt / 2))
    np.testing.assert_allclose(two, one, rtol=0, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-20, 20, allow_subnormal=False), min_size=5, max_size=5),
    st.floats(0, 5, allow_subnormal=False),
    st.floats(-10, 10, allow_subnormal=False),
    st.floats(0, 0.05, allow_subnormal=False),
    st.floats(0.01, 3.0),
    st.floats(0.05, 0.95),
)
def test_step_splits_anywhere(q, v, omega, kappa, dt, fraction):
    """step(dt) == step((1 - f) dt) o step(f dt) for any split point (semigroup property)."""
    q = jnp.array(q)
    one = np.asarray(model.step(q, v, omega, kappa, dt))
    part = model.step(q, v, omega, kappa, fraction * dt)
    two = np.asarray(model.step(part, v, omega, kappa, dt - fraction * dt))
    np.testing.assert_allclose(two, one, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------
# 5. dynamics
# ---------------------------------------------------------------------------


def test_dynamics_matches_numpy_formula(rng):
    for _ in range(20):
        q = np.concatenate([rng.uniform(-10, 10, 3), rng.uniform(-7, 7, 2)])
        v, omega, kappa = rng.uniform(0, 5), rng.uniform(-10, 10), rng.uniform(0, 0.05)
        got = np.asarray(model.dynamics(jnp.asarray(q), v, omega, kappa))
        np.testing.assert_allclose(got, rhs_np(0.0, q, v, omega, kappa), rtol=1e-14, atol=1e-14)


@fast_jit
def _step_time_jvp(q, v, omega, kappa):
    """step at dt = 0 and its derivative in dt; v, omega, kappa are arguments, so every case shares one program."""
    return jax.jvp(lambda dt: model.step(q, v, omega, kappa, dt), (jnp.asarray(0.0),), (jnp.asarray(1.0),))


@pytest.mark.parametrize(
    "v, omega, kappa", [(2.0, 3.0, 0.002), (2.0, 0.0, 0.002), (2.0, 0.04, 0.02), (2.0, -0.04, 0.02), (1.0, 2.0, 0.0)]
)
def test_dynamics_is_time_derivative_of_step(v, omega, kappa):
    q = jnp.array([1.0, -2.0, 0.5, 0.8, 0.3])
    value, tangent = _step_time_jvp(q, v, omega, kappa)
    np.testing.assert_allclose(np.asarray(value), np.asarray(q), rtol=0, atol=0)
    expected = rhs_np(0.0, np.asarray(q), v, omega, kappa)
    np.testing.assert_allclose(np.asarray(tangent), expected, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(np.asarray(model.dynamics(q, v, omega, kappa)), expected, rtol=1e-14, atol=1e-14)


# ---------------------------------------------------------------------------
# 6. Gradients
# ---------------------------------------------------------------------------

_GRAD_POINTS = {
    "generic": ([1.0, -2.0, 0.5, 0.8, 0.3], 2.0, 3.0, 0.002, 0.05),
    "omega_zero": ([1.0, -2.0, 0.5, 0.8, 0.3], 2.0, 0.0, 0.002, 0.05),
    "resonance_plus": ([1.0, -2.0, 0.5, 0.8, 0.3], 2.0, 0.04, 0.02, 0.5),
    "resonance_minus": ([1.0, -2.0, 0.5, 0.8, 0.3], 2.0, -0.04, 0.02, 0.5),
    "theta_zero": ([0.0, 0.0, 0.0, 0.0, 0.0], 2.0, 1.0, 0.002, 0.05),
    "theta_zero_omega_zero": ([0.0, 0.0, 0.0, 0.0, 0.0], 2.0, 0.0, 0.002, 0.05),
    "all_rates_zero": ([1.0, 2.0, 3.0, 0.5, 0.2], 2.0, 0.0, 0.0, 0.05),
    "zero_speed": ([1.0, 2.0, 3.0, 0.5, 0.2], 0.0, 1.0, 0.002, 0.05),
    "dt_zero": ([1.0, 2.0, 3.0, 0.5, 0.2], 2.0, 1.0, 0.002, 0.0),
    "long_step": ([1.0, 2.0, 3.0, 0.5, 0.2], 2.0, -4.0, 0.02, 3.0),
}


_jit_step = jax.jit(model.step)
_jit_step_jacobians = fast_jit(
    lambda *args: (
        jax.jacfwd(model.step, argnums=(0, 1, 2, 3, 4))(*args),
        jax.jacrev(model.step, argnums=(0, 1, 2, 3, 4))(*args),
    )
)


def _grad_args(point):
    q, v, omega, kappa, dt = _GRAD_POINTS[point]
    return (jnp.array(q), jnp.asarray(v), jnp.asarray(omega), jnp.asarray(kappa), jnp.asarray(dt))


@pytest.mark.parametrize("point", list(_GRAD_POINTS))
def test_step_gradients_first_order(point):
    """First derivatives w.r.t. q, v, omega, kappa, dt: finite, and equal to finite differences."""
    args = _grad_args(point)
    check_grads(_jit_step, args, order=1, modes=("fwd", "rev"))
    forward, reverse = _jit_step_jacobians(*args)
    for jf, jr in zip(forward, reverse):
        assert np.all(np.isfinite(np.asarray(jf))), point
        np.testing.assert_allclose(np.asarray(jf), np.asarray(jr), rtol=1e-13, atol=1e-15)


# All of step's inputs packed in one vector (q, v, omega, kappa, dt): one small program to compile.
_jit_step_packed = jax.jit(lambda p: model.step(p[:5], p[5], p[6], p[7], p[8]))


def test_step_gradients_second_order_forward():
    """Second directional derivatives (forward over forward) at every point, singular ones included.

    check_grads compares them with finite differences of the (finite) first derivatives, so a NaN
    or inf second derivative fails.
    """
    for point in _GRAD_POINTS:
        packed = jnp.concatenate([arg.reshape(-1) for arg in _grad_args(point)])
        check_grads(_jit_step_packed, (packed,), order=2, modes=("fwd",))


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_step_gradients_second_order_reverse():
    """Reverse-mode second derivatives at every point (the largest program of this file to compile)."""
    for point in _GRAD_POINTS:
        packed = jnp.concatenate([arg.reshape(-1) for arg in _grad_args(point)])
        check_grads(_jit_step_packed, (packed,), order=2, modes=("rev",))


def test_dynamics_check_grads():
    args = (jnp.array([0.0, 0.0, 0.0, 0.0, 0.0]), jnp.asarray(2.0), jnp.asarray(0.0), jnp.asarray(0.002))
    check_grads(jax.jit(model.dynamics), args, order=1, modes=("fwd", "rev"))


def test_rollout_gradients_match_finite_differences(rng):
    n, dt, v = 30, 0.05, 3.0
    kappa = 0.002
    q0 = jnp.array([0.0, 0.0, 0.0, 0.2, 0.1])
    omegas = rng.uniform(-10, 10, n)
    omegas[3], omegas[7], omegas[11] = 0.0, kappa * v, -kappa * v  # sinc singularities along the way

    final = jax.jit(lambda k, w: model.rollout_open_loop(q0, v, w, k, dt)[-1])
    d_kappa, d_omegas = fast_jit(jax.jacrev(final, argnums=(0, 1)))(jnp.asarray(kappa), jnp.asarray(omegas))
    fwd_kappa = fast_jit(jax.jacfwd(final, argnums=0))(jnp.asarray(kappa), jnp.asarray(omegas))
    np.testing.assert_allclose(np.asarray(fwd_kappa), np.asarray(d_kappa), rtol=1e-12, atol=1e-14)

    h = 1e-7
    fd_kappa = (np.asarray(final(kappa + h, omegas)) - np.asarray(final(kappa - h, omegas))) / (2 * h)
    np.testing.assert_allclose(np.asarray(d_kappa), fd_kappa, rtol=1e-6, atol=1e-6)
    h = 1e-6
    fd_omegas = np.empty((5, n))
    for i in range(n):
        bump = np.zeros(n)
        bump[i] = h
        fd_omegas[:, i] = (np.asarray(final(kappa, omegas + bump)) - np.asarray(final(kappa, omegas - bump))) / (2 * h)
    np.testing.assert_allclose(np.asarray(d_omegas), fd_omegas, rtol=1e-6, atol=1e-8)


# ---------------------------------------------------------------------------
# 7. jit and vmap
# ---------------------------------------------------------------------------


def test_jit_matches_plain_call(rng):
    q = jnp.array([1.0, -2.0, 0.5, 0.8, 0.3])
    args = (q, 2.0, 3.0, 0.002, 0.05)
    np.testing.assert_allclose(jax.jit(model.step)(*args), model.step(*args), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(jax.jit(model.dynamics)(*args[:4]), model.dynamics(*args[:4]), rtol=1e-14, atol=1e-14)
    omegas = jnp.asarray(rng.uniform(-10, 10, 500))
    plain = model.rollout_open_loop(q, 2.0, omegas, 0.002, 0.05)
    jitted = jax.jit(model.rollout_open_loop)(q, 2.0, omegas, 0.002, 0.05)
    np.testing.assert_allclose(jitted, plain, rtol=1e-13, atol=1e-12)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_vmap_matches_loop(rng):
    batch, n, dt = 4, 400, 0.05
    q0s = np.column_stack([rng.uniform(-5, 5, (batch, 3)), rng.uniform(-3, 3, batch), rng.uniform(0, 0.5, batch)])
    kappas = rng.uniform(0.001, 0.03, batch)
    omegas = jnp.asarray(rng.uniform(-10, 10, n))
    batched = jax.vmap(model.rollout_open_loop, in_axes=(0, None, None, 0, None))(
        jnp.asarray(q0s), 2.0, omegas, jnp.asarray(kappas), dt
    )
    assert batched.shape == (batch, n + 1, 5)
    for b in range(batch):
        single = model.rollout_open_loop(jnp.asarray(q0s[b]), 2.0, omegas, kappas[b], dt)
        np.testing.assert_allclose(batched[b], single, rtol=1e-13, atol=1e-12)
    jit_batched = fast_jit(jax.vmap(model.rollout_open_loop, in_axes=(0, None, None, 0, None)))(
        jnp.asarray(q0s), 2.0, omegas, jnp.asarray(kappas), dt
    )
    np.testing.assert_allclose(jit_batched, batched, rtol=1e-13, atol=1e-12)
    # step and dynamics over a batch of everything.
    q, v, omega, kappa, dts = _random_step_inputs(rng, 20)
    stepped = jax.vmap(model.step)(q, v, omega, kappa, dts)
    derivs = jax.vmap(model.dynamics)(q, v, omega, kappa)
    for i in range(20):
        single = model.step(q[i], v[i], omega[i], kappa[i], dts[i])
        np.testing.assert_allclose(stepped[i], single, rtol=1e-14, atol=1e-13)
        np.testing.assert_allclose(derivs[i], rhs_np(0.0, q[i], v[i], omega[i], kappa[i]), rtol=1e-14, atol=1e-14)


# ---------------------------------------------------------------------------
# 8. float32
# ---------------------------------------------------------------------------


def _assert_f32_close(got, reference):
    got = np.asarray(got)
    assert got.dtype == np.float32, got.dtype
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, np.asarray(reference), rtol=1e-4, atol=1e-3)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_float32_smoke(rng):
    q64 = np.array([1.0, -2.0, 0.5, 0.8, 0.3])
    q32 = jnp.asarray(q64, jnp.float32)
    omegas64 = rng.uniform(-10, 10, 300)
    omegas32 = jnp.asarray(omegas64, jnp.float32)

    _assert_f32_close(model.dynamics(q32, 2.0, 3.0, 0.002), rhs_np(0.0, q64, 2.0, 3.0, 0.002))
    for omega in (3.0, 0.0, 0.04):  # generic, omega = 0 and the resonance kappa v = omega
        _assert_f32_close(model.step(q32, 2.0, omega, 0.02, 0.05), model.step(jnp.asarray(q64), 2.0, omega, 0.02, 0.05))
    rollout32 = model.rollout_open_loop(q32, 2.0, omegas32, 0.002, 0.05)
    rollout64 = model.rollout_open_loop(jnp.asarray(q64), 2.0, jnp.asarray(omegas64), 0.002, 0.05)
    _assert_f32_close(rollout32, rollout64)
    _assert_f32_close(
        model.rotation_matrix(jnp.float32(0.8), jnp.float32(0.3)), rot_x_np(0.8) @ rot_z_np(0.3)
    )
    _assert_f32_close(model.tip_direction(q32), direction_np(0.8, 0.3))
    # Gradients stay float32 and finite, including at the sinc singularity.
    grad = fast_jit(jax.grad(lambda k: model.rollout_open_loop(q32, 2.0, omegas32, k, 0.05)[-1, 1]))(jnp.float32(0.002))
    assert grad.dtype == np.float32 and np.isfinite(grad)
    args32 = (q32, jnp.float32(2.0), jnp.float32(0.0), jnp.float32(0.0), jnp.float32(0.05))
    jac = fast_jit(jax.jacrev(model.step, argnums=(0, 2)))(*args32)
    assert all(j.dtype == np.float32 and np.all(np.isfinite(j)) for j in jac)


# ---------------------------------------------------------------------------
# 9. Rotation matrix and tip direction
# ---------------------------------------------------------------------------


def test_rotation_matrix_matches_paper_eq2(rng):
    for phi, theta in rng.uniform(-7, 7, (20, 2)):
        r = np.asarray(model.rotation_matrix(phi, theta))
        cp, sp, ct, s_t = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
        paper = np.array([[ct, -s_t, 0.0], [cp * s_t, cp * ct, -sp], [sp * s_t, sp * ct, cp]])
        np.testing.assert_allclose(r, paper, rtol=0, atol=1e-15)
        np.testing.assert_allclose(r, rot_x_np(phi) @ rot_z_np(theta), rtol=0, atol=1e-15)
        np.testing.assert_allclose(r.T @ r, np.eye(3), rtol=0, atol=1e-14)
        assert abs(np.linalg.det(r) - 1.0) < 1e-14
        q = jnp.array([0.1, 0.2, 0.3, phi, theta])
        np.testing.assert_allclose(np.asarray(model.tip_direction(q)), r[:, 0], rtol=0, atol=1e-15)
        np.testing.assert_allclose(np.linalg.norm(np.asarray(model.tip_direction(q))), 1.0, rtol=1e-15)


def test_rotation_matrix_batched(rng):
    phis, thetas = rng.uniform(-4, 4, (2, 7))
    batch = np.asarray(model.rotation_matrix(jnp.asarray(phis), jnp.asarray(thetas)))
    assert batch.shape == (7, 3, 3)
    for i in range(7):
        np.testing.assert_allclose(batch[i], rot_x_np(phis[i]) @ rot_z_np(thetas[i]), rtol=0, atol=1e-15)


def test_rotation_matrix_is_the_product_bit_for_bit(rng):
    """Written out, it is still Rx(phi) Rz(theta): the product's other terms are exact zeros."""
    from jneedle.rotations import rot_x, rot_z

    phis, thetas = rng.uniform(-7, 7, (2, 50))
    for dtype in (jnp.float64, jnp.float32):
        phi, theta = jnp.asarray(phis, dtype), jnp.asarray(thetas, dtype)
        written = np.asarray(jax.vmap(model.rotation_matrix)(phi, theta))
        product = np.asarray(jax.vmap(lambda a, b: rot_x(a) @ rot_z(b))(phi, theta))
        assert written.dtype == dtype
        np.testing.assert_array_equal(written, product)
    assert model.rotation_matrix(jnp.zeros(4), 0.1).shape == (4, 3, 3)  # one angle broadcast against the other


def test_velocity_is_along_tip_direction_and_body_rates():
    """p' = v e and R' = R [W]x with W = (omega cos th, -omega sin th, kappa v) (docs/equations.md sec. 1)."""
    q = jnp.array([1.0, -2.0, 0.5, 0.8, 0.3])
    v, omega, kappa = 2.0, 3.0, 0.02
    qdot = np.asarray(model.dynamics(q, v, omega, kappa))
    np.testing.assert_allclose(qdot[:3], v * direction_np(0.8, 0.3), rtol=1e-15)
    _, rdot = jax.jvp(model.rotation_matrix, (q[3], q[4]), (jnp.asarray(qdot[3]), jnp.asarray(qdot[4])))
    r = rot_x_np(0.8) @ rot_z_np(0.3)
    w = np.array([omega * math.cos(0.3), -omega * math.sin(0.3), kappa * v])
    skew = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    np.testing.assert_allclose(np.asarray(rdot), r @ skew, rtol=0, atol=1e-14)


# ---------------------------------------------------------------------------
# 10. Bad input
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(4,), (6,), (1, 5), (2, 5), ()])
def test_wrong_state_shape_raises(shape):
    bad = jnp.zeros(shape)
    for call in (
        lambda: model.step(bad, 1.0, 0.0, 0.002, 0.01),
        lambda: model.dynamics(bad, 1.0, 0.0, 0.002),
        lambda: model.tip_direction(bad),
        lambda: model.rollout_open_loop(bad, 1.0, jnp.zeros(3), 0.002, 0.01),
    ):
        with pytest.raises(ValueError, match="`q"):
            call()


def test_rollout_bad_inputs_raise():
    q0 = jnp.zeros(5)
    with pytest.raises(ValueError, match="omegas"):
        model.rollout_open_loop(q0, 1.0, jnp.zeros((3, 2)), 0.002, 0.01)
    with pytest.raises(ValueError, match="omegas"):
        model.rollout_open_loop(q0, 1.0, 0.0, 0.002, 0.01)
    for bad_v in (jnp.ones(4), jnp.ones(2), jnp.ones((3, 1)), jnp.ones((1, 3))):
        with pytest.raises(ValueError, match="`v`"):
            model.rollout_open_loop(q0, bad_v, jnp.zeros(3), 0.002, 0.01)
    for bad_dt in (0.0, -0.01, jnp.asarray(-1.0), float("nan"), float("inf")):
        with pytest.raises(ValueError, match="dt"):
            model.rollout_open_loop(q0, 1.0, jnp.zeros(3), 0.002, bad_dt)
    # An integer state counts as the default float (the precision rule, README "Errors and limits").
    states = model.rollout_open_loop(jnp.zeros(5, jnp.int32), 1.0, jnp.zeros(3), 0.002, 0.01)
    assert states.dtype == jnp.result_type(float)


def test_rollout_traced_dt_is_allowed():
    """Under jit, dt is a tracer: the value check is skipped and the rollout still runs."""
    out = jax.jit(lambda dt: model.rollout_open_loop(jnp.zeros(5), 1.0, jnp.zeros(3), 0.002, dt))(0.01)
    assert out.shape == (4, 5) and np.all(np.isfinite(np.asarray(out)))


# ---------------------------------------------------------------------------
# 11. numerics
# ---------------------------------------------------------------------------


def test_sinc_values(rng):
    xs = np.concatenate(
        [rng.uniform(-20, 20, 50), rng.uniform(-0.02, 0.02, 50), [1e-2, -1e-2, 1e-2 * (1 - 1e-12), 1e-300, 5e-3]]
    )
    got = np.asarray(numerics.sinc(jnp.asarray(xs)))
    expected = np.array([sinc_series(x, 60) if abs(x) < 1 else math.sin(x) / x for x in xs])
    np.testing.assert_allclose(got, expected, rtol=1e-15, atol=1e-16)
    assert float(numerics.sinc(0.0)) == 1.0
    np.testing.assert_array_equal(np.asarray(numerics.sinc(-jnp.asarray(xs))), got)
    # Not the normalized numpy/jnp sinc.
    np.testing.assert_allclose(float(numerics.sinc(math.pi)), 0.0, atol=1e-16)


_dsinc = jax.jit(jax.grad(numerics.sinc))
_d2sinc = jax.jit(jax.grad(jax.grad(numerics.sinc)))
_d3sinc = jax.jit(jax.grad(jax.grad(jax.grad(numerics.sinc))))
_d4sinc = jax.jit(jax.grad(jax.grad(jax.grad(jax.grad(numerics.sinc)))))


@pytest.mark.parametrize("x", [1e-3, 1e-2, 0.1])
def test_sinc_derivative_vs_series(x):
    for sign in (1.0, -1.0):
        # d/dx sinc is odd, d2/dx2 sinc even.
        assert float(_dsinc(sign * x)) == pytest.approx(sign * dsinc_series(x), rel=1e-10, abs=0)
        assert float(_d2sinc(sign * x)) == pytest.approx(d2sinc_series(x), rel=1e-6, abs=0)


def test_sinc_derivative_continuous_across_series_threshold():
    """The value and slope do not jump where the implementation switches to its Taylor series."""
    for x in (1e-2 * (1 - 1e-9), 1e-2, 1e-2 * (1 + 1e-9)):
        assert float(numerics.sinc(x)) == pytest.approx(sinc_series(x), rel=1e-15)
        assert float(_dsinc(x)) == pytest.approx(dsinc_series(x), rel=1e-10)


def test_sinc_derivatives_at_zero():
    assert float(_dsinc(0.0)) == 0.0
    assert float(_d2sinc(0.0)) == pytest.approx(-1 / 3, rel=1e-15)
    assert float(_d3sinc(0.0)) == 0.0
    assert float(_d4sinc(0.0)) == pytest.approx(1 / 5, rel=1e-14)  # 4! / 5!
    check_grads(jax.jit(numerics.sinc), (jnp.asarray(0.0),), order=1, modes=("fwd", "rev"))


def test_safe_norm(rng):
    x = rng.normal(size=(6, 3))
    np.testing.assert_allclose(numerics.safe_norm(jnp.asarray(x)), np.linalg.norm(x, axis=-1), rtol=1e-15)
    np.testing.assert_allclose(numerics.safe_norm(jnp.asarray(x), axis=0), np.linalg.norm(x, axis=0), rtol=1e-15)
    kept = numerics.safe_norm(jnp.asarray(x), keepdims=True)
    assert kept.shape == (6, 1)
    assert float(numerics.safe_norm(jnp.zeros(3))) == 0.0
    g0 = np.asarray(jax.jit(jax.grad(numerics.safe_norm))(jnp.zeros(3)))
    np.testing.assert_array_equal(g0, 0.0)
    g = np.asarray(jax.jit(jax.grad(numerics.safe_norm))(jnp.asarray(x[0])))
    np.testing.assert_allclose(g, x[0] / np.linalg.norm(x[0]), rtol=1e-15)
    assert np.all(np.isfinite(np.asarray(jax.jit(jax.hessian(numerics.safe_norm))(jnp.zeros(3)))))


def test_safe_sqrt(rng):
    x = rng.uniform(0.01, 10, 20)
    np.testing.assert_allclose(numerics.safe_sqrt(jnp.asarray(x)), np.sqrt(x), rtol=1e-15)
    np.testing.assert_array_equal(numerics.safe_sqrt(jnp.asarray([-1.0, 0.0])), [0.0, 0.0])
    for point in (0.0, -1.0):
        g = float(jax.jit(jax.grad(numerics.safe_sqrt))(point))
        assert np.isfinite(g) and g == 0.0
    assert float(jax.jit(jax.grad(numerics.safe_sqrt))(4.0)) == pytest.approx(0.25, rel=1e-15)


def test_safe_div(rng):
    n, d = rng.normal(size=10), rng.normal(size=10)
    np.testing.assert_allclose(numerics.safe_div(jnp.asarray(n), jnp.asarray(d)), n / d, rtol=1e-15)
    assert float(numerics.safe_div(1.0, 0.0)) == 0.0
    assert float(numerics.safe_div(1.0, 0.0, fallback=7.0)) == 7.0
    gn, gd = jax.jit(jax.grad(numerics.safe_div, argnums=(0, 1)))(1.0, 0.0)
    assert np.isfinite(float(gn)) and np.isfinite(float(gd))
    gn, gd = jax.jit(jax.grad(numerics.safe_div, argnums=(0, 1)))(3.0, 2.0)
    assert float(gn) == pytest.approx(0.5) and float(gd) == pytest.approx(-0.75)


def test_safe_normalize(rng):
    x = rng.normal(size=(5, 3))
    np.testing.assert_allclose(
        numerics.safe_normalize(jnp.asarray(x)), x / np.linalg.norm(x, axis=-1, keepdims=True), rtol=1e-15
    )
    np.testing.assert_array_equal(numerics.safe_normalize(jnp.zeros(3)), np.zeros(3))
    fallback = jnp.array([1.0, 0.0, 0.0])
    mixed = jnp.asarray(np.vstack([x[:1], np.zeros((1, 3))]))
    got = np.asarray(numerics.safe_normalize(mixed, fallback=fallback))
    np.testing.assert_allclose(got[0], x[0] / np.linalg.norm(x[0]), rtol=1e-15)
    np.testing.assert_array_equal(got[1], [1.0, 0.0, 0.0])
    jac0 = np.asarray(jax.jit(jax.jacrev(numerics.safe_normalize))(jnp.zeros(3)))
    assert np.all(np.isfinite(jac0))
    jac0 = np.asarray(jax.jit(jax.jacfwd(numerics.safe_normalize))(jnp.zeros(3)))
    assert np.all(np.isfinite(jac0))
    u = x[1] / np.linalg.norm(x[1])
    jac = np.asarray(jax.jit(jax.jacfwd(numerics.safe_normalize))(jnp.asarray(x[1])))
    np.testing.assert_allclose(jac, (np.eye(3) - np.outer(u, u)) / np.linalg.norm(x[1]), rtol=1e-13, atol=1e-15)


def test_safe_atan2(rng):
    y, x = rng.normal(size=(2, 40))
    y[:4], x[:4] = [0.0, 0.0, 1.0, -1.0], [1.0, -1.0, 0.0, 0.0]
    np.testing.assert_allclose(numerics.safe_atan2(jnp.asarray(y), jnp.asarray(x)), np.arctan2(y, x), rtol=1e-15)
    assert float(numerics.safe_atan2(0.0, 0.0)) == 0.0
    gy, gx = jax.jit(jax.grad(numerics.safe_atan2, argnums=(0, 1)))(0.0, 0.0)
    assert float(gy) == 0.0 and float(gx) == 0.0
    gy, gx = jax.jit(jax.grad(numerics.safe_atan2, argnums=(0, 1)))(1.0, 2.0)
    assert float(gy) == pytest.approx(2 / 5) and float(gx) == pytest.approx(-1 / 5)
