"""Running totals (issue 16): rotation and saturation counted in every period, whatever rows are kept.

The reference is the rows themselves: with every row saved, the row ``omega`` is
the command applied in that period (0 once stopped), so the totals are sums
over the rows. With ``save_every`` and no rows the totals must not change.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jneedle
from jneedle import plants, sensing

HELIX = jneedle.scenarios.helix().path
Q0 = jneedle.scenarios.helix().q0 + jnp.array([0.0, 0.3, -0.2, 0.1, 0.0])
FL = jneedle.FLController(k1=25.0, k2=10.0, kappa_hat=0.0022)
STEPS = 800
DT = 0.01


def _from_rows(trajectory, limit):
    """(rotation, saturated periods, applied periods) from a run that saved every row."""
    omega = np.abs(np.asarray(trajectory.omega, float))
    active = np.asarray(trajectory.active)
    # The active rows are a prefix; the last one is where the needle stopped (or the horizon): not applied.
    applied = active & (np.arange(active.shape[-1]) < active.sum(-1, keepdims=True) - 1)
    return (np.sum(omega * DT, axis=-1), np.sum(applied & (omega >= limit * (1 - 1e-6)), axis=-1),
            np.sum(applied, axis=-1))


def _check_against_rows(trajectory, limit):
    rotation, saturated, applied = _from_rows(trajectory, limit)
    np.testing.assert_allclose(trajectory.rotation, rotation, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(trajectory.saturated_steps, saturated)
    np.testing.assert_array_equal(trajectory.active_steps, applied)


def test_totals_are_the_sums_over_the_rows_and_save_every_does_not_change_them():
    full = jneedle.simulate(HELIX, Q0, FL, kappa=0.002, num_steps=STEPS)
    assert full.saturated_steps > 0 and full.saturated_steps < full.active_steps  # the limit binds, not always
    _check_against_rows(full, FL.omega_max)
    assert int(full.active_steps) == STEPS  # ran every period
    lean = jneedle.simulate(HELIX, Q0, FL, kappa=0.002, num_steps=STEPS, outputs=jneedle.TOTALS,
                            save_every=STEPS)
    for name in jneedle.TOTALS:
        np.testing.assert_array_equal(getattr(lean, name), getattr(full, name), err_msg=name)
    assert all(getattr(lean, name) is None for name in jneedle.OUTPUTS)
    strided = jneedle.simulate(HELIX, Q0, FL, kappa=0.002, num_steps=STEPS, outputs=("rotation",), save_every=7)
    np.testing.assert_array_equal(strided.rotation, full.rotation)
    assert strided.saturated_steps is None and strided.active_steps is None
    counts = jneedle.simulate(HELIX, Q0, FL, kappa=0.002, num_steps=STEPS, outputs=jneedle.TOTALS, save_every=7)
    for name in jneedle.TOTALS:  # 7 does not divide 800: the padded no-op steps count nothing
        np.testing.assert_array_equal(getattr(counts, name), getattr(full, name), err_msg=name)


def test_a_needle_that_stops_early_counts_only_the_periods_it_advanced():
    full = jneedle.simulate(HELIX, Q0, FL, kappa=0.002, num_steps=STEPS, target_depth=3.0)
    assert int(full.status) == jneedle.Status.reached_end
    stop_row = int(np.asarray(full.active).sum()) - 1
    assert 0 < stop_row < STEPS
    assert int(full.active_steps) == stop_row  # periods 0 .. stop_row - 1 moved the needle
    _check_against_rows(full, FL.omega_max)
    lean = jneedle.simulate(HELIX, Q0, FL, kappa=0.002, num_steps=STEPS, target_depth=3.0, outputs=jneedle.TOTALS,
                            save_every=STEPS)
    np.testing.assert_array_equal(lean.rotation, full.rotation)
    np.testing.assert_array_equal(lean.active_steps, full.active_steps)


def test_a_nan_dropout_freezes_the_totals_at_the_last_good_period():
    noise = jnp.zeros((STEPS + 1, 3)).at[50, 1].set(jnp.nan)
    full = jax.jit(lambda noise: jneedle.simulate(HELIX, Q0, FL, kappa=0.002, num_steps=STEPS,
                                                  position_noise=noise))(noise)  # a concrete NaN is refused
    lean = jax.jit(lambda noise: jneedle.simulate(HELIX, Q0, FL, kappa=0.002, num_steps=STEPS, position_noise=noise,
                                                  outputs=jneedle.TOTALS, save_every=STEPS))(noise)
    assert int(full.status) == int(lean.status) == jneedle.Status.nonfinite
    assert int(lean.active_steps) == 50  # periods 0 .. 49; the NaN frame's period applies nothing
    assert np.isfinite(float(lean.rotation))  # a NaN command is not summed, and not hidden: the status says it
    np.testing.assert_array_equal(lean.rotation, full.rotation)
    _check_against_rows(full, FL.omega_max)


@pytest.mark.parametrize("controller", [
    jneedle.SlidingMode(kappa_hat=0.0022),
    jneedle.DutyCycling(kappa_hat=0.0022),
    jneedle.FLController(k1=25.0, k2=10.0, kappa_hat=0.0022, saturation="smooth"),
], ids=lambda c: type(c).__name__ + getattr(c, "saturation", ""))
def test_every_controller_plant_and_a_held_command_behind_imaging(controller):
    q0 = jnp.stack([Q0, Q0.at[1].set(-0.4), Q0.at[2].set(0.5)])
    options = dict(kappa=jnp.array([0.002, 0.0021, 0.0019]), num_steps=300, plant=plants.Unicycle(),
                   sensor=sensing.Imaging(noise_std=0.1, period=5, hold_command=True), key=jax.random.key(3))
    full = jneedle.simulate_batch(HELIX, q0, controller, **options)
    assert full.rotation.shape == (3,) and full.active_steps.dtype == jnp.int32
    _check_against_rows(full, float(controller.omega_max))
    lean = jneedle.simulate_batch(HELIX, q0, controller, outputs=jneedle.TOTALS, save_every=300, **options)
    for name in jneedle.TOTALS:
        np.testing.assert_array_equal(getattr(lean, name), getattr(full, name), err_msg=name)


def test_saturation_is_judged_against_the_limit_in_force_and_a_zero_command_never_counts():
    """With the drilling limit the command's limit shrinks near the path; a limit of 0 saturates nothing."""
    drilling = jneedle.FLController(k1=25.0, k2=10.0, kappa_hat=0.0022, drill_radius=1.0, drill_omega_max=2.0)
    # STEPS periods and every output: the program of the first test (the drilling limit's leaves are values),
    # no compile of its own; the claim does not depend on the horizon.
    full = jneedle.simulate(HELIX, Q0, drilling, kappa=0.002, num_steps=STEPS)
    plain = jneedle.simulate(HELIX, Q0, FL, kappa=0.002, num_steps=STEPS)
    # Near the path |omega| reaches the ramped limit, below omega_max: the loop counts it, the row metric does not.
    assert int(full.saturated_steps) > 0
    assert float(jneedle.metrics.saturated_fraction(full, 10.0)) < float(full.saturated_steps) / STEPS
    assert int(full.saturated_steps) != int(plain.saturated_steps)
    # A limit ramping from 0 on the path: every command is clipped to its tiny limit, and exactly the
    # periods with a nonzero command count (a zero command never does, whatever the limit).
    crawling = jneedle.FLController(k1=25.0, k2=10.0, kappa_hat=0.0022, drill_radius=1e3, drill_omega_max=0.0)
    tiny = jneedle.simulate(HELIX, Q0, crawling, kappa=0.002, num_steps=STEPS)
    omega = np.abs(np.asarray(tiny.omega))
    assert 0 < np.max(omega) < 0.1
    assert int(tiny.saturated_steps) == np.sum(omega[:STEPS] > 0)


def test_a_command_without_a_limit_is_never_saturated_and_the_default_run_still_works():
    import dataclasses

    from jneedle import control

    @jneedle._pytree.pytree_dataclass
    class Unlimited:
        kappa_hat: float = 0.0022

        def check(self):
            return self

        def init(self):
            return ()

        def command(self, path, q_hat, u, v, memory, *, dt):
            chained = control.chained_form(path, q_hat, u, kappa_hat=self.kappa_hat, v=v)
            omega = jnp.where(chained.z3 > 0, 3.0, -3.0)
            return control.FLCommand(omega=omega, omega_raw=omega, u2=jnp.zeros_like(omega), limit=None,
                                     chained=chained), memory

    del dataclasses
    run = jneedle.simulate(HELIX, Q0, Unlimited(), kappa=0.002, num_steps=100)  # every output, by default
    assert int(run.saturated_steps) == 0 and int(run.active_steps) == 100
    np.testing.assert_allclose(float(run.rotation), 3.0 * 100 * DT, rtol=1e-12)


def test_chunked_and_sharded_batches_give_the_same_totals():
    q0 = jnp.stack([Q0, Q0.at[1].set(-0.4), Q0.at[2].set(0.5), Q0.at[1].set(0.2)])
    options = dict(kappa=jnp.array([0.002, 0.0021, 0.0019, 0.002]), num_steps=200, outputs=jneedle.TOTALS,
                   save_every=200)
    whole = jneedle.simulate_batch(HELIX, q0, FL, chunk_size=None, **options)
    for variant in (dict(chunk_size=3), dict(devices=jax.devices()[:1])):
        part = jneedle.simulate_batch(HELIX, q0, FL, **variant, **options)
        for name in jneedle.TOTALS:
            np.testing.assert_array_equal(getattr(part, name), getattr(whole, name), err_msg=f"{variant} {name}")


def test_float32_totals_and_their_dtypes():
    lean = jneedle.simulate(HELIX, Q0.astype(jnp.float32), FL, kappa=0.002, num_steps=STEPS,
                            outputs=jneedle.TOTALS, save_every=STEPS)
    reference = jneedle.simulate(HELIX, Q0, FL, kappa=0.002, num_steps=STEPS, outputs=jneedle.TOTALS,
                                 save_every=STEPS)
    assert lean.rotation.dtype == jnp.float32 and lean.saturated_steps.dtype == jnp.int32
    assert int(lean.active_steps) == int(reference.active_steps)
    # Chaotic at these gains only late: the totals agree to a few percent over 800 periods.
    np.testing.assert_allclose(float(lean.rotation), float(reference.rotation), rtol=0.05)


def test_the_rotation_total_is_differentiable_and_its_gradient_matches_finite_differences():
    """At soft gains the loop is smooth (no saturation): d rotation / d k1 against a central difference."""
    q0 = Q0.at[2].add(0.5)

    def rotation(k1):
        controller = jneedle.FLController(k1=k1, k2=2.0, kappa_hat=0.0022)
        return jneedle.simulate(HELIX, q0, controller, kappa=0.002, num_steps=300, outputs=("rotation",),
                                save_every=300).rotation

    k1, h = 1.0, 1e-5
    # One compiled program; the difference takes its value part (no separate forward program).
    value_and_grad = jax.jit(jax.value_and_grad(rotation))
    grad = float(value_and_grad(jnp.asarray(k1))[1])

    def value(k):
        return float(value_and_grad(jnp.asarray(k))[0])

    difference = (value(k1 + h) - value(k1 - h)) / (2 * h)
    assert np.isfinite(grad) and abs(grad) > 1e-6
    np.testing.assert_allclose(grad, difference, rtol=1e-5)


def test_unknown_totals_are_refused_with_the_allowed_names():
    with pytest.raises(ValueError, match=r"unknown field\(s\) 'turns'; allowed: rows .*; totals rotation, "
                                         r"saturated_steps, active_steps"):
        jneedle.simulate(HELIX, Q0, FL, kappa=0.002, num_steps=10, outputs=("turns",))
