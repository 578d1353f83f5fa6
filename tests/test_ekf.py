"""The extended Kalman filter of theta (jneedle.ekf) on its own open-loop Monte Carlo.

Truths follow the filter's own process model (the exact zero-order-hold step
plus the random walks of Q), driven by piecewise-constant rotation speeds;
images are the true positions plus Gaussian noise, every ``every`` periods,
``latency`` periods late and held in between. No closed loop: the commands are
fixed sequences, so the filter is tested alone. Scenario: 500 periods of
0.05 s at 1 mm/s (25 mm of insertion), curvature 0.004 /mm, theta near 0.3 rad.
"""

import dataclasses
import functools
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jneedle import model
from jneedle._pytree import pytree_dataclass
from jneedle.ekf import ExtendedKalman, FilterState, nees, nis


@pytree_dataclass
class Frame:
    """Stand-in for the loop's ``jneedle.sensing.Frame``."""

    position: jax.Array
    age: jax.Array
    fresh: jax.Array


DT, V, KAPPA, THETA0, STEPS, NEEDLES = 0.05, 1.0, 0.004, 0.3, 500, 256
#: Omega is constant over blocks of this many periods, drawn in [-OMEGA_MAX, OMEGA_MAX] rad/s.
BLOCK, OMEGA_MAX = 25, 1.5
FILTER = ExtendedKalman(noise_std=0.1, position_std=0.5, theta_std=0.05, position_rate_std=0.002,
                        theta_rate_std=1e-3)


def _sensor_schedule(steps, every, latency):
    """Per period: the period the held image was taken (-1: none yet), its age, and whether it is fresh.

    An image is taken every ``every`` periods from period 0 and arrives ``latency`` periods later.
    """
    k = jnp.arange(steps)
    arrived = k >= latency
    taken = jnp.where(arrived, ((k - latency) // every) * every, -1)
    fresh = arrived & ((k - latency) % every == 0)
    return taken, jnp.where(arrived, k - taken, k), fresh


def _monte_carlo(ekf, key, theta0_offset, kappa_hat, *, steps=STEPS, every=1, latency=0, process_noise=True):
    """One batch of NEEDLES filtered needles. Returns a dict of ``(NEEDLES, steps, ...)`` arrays.

    ``theta0_offset``: true theta0 - theta0_hat, added to a prior draw when
    ``process_noise`` (the consistent case) or alone otherwise. Only ``steps``
    and the filter's static choice recompile (every argument goes in by
    position: jit's cache key includes which keywords were given).
    """
    return _monte_carlo_jit(ekf, key, theta0_offset, kappa_hat, every, latency, process_noise, steps)


@functools.partial(jax.jit, static_argnums=(7,))
def _monte_carlo_jit(ekf, key, theta0_offset, kappa_hat, every, latency, process_noise, steps):
    dtype = jnp.result_type(float)
    taken, age, fresh = _sensor_schedule(steps, every, latency)
    noise_on = jnp.asarray(process_noise, dtype)

    def one(key):
        keys = jax.random.split(key, 6)
        phi0 = jax.random.uniform(keys[0], (), dtype, 0, 2 * math.pi)
        prior = jax.random.normal(keys[1], (4,), dtype)
        theta0 = THETA0 + theta0_offset + noise_on * ekf.theta_std * prior[3]
        q0 = jnp.stack([0.0, 0.0, 0.0, phi0, theta0]).astype(dtype)
        prior_position = q0[:3] + ekf.position_std * prior[:3]
        omegas = jnp.repeat(jax.random.uniform(keys[2], (-(-steps // BLOCK),), dtype, -OMEGA_MAX, OMEGA_MAX),
                            BLOCK)[:steps]
        walk = jax.random.normal(keys[3], (steps, 4), dtype) * math.sqrt(DT) * jnp.stack(
            [ekf.position_rate_std] * 3 + [ekf.theta_rate_std])
        walk = noise_on * walk

        def truth_step(q, inputs):
            omega, w = inputs
            q_next = model.step(q, V, omega, KAPPA, DT) + jnp.stack([w[0], w[1], w[2], 0.0, w[3]])
            return q_next, q

        _, states = jax.lax.scan(truth_step, q0, (omegas, walk))
        images = states[:, :3] + ekf.noise_std * jax.random.normal(keys[4], (steps, 3), dtype)
        positions = jnp.where((taken >= 0)[:, None], images[jnp.maximum(taken, 0)], prior_position)
        frames = Frame(position=positions, age=age.astype(jnp.int32), fresh=fresh)

        def filter_step(state, inputs):
            frame, q, omega, k = inputs
            residual, covariance = ekf.innovation(state, frame, q[3], v=V, dt=DT)
            state, q_hat = ekf.estimate(state, frame, q[3], elapsed=k * DT, v=V, dt=DT, kappa_hat=kappa_hat)
            row = dict(mean=state.mean, nees=nees(state, q[:3], q[4]), nis=nis(residual, covariance),
                       theta_std=jnp.sqrt(state.cov[3, 3]), q_hat=q_hat)
            return ekf.advance(state, q_hat, v=V, omega=omega, dt=DT, kappa_hat=kappa_hat), row

        state = ekf.init(Frame(position=prior_position, age=jnp.int32(0), fresh=jnp.asarray(True)), phi0, THETA0)
        _, rows = jax.lax.scan(filter_step, state, (frames, states, omegas, jnp.arange(steps, dtype=dtype)))
        integrated = THETA0 + kappa_hat * V * DT * jnp.arange(steps, dtype=dtype)
        return dict(rows, truth=states, integrated=integrated, fresh=frames.fresh)

    return jax.vmap(one)(jax.random.split(key, NEEDLES))


def _chi2_bounds(dof, runs, probability=0.99):
    tail = (1 - probability) / 2
    return stats.chi2.ppf(tail, dof * runs) / runs, stats.chi2.ppf(1 - tail, dof * runs) / runs


def _theta_rms(run, k=-1):
    return float(np.sqrt(np.mean((np.asarray(run["mean"][:, k, 3]) - np.asarray(run["truth"][:, k, 4])) ** 2)))


def _report(text):
    """Figures the test measured, printed (pytest -s shows them) for the record."""
    print(f"\n[ekf] {text}")


# --- 1. consistency -----------------------------------------------------------------------------------------------

CHECK_PERIODS = (10, 50, 100, 250, 499)


@pytest.mark.slow
def test_average_nees_and_nis_lie_within_the_two_sided_99_percent_chi_square_bounds():
    """Truths drawn from the filter's own model: NEES ~ chi2(4), NIS ~ chi2(3), averaged over 256 needles."""
    run = _monte_carlo(FILTER, jax.random.key(0), 0.0, KAPPA)
    nees_low, nees_high = _chi2_bounds(4, NEEDLES)
    nis_low, nis_high = _chi2_bounds(3, NEEDLES)
    nees_means = [float(np.mean(run["nees"][:, k])) for k in CHECK_PERIODS]
    nis_means = [float(np.mean(run["nis"][:, k])) for k in CHECK_PERIODS]
    _report(f"NEES averages {np.round(nees_means, 3)} in [{nees_low:.3f}, {nees_high:.3f}]; NIS averages "
            f"{np.round(nis_means, 3)} in [{nis_low:.3f}, {nis_high:.3f}] at periods {CHECK_PERIODS}")
    for k, value in zip(CHECK_PERIODS, nees_means):
        assert nees_low <= value <= nees_high, (k, value)
    for k, value in zip(CHECK_PERIODS, nis_means):
        assert nis_low <= value <= nis_high, (k, value)
    # The reported theta spread is the actual one (the theta marginal of the NEES), and it shrank from the prior.
    rms, spread = _theta_rms(run), float(np.sqrt(np.mean(run["theta_std"][:, -1] ** 2)))
    assert abs(rms / spread - 1) < 0.15, (rms, spread)
    assert rms < 0.1 * FILTER.theta_std


# --- 2. accuracy against the imaging noise and against the integrated estimator ------------------------------------

@pytest.mark.slow
def test_final_theta_error_shrinks_with_the_imaging_noise():
    """Same needles, same normalized noise (common random numbers), noise_std 0.3, 0.1, 0.03 mm."""
    figures = []
    for noise_std in (0.3, 0.1, 0.03):
        run = _monte_carlo(dataclasses.replace(FILTER, noise_std=noise_std), jax.random.key(1), 0.0, KAPPA)
        figures.append(_theta_rms(run))
    _report(f"RMS theta error at t = 25 s for noise_std (0.3, 0.1, 0.03) mm: {np.round(figures, 5)} rad")
    # A random walk of theta seen through the position: the steady-state error scales as noise_std**(1/4),
    # a factor 3**0.25 = 1.32 per step here.
    assert figures[0] > 1.1 * figures[1] > 1.1 ** 2 * figures[2], figures


@pytest.mark.slow
@pytest.mark.parametrize("theta0_offset, kappa_factor", [(0.05, 1.0), (0.0, 1.1), (0.0, 0.9)])
def test_beats_the_integrated_estimator_when_theta0_hat_or_kappa_hat_is_wrong(theta0_offset, kappa_factor):
    """True theta0 = theta0_hat + offset, or kappa_hat = factor * kappa; no random walk in the truth."""
    run = _monte_carlo(FILTER, jax.random.key(2), theta0_offset, kappa_factor * KAPPA, process_noise=False)
    integrated = float(np.sqrt(np.mean((run["integrated"][:, -1] - run["truth"][:, -1, 4]) ** 2)))
    filtered = _theta_rms(run)
    _report(f"theta0 offset {theta0_offset} rad, kappa_hat = {kappa_factor} kappa: RMS theta error at 25 s "
            f"filter {filtered:.5f} rad, integrated {integrated:.5f} rad")
    assert filtered < 0.5 * integrated


# --- 3. sparse and late images ------------------------------------------------------------------------------------

@pytest.mark.slow
def test_images_every_fifth_period_stay_consistent():
    """Fresh only every 5th period (the held frame ignored in between): still chi2(4), fewer images, larger error."""
    run = _monte_carlo(FILTER, jax.random.key(0), 0.0, KAPPA, every=5)
    low, high = _chi2_bounds(4, NEEDLES)
    means = [float(np.mean(run["nees"][:, k])) for k in CHECK_PERIODS]
    _report(f"every 5th period: NEES averages {np.round(means, 3)} in [{low:.3f}, {high:.3f}], "
            f"RMS theta error {_theta_rms(run):.5f} rad")
    assert int(np.asarray(run["fresh"])[0].sum()) == STEPS // 5
    for k, value in zip(CHECK_PERIODS, means):
        assert low <= value <= high, (k, value)
    assert _theta_rms(run) < 0.1 * FILTER.theta_std


@pytest.mark.slow
def test_latency_compensation_removes_most_of_the_bias_of_late_images():
    """Images every 2nd period, 4 periods (0.2 s) late: with compensation consistent-ish and less biased."""
    figures = {}
    for compensate in (True, False):
        ekf = dataclasses.replace(FILTER, latency_compensation=compensate)
        run = _monte_carlo(ekf, jax.random.key(3), 0.0, KAPPA, every=2, latency=4)
        late = slice(STEPS // 2, None)
        theta_error = np.asarray(run["mean"][:, late, 3] - run["truth"][:, late, 4])
        # Along the tip direction (where a late image lags): the error's projection on e(phi, theta).
        truth = np.asarray(run["truth"][:, late])
        direction = np.stack([np.cos(truth[..., 4]), np.sin(truth[..., 4]) * np.cos(truth[..., 3]),
                              np.sin(truth[..., 4]) * np.sin(truth[..., 3])], axis=-1)
        along = np.sum((np.asarray(run["mean"][:, late, :3]) - truth[..., :3]) * direction, axis=-1)
        figures[compensate] = dict(theta_bias=float(theta_error.mean()), theta_rms=_theta_rms(run),
                                   along_bias=float(along.mean()),
                                   nees=[float(np.mean(run["nees"][:, k])) for k in CHECK_PERIODS])
    _report(f"latency 4 periods, images every 2nd: with compensation {figures[True]}; without {figures[False]}")
    on, off = figures[True], figures[False]
    assert abs(on["theta_bias"]) < 0.5 * abs(off["theta_bias"])
    assert abs(on["along_bias"]) < 0.1 * abs(off["along_bias"])
    assert on["theta_rms"] < off["theta_rms"] and on["theta_rms"] < 0.1 * FILTER.theta_std
    assert all(0.75 * 4 < value < 1.5 * 4 for value in on["nees"]), on["nees"]
    assert all(value > 10 * 4 for value in off["nees"][1:]), off["nees"]  # overconfident without it


# --- closed forms of one update and one prediction ------------------------------------------------------------------

# One compiled program per method, shared by the small tests (eager dispatch compiles every primitive once: seconds).
@jax.jit
def _init(ekf, frame, phi, theta0_hat):
    return ekf.init(frame, phi, theta0_hat)


@jax.jit
def _estimate(ekf, state, frame, phi):
    return ekf.estimate(state, frame, phi, elapsed=0.0, v=V, dt=DT, kappa_hat=KAPPA)


@jax.jit
def _advance(ekf, state, q_hat, omega, kappa_hat):
    return ekf.advance(state, q_hat, v=V, omega=omega, dt=DT, kappa_hat=kappa_hat)


def _frame(position, age=0, fresh=True, dtype=jnp.float64):
    return Frame(position=jnp.asarray(position, dtype), age=jnp.asarray(age, jnp.int32), fresh=jnp.asarray(fresh))


def test_one_update_of_a_diagonal_prior_is_the_weighted_mean_and_leaves_theta_alone():
    ekf = ExtendedKalman(noise_std=0.2, position_std=0.5, theta_std=0.05)
    state = _init(ekf, _frame([1.0, 2.0, 3.0]), 0.4, 0.3)
    np.testing.assert_array_equal(state.mean, [1.0, 2.0, 3.0, 0.3])
    np.testing.assert_allclose(state.cov, np.diag([0.25, 0.25, 0.25, 0.05 ** 2]), rtol=1e-15, atol=0)
    image = np.array([1.3, 1.9, 3.05])
    state, q_hat = _estimate(ekf, state, _frame(image), 0.4)
    weight = 0.25 / (0.25 + 0.04)
    np.testing.assert_allclose(state.mean[:3], [1.0, 2.0, 3.0] + weight * (image - [1.0, 2.0, 3.0]), rtol=1e-14)
    np.testing.assert_allclose(np.diag(state.cov)[:3], 0.25 * 0.04 / 0.29, rtol=1e-14)
    assert float(state.mean[3]) == 0.3 and float(state.cov[3, 3]) == 0.05 ** 2
    np.testing.assert_allclose(q_hat, [*state.mean[:3], 0.4, 0.3], rtol=0, atol=0)


def test_a_stale_frame_changes_nothing():
    ekf = FILTER
    state = _advance(ekf, _init(ekf, _frame([0.0, 0.0, 1.0]), 0.2, 0.3), jnp.array([0.0, 0.0, 1.0, 0.2, 0.3]),
                     0.5, KAPPA)
    after, q_hat = _estimate(ekf, state, _frame([5.0, 5.0, 5.0], age=3, fresh=False), 0.2)
    np.testing.assert_array_equal(after.mean, state.mean)
    np.testing.assert_array_equal(after.cov, state.cov)


def test_prediction_is_the_exact_step_and_its_covariance_uses_the_step_jacobian():
    ekf = FILTER
    state = FilterState(mean=jnp.array([1.0, -0.5, 0.2, 0.4]),
                        cov=jnp.array([[0.3, 0.01, 0.0, 0.002], [0.01, 0.2, 0.0, -0.001], [0.0, 0.0, 0.25, 0.0],
                                       [0.002, -0.001, 0.0, 0.003]]))
    phi, omega, kappa_hat = 0.7, 1.3, 0.005
    predicted = _advance(ekf, state, jnp.array([1.0, -0.5, 0.2, phi, 0.4]), omega, kappa_hat)
    q = np.array([1.0, -0.5, 0.2, phi, 0.4])
    expected = np.asarray(model.step(q, V, omega, kappa_hat, DT))[[0, 1, 2, 4]]
    np.testing.assert_allclose(predicted.mean, expected, rtol=1e-15, atol=1e-15)
    # The Jacobian by central differences of the exact step (theta column only; the position columns are I).
    h = 1e-6
    column = (np.asarray(model.step(q + [0, 0, 0, 0, h], V, omega, kappa_hat, DT))
              - np.asarray(model.step(q - [0, 0, 0, 0, h], V, omega, kappa_hat, DT)))[[0, 1, 2, 4]] / (2 * h)
    jacobian = np.eye(4)
    jacobian[:, 3] = column
    rates = np.array([ekf.position_rate_std] * 3 + [ekf.theta_rate_std]) ** 2 * DT
    np.testing.assert_allclose(predicted.cov, jacobian @ np.asarray(state.cov) @ jacobian.T + np.diag(rates),
                               rtol=1e-8, atol=1e-14)


def test_latency_compensation_is_exact_for_a_straight_needle_along_its_estimated_direction():
    """theta = 0, kappa = 0: the tip moves along x; an image `age` periods old is v age dt behind."""
    ekf = FILTER
    state = FilterState(mean=jnp.array([10.0, 1.0, -2.0, 0.0]), cov=jnp.eye(4) * 0.01)
    late = _frame([10.0 - V * 4 * DT, 1.0, -2.0], age=4)
    residual, _ = ekf.innovation(state, late, 0.3, v=V, dt=DT)
    np.testing.assert_allclose(residual, 0.0, atol=1e-14)
    residual, _ = ExtendedKalman(0.1, latency_compensation=False).innovation(state, late, 0.3, v=V, dt=DT)
    np.testing.assert_allclose(residual, [-V * 4 * DT, 0.0, 0.0], atol=1e-14)


# --- 4. NaN, checks, dtype, gradients ------------------------------------------------------------------------------

def test_a_nan_image_gives_a_nan_estimate_and_a_nan_stale_one_is_ignored():
    ekf = FILTER
    state = _init(ekf, _frame([0.0, 0.0, 1.0]), 0.2, 0.3)
    bad, q_hat = _estimate(ekf, state, _frame([np.nan, 0.0, 1.0]), 0.2)
    assert np.all(np.isnan(bad.mean)) and np.all(np.isnan(np.asarray(q_hat)[[0, 1, 2, 4]]))
    later = _advance(ekf, bad, q_hat, 0.5, KAPPA)
    assert np.all(np.isnan(later.mean))  # and it stays NaN: never silently finite again
    # A NaN held in a stale frame is never used, in value or in gradient.
    def loss(theta0_hat):
        s = ekf.init(_frame([0.0, 0.0, 1.0]), 0.2, theta0_hat)
        s, q = ekf.estimate(s, _frame([np.nan, 0.0, 1.0], age=2, fresh=False), 0.2, elapsed=0.0, v=V, dt=DT,
                            kappa_hat=KAPPA)
        return q[4] + s.cov[3, 3]
    value, gradient = jax.jit(jax.value_and_grad(loss))(0.3)
    assert np.isfinite(value) and float(gradient) == 1.0


@pytest.mark.parametrize("field, value, message", [
    ("noise_std", 0.0, "`noise_std` must be finite and > 0 (mm), got 0.0"),
    ("noise_std", np.nan, "`noise_std` must be finite and > 0 (mm), got nan"),
    ("position_std", -1.0, "`position_std` must be finite and > 0 (mm), got -1.0"),
    ("theta_std", np.inf, "`theta_std` must be finite and > 0 (rad), got inf"),
    ("position_rate_std", -0.1, "`position_rate_std` must be finite and >= 0 (mm/sqrt(s)), got -0.1"),
    ("theta_rate_std", np.nan, "`theta_rate_std` must be finite and >= 0 (rad/sqrt(s)), got nan"),
    ("theta_rate_std", 1e-3 + 1j, "`theta_rate_std` must be real"),
    ("noise_std", [0.1, 0.2], "`noise_std` must be a scalar (mm), got shape (2,)"),
    ("noise_std", "0.1", "`noise_std` must be a number (mm), got '0.1'"),
    ("latency_compensation", "yes", "`latency_compensation` must be True or False, got 'yes'"),
])
def test_check_names_the_field_the_value_and_the_range(field, value, message):
    with pytest.raises(ValueError, match="ExtendedKalman: " + re.escape(message)):
        dataclasses.replace(FILTER, **{field: value}).check()
    with pytest.raises(ValueError, match=re.escape(message)):  # init checks too
        dataclasses.replace(FILTER, **{field: value}).init(_frame([0.0, 0.0, 0.0]), 0.0, 0.3)


def test_check_accepts_zero_rates_and_returns_self_and_init_refuses_a_batch():
    ekf = ExtendedKalman(noise_std=0.1, position_rate_std=0.0, theta_rate_std=0.0)
    assert ekf.check() is ekf
    with pytest.raises(ValueError, match=r"`frame.position` must have shape \(3,\)"):
        ekf.init(_frame(np.zeros((2, 3))), 0.0, 0.3)


def _rollout(ekf, images, phis, omegas, fresh, ages, theta0_hat, kappa_hat):
    """A filtered run over given inputs (one needle); returns (final state, q_hat rows)."""
    def body(state, inputs):
        image, phi, omega, is_fresh, age = inputs
        frame = Frame(position=image, age=age, fresh=is_fresh)
        state, q_hat = ekf.estimate(state, frame, phi, elapsed=0.0, v=V, dt=DT, kappa_hat=kappa_hat)
        return ekf.advance(state, q_hat, v=V, omega=omega, dt=DT, kappa_hat=kappa_hat), q_hat

    state = ekf.init(Frame(position=images[0], age=ages[0], fresh=fresh[0]), phis[0], theta0_hat)
    return jax.lax.scan(body, state, (images, phis, omegas, fresh, ages))


@functools.lru_cache(maxsize=None)  # the 500-step inputs serve two tests: one eager generation
def _inputs(steps, dtype=jnp.float64, seed=5):
    """Images of one needle's true run (noise 0.1 mm), fresh every 3rd period, 1 period late."""
    omegas = np.repeat(np.random.default_rng(seed).uniform(-1.5, 1.5, -(-steps // BLOCK)), BLOCK)[:steps]
    q = np.array([0.0, 0.0, 0.0, 0.3, 0.32])
    states = []
    for omega in omegas:
        states.append(q)
        q = np.asarray(model.step(q, V, omega, KAPPA, DT))
    states = np.array(states)
    images = np.roll(states[:, :3], 1, axis=0) + 0.1 * np.random.default_rng(seed + 1).normal(size=(steps, 3))
    fresh = np.arange(steps) % 3 == 1
    ages = np.where(fresh, 1, (np.arange(steps) - 1) % 3 + 1).astype(np.int32)
    return (jnp.asarray(images, dtype), jnp.asarray(states[:, 3], dtype), jnp.asarray(omegas, dtype),
            jnp.asarray(fresh), jnp.asarray(ages)), states


def test_float32_inputs_give_float32_results_close_to_float64():
    inputs64, states = _inputs(STEPS)
    inputs32 = tuple(x.astype(jnp.float32) if x.dtype == jnp.float64 else x for x in inputs64)
    # Parameters as float64 arrays and Python floats: the image's dtype still wins.
    run = jax.jit(_rollout)
    final32, rows32 = run(FILTER, *inputs32, jnp.float64(0.3), KAPPA)
    final64, rows64 = run(FILTER, *inputs64, 0.3, KAPPA)
    assert final32.mean.dtype == final32.cov.dtype == rows32.dtype == jnp.float32
    assert final64.mean.dtype == rows64.dtype == jnp.float64
    np.testing.assert_allclose(rows32[:, 4], rows64[:, 4], atol=2e-5)
    np.testing.assert_allclose(rows32[:, :3], rows64[:, :3], atol=2e-4)
    assert np.all(np.linalg.eigvalsh(np.asarray(final32.cov, np.float64)) > 0)
    assert abs(float(rows64[-1, 4]) - states[-1, 4]) < 0.01  # it tracks


@pytest.mark.slow
def test_gradient_through_a_500_step_filtered_rollout_is_finite_and_matches_finite_differences():
    inputs, states = _inputs(STEPS)

    def loss(ekf, theta0_hat):
        _, rows = _rollout(ekf, *inputs, theta0_hat, KAPPA)
        return jnp.mean((rows[:, 4] - jnp.asarray(states[:, 4])) ** 2)

    value_and_grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    _, (grad_filter, grad_theta0) = value_and_grad(FILTER, 0.3)
    leaves = jax.tree.leaves(grad_filter) + [grad_theta0]
    assert len(leaves) == 6 and all(np.isfinite(float(g)) for g in leaves)
    h = 1e-6
    central = (value_and_grad(FILTER, 0.3 + h)[0] - value_and_grad(FILTER, 0.3 - h)[0]) / (2 * h)
    np.testing.assert_allclose(float(grad_theta0), float(central), rtol=1e-5)


# --- 5. jit and vmap against the eager call -----------------------------------------------------------------------

@pytest.mark.slow
def test_jit_and_vmap_give_the_eager_numbers():
    steps = 12
    inputs, _ = _inputs(steps)
    state = FILTER.init(Frame(position=inputs[0][0], age=inputs[4][0], fresh=inputs[3][0]), inputs[1][0], 0.3)
    eager = []
    for image, phi, omega, fresh, age in zip(*inputs):
        state, q_hat = FILTER.estimate(state, Frame(image, age, fresh), phi, elapsed=0.0, v=V, dt=DT,
                                       kappa_hat=KAPPA)
        state = FILTER.advance(state, q_hat, v=V, omega=omega, dt=DT, kappa_hat=KAPPA)
        eager.append(q_hat)
    eager = np.array(eager)
    rollout = jax.jit(_rollout)
    # The filter's figures and theta0_hat as float64 scalars, not Python floats (weakly typed, a separate
    # program): the same values, and the program the one-at-a-time runs below reuse.
    final, rows = rollout(jax.tree.map(np.float64, FILTER), *inputs, np.float64(0.3), KAPPA)
    np.testing.assert_allclose(rows, eager, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(final.cov, state.cov, rtol=1e-13, atol=1e-16)
    # A batch of three needles (different filters and priors too) against one at a time; built and sliced in
    # NumPy (eager JAX slices compile a program per shape).
    batch = tuple(np.stack([x, x, x]) for x in inputs)
    batch = (batch[0] + np.array([0.0, 0.05, -0.05])[:, None, None],) + batch[1:]
    filters = jax.tree.map(lambda x: np.asarray([x, 1.5 * x, 0.7 * x]), FILTER)
    theta0_hats = np.array([0.3, 0.32, 0.28])
    _, batched = jax.jit(jax.vmap(_rollout, in_axes=(0, 0, 0, 0, 0, 0, 0, None)))(filters, *batch, theta0_hats,
                                                                                   KAPPA)
    for i in range(3):
        one = jax.tree.map(lambda x: x[i], filters)
        _, rows = rollout(one, *(x[i] for x in batch), theta0_hats[i], KAPPA)
        np.testing.assert_allclose(batched[i], rows, rtol=1e-13, atol=1e-13)
