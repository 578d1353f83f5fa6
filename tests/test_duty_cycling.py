"""Duty-cycled spinning (jneedle.duty_cycling): effective curvature, the cycle at the control period, the closed
loop on the 6-DOF needle against FL, the smooth version's gradients, NaN, checks, float32 and vmap."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jneedle
from jneedle import frenet, metrics, plants, scenarios
from jneedle._pytree import pytree_dataclass
from jneedle.duty_cycling import CyclePlan, DutyCycling, soft_round

KAPPA, KAPPA_HAT, V, DT = 0.002, 0.0022, 1.0, 0.01
UNICYCLE = plants.Unicycle()
LINE = jneedle.Line(start=[0.0, 0.0, 0.0], direction=[1.0, 0.0, 0.0], length=140.0)
# 0.06 mm off the line, heading 0.002 rad off it: the law wants little curvature, so cycles spin 1-3 turns.
Q_NEAR = jnp.array([0.0, 0.05, -0.03, 0.3, 0.002])
# Every simulate() on LINE runs this many periods (to the end of the line): one compilation for them all.
STEPS = 15_000
CYCLES = 10  # of the default 200 periods, where the test's own loop keeps the controller's memory
# A turn at 4 pi rad/s takes 0.5 s = 50 periods exactly: 4 whole turns fit in a cycle of 200 periods.
FAST = 4 * math.pi


def _circle_curvature(points: np.ndarray) -> tuple[float, float]:
    """Algebraic (Kasa) circle fit in the best-fit plane: (curvature 1/mm, largest distance off the plane mm)."""
    centre = points.mean(0)
    _, _, axes = np.linalg.svd(points - centre)
    xy = (points - centre) @ axes[:2].T
    (a, b, c), *_ = np.linalg.lstsq(np.c_[2 * xy, np.ones(len(xy))], (xy**2).sum(1), rcond=None)
    return 1 / math.sqrt(c + a * a + b * b), float(np.abs((points - centre) @ axes[2]).max())


def test_open_loop_whole_turns_give_the_effective_curvature_kappa_one_minus_alpha():
    """Minhas et al. 2007: spinning a fraction alpha of each cycle (whole turns) bends at kappa (1 - alpha)."""
    cycles, steps = 60, 200

    def run(spin_periods):
        def cycle(state, _):
            def period(state, k):
                return UNICYCLE.step(state, V, jnp.where(k < spin_periods, FAST, 0.0), KAPPA, DT), None

            state, _ = jax.lax.scan(period, state, jnp.arange(steps))
            return state, UNICYCLE.tip(state)[:3]

        return jax.lax.scan(cycle, UNICYCLE.init(jnp.array([0.0, 0.0, 0.0, 0.3, 0.05])), None, length=cycles)[1]

    turns = np.array([0.0, 1.0, 2.0, 3.0, 2.5])  # 2.5: not whole; the bevel flips by pi every cycle
    tips = np.asarray(jax.jit(jax.vmap(run))(jnp.asarray(turns * 50)))
    for n, points in zip(turns, tips):
        alpha = n / 4
        curvature, off_plane = _circle_curvature(points)
        if n == int(n):
            # Measured: relative error 2e-14, 1.3e-7, 5.4e-8, 6.4e-9; the spins' screw axes tilt by
            # kappa v / omega = 1.6e-4 rad, which moves the tip off the plane by 2e-6 mm over 120 mm.
            np.testing.assert_allclose(curvature, KAPPA * (1 - alpha), rtol=1e-4)
            assert off_plane < 1e-5
        else:
            # Half a turn too many: the bending directions alternate and the path does not have that curvature.
            assert abs(curvature - KAPPA * (1 - alpha)) > 0.5 * KAPPA * (1 - alpha)


@pytree_dataclass
class _Pinned(DutyCycling):
    """The law pinned: this alpha every cycle, and the bevel kept where it is (Delta = 0)."""

    pinned_alpha: Any = 0.0

    def plan(self, path, q_hat, chained, rotation):
        alpha = jnp.asarray(self.pinned_alpha, q_hat.dtype)
        return CyclePlan(direction=rotation[:, 1], curvature=self.kappa_hat * (1 - alpha), alpha=alpha)


def test_the_controller_with_a_pinned_alpha_bends_at_kappa_one_minus_alpha_in_an_honest_cycle():
    """The pinned law in the loop on the unicycle, alpha = 0, 1/4, 1/2, 3/4, 60 cycles each (one batch)."""
    alphas = np.array([0.0, 0.25, 0.5, 0.75])
    controller = _Pinned(kappa_hat=KAPPA, omega_max=FAST, cycle_steps=200, pinned_alpha=jnp.asarray(alphas))
    path = jneedle.Line(start=[0.0, 0.0, 0.0], direction=[1.0, 0.0, 0.0], length=200.0)
    q0 = jnp.tile(jnp.array([0.0, 0.0, 0.0, 0.3, 0.05]), (4, 1))
    runs = jneedle.simulate_batch(path, q0, controller, kappa=KAPPA, num_steps=12_000, plant=UNICYCLE,
                                  outputs=("state", "omega"))
    runs = jax.tree.map(np.asarray, runs)  # sliced in NumPy: no small program per slice
    assert np.all(runs.status == jneedle.Status.ok)
    phase = np.arange(12_000) % 200
    for i, alpha in enumerate(alphas):
        curvature, _ = _circle_curvature(np.asarray(runs.state[i, ::200, :3]))  # once per cycle
        np.testing.assert_allclose(curvature, KAPPA * (1 - alpha), rtol=1e-4)  # measured as open loop
        # The cycle at the control period: omega_max for the 200 alpha spin periods of each cycle, 0 for
        # the rest, repeating every cycle_steps periods.
        omega = np.asarray(runs.omega[i, :12_000])
        np.testing.assert_allclose(omega, np.where(phase < 200 * alpha, FAST, 0.0), rtol=0, atol=1e-9)
        # Whole turns: the encoder advances by exactly 4 alpha turns per cycle.
        encoder = np.asarray(runs.state[i, ::200, 3])
        np.testing.assert_allclose(np.diff(encoder), 2 * math.pi * 4 * alpha, rtol=0, atol=1e-9)


def _loop_with_memory(path, q0, controller, num_steps):
    """The loop's sequence (perfect sensor) written out, keeping the controller's memory and the true frame."""
    state = UNICYCLE.init(q0)

    def body(carry, _):
        state, memory, u = carry
        q = UNICYCLE.tip(state)
        u = frenet.project(path, q[:3], u, newton_steps=controller.newton_steps)
        command, memory_next = controller.command(path, q, u, V, memory, dt=DT)
        return (UNICYCLE.step(state, V, command.omega, KAPPA, DT), memory_next, u), (
            command.omega, memory_next, UNICYCLE.pose(state)[1])

    carry = (state, controller.init(), frenet.project(path, q0[:3]))
    return jax.lax.scan(body, carry, None, length=num_steps)[1]


def test_the_law_spins_whole_turns_at_omega_max_and_holds_the_bevel_at_the_chosen_direction():
    controller = DutyCycling(kappa_hat=KAPPA)  # the exact curvature: the frame estimate is exact
    omega, memory, frames = jax.jit(_loop_with_memory, static_argnums=3)(LINE, Q_NEAR, controller, 200 * CYCLES)
    omega, frames = np.asarray(omega), np.asarray(frames)
    # The loop carries the memory the same way: its rows are these commands.
    trajectory = jneedle.simulate(LINE, Q_NEAR, controller, kappa=KAPPA, num_steps=STEPS, plant=UNICYCLE)
    np.testing.assert_allclose(np.asarray(trajectory.omega[:200 * CYCLES]), omega, rtol=0, atol=1e-9)
    turns_seen = []
    for start in range(0, 200 * CYCLES, 200):
        cycle = omega[start:start + 200]
        moving = np.nonzero(np.abs(cycle) > 1e-9)[0]  # the dead-beat leaves ~1e-13 rad/s of round-off
        spin = len(moving)
        assert spin > 0 and np.array_equal(moving, np.arange(spin))  # it rotates first, then holds
        full = np.abs(np.abs(cycle[:spin]) - 10.0) < 1e-9
        assert np.all(full[:-1]) and abs(cycle[spin - 1]) <= 10.0 + 1e-9  # omega_max, the last period partial
        assert np.all(np.sign(cycle[:spin]) == np.sign(cycle[0]))  # one motion: alignment and turns
        turns = float(memory.turns[start])  # the memory after this cycle's phase-0 period
        turns_seen.append(turns)
        assert turns == int(turns)
        # Whole turns: during the hold the true bevel R e2 points where the law chose. The tip turns
        # by at most kappa v pi / omega_max = 6e-4 rad during the alignment; measured at most 2.3e-4.
        chosen = np.asarray(memory.direction[start])
        bevel = frames[start + spin + 1][:, 1]
        assert math.acos(min(1.0, float(chosen @ bevel))) < 1e-3
    assert max(turns_seen) >= 2  # measured 1, 3, 2, 3, 3, 2, 2, 2, 2, 2


def _turns(trajectory) -> float:
    """Total shaft rotation in turns, sum |omega| dt / 2 pi over the periods run."""
    active = np.asarray(trajectory.active)
    return float(np.sum(np.abs(np.asarray(trajectory.omega))[active]) * DT / (2 * math.pi))


@pytest.mark.slow
def test_straight_line_from_an_offset_start_converges_on_the_unicycle_and_fl_does_not():
    q0 = jnp.array([0.0, 1.0, 1.0, 0.0, 0.05])  # 1.41 mm off, heading 0.05 rad away from the line in y
    controller = DutyCycling(kappa_hat=KAPPA_HAT)
    duty = jneedle.simulate(LINE, q0, controller, kappa=KAPPA, num_steps=STEPS, plant=UNICYCLE)
    # The duty-cycling run shares the file's all-rows program; FL keeps the rows of test_sliding_mode's FL run
    # (its program, where both files run in one process).
    fl = jneedle.simulate(LINE, q0, jneedle.FLController(k1=25.0, k2=10.0, kappa_hat=KAPPA_HAT), kappa=KAPPA,
                          num_steps=STEPS, plant=UNICYCLE, outputs=("state", "omega", "s", "distance", "active"))
    assert int(duty.status) == jneedle.Status.reached_end
    depth, distance = np.asarray(duty.state[:, 0]), np.asarray(duty.distance)
    late = np.asarray(duty.active) & (depth >= 100.0)
    # Once converged the law only dithers between neighbouring whole-turn counts: the wanted curvature
    # (gain / L) y is then within one step kappa_hat 2 pi / (omega_max T) of the realized one, so
    # |y| <= (L / gain) kappa_hat 2 pi / (omega_max T) = 100 * 0.0022 * 0.314 = 0.069 mm.
    bound = 20.0 / 0.2 * KAPPA_HAT * 2 * math.pi / (10.0 * 2.0)
    assert distance[0] > 1.4 and distance[late].max() < bound  # measured 0.0147 mm from x = 100 mm on
    fl_late = np.asarray(fl.active) & (np.asarray(fl.state[:, 0]) >= 100.0)
    print(f"\nline, unicycle: duty cycling RMSE {float(metrics.rmse(duty)):.3f} mm, beyond x = 100 mm at most "
          f"{distance[late].max():.4f} mm, {_turns(duty):.1f} turns; FL RMSE {float(metrics.rmse(fl)):.3f} mm, "
          f"beyond x = 100 mm at most {np.asarray(fl.distance)[fl_late].max():.3f} mm, {_turns(fl):.1f} turns")
    # Measured: duty cycling RMSE 1.042 mm, 0.0147 mm, 85.6 turns; FL 1.532 mm, 1.864 mm, 223.1 turns.


@pytest.mark.slow
def test_paper_helix_on_the_unicycle_against_fl():
    scenario = scenarios.helix()
    controller = DutyCycling(kappa_hat=scenario.kappa_hat)
    # save_every = 1: the total rotation needs every period (FL reverses between saved rows).
    rows = ("omega", "distance", "active")  # as in test_sliding_mode's helix runs (one FL program for both)
    duty = scenario.run(controller=controller, plant=UNICYCLE, outputs=rows)
    fl = scenario.run(plant=UNICYCLE, outputs=rows)
    assert int(duty.status) == jneedle.Status.reached_end
    rmse, target = float(metrics.rmse(duty)), float(metrics.target_error(duty, scenario.target))
    # The quantization band of the straight case plus the standing error of the 10 % curvature error,
    # (L / gain) (kappa_hat / kappa - 1) c with c = 1/600 /mm: 0.069 + 0.017 = 0.086 mm.
    bound = 20.0 / 0.2 * (KAPPA_HAT * 2 * math.pi / 20.0 + (KAPPA_HAT / KAPPA - 1) / 600.0)
    distance = np.asarray(duty.distance)[np.asarray(duty.active)]
    assert distance.max() < bound and target < bound  # measured 0.0318 and 0.0315 mm
    # The helix needs c / kappa = 5/6 of the needle's curvature: the needle spins 1/6 of the insertion
    # time (140.7 s) at 10 rad/s, 37.3 turns (the alignments add a little).
    expected_turns = (1 - (1 / 600) / KAPPA) * (140.0 / math.cos(0.1) / V) * 10.0 / (2 * math.pi)
    np.testing.assert_allclose(_turns(duty), expected_turns, rtol=0.05)  # measured 37.6
    print(f"\nhelix, unicycle: duty cycling RMSE {rmse:.4f} mm, target {target:.4f} mm, {_turns(duty):.1f} turns; "
          f"FL RMSE {float(metrics.rmse(fl)):.4f} mm, target {float(metrics.target_error(fl, scenario.target)):.4f}"
          f" mm, {_turns(fl):.1f} turns")
    # Measured: duty cycling 0.0275 mm, 0.0315 mm, 37.6 turns; FL 0.0018 mm, 0.0081 mm, 223.9 turns.


def test_soft_round_is_continuous_exact_at_integers_and_tends_to_round():
    x = jnp.linspace(-2.0, 3.0, 5001)
    slopes = jax.jit(jax.vmap(jax.grad(soft_round), (0, None)))
    rounded = jax.jit(soft_round)  # as in the loop; one program per shape, not one per eager operation
    for width in (0.01, 0.1, 1.0):
        y = rounded(x, width)
        assert np.all(np.diff(np.asarray(y)) >= -1e-12) and np.all(np.asarray(y) <= np.asarray(x) + 0.5 + 1e-12)
        np.testing.assert_allclose(rounded(jnp.arange(-2.0, 4.0), width), np.arange(-2.0, 4.0), atol=1e-12)
        assert np.max(np.abs(np.diff(np.asarray(y)))) < 0.001 / width + 1e-3  # no jumps: slope <= 1/(4 w)
        assert np.all(np.isfinite(slopes(x, width)))
    off_half = np.abs(np.asarray(x) - np.floor(np.asarray(x)) - 0.5) > 0.1
    # The logistic's tail at 0.1 from the half-integer: exp(-0.1 / 0.01) ~ 4.5e-5.
    np.testing.assert_allclose(np.asarray(rounded(x, 0.01))[off_half], np.round(np.asarray(x))[off_half],
                               atol=1e-4)
    assert np.isnan(rounded(jnp.nan, 0.1))


@pytest.mark.slow
def test_smooth_version_gradient_matches_central_differences():
    def loss(gains):
        controller = DutyCycling(kappa_hat=KAPPA_HAT, gain=gains[0], lookahead=gains[1], heading_gain=gains[2],
                                 switching="smooth")
        # 3 cycles from Q_NEAR, where the law is not saturated (the turns are soft, the gains act on them).
        trajectory = jneedle.simulate(LINE, Q_NEAR, controller, kappa=KAPPA, num_steps=600, plant=UNICYCLE,
                                      outputs=("distance",))
        return jnp.mean(trajectory.distance**2)

    # One compilation for the gradient and the differences' values.
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    gains = jnp.array([0.2, 20.0, 0.5])
    gradient = np.asarray(value_and_grad(gains)[1])
    assert np.all(np.isfinite(gradient)) and np.all(gradient != 0)
    step = 1e-5 * gains
    value = lambda gains: float(value_and_grad(gains)[0])  # noqa: E731
    differences = np.array([(value(gains.at[i].add(step[i])) - value(gains.at[i].add(-step[i]))) / (2 * step[i])
                            for i in range(3)])
    # Measured relative differences 4.8e-7, 1.5e-7, 3.0e-8, falling as step^2 (1e-4 * gains: 4.8e-5, 1.5e-5):
    # the differences' own truncation error.
    np.testing.assert_allclose(gradient, differences, rtol=1e-5)


def test_nan_in_q_hat_gives_a_nan_command_in_every_phase():
    controller = DutyCycling(kappa_hat=KAPPA_HAT)
    command = jax.jit(lambda q, memory: controller.command(LINE, q, 1.0, V, memory, dt=DT)[0].omega)
    memory = controller.init()
    assert np.isfinite(command(Q_NEAR, memory))
    # Mid-cycle the goal is already fixed: a NaN position must still come out.
    mid = dataclasses.replace(memory, phase=jnp.asarray(57, jnp.int32), started=jnp.asarray(True),
                              goal=jnp.asarray(1.0), encoder=Q_NEAR[3])
    for where in range(5):
        q = Q_NEAR.at[where].set(jnp.nan)
        assert np.isnan(command(q, memory)) and np.isnan(command(q, mid))


def test_a_nan_mid_cycle_in_the_loop_under_jit_stops_it_as_nonfinite():
    controller = DutyCycling(kappa_hat=KAPPA_HAT)
    noise = jnp.zeros((401, 3)).at[257, 1].set(jnp.nan)  # period 57 of the second cycle
    trajectory = jax.jit(lambda noise: jneedle.simulate(LINE, Q_NEAR, controller, kappa=KAPPA, num_steps=400,
                                                        position_noise=noise, plant=UNICYCLE,
                                                        outputs=("state", "active")))(noise)
    assert int(trajectory.status) == jneedle.Status.nonfinite
    active = np.asarray(trajectory.active)
    assert active[256] and not active[258:].any()
    assert np.all(np.isfinite(np.asarray(trajectory.state)))  # frozen at the last good state


@pytest.mark.parametrize("field, value, message", [
    ("kappa_hat", 0.0, "`kappa_hat` must be finite and > 0"),
    ("omega_max", -1.0, "`omega_max` must be finite and > 0"),
    ("gain", float("nan"), "`gain` must be finite and > 0"),
    ("lookahead", 0.0, "`lookahead` must be finite and > 0"),
    ("smoothing", float("inf"), "`smoothing` must be finite and > 0"),
    ("heading_gain", 1.5, r"`heading_gain` must be in \[0, 1\]"),
    ("cycle_steps", 0, "`cycle_steps` must be an int >= 1"),
    ("cycle_steps", 2.5, "`cycle_steps` must be an int >= 1"),
    ("switching", "soft", "`switching` must be one of"),
    ("newton_steps", 0, "`newton_steps` must be an int >= 1"),
])
def test_check_names_the_field_the_value_and_the_range(field, value, message):
    controller = dataclasses.replace(DutyCycling(kappa_hat=KAPPA_HAT), **{field: value})
    with pytest.raises(ValueError, match=message):
        controller.check()
    assert DutyCycling(kappa_hat=KAPPA_HAT).check() == DutyCycling(kappa_hat=KAPPA_HAT)


def test_the_loop_refuses_a_control_period_too_long_for_the_dead_beat():
    """simulate passes its dt to check_period: more than half a turn per period cannot reach a direction."""
    with pytest.raises(ValueError, match=r"`omega_max \* dt` must be <= pi"):
        jneedle.simulate(LINE, Q_NEAR, DutyCycling(kappa_hat=KAPPA_HAT, omega_max=400.0), kappa=KAPPA, num_steps=10,
                         plant=UNICYCLE)
    DutyCycling(kappa_hat=KAPPA_HAT, omega_max=400.0).check_period(0.005)  # 2 rad per period: fine


def test_the_loop_refuses_an_invalid_controller_before_tracing():
    with pytest.raises(ValueError, match="DutyCycling: `gain`"):
        jneedle.simulate(LINE, Q_NEAR, DutyCycling(kappa_hat=KAPPA_HAT, gain=-1.0), kappa=KAPPA, num_steps=10,
                         plant=UNICYCLE)


def test_float32_runs_and_follows_the_float64_run():
    controller = DutyCycling(kappa_hat=KAPPA_HAT)
    # float64: the file's shared all-rows program; float32: its own, with the rows read only.
    runs = [jneedle.simulate(LINE, Q_NEAR.astype(dtype), controller, kappa=KAPPA, num_steps=STEPS, plant=UNICYCLE,
                             outputs=outputs)
            for dtype, outputs in ((jnp.float32, ("state", "omega", "distance")), (jnp.float64, None))]
    assert runs[0].state.dtype == jnp.float32 and runs[0].omega.dtype == jnp.float32
    assert int(runs[0].status) == int(runs[1].status)
    assert int(runs[0].status) == jneedle.Status.reached_end
    # Measured 3.6e-6 mm apart over the 140 mm (the same whole-turn counts in every cycle).
    np.testing.assert_allclose(np.asarray(runs[0].distance), np.asarray(runs[1].distance), atol=1e-4)


def test_vmap_over_needles_equals_single_runs():
    controller = DutyCycling(kappa_hat=KAPPA_HAT)
    starts = jnp.stack([Q_NEAR, Q_NEAR.at[1].set(0.3), Q_NEAR.at[2].set(-0.2).at[4].set(0.01)])
    batch = jneedle.simulate_batch(LINE, starts, controller, kappa=jnp.array([KAPPA, 0.0019, 0.0021]),
                                   num_steps=STEPS, plant=UNICYCLE)
    batch = jax.tree.map(np.asarray, batch)  # indexed in NumPy: no small program per field
    for i, kappa in enumerate((KAPPA, 0.0019, 0.0021)):
        single = jneedle.simulate(LINE, starts[i], controller, kappa=kappa, num_steps=STEPS, plant=UNICYCLE)
        for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(jax.tree.map(lambda x: x[i], batch))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)


def test_runs_on_the_reduced_plant():
    """The reduced model cannot lower its curvature by spinning (module docstring): it runs, and tracks worse."""
    reduced = jneedle.simulate(LINE, Q_NEAR, DutyCycling(kappa_hat=KAPPA_HAT), kappa=KAPPA, num_steps=STEPS,
                               plant=plants.ReducedBicycle(), outputs=("state", "distance"))
    assert int(reduced.status) == jneedle.Status.reached_end
    assert np.all(np.isfinite(np.asarray(reduced.state)))
    # Measured: at most 0.271 mm off (RMSE 0.102), where the unicycle stays within 0.060 mm (RMSE 0.012).
    assert float(np.max(np.asarray(reduced.distance))) < 0.5
