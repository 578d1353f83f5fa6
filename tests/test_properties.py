"""Property-based tests (hypothesis): random valid paths, starts, gains and curvatures.

Every property draws a bounded number of examples (CI profile: derandomized, see
conftest.py). Shapes and step counts are fixed per path kind, so each property
compiles once per kind and the examples only change values.

Bounds (the documented valid ranges): lines of any direction; arcs of radius
60-400 mm; helices of curvature 1/800-1/150 /mm and torsion -0.05-0.05 /mm;
Bezier curves of degree 3 whose control points advance along +x by 20-40 mm
with lateral offsets up to 10 mm; starts within 1 mm of the path's entry;
theta0 in 0.02-0.6 rad; gains k1 in 0.5-200 /mm^2, k2 in 0.5-40 /mm; plant
curvature 0.0015-0.0025 /mm.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jneedle
from jneedle import control, model, paths

NUM_STEPS = 150  # 1.5 mm of insertion
KAPPA = 0.002

finite = dict(allow_nan=False, allow_infinity=False, allow_subnormal=False)


@st.composite
def valid_paths(draw, kind):
    """A path of ``kind`` pointing roughly along +x (the insertion axis)."""
    start = np.array([draw(st.floats(-5, 5, **finite)) for _ in range(3)])
    tangent = np.array([1.0, draw(st.floats(-0.3, 0.3, **finite)), draw(st.floats(-0.3, 0.3, **finite))])
    if kind == "line":
        return paths.Line(start=start, direction=tangent, length=draw(st.floats(20, 150, **finite)))
    # A direction normal to the tangent, at a drawn angle about it.
    first = np.cross(tangent, [0.0, 0.0, 1.0])
    first /= np.linalg.norm(first)
    second = np.cross(tangent / np.linalg.norm(tangent), first)
    angle = draw(st.floats(-math.pi, math.pi, **finite))
    side = math.cos(angle) * first + math.sin(angle) * second
    if kind == "arc":
        return paths.Arc(start=start, tangent=tangent, bend=side, radius=draw(st.floats(60, 400, **finite)),
                         length=draw(st.floats(20, 100, **finite)))
    if kind == "helix":
        return paths.Helix(start=start, tangent=tangent, normal=side,
                           curvature=1 / draw(st.floats(150, 800, **finite)),
                           torsion=draw(st.floats(-0.05, 0.05, **finite)), length=draw(st.floats(20, 120, **finite)))
    points = [start]
    for _ in range(3):
        step = np.array([draw(st.floats(20, 40, **finite)), draw(st.floats(-10, 10, **finite)),
                         draw(st.floats(-10, 10, **finite))])
        points.append(points[-1] + step)
    return paths.Bezier(np.array(points))


# Jitted: one program per path kind for every example (eagerly, one per operation).
_entry = jax.jit(lambda path: path.point(path.domain[0]))


@st.composite
def setups(draw, kind):
    """(path, q0, controller, kappa): a start near the entry, heading roughly along the path."""
    path = draw(valid_paths(kind)).check()
    entry = np.asarray(_entry(path))
    offset = np.array([0.0, draw(st.floats(-1, 1, **finite)), draw(st.floats(-1, 1, **finite))])
    q0 = np.concatenate([entry + offset, [draw(st.floats(-math.pi, math.pi, **finite)),
                                          draw(st.floats(0.02, 0.6, **finite))]])
    controller = control.FLController(k1=draw(st.floats(0.5, 200, **finite)), k2=draw(st.floats(0.5, 40, **finite)),
                                      kappa_hat=draw(st.floats(0.0015, 0.0025, **finite)))
    return path, jnp.asarray(q0), controller, draw(st.floats(0.0015, 0.0025, **finite))


KINDS = ["line", "arc", "helix", "bezier"]


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=12, deadline=None)
@given(data=st.data())
def test_random_setups_give_finite_trajectories_with_the_invariant(kind, data):
    path, q0, controller, kappa = data.draw(setups(kind))
    # Only the rows checked below (a smaller program than every field).
    trajectory = jneedle.simulate(path, q0, controller, kappa=kappa, num_steps=NUM_STEPS,
                                  outputs=("state", "omega", "u", "distance", "z2", "z3", "a11", "a12", "active"))
    status = jneedle.Status(int(trajectory.status))
    assert status != jneedle.Status.nonfinite
    active = np.asarray(trajectory.active)
    for name in ("state", "omega", "u", "distance", "z2", "z3", "a11", "a12"):
        assert np.all(np.isfinite(np.asarray(getattr(trajectory, name))[active])), name
    assert np.all(np.abs(np.asarray(trajectory.omega)) <= float(controller.omega_max) + 1e-12)
    # sin(theta) - kappa x is constant along every trajectory (docs/equations.md sec. 2).
    states = np.asarray(trajectory.state)
    invariant = np.sin(states[:, 4]) - kappa * states[:, 0]
    np.testing.assert_allclose(invariant, invariant[0], rtol=0, atol=1e-9)


def _final_distance(path, q0, kappa, gains):
    controller = control.FLController(k1=gains[0], k2=gains[1], kappa_hat=1.1 * KAPPA, saturation="smooth",
                                      damping=0.01)
    # The z2 rows and the final state (always returned; the last state row): a smaller program than state rows.
    trajectory = jneedle.simulate(path, q0, controller, kappa=kappa, num_steps=60, truncate_gradient=30,
                                  outputs=("z2",))
    return jnp.sum(trajectory.z2) + jnp.sum(trajectory.final_state[:3])


_final_distance_grad = jax.jit(jax.grad(_final_distance, argnums=(0, 1, 3)))


# Lines are covered by the finite-difference gradient tests (test_tuning.py, test_simulate.py).
@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
@pytest.mark.parametrize("kind", ["arc", "helix", "bezier"])
@settings(max_examples=4, deadline=None)
@given(data=st.data())
def test_random_setups_give_finite_gradients(kind, data):
    """Gradients with respect to the path's leaves, the start and the gains."""
    path, q0, controller, kappa = data.draw(setups(kind))
    gains = jnp.array([controller.k1, controller.k2])
    grads = _final_distance_grad(path, q0, kappa, gains)
    for leaf in jax.tree.leaves(grads):
        assert np.all(np.isfinite(np.asarray(leaf)))


_rotation_matrix = jax.jit(model.rotation_matrix)  # one program for every example, not one per operation


@settings(max_examples=30, deadline=None)
@given(phi=st.floats(-1e6, 1e6, **finite), theta=st.floats(-1e6, 1e6, **finite))
def test_rotation_matrices_are_orthonormal(phi, theta):
    rotation = np.asarray(_rotation_matrix(phi, theta))
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rotation), 1.0, rtol=0, atol=1e-9)


# Jitted: eagerly, each example's scan (its kappa and v baked in as constants) would compile anew.
_rollout_open_loop = jax.jit(model.rollout_open_loop)
_rotation_matrices = jax.jit(jax.vmap(model.rotation_matrix))


@settings(max_examples=15, deadline=None)
@given(q=st.lists(st.floats(-50, 50, **finite), min_size=5, max_size=5),
       omegas=st.lists(st.floats(-10, 10, **finite), min_size=50, max_size=50),
       kappa=st.floats(0.0, 0.05, **finite), v=st.floats(0.1, 5, **finite))
def test_open_loop_keeps_the_invariant_and_orthonormal_frames(q, omegas, kappa, v):
    states = np.asarray(_rollout_open_loop(jnp.asarray(q), v, jnp.asarray(omegas), kappa, 0.05))
    invariant = np.sin(states[:, 4]) - kappa * states[:, 0]
    np.testing.assert_allclose(invariant, invariant[0], rtol=0, atol=1e-9)
    rotations = np.asarray(_rotation_matrices(states[:, 3], states[:, 4]))
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", rotations, rotations), np.broadcast_to(np.eye(3), rotations.shape),
                               rtol=0, atol=1e-9)


def _chained_and_grads(path, q, u, controller):
    """(command, d omega / d(q, k1)) with each saturation: one program, cheaper than one per (static) choice."""
    def one(controller):
        def omega(q, k1):
            return control.fl_omega(path, q, u, dataclasses.replace(controller, k1=k1), 1.0).omega

        command = control.fl_omega(path, q, u, controller, 1.0)
        grads = jax.grad(omega, argnums=(0, 1))(q, controller.k1)
        return command, grads

    return [one(dataclasses.replace(controller, saturation=saturation)) for saturation in ("hard", "smooth")]


_chained_and_grads_jit = jax.jit(_chained_and_grads)
_point_and_tangent = jax.jit(lambda path, u: (path.point(u), path.geometry(u).tangent))  # one program per kind


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
@pytest.mark.parametrize("kind", ["line", "bezier_collinear", "arc"])
@settings(max_examples=10, deadline=None)
@given(data=st.data())
def test_singular_states_stay_finite(kind, data):
    """On the path (d = 0), theta -> 0, straight segments, a collinear Bezier (zero curvature), saturation."""
    if kind == "bezier_collinear":
        direction = np.array([1.0, data.draw(st.floats(-0.3, 0.3, **finite)), 0.0])
        spacing = np.cumsum([0.0] + [data.draw(st.floats(5, 40, **finite)) for _ in range(3)])
        path = paths.Bezier(spacing[:, None] * direction)
    else:
        path = data.draw(valid_paths(kind))
    u_min, u_max = (float(x) for x in path.domain)
    u = u_min + data.draw(st.floats(0.1, 0.9, **finite)) * (u_max - u_min)
    on_path, tangent = (np.asarray(x) for x in _point_and_tangent(path, u))
    offset = data.draw(st.sampled_from([0.0, 1e-12, 1e-6, 0.5]))
    theta = data.draw(st.sampled_from([0.0, 1e-12, 1e-6, 0.3]))
    phi = data.draw(st.floats(-math.pi, math.pi, **finite))
    normal = np.cross(tangent, [0.0, 0.0, 1.0])
    q = jnp.asarray(np.concatenate([on_path + offset * normal / np.linalg.norm(normal), [phi, theta]]))
    # Both saturations at every example.
    controller = control.FLController(k1=100.0, k2=20.0, kappa_hat=0.0022,
                                      damping=data.draw(st.sampled_from([0.0, 0.01])))
    for command, grads in _chained_and_grads_jit(path, q, jnp.asarray(u), controller):
        for value in jax.tree.leaves((command, grads)):
            assert np.all(np.isfinite(np.asarray(value)))
        assert abs(float(command.omega)) <= 10.0


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_a_member_does_not_depend_on_the_rest_of_its_batch():
    """Same numbers whatever its position and companions; alone, the same to round-off (see README)."""
    scenario = jneedle.scenarios.helix()
    rng = np.random.default_rng(0)
    # Inputs built, permuted and sliced in NumPy (eager JAX indexing compiles a program per shape).
    q0 = np.tile(np.asarray(scenario.q0), (100, 1))
    q0[:, 1:3] += rng.uniform(-0.1, 0.1, (100, 2))
    kappa = rng.uniform(0.0018, 0.0022, 100)
    companion_q0, companion_kappa = q0 + np.r_[0.0, np.full(99, 0.05)][:, None], kappa.copy()
    companion_kappa[1:] = 0.002
    # The paper's gains: the saturated loop is chaotic, so any difference of
    # arithmetic would show; soft gains: smooth, so round-off stays round-off.
    for gains in ((25.0, 10.0), (0.04, 0.4)):
        controller = jneedle.FLController(*gains, kappa_hat=0.0022)
        # The rows compared below (status is always there): a smaller program than every field.
        run = lambda q, k: jax.tree.map(np.asarray, jneedle.simulate_batch(
            scenario.path, q, controller, kappa=k, num_steps=200, outputs=("state", "omega", "u", "distance")))
        batch = run(q0, kappa)
        permutation = rng.permutation(100)
        shuffled = run(q0[permutation], kappa[permutation])
        companions = run(companion_q0, companion_kappa)
        for name in ("state", "omega", "u", "distance", "status"):
            np.testing.assert_array_equal(np.asarray(getattr(shuffled, name))[np.argsort(permutation)],
                                          getattr(batch, name), err_msg=name)
            np.testing.assert_array_equal(getattr(companions, name)[0], getattr(batch, name)[0], err_msg=name)
        if gains == (0.04, 0.4):
            alone = jneedle.simulate(scenario.path, q0[37], controller, kappa=kappa[37], num_steps=200,
                                     outputs=("state",))
            np.testing.assert_allclose(alone.state, batch.state[37], rtol=0, atol=1e-12)
            assert int(alone.status) == int(batch.status[37])
