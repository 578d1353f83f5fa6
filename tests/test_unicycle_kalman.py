"""The error-state EKF on SE(3) (jneedle.ekf.UnicycleKalman) against unicycle truths.

Open-loop Monte Carlo: truths follow the filter's own process model (the exact
SE(3) step of the unicycle plus the random walks of Q: a world-frame position
walk and a body-frame rotation walk ``R <- R exp(n)``), driven by
piecewise-constant shaft rotation speeds; images are the true positions plus
Gaussian noise, every period, held in between when sparser. Scenario: 500
periods of 0.05 s at 1 mm/s (25 mm of insertion), curvature 0.01 /mm, bending
angle near 0.3 rad, shaft speeds uniform in [-1.5, 1.5] rad/s over blocks of 25
periods (the bending plane turns with the shaft; the roll is seen, slowly, through it).
Then the closed loop of the paper's helix scenario on the Unicycle plant.
"""

import dataclasses
import functools
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import linalg, stats
from scipy.spatial.transform import Rotation

import jneedle
from jneedle import se3
from jneedle._pytree import pytree_dataclass
from jneedle.ekf import ExtendedKalman, PoseFilterState, UnicycleKalman, _so3_log, nis, pose_error, pose_nees
from jneedle.model import rotation_matrix


@pytree_dataclass
class Frame:
    """Stand-in for the loop's ``jneedle.sensing.Frame``."""

    position: jax.Array
    age: jax.Array
    fresh: jax.Array


DT, V, KAPPA, THETA0, STEPS, NEEDLES = 0.05, 1.0, 0.01, 0.3, 500, 256
#: Omega is constant over blocks of this many periods, drawn in [-OMEGA_MAX, OMEGA_MAX] rad/s.
BLOCK, OMEGA_MAX = 25, 1.5
FILTER = UnicycleKalman(noise_std=0.1, position_std=0.5, angle_std=0.05, position_rate_std=0.002,
                        angle_rate_std=2e-3)


def _reduced(ukf):
    """The reduced-model ExtendedKalman with the same noise figures."""
    return ExtendedKalman(noise_std=ukf.noise_std, position_std=ukf.position_std, theta_std=ukf.angle_std,
                          position_rate_std=ukf.position_rate_std, theta_rate_std=ukf.angle_rate_std)


def _exp(w):
    return se3.exp_twist(w, jnp.zeros_like(w), 1.0)[0]


# NumPy references for the small tests (eager JAX calls compile every primitive: seconds).
def _np_hat(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _np_rotation(phi, theta):
    """Rx(phi) Rz(theta), the reduced model's tip frame."""
    c, s, C, S = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]]) @ np.array([[C, -S, 0], [S, C, 0], [0, 0, 1.0]])


def _np_bending(rotation):
    rotation = np.asarray(rotation)
    return math.atan2(math.hypot(rotation[1, 0], rotation[2, 0]), rotation[0, 0])


def _sensor_schedule(steps, every, latency):
    """Per period: the period the held image was taken (-1: none yet), its age, and whether it is fresh."""
    k = jnp.arange(steps)
    arrived = k >= latency
    taken = jnp.where(arrived, ((k - latency) // every) * every, -1)
    fresh = arrived & ((k - latency) % every == 0)
    return taken, jnp.where(arrived, k - taken, k), fresh


@functools.lru_cache(maxsize=None)
def _draws(seed, steps=STEPS):
    """The unit random numbers of NEEDLES needles, drawn by NumPy (a jax.random program costs seconds to compile)."""
    rng = np.random.default_rng(seed)
    return dict(phi0=rng.uniform(0, 2 * math.pi, NEEDLES), prior=rng.normal(size=(NEEDLES, 6)),
                omegas=np.repeat(rng.uniform(-OMEGA_MAX, OMEGA_MAX, (NEEDLES, -(-steps // BLOCK))), BLOCK,
                                 axis=1)[:, :steps],
                walk=rng.normal(size=(NEEDLES, steps, 6)), noise=rng.normal(size=(NEEDLES, steps, 3)))


def _monte_carlo(ukf, seed, kappa_hat=KAPPA, *, every=1, latency=0, steps=STEPS):
    """NEEDLES filtered needles; a dict of ``(NEEDLES, steps, ...)`` rows. Only ``steps`` and statics recompile."""
    return _monte_carlo_jit(ukf, _draws(seed, steps), kappa_hat, every, latency, steps)


@functools.partial(jax.jit, static_argnums=(5,))
def _monte_carlo_jit(ukf, draws, kappa_hat, every, latency, steps):
    dtype = jnp.result_type(float)
    taken, age, fresh = _sensor_schedule(steps, every, latency)
    ekf = _reduced(ukf)

    def one(draw):
        phi0, prior, omegas = draw["phi0"], draw["prior"], draw["omegas"]
        rotation0 = rotation_matrix(phi0, THETA0) @ _exp(ukf.angle_std * prior[3:])
        prior_position = ukf.position_std * prior[:3]  # the truth starts at 0
        walk = draw["walk"] * math.sqrt(DT) * jnp.stack([ukf.position_rate_std] * 3 + [ukf.angle_rate_std] * 3)

        def truth_step(pose, inputs):
            omega, w = inputs
            position, rotation, angle = pose
            p, r = se3.unicycle_step(position, rotation, V, omega, KAPPA, DT)
            return (p + w[:3], r @ _exp(w[3:]), angle + omega * DT), pose

        _, (positions, rotations, angles) = jax.lax.scan(truth_step, (jnp.zeros(3, dtype), rotation0, phi0),
                                                         (omegas, walk))
        images = positions + ukf.noise_std * draw["noise"]
        held = jnp.where((taken >= 0)[:, None], images[jnp.maximum(taken, 0)], prior_position)
        frames = Frame(position=held, age=age.astype(jnp.int32), fresh=fresh)
        first = Frame(position=prior_position, age=jnp.int32(0), fresh=jnp.asarray(True))

        def filter_step(states, inputs):
            state, reduced = states
            frame, position, rotation, phi, omega, k = inputs
            residual, covariance = ukf.innovation(state, frame, v=V, dt=DT)
            state, q_hat = ukf.estimate(state, frame, phi, elapsed=k * DT, v=V, dt=DT, kappa_hat=kappa_hat)
            reduced, q_reduced = ekf.estimate(reduced, frame, phi, elapsed=k * DT, v=V, dt=DT, kappa_hat=kappa_hat)
            error = pose_error(state, position, rotation)
            row = dict(nees=pose_nees(state, position, rotation), nis=nis(residual, covariance),
                       theta_error=q_hat[4] - se3.bending_angle(rotation),
                       reduced_theta_error=q_reduced[4] - se3.bending_angle(rotation),
                       rotation_error=jnp.linalg.norm(error[3:]), position_error=jnp.linalg.norm(error[:3]),
                       position=state.position)
            state = ukf.advance(state, q_hat, v=V, omega=omega, dt=DT, kappa_hat=kappa_hat)
            reduced = ekf.advance(reduced, q_reduced, v=V, omega=omega, dt=DT, kappa_hat=kappa_hat)
            return (state, reduced), row

        states = (ukf.init(first, phi0, THETA0), ekf.init(first, phi0, THETA0))
        _, rows = jax.lax.scan(filter_step, states, (frames, positions, rotations, angles, omegas,
                                                     jnp.arange(steps, dtype=dtype)))
        bending = jax.vmap(se3.bending_angle)(rotations)
        integrated = THETA0 + kappa_hat * V * DT * jnp.arange(steps, dtype=dtype)
        return dict(rows, integrated_theta_error=integrated - bending, fresh=fresh)

    return jax.vmap(one)(draws)


def _chi2_bounds(dof, runs, probability=0.99):
    tail = (1 - probability) / 2
    return stats.chi2.ppf(tail, dof * runs) / runs, stats.chi2.ppf(1 - tail, dof * runs) / runs


def _rms(x, k=-1):
    return float(np.sqrt(np.mean(np.asarray(x)[:, k] ** 2)))


def _report(text):
    """Figures the test measured, printed (pytest -s shows them) for the record."""
    print(f"\n[unicycle_kalman] {text}")


# --- closed loop: the paper's helix on the unicycle, imaged ----------------------------------------------------------
# First in the file: the longest test (mostly the loop's compilation), and xdist hands out tests in file order.

@pytest.mark.slow
def test_closed_loop_helix_on_the_unicycle_with_imaging():
    """FL, 20 Hz imaging, 100 ms latency, 0.1 mm noise, 8 perturbed starts.

    Measured with the same starts and keys (float64): RMSE median 0.260 mm (max 0.60) with this filter,
    0.313 mm (max 0.46) with the default IntegratedCurvature, 6.18 mm (max 6.56) with ExtendedKalman (rows
    every 50 periods; this filter's with every period's row: 0.260 mm, max 0.60). The filter's estimate is
    within 0.02 mm and 0.003 rad (RMS) of the tip (every row: 0.019 mm, 0.0030 rad); the ~0.3 mm is FL's on
    the unicycle under any imaging noise (on 4 of the starts, at 0.01 mm noise, the default estimator gives
    0.37 mm and this filter 0.38 mm; at no noise 0.017 and 0.006 mm): the controller, not the estimate, sets it.
    """
    scenario = jneedle.scenarios.helix()
    q0 = jneedle.scenarios.perturbed_starts(scenario, jax.random.key(2), 8)
    # Every period's row: rows every 50 compile the loop's body three times (first row, between rows, last).
    trajectory = scenario.run(q0=q0, plant=jneedle.plants.Unicycle(),
                              sensor=jneedle.sensing.Imaging(period=5, latency=10, noise_std=0.1),
                              estimator=UnicycleKalman(noise_std=0.1), key=jax.random.key(0),
                              outputs=("state", "state_estimate", "distance", "active"))  # the rows read here
    rmse = np.asarray(jax.vmap(jneedle.metrics.rmse)(trajectory))
    active = np.asarray(trajectory.active)
    error = np.asarray(trajectory.state_estimate - trajectory.state)
    position_error = float(np.sqrt(np.mean(np.sum(error[..., :3] ** 2, axis=-1)[active])))
    theta_error = float(np.sqrt(np.mean(error[..., 4][active] ** 2)))
    _report(f"closed-loop helix, Unicycle, Imaging(5, 10, 0.1): RMSE median {np.median(rmse):.4f} mm (per needle "
            f"{np.round(rmse, 3)}); estimate vs truth over the saved rows: position {position_error:.4f} mm RMS, "
            f"bending angle {theta_error:.5f} rad RMS")
    assert np.all(np.asarray(trajectory.status) == jneedle.closed_loop.Status.reached_end)
    assert np.median(rmse) < 0.4 and rmse.max() < 1.0
    assert position_error < 0.05 and theta_error < 0.01


# --- consistency (open loop, the filter's own model) -----------------------------------------------------------------

CHECK_PERIODS = (10, 50, 100, 250, 499)


@pytest.mark.slow
def test_average_pose_nees_and_nis_lie_within_the_two_sided_99_percent_chi_square_bounds():
    """Truths drawn from the filter's own model: pose NEES ~ chi2(6), NIS ~ chi2(3), averaged over 256 needles."""
    run = _monte_carlo(FILTER, 0)
    nees_low, nees_high = _chi2_bounds(6, NEEDLES)
    nis_low, nis_high = _chi2_bounds(3, NEEDLES)
    nees_means = [float(np.mean(run["nees"][:, k])) for k in CHECK_PERIODS]
    nis_means = [float(np.mean(run["nis"][:, k])) for k in CHECK_PERIODS]
    _report(f"pose NEES averages {np.round(nees_means, 3)} in [{nees_low:.3f}, {nees_high:.3f}]; NIS averages "
            f"{np.round(nis_means, 3)} in [{nis_low:.3f}, {nis_high:.3f}] at periods {CHECK_PERIODS}")
    for k, value in zip(CHECK_PERIODS, nees_means):
        assert nees_low <= value <= nees_high, (k, value)
    for k, value in zip(CHECK_PERIODS, nis_means):
        assert nis_low <= value <= nis_high, (k, value)
    # The heading is learnt: the bending-angle error falls far below the prior's.
    assert _rms(run["theta_error"]) < 0.2 * FILTER.angle_std


# --- accuracy against the imaging noise ------------------------------------------------------------------------------

@pytest.mark.slow
def test_bending_angle_and_rotation_errors_shrink_with_the_imaging_noise():
    """Same needles, same normalized noise (common random numbers), noise_std 0.3, 0.1, 0.03 mm."""
    theta, rotation, position = [], [], []
    for noise_std in (0.3, 0.1, 0.03):
        run = _monte_carlo(dataclasses.replace(FILTER, noise_std=noise_std), 1)
        theta.append(_rms(run["theta_error"]))
        rotation.append(_rms(run["rotation_error"]))
        position.append(_rms(run["position_error"]))
    _report(f"at t = 25 s for noise_std (0.3, 0.1, 0.03) mm: RMS bending-angle error {np.round(theta, 5)} rad, "
            f"RMS rotation error |log(R_hat^T R)| {np.round(rotation, 5)} rad, RMS position error "
            f"{np.round(position, 5)} mm")
    # The heading, a random walk seen through the position, as noise_std**(1/4) (3**0.25 = 1.32 per step);
    # the roll about the shaft (most of the rotation error) is seen only through the bending plane, slowly.
    assert theta[0] > 1.15 * theta[1] > 1.15 ** 2 * theta[2], theta
    assert rotation[0] > 1.05 * rotation[1] > 1.05 ** 2 * rotation[2], rotation
    assert position[0] > 1.5 * position[1] > 1.5 ** 2 * position[2], position


# --- against the reduced-model filter and the integrated estimate ----------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("kappa_factor", [1.0, 1.1])
def test_bending_angle_error_is_far_below_the_reduced_ekf_and_the_integrated_estimate(kappa_factor):
    """The same unicycle truths and images; kappa_hat = factor * kappa (1.1: the paper's 10 % error)."""
    run = _monte_carlo(FILTER, 2, kappa_factor * KAPPA)
    figures = {name: _rms(run[name]) for name in ("theta_error", "reduced_theta_error", "integrated_theta_error")}
    over_time = {name: float(np.sqrt(np.mean(np.asarray(run[name])[:, 100:] ** 2)))
                 for name in ("theta_error", "reduced_theta_error", "integrated_theta_error")}
    _report(f"kappa_hat = {kappa_factor} kappa: RMS bending-angle error at 25 s (periods 100-499): UnicycleKalman "
            f"{figures['theta_error']:.5f} ({over_time['theta_error']:.5f}) rad, ExtendedKalman "
            f"{figures['reduced_theta_error']:.5f} ({over_time['reduced_theta_error']:.5f}) rad, integrated "
            f"{figures['integrated_theta_error']:.5f} ({over_time['integrated_theta_error']:.5f}) rad")
    for figure in (figures, over_time):
        assert figure["theta_error"] < 0.05 * figure["reduced_theta_error"]
        assert figure["theta_error"] < 0.1 * figure["integrated_theta_error"]


@pytest.mark.slow
def test_images_every_fifth_period_two_late_stay_nearly_consistent():
    """Fresh only every 5th period, 2 periods late (first-order latency compensation): NEES near 6."""
    run = _monte_carlo(FILTER, 3, every=5, latency=2)
    means = [float(np.mean(run["nees"][:, k])) for k in CHECK_PERIODS]
    _report(f"every 5th period, 2 late: pose NEES averages {np.round(means, 3)}, RMS bending-angle error "
            f"{_rms(run['theta_error']):.5f} rad")
    assert int(np.asarray(run["fresh"])[0].sum()) == (STEPS - 2 + 4) // 5
    assert all(0.8 * 6 < value < 1.25 * 6 for value in means), means
    assert _rms(run["theta_error"]) < 0.2 * FILTER.angle_std


# --- closed forms of one update and one prediction -------------------------------------------------------------------

# One compiled program per method, shared by the small tests.
@jax.jit
def _init(ukf, frame, phi, theta0_hat):
    return ukf.init(frame, phi, theta0_hat)


@jax.jit
def _estimate(ukf, state, frame, phi):
    return ukf.estimate(state, frame, phi, elapsed=0.0, v=V, dt=DT, kappa_hat=KAPPA)


@jax.jit
def _advance(ukf, state, q_hat, omega, kappa_hat):
    return ukf.advance(state, q_hat, v=V, omega=omega, dt=DT, kappa_hat=kappa_hat)


def _frame(position, age=0, fresh=True, dtype=jnp.float64):
    return Frame(position=jnp.asarray(position, dtype), age=jnp.asarray(age, jnp.int32), fresh=jnp.asarray(fresh))


def _state():
    """A predicted state with a full, well-conditioned covariance."""
    a = np.random.default_rng(7).normal(size=(6, 6))
    cov = 0.01 * (a @ a.T) + 0.01 * np.eye(6)
    rotation = _np_rotation(0.7, 0.4) @ Rotation.from_rotvec([0.05, -0.02, 0.03]).as_matrix()
    return PoseFilterState(position=jnp.array([1.0, -0.5, 0.2]), rotation=jnp.asarray(rotation), cov=jnp.asarray(cov))


def test_init_is_the_unicycle_plants_start_and_the_diagonal_prior():
    ukf = UnicycleKalman(noise_std=0.2, position_std=0.5, angle_std=0.05)
    state = _init(ukf, _frame([1.0, 2.0, 3.0]), 0.4, 0.3)
    plant_rotation = jax.jit(jneedle.plants.Unicycle().init)(jnp.array([1.0, 2.0, 3.0, 0.4, 0.3]))[2]
    np.testing.assert_array_equal(state.position, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(state.rotation, plant_rotation, rtol=0, atol=1e-16)
    np.testing.assert_allclose(state.cov, np.diag([0.25] * 3 + [0.05 ** 2] * 3), rtol=1e-15, atol=0)
    assert UnicycleKalman.exact_position is False and ukf.exact_position is False


def test_one_update_is_the_joseph_form_then_injection_and_reset():
    ukf = FILTER
    state = _state()
    image = np.array([1.2, -0.4, 0.25])
    updated, q_hat = _estimate(ukf, state, _frame(image), 0.9)
    P, r2 = np.asarray(state.cov), ukf.noise_std ** 2
    H = np.hstack([np.eye(3), np.zeros((3, 3))])
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + r2 * np.eye(3))
    dx = K @ (image - np.asarray(state.position))
    joseph = (np.eye(6) - K @ H) @ P @ (np.eye(6) - K @ H).T + r2 * K @ K.T
    G = np.eye(6)
    G[3:, 3:] -= 0.5 * _np_hat(dx[3:])
    np.testing.assert_allclose(updated.position, np.asarray(state.position) + dx[:3], rtol=1e-14)
    np.testing.assert_allclose(updated.rotation, np.asarray(state.rotation) @ Rotation.from_rotvec(dx[3:]).as_matrix(),
                               rtol=0, atol=1e-15)
    np.testing.assert_allclose(updated.cov, G @ joseph @ G.T, rtol=1e-12, atol=1e-16)
    np.testing.assert_allclose(q_hat, [*updated.position, 0.9, _np_bending(updated.rotation)], rtol=0, atol=1e-16)
    assert np.all(np.linalg.eigvalsh(np.asarray(updated.cov)) > 0)


def test_a_stale_frame_changes_nothing():
    state = _state()
    after, q_hat = _estimate(FILTER, state, _frame([5.0, 5.0, 5.0], age=3, fresh=False), 0.2)
    for new, old in zip(jax.tree.leaves(after), jax.tree.leaves(state)):
        np.testing.assert_array_equal(new, old)
    assert float(q_hat[3]) == 0.2 and float(q_hat[4]) == pytest.approx(_np_bending(state.rotation), abs=1e-16)


def _twist_step(position, rotation, omega, kappa):
    """The exact step in NumPy: the pose times scipy's expm of the 4x4 body twist (an independent reference)."""
    twist = np.zeros((4, 4))
    twist[:3, :3] = _np_hat([omega, 0.0, kappa * V]) * DT
    twist[0, 3] = V * DT
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, position
    pose = pose @ linalg.expm(twist)
    return pose[:3, 3], pose[:3, :3]


def _rotvec(matrix):
    return Rotation.from_matrix(matrix).as_rotvec()


def test_prediction_is_the_exact_step_and_F_is_the_jacobian_of_the_step_in_error_coordinates():
    """F (closed form) against central differences of delta -> step(x [+] delta) [-] step(x) (NumPy, scipy expm)."""
    state, (omega, kappa_hat) = _state(), (2.3, 0.008)
    # q_hat is unused by this filter; an array (what the loop passes) shares _advance's program with the NaN test.
    predicted = _advance(FILTER, state, np.zeros(5), omega, kappa_hat)
    position, rotation = np.asarray(state.position), np.asarray(state.rotation)
    p, R = _twist_step(position, rotation, omega, kappa_hat)
    np.testing.assert_allclose(predicted.position, p, rtol=0, atol=1e-14)
    np.testing.assert_allclose(predicted.rotation, R, rtol=0, atol=1e-15)

    def stepped_error(delta):
        p_next, R_next = _twist_step(position + delta[:3], rotation @ Rotation.from_rotvec(delta[3:]).as_matrix(),
                                     omega, kappa_hat)
        return np.concatenate([p_next - p, _rotvec(R.T @ R_next)])

    h = 1e-6
    differences = np.stack([(stepped_error(h * e) - stepped_error(-h * e)) / (2 * h) for e in np.eye(6)], axis=1)
    _, closed_form = jax.jit(FILTER.transition)(state, v=V, omega=omega, dt=DT, kappa_hat=kappa_hat)
    np.testing.assert_allclose(closed_form, differences, rtol=0, atol=1e-9)
    rates = np.array([FILTER.position_rate_std] * 3 + [FILTER.angle_rate_std] * 3) ** 2 * DT
    F = np.asarray(closed_form)
    np.testing.assert_allclose(predicted.cov, F @ np.asarray(state.cov) @ F.T + np.diag(rates), rtol=1e-13,
                               atol=1e-17)


def test_latency_compensation_is_exact_for_a_straight_needle_along_its_estimated_direction():
    """The tip moves along R e1; an image `age` periods old is v age dt behind, whatever the orientation."""
    state = _state()
    direction = np.asarray(state.rotation)[:, 0]
    late = _frame(np.asarray(state.position) - V * 4 * DT * direction, age=4)
    residual, covariance = FILTER.innovation(state, late, v=V, dt=DT)
    np.testing.assert_allclose(residual, 0.0, atol=1e-15)
    np.testing.assert_allclose(covariance, np.asarray(state.cov)[:3, :3] + 0.01 * np.eye(3), rtol=1e-15)
    residual, _ = dataclasses.replace(FILTER, latency_compensation=False).innovation(state, late, v=V, dt=DT)
    np.testing.assert_allclose(residual, -V * 4 * DT * direction, atol=1e-15)


@jax.jit
def _logs(matrices):
    """_so3_log of each matrix, and the Jacobian of w -> log(exp(w)) at w = 0."""
    return jax.vmap(_so3_log)(matrices), jax.jacfwd(lambda w: _so3_log(_exp(w)))(jnp.zeros(3))


def test_so3_log_inverts_the_exponential_from_zero_to_pi_and_is_smooth_at_the_identity():
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-12, 1e-8, 1e-4, 0.02, 0.05, 0.3, 1.0, 2.0, 2.1, 2.5, 3.0, 3.1, 3.14159],
                             rng.uniform(0, math.pi, 26)])
    vectors = axes * angles[:, None]
    matrices = np.concatenate([Rotation.from_rotvec(vectors).as_matrix(), [np.diag([1.0, -1.0, -1.0])],
                               [np.full((3, 3), np.nan)]])
    logs, jacobian = _logs(jnp.asarray(matrices))
    logs = np.asarray(logs)
    np.testing.assert_allclose(logs[:40], vectors, rtol=0, atol=2e-15)
    np.testing.assert_allclose(np.abs(logs[40]), [math.pi, 0, 0], atol=1e-15)  # a rotation by exactly pi
    assert np.all(np.isnan(logs[41]))
    # The derivative at the identity: d log(exp(w)) / dw = I (the series branch, no 0/0).
    np.testing.assert_allclose(jacobian, np.eye(3), atol=1e-15)


# --- NaN, checks, dtype, gradients, transformations ------------------------------------------------------------------

def test_a_nan_image_gives_a_nan_estimate_and_a_nan_stale_one_is_ignored():
    state = _init(FILTER, _frame([0.0, 0.0, 1.0]), 0.2, 0.3)
    bad, q_hat = _estimate(FILTER, state, _frame([np.nan, 0.0, 1.0]), 0.2)
    assert np.all(np.isnan(bad.position)) and np.all(np.isnan(bad.rotation))
    assert np.all(np.isnan(np.asarray(q_hat)[[0, 1, 2, 4]]))
    later = _advance(FILTER, bad, q_hat, 0.5, KAPPA)
    assert np.all(np.isnan(later.position)) and np.all(np.isnan(later.rotation))  # and it stays NaN

    def loss(theta0_hat):
        s = FILTER.init(_frame([0.0, 0.0, 1.0]), 0.2, theta0_hat)
        s, q = FILTER.estimate(s, _frame([np.nan, 0.0, 1.0], age=2, fresh=False), 0.2, elapsed=0.0, v=V, dt=DT,
                               kappa_hat=KAPPA)
        return q[4] + jnp.sum(s.cov)

    value, gradient = jax.jit(jax.value_and_grad(loss))(0.3)
    assert np.isfinite(value) and float(gradient) == pytest.approx(1.0, abs=1e-15)


@pytest.mark.parametrize("field, value, message", [
    ("noise_std", 0.0, "`noise_std` must be finite and > 0 (mm), got 0.0"),
    ("noise_std", np.nan, "`noise_std` must be finite and > 0 (mm), got nan"),
    ("position_std", -1.0, "`position_std` must be finite and > 0 (mm), got -1.0"),
    ("angle_std", np.inf, "`angle_std` must be finite and > 0 (rad), got inf"),
    ("position_rate_std", -0.1, "`position_rate_std` must be finite and >= 0 (mm/sqrt(s)), got -0.1"),
    ("angle_rate_std", np.nan, "`angle_rate_std` must be finite and >= 0 (rad/sqrt(s)), got nan"),
    ("angle_rate_std", 1e-3 + 1j, "`angle_rate_std` must be real"),
    ("noise_std", [0.1, 0.2], "`noise_std` must be a scalar (mm), got shape (2,)"),
    ("noise_std", "0.1", "`noise_std` must be a number (mm), got '0.1'"),
    ("latency_compensation", "yes", "`latency_compensation` must be True or False, got 'yes'"),
])
def test_check_names_the_field_the_value_and_the_range(field, value, message):
    with pytest.raises(ValueError, match="UnicycleKalman: " + re.escape(message)):
        dataclasses.replace(FILTER, **{field: value}).check()
    with pytest.raises(ValueError, match=re.escape(message)):  # init checks too
        dataclasses.replace(FILTER, **{field: value}).init(_frame([0.0, 0.0, 0.0]), 0.0, 0.3)


def test_check_accepts_zero_rates_and_returns_self_and_init_refuses_a_batch():
    ukf = UnicycleKalman(noise_std=0.1, position_rate_std=0.0, angle_rate_std=0.0)
    assert ukf.check() is ukf
    with pytest.raises(ValueError, match=r"UnicycleKalman.init: `frame.position` must have shape \(3,\)"):
        ukf.init(_frame(np.zeros((2, 3))), 0.0, 0.3)


def _rollout(ukf, images, phis, omegas, fresh, ages, theta0_hat, kappa_hat):
    """A filtered run over given inputs (one needle); returns (final state, q_hat rows)."""
    def body(state, inputs):
        image, phi, omega, is_fresh, age = inputs
        frame = Frame(position=image, age=age, fresh=is_fresh)
        state, q_hat = ukf.estimate(state, frame, phi, elapsed=0.0, v=V, dt=DT, kappa_hat=kappa_hat)
        return ukf.advance(state, q_hat, v=V, omega=omega, dt=DT, kappa_hat=kappa_hat), q_hat

    state = ukf.init(Frame(position=images[0], age=ages[0], fresh=fresh[0]), phis[0], theta0_hat)
    return jax.lax.scan(body, state, (images, phis, omegas, fresh, ages))


@jax.jit
def _truth(rotation0, omegas):
    def step(pose, omega):
        position, rotation = pose
        return se3.unicycle_step(position, rotation, V, omega, KAPPA, DT), (position, se3.bending_angle(rotation))

    return jax.lax.scan(step, (jnp.zeros(3), rotation0), omegas)[1]


@functools.lru_cache(maxsize=None)
def _inputs(steps, dtype=jnp.float64, seed=5):
    """Images of one unicycle needle (noise 0.1 mm), fresh every 3rd period, 1 period late; its true angles."""
    rng = np.random.default_rng(seed)
    omegas = np.repeat(rng.uniform(-OMEGA_MAX, OMEGA_MAX, -(-steps // BLOCK)), BLOCK)[:steps]
    # Padded to STEPS periods: one _truth program for every length (a scan's first rows ignore the later inputs).
    padded = np.concatenate([omegas, np.zeros(max(STEPS - steps, 0))])
    positions, thetas = (np.asarray(x)[:steps] for x in _truth(jnp.asarray(_np_rotation(0.3, 0.32)),
                                                               jnp.asarray(padded)))
    phis = 0.3 + np.concatenate([[0.0], np.cumsum(omegas[:-1] * DT)])
    images = np.roll(np.array(positions), 1, axis=0) + 0.1 * rng.normal(size=(steps, 3))
    fresh = np.arange(steps) % 3 == 1
    ages = np.where(fresh, 1, (np.arange(steps) - 1) % 3 + 1).astype(np.int32)
    return (jnp.asarray(images, dtype), jnp.asarray(phis, dtype), jnp.asarray(omegas, dtype), jnp.asarray(fresh),
            jnp.asarray(ages)), np.array(thetas)


@pytest.mark.slow
def test_float32_inputs_give_float32_results_close_to_float64():
    inputs64, thetas = _inputs(STEPS)
    inputs32 = tuple(x.astype(jnp.float32) if x.dtype == jnp.float64 else x for x in inputs64)
    run = jax.jit(_rollout)
    final32, rows32 = run(FILTER, *inputs32, jnp.float64(0.3), KAPPA)
    final64, rows64 = run(FILTER, *inputs64, 0.3, KAPPA)
    assert {x.dtype for x in jax.tree.leaves(final32)} | {rows32.dtype} == {jnp.dtype(jnp.float32)}
    assert {x.dtype for x in jax.tree.leaves(final64)} | {rows64.dtype} == {jnp.dtype(jnp.float64)}
    np.testing.assert_allclose(rows32[:, 4], rows64[:, 4], atol=1e-4)
    np.testing.assert_allclose(rows32[:, :3], rows64[:, :3], atol=5e-4)
    assert np.all(np.linalg.eigvalsh(np.asarray(final32.cov, np.float64)) > 0)
    rotation = np.asarray(final32.rotation, np.float64)
    assert np.abs(rotation.T @ rotation - np.eye(3)).max() < 1e-6
    assert abs(float(rows64[-1, 4]) - thetas[-1]) < 0.01  # it tracks


@pytest.mark.slow
def test_gradient_through_a_300_step_filtered_rollout_is_finite_and_matches_finite_differences():
    inputs, thetas = _inputs(300)

    def loss(ukf, theta0_hat):
        _, rows = _rollout(ukf, *inputs, theta0_hat, KAPPA)
        return jnp.mean((rows[:, 4] - jnp.asarray(thetas)) ** 2) + jnp.mean(rows[:, :3] ** 2) * 1e-3

    value_and_grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    _, (grad_filter, grad_theta0) = value_and_grad(FILTER, 0.3)
    leaves = jax.tree.leaves(grad_filter) + [grad_theta0]
    assert len(leaves) == 6 and all(np.isfinite(float(g)) for g in leaves)
    h = 1e-6
    central = (value_and_grad(FILTER, 0.3 + h)[0] - value_and_grad(FILTER, 0.3 - h)[0]) / (2 * h)
    np.testing.assert_allclose(float(grad_theta0), float(central), rtol=1e-5)
    step = dataclasses.replace(FILTER, angle_rate_std=FILTER.angle_rate_std * (1 + 1e-5))
    back = dataclasses.replace(FILTER, angle_rate_std=FILTER.angle_rate_std * (1 - 1e-5))
    central = (value_and_grad(step, 0.3)[0] - value_and_grad(back, 0.3)[0]) / (2e-5 * FILTER.angle_rate_std)
    np.testing.assert_allclose(float(grad_filter.angle_rate_std), float(central), rtol=1e-4)


@pytest.mark.slow
def test_jit_and_vmap_agree_with_eager_calls():
    """Three needles with three filters under jit(vmap(scan)); the last one stepped by eager calls."""
    steps = 4
    batch = [_inputs(steps, seed=seed)[0] for seed in (9, 10, 11)]
    # Stacked in NumPy: eager JAX stacks compile a program per shape.
    stacked = jax.tree.map(lambda *xs: np.stack(xs), *batch)
    filters = jax.tree.map(lambda x: np.asarray([x, 1.5 * x, 0.5 * x]), FILTER)
    batched_final, batched_rows = jax.jit(jax.vmap(_rollout, in_axes=(0, 0, 0, 0, 0, 0, None, None)))(
        filters, *stacked, 0.3, KAPPA)
    ukf = jax.tree.map(lambda x: x[2], filters)
    images, phis, omegas, fresh, ages = batch[2]
    state = ukf.init(Frame(position=images[0], age=ages[0], fresh=fresh[0]), phis[0], 0.3)
    for k in range(steps):
        frame = Frame(position=images[k], age=ages[k], fresh=fresh[k])
        state, q_hat = ukf.estimate(state, frame, phis[k], elapsed=0.0, v=V, dt=DT, kappa_hat=KAPPA)
        np.testing.assert_allclose(q_hat, batched_rows[2, k], rtol=1e-13, atol=1e-14)
        state = ukf.advance(state, q_hat, v=V, omega=omegas[k], dt=DT, kappa_hat=KAPPA)
    for eager, batched in zip(jax.tree.leaves(state), jax.tree.leaves(batched_final)):
        np.testing.assert_allclose(eager, batched[2], rtol=1e-12, atol=1e-15)
