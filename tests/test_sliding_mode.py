"""The sliding-mode controller (Rucker et al. 2013) as a loop part: closed forms of the switched needle, physics.

The closed forms (module docstring of jneedle.sliding_mode): near a straight path, with lateral offset ``y``,
heading angle ``psi`` toward the path and arc length ``s`` (small angles), the law makes ``y' = psi``,
``psi' = -kappa sign(y + L psi)``. From an offset ``d`` with the heading parallel and the bevel ``alpha0`` from the
path direction, the bevel first turns for ``t_rot = (alpha0 - tolerance) / omega_max``, inserting
``s_rot = v t_rot``; then the needle bends on the arc ``y = d - kappa (s - s_rot)^2 / 2`` and meets the switching line
``y + L psi = 0`` at ``s_rot + s1``, ``s1 = sqrt(L^2 + 2 d / kappa) - L``, with ``y1 = kappa L s1``. If ``s1 <= L``
(``L >= sqrt(2 d / (3 kappa))``) it slides, ``y = y1 exp(-(s - s_rot - s1) / L)``; otherwise it crosses the path
and overshoots to ``y_min = kappa s1 (L - s1 / 2) < 0``. No steering does better than the arc: a needle of
curvature ``kappa`` started parallel at offset ``d`` is at least ``d - (1 - cos kappa s) / kappa`` from the line
(``sqrt(2 d / kappa) = 31.6`` mm to reach it at all, for d = 1 mm); the switching line costs the rest.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jneedle
from jneedle import control, plants, scenarios, sliding_mode
from jneedle.model import rotation_matrix
from jneedle.numerics import safe_normalize
from jneedle.sliding_mode import SlidingMode, angle_error, switching_law

KAPPA = 0.002  # 1/mm, plant and controller
OFFSET = 1.0  # mm, d
PHI0, THETA0 = 0.4, 0.1
ALPHA0 = 2.025  # rad, initial angle from the bevel to the direction of the path
DT, V = 0.01, 1.0
STEPS = 15_000  # 150 mm
TOLERANCE = 0.1
# The rows the closed-form tests read: a rollout compiles only these (a smaller program than all rows).
ROWS = ("state", "state_estimate", "omega", "s", "distance", "active")
# FL's rows: also those of test_duty_cycling's FL run on the unicycle, so that one program serves both files
# when they run in one process (the rollouts differ in leaves only).
FL_ROWS = ("state", "omega", "s", "distance", "active")
HELIX_ROWS = ("omega", "distance", "active")  # the same in test_duty_cycling's helix runs
# The batch of 6-DOF needles from one start: (lookahead mm, omega_max rad/s).
SETTINGS = ((20.0, 10.0), (20.0, 5.0), (5.0, 10.0))


def _start():
    """A line from the origin along the needle's heading, the needle ``OFFSET`` mm off it, its bevel ``ALPHA0`` away."""
    rotation = np.asarray(rotation_matrix(PHI0, THETA0))
    heading, bevel = rotation[:, 0], rotation[:, 1]
    toward = np.cos(ALPHA0) * bevel + np.sin(ALPHA0) * np.cross(heading, bevel)  # unit, normal to the heading
    line = jneedle.Line(start=[0.0, 0.0, 0.0], direction=heading, length=160.0)
    return line, jnp.array([*(-OFFSET * toward), PHI0, THETA0]), heading, -toward


@functools.lru_cache(maxsize=None)
def _unicycle_runs():
    line, q0, _, _ = _start()
    lookahead, omega_max = (jnp.array(values) for values in zip(*SETTINGS))
    controller = SlidingMode(kappa_hat=KAPPA, lookahead=lookahead, omega_max=omega_max, tolerance=TOLERANCE)
    runs = jneedle.simulate_batch(line, jnp.tile(q0, (len(SETTINGS), 1)), controller, kappa=KAPPA, num_steps=STEPS,
                                  plant=plants.Unicycle(), outputs=ROWS)
    runs = jax.tree.map(np.asarray, runs)  # indexed in NumPy: no small programs per row slice
    return [jax.tree.map(lambda x: x[i], runs) for i in range(len(SETTINGS))]


@functools.lru_cache(maxsize=None)
def _fl_run():
    line, q0, _, _ = _start()
    return jneedle.simulate(line, q0, jneedle.FLController(k1=25.0, k2=10.0, kappa_hat=KAPPA), kappa=KAPPA,
                            num_steps=STEPS, plant=plants.Unicycle(), outputs=FL_ROWS)


@jax.jit  # one program for all the runs, not an eager compile per operation
def _headings(q_hat):
    """The controller's tip directions: the chord from the last imaged position (the model's in row 0)."""
    first = rotation_matrix(q_hat[0, 3], q_hat[0, 4])[:, 0]
    return jnp.concatenate([first[None], jax.vmap(safe_normalize)(q_hat[1:, :3] - q_hat[:-1, :3])])


def _planar(trajectory, lookahead):
    """``s``, distance, signed offset ``y`` along the start's offset direction, and ``y + L psi`` (the 2D surface)."""
    _, _, direction, offset_direction = _start()
    positions = np.asarray(trajectory.state[:, :3])
    y = (positions - np.outer(positions @ direction, direction)) @ offset_direction
    psi = np.asarray(_headings(trajectory.state_estimate)) @ offset_direction
    return np.asarray(trajectory.s), np.asarray(trajectory.distance), y, y + lookahead * psi


def _spin_runs(omega):
    """``(first row, length)`` of each maximal run of periods with the same nonzero sign of omega."""
    sign = np.sign(omega).astype(int)
    edges = np.flatnonzero(np.diff(np.r_[0, sign, 0]) != 0)
    return [(a, b - a) for a, b in zip(edges[:-1], edges[1:]) if sign[a] != 0]


def _turns(trajectory):
    active = np.asarray(trajectory.active)
    return float(np.sum(np.abs(np.asarray(trajectory.omega)[active])) * DT / (2 * np.pi))


def _reaching(lookahead, omega_max):
    """``(s_rot, s1, y1)`` of the closed form."""
    s1 = math.sqrt(lookahead**2 + 2 * OFFSET / KAPPA) - lookahead
    return V * (ALPHA0 - TOLERANCE) / omega_max, s1, KAPPA * lookahead * s1


# ----- 1. closed forms on the 6-DOF needle --------------------------------------------------------------------------

@pytest.mark.slow
def test_unicycle_approach_follows_the_arc_then_slides_on_the_switching_line():
    """Measured (float64; omega 10, 5 rad/s): the arc to 0.0024, 0.0048 mm; the surface at s = 17.58, 17.73 mm
    (closed form s_rot + s1 = 17.61, 17.80), at 0.695, 0.694 mm (y1 = 0.697); the slide to 5.2, 7.5 %."""
    line, _, _, _ = _start()
    for (lookahead, omega_max), trajectory in zip(SETTINGS[:2], _unicycle_runs()[:2]):
        assert int(trajectory.status) == jneedle.Status.ok
        s, distance, y, surface = _planar(trajectory, lookahead)
        s_rot, s1, y1 = _reaching(lookahead, omega_max)
        assert s1 <= lookahead  # L >= sqrt(2 d / (3 kappa)) = 18.3 mm: it slides
        # No steering beats the arc of curvature kappa (physics of the plant, any controller).
        assert np.all(distance >= OFFSET - (1 - np.cos(KAPPA * s)) / KAPPA - 1e-9)
        reaching = (s > s_rot + 1) & (s < 0.9 * (s_rot + s1))
        np.testing.assert_allclose(distance[reaching], OFFSET - KAPPA * (s[reaching] - s_rot) ** 2 / 2, atol=0.01)
        # The needle meets the switching line where the closed form says, at the offset it says.
        hit = int(np.argmax(surface <= 0))
        assert abs(s[hit] - (s_rot + s1)) < 0.1, (s[hit], s_rot + s1)
        np.testing.assert_allclose(distance[hit], y1, rtol=0.01)
        # Then it slides: exponential approach over the length L, while well above the floor.
        floor = lookahead * KAPPA * V / omega_max
        predicted = y1 * np.exp(-(s - s[hit]) / lookahead)
        sliding = (s > s[hit] + 5) & (predicted > 10 * floor)
        assert np.ptp(s[sliding]) > 35
        np.testing.assert_allclose(distance[sliding], predicted[sliding], rtol=0.1)
        # It never crosses the path (no overshoot) beyond the floor.
        assert np.min(y) > -floor


@pytest.mark.slow
def test_unicycle_converges_to_the_drilling_floor_and_a_short_lookahead_overshoots_as_predicted():
    """The floor L kappa v / omega_max: measured medians 1.00, 0.96, 0.97 of it (L = 20, 20, 5; omega 10, 5, 10).

    While the bevel spins at omega, its bending swings the heading on a circle of kappa v / omega rad, so the
    look-ahead direction circles the path at L kappa v / omega mm: inside that circle the bevel chases a target
    that turns with it, spins on, and the needle goes straight (the law's equivalent control); outside, it catches
    up and bends back. The overshoot of L = 5 mm < 18.3 mm: y_min = kappa s1 (L - s1 / 2) = -0.460 mm, measured -0.464.
    (A single-run heuristic, but it holds at the three settings to 4 %.)
    """
    for (lookahead, omega_max), trajectory in zip(SETTINGS, _unicycle_runs()):
        s, distance, y, _ = _planar(trajectory, lookahead)
        floor = lookahead * KAPPA * V / omega_max
        late = (s > 130) & np.asarray(trajectory.active)
        assert np.sum(late) > 1000
        assert 0.85 < np.median(distance[late]) / floor < 1.15, (lookahead, omega_max, np.median(distance[late]))
        assert np.max(distance[late]) < 2 * floor
    lookahead, omega_max = SETTINGS[2]
    _, s1, _ = _reaching(lookahead, omega_max)
    assert s1 > lookahead
    _, _, y, _ = _planar(_unicycle_runs()[2], lookahead)
    np.testing.assert_allclose(np.min(y), KAPPA * s1 * (lookahead - s1 / 2), atol=0.02)


# ----- 2. the spin phases ------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_a_reorientation_lasts_its_angle_over_omega_max_and_at_most_about_a_full_turn():
    """Measured: the first spin 20, 39, 20 periods (closed form: 19.25, 38.5, 19.25 rounded up); later ones up to 1.08,
    1.18, 1.00 turns while the needle is more than 5 floors from the path (the bevel's own bending moves the target
    while it turns, so a flip on the surface takes about a full turn, not half); at the floor, runs of 8, 4, 23 turns
    (drilling)."""
    for (lookahead, omega_max), trajectory in zip(SETTINGS, _unicycle_runs()):
        omega = np.asarray(trajectory.omega)
        distance, s = np.asarray(trajectory.distance), np.asarray(trajectory.s)
        runs = _spin_runs(omega)
        start, length = runs[0]
        assert start == 0 and omega[0] == omega_max  # sigma > 0: the positive sense, the shorter way
        expected = math.ceil((ALPHA0 - TOLERANCE) / (omega_max * DT))
        assert expected <= length <= expected + 1, (length, expected)
        assert length * DT <= math.pi / omega_max
        full_turn = 2 * math.pi / (omega_max * DT)
        floor = lookahead * KAPPA * V / omega_max
        away = [n for first, n in runs if distance[first] > 5 * floor]
        assert len(away) > 10
        assert max(away) <= 1.25 * full_turn, max(away) / full_turn
        drilling = [n for first, n in runs if s[first] > 100]
        assert max(drilling) > 1.5 * full_turn


# ----- 3. hold versus FL -------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_the_law_holds_while_approaching_where_fl_spins_and_turns_the_shaft_less():
    """Measured (6-DOF needle, the start above, 150 mm, float64): periods spinning before the surface: SMC 2.0 %
    (L = 20, omega 10), 4.2 % (omega 5), FL 100 %; after s = 100: SMC 98.8 % (L = 20, drilling at its floor),
    92.4 % (L = 5), FL 100 %; shaft turns: SMC 186 (L = 20, omega 10), 94 (omega 5), 75 (L = 5); FL 223, which
    has not converged (0.02-1.0 mm beyond s = 50) with the paper's gains (25, 10) on this needle."""
    runs, fl = _unicycle_runs(), _fl_run()
    lookahead, omega_max = SETTINGS[0]
    s_rot, s1, _ = _reaching(lookahead, omega_max)
    approach = np.asarray(runs[0].s) < s_rot + s1
    assert np.mean(np.asarray(runs[0].omega)[approach] == 0) > 0.95
    fl_approach = np.asarray(fl.s) < s_rot + s1
    assert np.mean(np.asarray(fl.omega)[fl_approach] != 0) > 0.95
    assert _turns(runs[0]) < _turns(fl)
    assert _turns(runs[2]) < 0.4 * _turns(fl)
    late = np.asarray(runs[0].s) > 100
    assert np.mean(np.asarray(runs[0].omega)[late] != 0) > 0.9  # on the path it drills: the equivalent control


# ----- 1'. the reduced plant -----------------------------------------------------------------------------------------

@pytest.mark.slow
def test_reduced_plant_converges_faster_than_any_real_needle_can():
    """On the paper's model the spin swings the heading (docs/plants.md): 1 mm is closed in under 10 mm.

    Measured (float64, L = 5 mm, kappa_hat 10 % high): distance 0.41 mm at s = 10 (a real needle: at least 0.90),
    at most 0.033 mm from s = 20 to 60, spinning 100 % of the time after s = 20.
    """
    line = jneedle.Line(start=[0.0, 0.0, 0.0], direction=[1.0, 0.0, 0.0], length=130.0)
    q0 = jnp.array([0.0, OFFSET, 0.0, 0.3, 0.05])  # heading 0.05 rad away from the line
    trajectory = jneedle.simulate(line, q0, SlidingMode(kappa_hat=0.0022), kappa=KAPPA, num_steps=6000,
                                  outputs=("s", "distance"))
    assert int(trajectory.status) == jneedle.Status.ok
    s, distance = np.asarray(trajectory.s), np.asarray(trajectory.distance)
    at_10 = int(np.argmin(np.abs(s - 10)))
    assert distance[at_10] < 0.5 * (OFFSET - (1 - np.cos(KAPPA * 10)) / KAPPA)
    assert np.max(distance[s >= 20]) < 0.06


# ----- 4. gradients ------------------------------------------------------------------------------------------------

LINE_X = jneedle.Line(start=[0.0, 0.0, 0.0], direction=[1.0, 0.0, 0.0], length=30.0)
Q0_X = jnp.array([0.0, 1.0, 0.2, 2.5, 0.05])


def _loss(parameters, switching):
    lookahead, tolerance, kappa_hat = parameters
    controller = SlidingMode(kappa_hat=kappa_hat, lookahead=lookahead, tolerance=tolerance, switching=switching)
    trajectory = jneedle.simulate(LINE_X, Q0_X, controller, kappa=KAPPA, num_steps=300, plant=plants.Unicycle(),
                                  outputs=("distance",))
    return jnp.mean(trajectory.distance)


@functools.partial(jax.jit, static_argnames="switching")
def _losses_and_gradient(points, switching):
    """The loss at each row of ``points`` and its gradient at the first (forward mode): one compile.

    ``jax.jacfwd`` written out, the jvps of the first point along the unit vectors, in one vmap with the other
    points (zero tangents): a single batched rollout to compile, not one for the values and one for the jvps.
    """
    loss = functools.partial(_loss, switching=switching)
    n, extra = points.shape[1], len(points) - 1
    primals = jnp.concatenate([jnp.tile(points[:1], (n, 1)), points[1:]])
    tangents = jnp.concatenate([jnp.eye(n, dtype=points.dtype), jnp.zeros((extra, n), points.dtype)])
    values, derivatives = jax.vmap(lambda point, tangent: jax.jvp(loss, (point,), (tangent,)))(primals, tangents)
    return jnp.concatenate([values[:1], values[n:]]), derivatives[:n]


@pytest.mark.slow
def test_smooth_switching_gradients_match_central_differences():
    """Mean distance over 300 periods (3 mm) of a 6-DOF needle starting 1 mm off a line, the bevel 2.5 rad away.

    Measured (float64): gradient (2.36e-5, -2.79e-5, 1.77e-5) with respect to (lookahead, tolerance, kappa_hat),
    relative errors against differences with relative steps 1e-4: 3.4e-9, 3.0e-7, 1.1e-5 (steps 1e-3: 1.8e-7,
    5.0e-7, 1.8e-6); reverse mode (jax.grad) agrees with this forward mode to 1.5e-13. The hard law: exactly 0."""
    parameters = jnp.array([5.0, 0.1, 0.0022])
    steps = 1e-4 * parameters
    points = jnp.concatenate([parameters[None], parameters + jnp.diag(steps), parameters - jnp.diag(steps)])
    values, gradient = (np.asarray(x) for x in _losses_and_gradient(points, "smooth"))
    assert np.all(np.isfinite(gradient)) and np.all(gradient != 0)
    differences = (values[1:4] - values[4:7]) / (2 * np.asarray(steps))
    np.testing.assert_allclose(gradient, differences, rtol=1e-4)
    _, hard = _losses_and_gradient(parameters[None], "hard")
    assert np.all(np.isfinite(hard))  # piecewise constant in these leaves: 0 almost everywhere


def test_smooth_law_is_differentiable_at_the_singular_points():
    """The tip aimed exactly at the look-ahead point (sigma undefined), sigma = 0 and pi: finite values, gradients."""
    q_hat = jnp.array([10.0, 0.0, 0.0, 0.0, 0.0])  # e = x exactly, on the line: w parallel to e

    def omega(q, parameters):
        c = SlidingMode(kappa_hat=KAPPA, lookahead=parameters[0], tolerance=parameters[1], smoothing=parameters[2],
                        switching="smooth", heading="model")
        return c.command(LINE_X, q, q[0], 1.0, c.init())[0].omega

    value, gradients = jax.jit(jax.value_and_grad(omega, argnums=(0, 1)))(q_hat, jnp.array([5.0, 0.1, 0.05]))
    assert float(value) == 0.0 and float(jax.jit(angle_error)(LINE_X, q_hat, 10.0, 5.0)) == 0.0
    assert all(np.all(np.isfinite(g)) for g in gradients)
    sigma = jnp.array([0.0, math.pi, -math.pi, 0.1, -0.1, 1.0])
    values, derivatives = jax.jit(jax.vmap(jax.value_and_grad(
        lambda x: switching_law(x, 10.0, 0.1, 0.05, "smooth"))))(sigma)
    assert np.all(np.isfinite(values)) and np.all(np.isfinite(derivatives))
    np.testing.assert_allclose(values[:3], 0.0, atol=1e-12)  # 0 at sigma = 0 and at the antipode


# ----- closed forms of the law itself ------------------------------------------------------------------------------

def test_angle_error_is_the_signed_angle_from_the_bevel_to_the_lookahead_point():
    """Tip on the x axis aimed along x (theta = 0), bevel at azimuth phi, the look-ahead point at (15, cos a, sin a):
    sigma = a - phi, wrapped to (-pi, pi]."""
    for phi in (0.0, 0.7, -2.0):
        for azimuth in (0.3, -1.2, 3.0):
            ahead = jnp.array([5.0, math.cos(azimuth), math.sin(azimuth)])
            line = jneedle.Line(start=jnp.array([10.0, 0.0, 0.0]), direction=ahead, length=40.0)
            q_hat = jnp.array([10.0, 0.0, 0.0, phi, 0.0])  # at the line's start, u = 0
            sigma = float(angle_error(line, q_hat, 0.0, float(jnp.linalg.norm(ahead))))
            assert sigma == pytest.approx(math.remainder(azimuth - phi, 2 * math.pi), abs=1e-12)


def test_hard_law_holds_inside_the_band_and_spins_the_shorter_way():
    sigma = jnp.array([-3.0, -0.2, -0.1, -0.05, 0.0, 0.05, 0.1, 0.2, 3.0])
    np.testing.assert_array_equal(switching_law(sigma, 10.0, 0.1, 0.05),
                                  [-10.0, -10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 10.0])
    smooth = np.asarray(switching_law(sigma, 10.0, 0.1, 0.05, "smooth"))
    assert np.all(np.sign(smooth[sigma != 0]) == np.sign(sigma[sigma != 0]))
    assert np.all(np.abs(smooth) < 10.0)
    np.testing.assert_allclose(smooth[[1, 7]], [-10 * 0.8808 * np.tanh(np.sin(0.2) / 0.05), 10 * 0.8808 * np.tanh(
        np.sin(0.2) / 0.05)], rtol=1e-4)


def test_lookahead_parameter_on_a_bezier_is_the_arc_length_ahead():
    bezier = jneedle.Bezier(control_points=jnp.array([[0.0, 0, 0], [30, 10, 0], [60, -5, 5], [90, 0, 0]]))
    u, lookahead = jnp.array([0.1, 0.5, 0.9]), jnp.array([5.0, 20.0, 50.0])

    @jax.jit
    def lengths(u, lookahead):
        ahead = jax.vmap(lambda u, l: sliding_mode.lookahead_parameter(bezier, u, l))(u, lookahead)
        arc = jax.vmap(bezier.arc_length)
        return ahead, arc(ahead) - arc(u), arc(jnp.ones_like(u)) - arc(u)

    ahead, ahead_length, to_end = (np.asarray(x) for x in lengths(u, lookahead))
    inside = ahead < 1.0
    assert inside.tolist() == [True, True, False]  # 90 mm of path: the last one is clamped at the end
    np.testing.assert_allclose(ahead_length[inside], lookahead[inside], rtol=1e-6)
    assert to_end[2] < lookahead[2] and ahead[2] == 1.0


# ----- 5. NaN in, NaN out ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("switching", ["hard", "smooth"])
@pytest.mark.parametrize("heading", ["imaged", "model"])
def test_a_nan_estimate_gives_a_nan_command(switching, heading):
    controller = SlidingMode(kappa_hat=KAPPA, switching=switching, heading=heading)
    command = jax.jit(controller.command)  # the loop's call; under trace, as there
    _, memory = command(LINE_X, Q0_X, 0.0, 1.0, controller.init())
    for index in range(5):
        q_hat = Q0_X.at[0].add(0.01).at[index].set(jnp.nan)
        result, _ = command(LINE_X, q_hat, 0.0, 1.0, memory)
        assert np.isnan(result.omega), index
        assert np.isfinite(result.u2)


def test_a_nan_frame_under_jit_stops_the_loop_as_nonfinite():
    controller = SlidingMode(kappa_hat=KAPPA)
    noise = jnp.zeros((201, 3)).at[50, 1].set(jnp.nan)

    @jax.jit
    def run(noise):
        return jneedle.simulate(LINE_X, Q0_X, controller, kappa=KAPPA, num_steps=200, position_noise=noise,
                                plant=plants.Unicycle(), outputs=("omega", "active"))

    trajectory = run(noise)
    assert int(trajectory.status) == jneedle.Status.nonfinite
    active = np.asarray(trajectory.active)
    assert active[50] and not active[51]
    assert np.all(np.isfinite(np.asarray(trajectory.omega)[:50]))


# ----- 6. validation, precision, batches ---------------------------------------------------------------------------

@pytest.mark.parametrize("field, value, pattern", [
    ("kappa_hat", 0.0, r"`kappa_hat` must be finite and > 0 \(1/mm\), got 0.0"),
    ("kappa_hat", math.nan, r"`kappa_hat` must be finite and > 0"),
    ("omega_max", -1.0, r"`omega_max` must be finite and > 0 \(rad/s\), got -1.0"),
    ("lookahead", 0.0, r"`lookahead` must be finite and > 0 \(mm\), got 0.0"),
    ("tolerance", -0.1, r"`tolerance` must be in \[0, pi\) rad, got -0.1"),
    ("tolerance", math.pi, r"`tolerance` must be in \[0, pi\) rad, got 3.14159"),
    ("tolerance", math.inf, r"`tolerance` must be in \[0, pi\) rad, got inf"),
    ("smoothing", 0.0, r"`smoothing` must be finite and > 0 \(rad\), got 0.0"),
    ("switching", "soft", r"`switching` must be one of \('hard', 'smooth'\), got 'soft'"),
    ("heading", "true", r"`heading` must be one of \('imaged', 'model'\), got 'true'"),
    ("newton_steps", 0, r"`newton_steps` must be an int >= 1, got 0"),
    ("newton_steps", 2.5, r"`newton_steps` must be an int >= 1, got 2.5"),
])
def test_check_names_the_field_the_value_and_the_range(field, value, pattern):
    controller = SlidingMode(**{"kappa_hat": KAPPA, field: value})
    with pytest.raises(ValueError, match=r"SlidingMode: " + pattern):
        controller.check()
    with pytest.raises(ValueError, match=pattern):  # the loop checks its parts before tracing
        jneedle.simulate(LINE_X, Q0_X, controller, kappa=KAPPA, num_steps=10)


def test_check_accepts_batched_leaves_and_returns_self():
    controller = SlidingMode(kappa_hat=jnp.array([0.002, 0.0022]), lookahead=jnp.array([5.0, 20.0]),
                             tolerance=jnp.array([0.0, 0.3]))
    assert controller.check() is controller
    with pytest.raises(ValueError, match="`lookahead`"):
        SlidingMode(kappa_hat=KAPPA, lookahead=jnp.array([5.0, -1.0])).check()


SHORT = 500
# The rows the short-run tests compare (the batch test's list): the single and batched programs keep only these.
SHORT_ROWS = ("state", "omega", "distance", "u", "z3", "a11", "active")


@functools.lru_cache(maxsize=None)
def _short_run(dtype, lookahead=5.0, start=0, tolerance=TOLERANCE):
    """500 periods of the 6-DOF needle (one compile per dtype); ``start`` -1 is the closed forms' start."""
    line, q0 = LINE_X, (Q0_X, Q0_X.at[1].set(0.5), Q0_X.at[3].set(-1.0))[max(start, 0)]
    if start < 0:
        line, q0, _, _ = _start()
    controller = SlidingMode(kappa_hat=KAPPA, lookahead=lookahead, tolerance=tolerance)
    return jneedle.simulate(line, q0.astype(dtype), controller, kappa=KAPPA, num_steps=SHORT, plant=plants.Unicycle(),
                            outputs=SHORT_ROWS)


def test_a_band_narrower_than_one_period_of_turn_is_stepped_across_forever():
    """omega_max dt = 0.1 rad per period: from sigma0 = 2.025 the bevel lands at 0.025 after 20 periods. A band of
    +-0.1 holds it there; one of +-0.02 (< omega_max dt / 2) is stepped across: measured, a flip in every one of
    the 480 periods left."""
    held, stepped = _short_run(jnp.float64, start=-1), _short_run(jnp.float64, start=-1, tolerance=0.02)
    assert np.sum(np.asarray(held.omega) != 0) == 20
    omega = np.asarray(stepped.omega)[:-1]  # the last row, k = num_steps, applies nothing
    assert np.all(omega != 0)
    assert np.sum(np.diff(np.sign(omega)) != 0) > 0.9 * (SHORT - 20)


def test_float32_runs_in_float32_and_follows_the_float64_run():
    """Measured: the float32 distance within 2.5e-7 mm of float64 over 5 mm (a reorientation of 13 periods, a hold)."""
    single, double = _short_run(jnp.float32), _short_run(jnp.float64)
    assert single.state.dtype == jnp.float32 and single.omega.dtype == jnp.float32
    assert int(single.status) == int(double.status) == jneedle.Status.ok
    np.testing.assert_array_equal(single.omega != 0, double.omega != 0)
    np.testing.assert_allclose(single.distance, double.distance, atol=1e-4)


def test_a_vmapped_batch_equals_single_runs():
    starts = jnp.stack([Q0_X, Q0_X.at[1].set(0.5), Q0_X.at[3].set(-1.0)])
    lookaheads = (5.0, 8.0, 12.0)
    controller = SlidingMode(kappa_hat=KAPPA, lookahead=jnp.array(lookaheads))
    batch = jneedle.simulate_batch(LINE_X, starts, controller, kappa=KAPPA, num_steps=SHORT, plant=plants.Unicycle(),
                                   outputs=SHORT_ROWS)
    for i in range(3):
        single = _short_run(jnp.float64, lookaheads[i], i)
        for name in (*SHORT_ROWS, "status"):
            np.testing.assert_allclose(np.asarray(getattr(batch, name))[i], np.asarray(getattr(single, name)),
                                       rtol=1e-12, atol=1e-12, err_msg=name)


def test_rows_carry_the_chained_form_and_a_zero_u2():
    controller = SlidingMode(kappa_hat=KAPPA)
    command, memory = jax.jit(controller.command)(LINE_X, Q0_X, 0.0, 1.0, controller.init())
    chained = jax.jit(lambda q: control.chained_form(LINE_X, q, 0.0, kappa_hat=KAPPA, v=1.0))(Q0_X)
    for a, b in zip(jax.tree.leaves(command.chained), jax.tree.leaves(chained)):
        np.testing.assert_array_equal(a, b)
    assert command.u2 == 0.0 and command.limit == 10.0
    assert bool(memory[2]) and np.allclose(memory[0], Q0_X[:3])


# ----- 7. the paper's helix ----------------------------------------------------------------------------------------

@pytest.mark.slow
def test_paper_helix_on_the_6dof_needle_against_fl():
    """Measured (float64; rows every 50 steps for RMSE and target, every step for turns):
    SMC (L = 5 mm) RMSE 0.0189 mm, target error 0.0013 mm, 135.9 turns, spinning 61 % of the periods;
    FL (25, 10) RMSE 0.0018 mm, target error 0.0081 mm, 223.9 turns, spinning 100 %."""
    scenario = scenarios.helix()
    figures = {}
    for name, controller in (("smc", SlidingMode(kappa_hat=scenario.kappa_hat)), ("fl", None)):
        trajectory = scenario.run(controller=controller, plant=plants.Unicycle(), outputs=HELIX_ROWS)
        trajectory = jax.tree.map(np.asarray, trajectory)  # sliced in NumPy: no small program per field
        assert int(trajectory.status) == jneedle.Status.reached_end
        every_50 = jax.tree.map(lambda x: x[::50] if np.ndim(x) else x, trajectory)
        figures[name] = (float(jneedle.metrics.rmse(every_50)),
                         float(jneedle.metrics.target_error(trajectory, scenario.target)), _turns(trajectory))
    (smc_rmse, smc_target, smc_turns), (fl_rmse, fl_target, fl_turns) = figures["smc"], figures["fl"]
    assert smc_rmse < 0.03 and smc_target < 0.005
    assert fl_rmse < smc_rmse  # FL tracks tighter (RMSE),
    assert smc_target < fl_target  # SMC ends closer to the target,
    assert smc_turns < 0.7 * fl_turns  # SMC turns the shaft less
