"""Issue 12 (reliability, round 2), the library's part: no hidden NaN, bad values refused early, bounded memory,
status from the true tip, float32 without drift.

Each test names the item of the issue it checks.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jneedle
from jneedle import closed_loop, metrics, model, numerics
from jneedle.closed_loop import Status

LINE = jneedle.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=20.0)
CONTROLLER = jneedle.FLController(k1=25.0, k2=10.0, kappa_hat=0.0022)
Q0 = jnp.array([0.0, 0.1, 0, 0, 0.05])
STEPS = 200


def _run(**overrides):
    kwargs = dict(kappa=0.002, num_steps=STEPS)
    kwargs.update(overrides)
    path = kwargs.pop("path", LINE)
    q0 = kwargs.pop("q0", Q0)
    controller = kwargs.pop("controller", CONTROLLER)
    return jneedle.simulate(path, q0, controller, **kwargs)


# ----------------------------------------------------------------------------- 1. NaN is never absorbed


@pytest.mark.parametrize("function", [numerics.safe_norm, lambda x: numerics.safe_normalize(x)[0],
                                      lambda x: numerics.safe_sqrt(x[0])])
def test_1_safe_operations_propagate_nan_and_keep_gradients_finite_at_zero(function):
    assert np.isnan(function(jnp.array([jnp.nan, 0.0, 0.0])))
    assert np.isnan(function(jnp.array([1.0, jnp.nan, 0.0])) if function is numerics.safe_norm else jnp.nan)
    gradient = jax.grad(lambda x: jnp.sum(function(x)))(jnp.zeros(3))
    assert np.all(np.isfinite(gradient))


def test_1_nan_distance_is_nan_not_zero():
    errors = jax.jit(lambda q: jneedle.path_errors(LINE, q))(jnp.array([0.0, jnp.nan, 0, 0, 0.05]))
    assert np.isnan(errors.distance)


def test_1_imaging_dropout_under_jit_is_a_nonfinite_status():
    noise = jnp.zeros((STEPS + 1, 3)).at[50, 1].set(jnp.nan)
    trajectory = jax.jit(lambda noise: _run(position_noise=noise))(noise)
    assert int(trajectory.status) == Status.nonfinite
    assert int(trajectory.active.sum()) == 51  # rows 0..50: the dropout row is the last one
    assert np.all(np.isfinite(trajectory.state))  # frozen at the last good state


def test_1_one_member_of_a_batch():
    noise = jnp.zeros((4, STEPS + 1, 3)).at[2, 50, 1].set(jnp.nan)
    trajectories = jax.jit(lambda noise: jneedle.simulate_batch(
        LINE, jnp.tile(Q0, (4, 1)), CONTROLLER, kappa=0.002, num_steps=STEPS, position_noise=noise))(noise)
    assert trajectories.status.tolist() == [Status.ok, Status.ok, Status.nonfinite, Status.ok]


def test_1_nan_bezier_control_point_under_jit():
    points = jnp.array([[0.0, 0, 0], [10, 0, 0], [20, 1, 0], [30, 2, 0]])

    @jax.jit
    def run(points):
        return _run(path=jneedle.Bezier(control_points=points), num_steps=300)

    assert int(run(points).status) in (Status.ok, Status.reached_end)
    trajectory = run(points.at[2, 1].set(jnp.nan))
    assert int(trajectory.status) == Status.nonfinite


@pytest.mark.parametrize("field, value, match", [
    ("theta0_hat", float("nan"), "theta0_hat"),
    ("target_depth", float("nan"), "target_depth"),
    ("target_depth", 0.0, "at or behind the start"),
    ("target_depth", -5.0, "at or behind the start"),
    ("position_noise", np.full((STEPS + 1, 3), np.nan), "position_noise"),
    ("position_noise", np.full((STEPS + 1, 3), np.inf), "position_noise"),
])
def test_1_concrete_bad_values_are_refused(field, value, match):
    with pytest.raises(ValueError, match=match):
        _run(**{field: value})


def test_1_target_depth_behind_a_batch_row():
    q0 = jnp.tile(Q0, (3, 1)).at[1, 0].set(6.0)
    with pytest.raises(ValueError, match=r"row 1"):
        jneedle.simulate_batch(LINE, q0, CONTROLLER, kappa=0.002, num_steps=STEPS, target_depth=5.0)


# ----------------------------------------------------------------------------- 6. precision


@pytest.mark.parametrize("dtype", [jnp.float16, jnp.bfloat16])
def test_6_low_precision_is_refused(dtype):
    with pytest.raises(ValueError, match="float32 or float64"):
        _run(q0=Q0.astype(dtype))
    with pytest.raises(ValueError, match="float32 or float64"):
        model.step(Q0.astype(dtype), 1.0, 0.0, 0.002, 0.01)


@pytest.mark.parametrize("overrides, match", [
    (dict(controller=jneedle.FLController(k1=1e300, k2=10.0, kappa_hat=0.0022)), r"controller\.k1.*overflows float32"),
    (dict(path=jneedle.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=1e40)), r"length.*overflows float32"),
    (dict(kappa=1e39), r"kappa.*overflows float32"),
])
def test_6_values_that_overflow_float32_are_refused(overrides, match):
    with pytest.raises(ValueError, match=match):
        _run(q0=Q0.astype(jnp.float32), **overrides)


def test_6_float32_still_runs():
    trajectory = _run(q0=Q0.astype(jnp.float32))
    assert trajectory.state.dtype == jnp.float32 and int(trajectory.status) == Status.ok


# ----------------------------------------------------------------------------- 7. unchecked inputs


@pytest.mark.parametrize("obstacle", [
    jneedle.Sphere(center=[5.0, 3, 0], radius=float("nan")),
    jneedle.Sphere(center=[5.0, 3, 0], radius=-1.0),
    jneedle.Cylinder(center=[5.0, 3, 0], axis=[0.0, 0, 1], radius=float("nan")),
    jneedle.Cylinder(center=[5.0, 3, 0], axis=[0.0, 0, 1], radius=-2.0),
    jneedle.Sphere(center=[5.0, float("nan"), 0], radius=1.0),
])
def test_7_invalid_obstacles_are_refused(obstacle):
    trajectory = _run()
    with pytest.raises(ValueError, match="center|radius"):
        metrics.clearance(trajectory, [obstacle])
    with pytest.raises(ValueError, match="center|radius"):
        jneedle.tracking_metrics(LINE, trajectory, obstacles=(obstacle,))
    with pytest.raises(ValueError, match="center|radius"):
        jneedle.obstacles.signed_distance(obstacle, jnp.zeros(3))


@pytest.mark.parametrize("call", [
    lambda: model.step(Q0.at[1].set(jnp.nan), 1.0, 0.0, 0.002, 0.01),
    lambda: model.step(Q0, float("nan"), 0.0, 0.002, 0.01),
    lambda: model.step(Q0, 1.0, float("inf"), 0.002, 0.01),
    lambda: model.dynamics(Q0, 1.0, float("nan"), 0.002),
    lambda: model.dynamics(Q0.at[4].set(jnp.inf), 1.0, 0.0, 0.002),
    lambda: model.rollout_open_loop(Q0, 1.0, jnp.array([0.0, jnp.nan]), 0.002, 0.01),
    lambda: model.rollout_open_loop(Q0, jnp.array([1.0, jnp.nan]), jnp.zeros(2), 0.002, 0.01),
    lambda: model.rollout_open_loop(Q0.at[0].set(jnp.nan), 1.0, jnp.zeros(2), 0.002, 0.01),
], ids=["step q", "step v", "step omega", "dynamics omega", "dynamics q", "open-loop omegas", "open-loop v",
        "open-loop q0"])
def test_7_model_functions_refuse_non_finite_inputs(call):
    with pytest.raises(ValueError, match="must be finite|must not be NaN"):
        call()


@pytest.mark.parametrize("overrides, match", [
    (dict(q0=Q0 + 1j), r"`q0` must be real"),
    (dict(kappa=0.002 + 1e-3j), r"`kappa` must be real"),
    (dict(controller=jneedle.FLController(k1=25.0 + 1j, k2=10.0, kappa_hat=0.0022)), r"k1"),
    (dict(v=jnp.array([1.0, 1.0])), r"`v` must be a scalar"),
    (dict(dt=np.array([0.01, 0.01])), r"`dt` must be a scalar"),
    (dict(controller=jneedle.FLController(k1=jnp.array([25.0, 30.0]), k2=10.0, kappa_hat=0.0022)),
     r"`controller\.k1` must be a scalar"),
    (dict(path=jneedle.Line(start=np.zeros((3, 3)), direction=[1.0, 0, 0], length=20.0)), r"`start` must have shape"),
    (dict(path=jneedle.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=[20.0])), r"`length` must have shape"),
    (dict(path=jneedle.Bezier(control_points=np.zeros((2, 4, 3)) + np.linspace(0, 30, 4)[:, None] * [1, 0, 0])),
     r"`control_points` must have shape \(n \+ 1, 3\) for one path"),
], ids=["complex q0", "complex kappa", "complex k1", "v array", "dt array", "k1 (2,)", "Line start (3,3)",
        "Line length [10.]", "batched Bezier"])
def test_7_confusing_inputs_get_a_clear_error(overrides, match):
    with pytest.raises(ValueError, match=match):
        _run(**overrides)


def test_7_complex_state_is_refused_by_the_model():
    with pytest.raises(ValueError, match="must be real"):
        model.step(Q0 + 0j, 1.0, 0.0, 0.002, 0.01)


def test_7_batched_controller_leaf_of_the_wrong_size_is_named():
    controller = jneedle.FLController(k1=jnp.array([25.0, 30.0]), k2=10.0, kappa_hat=0.0022)
    with pytest.raises(ValueError, match=r"`controller\.k1` has shape \(2,\)"):
        jneedle.simulate_batch(LINE, jnp.tile(Q0, (3, 1)), controller, kappa=0.002, num_steps=STEPS)


@pytest.mark.parametrize("count", [np.int64(STEPS), np.int32(STEPS), np.uint16(STEPS)])
def test_7_numpy_integer_counts_are_accepted(count):
    reference = _run()
    trajectory = _run(num_steps=count, save_every=np.int64(1), truncate_gradient=np.int8(0))
    np.testing.assert_array_equal(trajectory.state, reference.state)


@pytest.mark.parametrize("count", [np.bool_(True), True, 200.0, np.float64(200)])
def test_7_non_integer_counts_are_refused(count):
    with pytest.raises(ValueError, match="num_steps"):
        _run(num_steps=count)


# ----------------------------------------------------------------------------- 9. memory bounded by the saved rows


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_9_memory_does_not_grow_with_num_steps_when_rows_are_not_saved():
    from jneedle import plants, sensing, state_estimation

    arguments = (LINE, Q0, CONTROLLER, 0.002, 1.0, 0.01, jnp.inf, 0.05, None, None, plants.ReducedBicycle(),
                 sensing.PerfectSensor(), state_estimation.IntegratedCurvature())

    def temporary_bytes(num_steps):
        compiled = closed_loop._rollout_jit.lower(*arguments, num_steps=num_steps, checkpoint=False,
                                                  save_every=num_steps).compile()
        analysis = compiled.memory_analysis()
        if analysis is None:
            pytest.skip("this backend gives no memory analysis")
        return analysis.temp_size_in_bytes + analysis.argument_size_in_bytes + analysis.output_size_in_bytes

    small, huge = temporary_bytes(1_000), temporary_bytes(1_000_000_000)
    assert huge == small and small < 1e6


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_9_saved_rows_equal_the_full_run_with_noise():
    # (without noise: tests/test_simulate.py) the noise is the only scanned input, chunked with the rows
    noise = 0.01 * jax.random.normal(jax.random.key(0), (STEPS + 1, 3))
    # Only the compared rows: smaller programs (a stride compiles the step three times).
    full = _run(position_noise=noise, outputs=("state",))
    sparse = _run(position_noise=noise, save_every=40, outputs=("state",))
    np.testing.assert_array_equal(sparse.state, full.state[::40])
    assert int(sparse.status) == int(full.status)


# ----------------------------------------------------------------------------- 11. status follows the true tip


def test_11_a_tip_that_turns_back_stops_with_its_own_status():
    # kappa = 1/mm: the true theta passes pi/2 (the tip turns back from the
    # insertion axis x) in ~1.5 s while the controller's estimate (kappa_hat =
    # 0.0022) still thinks it points along the line.
    line = jneedle.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=140.0)
    trajectory = _run(path=line, kappa=1.0, num_steps=3000)
    assert int(trajectory.status) == Status.tip_turned_back
    last = int(trajectory.active.sum()) - 1
    assert trajectory.state[last, 4] > np.pi / 2 - 0.02 and trajectory.state[last, 4] < np.pi / 2 + 0.02
    assert np.all(trajectory.state[last:, 4] == trajectory.state[last, 4])


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_11_a_true_tip_outside_the_tube_stops_even_when_the_image_is_on_the_path():
    # An arc of radius 20 mm bending toward +y from the origin; its tube is
    # B = 1 - d.K > 0.001. The needle starts 0.5 mm before the arc's start and
    # 0.1 mm below its centre of curvature (B = 0.005) and is never rotated (a
    # dead zone wider than any error): its circle of radius 1.3 mm rises past
    # y = 19.98 mm, where B = 0.001, while still before the start (cos theta
    # > 0.9). The imaging error is chosen so the controller sees the tip
    # exactly at its closest point on the path: only the true tip is out.
    radius, kappa, steps = 20.0, 1 / 1.3, 100
    arc = jneedle.Arc(start=[0.0, 0, 0], tangent=[1.0, 0, 0], bend=[0.0, 1, 0], radius=radius, length=60.0)
    q0 = jnp.array([-0.5, radius - 0.1, 0, 0, 0.05])
    states = model.rollout_open_loop(q0, 1.0, jnp.zeros(steps), kappa, 0.01)
    # One compiled program, not op by op (round-off aside, the same closest points).
    closest = jax.jit(jax.vmap(lambda p: arc.point(jneedle.project(arc, p))))(states[:, :3])
    controller = jneedle.FLController(k1=25.0, k2=10.0, kappa_hat=kappa, dead_zone=1e3)
    # Only the rows read below: a smaller program.
    trajectory = _run(path=arc, q0=q0, controller=controller, kappa=kappa, num_steps=steps,
                      position_noise=closest - states[:, :3], outputs=("state", "alignment", "active"))
    assert int(trajectory.status) == Status.tip_left_tube
    last = int(trajectory.active.sum()) - 1
    assert trajectory.state[last, 1] >= radius * (1 - 1e-3) > trajectory.state[last - 1, 1]
    assert np.cos(trajectory.state[last, 4]) > 0.9 and trajectory.alignment[last] > 0.9  # the controller saw no problem
    np.testing.assert_allclose(trajectory.state[: last + 1], states[: last + 1], atol=1e-12)  # never rotated


# ----------------------------------------------------------------------------- 12. float32 over long runs


def test_12_compensated_sum_does_not_drift():
    # 1e5 steps of a constant increment: a plain float32 sum is off by ~1 mm
    # (half an ulp of the total lost per step), the compensated one by an ulp.
    increment = jnp.full(3, 0.01, jnp.float32)

    def plain(total, _):
        return total + increment, None

    def compensated(carry, _):
        return numerics.compensated_add(*carry, increment), None

    steps = 100_000
    exact = steps * float(np.float32(0.01))
    plain_total = jax.lax.scan(plain, jnp.zeros(3, jnp.float32), None, length=steps)[0]
    kahan_total = jax.lax.scan(compensated, (jnp.zeros(3, jnp.float32), jnp.zeros(3, jnp.float32)), None,
                               length=steps)[0][0]
    assert abs(float(plain_total[0]) - exact) > 0.1
    assert abs(float(kahan_total[0]) - exact) < 2e-4


@pytest.mark.slow
def test_12_closed_loop_float32_follows_float64_over_a_metre():
    # 1e5 steps (1 m): 1.03 mm apart before the compensated sum, ~1e-4 mm after
    # (benchmarks/float32_drift.py measures up to 1e6 steps).
    steps = 100_000
    line = jneedle.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=steps * 0.01 + 5)
    controller = jneedle.FLController(k1=25.0, k2=10.0, kappa_hat=1.1e-5)
    # No rows (the final state only): one scan, the step compiled once (a stride would change nothing).
    finals = [jneedle.simulate(line, Q0.astype(dtype), controller, kappa=1e-5, num_steps=steps,
                               outputs=()).final_state for dtype in (jnp.float32, jnp.float64)]
    assert float(jnp.linalg.norm(finals[0][:3].astype(jnp.float64) - finals[1][:3])) < 1e-3


def test_12_open_loop_rollout_equals_the_compensated_step():
    omegas = jnp.linspace(-3, 3, 50)
    states = model.rollout_open_loop(Q0, 1.0, omegas, 0.002, 0.01)
    q, compensation = Q0, jnp.zeros(5)
    for k in range(50):
        q, compensation = model.compensated_step(q, compensation, 1.0, omegas[k], 0.002, 0.01)
        np.testing.assert_allclose(states[k + 1], q, rtol=1e-13, atol=1e-15)  # compiled vs eager: FMA rounding
    # and it is the exact step to round-off
    plain = Q0
    for k in range(50):
        plain = model.step(plain, 1.0, omegas[k], 0.002, 0.01)
    np.testing.assert_allclose(states[-1], plain, rtol=0, atol=1e-13)
