"""Tests of the closed-loop rollout (jneedle.simulate), the metrics and the paper's scenarios.

References are independent of the library wherever possible: closed-form arc
geometry, SciPy quadrature of the model's kinematics, brute-force NumPy
projections and distances, the analytic solution of the linearized closed loop
``z2'' + k2 z2' + k1 z2 = 0`` and central finite differences for gradients.

Horizons are kept short except for the paper scenarios (marked ``slow``).
Runs that several tests share are module-scoped fixtures, and the tests reuse
a few (path type, num_steps) combinations so that few programs are compiled.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate

import jneedle.closed_loop as simulate_module
from jneedle import control, metrics, model, paths, scenarios
from jneedle.control import FLController
from jneedle.frenet import project
from jneedle.obstacles import Sphere
from jneedle.closed_loop import Status, Trajectory, simulate, simulate_batch

KAPPA = 0.002  # 1/mm, the plant's curvature in every test
V, DT = 1.0, 0.01  # mm/s, s (library defaults)
N_LONG = 10_000  # 100 mm of insertion
N_SHORT = 400  # 4 mm of insertion
OMEGA_MAX = 10.0

# The rows the long (N_LONG) runs' tests read: one set, so that a path type's program is shared among them,
# smaller than that of every row.
LONG_ROWS = ("time", "state", "state_estimate", "omega", "active", "distance", "s", "z2", "z3")

FIELDS = ("time", "state", "state_estimate", "omega", "omega_raw", "u", "s", "dn", "db", "distance", "z2", "z3",
          "u1", "u2", "a11", "a12", "active", "status")


# ----------------------------------------------------------------------------- helpers


def _x_line(length=150.0):
    return paths.Line(start=[0.0, 0.0, 0.0], direction=[1.0, 0.0, 0.0], length=length)


def _obstacle_arc():
    """The obstacle scenario's arc, built here from the numbers of docs/equations.md sec. 10."""
    radius, angle = 130.0, math.asin(70.0 / 130.0)
    return paths.Arc(start=[0.0, 0.0, 0.0], tangent=[math.cos(angle), math.sin(angle), 0.0], bend=[0.0, -1.0, 0.0],
                     radius=radius, length=2 * radius * angle)


def _helix():
    return paths.Helix.from_axis(start=[0.0, 0.0, 0.0], axis=[1.0, 0.0, 0.0], side=[0.0, 1.0, 0.0],
                                 tangent_angle=0.1, curvature=1 / 600, length=140.0 / math.cos(0.1))


def _offset_start(path, theta0, distance=1.0, hint=(0.0, 0.6, 0.8)):
    """Start at ``distance`` from the path start, along the part of ``hint`` orthogonal to its tangent."""
    tangent = np.asarray(path.geometry(0.0).tangent)
    hint = np.asarray(hint, float)
    offset = hint - np.dot(hint, tangent) * tangent
    offset *= distance / np.linalg.norm(offset)
    return jnp.array([*(np.asarray(path.point(0.0)) + offset), 0.0, theta0])


def _np(tree):
    return jax.tree.map(np.asarray, tree)


def _assert_trajectories_close(actual: Trajectory, expected: Trajectory, atol=1e-12, rtol=1e-12):
    for name in FIELDS:
        a, e = np.asarray(getattr(actual, name)), np.asarray(getattr(expected, name))
        assert a.shape == e.shape, name
        if a.dtype == bool or np.issubdtype(a.dtype, np.integer):
            np.testing.assert_array_equal(a, e, err_msg=name)
        else:
            np.testing.assert_allclose(a, e, rtol=rtol, atol=atol, err_msg=name)


def _arc_x_inverse(x, radius, angle):
    """Arc length s at which the obstacle-type arc (tangent angle ``angle - s/R``) reaches depth x."""
    return radius * (angle - np.arcsin(np.sin(angle) - np.asarray(x) / radius))


def _arc_point_np(s, start, tangent, bend, radius):
    t0 = np.asarray(tangent, float) / np.linalg.norm(tangent)
    n0 = np.asarray(bend, float) - np.dot(bend, t0) * t0
    n0 /= np.linalg.norm(n0)
    s = np.asarray(s)[..., None]
    return np.asarray(start) + radius * np.sin(s / radius) * t0 + radius * (1 - np.cos(s / radius)) * n0


def _controller(**kwargs):
    fields = dict(k1=25.0, k2=10.0, kappa_hat=1.1 * KAPPA)
    fields.update(kwargs)
    return FLController(**fields)


# ----------------------------------------------------------------------------- shared runs

OFFSET_CASES = {
    # name: (path factory, theta0); each starts 1 mm off its path
    "line": (_x_line, 0.05),
    "arc130": (_obstacle_arc, math.asin(70.0 / 130.0)),
    "helix": (_helix, 0.1),
}


@pytest.fixture(scope="module")
def offset_runs():
    """1 mm off a Line, the R = 130 arc and the helix; k1 = 25, k2 = 10, 10 % curvature error; 100 mm."""
    runs = {}
    for name, (factory, theta0) in OFFSET_CASES.items():
        path = factory()
        q0 = _offset_start(path, theta0)
        trajectory = simulate(path, q0, _controller(), kappa=KAPPA, num_steps=N_LONG, outputs=LONG_ROWS)
        runs[name] = (path, q0, _np(trajectory))
    return runs


# ----------------------------------------------------------------------------- 1. on-path start


@pytest.mark.parametrize("phi0, theta0", [(0.0, 0.3), (1.0, 0.1), (-2.0, 0.6), (0.5, 1.2)])
def test_needle_on_its_own_arc_stays_on_it(phi0, theta0):
    """An Arc of radius 1/kappa leaving the tip along e, bending along de/dtheta, is followed without rotating."""
    q0 = jnp.array([1.0, 2.0, 3.0, phi0, theta0])
    rotation = np.asarray(model.rotation_matrix(phi0, theta0))
    np.testing.assert_allclose(rotation[:, 0], model.tip_direction(q0), atol=1e-15)
    arc = paths.Arc(start=q0[:3], tangent=rotation[:, 0], bend=rotation[:, 1], radius=1 / KAPPA, length=120.0)
    trajectory = simulate(arc, q0, FLController(k1=25.0, k2=10.0, kappa_hat=KAPPA), kappa=KAPPA, num_steps=N_LONG,
                          outputs=LONG_ROWS)
    assert int(trajectory.status) == Status.ok
    assert bool(np.all(trajectory.active))
    distance = np.asarray(trajectory.distance)
    assert np.max(distance) < 0.01, np.max(distance)
    # independently of the library's projection: the tip stays on the circle
    centre = np.asarray(q0[:3]) + rotation[:, 1] / KAPPA
    positions = np.asarray(trajectory.state[:, :3])
    radial = np.linalg.norm(positions - centre, axis=1) - 1 / KAPPA
    normal = np.cross(rotation[:, 0], rotation[:, 1])
    assert np.max(np.abs(radial)) < 0.01 and np.max(np.abs((positions - centre) @ normal)) < 0.01
    assert np.max(np.abs(trajectory.omega)) < 1e-3
    assert abs(float(trajectory.state[-1, 3]) - phi0) < 1e-3
    np.testing.assert_allclose(float(trajectory.s[-1]), N_LONG * V * DT, rtol=1e-6)


# ----------------------------------------------------------------------------- 2. convergence


@pytest.mark.parametrize("name", list(OFFSET_CASES))
def test_converges_from_one_mm_off(offset_runs, name):
    _, _, trajectory = offset_runs[name]
    assert trajectory.status in (Status.ok, Status.reached_end)
    distance = trajectory.distance
    inserted = trajectory.time * V
    assert 0.99 < distance[0] < 1.01
    at_20mm = distance[np.searchsorted(inserted, 20.0)]
    assert at_20mm < 1.0, at_20mm
    assert distance[-1] < 0.1, distance[-1]
    second_half = distance[inserted >= 50.0]
    assert np.sqrt(np.mean(second_half**2)) < 0.1
    assert np.all(np.isfinite(trajectory.state))


# ----------------------------------------------------------------------------- 3. recording and physics


@pytest.mark.parametrize("name", list(OFFSET_CASES))
def test_recorded_states_follow_the_exact_model(offset_runs, name):
    path, q0, trajectory = offset_runs[name]
    state, omega, active = trajectory.state, trajectory.omega, trajectory.active
    stepped = np.asarray(jax.vmap(lambda q, w: model.step(q, V, w, KAPPA, DT))(state[:-1], omega[:-1]))
    moved = active[1:]
    np.testing.assert_allclose(state[1:][moved], stepped[moved], rtol=0, atol=1e-11)
    # theta does not depend on the control; phi integrates omega; time is k dt
    k = np.arange(N_LONG + 1)
    np.testing.assert_allclose(trajectory.time, k * DT, rtol=1e-14)
    np.testing.assert_allclose(state[:, 4], float(q0[4]) + KAPPA * V * DT * k, atol=1e-12)
    np.testing.assert_allclose(np.diff(state[:, 3]), omega[:-1] * DT, atol=1e-12)
    # the holonomic invariant (docs/equations.md sec. 2)
    invariant = np.sin(state[:, 4]) - KAPPA * state[:, 0]
    assert np.max(np.abs(invariant - invariant[0])) < 1e-10
    # the controller's estimate: imaged position (no noise) and theta_hat = theta0 + kappa_hat v t
    np.testing.assert_array_equal(trajectory.state_estimate[:, :4], state[:, :4])
    np.testing.assert_allclose(trajectory.state_estimate[:, 4], float(q0[4]) + 1.1 * KAPPA * V * DT * k, atol=1e-12)


def test_steps_match_quadrature_of_the_kinematics(offset_runs):
    """Each recorded step equals the integral of eq. 6 with omega held (SciPy quad, not model.step)."""
    _, _, trajectory = offset_runs["helix"]
    rows = np.linspace(0, N_LONG - 1, 25).astype(int)
    for k in rows:
        x, y, z, phi, theta = trajectory.state[k]
        w = trajectory.omega[k]
        th = lambda t: theta + KAPPA * V * t  # noqa: E731
        ph = lambda t: phi + w * t  # noqa: E731
        dx = integrate.quad(lambda t: V * np.cos(th(t)), 0, DT, epsabs=1e-15)[0]
        dy = integrate.quad(lambda t: V * np.sin(th(t)) * np.cos(ph(t)), 0, DT, epsabs=1e-15)[0]
        dz = integrate.quad(lambda t: V * np.sin(th(t)) * np.sin(ph(t)), 0, DT, epsabs=1e-15)[0]
        np.testing.assert_allclose(trajectory.state[k + 1, :3], [x + dx, y + dy, z + dz], rtol=0, atol=1e-12)


def test_recorded_distance_matches_brute_force_projection(offset_runs):
    """The recorded distance is the true closest-point distance (dense NumPy sampling of the helix)."""
    path, _, trajectory = offset_runs["helix"]
    grid = np.linspace(0.0, float(path.length), 200_001)
    point = jax.jit(jax.vmap(path.point))  # one program per shape, not op by op
    points = np.asarray(point(jnp.asarray(grid)))
    for k in np.linspace(0, N_LONG, 12).astype(int):
        p = trajectory.state[k, :3]
        near = np.abs(grid - trajectory.s[k]) < 2.0
        best = grid[near][np.argmin(np.linalg.norm(points[near] - p, axis=1))]
        fine = jnp.linspace(best - 1e-3, best + 1e-3, 2001)
        brute = np.min(np.linalg.norm(np.asarray(point(fine)) - p, axis=1))
        assert abs(brute - trajectory.distance[k]) < 1e-9
        np.testing.assert_allclose(trajectory.z2[k], 0.5 * trajectory.distance[k] ** 2, rtol=1e-12, atol=1e-300)


# ----------------------------------------------------------------------------- 4. linearized closed loop


def _z2_run(dt):
    # kappa_hat == kappa: exact linearization. Small gains: decay over tens of mm, no saturation.
    k1, k2 = 0.01, 0.2
    controller = FLController(k1=k1, k2=k2, kappa_hat=KAPPA)
    q0 = jnp.array([0.0, 0.6, 0.8, 0.0, 0.05])  # 1 mm off the x axis
    trajectory = _np(simulate(_x_line(), q0, controller, kappa=KAPPA, num_steps=N_LONG, dt=dt, outputs=LONG_ROWS))
    s = trajectory.s
    window = (np.arange(s.size) >= 3) & (s <= 45.0)
    assert np.all(trajectory.active) and np.all(np.diff(s) > 0)
    return k1, k2, trajectory, window


def _z2_residual(k1, k2, trajectory, window):
    s, z2 = trajectory.s, trajectory.z2
    dz2 = np.gradient(z2, s)
    d2z2 = np.gradient(dz2, s)
    residual = d2z2 + k2 * dz2 + k1 * z2
    return np.max(np.abs(residual[window])) / np.max(np.abs(k1 * z2[window])), dz2


def test_z2_obeys_the_linear_closed_loop_in_s():
    k1, k2, trajectory, window = _z2_run(DT)
    saturated = np.abs(trajectory.omega) >= OMEGA_MAX * (1 - 1e-6)
    assert not np.any(saturated[window])
    relative, dz2 = _z2_residual(k1, k2, trajectory, window)
    assert relative < 0.05, relative
    # z3 is dz2/ds
    z3 = trajectory.z3
    assert np.max(np.abs(z3[window] - dz2[window])) < 1e-3 * np.max(np.abs(z3[window]))
    # the analytic solution: k2^2 = 4 k1, critically damped, root -k2/2
    s = trajectory.s - trajectory.s[0]
    r = k2 / 2
    expected = (trajectory.z2[0] + (trajectory.z3[0] + r * trajectory.z2[0]) * s) * np.exp(-r * s)
    assert np.max(np.abs(trajectory.z2[window] - expected[window])) < 0.005 * trajectory.z2[0]
    assert trajectory.z2[window][-1] < 0.1 * trajectory.z2[0]  # it did decay over the window


def test_z2_residual_is_a_zero_order_hold_effect():
    """Halving dt (same num_steps: no recompile) roughly halves the residual of the linear ODE."""
    relative = {}
    for dt in (DT, DT / 2):
        k1, k2, trajectory, window = _z2_run(dt)
        relative[dt] = _z2_residual(k1, k2, trajectory, window & (trajectory.s <= 45.0))[0]
    assert relative[DT / 2] < 0.7 * relative[DT], relative


# ----------------------------------------------------------------------------- 5. batching


def _batch_inputs():
    arc = paths.Arc(start=[0.0, 0.0, 0.0], tangent=[1.0, 0.3, 0.1], bend=[0.0, 1.0, 0.0], radius=300.0, length=50.0)
    base = _offset_start(arc, 0.3)
    # Gains low enough that no member saturates: under bang-bang chatter at the
    # rotation limit, round-off differences between batched and unbatched
    # programs (1 ulp) are amplified, and trajectories could not be compared.
    q0 = jnp.stack([base, base.at[1].add(0.3), base.at[3].set(-0.5), base.at[4].set(0.4)])
    kappa = jnp.array([0.002, 0.0025, 0.0018, 0.002])
    k1 = jnp.array([0.05, 0.02, 0.04, 0.03])
    k2 = jnp.array([0.5, 0.3, 0.5, 0.4])
    return arc, q0, kappa, k1, k2


@pytest.fixture(scope="module")
def single_runs():
    arc, q0, kappa, k1, k2 = _batch_inputs()
    runs = [_np(simulate(arc, q0[i], _controller(k1=float(k1[i]), k2=float(k2[i])), kappa=float(kappa[i]),
                         num_steps=N_SHORT)) for i in range(q0.shape[0])]
    for run in runs:
        assert np.max(np.abs(run.omega)) < 0.9 * OMEGA_MAX
    return runs


def _stack(trajectories):
    return jax.tree.map(lambda *xs: np.stack(xs), *trajectories)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_vmap_of_simulate_equals_the_loop(single_runs):
    arc, q0, kappa, k1, k2 = _batch_inputs()
    batched = jax.vmap(lambda q, kap, a, b: simulate(arc, q, _controller(k1=a, k2=b), kappa=kap, num_steps=N_SHORT))(
        q0, kappa, k1, k2)
    _assert_trajectories_close(_np(batched), _stack(single_runs))


def test_jit_vmap_of_simulate_equals_the_loop(single_runs):
    """jit(vmap(simulate)) with the controller (and path) passed in as traced arguments."""
    arc, q0, kappa, k1, k2 = _batch_inputs()
    batch = q0.shape[0]
    full = lambda value: jnp.full((batch,), value)  # noqa: E731
    controllers = FLController(k1=k1, k2=k2, kappa_hat=full(1.1 * KAPPA), omega_max=full(10.0), dead_zone=full(1e-9),
                               drill_radius=full(0.0), drill_omega_max=full(1.0), damping=full(0.0))

    @jax.jit
    def run(path, q, c, kap):
        return jax.vmap(lambda q, c, kap: simulate(path, q, c, kappa=kap, num_steps=N_SHORT))(q, c, kap)

    _assert_trajectories_close(_np(run(arc, q0, controllers, kappa)), _stack(single_runs))


def test_jit_of_simulate_with_a_closed_over_controller(single_runs):
    """The docstring's own pattern (closing over a concrete controller) must work under jax.jit too.

    Library bug (at the time of writing): FLController.check uses jnp on the
    concrete Python-float leaves, which under jit are staged (tracers), so
    ``bool(...)`` raises TracerBoolConversionError.
    """
    arc, q0, kappa, k1, k2 = _batch_inputs()
    controller = _controller(k1=float(k1[1]), k2=float(k2[1]))  # member 1's gains
    run = jax.jit(jax.vmap(lambda q, kap: simulate(arc, q, controller, kappa=kap, num_steps=N_SHORT)))
    batched = run(q0, kappa)
    _assert_trajectories_close(_np(jax.tree.map(lambda x: x[1], batched)), single_runs[1])


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_simulate_batch_equals_the_loop(single_runs):
    """simulate_batch with batched q0, kappa and gains equals the loop; a member alone or among copies is the same."""
    arc, q0, kappa, k1, k2 = _batch_inputs()
    # members 0-3: the distinct inputs; members 4-7: copies of member 0
    pick = jnp.array([0, 1, 2, 3, 0, 0, 0, 0])
    batched = _np(simulate_batch(arc, q0[pick], _controller(k1=k1[pick], k2=k2[pick]), kappa=kappa[pick],
                                 num_steps=N_SHORT))
    assert batched.state.shape == (8, N_SHORT + 1, 5) and batched.status.shape == (8,)
    _assert_trajectories_close(jax.tree.map(lambda x: x[:4], batched), _stack(single_runs))
    for i in range(4, 8):
        member = jax.tree.map(lambda x: x[i], batched)
        _assert_trajectories_close(member, single_runs[0])
        for name in FIELDS:  # copies inside one batch are bitwise identical
            np.testing.assert_array_equal(getattr(member, name), getattr(batched, name)[0], err_msg=name)


# ----------------------------------------------------------------------------- 6. compilation


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_new_numeric_values_do_not_recompile():
    cache_size = simulate_module._rollout_jit._cache_size
    q0 = jnp.array([0.0, 0.3, 0.4, 0.0, 0.05])
    # Python floats throughout (weakly typed): a Python float and a JAX array are
    # different abstract values to jit, whatever the library.
    simulate(_x_line(), q0, _controller(), kappa=KAPPA, num_steps=N_SHORT, target_depth=100.0, theta0_hat=0.05)
    arc = paths.Arc(start=[0.0, 0.0, 0.0], tangent=[1.0, 0.3, 0.1], bend=[0.0, 1.0, 0.0], radius=300.0, length=50.0)
    simulate(arc, _offset_start(arc, 0.3), _controller(), kappa=KAPPA, num_steps=N_SHORT)
    before = cache_size()
    for scale in (1.3, 0.7):
        line = paths.Line(start=[0.0, 0.1 * scale, 0.0], direction=[1.0, 0.01 * scale, 0.0], length=150.0 * scale)
        controller = FLController(k1=25.0 * scale, k2=10.0 * scale, kappa_hat=1.1 * KAPPA * scale,
                                  omega_max=10.0 * scale)
        simulate(line, q0 * scale, controller, kappa=KAPPA * scale, num_steps=N_SHORT, v=V * scale, dt=DT * scale,
                 target_depth=100.0 * scale, theta0_hat=0.05 * scale)
        other = paths.Arc(start=[0.0, 0.0, 0.0], tangent=[1.0, 0.3 * scale, 0.1], bend=[0.0, 1.0, 0.0],
                          radius=300.0 * scale, length=50.0 * scale)
        simulate(other, _offset_start(other, 0.3), controller, kappa=KAPPA * scale, num_steps=N_SHORT)
    assert cache_size() == before
    simulate(_x_line(), q0, _controller(), kappa=KAPPA, num_steps=N_SHORT + 1)
    assert cache_size() == before + 1


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_simulate_batch_does_not_retrace_on_new_values(monkeypatch):
    """simulate_batch's docstring promise: new values (or the same ones) do not re-trace or recompile.

    Library bug (at the time of writing): every call wraps a fresh closure in
    jax.jit, so each call re-traces and recompiles (seconds per call).
    """
    traces = []
    original = simulate_module._rollout

    def counting(*args, **kwargs):
        traces.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(simulate_module, "_rollout", counting)
    line = _x_line()
    q0 = jnp.array([[0.0, 0.3, 0.4, 0.0, 0.05], [0.0, -0.3, 0.4, 0.2, 0.06]])
    for scale in (1.0, 1.2):
        simulate_batch(line, q0 * scale, _controller(k1=25.0 * scale), kappa=KAPPA * scale, num_steps=50)
    assert len(traces) == 1, f"{len(traces)} traces for 2 calls"


# ----------------------------------------------------------------------------- 7. status codes


def test_status_messages():
    assert [s.value for s in Status] == [0, 1, 2, 3, 4, 5, 6]
    assert Status(1).message == "reached end"
    for status in Status:
        assert status.message == status.name.replace("_", " ")
    assert Status.ok.message == "ok" and Status.left_tube.message == "left tube"


def _assert_frozen_after(trajectory, last_active):
    """Rows after ``last_active`` repeat its state, are inactive and have omega = 0."""
    trajectory = _np(trajectory)
    assert np.all(trajectory.active[: last_active + 1]) and not np.any(trajectory.active[last_active + 1:])
    np.testing.assert_array_equal(trajectory.state[last_active:],
                                  np.broadcast_to(trajectory.state[last_active], trajectory.state[last_active:].shape))
    assert np.all(trajectory.omega[last_active:] == 0)


def test_tip_at_the_centre_of_curvature_left_tube():
    arc = paths.Arc(start=[0.0, 0.0, 0.0], tangent=[1.0, 0.0, 0.0], bend=[0.0, 1.0, 0.0], radius=10.0,
                    length=10.0 * math.pi / 2)
    q0 = jnp.array([0.0, 10.0, 0.0, 0.0, 0.3])
    # A concrete start is refused up front; under jit (a traced start, as in a
    # tuning batch) the rollout reports it as a status.
    with pytest.raises(ValueError, match="outside the valid tube"):
        simulate(arc, q0, _controller(), kappa=KAPPA, num_steps=N_SHORT)
    trajectory = jax.jit(lambda q: simulate(arc, q, _controller(), kappa=KAPPA, num_steps=N_SHORT))(q0)
    assert int(trajectory.status) == Status.left_tube
    assert not bool(trajectory.succeeded)
    _assert_frozen_after(trajectory, 0)


@pytest.mark.parametrize("q0", [[0.0, 0.0, 0.0, 0.0, math.pi / 2], [5.0, 0.3, -0.2, 0.0, math.pi / 2]])
def test_needle_perpendicular_to_the_path_is_singular(q0):
    trajectory = simulate(_x_line(), jnp.array(q0), _controller(), kappa=KAPPA, num_steps=N_SHORT)
    assert int(trajectory.status) == Status.singular_controller
    _assert_frozen_after(trajectory, 0)


def test_reaching_the_path_end_stops():
    short = _x_line(length=2.0)
    q0 = jnp.array([0.0, 0.3, 0.4, 0.0, 0.05])
    trajectory = _np(simulate(short, q0, _controller(), kappa=KAPPA, num_steps=N_SHORT))
    assert trajectory.status == Status.reached_end
    last = int(np.sum(trajectory.active)) - 1
    assert 150 < last < N_SHORT
    assert trajectory.state[last, 0] >= 2.0 > trajectory.state[last - 1, 0]
    _assert_frozen_after(trajectory, last)
    np.testing.assert_allclose(trajectory.u[last], 2.0)


def test_target_depth_stops():
    q0 = jnp.array([0.0, 0.3, 0.4, 0.0, 0.05])
    trajectory = _np(simulate(_x_line(), q0, _controller(), kappa=KAPPA, num_steps=N_SHORT, target_depth=1.5))
    assert trajectory.status == Status.reached_end
    last = int(np.sum(trajectory.active)) - 1
    assert trajectory.state[last, 0] >= 1.5 > trajectory.state[last - 1, 0]
    _assert_frozen_after(trajectory, last)


def test_running_all_steps_is_ok(single_runs):
    for trajectory in single_runs:
        assert trajectory.status == Status.ok and np.all(trajectory.active)


def test_nonfinite_member_of_a_vmapped_batch(single_runs):
    """A NaN start (values traced: no eager check) fails alone; the other members are unaffected."""
    arc, q0, kappa, k1, k2 = _batch_inputs()
    q0 = q0.at[1, 1].set(np.nan)
    batched = _np(jax.vmap(lambda q, kap, a, b: simulate(arc, q, _controller(k1=a, k2=b), kappa=kap,
                                                         num_steps=N_SHORT))(q0, kappa, k1, k2))
    assert batched.status.tolist() == [Status.ok, Status.nonfinite, Status.ok, Status.ok]
    bad = jax.tree.map(lambda x: x[1], batched)
    assert bad.active[0] and not bad.active[1:].any() and np.all(bad.omega == 0)
    for i in (0, 2, 3):
        _assert_trajectories_close(jax.tree.map(lambda x: x[i], batched), single_runs[i])
        assert np.all(np.isfinite(batched.state[i]))
    # simulate_batch sees concrete values: it rejects the NaN start eagerly
    with pytest.raises(ValueError, match="q0"):
        simulate_batch(arc, q0, _controller(), kappa=KAPPA, num_steps=N_SHORT)


# ----------------------------------------------------------------------------- 8. metrics


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_depth_parameter_on_an_arc():
    arc = _obstacle_arc()
    radius, angle = 130.0, math.asin(70.0 / 130.0)
    x = np.linspace(0.0, 140.0, 57)
    # Compiled programs, not op by op (a bisection of 60 halvings).
    depth = jax.jit(lambda xi: metrics.depth_parameter(arc, xi))
    u = np.asarray(jax.vmap(depth)(jnp.asarray(x)))
    np.testing.assert_allclose(u, _arc_x_inverse(x, radius, angle), rtol=0, atol=1e-9)
    # clamped outside the path's depth range
    assert float(depth(-5.0)) == 0.0
    np.testing.assert_allclose(float(depth(200.0)), float(arc.length), rtol=1e-14)
    # differentiable in x: du/dx = 1 / cos(tangent angle)
    slope = jax.jit(jax.grad(depth))(30.0)
    np.testing.assert_allclose(float(slope), 1 / np.cos(angle - _arc_x_inverse(30.0, radius, angle) / radius),
                               rtol=1e-9)


# One compiled program (shared by the two tests that read it), not op by op over 10,001 rows.
_lateral_errors = jax.jit(metrics.lateral_errors)


def test_lateral_errors_match_a_numpy_reference(offset_runs):
    path, _, trajectory = offset_runs["arc130"]
    radius, angle = 130.0, math.asin(70.0 / 130.0)
    e_y, e_z = _lateral_errors(path, trajectory)
    positions = trajectory.state[:, :3]
    inside = (positions[:, 0] >= 0) & (positions[:, 0] <= 140.0)
    s = _arc_x_inverse(positions[inside, 0], radius, angle)
    reference = _arc_point_np(s, [0.0, 0.0, 0.0], [math.cos(angle), math.sin(angle), 0.0], [0.0, -1.0, 0.0], radius)
    np.testing.assert_allclose(reference[:, 0], positions[inside, 0], atol=1e-9)
    np.testing.assert_allclose(np.asarray(e_y)[inside], positions[inside, 1] - reference[:, 1], atol=1e-9)
    np.testing.assert_allclose(np.asarray(e_z)[inside], positions[inside, 2] - reference[:, 2], atol=1e-9)
    assert np.sum(inside) > 9000 and np.max(np.abs(e_y)) > 0.1


@pytest.fixture(scope="module")
def stopped_run():
    """A run that reaches the end of a short line (inactive rows at the end); 1 mm off."""
    line = _x_line(length=3.0)
    trajectory = _np(simulate(line, jnp.array([0.0, 0.6, 0.8, 0.0, 0.05]), _controller(), kappa=KAPPA,
                              num_steps=N_SHORT))
    assert trajectory.status == Status.reached_end and not trajectory.active[-1]
    return line, trajectory


def test_rmse_and_saturated_fraction_over_active_rows(stopped_run):
    line, trajectory = stopped_run
    active = trajectory.active
    # the distance itself, by NumPy projection on the x axis (interior rows)
    positions = trajectory.state[:, :3]
    interior = active & (positions[:, 0] <= 3.0)
    np.testing.assert_allclose(trajectory.distance[interior], np.linalg.norm(positions[interior, 1:], axis=1),
                               rtol=1e-12)
    np.testing.assert_allclose(float(metrics.rmse(trajectory)), np.sqrt(np.mean(trajectory.distance[active] ** 2)),
                               rtol=1e-12)
    saturated = np.abs(trajectory.omega[active]) >= OMEGA_MAX * (1 - 1e-6)
    np.testing.assert_allclose(float(metrics.saturated_fraction(trajectory, OMEGA_MAX)), np.mean(saturated),
                               rtol=1e-12)
    assert 0 < np.mean(saturated) < 1


def test_clearance_and_target_error(offset_runs, stopped_run):
    _, _, trajectory = offset_runs["arc130"]
    spheres = [Sphere(center=jnp.array([70.0, 0.0, 0.0]), radius=5.0),
               Sphere(center=jnp.array([30.0, 12.0, -3.0]), radius=2.0)]
    positions = trajectory.state[:, :3]
    brute = [np.min(np.linalg.norm(positions - np.asarray(s.center), axis=1) - s.radius) for s in spheres]
    np.testing.assert_allclose(float(metrics.clearance(trajectory, spheres[:1])), brute[0], rtol=1e-12)
    np.testing.assert_allclose(float(metrics.clearance(trajectory, spheres)), min(brute), rtol=1e-12)
    assert float(metrics.clearance(trajectory, ())) == np.inf
    # only active rows count: a sphere around the frozen final tip of a stopped run is not hit
    _, stopped = stopped_run
    last = int(np.sum(stopped.active)) - 1
    sphere = Sphere(center=jnp.asarray(stopped.state[last, :3] + [0.5, 0.0, 0.0]), radius=0.1)
    active_positions = stopped.state[stopped.active, :3]
    np.testing.assert_allclose(float(metrics.clearance(stopped, [sphere])),
                               np.min(np.linalg.norm(active_positions - np.asarray(sphere.center), axis=1)) - 0.1,
                               rtol=1e-12)
    target = np.array([140.0, 0.0, 0.0])
    np.testing.assert_allclose(float(metrics.target_error(trajectory, target)),
                               np.linalg.norm(trajectory.state[-1, :3] - target), rtol=1e-14)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_tracking_metrics_collects_the_parts(offset_runs):
    path, _, trajectory = offset_runs["arc130"]
    sphere = Sphere(center=jnp.array([70.0, 0.0, 0.0]), radius=5.0)
    summary = metrics.tracking_metrics(path, trajectory, obstacles=(sphere,), omega_max=OMEGA_MAX)
    e_y, e_z = _lateral_errors(path, trajectory)
    np.testing.assert_allclose(float(summary.max_abs_e_y), np.max(np.abs(e_y)), rtol=1e-14)
    np.testing.assert_allclose(float(summary.max_abs_e_z), np.max(np.abs(e_z)), rtol=1e-14)
    np.testing.assert_allclose(float(summary.rmse), float(metrics.rmse(trajectory)), rtol=1e-14)
    np.testing.assert_allclose(float(summary.clearance), float(metrics.clearance(trajectory, [sphere])), rtol=1e-14)
    end = np.asarray(path.point(path.length))
    np.testing.assert_allclose(float(summary.target_error), np.linalg.norm(trajectory.state[-1, :3] - end), rtol=1e-12)
    assert float(summary.final_depth) == trajectory.state[-1, 0]
    assert int(summary.status) == int(trajectory.status)
    with pytest.raises(ValueError):
        metrics.tracking_metrics(path, _stack([trajectory, trajectory]))


# ----------------------------------------------------------------------------- 9. scenario geometry


def test_obstacle_scenario_geometry():
    sc = scenarios.obstacle()
    path = sc.path
    radius, half = 130.0, 70.0
    angle = math.asin(half / radius)
    assert abs(angle - 0.5686) < 1e-4
    np.testing.assert_allclose(path.point(0.0), [0.0, 0.0, 0.0], atol=1e-14)
    np.testing.assert_allclose(path.point(path.length), [140.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(path.geometry(0.0).tangent, [math.cos(angle), math.sin(angle), 0.0], atol=1e-14)
    np.testing.assert_allclose(float(path.geometry(10.0).curvature), 1 / radius, rtol=1e-12)
    points = np.asarray(path.sample(20_001))
    sagitta = radius - math.sqrt(radius**2 - half**2)
    assert abs(sagitta - 20.5) < 0.05
    np.testing.assert_allclose(points[:, 1].max(), sagitta, rtol=1e-8)
    np.testing.assert_allclose(path.point(path.length / 2), [70.0, sagitta, 0.0], atol=1e-9)
    assert np.all(points[:, 2] == 0) and np.all(np.diff(points[:, 0]) > 0)
    (sphere,) = sc.obstacles
    np.testing.assert_allclose(sphere.center, [70.0, 0.0, 0.0])
    assert float(sphere.radius) == 5.0  # diameter 10 mm
    arc_clearance = np.min(np.linalg.norm(points - np.asarray(sphere.center), axis=1)) - 5.0
    np.testing.assert_allclose(arc_clearance, sagitta - 5.0, rtol=1e-8)
    assert abs(arc_clearance - 15.5) < 0.1
    np.testing.assert_allclose(sc.q0, [0.0, 0.0, 0.0, 0.0, angle], atol=1e-15)
    np.testing.assert_allclose(sc.target, [140.0, 0.0, 0.0])


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_helix_scenario_geometry():
    sc = scenarios.helix()
    path = sc.path
    c, alpha = 1 / 600, 0.1
    radius, torsion = math.sin(alpha) ** 2 / c, c / math.tan(alpha)
    assert abs(radius - 5.98) < 0.01 and abs(torsion - 0.0166) < 1e-4
    np.testing.assert_allclose(float(path.torsion), torsion, rtol=1e-12)
    s = np.linspace(0.0, float(path.length), 4001)
    point = jax.jit(jax.vmap(path.point))  # one program per shape, not op by op
    points = np.asarray(point(jnp.asarray(s)))
    np.testing.assert_allclose(points[0], 0.0, atol=1e-14)
    # the axis is parallel to +x: x grows as cos(alpha) s, the cross-section is a circle of the helix radius
    np.testing.assert_allclose(points[:, 0], math.cos(alpha) * s, atol=1e-9)
    np.testing.assert_allclose(points[-1, 0], 140.0, atol=1e-9)
    yz = points[:, 1:]
    # algebraic circle fit: y^2 + z^2 = 2 a y + 2 b z + c
    design = np.column_stack([2 * yz, np.ones(len(yz))])
    (a, b, k), *_ = np.linalg.lstsq(design, np.sum(yz**2, axis=1), rcond=None)
    fitted_radius = math.sqrt(k + a * a + b * b)
    np.testing.assert_allclose(fitted_radius, radius, rtol=1e-8)
    np.testing.assert_allclose(np.linalg.norm(yz - [a, b], axis=1), radius, rtol=1e-8)
    # curvature and torsion by NumPy finite differences of the points
    h = 1e-2
    u = np.linspace(5.0, float(path.length) - 5.0, 7)
    p = [np.asarray(point(jnp.asarray(u + j * h))) for j in (-2, -1, 0, 1, 2)]
    d1 = (p[3] - p[1]) / (2 * h)
    d2 = (p[3] - 2 * p[2] + p[1]) / h**2
    d3 = (p[4] - 2 * p[3] + 2 * p[1] - p[0]) / (2 * h**3)
    cross = np.cross(d1, d2)
    np.testing.assert_allclose(np.linalg.norm(cross, axis=1) / np.linalg.norm(d1, axis=1) ** 3, c, rtol=1e-5)
    np.testing.assert_allclose(np.sum(cross * d3, axis=1) / np.sum(cross**2, axis=1), torsion, rtol=1e-3)
    # the tangent keeps the angle alpha with the x axis
    tangents = np.asarray(jax.jit(jax.vmap(lambda w: path.geometry(w).tangent))(jnp.asarray(u)))
    np.testing.assert_allclose(tangents[:, 0], math.cos(alpha), atol=1e-12)
    np.testing.assert_allclose(sc.target, points[-1], atol=1e-9)
    assert float(sc.q0[4]) == alpha


def test_straight_line_scenario_has_exactly_zero_curvature():
    sc = scenarios.straight_line()
    for u in (0.0, 1e-3, 17.0, 70.0, 139.9, 140.0):
        geometry = sc.path.geometry(u)
        assert float(geometry.curvature) == 0.0
        assert float(geometry.torsion) == 0.0
        assert np.all(np.asarray(geometry.curvature_vector) == 0.0)
    np.testing.assert_allclose(sc.path.point(sc.path.length), [140.0, 0.0, 0.0], atol=1e-14)
    assert float(sc.q0[4]) == 0.05


def test_scenario_common_settings():
    for name, sc in scenarios.paper_scenarios().items():
        assert sc.name == name
        assert float(sc.kappa) == KAPPA
        np.testing.assert_allclose(float(sc.kappa_hat), 1.1 * KAPPA, rtol=1e-14)
        assert (float(sc.v), float(sc.dt), float(sc.omega_max), float(sc.target_depth)) == (V, DT, OMEGA_MAX, 140.0)
        assert float(sc.q0[3]) == 0.0 and np.all(np.asarray(sc.q0[:3]) == 0)
        assert sc.num_steps == scenarios.required_steps(float(sc.q0[4]), 140.0)
        controller = sc.controller(k1=3.0)
        assert isinstance(controller, FLController) and controller.k1 == 3.0 and controller.k2 == sc.k2
    assert set(scenarios.PAPER_TABLE_I) == {"straight_line", "obstacle", "helix"}
    assert scenarios.PAPER_TABLE_I["obstacle"] == (0.18, 0.108, 0.12)


@pytest.mark.parametrize("theta0, depth", [(0.05, 140.0), (0.5686, 140.0), (0.1, 140.0), (0.3, 60.0)])
def test_required_steps_against_quadrature(theta0, depth):
    def theta(x):
        return np.arcsin(np.sin(theta0) + KAPPA * x)

    length = integrate.quad(lambda x: 1 / np.cos(theta(x)), 0.0, depth, epsabs=1e-12, epsrel=1e-13)[0]
    expected = 1.1 * length / (V * DT)
    steps = scenarios.required_steps(theta0, depth)
    assert isinstance(steps, int)
    assert expected <= steps < expected + 1 + 1e-6
    with pytest.raises(ValueError):
        scenarios.required_steps(1.5, 140.0)  # sin(theta) would exceed 1


def test_perturbed_starts():
    sc = scenarios.helix()
    starts = np.asarray(scenarios.perturbed_starts(sc, jax.random.key(3), 5))
    assert starts.shape == (5, 5)
    np.testing.assert_array_equal(starts[0], sc.q0)
    deviation = np.abs(starts[1:] - np.asarray(sc.q0))
    assert np.all(deviation <= 1e-10) and np.all(deviation > 0)


# ----------------------------------------------------------------------------- 10. paper scenarios


def _to_float32(tree):
    def cast(x):
        if isinstance(x, (bool, int)) and not isinstance(x, float):
            return x
        array = jnp.asarray(x)
        return array.astype(jnp.float32) if jnp.issubdtype(array.dtype, jnp.floating) else x

    return jax.tree.map(cast, tree)


def _scenario_ensemble(sc):
    starts = scenarios.perturbed_starts(sc, jax.random.key(0), 4)
    # Only the rows read here (a smaller program), and each metric as one program rather than op by op.
    trajectories = _np(sc.run(q0=starts, outputs=("state", "omega", "distance", "active")))
    rmse = np.asarray(jax.jit(jax.vmap(metrics.rmse))(trajectories))
    clearance = np.asarray(jax.jit(jax.vmap(lambda tr: metrics.clearance(tr, sc.obstacles)))(trajectories))
    return trajectories, rmse, clearance


@pytest.mark.slow
@pytest.mark.parametrize("name", ["straight_line", "obstacle", "helix"])
def test_paper_scenario_accuracy(name):
    sc = scenarios.paper_scenarios()[name]
    trajectories, rmse, clearance = _scenario_ensemble(sc)
    assert np.all(trajectories.status <= Status.reached_end), trajectories.status
    assert np.all(np.isfinite(trajectories.state))
    table_rmse = scenarios.PAPER_TABLE_I[name][2]
    assert np.median(rmse) <= table_rmse, (rmse, table_rmse)
    final_depth = trajectories.state[:, -1, 0]
    assert np.all(np.abs(final_depth - 140.0) < 0.1), final_depth
    if name == "obstacle":
        assert np.all(clearance > 10.0), clearance


@pytest.mark.slow
@pytest.mark.parametrize("name", ["straight_line", "obstacle", "helix"])
def test_paper_scenario_float32(name):
    """Every member, the unperturbed start (row 0 of perturbed_starts) included, must steer in float32.

    Library bug (at the time of writing): in the plane of symmetry (phi = 0,
    a planar path in that plane, needle on the path) a11 is exactly 0 in
    float32, the guarded command sign(num) * sign(a11) * limit is 0, and the
    needle never rotates (RMSE of 13 mm on the straight line); float64 escapes
    only through round-off in a11 (~1e-20).
    """
    sc = _to_float32(scenarios.paper_scenarios()[name])
    assert sc.q0.dtype == jnp.float32 and sc.path.start.dtype == jnp.float32
    trajectories, rmse, _ = _scenario_ensemble(sc)
    assert trajectories.state.dtype == np.float32
    assert not np.any(np.isnan(trajectories.state)) and not np.any(np.isnan(trajectories.omega))
    assert np.all(trajectories.status <= Status.reached_end), trajectories.status
    assert np.all(rmse < 0.3), rmse


# ----------------------------------------------------------------------------- 11. gradients


def _gradient_setup(lie_derivatives):
    """RMSE of 300 steps (3 mm) from 1 mm off an R = 300 arc, smooth saturation, as a function of (k1, k2, R)."""
    phi0, theta0 = 0.4, 0.3
    rotation = model.rotation_matrix(phi0, theta0)
    q0 = jnp.array([0.0, 0.0, 0.0, phi0, theta0]).at[:3].add(0.6 * rotation[:, 1] + 0.8 * rotation[:, 2])

    def loss(params, checkpoint=False):
        k1, k2, radius = params
        # the path starts 0.5 mm behind the tip: the closest point is interior from the first row
        arc = paths.Arc(start=-0.5 * rotation[:, 0], tangent=rotation[:, 0], bend=rotation[:, 1], radius=radius,
                        length=100.0)
        controller = FLController(k1=k1, k2=k2, kappa_hat=1.1 * KAPPA, saturation="smooth",
                                  lie_derivatives=lie_derivatives)
        # Only the rows the RMSE reads: a smaller program to compile, the same loss.
        trajectory = simulate(arc, q0, controller, kappa=KAPPA, num_steps=300, checkpoint=checkpoint,
                              outputs=("distance", "active"))
        return metrics.rmse(trajectory)

    return loss, jnp.array([25.0, 10.0, 300.0])


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_lie_derivatives_agree_for_a_tip_in_the_normal_plane_of_the_path_start():
    """Autodiff and closed-form a11, a12 agree when the closest point is the path start itself.

    The gradient rollouts below start the path behind the tip to stay clear of
    this case. Library bug (at the time of writing): for a tip exactly in the
    normal plane at u_min the projection's slope is 0 up to round-off, and the
    custom JVP of the projection takes the clamped branch (du/dp = 0) when the
    round-off is positive; the autodiff a12 (a forward motion, which moves the
    closest point) is then wrong (0.999 instead of -0.00068 mm/s here), and
    simulate's first command with it.
    """
    phi0, theta0 = 0.4, 0.3
    rotation = model.rotation_matrix(phi0, theta0)
    q0 = jnp.array([0.0, 0.0, 0.0, phi0, theta0]).at[:3].add(0.6 * rotation[:, 1] + 0.8 * rotation[:, 2])
    for radius in (300.0,):  # (R = 123 happens to round the other way and agrees)
        arc = paths.Arc(start=jnp.zeros(3), tangent=rotation[:, 0], bend=rotation[:, 1], radius=radius, length=100.0)
        u = project(arc, q0[:3])
        assert abs(float(u)) < 1e-12
        forms = [control.chained_form(arc, q0, u, kappa_hat=1.1 * KAPPA, v=V, lie_derivatives=kind)
                 for kind in ("autodiff", "closed_form")]
        np.testing.assert_allclose(float(forms[0].a11), float(forms[1].a11), rtol=1e-9, err_msg=f"R = {radius}")
        np.testing.assert_allclose(float(forms[0].a12), float(forms[1].a12), rtol=1e-9, atol=1e-12,
                                   err_msg=f"R = {radius}")


def _central_difference(loss, params, direction, h):
    return (float(loss(params + h * direction)) - float(loss(params - h * direction))) / (2 * h)


@pytest.mark.slow
def test_gradient_of_rmse_matches_finite_differences():
    """Reverse mode (closed-form a11, a12: the cheaper program to compile) against central differences."""
    loss, params = _gradient_setup("closed_form")
    # One compiled program per checkpoint flag; the differences take its value part (no forward program).
    value_and_grad = jax.jit(jax.value_and_grad(loss), static_argnums=1)
    value, gradient = value_and_grad(params, False)
    gradient = np.asarray(gradient)
    assert np.all(np.isfinite(gradient)) and np.all(gradient != 0)
    for i, h in enumerate((1e-4, 1e-4, 1e-2)):
        central = _central_difference(lambda p: value_and_grad(p, False)[0], params, jnp.zeros(3).at[i].set(1.0), h)
        np.testing.assert_allclose(gradient[i], central, rtol=1e-4)
    checkpointed_value, checkpointed = value_and_grad(params, True)
    np.testing.assert_allclose(np.asarray(checkpointed), gradient, rtol=0, atol=1e-12 * np.max(np.abs(gradient)))
    np.testing.assert_allclose(float(checkpointed_value), float(value), rtol=0, atol=1e-15)


@pytest.mark.slow
def test_forward_derivative_with_autodiff_lie_derivatives():
    """Forward mode through the default (autodiff) a11, a12: derivatives of derivatives of the projection."""
    loss, params = _gradient_setup("autodiff")
    direction = jnp.array([1.0, 0.5, 100.0])
    # One compiled program; the differences take its primal part (no forward program).
    jvp = jax.jit(lambda p: jax.jvp(loss, (p,), (direction,)))
    value, derivative = jvp(params)
    assert np.isfinite(float(value)) and float(derivative) != 0
    central = _central_difference(lambda p: jvp(p)[0], params, direction, 1e-4)
    np.testing.assert_allclose(float(derivative), central, rtol=1e-4)


@pytest.mark.slow
def test_truncated_gradient_is_the_gradient_of_the_last_window():
    """With window W, d(final state)/d(gains) is that of a fresh rollout from the last cut's (fixed) state."""
    line = _x_line()
    q0 = jnp.array([0.0, 0.4, -0.3, 0.2, 0.05])
    num_steps, window = 260, 100

    def controller(gains):
        return FLController(k1=gains[0], k2=gains[1], kappa_hat=1.1 * KAPPA)

    def final(gains, start, steps, theta0_hat, truncate):
        # No rows (only the final state is read): the smallest program.
        trajectory = simulate(line, start, controller(gains), kappa=KAPPA, num_steps=steps, theta0_hat=theta0_hat,
                              truncate_gradient=truncate, outputs=())
        position = trajectory.final_state[:3]
        return position, position  # (output, aux): the values come with the derivatives, no forward program

    gains = jnp.array([0.05, 0.4])
    # Forward mode (two gains): stop_gradient zeroes tangents too, and it compiles faster than reverse.
    truncated, truncated_value = jax.jacfwd(lambda g: final(g, q0, num_steps, q0[4], window), has_aux=True)(gains)
    exact, _ = jax.jacfwd(lambda g: final(g, q0, num_steps, q0[4], 0), has_aux=True)(gains)
    # The reference: a new rollout from the state at step 200, with the controller's theta estimate there.
    # The states come from N_SHORT (> num_steps) steps with every row: a program the status tests already
    # compile; its rows up to num_steps are those of a num_steps rollout.
    cut = 2 * window
    full = simulate(line, q0, controller(gains), kappa=KAPPA, num_steps=N_SHORT)
    assert bool(full.active[num_steps])  # still moving at num_steps: row num_steps is that run's final state
    start = full.state[cut]
    theta_hat = q0[4] + 1.1 * KAPPA * 1.0 * cut * 0.01
    reference, _ = jax.jacfwd(lambda g: final(g, start, num_steps - cut, theta_hat, 0), has_aux=True)(gains)
    np.testing.assert_allclose(truncated, reference, rtol=1e-7, atol=1e-12)
    assert not np.allclose(truncated, exact, rtol=1e-3)
    # Values are untouched.
    np.testing.assert_array_equal(truncated_value, full.state[num_steps, :3])
    with pytest.raises(ValueError, match="truncate_gradient"):
        final(gains, q0, 10, q0[4], -1)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_save_every_keeps_the_same_states_at_the_saved_steps():
    line = _x_line()
    q0 = jnp.array([0.0, 0.4, -0.3, 0.2, 0.05])
    controller = _controller()
    # Only the compared rows: smaller programs (each stride compiles the step three times).
    fields = ("state", "time", "omega", "distance", "u", "s", "active")
    # The reference: every row of N_SHORT steps on a Line, a program the status tests already compile.
    # (As NumPy arrays: the row picks below are then no compiled gathers.)
    full = _np(simulate(line, q0, controller, kappa=KAPPA, num_steps=N_SHORT))
    for save_every in (30, N_SHORT):  # one that divides nothing, and start and end only
        sparse = _np(simulate(line, q0, controller, kappa=KAPPA, num_steps=N_SHORT, save_every=save_every,
                              outputs=fields))
        saved = np.arange(0, N_SHORT + save_every, save_every)
        assert sparse.state.shape[0] == len(saved)
        inside = saved[saved <= N_SHORT]
        for field in fields:
            np.testing.assert_array_equal(getattr(sparse, field)[: len(inside)], getattr(full, field)[inside])
        np.testing.assert_array_equal(sparse.final_state, full.final_state)
        assert int(sparse.status) == int(full.status)
    with pytest.raises(ValueError, match="save_every"):
        simulate(line, q0, controller, kappa=KAPPA, num_steps=5, save_every=0)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_chunked_batch_equals_the_vmapped_one():
    arc, q0, kappa, _, _ = _batch_inputs()
    # 8 members mixed over the chunks, batched as in test_simulate_batch_equals_the_loop: the vmapped run is
    # that test's compiled program (same shapes, same batched arguments), only the chunked one compiles.
    # The default gains (as arrays, per member): the rotation limit binds, so that round-off differences
    # between the two programs would be amplified, not hidden.
    pick = jnp.array([0, 1, 2, 3, 2, 0, 3, 1])
    q0, kappa = q0[pick], kappa[pick]
    controller = _controller(k1=jnp.full(pick.shape, 25.0), k2=jnp.full(pick.shape, 10.0))
    whole = simulate_batch(arc, q0, controller, kappa=kappa, num_steps=N_SHORT)
    chunked = simulate_batch(arc, q0, controller, kappa=kappa, num_steps=N_SHORT, chunk_size=3)  # 3 + 3 + 2
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(chunked)):
        np.testing.assert_allclose(np.asarray(b, float), np.asarray(a, float), rtol=1e-12, atol=1e-14)
    with pytest.raises(ValueError, match="chunk_size"):
        simulate_batch(arc, q0, controller, kappa=kappa, num_steps=5, chunk_size=0)


# ----------------------------------------------------------------------------- 12. validation


def _valid():
    return dict(path=_x_line(), q0=jnp.array([0.0, 0.3, 0.4, 0.0, 0.05]), controller=_controller(), kappa=KAPPA,
                num_steps=10)


def _call(function=simulate, **overrides):
    arguments = _valid()
    arguments.update(overrides)
    path, q0, controller = arguments.pop("path"), arguments.pop("q0"), arguments.pop("controller")
    return function(path, q0, controller, **arguments)


@pytest.mark.parametrize("overrides, field", [
    (dict(path="not a path"), "path"),
    (dict(path=np.zeros((4, 3))), "path"),
    (dict(controller=dict(k1=1.0, k2=1.0, kappa_hat=0.002)), "controller"),
    (dict(controller=_controller(k1=-1.0)), "k1"),
    (dict(controller=_controller(k2=0.0)), "k2"),
    (dict(kappa=0.0), "kappa"),
    (dict(kappa=-0.002), "kappa"),
    (dict(kappa=np.nan), "kappa"),
    (dict(v=0.0), "`v`"),
    (dict(v=-1.0), "`v`"),
    (dict(dt=0.0), "`dt`"),
    (dict(dt=-0.01), "`dt`"),
    (dict(num_steps=0), "num_steps"),
    (dict(num_steps=10.0), "num_steps"),
    (dict(num_steps=True), "num_steps"),
    (dict(q0=jnp.zeros(4)), "(5,)"),
    (dict(q0=jnp.zeros((2, 5))), "(5,)"),
    (dict(q0=jnp.array([0.0, np.nan, 0.0, 0.0, 0.05])), "q0"),
    (dict(position_noise=jnp.zeros((10, 3))), "position_noise"),
    (dict(position_noise=jnp.zeros((11, 2))), "position_noise"),
])
def test_simulate_validation(overrides, field):
    with pytest.raises(ValueError) as info:
        _call(**overrides)
    assert field in str(info.value)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_position_noise_is_what_the_controller_sees(rng):
    noise = 0.01 * rng.standard_normal((11, 3))
    rows = ("state", "state_estimate", "distance", "omega_raw")  # only those read: a smaller program
    trajectory = _np(_call(position_noise=jnp.asarray(noise), outputs=rows))
    # Without noise: the first 11 rows of an N_SHORT-step run (every row), a program the status tests compile.
    clean = _np(_call(num_steps=N_SHORT))
    assert trajectory.state.shape == (11, 5)
    np.testing.assert_allclose(trajectory.state_estimate[:, :3], trajectory.state[:, :3] + noise, rtol=0, atol=1e-14)
    # the recorded distance is the true one: |(y, z)| of the tip on the x axis
    np.testing.assert_allclose(trajectory.distance, np.linalg.norm(trajectory.state[:, 1:3], axis=1), rtol=1e-12)
    np.testing.assert_array_equal(trajectory.state[0], clean.state[0])
    assert not np.allclose(trajectory.omega_raw, clean.omega_raw[:11])


@pytest.mark.parametrize("overrides", [
    dict(kappa=jnp.full((2,), KAPPA)),
    dict(controller=_controller(k1=jnp.array([1.0, 2.0]))),
    dict(v=jnp.ones(4)),
    dict(position_noise=jnp.zeros((2, 11, 3))),
    dict(q0=jnp.zeros(5)),
])
def test_simulate_batch_validation(overrides):
    arguments = dict(q0=jnp.tile(jnp.array([0.0, 0.3, 0.4, 0.0, 0.05]), (3, 1)))
    arguments.update(overrides)
    with pytest.raises(ValueError):
        _call(simulate_batch, **arguments)
