"""Tests of the sensors (jneedle.sensing): Imaging (rate, latency, noise, dropouts, hold) and PerfectSensor.

Unit tests drive ``sensor.init`` / ``sensor.read`` directly over the known
position sequence ``p(k) = (k, 0, 0)``, so that a frame's x coordinate is the
period its image was taken in; the references are written here from the
definitions (the newest multiple of ``period`` at or before ``k - latency``;
Gaussian and binomial statistics). Loop tests compare against the default
PerfectSensor, against ``simulate`` for a batch, against the FL law
recomputed at the rows, and measure tracking on the paper's obstacle scenario.

Rollouts are short except for the latency study (the scenario's full
insertion, marked ``slow``); compiles dominate, so few sensor configurations
(each is static) are compiled.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jneedle
from jneedle import scenarios
from jneedle.closed_loop import Status, simulate, simulate_batch
from jneedle.sensing import Imaging, PerfectSensor
from jneedle.state_estimation import IntegratedCurvature

OBSTACLE = scenarios.paper_scenarios()["obstacle"]
PATH = OBSTACLE.path
KAPPA, V, DT = OBSTACLE.kappa, OBSTACLE.v, OBSTACLE.dt
# 0.5 mm off the arc's start, normal to its plane (the arc lies in z = 0): the law has work to do.
Q0_OFF = jnp.asarray(OBSTACLE.q0).at[2].set(0.5)
SHORT = 400  # 4 mm of insertion


# ----------------------------------------------------------------------------- helpers


#: Periods of every ``_frames`` run below (the PerfectSensor's aside): ``n`` and the sensor's period and latency
#: are static, so the tests share a few configurations at one length, each compiled once (noise and dropout
#: are traced leaves); the noise statistics need this many frames, and the others' runs take milliseconds.
FRAMES = 20_000


@functools.partial(jax.jit, static_argnames="n")
def _frames(sensor, key, n):
    """The frames of ``sensor`` over periods 0..n-1 for the tip at p(k) = (k, 0, 0): (positions, ages, fresh)."""

    def position(k):
        return jnp.stack([k.astype(jnp.float64), jnp.zeros(()), jnp.zeros(())])

    k0 = jnp.zeros((), jnp.int64)
    state = sensor.init(position(k0), None, key)

    def body(state, k):
        state, frame = sensor.read(state, position(k), k, None, key)
        return state, (frame.position, frame.age, frame.fresh)

    return jax.lax.scan(body, state, jnp.arange(n, dtype=jnp.int64))[1]


def _reference_schedule(period, latency, n):
    """When each period's frame was taken, its age and freshness, from the definition (no dropouts)."""
    k = np.arange(n)
    taken = period * (np.maximum(k - latency, 0) // period)  # the k = 0 image while k < latency
    fresh = np.concatenate([[True], taken[1:] != taken[:-1]])
    return taken, k - taken, fresh


def _controller(**overrides):
    return OBSTACLE.controller(**overrides)


@jax.jit
def _imaged(path, q0, controller, noise_std, key):
    """One needle imaged every 5th period, 10 late, with a traced noise_std: one program for two tests below."""
    return simulate(path, q0, controller, kappa=KAPPA, num_steps=SHORT, v=V, dt=DT,
                    sensor=Imaging(period=5, latency=10, noise_std=noise_std), key=key,
                    outputs=("state", "state_estimate", "active"))  # the rows they read: a smaller program


def _np(tree):
    return jax.tree.map(np.asarray, tree)


# ----------------------------------------------------------------------------- 1. schedule (rate and latency)


@pytest.mark.parametrize("period, latency", [(1, 0), (5, 10), (3, 0), (1, 7), (4, 2)])
def test_frame_is_the_newest_image_at_or_before_k_minus_latency(period, latency):
    n = FRAMES
    positions, ages, fresh = _np(_frames(Imaging(period=period, latency=latency), jax.random.key(0), n))
    taken, age, new = _reference_schedule(period, latency, n)
    np.testing.assert_array_equal(positions[:, 0], taken)  # x of p(k) is k: the period the image was taken in
    np.testing.assert_array_equal(positions[:, 1:], 0.0)
    np.testing.assert_array_equal(ages, age)
    # fresh exactly at k = 0 and where a newer image arrives: k = latency + j period (j >= 1 when
    # latency > 0: at k = latency the k = 0 image arrives, which the controller has had since k = 0)
    expected = [0] + [latency + j * period for j in range(0 if latency == 0 else 1, n) if 0 < latency + j * period < n]
    np.testing.assert_array_equal(np.nonzero(fresh)[0], expected)
    np.testing.assert_array_equal(fresh, new)
    assert ages.dtype == np.int64


def test_perfect_sensor_reads_every_period_without_delay():
    positions, ages, fresh = _np(_frames(PerfectSensor(), jax.random.key(0), 20))
    np.testing.assert_array_equal(positions[:, 0], np.arange(20))
    assert np.all(ages == 0) and np.all(fresh)


# ----------------------------------------------------------------------------- 2. noise


def test_noise_is_zero_mean_with_the_given_std_per_axis_and_white():
    sigma, n = 0.3, FRAMES
    positions, _, _ = _np(_frames(Imaging(noise_std=sigma), jax.random.key(7), n))
    error = positions - np.stack([np.arange(n), np.zeros(n), np.zeros(n)], axis=1)
    # mean: 5 standard errors; std: the sample std's standard error is sigma / sqrt(2 n)
    assert np.all(np.abs(error.mean(axis=0)) < 5 * sigma / np.sqrt(n)), error.mean(axis=0)
    assert np.all(np.abs(error.std(axis=0) - sigma) < 5 * sigma / np.sqrt(2 * n)), error.std(axis=0)
    # independent axes and periods: correlations within 5 / sqrt(n) of 0
    correlation = np.corrcoef(error.T)
    assert np.max(np.abs(correlation - np.eye(3))) < 5 / np.sqrt(n), correlation
    lag1 = [np.corrcoef(error[1:, i], error[:-1, i])[0, 1] for i in range(3)]
    assert np.max(np.abs(lag1)) < 5 / np.sqrt(n), lag1
    # Gaussian: ~95.45 % within 2 sigma (binomial bound)
    inside = np.mean(np.abs(error) < 2 * sigma)
    assert abs(inside - 0.9545) < 5 * np.sqrt(0.9545 * 0.0455 / (3 * n)), inside


def test_noise_is_deterministic_given_the_key_and_differs_with_it():
    sensor = Imaging(noise_std=0.3, period=5, latency=10)  # a schedule compiled for the schedule test
    first = _np(_frames(sensor, jax.random.key(3), FRAMES))
    again = _np(_frames(sensor, jax.random.key(3), FRAMES))
    other = _np(_frames(sensor, jax.random.key(4), FRAMES))
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)
    # a new image (every 5th period from k = latency) differs in every coordinate
    assert np.all(first[0][10::5] != other[0][10::5])
    # the schedule does not depend on the noise
    np.testing.assert_array_equal(first[1], other[1])
    np.testing.assert_array_equal(first[2], other[2])


def test_latency_delays_the_noisy_images_it_does_not_redraw_them():
    """With latency L the frame at k is the image of the L = 0 sensor at k - L (the k = 0 one before)."""
    latency, n, key = 4, FRAMES, jax.random.key(11)  # the lost-image test's schedules: compiled once
    now = _np(_frames(Imaging(noise_std=0.2, period=3), key, n))[0]
    late = _np(_frames(Imaging(noise_std=0.2, period=3, latency=latency), key, n))[0]
    np.testing.assert_array_equal(late[latency:], now[:-latency])
    np.testing.assert_array_equal(late[:latency], np.broadcast_to(now[0], (latency, 3)))
    assert np.all(now[0] != [0.0, 0.0, 0.0])  # the registration image is noisy too


# ----------------------------------------------------------------------------- 3. dropouts


def test_dropout_fraction_is_binomial():
    p, n = 0.25, FRAMES
    _, ages, fresh = _np(_frames(Imaging(dropout=p), jax.random.key(5), n))
    lost = ~fresh[1:]  # period 1, latency 0: every period takes an image unless it is lost
    assert abs(lost.mean() - p) < 5 * np.sqrt(p * (1 - p) / (n - 1)), lost.mean()
    np.testing.assert_array_equal(ages[1:] == 0, fresh[1:])
    # losses are independent: a loss after a loss is as likely as any (5 standard errors)
    after = lost[1:][lost[:-1]]
    assert abs(after.mean() - p) < 5 * np.sqrt(p * (1 - p) / after.size), after.mean()


@pytest.mark.parametrize("latency", [0, 4])
def test_a_lost_image_holds_the_previous_frame(latency):
    period, p, n = 3, 0.4, FRAMES
    positions, ages, fresh = _np(_frames(Imaging(period=period, latency=latency, dropout=p, noise_std=0.1),
                                         jax.random.key(9), n))
    k = np.arange(n)
    taken = k - ages  # the period each frame was taken in (exact: the schedule is in integers)
    # between fresh frames the (noisy) frame is held and its age grows by one per period
    held = ~fresh
    held[0] = False
    np.testing.assert_array_equal(positions[held], positions[np.nonzero(held)[0] - 1])
    np.testing.assert_array_equal(ages[held], ages[np.nonzero(held)[0] - 1] + 1)
    # each frame is one image of the true tip at the period it was taken (x = period + noise)
    assert np.all(np.abs(positions[:, 0] - taken) < 1.0) and np.all(taken % period == 0)
    # an image can arrive only at k = latency + j period; where it does not, it was lost
    slots = k[(k > latency) & ((k - latency) % period == 0)]
    arrived = fresh[slots]
    np.testing.assert_array_equal(np.nonzero(fresh[1:])[0] + 1, slots[arrived])
    assert abs(1 - arrived.mean() - p) < 5 * np.sqrt(p * (1 - p) / slots.size), arrived.mean()
    # a lost image makes the frame period images older: the age at slot j+1 is that at slot j plus period
    lost = slots[1:][~arrived[1:]]
    np.testing.assert_array_equal(ages[lost], ages[lost - period] + period)
    np.testing.assert_array_equal(ages[slots[arrived]], latency)


# ----------------------------------------------------------------------------- 4. in the loop


@pytest.mark.slow  # > 3 s on 2 cores (compiles)
def test_imaging_at_the_control_rate_without_latency_is_the_perfect_sensor():
    controller = _controller()
    rows = ("state", "state_estimate", "omega", "u", "distance", "active")  # the ones compared: smaller programs
    perfect = _np(simulate(PATH, Q0_OFF, controller, kappa=KAPPA, num_steps=SHORT, v=V, dt=DT, outputs=rows))
    imaging = _np(simulate(PATH, Q0_OFF, controller, kappa=KAPPA, num_steps=SHORT, v=V, dt=DT,
                           sensor=Imaging(period=1, latency=0, noise_std=0.0), key=jax.random.key(1), outputs=rows))
    # the same frames, hence the same commands and states, to the bit
    for name in ("state", "state_estimate", "omega", "u", "active", "status"):
        np.testing.assert_array_equal(getattr(imaging, name), getattr(perfect, name), err_msg=name)
    # the distance of the true tip comes from a second projection with Imaging: equal to round-off
    np.testing.assert_allclose(imaging.distance, perfect.distance, rtol=0, atol=1e-12)
    assert np.ptp(perfect.omega) > 1.0  # the law was steering, not idling


@pytest.mark.slow  # > 3 s on 2 cores (compiles)
def test_hold_command_keeps_omega_constant_between_frames():
    period, latency = 5, 3
    controller = _controller()
    trajectory = _np(simulate(PATH, Q0_OFF, controller, kappa=KAPPA, num_steps=SHORT, v=V, dt=DT,
                              sensor=Imaging(period=period, latency=latency, hold_command=True),
                              outputs=("state_estimate", "omega", "u", "active")))  # the rows read here
    assert int(trajectory.status) in (Status.ok, Status.reached_end)
    active = trajectory.active
    k = np.arange(active.size)
    # new frames arrive at k = latency + j period (j >= 1); the first command (k = 0) is held until then
    block_start = np.where(k < latency + period, 0, latency + period * ((k - latency) // period))
    rows = active & (k < SHORT)  # the last row (k = num_steps) ends the run: its command, 0, is never applied
    np.testing.assert_array_equal(trajectory.omega[rows], trajectory.omega[block_start[rows]])
    # each held value is the FL command at the row that computed it (the law, re-evaluated here)
    law = np.asarray(jax.jit(jax.vmap(lambda q, u: jneedle.fl_omega(PATH, q, u, controller, V).omega))(
        trajectory.state_estimate, trajectory.u))  # jit: one program, not one per operation
    starts = np.unique(block_start[rows])
    np.testing.assert_allclose(trajectory.omega[starts], law[starts], rtol=1e-12, atol=1e-12)
    # holding matters: within blocks the law would often have commanded something else
    assert np.mean(trajectory.omega[rows] != law[rows]) > 0.1
    assert np.sum(np.diff(trajectory.omega[starts]) != 0) > 10  # and the held value changes between blocks


@pytest.mark.slow  # four compiles, 16 full insertions each
def test_latency_degrades_tracking_and_dead_reckoning_recovers_it():
    """The obstacle scenario's full insertion, 16 perturbed starts, images every period with latency 0/10/20.

    Measured (float64, 16 needles, medians over the needles; x < 70 mm is the first half of the arc, which the
    needle can follow without spinning):

    ==========================  ======  ======  ======  ====================
    latency (periods)            0       10      20      20, dead reckoning
    RMS distance (mm)            0.101   0.143   0.211   0.101
    max distance, x < 70 (mm)    0.210   0.263   0.286   0.191
    max distance, all (mm)       0.293   0.263   0.424   0.266
    ==========================  ======  ======  ======  ====================

    The RMS and the first half's maximum grow monotonically with latency; the overall maximum does not (at
    latency 0 it is set in the spinning second half, which a small latency happens to damp), so only
    ``max(20) > max(0)`` is asserted for it.
    """
    q0 = scenarios.perturbed_starts(OBSTACLE, jax.random.key(1), 16)
    controller = _controller()

    def run(latency, estimator=None):
        trajectory = _np(simulate_batch(PATH, q0, controller, kappa=KAPPA, num_steps=OBSTACLE.num_steps, v=V,
                                        dt=DT, target_depth=OBSTACLE.target_depth,
                                        sensor=Imaging(period=1, latency=latency), estimator=estimator,
                                        outputs=("state", "distance", "active")))  # the rows read: smaller programs
        assert np.all(trajectory.status == Status.reached_end), trajectory.status
        active, distance = trajectory.active, trajectory.distance
        first_half = active & (trajectory.state[..., 0] < 70.0)
        rms = np.sqrt(np.sum(np.where(active, distance, 0) ** 2, axis=1) / active.sum(axis=1))
        return (np.median(rms), np.median(np.max(np.where(first_half, distance, 0), axis=1)),
                np.median(np.max(np.where(active, distance, 0), axis=1)))

    rms, half_max, full_max = zip(*(run(latency) for latency in (0, 10, 20)))
    assert rms[0] < rms[1] < rms[2], rms
    assert half_max[0] < half_max[1] < half_max[2], half_max
    assert full_max[2] > full_max[0], full_max
    assert rms[2] > 1.5 * rms[0]  # 20 periods (0.2 s, 0.2 mm of insertion) of delay is no detail
    # dead reckoning moves the stale frame forward by v * age * dt along the estimated heading
    reckoned = run(20, IntegratedCurvature(dead_reckoning=True))
    assert reckoned[0] < 0.6 * rms[2] and reckoned[1] < half_max[2] and reckoned[2] < full_max[2], reckoned
    assert reckoned[0] < 1.1 * rms[0]  # close to no latency at all


@pytest.mark.slow  # > 3 s on 2 cores (compiles)
def test_batch_noise_of_needle_i_is_that_of_simulate_with_fold_in_key_i():
    sigma = jnp.array([0.05, 0.1, 0.2])  # a per-needle leaf
    key = jax.random.key(42)
    sensor = Imaging(period=5, latency=10, noise_std=sigma)
    q0 = jnp.tile(Q0_OFF, (3, 1))
    rows = ("state", "state_estimate")  # the rows compared: smaller programs
    batch = _np(simulate_batch(PATH, q0, _controller(), kappa=KAPPA, num_steps=SHORT, v=V, dt=DT, sensor=sensor,
                               key=key, outputs=rows))
    for i in range(3):
        # simulate (jitted: the NaN test's program) with needle i's noise_std and key
        single = _np(_imaged(PATH, q0[i], _controller(), sigma[i], jax.random.fold_in(key, i)))
        np.testing.assert_allclose(batch.state_estimate[i], single.state_estimate, rtol=0, atol=1e-12)
        np.testing.assert_allclose(batch.state[i], single.state, rtol=0, atol=1e-12)
        assert int(batch.status[i]) == int(single.status)
    # the needles saw different noise, of their own size: frame minus the true tip where it was taken
    frames = batch.state_estimate[:, :, :3]
    k = np.arange(SHORT + 1)
    arrived = (k > 10) & ((k - 10) % 5 == 0)
    error = frames[:, arrived] - batch.state[:, k[arrived] - 10, :3]
    ratio = error.reshape(3, -1).std(axis=1) / np.asarray(sigma)
    assert np.all(np.abs(ratio - 1) < 0.25), ratio  # 3 x 78 samples per needle: 5 standard errors
    assert np.all(error[0] != error[1])


# ----------------------------------------------------------------------------- 5. validation


@pytest.mark.parametrize("sensor, field", [
    (Imaging(period=0), "period"),
    (Imaging(period=2.0), "period"),
    (Imaging(latency=-1), "latency"),
    (Imaging(noise_std=-1.0), "noise_std"),
    (Imaging(noise_std=float("nan")), "noise_std"),
    (Imaging(noise_std=float("inf")), "noise_std"),
    (Imaging(dropout=1.0), "dropout"),
    (Imaging(dropout=-0.1), "dropout"),
])
def test_invalid_imaging_is_refused_naming_the_field(sensor, field):
    with pytest.raises(ValueError, match=f"`{field}`"):
        simulate(PATH, Q0_OFF, _controller(), kappa=KAPPA, num_steps=SHORT, sensor=sensor)


@pytest.mark.parametrize("key", [
    jax.random.split(jax.random.key(0), 2),  # two keys for one needle
    np.zeros(3, np.uint32),  # not a raw (2,) PRNGKey
    np.zeros(2, np.float64),
    "seed",
])
def test_bad_key_is_refused(key):
    with pytest.raises(ValueError, match="`key`"):
        simulate(PATH, Q0_OFF, _controller(), kappa=KAPPA, num_steps=SHORT, sensor=Imaging(noise_std=0.1), key=key)


def test_batch_keys_of_the_wrong_count_are_refused():
    with pytest.raises(ValueError, match="`key`"):
        simulate_batch(PATH, jnp.tile(Q0_OFF, (3, 1)), _controller(), kappa=KAPPA, num_steps=SHORT,
                       sensor=Imaging(noise_std=0.1), key=jax.random.split(jax.random.key(0), 4))


def test_from_rates_rounds_to_whole_periods():
    sensor = Imaging.from_rates(dt=0.01, rate_hz=20, latency_s=0.1)
    assert (sensor.period, sensor.latency) == (5, 10)
    assert isinstance(sensor.period, int) and isinstance(sensor.latency, int)
    assert Imaging.from_rates(dt=0.01, rate_hz=1000).period == 1  # faster than the loop: every period
    sensor = Imaging.from_rates(dt=0.01, rate_hz=30, latency_s=0.034, noise_std=0.2, hold_command=True)
    assert (sensor.period, sensor.latency, sensor.noise_std, sensor.hold_command) == (3, 3, 0.2, True)
    for bad in (dict(rate_hz=0.0), dict(rate_hz=float("nan")), dict(latency_s=-0.1)):
        with pytest.raises(ValueError, match=f"`{next(iter(bad))}`"):
            Imaging.from_rates(**{**dict(dt=0.01, rate_hz=20), **bad})


# ----------------------------------------------------------------------------- 6. NaN and gradients


@pytest.mark.slow  # > 3 s on 2 cores (compiles)
def test_nan_noise_std_under_jit_ends_nonfinite():
    def run(noise_std):  # the default key, explicit; a float64 array as the batch test's per-needle leaf
        return _imaged(PATH, Q0_OFF, _controller(), jnp.asarray(noise_std, jnp.float64), jax.random.key(0))

    assert int(run(0.05).status) in (Status.ok, Status.reached_end)
    trajectory = run(jnp.nan)
    assert int(trajectory.status) == Status.nonfinite
    assert not bool(trajectory.succeeded)
    assert int(trajectory.active.sum()) == 1  # the first frame is already NaN: row 0 is the last
    assert np.all(np.isfinite(trajectory.state))  # frozen at the (finite) start


@pytest.mark.slow  # > 3 s on 2 cores (compiles)
def test_gradient_through_latent_noisy_imaging_is_finite_and_matches_differences():
    sensor = Imaging(period=5, latency=10, noise_std=0.1)

    @jax.jit
    @jax.value_and_grad
    def loss(k2):
        controller = _controller(k1=1.0, k2=k2, saturation="smooth")
        trajectory = simulate(PATH, Q0_OFF, controller, kappa=KAPPA, num_steps=SHORT, v=V, dt=DT, sensor=sensor,
                              key=jax.random.key(2), outputs=("distance",))  # the row it reads
        return jnp.mean(trajectory.distance)

    value, gradient = loss(2.0)
    assert np.isfinite(value) and np.isfinite(gradient) and gradient != 0
    h = 1e-6
    difference = (loss(2.0 + h)[0] - loss(2.0 - h)[0]) / (2 * h)
    np.testing.assert_allclose(gradient, difference, rtol=1e-6)  # measured: 2e-10
