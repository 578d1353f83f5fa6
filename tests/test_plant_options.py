"""Tests of the plant options (jneedle.plants): TorsionalLag (dead time and first-order lag) and DepthLayers.

References: the closed form of a first-order lag's step response; the lag ODE
(reduced model eq. 6 with ``phi' = w``, ``tau w' = u - w``) integrated by
SciPy's DOP853 at tolerance 1e-12; the reduced model's exact step driven by
the delayed command; per-layer slopes ``theta' = kappa factor(x) v`` and the
invariant ``sin(theta) - kappa_eff x`` of eq. 6, with the layer looked up
here in NumPy; central finite differences for gradients.

The closed-loop tests share one configuration (the obstacle arc, 0.5 mm off
its start, 400 periods) so that few programs are compiled.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate

from jneedle import model, scenarios
from jneedle.closed_loop import Status, simulate, simulate_batch
from jneedle.plants import DepthLayers, ReducedBicycle, TorsionalLag, Unicycle

OBSTACLE = scenarios.paper_scenarios()["obstacle"]
PATH = OBSTACLE.path
KAPPA, V, DT = OBSTACLE.kappa, OBSTACLE.v, OBSTACLE.dt
Q0_OFF = jnp.asarray(OBSTACLE.q0).at[2].set(0.5)  # 0.5 mm off the arc's plane
SHORT = 400  # 4 mm of insertion; the tip passes x = 1.5 mm near period 180
BOUNDARY = 1.5  # mm, the layer boundary of the closed-loop runs
# The rows the closed-loop tests read: the shared rollouts compile only these (smaller programs than all rows).
ROWS = ("time", "state", "state_estimate", "omega", "distance", "u")


def _np(tree):
    return jax.tree.map(np.asarray, tree)


def _run(plant=None, q0=Q0_OFF, controller=None, kappa=KAPPA, **kwargs):
    controller = OBSTACLE.controller() if controller is None else controller
    return _np(simulate(PATH, q0, controller, kappa=kappa, num_steps=SHORT, v=V, dt=DT, plant=plant, outputs=ROWS,
                        **kwargs))


def _combined(tau=0.05, factor=1.4, depth=BOUNDARY, dead_time_steps=2):
    """Both options at once: a lagged shaft in two tissue layers."""
    layers = DepthLayers(depths=(depth,), factors=(1.0, factor))
    return TorsionalLag(plant=ReducedBicycle(curvature_profile=layers), time_constant=tau,
                        dead_time_steps=dead_time_steps)


def _open_loop(plant, q0, v, omegas, kappa, dt):
    """States ``(T + 1,)`` of ``plant`` driven by ``omegas`` (T,), through init/step/tip/encoder only."""

    @jax.jit
    def run(omegas):
        def body(state, omega):
            state = plant.step(state, v, omega, kappa, dt)
            return state, (plant.tip(state), plant.encoder(state), state)

        state0 = plant.init(q0)
        _, (tips, encoders, states) = jax.lax.scan(body, state0, omegas)
        first = jax.tree.map(lambda x: x[None], (plant.tip(state0), plant.encoder(state0), state0))
        return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), first, (tips, encoders, states))

    return _np(run(jnp.asarray(omegas, q0.dtype)))


# ----------------------------------------------------------------------------- 1. TorsionalLag: limits and dead time


@pytest.mark.slow  # > 3 s on 2 cores (compiles)
def test_lag_without_lag_or_dead_time_is_the_plain_plant():
    plain = _run()
    lagged = _run(TorsionalLag(plant=ReducedBicycle(), time_constant=0.0, dead_time_steps=0))
    for name in ("state", "state_estimate", "omega", "distance", "u"):
        np.testing.assert_allclose(getattr(lagged, name), getattr(plain, name), rtol=0, atol=1e-12, err_msg=name)
    assert int(lagged.status) == int(plain.status)
    assert np.ptp(plain.omega) > 1.0  # the law was steering


def test_dead_time_delays_the_tip_angle_by_whole_periods_open_loop():
    dead, n, dt, v, kappa = 5, 200, 0.01, 1.0, 0.002
    q0 = jnp.array([0.0, 0.2, -0.1, 0.7, 0.3])
    omegas = np.random.default_rng(3).uniform(-10, 10, n)
    tips, encoders, _ = _open_loop(TorsionalLag(plant=ReducedBicycle(), time_constant=0.0, dead_time_steps=dead),
                                   q0, v, omegas, kappa, dt)
    # the encoder reads the base, which turns with the command
    np.testing.assert_allclose(encoders, 0.7 + np.concatenate([[0.0], np.cumsum(omegas)]) * dt, rtol=0, atol=1e-13)
    # the tip turns as the base did D periods earlier (and stays at phi0 until then)
    np.testing.assert_allclose(tips[dead:, 3], encoders[:-dead], rtol=0, atol=1e-13)
    np.testing.assert_array_equal(tips[: dead + 1, 3], 0.7)
    # and the whole tip is the reduced model's exact step driven by the delayed command
    delayed = np.concatenate([np.zeros(dead), omegas[:-dead]])
    np.testing.assert_allclose(tips, model.rollout_open_loop(q0, v, delayed, kappa, dt), rtol=0, atol=1e-13)


@pytest.mark.slow  # > 3 s on 2 cores (compiles)
def test_dead_time_in_the_closed_loop_rows():
    dead = 5
    trajectory = _run(TorsionalLag(plant=ReducedBicycle(), time_constant=0.0, dead_time_steps=dead))
    assert int(trajectory.status) in (Status.ok, Status.reached_end)
    tip_angle, base_angle = trajectory.state[:, 3], trajectory.state_estimate[:, 3]  # the estimate's phi: the encoder
    np.testing.assert_allclose(tip_angle[dead:], base_angle[:-dead], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.diff(base_angle), trajectory.omega[:-1] * DT, rtol=0, atol=1e-12)
    assert np.max(np.abs(tip_angle - base_angle)) > 0.1  # the delay is visible


def test_from_seconds_rounds_the_dead_time_to_periods():
    lag = TorsionalLag.from_seconds(ReducedBicycle(), 0.1, 0.05, 0.01)
    assert lag.dead_time_steps == 5 and isinstance(lag.dead_time_steps, int) and lag.time_constant == 0.1
    assert TorsionalLag.from_seconds(Unicycle(), 0.0, 0.0, 0.01).dead_time_steps == 0
    assert TorsionalLag.from_seconds(ReducedBicycle(), 0.1, 0.034, 0.01).dead_time_steps == 3
    for dead_time, dt in ((-0.01, 0.01), (math.nan, 0.01), (0.05, 0.0)):
        with pytest.raises(ValueError, match="dead_time"):
            TorsionalLag.from_seconds(ReducedBicycle(), 0.1, dead_time, dt)


# ----------------------------------------------------------------------------- 2. TorsionalLag: first-order lag


@pytest.mark.parametrize("tau, dead", [(0.1, 0), (0.03, 4)])
def test_step_response_is_the_first_order_closed_form(tau, dead):
    w0, n, dt, phi0 = 3.0, 300, 0.01, -0.4
    q0 = jnp.array([0.0, 0.0, 0.0, phi0, 0.2])
    tips, encoders, states = _open_loop(TorsionalLag(plant=ReducedBicycle(), time_constant=tau, dead_time_steps=dead),
                                        q0, 1.0, np.full(n, w0), 0.002, dt)
    t = np.maximum(np.arange(n + 1) * dt - dead * dt, 0.0)  # time since the command reached the tip
    rate = w0 * -np.expm1(-t / tau)
    angle = phi0 + w0 * (t + tau * np.expm1(-t / tau))
    np.testing.assert_allclose(states[1], rate, rtol=1e-12, atol=1e-13)  # the state's tip rate w
    np.testing.assert_allclose(tips[:, 3], angle, rtol=0, atol=1e-12)
    np.testing.assert_allclose(encoders, phi0 + w0 * np.arange(n + 1) * dt, rtol=0, atol=1e-12)
    # a real lag: after one time constant the tip trails the base by w0 tau / e + the dead time's w0 D dt
    assert tips[-1, 3] < encoders[-1] - 0.5 * w0 * tau


# Piecewise-constant command on a 0.04 s grid (every dt below divides it): (start time s, omega rad/s).
SEGMENTS = ((0.0, 8.0), (0.4, -5.0), (1.0, 12.0), (1.48, -2.0))
LAG_T, LAG_TAU, LAG_DEAD, LAG_V, LAG_KAPPA = 2.0, 0.1, 0.04, 10.0, 0.01
LAG_Q0 = (0.0, 0.0, 0.0, 0.3, 0.3)


def _lag_reference():
    """The lag ODE integrated by DOP853, segment by segment of the (delayed) command."""
    starts = [0.0] + [start + LAG_DEAD for start, _ in SEGMENTS] + [LAG_T]
    commands = [0.0] + [omega for _, omega in SEGMENTS]
    y = np.array([*LAG_Q0, 0.0])
    for a, b, u in zip(starts[:-1], starts[1:], commands):
        def rhs(t, s, u=u):
            _, _, _, phi, theta, w = s
            return [LAG_V * np.cos(theta), LAG_V * np.sin(theta) * np.cos(phi), LAG_V * np.sin(theta) * np.sin(phi),
                    w, LAG_KAPPA * LAG_V, (u - w) / LAG_TAU]

        y = integrate.solve_ivp(rhs, (a, b), y, method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
    return y


@pytest.mark.slow  # > 3 s on 2 cores (compiles)
def test_lagged_position_converges_to_the_lag_ode_at_second_order():
    """Measured position error at t = 2 s: 3.30e-3, 8.24e-4, 2.06e-4 mm for dt = 0.02, 0.01, 0.005 (order 2.00)."""
    reference = _lag_reference()
    errors = []
    for dt in (0.02, 0.01, 0.005):
        n = int(round(LAG_T / dt))
        k = np.arange(n)
        omegas = np.zeros(n)
        for start, omega in SEGMENTS:
            omegas[k >= int(round(start / dt))] = omega
        plant = TorsionalLag.from_seconds(ReducedBicycle(), LAG_TAU, LAG_DEAD, dt)
        tips, _, _ = _open_loop(plant, jnp.array(LAG_Q0), LAG_V, omegas, LAG_KAPPA, dt)
        final = tips[-1]
        # the angles are exact: theta is linear and phi uses the period's exact mean rate
        np.testing.assert_allclose(final[3:], reference[3:5], rtol=0, atol=1e-12)
        errors.append(np.linalg.norm(final[:3] - reference[:3]))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert errors[0] < 1e-2 and errors[-1] < 5e-4, errors  # 20 mm of insertion
    assert np.all(np.abs(orders - 2) < 0.1), orders


# ----------------------------------------------------------------------------- 3. DepthLayers


@pytest.mark.slow  # > 3 s on 2 cores (compiles)
def test_constant_factor_layers_equal_a_plain_plant_with_scaled_kappa():
    layered = _run(ReducedBicycle(curvature_profile=DepthLayers(depths=(BOUNDARY,), factors=(1.3, 1.3))))
    plain = _run(kappa=KAPPA * 1.3)
    for name in ("state", "omega", "distance"):
        np.testing.assert_allclose(getattr(layered, name), getattr(plain, name), rtol=0, atol=1e-12, err_msg=name)
    # theta grows at kappa 1.3 v, not kappa v
    np.testing.assert_allclose(np.diff(plain.state[:, 4]), KAPPA * 1.3 * V * DT, rtol=1e-9)


def test_theta_slope_and_invariant_per_layer():
    depths, factors, kappa, v, dt, n = (1.0, 2.5), (1.0, 2.0, 0.5), 0.05, 1.0, 0.01, 400
    q0 = jnp.array([0.0, 0.0, 0.0, 0.0, 0.4])
    omegas = 3.0 * np.sin(np.arange(n) * 0.05)
    tips, _, _ = _open_loop(ReducedBicycle(curvature_profile=DepthLayers(depths=depths, factors=factors)),
                            q0, v, omegas, kappa, dt)
    x, theta = tips[:, 0], tips[:, 4]
    layer = np.searchsorted(np.asarray(depths), x, side="right")  # depths[i-1] <= x < depths[i]
    effective = kappa * np.asarray(factors)[layer]
    # each period uses the curvature of the layer it starts in
    np.testing.assert_allclose(np.diff(theta), effective[:-1] * v * dt, rtol=1e-9)
    assert set(layer) == {0, 1, 2}  # all three layers are crossed
    for i in range(3):
        rows = np.nonzero(layer == i)[0]
        rows = np.append(rows, rows[-1] + 1) if rows[-1] + 1 <= n else rows  # the step that leaves the layer
        invariant = np.sin(theta[rows]) - effective[rows[0]] * x[rows]
        assert np.ptp(invariant) < 1e-12, (i, np.ptp(invariant))
    # across a boundary the invariant of the old layer is not kept (the test can tell the layers apart)
    whole = np.sin(theta) - kappa * x
    assert np.ptp(whole) > 1e-3


@pytest.mark.slow  # > 3 s on 2 cores (compiles)
def test_per_needle_options_in_a_batch_equal_single_runs():
    tau = jnp.array([0.0, 0.05, 0.2])
    depth = jnp.array([1.0, 1.5, 2.0])
    factor = jnp.array([0.5, 1.4, 2.0])
    q0 = jnp.tile(Q0_OFF, (3, 1))
    batch = _np(simulate_batch(PATH, q0, OBSTACLE.controller(), kappa=KAPPA, num_steps=SHORT, v=V, dt=DT,
                               plant=_combined(tau=tau, factor=factor, depth=depth), outputs=("state", "omega")))
    finals = []
    for i in range(3):
        single = _run(_combined(tau=float(tau[i]), factor=float(factor[i]), depth=float(depth[i])))
        np.testing.assert_allclose(batch.state[i], single.state, rtol=0, atol=1e-12)
        np.testing.assert_allclose(batch.omega[i], single.omega, rtol=0, atol=1e-12)
        assert int(batch.status[i]) == int(single.status)
        finals.append(single.state[-1, 4])
    assert np.ptp(finals) > 1e-3  # the needles did differ


# ----------------------------------------------------------------------------- 4. validation


@pytest.mark.parametrize("plant, field", [
    (TorsionalLag(time_constant=-0.1), "time_constant"),
    (TorsionalLag(time_constant=math.nan), "time_constant"),
    (TorsionalLag(time_constant=math.inf), "time_constant"),
    (TorsionalLag(dead_time_steps=2.0), "dead_time_steps"),
    (TorsionalLag(dead_time_steps=-1), "dead_time_steps"),
    (TorsionalLag(dead_time_steps=True), "dead_time_steps"),
    (TorsionalLag(plant=TorsionalLag()), "plant"),
    (ReducedBicycle(curvature_profile=DepthLayers(depths=[30.0], factors=[1.0, 1.3])), "depths"),
    (ReducedBicycle(curvature_profile=DepthLayers(depths=(30.0,), factors=[1.0, 1.3])), "factors"),
    (ReducedBicycle(curvature_profile=DepthLayers(depths=(30.0,), factors=(1.0,))), "factors"),
    (ReducedBicycle(curvature_profile=DepthLayers(depths=(30.0, 60.0), factors=(1.0, 1.3, 0.8, 2.0))), "factors"),
    (ReducedBicycle(curvature_profile=DepthLayers(depths=(60.0, 30.0), factors=(1.0, 1.3, 0.8))), "depths"),
    (ReducedBicycle(curvature_profile=DepthLayers(depths=(30.0, 30.0), factors=(1.0, 1.3, 0.8))), "depths"),
    (ReducedBicycle(curvature_profile=DepthLayers(depths=(30.0,), factors=(1.0, -1.3))), r"factors\[1\]"),
    (ReducedBicycle(curvature_profile=DepthLayers(depths=(30.0,), factors=(0.0, 1.3))), r"factors\[0\]"),
    (Unicycle(curvature_profile=DepthLayers(depths=(30.0,), factors=(1.0, math.nan))), r"factors\[1\]"),
    (TorsionalLag(plant=ReducedBicycle(curvature_profile=DepthLayers(depths=(30.0,), factors=(1.0, -1.0)))),
     r"factors\[1\]"),
])
def test_invalid_options_are_refused_naming_the_field(plant, field):
    with pytest.raises(ValueError, match=field):
        simulate(PATH, Q0_OFF, OBSTACLE.controller(), kappa=KAPPA, num_steps=SHORT, plant=plant)


# ----------------------------------------------------------------------------- 5. gradients and precision


@pytest.mark.slow  # > 3 s on 2 cores (compiles)
def test_gradients_in_time_constant_and_layer_factor_match_finite_differences():
    controller = OBSTACLE.controller(k1=1.0, k2=2.0, saturation="smooth")

    @jax.jit
    @jax.value_and_grad
    def loss(parameters):
        tau, factor = parameters
        trajectory = simulate(PATH, Q0_OFF, controller, kappa=KAPPA, num_steps=SHORT, v=V, dt=DT,
                              plant=_combined(tau=tau, factor=factor), outputs=("distance",))
        return jnp.mean(trajectory.distance)

    point = np.array([0.05, 1.4])  # NumPy points: no eager programs for the shifted ones
    value, gradient = loss(point)
    assert np.isfinite(value) and np.all(np.isfinite(gradient)) and np.all(gradient != 0), gradient
    # measured: d/dtau 0.0594 and d/dfactor 1.50e-5 (the factor acts beyond x = 1.5 mm only), both within 3e-7
    for i in range(2):
        step = np.zeros(2)
        step[i] = 1e-5
        difference = (loss(point + step)[0] - loss(point - step)[0]) / 2e-5
        np.testing.assert_allclose(gradient[i], difference, rtol=1e-5, err_msg=("time_constant", "factor")[i])


def _lag_after_commands(tau, commands=(5.0, -5.0, 5.0)):
    """The tip angle and the tip rate w after three periods of ``commands``, from rest (w(0) = 0)."""
    plant = TorsionalLag(plant=ReducedBicycle(), time_constant=tau)
    state = plant.init(jnp.array([0.0, 0.0, 0.0, 0.0, 0.3]))
    for omega in commands:
        state = plant.step(state, 1.0, omega, 0.002, 0.01)
    return jnp.stack([plant.tip(state)[3], state[1]])


@jax.jit
def _lag_derivatives(tau):
    """The tip angle and rate, their forward derivatives in tau, and the reverse-mode derivative of the angle."""
    return (_lag_after_commands(tau), jax.jacfwd(_lag_after_commands)(tau),
            jax.grad(lambda tau: _lag_after_commands(tau)[0])(tau))


def test_time_constant_gradient_is_the_lag_identity_for_positive_tau():
    """Integrating ``tau w' = u - w``: ``phi_tip(T) = phi0 + int u dt - tau (w(T) - w(0))``, so the tip angle's
    derivative in tau is ``-(w(T) - w(0)) - tau dw(T)/dtau``, which tends to ``-(u_last - w(0)) = -5`` as tau -> 0+."""
    for tau in (1e-9, 1e-3, 0.05):
        (_, rate), (angle_gradient, rate_gradient), reverse = _np(_lag_derivatives(tau))
        np.testing.assert_allclose(angle_gradient, -rate - tau * rate_gradient, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(reverse, angle_gradient, rtol=1e-12)
    np.testing.assert_allclose(_lag_derivatives(1e-9)[2], -5.0, rtol=1e-6)


def test_time_constant_gradient_at_zero_is_the_one_sided_limit():
    # d phi_tip / d tau at 0+ = -(u_last - w(0)) = -5 (see the identity above); one-sided differences agree
    angle = lambda tau: float(_lag_derivatives(tau)[0][0])  # noqa: E731
    assert abs((angle(1e-8) - angle(0.0)) / 1e-8 + 5.0) < 1e-6
    np.testing.assert_allclose(_lag_derivatives(0.0)[2], -5.0, rtol=1e-6)  # reverse mode: 0
    np.testing.assert_allclose(_lag_derivatives(0.0)[1][0], -5.0, rtol=1e-6)  # forward mode


@pytest.mark.slow  # > 3 s on 2 cores (compiles)
def test_float32_runs_and_follows_float64():
    plant = _combined()
    wide = _run(plant)
    narrow = _run(plant, q0=Q0_OFF.astype(jnp.float32))
    for name in ("state", "state_estimate", "omega", "distance", "time"):
        assert getattr(narrow, name).dtype == np.float32, name
    assert int(narrow.status) in (Status.ok, Status.reached_end)
    # 4 mm of steering from 0.5 mm off the path (not chaotic): measured 8e-7 mm from float64
    np.testing.assert_allclose(narrow.state[:, :3], wide.state[:, :3], rtol=0, atol=1e-5)
