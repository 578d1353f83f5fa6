"""Outputs on demand (issue 16): ``simulate(outputs=...)`` keeps the asked-for rows, the same numbers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jneedle
from jneedle import closed_loop, metrics, objectives, sensing

HELIX = jneedle.scenarios.helix().path
Q0 = jneedle.scenarios.helix().q0 + jnp.array([0.0, 0.3, -0.2, 0.1, 0.0])
FL = jneedle.FLController(k1=25.0, k2=10.0, kappa_hat=0.0022)
STEPS = 800


def _run(**options):
    return jneedle.simulate(HELIX, Q0, FL, kappa=0.002, num_steps=STEPS, **options)


@pytest.fixture(scope="module")
def full():
    return _run()


@pytest.mark.parametrize("save_every", [1, 7])
def test_asked_fields_equal_the_full_run_to_the_bit_and_the_others_are_none(full, save_every):
    asked = ("state", "distance", "s", "active")
    part = _run(outputs=asked, save_every=save_every)
    reference = full if save_every == 1 else _run(save_every=save_every)
    for name in jneedle.OUTPUTS:
        if name in asked:
            np.testing.assert_array_equal(getattr(part, name), getattr(reference, name), err_msg=name)
        else:
            assert getattr(part, name) is None, name
    assert int(part.status) == int(reference.status)
    np.testing.assert_array_equal(part.last_state, reference.state[-1])


def test_no_rows_keeps_the_outcome_and_the_final_state(full):
    bare = _run(outputs=(), save_every=STEPS)
    assert all(getattr(bare, name) is None for name in jneedle.OUTPUTS)
    np.testing.assert_array_equal(bare.final_state, full.final_state)
    np.testing.assert_array_equal(bare.final_state, full.state[-1])
    assert int(bare.status) == int(full.status)
    np.testing.assert_array_equal(metrics.target_error(bare, [10.0, 0, 0]), metrics.target_error(full, [10.0, 0, 0]))


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_without_rows_the_stride_changes_nothing_and_the_step_is_compiled_once():
    """With no row kept one scan runs (the padded steps of a stride would be frozen no-ops anyway)."""
    def program(**options):
        return jax.jit(lambda q0: jneedle.simulate(HELIX, q0, FL, kappa=0.002, num_steps=STEPS, **options)).lower(
            Q0).as_text()

    # The very program of stride 1; with rows, a stride adds loops (an inner scan between saved rows).
    assert program(outputs=jneedle.TOTALS, save_every=7) == program(outputs=jneedle.TOTALS)
    assert (program(outputs=("distance",), save_every=7).count("stablehlo.while")
            > program(outputs=("distance",)).count("stablehlo.while"))
    before = closed_loop._rollout_jit._cache_size()
    strided, single = _run(outputs=jneedle.TOTALS, save_every=7), _run(outputs=jneedle.TOTALS)
    assert closed_loop._rollout_jit._cache_size() <= before + 1  # and one compiled program for both strides
    np.testing.assert_array_equal(strided.final_state, single.final_state)
    assert int(strided.status) == int(single.status)
    for name in jneedle.TOTALS:
        np.testing.assert_array_equal(getattr(strided, name), getattr(single, name), err_msg=name)


def test_order_and_repeats_do_not_matter():
    # The fields of the first test's stride-1 run (as a set): its compiled program, none of their own.
    a = _run(outputs=["distance", "active", "state", "s", "distance", "active"])
    b = _run(outputs=("state", "distance", "s", "active"))
    np.testing.assert_array_equal(a.distance, b.distance)


def test_metrics_and_loss_outputs_give_the_full_figures(full):
    obstacle = jneedle.Sphere(center=jnp.array([5.0, 3.0, 0.0]), radius=1.0)
    # The figures as compiled programs (one per trajectory's fields), not op by op: half the compile time.
    tracking_metrics = jax.jit(lambda trajectory: metrics.tracking_metrics(HELIX, trajectory, obstacles=[obstacle]))
    lean = _run(outputs=metrics.METRIC_OUTPUTS)
    expected = tracking_metrics(full)
    got = tracking_metrics(lean)
    for a, b in zip(jax.tree.leaves(expected), jax.tree.leaves(got)):
        np.testing.assert_array_equal(a, b)
    weights = objectives.LossWeights()
    lean = _run(outputs=objectives.LOSS_OUTPUTS)
    kwargs = dict(target=[10.0, 0.0, 0.0], obstacles=[obstacle], omega_max=10.0, weights=weights)
    loss_terms = jax.jit(lambda trajectory: objectives.loss_terms(HELIX, trajectory, **kwargs))
    for name, value in loss_terms(full).items():
        np.testing.assert_array_equal(loss_terms(lean)[name], value, err_msg=name)


def test_batch_and_noisy_sensor_outputs_match_the_full_batch():
    q0 = jnp.stack([Q0, Q0.at[1].set(-0.4), Q0.at[2].set(0.5)])
    options = dict(kappa=jnp.array([0.002, 0.0021, 0.0019]), num_steps=300,
                   sensor=sensing.Imaging(noise_std=0.1), key=jax.random.key(3))
    full = jneedle.simulate_batch(HELIX, q0, FL, **options)
    lean = jneedle.simulate_batch(HELIX, q0, FL, outputs=("omega",), save_every=10, **options)
    np.testing.assert_array_equal(lean.omega, full.omega[:, ::10])
    np.testing.assert_array_equal(lean.final_state, full.final_state)
    assert lean.state is None and lean.active is None


def test_a_metric_names_the_rows_it_lacks():
    # No rows at all (the program of the no-rows test): each metric still lacks exactly the rows it names.
    bare = _run(outputs=(), save_every=STEPS)
    with pytest.raises(ValueError, match=r"rmse: needs the trajectory's 'distance', 'active' rows"):
        metrics.rmse(bare)
    with pytest.raises(ValueError, match=r"'omega_raw'"):
        objectives.saturation_time(bare, 10.0)
    with pytest.raises(ValueError, match="tracking_metrics"):
        metrics.tracking_metrics(HELIX, bare)


@pytest.mark.parametrize("outputs, message", [
    (("state", "speed"), r"unknown field\(s\) 'speed'; allowed: rows time, state"),
    ("state", r"`outputs` must be a sequence of field names"),
    ((1, 2), r"`outputs` must be a sequence of field names"),
    (5, r"`outputs` must be a sequence of field names"),
])
def test_bad_outputs_are_refused_before_tracing(outputs, message):
    with pytest.raises(ValueError, match=message):
        _run(outputs=outputs)
    with pytest.raises(ValueError, match="simulate_batch: .*" + message):
        jneedle.simulate_batch(HELIX, Q0[None], FL, kappa=0.002, num_steps=10, outputs=outputs)


def test_a_nan_dropout_still_fails_with_no_rows_saved():
    noise = jnp.zeros((STEPS + 1, 3)).at[50, 1].set(jnp.nan)
    bare = jax.jit(lambda noise: _run(position_noise=noise, outputs=(), save_every=STEPS))(noise)
    assert int(bare.status) == jneedle.Status.nonfinite  # never absorbed into success
    full = jax.jit(lambda noise: _run(position_noise=noise))(noise)  # concrete NaN is refused before tracing
    np.testing.assert_array_equal(bare.final_state, full.final_state)  # frozen at the last good state
    assert np.all(np.isfinite(bare.final_state))


def test_float32_and_a_tiny_theta_give_the_same_final_state_with_or_without_rows():
    q0 = Q0.astype(jnp.float32).at[4].set(1e-4)
    lean = jneedle.simulate(HELIX, q0, FL, kappa=0.002, num_steps=STEPS, outputs=(), save_every=STEPS)
    full = jneedle.simulate(HELIX, q0, FL, kappa=0.002, num_steps=STEPS)
    assert lean.final_state.dtype == jnp.float32
    assert int(lean.status) == int(full.status)
    np.testing.assert_allclose(lean.final_state, full.final_state, rtol=0, atol=1e-4)
