"""The loop as parts (issue 14): defaults, a new controller without editing the rollout, the unicycle in the loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jneedle
from jneedle import control, plants, scenarios, se3, sensing, state_estimation
from jneedle._pytree import pytree_dataclass

LINE = jneedle.Line(start=[0.0, 0.0, 0.0], direction=[1.0, 0.0, 0.0], length=30.0)
Q0 = jnp.array([0.0, 0.5, 0.2, 0.3, 0.05])
FL = jneedle.FLController(k1=25.0, k2=10.0, kappa_hat=0.0022)
STEPS = 1500


def _run(**parts):
    # Every row: rows every 10 periods would compile the loop's body three times (first row, between rows, last).
    return jneedle.simulate(LINE, Q0, FL, kappa=0.002, num_steps=STEPS, **parts)


def test_explicit_default_parts_are_the_implicit_ones_to_the_bit():
    implicit = _run()
    explicit = _run(plant=plants.ReducedBicycle(), sensor=sensing.PerfectSensor(),
                    estimator=state_estimation.IntegratedCurvature())
    for a, b in zip(jax.tree.leaves(implicit), jax.tree.leaves(explicit)):
        np.testing.assert_array_equal(a, b)


@pytree_dataclass
class _BangBang:
    """A controller the rollout has never heard of: spin at +limit while the tip is on one side, else hold."""

    kappa_hat: float
    limit: float = 5.0

    def check(self):
        return self

    def init(self):
        return jnp.zeros(())  # memory: periods spent spinning

    def command(self, path, q_hat, u, v, memory, *, dt):
        chained = control.chained_form(path, q_hat, u, kappa_hat=self.kappa_hat, v=v)
        omega = jnp.where(chained.z3 > 0, self.limit, 0.0)
        command = control.FLCommand(omega=omega, omega_raw=omega, u2=jnp.zeros_like(omega), limit=self.limit,
                                    chained=chained)
        return command, memory + (omega != 0)


def test_a_new_controller_part_runs_without_editing_the_rollout():
    bang = jneedle.simulate(LINE, Q0, _BangBang(kappa_hat=0.0022), kappa=0.002, num_steps=STEPS,
                            outputs=("state", "omega", "active"))
    omega = np.asarray(bang.omega)[np.asarray(bang.active)]
    # Its own law, applied by the loop: only 0 and the limit, and the plant integrates it (phi' = omega).
    assert set(np.unique(omega)) <= {0.0, 5.0} and np.any(omega == 5.0)
    phi = np.asarray(bang.state[:, 3])
    np.testing.assert_allclose(np.diff(phi)[np.asarray(bang.active)[:-1]],
                               omega[: np.sum(np.asarray(bang.active)[:-1])] * 0.01, atol=1e-12)


@pytest.mark.parametrize("name, value", [("plant", object()), ("sensor", 3.0), ("estimator", "ekf")])
def test_a_non_part_is_refused_naming_the_argument(name, value):
    with pytest.raises(ValueError, match=f"`{name}` must be a jneedle {name} part"):
        _run(**{name: value})


def test_unicycle_plant_open_loop_draws_the_screw_motion_of_its_twist():
    """Constant inputs: the tip traces a helix of curvature kappa and torsion omega / v (Webster et al. 2006)."""
    plant = plants.Unicycle()
    kappa, v, omega, dt = 0.01, 1.0, 0.05, 0.01
    # One program for the three legs (a fori_loop of a new lambda per leg compiles each).
    advance = jax.jit(lambda state: jax.lax.fori_loop(0, 1000, lambda _, s: plant.step(s, v, omega, kappa, dt),
                                                      state))
    state = plant.init(Q0)
    positions = [np.asarray(plant.tip(state)[:3])]
    for _ in range(3):
        state = advance(state)
        positions.append(np.asarray(plant.tip(state)[:3]))
    # Independent closed form: the helix of curvature k and torsion t, parametrized by arc length s, has
    # radius k / w^2 and rise t / w^2 per radian (w^2 = k^2 + t^2); its chord from s = 0 follows.
    w = np.hypot(kappa, omega / v)  # the twist's angular speed per mm
    radius, pitch = kappa / w**2, (omega / v) / w**2
    for i, s in enumerate((10.0, 20.0, 30.0)):
        chord = np.linalg.norm(positions[i + 1] - positions[0])
        expected = np.sqrt((2 * radius * np.sin(w * s / 2)) ** 2 + (pitch * w * s) ** 2)
        np.testing.assert_allclose(chord, expected, rtol=1e-10)
    # The encoder reads the integrated shaft rate; theta is the angle of the tip direction from x.
    np.testing.assert_allclose(plant.encoder(state), Q0[3] + omega * 30.0, rtol=1e-12)
    rotation = plant.pose(state)[1]
    np.testing.assert_allclose(plant.tip(state)[4], np.arccos(rotation[0, 0]), rtol=1e-10)


def test_unicycle_and_reduced_plants_agree_without_rotation():
    """With omega = 0 both bend in the fixed plane of the bevel: the same arc, to round-off."""
    reduced, unicycle = plants.ReducedBicycle(), plants.Unicycle()

    @jax.jit
    def run(states):
        return jax.lax.fori_loop(0, 2000, lambda _, s: (reduced.step(s[0], 1.0, 0.0, 0.002, 0.01),
                                                        unicycle.step(s[1], 1.0, 0.0, 0.002, 0.01)), states)

    a, b = run((reduced.init(Q0), unicycle.init(Q0)))
    np.testing.assert_allclose(unicycle.tip(b), reduced.tip(a), atol=1e-11)


@pytest.mark.slow
def test_unicycle_closed_loop_tracks_the_paper_helix_and_its_gradient_is_finite():
    scenario = scenarios.helix()
    # Every period, the rows rmse reads: the very program test_duty_cycling and test_sliding_mode run for FL on
    # the helix (HELIX_ROWS), shared where they run in one process (rows every 50 steps compile their own).
    trajectory = scenario.run(plant=plants.Unicycle(), outputs=("omega", "distance", "active"))
    assert int(trajectory.status) == jneedle.Status.reached_end
    assert float(jneedle.metrics.rmse(trajectory)) < 0.05  # measured 0.0018 mm (the reduced plant: 0.044)

    def loss(k1):
        controller = jneedle.FLController(k1=k1, k2=2.0, kappa_hat=0.0022, saturation="smooth")
        # 100 periods: longer, the saturated loop's exact gradients grow chaotically (on either plant).
        t = jneedle.simulate(LINE, Q0, controller, kappa=0.002, num_steps=100, plant=plants.Unicycle(),
                             outputs=("distance",))
        return jnp.mean(t.distance)

    # One compilation for the gradient and the differences' values.
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    gradient = value_and_grad(1.0)[1]
    assert np.isfinite(gradient)
    step = 1e-5
    finite_difference = (value_and_grad(1.0 + step)[0] - value_and_grad(1.0 - step)[0]) / (2 * step)
    np.testing.assert_allclose(gradient, finite_difference, rtol=1e-4)


def test_unicycle_float32_stays_float32():
    q0 = Q0.astype(jnp.float32)
    trajectory = jneedle.simulate(LINE, q0, FL, kappa=0.002, num_steps=300, plant=plants.Unicycle(),
                                  outputs=("state",))
    assert trajectory.state.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(trajectory.state)))
    # The rotation stays a rotation in float32 too (without re-orthonormalization it drifts to 1e-3).
    plant = plants.Unicycle()

    @jax.jit  # one program, not a compile per eager operation
    def drift(q0):
        state = jax.lax.fori_loop(0, 20000, lambda _, s: plant.step(s, jnp.float32(1), jnp.float32(7),
                                                                    jnp.float32(0.002), jnp.float32(0.01)),
                                  plant.init(q0))
        rotation = plant.pose(state)[1]
        return jnp.max(jnp.abs(rotation.T @ rotation - jnp.eye(3)))

    assert float(drift(q0)) < 1e-5


def test_a_nan_tip_from_the_unicycle_is_a_nonfinite_status():
    nan_kappa = jax.jit(lambda kappa: jneedle.closed_loop._rollout(
        LINE, Q0, FL, kappa, 1.0, 0.01, jnp.inf, Q0[4], None, None, plants.Unicycle(), sensing.PerfectSensor(),
        state_estimation.IntegratedCurvature(), num_steps=50, checkpoint=False, outputs=()))
    trajectory = nan_kappa(jnp.nan)
    assert int(trajectory.status) == jneedle.Status.nonfinite
    assert se3 is not None


_FILTERED_ROWS = ("state", "state_estimate")


def _lagged_imaged_filtered_run(noise, tau, factor, position_std):
    """The lagged, layered unicycle behind imaging with the reduced-model filter: one program for any numbers.

    The rows its tests read only (the others would only enlarge the program).
    """
    plant = plants.TorsionalLag(plant=plants.Unicycle(curvature_profile=plants.DepthLayers(
        depths=(5.0,), factors=(1.0, factor))), time_constant=tau)
    return jneedle.simulate(LINE, Q0, FL, kappa=0.002, num_steps=200, plant=plant,
                            sensor=sensing.Imaging(period=5, latency=3, noise_std=noise),
                            estimator=jneedle.ExtendedKalman(noise_std=0.1, position_std=position_std),
                            key=jax.random.key(0), outputs=_FILTERED_ROWS)


def test_new_numbers_in_the_parts_never_recompile():
    from jneedle import closed_loop

    run = _lagged_imaged_filtered_run
    run(0.1, 0.1, 1.2, 1.0)
    before = closed_loop._rollout_jit._cache_size()
    second = run(0.3, 0.05, 0.8, 2.0)
    assert closed_loop._rollout_jit._cache_size() == before
    assert bool(jnp.all(jnp.isfinite(second.state)))
    # A new static choice (the latency buffer's length) is a new program.
    jneedle.simulate(LINE, Q0, FL, kappa=0.002, num_steps=200, sensor=sensing.Imaging(period=5, latency=4),
                     outputs=_FILTERED_ROWS)
    assert closed_loop._rollout_jit._cache_size() == before + 1


def test_the_ekf_in_the_loop_corrects_a_wrong_initial_theta_that_the_integrated_estimate_keeps():
    """theta0_hat 0.05 rad off, 20 Hz imaging at 0.1 mm: the integrated estimate keeps the offset for good,
    the filter finds theta from the imaged positions (measured on the paper's helix: 0.0017 vs 0.111 rad)."""
    q0 = jnp.array([0.0, 0.3, 0.1, 0.3, 0.2])
    runs = {}
    for name, estimator in (("integrated", None), ("ekf", jneedle.ExtendedKalman(noise_std=0.1))):
        runs[name] = jneedle.simulate_batch(
            LINE, jnp.tile(q0, (8, 1)), FL, kappa=0.002, num_steps=2000, theta0_hat=q0[4] + 0.05,
            sensor=sensing.Imaging(period=5, noise_std=0.1), estimator=estimator, key=jax.random.key(4),
            outputs=_FILTERED_ROWS)
    error = {name: np.abs(np.asarray(t.state_estimate[:, -1, 4] - t.state[:, -1, 4])) for name, t in runs.items()}
    # theta' = kappa v exactly, so the integrated error is 0.05 + (kappa_hat - kappa) v t = 0.05 + 0.0002 * 20 s.
    np.testing.assert_allclose(error["integrated"], 0.054, atol=1e-9)
    assert np.median(error["ekf"]) < 0.01


@pytest.mark.slow
def test_every_estimator_runs_with_either_sensor():
    """Both sides of the loop's static branch (the controller sees the true position, or not) for every
    estimator; a missing flag once crashed the perfect sensor with a filter."""
    # (The integrated estimator with either sensor runs in the other tests.) Rows every period: rows every
    # 20 would compile the loop's body three times (first row, the periods between rows, the last row).
    combinations = ((plants.ReducedBicycle(), sensing.PerfectSensor(), jneedle.ExtendedKalman(noise_std=0.01)),
                    (plants.Unicycle(), sensing.PerfectSensor(), jneedle.UnicycleKalman(noise_std=0.01)))
    runs = [jneedle.simulate(LINE, Q0, FL, kappa=0.002, num_steps=20, plant=plant, sensor=sensor,
                             estimator=estimator, outputs=("state_estimate",))
            for plant, sensor, estimator in combinations]
    # The imaged side with a filter on the 6-DOF needle: the (lagged, layered) unicycle, imaging and
    # ExtendedKalman of test_new_numbers_in_the_parts_never_recompile (its program, compiled once).
    runs.append(_lagged_imaged_filtered_run(0.01, 0.1, 1.2, 1.0))
    for trajectory, parts in zip(runs, list(combinations) + ["lagged unicycle, imaging, ExtendedKalman"]):
        assert int(trajectory.status) == jneedle.Status.ok, parts
        assert bool(jnp.all(jnp.isfinite(trajectory.state_estimate))), parts


def test_curvature_limit_finds_the_paper_arc_beyond_a_real_needle_and_passes_the_helix():
    """The 6-DOF reach: path curvature <= kappa. The obstacle arc (radius 130 mm) is 3.8 kappa everywhere."""
    paper = scenarios.paper_scenarios()
    limit = jneedle.curvature_limit(paper["obstacle"].path, 0.002)
    assert limit is not None and limit.u == 0.0
    np.testing.assert_allclose(limit.path_curvature, 1 / 130.0, rtol=1e-9)
    assert "exceeds the needle's kappa" in limit.message()
    assert jneedle.curvature_limit(paper["helix"].path, 0.002) is None  # curvature 0.0018 1/mm
    assert jneedle.curvature_limit(paper["straight_line"].path, 0.002) is None
    # The reduced model's reach test does not see it: its rotation swings the heading.
    assert scenarios.turning_limit(paper["obstacle"].path, paper["obstacle"].q0, 0.002) is None
    with pytest.raises(ValueError, match="kappa"):
        jneedle.curvature_limit(paper["helix"].path, 0.0)
