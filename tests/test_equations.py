"""Every formula of docs/equations.md, tested section by section (test names start with ``test_secN_``).

The references never share the library's algebra:

* central finite differences (Richardson-extrapolated, float64) of the real
  motion: the exact zero-order-hold step taken forward and backward by a small
  ``h`` from random states near random paths, with the closest point
  recomputed each time;
* closed forms written out here in NumPy (the tip frame, the exact step, the
  helix, the Lie brackets, the paper's printed equations);
* ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-12) for the ODEs;
* brute-force projection on dense samples of the path.

Random states come from seeded NumPy generators. The jitted helpers are built
once per path type and shared by the tests (few compilations).
"""

from __future__ import annotations

import functools
import math
import pathlib
import re
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jneedle import closed_loop, control, frenet, model, paths
from _reference import rx, ry, rz, fast_jit  # noqa: E402


DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "equations.md"

V = 1.3  # insertion speed (mm/s)
KAPPA = 0.004  # plant curvature (1/mm)
KAPPA_HAT = 0.0046  # controller's estimate (1/mm)
K1, K2 = 0.05, 0.5  # gains (1/mm^2, 1/mm)
H = 1e-3  # finite-difference step (s, or rad for phi)

# --------------------------------------------------------------------------------------
# Paths (a general Bezier, a helix, an arc, a tilted line) and random states
# --------------------------------------------------------------------------------------

_TILT = np.array([math.cos(0.5), math.sin(0.5) * math.cos(0.3), math.sin(0.5) * math.sin(0.3)])
_BEZIER_POINTS = [[0.0, 0.0, 0.0], [40.0, 8.0, 2.0], [80.0, -6.0, 18.0], [140.0, 10.0, -4.0]]
_HELIX_ANGLE, _HELIX_CURVATURE = 0.5, 1 / 60


def _make(name):
    if name == "bezier":
        return paths.Bezier(control_points=_BEZIER_POINTS)
    if name == "helix":
        return paths.Helix.from_axis(start=[0.0, 0.0, 0.0], axis=[1.0, 0.0, 0.0], side=[0.0, 1.0, 0.0],
                                     tangent_angle=_HELIX_ANGLE, curvature=_HELIX_CURVATURE, length=100.0)
    if name == "arc":
        return paths.Arc(start=[0.0, 0.0, 0.0], tangent=[math.cos(0.57), math.sin(0.57), 0.0],
                         bend=[0.0, -1.0, 0.3], radius=130.0, length=140.0)
    if name == "line":
        return paths.Line(start=[1.0, -2.0, 0.5], direction=list(_TILT), length=140.0)
    raise KeyError(name)


PATH_NAMES = ["bezier", "helix", "arc", "line"]
LINE_X = paths.Line(start=[0.0, 0.0, 0.0], direction=[1.0, 0.0, 0.0], length=140.0)


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _heading(phi, theta):
    """e = Rx(phi) Rz(theta) e1, written out (section 1)."""
    return np.array([math.cos(theta), math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi)])




def _tangent_fd(path, u):
    """Unit tangent by a central difference of ``path.point`` (not the library's tangent)."""
    lo, hi = (float(x) for x in path.domain)
    du = 1e-6 * (hi - lo)
    return _unit(np.asarray(path.point(u + du)) - np.asarray(path.point(u - du)))


@functools.lru_cache(maxsize=None)
def _states(name, num=8, seed=0):
    """Tips 0.3-3 mm off interior points of the path, headings within 0.5 rad of its tangent."""
    path = _make(name)
    rng = np.random.default_rng(1000 * seed + PATH_NAMES.index(name) + 7)
    lo, hi = (float(x) for x in path.domain)
    states = []
    while len(states) < num:
        u = lo + (hi - lo) * rng.uniform(0.25, 0.75)
        t = _tangent_fd(path, u)
        w = rng.normal(size=3)
        offset = _unit(w - np.dot(w, t) * t)
        p = np.asarray(path.point(u)) + rng.uniform(0.3, 3.0) * offset
        theta_t, phi_t = math.acos(t[0]), math.atan2(t[2], t[1])
        theta = theta_t + rng.uniform(-0.35, 0.35)
        phi = phi_t + rng.uniform(-0.6, 0.6)
        if 0.05 < theta < 1.3 and np.dot(_heading(phi, theta), t) > math.cos(0.5):
            states.append(np.concatenate([p, [phi, theta]]))
    return np.asarray(states)


# --------------------------------------------------------------------------------------
# The probe: everything at a state, and its finite-difference rates
# --------------------------------------------------------------------------------------

_ANGLES = ("phi_e", "psi_e", "theta_e")


def _at(path, q, u0, v, kappa_hat):
    """Path errors, frame, geometry and chained form at ``q`` (closest point recomputed from ``u0``)."""
    err = frenet.path_errors(path, q, u0, newton_steps=6)
    f = frenet.frame(path, err.u)
    g = path.geometry(err.u)
    ch = control.chained_form(path, q, err.u, kappa_hat=kappa_hat, v=v)
    return dict(point=f.point, t=f.tangent, n=f.normal, b=f.binormal, u=err.u, s=err.s, dn=err.dn, db=err.db,
                distance=err.distance, phi_e=err.phi_e, psi_e=err.psi_e, theta_e=err.theta_e,
                c=f.curvature, tau=f.torsion, c_s=g.dcurvature_ds,
                z1=ch.z1, z2=ch.z2, z3=ch.z3, u1=ch.u1, a11=ch.a11, a12=ch.a12, tube=ch.tube,
                alignment=ch.alignment, along=ch.along)


def _richardson(x, h, key):
    """d/dh at 0 from values at (+h, -h, +2h, -2h) (axis 1): (4 D(h) - D(2h)) / 3, angles unwrapped."""
    def diff(a, b):
        d = a - b
        return np.remainder(d + np.pi, 2 * np.pi) - np.pi if key in _ANGLES else d

    return (4 * diff(x[:, 0], x[:, 1]) / (2 * h) - diff(x[:, 2], x[:, 3]) / (4 * h)) / 3


# The moves whose rates the probe measures, after d/dphi: along step(q, v, omegas[j], kappas[j], h).
_MOVES = ("motion", "g1", "fl", "fl_printed")
_UNIT_STEPS = np.array([1.0, -1.0, 2.0, -2.0])


def _steps(omegas):
    """Finite-difference steps (s): smaller for a faster rotation, so that omega h stays small."""
    return H / (1 + abs(omegas))


def _probe_one(path, q, omegas, kappas, v):
    """All values at q and at 20 perturbed states: phi + (1, -1, 2, -2) H, and
    ``step(q, v, omegas[j], kappas[j], (1, -1, 2, -2) h_j)`` for each move j (one vmapped evaluation)."""
    u0 = frenet.project(path, q[:3], newton_steps=10)
    unit = jnp.asarray(_UNIT_STEPS)
    e_phi = jnp.zeros(5).at[3].set(1.0)
    steps = _steps(omegas)
    stepped = jax.vmap(lambda w, k, h: jax.vmap(lambda x: model.step(q, v, w, k, x * h))(unit))(omegas, kappas, steps)
    perturbed = jnp.concatenate([q[None], q + H * unit[:, None] * e_phi, stepped.reshape(-1, 5)])
    return jax.vmap(lambda qq: _at(path, qq, u0, v, KAPPA_HAT))(perturbed)


_probe_batch = fast_jit(jax.vmap(_probe_one, in_axes=(None, 0, 0, None, None)))


def _probe_rates(values, omegas):
    center = {key: x[:, 0] for key, x in values.items()}
    scalars = {key: x for key, x in values.items() if x.ndim == 2}  # (states, 21): no frame vectors
    rates = {"phi": {key: _richardson(x[:, 1:5], H, key) for key, x in scalars.items()}}
    for j, move in enumerate(_MOVES):
        h = _steps(omegas[:, j])
        rates[move] = {key: _richardson(x[:, 5 + 4 * j: 9 + 4 * j], h, key) for key, x in scalars.items()}
    return center, rates


_PROBE_KAPPAS = np.array([KAPPA, KAPPA_HAT, KAPPA_HAT, KAPPA_HAT])


@functools.lru_cache(maxsize=None)
def _probe(name, v=V):
    """The probe at the random states of a path: the real motion with a random omega and the plant's kappa,
    the flow of g1 (omega = 0, kappa_hat), and the closed loop (kappa_hat) with the corrected eq. (17)
    ``omega = (u2 - a12)/a11`` and with the printed ``(u1 - a12)/a11``. Called twice (same compilation):
    the second call uses the omegas computed from the first call's chained form."""
    path, states = _make(name), _states(name)
    num = len(states)
    rng = np.random.default_rng(99 + PATH_NAMES.index(name))
    omegas = np.column_stack([rng.uniform(-4.0, 4.0, num), np.zeros((num, 3))])

    def run():
        values = jax.tree.map(np.asarray, _probe_batch(path, jnp.asarray(states), jnp.asarray(omegas),
                                                       jnp.asarray(_PROBE_KAPPAS), v))
        return _probe_rates(values, omegas)

    center, _ = run()
    u2 = -center["u1"] * K1 * center["z2"] - np.abs(center["u1"]) * K2 * center["z3"]
    omegas[:, 2] = (u2 - center["a12"]) / center["a11"]
    omegas[:, 3] = (center["u1"] - center["a12"]) / center["a11"]
    center, rates = run()
    out = dict(center=center, rates=rates, omega=omegas[:, 0], omega_fl=omegas[:, 2], omega_printed=omegas[:, 3],
               u2=u2)
    return states, out


def _assert_close(actual, expected, rtol, atol, what):
    actual, expected = np.asarray(actual), np.asarray(expected)
    np.testing.assert_allclose(actual, expected, rtol=rtol, atol=atol, err_msg=what)


def _miss(actual, expected):
    """Largest |actual - expected| relative to the size of expected."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    return float(np.max(np.abs(actual - expected)) / np.max(np.abs(expected)))


# --------------------------------------------------------------------------------------
# 1. The reduced model and its exact step
# --------------------------------------------------------------------------------------


def _step_closed_form(q, v, w, kappa, h):
    """The exact step of section 1, written out in NumPy."""
    x, y, z, phi, theta = q
    a = kappa * v

    def sinc(x):
        return 1.0 if x == 0 else math.sin(x) / x

    mp, mm = theta + phi + (a + w) * h / 2, theta - phi + (a - w) * h / 2
    sp, sm = sinc((a + w) * h / 2), sinc((a - w) * h / 2)
    return np.array([
        x + v * h * math.cos(theta + a * h / 2) * sinc(a * h / 2),
        y + v * h / 2 * (math.sin(mp) * sp + math.sin(mm) * sm),
        z + v * h / 2 * (math.cos(mm) * sm - math.cos(mp) * sp),
        phi + w * h,
        theta + a * h,
    ])


def _rhs_numpy(v, omega_of_t, kappa):
    """Eq. (6) written out; ``omega_of_t`` a function of time."""
    def rhs(t, q):
        phi, theta = q[3], q[4]
        return [v * math.cos(theta), v * math.sin(theta) * math.cos(phi), v * math.sin(theta) * math.sin(phi),
                omega_of_t(t), kappa * v]
    return rhs


_dynamics_batch = fast_jit(jax.vmap(model.dynamics))
_step_batch = fast_jit(jax.vmap(model.step))
_rotation_batch = fast_jit(jax.vmap(model.rotation_matrix))


def _random_model_inputs(rng, num):
    qs = np.column_stack([rng.uniform(-50, 50, (num, 3)), rng.uniform(-math.pi, math.pi, num),
                          rng.uniform(0.05, 1.4, num)])
    return qs, rng.uniform(-2.0, 2.0, num), rng.uniform(-10.0, 10.0, num), rng.uniform(-0.02, 0.02, num)


def test_sec1_tip_frame_and_kinematics_match_the_closed_forms():
    """Section 1: R_N = Rx(phi) Rz(theta) (eq. 2), e, e_th, e_ph, and q' = g1 v + g2 omega (eq. 6)."""
    rng = np.random.default_rng(1)
    qs, vs, omegas, kappas = _random_model_inputs(rng, 16)
    rotations = np.asarray(_rotation_batch(jnp.asarray(qs[:, 3]), jnp.asarray(qs[:, 4])))
    rates = np.asarray(_dynamics_batch(jnp.asarray(qs), jnp.asarray(vs), jnp.asarray(omegas), jnp.asarray(kappas)))
    for q, v, w, kappa, rotation, rate in zip(qs, vs, omegas, kappas, rotations, rates):
        phi, theta = q[3], q[4]
        st, ct, sp, cp = math.sin(theta), math.cos(theta), math.sin(phi), math.cos(phi)
        printed_eq2 = np.array([[ct, -st, 0.0], [cp * st, cp * ct, -sp], [sp * st, sp * ct, cp]])
        np.testing.assert_allclose(rotation, printed_eq2, atol=1e-15)
        np.testing.assert_allclose(rotation, rx(phi) @ rz(theta), atol=1e-15)
        # e_th = de/dtheta = R_N e2 and e_ph = de/dphi = sin(theta) R_N e3 (central differences)
        e_th = (_heading(phi, theta + 1e-6) - _heading(phi, theta - 1e-6)) / 2e-6
        e_ph = (_heading(phi + 1e-6, theta) - _heading(phi - 1e-6, theta)) / 2e-6
        np.testing.assert_allclose(rotation[:, 1], e_th, atol=1e-9)
        np.testing.assert_allclose(st * rotation[:, 2], e_ph, atol=1e-9)
        g1 = np.array([ct, st * cp, st * sp, 0.0, kappa])
        g2 = np.array([0.0, 0.0, 0.0, 1.0, 0.0])
        np.testing.assert_allclose(rate, g1 * v + g2 * w, rtol=1e-15, atol=1e-15)


def test_sec1_body_angular_velocity_matches_finite_differences_of_the_rotation():
    """Section 1: R_N^T dR_N/dt = [W_N]x with W_N = (omega cos th, -omega sin th, kappa v)."""
    rng = np.random.default_rng(2)
    qs, vs, omegas, kappas = _random_model_inputs(rng, 8)
    h = 1e-5
    for q, v, w, kappa in zip(qs, vs, omegas, kappas):
        def rotation(t):
            return rx(q[3] + w * t) @ rz(q[4] + kappa * v * t)  # phi, theta of eq. (6) at time t

        skew = rotation(0.0).T @ (rotation(h) - rotation(-h)) / (2 * h)
        measured = np.array([skew[2, 1], skew[0, 2], skew[1, 0]])
        np.testing.assert_allclose(skew, -skew.T, atol=1e-9)
        expected = [w * math.cos(q[4]), -w * math.sin(q[4]), kappa * v]
        np.testing.assert_allclose(measured, expected, atol=1e-8)


def test_sec1_exact_step_matches_the_closed_form_and_solve_ivp():
    """Section 1: the zero-order-hold step is the closed form and the exact flow of eq. (6), for any dt."""
    rng = np.random.default_rng(3)
    qs, vs, omegas, kappas = _random_model_inputs(rng, 8)
    dts = np.array([0.01, 0.5, 2.0, -1.0, 3.7, 1e-7, -0.2, 1.0])
    omegas[-1] = kappas[-1] * vs[-1]  # a - w = 0: sinc(0)
    omegas[-2] = 0.0  # no rotation
    kappas[-3] = 0.0  # a straight needle (a = 0)
    stepped = np.asarray(_step_batch(*(jnp.asarray(x) for x in (qs, vs, omegas, kappas, dts))))
    for q, v, w, kappa, dt, lib in zip(qs, vs, omegas, kappas, dts, stepped):
        np.testing.assert_allclose(lib, _step_closed_form(q, v, w, kappa, dt), rtol=1e-13, atol=1e-13)
        sol = solve_ivp(_rhs_numpy(v, lambda t, w=w: w, kappa), (0.0, dt), q, method="DOP853", rtol=1e-12,
                        atol=1e-12)
        np.testing.assert_allclose(lib, sol.y[:, -1], rtol=1e-10, atol=1e-10)


def test_sec1_kinematics_match_finite_differences_of_the_exact_step():
    """Section 1: d/dh step(q, h) = q'(step(q, h)), and steps compose: step(step(q, h1), h2) = step(q, h1 + h2)."""
    rng = np.random.default_rng(4)
    qs, vs, omegas, kappas = _random_model_inputs(rng, 8)
    h1, h2, eps = 0.7, -0.3, 1e-4

    def batch_step(q, dt):
        return np.asarray(_step_batch(jnp.asarray(q), jnp.asarray(vs), jnp.asarray(omegas), jnp.asarray(kappas),
                                      jnp.full(len(vs), dt)))

    mid = batch_step(qs, h1)
    fd = (batch_step(qs, h1 + eps) - batch_step(qs, h1 - eps)) / (2 * eps)
    rate = np.asarray(_dynamics_batch(jnp.asarray(mid), jnp.asarray(vs), jnp.asarray(omegas), jnp.asarray(kappas)))
    np.testing.assert_allclose(fd, rate, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(batch_step(mid, h2), batch_step(qs, h1 + h2), rtol=1e-13, atol=1e-12)


# --------------------------------------------------------------------------------------
# 2. The invariant sin(theta) - kappa x
# --------------------------------------------------------------------------------------


def test_sec2_invariant_is_conserved_by_solve_ivp_and_by_the_exact_step():
    """Section 2: sin(theta) - kappa x is constant, theta(x) = asin(sin theta0 + kappa (x - x0))."""
    q0 = np.array([3.0, -1.0, 2.0, 0.4, 0.3])
    kappa, v = 0.01, 1.5

    def omega_of_t(t):
        return 4.0 * math.sin(2.0 * t) + 9.0 * math.cos(7.0 * t)

    sol = solve_ivp(_rhs_numpy(v, omega_of_t, kappa), (0.0, 20.0), q0, method="DOP853", rtol=1e-12, atol=1e-12,
                    dense_output=True)
    ts = np.linspace(0.0, 20.0, 41)
    x, phi, theta = sol.sol(ts)[[0, 3, 4]]
    invariant = np.sin(theta) - kappa * x
    np.testing.assert_allclose(invariant, invariant[0], atol=1e-11)
    np.testing.assert_allclose(theta, np.arcsin(math.sin(q0[4]) + kappa * (x - q0[0])), atol=1e-10)
    assert np.ptp(phi) > 1.0 and np.ptp(x) > 20.0  # the rotation and the motion were not trivial
    # The exact step keeps it to round-off over a long rollout with random rotations.
    omegas = np.random.default_rng(5).uniform(-10.0, 10.0, 2000)
    states = np.asarray(model.rollout_open_loop(jnp.asarray(q0), v, jnp.asarray(omegas), kappa, 0.05))
    invariant = np.sin(states[:, 4]) - kappa * states[:, 0]
    np.testing.assert_allclose(invariant, invariant[0], atol=1e-12)


def _g1(q, kappa):
    return np.array([math.cos(q[4]), math.sin(q[4]) * math.cos(q[3]), math.sin(q[4]) * math.sin(q[3]), 0.0, kappa])


def _g2(q):
    return np.array([0.0, 0.0, 0.0, 1.0, 0.0])


def _bracket(f, g, eps=1e-5):
    """Lie bracket [f, g] = Dg f - Df g, with central-difference Jacobians."""
    def jac(field, q):
        return np.column_stack([(field(q + eps * e) - field(q - eps * e)) / (2 * eps) for e in np.eye(5)])

    return lambda q: jac(g, q) @ f(q) - jac(f, q) @ g(q)


def test_sec2_sec7_eq7_accessibility_rank_is_4_not_5():
    """Sections 2 and 7: the brackets of eq. (7) span 4 dimensions (the paper prints 5); dI annihilates them."""
    rng = np.random.default_rng(6)
    kappa = 0.02
    g1 = functools.partial(_g1, kappa=kappa)
    g12 = _bracket(g1, _g2, 1e-4)
    g112, g212 = _bracket(g1, g12, 1e-4), _bracket(_g2, g12, 1e-4)
    for _ in range(6):
        q = np.concatenate([rng.uniform(-30, 30, 3), [rng.uniform(-math.pi, math.pi), rng.uniform(0.2, 1.4)]])
        sp, cp, st, ct = math.sin(q[3]), math.cos(q[3]), math.sin(q[4]), math.cos(q[4])
        np.testing.assert_allclose(g12(q), st * np.array([0, sp, -cp, 0, 0]), atol=1e-9)
        np.testing.assert_allclose(g212(q), st * np.array([0, cp, sp, 0, 0]), atol=1e-7)
        np.testing.assert_allclose(g112(q), kappa * ct * np.array([0, sp, -cp, 0, 0]), atol=1e-7)
        span = np.column_stack([g1(q), _g2(q), g12(q), g112(q), g212(q)])
        singular = np.linalg.svd(span, compute_uv=False)
        assert singular[3] > 0.05 and singular[4] < 1e-6, singular  # rank 4
        d_invariant = np.array([-kappa, 0.0, 0.0, 0.0, ct])  # gradient of I = sin(theta) - kappa x
        np.testing.assert_allclose(d_invariant @ span, 0.0, atol=1e-7)


# --------------------------------------------------------------------------------------
# 3. Path geometry, frame and projection
# --------------------------------------------------------------------------------------

_geometry_and_frame = fast_jit(jax.vmap(lambda path, u: (path.geometry(u), frenet.frame(path, u)), in_axes=(None, 0)))
_arc_length_batch = fast_jit(jax.vmap(lambda path, u: path.arc_length(u), in_axes=(None, 0)))
_point_batch = fast_jit(jax.vmap(lambda path, u: path.point(u), in_axes=(None, 0)))


def test_sec3_bezier_geometry_and_frenet_serret_match_finite_differences():
    """Section 3: t, c, K = dt/ds, K_s, c_s, tau and the Frenet-Serret formulas, by finite differences in s."""
    path = _make("bezier")
    us = np.linspace(0.15, 0.85, 8)
    du = 1e-5
    grid = np.concatenate([us, us + du, us - du])
    geo, fr = jax.tree.map(np.asarray, _geometry_and_frame(path, jnp.asarray(grid)))
    n = len(us)
    ds = geo.speed[:n] * 2 * du  # arc length between u - du and u + du, to O(du^3)

    def d_ds(x):
        return (x[n:2 * n] - x[2 * n:]) / ds[:, None] if x.ndim == 2 else (x[n:2 * n] - x[2 * n:]) / ds

    points = np.asarray(_point_batch(path, jnp.asarray(grid)))
    np.testing.assert_allclose(geo.point, points)
    np.testing.assert_allclose(geo.tangent[:n], d_ds(points), atol=1e-8)
    np.testing.assert_allclose(geo.curvature_vector[:n], d_ds(geo.tangent), atol=1e-9)
    np.testing.assert_allclose(geo.dcurvature_vector_ds[:n], d_ds(geo.curvature_vector), atol=1e-9)
    np.testing.assert_allclose(geo.dcurvature_ds[:n], d_ds(geo.curvature), atol=1e-9)
    np.testing.assert_allclose(geo.curvature, np.linalg.norm(geo.curvature_vector, axis=1), rtol=1e-12)
    c, tau = fr.curvature[:n, None], fr.torsion[:n, None]
    t, nn, b = fr.tangent[:n], fr.normal[:n], fr.binormal[:n]
    np.testing.assert_allclose(d_ds(fr.tangent), c * nn, atol=1e-9)
    np.testing.assert_allclose(d_ds(fr.normal), -c * t + tau * b, atol=1e-9)
    np.testing.assert_allclose(d_ds(fr.binormal), -tau * nn, atol=1e-9)
    assert np.all(np.abs(fr.torsion[:n]) > 1e-4)  # a genuinely twisted curve
    # Arc length by quadrature against a dense polyline (error ~ L / N^2).
    dense = np.asarray(_point_batch(path, jnp.linspace(0.0, 1.0, 200_001)))
    cumulative = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    lengths = np.asarray(_arc_length_batch(path, jnp.asarray(us)))
    np.testing.assert_allclose(lengths, np.interp(us, np.linspace(0.0, 1.0, 200_001), cumulative), rtol=1e-8)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_sec3_helix_arc_and_line_geometry_closed_forms():
    """Section 3: helix c, tau = c cot(alpha), radius sin(alpha)^2 / c; arc c = 1/R, tau = 0; line all 0."""
    c, alpha = _HELIX_CURVATURE, _HELIX_ANGLE
    helix = _probe("helix")[1]["center"]
    np.testing.assert_allclose(helix["c"], c, rtol=1e-12)
    np.testing.assert_allclose(helix["tau"], c / math.tan(alpha), rtol=1e-10)
    # Helix.from_axis along +x with side +y: the initial normal is +z, so the axis is the line
    # y = 0, z = sin(alpha)^2 / c; the tangent makes the angle alpha with it.
    helix_radius = math.sin(alpha) ** 2 / c
    us = np.linspace(0.0, 100.0, 201)
    points = np.asarray(_point_batch(_make("helix"), jnp.asarray(us)))
    np.testing.assert_allclose(np.hypot(points[:, 1], points[:, 2] - helix_radius), helix_radius, rtol=1e-10)
    np.testing.assert_allclose(points[:, 0], math.cos(alpha) * us, rtol=1e-12, atol=1e-12)  # u = s, tangent at alpha
    arc = _probe("arc")[1]["center"]
    np.testing.assert_allclose(arc["c"], 1 / 130.0, rtol=1e-12)
    np.testing.assert_allclose(arc["tau"], 0.0, atol=1e-15)
    line = _probe("line")[1]["center"]
    for field in ("c", "tau", "c_s"):
        np.testing.assert_array_equal(line[field], 0.0, err_msg=field)


_project_batch = fast_jit(jax.vmap(lambda path, p: frenet.project(path, p), in_axes=(None, 0)))


def test_sec3_projection_matches_brute_force_dense_sampling():
    """Section 3: the closest point u* against the best of 400001 samples; d.t = 0 at an interior u*."""
    path = _make("bezier")
    states = _states("bezier", 16, seed=1)
    us = np.asarray(_project_batch(path, jnp.asarray(states[:, :3])))
    lo, hi = (float(x) for x in path.domain)
    grid = np.linspace(lo, hi, 400_001)
    dense = np.asarray(_point_batch(path, jnp.asarray(grid)))
    spacing = grid[1] - grid[0]
    found = np.asarray(_point_batch(path, jnp.asarray(us)))
    for p, u, point in zip(states[:, :3], us, found):
        distances = np.linalg.norm(dense - p, axis=1)
        best = int(np.argmin(distances))
        assert abs(u - grid[best]) <= spacing
        assert np.linalg.norm(point - p) <= distances[best] + 1e-12
        np.testing.assert_allclose(np.dot(point - p, _tangent_fd(path, u)), 0.0, atol=1e-7)


def test_sec3_projection_derivative_is_the_implicit_function_theorem():
    """Section 3: du*/dp (the custom_jvp) against finite differences of the projection."""
    path = _make("bezier")
    p = jnp.asarray(_states("bezier")[0, :3])
    jac = np.asarray(fast_jit(jax.jacfwd(lambda path, p: frenet.project(path, p), argnums=1))(path, p))
    eps = 1e-5
    us = np.asarray(_project_batch(path, jnp.concatenate([p + eps * jnp.eye(3), p - eps * jnp.eye(3)])))
    np.testing.assert_allclose(jac, (us[:3] - us[3:]) / (2 * eps), rtol=1e-7, atol=1e-12)


@pytest.mark.parametrize("name", PATH_NAMES)
def test_sec3_path_frame_and_euler_angles_reconstruct_the_state(name):
    """Section 3: p = P(s) + dn n + db b and [t n b]^T R_N = Rz(theta_e) Ry(psi_e) Rx(phi_e)."""
    states, out = _probe(name)
    center = out["center"]
    for k, q in enumerate(states):
        t, n, b = center["t"][k], center["n"][k], center["b"][k]
        np.testing.assert_allclose(np.stack([t, n, b]) @ np.stack([t, n, b]).T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(np.cross(t, n), b, atol=1e-12)
        np.testing.assert_allclose(q[:3], center["point"][k] + center["dn"][k] * n + center["db"][k] * b, atol=1e-9)
        relative = np.stack([t, n, b]) @ rx(q[3]) @ rz(q[4])
        ph, ps, th = center["phi_e"][k], center["psi_e"][k], center["theta_e"][k]
        np.testing.assert_allclose(relative, rz(th) @ ry(ps) @ rx(ph), atol=1e-12)
        e_frame = np.array([math.cos(th) * math.cos(ps), math.sin(th) * math.cos(ps), -math.sin(ps)])
        np.testing.assert_allclose(np.stack([t, n, b]) @ _heading(q[3], q[4]), e_frame, atol=1e-12)
    if name == "line":
        # The parallel-transport frame of a straight path: constant.
        np.testing.assert_allclose(center["t"], np.broadcast_to(_TILT, center["t"].shape), atol=1e-15)
        np.testing.assert_allclose(center["n"], center["n"][:1].repeat(len(states), 0), atol=1e-15)


def _eq11_corrected(z, q, v, omega, kappa):
    """Eq. (11a)-(11f), with (d)-(f) corrected (section 3)."""
    ph, ps, th, c, tau, dn, db = (z[k] for k in ("phi_e", "psi_e", "theta_e", "c", "tau", "dn", "db"))
    theta = q[4]
    sd = v * np.cos(th) * np.cos(ps) / (1 - c * dn)
    return dict(
        s=sd,
        dn=tau * sd * db + v * np.cos(ps) * np.sin(th),
        db=-tau * sd * dn - v * np.sin(ps),
        phi_e=(omega * np.cos(theta) - tau * sd * np.cos(th) / np.cos(ps) + kappa * v * np.cos(ph) * np.tan(ps)
               - omega * np.sin(theta) * np.sin(ph) * np.tan(ps)),
        psi_e=-omega * np.sin(theta) * np.cos(ph) - kappa * v * np.sin(ph) + tau * sd * np.sin(th),
        theta_e=((kappa * v * np.cos(ph) - omega * np.sin(theta) * np.sin(ph) - tau * sd * np.sin(ps) * np.cos(th))
                 / np.cos(ps) - c * sd),
    )


def _eq11_printed(z, q, v, omega, kappa):
    """The paper's printed (11d)-(11f)."""
    ph, ps, th, c, tau, dn = (z[k] for k in ("phi_e", "psi_e", "theta_e", "c", "tau", "dn"))
    theta = q[4]
    sd = v * np.cos(th) * np.cos(ps) / (1 - c * dn)
    return dict(
        phi_e=(omega * np.cos(theta) - tau * sd * np.cos(th) / np.cos(ps) + kappa * v * np.cos(ph) * np.tan(ps)
               + omega * np.sin(theta) * np.sin(ph) * np.tan(ps)),
        psi_e=omega * np.sin(theta) * np.cos(ph) + tau * sd * np.sin(th),
        theta_e=(kappa * v * np.cos(ph) / np.cos(ps) + omega * np.sin(theta) * np.sin(ph) / np.cos(ps)
                 - sd * tau * np.cos(th) * np.tan(ps) - c * sd),
    )


@pytest.mark.parametrize("name", PATH_NAMES)
def test_sec3_rates_eq11_corrected_match_finite_differences(name):
    """Section 3: s', dn', db' (11a-c) and the corrected phi_e', psi_e', theta_e' (11d-f) along the real motion."""
    states, out = _probe(name)
    z, fd = out["center"], out["rates"]["motion"]
    expected = _eq11_corrected(z, states.T, V, out["omega"], KAPPA)
    for key, value in expected.items():
        _assert_close(fd[key], value, 1e-8, 1e-10, key)
    if name == "line":
        np.testing.assert_array_equal(z["c"], 0.0)
        np.testing.assert_array_equal(z["tau"], 0.0)


# --------------------------------------------------------------------------------------
# 4. The frame-free chained form
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", PATH_NAMES)
def test_sec4_frame_free_chained_form_equals_eq13_and_eq11a(name):
    """Section 4: z2 = |d|^2/2, z3 = A B / C = eq. (13), u1 = v C / B = eq. (11a), B = 1 - c dn, C = e.t."""
    states, out = _probe(name)
    z = out["center"]
    dn, db, th, ps, c = z["dn"], z["db"], z["theta_e"], z["psi_e"], z["c"]
    tube = 1 - c * dn
    _assert_close(z["z1"], z["s"], 1e-15, 0.0, "z1 = s")
    _assert_close(z["z2"], 0.5 * (dn**2 + db**2), 1e-12, 1e-15, "z2")
    _assert_close(z["z2"], 0.5 * z["distance"] ** 2, 1e-12, 1e-15, "z2 = |d|^2 / 2")
    _assert_close(z["z3"], tube * (dn * np.tan(th) - db * np.tan(ps) / np.cos(th)), 1e-10, 1e-12, "z3 (eq. 13)")
    _assert_close(z["u1"], V * np.cos(th) * np.cos(ps) / tube, 1e-12, 0.0, "u1 (eq. 11a)")
    _assert_close(z["tube"], tube, 1e-12, 0.0, "B = 1 - c dn")
    _assert_close(z["alignment"], np.cos(th) * np.cos(ps), 1e-12, 0.0, "C = e.t")
    np.testing.assert_allclose(z["along"], 0.0, atol=1e-9)  # interior closest points


@pytest.mark.parametrize("name", PATH_NAMES)
def test_sec4_chained_system_matches_finite_differences(name):
    """Section 4: z1' = u1, z2' = u1 z3, z3' = a11 omega + a12 (eq. 12, 14) along the motion (kappa = kappa_hat)."""
    _, out = _probe(name)
    z = out["center"]
    for key in ("motion", "g1", "fl"):  # three rotation speeds
        fd = out["rates"][key]
        # (round-off of the differences: ~1e-16 |s| / h for s ~ 100 mm, h ~ 2e-4 s)
        _assert_close(fd["z1"], z["u1"], 1e-9, 1e-9, f"z1' = u1 ({key})")
        _assert_close(fd["z2"], z["u1"] * z["z3"], 1e-9, 1e-10, f"z2' = u1 z3 ({key})")
    # z3' is affine in omega (with kappa = kappa_hat, the curvature a12 is computed with)
    for key, omega in (("fl", out["omega_fl"]), ("fl_printed", out["omega_printed"]), ("g1", 0.0)):
        _assert_close(out["rates"][key]["z3"], z["a11"] * omega + z["a12"], 1e-8, 1e-10, f"z3' ({key})")


def test_sec4_sec8_z3_does_not_depend_on_the_normal_frame():
    """Sections 4 and 8: on a straight path, eq. (13) in any rotated normal frame gives z3 = d.e / e.t."""
    rng = np.random.default_rng(8)
    states, out = _probe("line")
    t = _TILT
    for q, z3 in zip(states, out["center"]["z3"]):
        u = np.dot(q[:3] - np.array([1.0, -2.0, 0.5]), t)
        d = q[:3] - (np.array([1.0, -2.0, 0.5]) + u * t)
        e = _heading(q[3], q[4])
        np.testing.assert_allclose(z3, np.dot(d, e) / np.dot(e, t), rtol=1e-12)
        for _ in range(3):
            a = rng.uniform(-math.pi, math.pi)
            n0 = _unit(np.cross(t, rng.normal(size=3)))
            n = math.cos(a) * n0 + math.sin(a) * np.cross(t, n0)
            b = np.cross(t, n)
            dn, db = np.dot(d, n), np.dot(d, b)
            et, en, eb = np.dot(e, t), np.dot(e, n), np.dot(e, b)
            th, ps = math.atan2(en, et), -math.asin(eb)
            np.testing.assert_allclose(dn * math.tan(th) - db * math.tan(ps) / math.cos(th), z3, rtol=1e-10)


# --------------------------------------------------------------------------------------
# 5. a11 and a12
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", PATH_NAMES)
def test_sec5_a11_a12_match_finite_differences_of_z3(name):
    """Section 5: a11 = dz3/dphi and a12 = v L_g1 z3 (the flow of g1 with kappa_hat) by finite differences."""
    _, out = _probe(name)
    z, rates = out["center"], out["rates"]
    _assert_close(z["a11"], rates["phi"]["z3"], 1e-7, 1e-11, "a11")
    _assert_close(z["a12"], rates["g1"]["z3"], 1e-7, 1e-11, "a12")


@pytest.mark.parametrize("name", ["bezier", "helix"])
def test_sec5_a11_a12_are_the_chain_rule_through_the_corrected_eq11(name):
    """Section 5: differentiating eq. (13) along the corrected eq. (11) gives the library's a11 and a12."""
    states, out = _probe(name)
    z = out["center"]
    dn, db, th, ps, c, c_s = (z[k] for k in ("dn", "db", "theta_e", "psi_e", "c", "c_s"))

    def z3_rate(omega):
        r = _eq11_corrected(z, states.T, V, omega, KAPPA_HAT)
        tube, tube_rate = 1 - c * dn, -c_s * r["s"] * dn - c * r["dn"]
        w = dn * np.tan(th) - db * np.tan(ps) / np.cos(th)
        w_rate = (r["dn"] * np.tan(th) + dn * r["theta_e"] / np.cos(th) ** 2
                  - r["db"] * np.tan(ps) / np.cos(th) - db * r["psi_e"] / (np.cos(ps) ** 2 * np.cos(th))
                  - db * np.tan(ps) * np.sin(th) / np.cos(th) ** 2 * r["theta_e"])
        return tube_rate * w + tube * w_rate

    _assert_close(z3_rate(0.0), z["a12"], 1e-9, 1e-12, "a12")
    _assert_close(z3_rate(1.0) - z3_rate(0.0), z["a11"], 1e-9, 1e-12, "a11")


@pytest.mark.parametrize("name", PATH_NAMES)
def test_sec5_a11_in_frenet_coordinates(name):
    """Section 5: a11 in the paper's coordinates,

    a11 = (1 - c dn) sin th sec th_e sec ps_e [sin ph_e (-dn sec th_e + db tan th_e tan ps_e) + db sec ps_e cos ph_e].
    """
    states, out = _probe(name)
    z = out["center"]
    _assert_close(z["a11"], _a11_frenet(z, states[:, 4]), 1e-10, 1e-13, "a11 (Frenet)")


def _a11_frenet(z, theta):
    dn, db, ph, ps, th, c = (z[k] for k in ("dn", "db", "phi_e", "psi_e", "theta_e", "c"))
    sec = lambda x: 1 / np.cos(x)  # noqa: E731
    return ((1 - c * dn) * np.sin(theta) * sec(th) * sec(ps)
            * (np.sin(ph) * (-dn * sec(th) + db * np.tan(th) * np.tan(ps)) + db * sec(ps) * np.cos(ph)))


def test_sec5_autodiff_lie_derivatives_agree_with_the_closed_form():
    """Section 5: the "autodiff" option (jax.jvp of z3 through the projection) equals the closed form."""
    path = _make("bezier")
    states = jnp.asarray(_states("bezier"))

    def both(q):
        u = frenet.project(path, q[:3])
        return tuple(control.chained_form(path, q, u, kappa_hat=KAPPA_HAT, v=V, lie_derivatives=lie)
                     for lie in ("closed_form", "autodiff"))

    closed, auto = fast_jit(jax.vmap(both))(states)
    for field in ("a11", "a12"):
        np.testing.assert_allclose(getattr(auto, field), getattr(closed, field), rtol=1e-9, atol=1e-14)


# --------------------------------------------------------------------------------------
# 6. The FL law
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("v", [V, -V])
def test_sec6_fl_law_makes_z3_rate_equal_u2(v):
    """Section 6: u2 = -u1 k1 z2 - |u1| k2 z3 (eq. 16), omega = (u2 - a12)/a11 (eq. 17);
    FD z3' = u2, for v of either sign."""
    states, out = _probe("bezier", v)
    z = out["center"]
    u2 = -z["u1"] * K1 * z["z2"] - np.abs(z["u1"]) * K2 * z["z3"]
    lib = jax.tree.map(np.asarray, _commands_batch(_make("bezier"), jnp.asarray(states), v)["none"])
    _assert_close(lib.u2, u2, 1e-12, 1e-15, "u2 (eq. 16)")
    _assert_close(lib.omega_raw, (u2 - z["a12"]) / z["a11"], 1e-10, 0.0, "omega (eq. 17)")
    _assert_close(out["omega_fl"], lib.omega_raw, 1e-10, 0.0, "the probe's omega is the library's")
    _assert_close(out["rates"]["fl"]["z3"], u2, 1e-8, 1e-11, "z3' = u2")
    # In the distance travelled sigma (= s for u1 > 0, -s for u1 < 0):
    # dz2/dsigma = sign(u1) z3 and d/dsigma (dz2/dsigma) = -k1 z2 - k2 dz2/dsigma.
    sign = np.sign(z["u1"])
    assert np.all(sign == np.sign(v))
    dz2 = sign * z["z3"]
    d2z2 = sign * out["rates"]["fl"]["z3"] / np.abs(z["u1"])  # d(sign z3)/dt / (dsigma/dt = |u1|)
    _assert_close(d2z2, -K1 * z["z2"] - K2 * dz2, 1e-8, 1e-11, "z2'' + k2 z2' + k1 z2 = 0")


def test_sec6_unsaturated_closed_loop_is_linear_in_s_solve_ivp():
    """Section 6: the continuous closed loop (true state, kappa_hat = kappa, no saturation), by solve_ivp:
    z2(s) solves z2'' + k2 z2' + k1 z2 = 0."""
    line = _make("line")
    ctrl = control.FLController(k1=K1, k2=K2, kappa_hat=KAPPA, saturation="none")

    @fast_jit
    def rhs(q):
        u = frenet.project(line, q[:3])
        cmd = control.fl_omega(line, q, u, ctrl, V)
        return model.dynamics(q, V, cmd.omega, KAPPA), jnp.stack([cmd.chained.z1, cmd.chained.z2, cmd.chained.z3])

    offset = np.array([0.0, 0.3, -0.4])
    offset -= np.dot(offset, _TILT) * _TILT
    q0 = np.concatenate([np.array([1.0, -2.0, 0.5]) + 20.0 * _TILT + offset, [0.3, 0.5]])
    sol = solve_ivp(lambda t, q: np.asarray(rhs(jnp.asarray(q))[0]), (0.0, 10.0), q0, method="DOP853",
                    rtol=1e-12, atol=1e-12, dense_output=True)
    assert sol.success
    s, z2, z3 = np.array([np.asarray(rhs(jnp.asarray(sol.sol(t)))[1]) for t in np.linspace(0.0, 10.0, 11)]).T
    roots = np.roots([1.0, K2, K1])  # real, negative: overdamped
    weights = np.linalg.solve([[1.0, 1.0], roots], [z2[0], z3[0]])
    expected = weights @ np.exp(np.outer(roots, s - s[0]))
    assert s[-1] - s[0] > 9.0 and z2[-1] < 0.8 * z2[0]
    np.testing.assert_allclose(z2, expected, rtol=1e-8, atol=1e-12)


def _commands(path, q, v):
    u = frenet.project(path, q[:3])
    base = dict(k1=K1, k2=K2, kappa_hat=KAPPA_HAT, omega_max=3.0)
    variants = {
        "none": control.FLController(**base, saturation="none"),
        "smooth": control.FLController(**base, saturation="smooth"),
        "hard": control.FLController(**base, drill_radius=2.0, drill_omega_max=0.5, dead_zone=0.5),
        "damped": control.FLController(**base, damping=0.05),
    }
    return {key: control.fl_omega(path, q, u, ctrl, v) for key, ctrl in variants.items()}


_commands_batch = fast_jit(jax.vmap(_commands, in_axes=(None, 0, None)))


def test_sec6_guard_saturation_drill_limit_damping_and_dead_zone():
    """Section 6: steps 1-5 of fl_omega written out (limit ramp, guarded quotient, saturations, damping, dead zone)."""
    states = _states("bezier", 16, seed=2)
    cmds = jax.tree.map(np.asarray, _commands_batch(_make("bezier"), jnp.asarray(states), V))
    ch = cmds["none"].chained
    distance, a11 = ch.distance, ch.a11
    num = cmds["none"].u2 - ch.a12
    raw = num / a11
    np.testing.assert_allclose(cmds["none"].omega, raw, rtol=1e-14)
    np.testing.assert_allclose(cmds["none"].omega_raw, raw, rtol=1e-14)
    limit = 3.0
    np.testing.assert_array_equal(cmds["none"].limit, limit)
    assert np.any(np.abs(raw) > limit) and np.any(np.abs(raw) < limit)  # both branches exercised
    beyond = np.abs(num) >= 20 * limit * np.abs(a11)
    smooth = np.where(beyond, limit * np.sign(raw), limit * np.tanh(raw / limit))
    np.testing.assert_allclose(cmds["smooth"].omega, smooth, rtol=1e-13)
    # hard saturation at the drilling limit 0.5 + (3 - 0.5) clip(|d| / 2, 0, 1), dead zone 0.5 mm
    drill_limit = 0.5 + (limit - 0.5) * np.clip(distance / 2.0, 0.0, 1.0)
    np.testing.assert_allclose(cmds["hard"].limit, drill_limit, rtol=1e-14)
    hard = np.where(distance <= 0.5, 0.0, np.clip(raw, -drill_limit, drill_limit))
    np.testing.assert_allclose(cmds["hard"].omega, hard, rtol=1e-14)
    np.testing.assert_array_equal(cmds["hard"].omega == 0.0, distance <= 0.5)
    assert np.any(distance < 0.5) and np.any((distance > 0.5) & (distance < 2.0)) and np.any(distance > 2.0)
    damped = np.clip(num * a11 / (a11**2 + 0.05**2), -limit, limit)
    np.testing.assert_allclose(cmds["damped"].omega, damped, rtol=1e-13)


# --------------------------------------------------------------------------------------
# 7. Corrections to the paper's printed equations
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["bezier", "helix"])
def test_sec7_printed_eq11d_e_f_are_wrong_and_the_corrected_ones_match_finite_differences(name):
    """Section 7: the printed (11d)-(11f) miss the finite-difference rates; the corrected ones hit them."""
    states, out = _probe(name)
    z, fd = out["center"], out["rates"]["motion"]
    corrected = _eq11_corrected(z, states.T, V, out["omega"], KAPPA)
    printed = _eq11_printed(z, states.T, V, out["omega"], KAPPA)
    for key in _ANGLES:
        _assert_close(fd[key], corrected[key], 1e-8, 1e-10, key)
        assert _miss(printed[key], fd[key]) > 1e-3, key  # a million times the agreement of the corrected one


@pytest.mark.parametrize("name", PATH_NAMES)
def test_sec7_printed_eq15a_is_minus_a11(name):
    """Section 7: the printed (15a) is exactly -dz3/dphi (finite differences), the library's a11 is +dz3/dphi."""
    states, out = _probe(name)
    z = out["center"]
    printed = -_a11_frenet(z, states[:, 4])  # (15a) as printed: with the leading minus sign
    fd = out["rates"]["phi"]["z3"]
    _assert_close(z["a11"], fd, 1e-7, 1e-11, "library a11")
    _assert_close(-printed, fd, 1e-7, 1e-11, "minus the printed (15a)")
    assert np.all(np.sign(printed) == -np.sign(fd))


def _eq15b_printed(z, theta, v, kappa, close_after_tan=False):
    """The printed (15b); ``close_after_tan`` moves its unbalanced bracket after the tan(theta_e) term."""
    dn, db, ph, ps, th, c, tau, c_s = (z[k] for k in ("dn", "db", "phi_e", "psi_e", "theta_e", "c", "tau", "c_s"))
    sec = lambda x: 1 / np.cos(x)  # noqa: E731
    first = (dn * np.sin(th) * np.cos(ps) - db * np.sin(ps)) * (dn * c_s + c * db * tau)
    inner = sec(th) * (-(c * dn - 1) * sec(ps) ** 2 * (db * kappa * sec(ps) * np.sin(ph)
                                                     + dn * kappa * sec(th) * np.cos(ph)) + 1) - 1
    tan_term = np.tan(th) * (db * np.tan(ps) * (kappa * (c * dn - 1) * sec(th) * sec(ps) ** 2 * np.cos(ph) + 2 * c)
                             + (1 - 2 * c * dn) * np.sin(th))
    if close_after_tan:
        braces = first + (c * dn - 1) * np.cos(ps) * (inner + tan_term)
    else:
        braces = first + (c * dn - 1) * np.cos(ps) * inner + tan_term
    return v * np.cos(ps) / (1 - dn * c) * braces


@pytest.mark.parametrize("name", ["bezier", "helix", "line"])
def test_sec7_printed_eq15b_is_wrong_and_the_corrected_a12_matches_finite_differences(name):
    """Section 7: both readings of the printed (15b) miss v L_g1 z3 (finite differences); the library's a12 matches."""
    states, out = _probe(name)
    z, fd = out["center"], out["rates"]["g1"]["z3"]
    _assert_close(z["a12"], fd, 1e-7, 1e-11, "library a12")
    for close_after_tan in (False, True):
        assert _miss(_eq15b_printed(z, states[:, 4], V, KAPPA_HAT, close_after_tan), fd) > 0.1


def test_sec7_printed_eq15b_simplest_case():
    """Section 7: straight path, kappa = 0, planar: (15b) gives v (1 - cos th_e), the truth is v sin th_e tan th_e."""
    thetas = np.array([0.1, 0.3, 0.6])
    states = jnp.asarray([[40.0, 0.5, 0.0, 0.0, th] for th in thetas])  # 0.5 mm off the x axis, in the x-y plane

    @fast_jit
    def a12_and_fd(q):
        u = frenet.project(LINE_X, q[:3])
        a12 = control.chained_form(LINE_X, q, u, kappa_hat=0.0, v=1.0).a12

        def z3(h):
            qq = model.step(q, 1.0, 0.0, 0.0, h)
            return control.chained_form(LINE_X, qq, frenet.project(LINE_X, qq[:3]), kappa_hat=0.0, v=1.0).z3

        return a12, (z3(H) - z3(-H)) / (2 * H)

    a12, fd = (np.asarray(x) for x in jax.vmap(a12_and_fd)(states))
    truth = np.sin(thetas) * np.tan(thetas)
    np.testing.assert_allclose(fd, truth, rtol=1e-9)
    np.testing.assert_allclose(a12, truth, rtol=1e-12)
    z = dict(dn=0.5, db=0.0, phi_e=0.0, psi_e=0.0, theta_e=thetas, c=0.0, tau=0.0, c_s=0.0)
    np.testing.assert_allclose(_eq15b_printed(z, thetas, 1.0, 0.0), 1 - np.cos(thetas), rtol=1e-12)
    np.testing.assert_allclose(_eq15b_printed(z, thetas, 1.0, 0.0, True),
                               -(1 / np.cos(thetas) - 1 + np.tan(thetas) * np.sin(thetas)), rtol=1e-12)
    assert np.all(truth > 1.9 * (1 - np.cos(thetas)))


@pytest.mark.parametrize("name", ["bezier", "helix", "arc"])
def test_sec7_printed_eq17_is_wrong_and_the_corrected_one_gives_u2(name):
    """Section 7: with omega = (u2 - a12)/a11 the FD rate of z3 is the u2 of eq. (16);
    with the printed omega = (u1 - a12)/a11 it is u1."""
    _, out = _probe(name)
    z = out["center"]
    _assert_close(out["rates"]["fl"]["z3"], out["u2"], 1e-8, 1e-11, "corrected (17)")
    printed_rate = out["rates"]["fl_printed"]["z3"]
    _assert_close(printed_rate, z["u1"], 1e-8, 1e-9, "printed (17) makes z3' = u1")
    assert _miss(printed_rate, out["u2"]) > 1.0


# --------------------------------------------------------------------------------------
# 8. Singularities
# --------------------------------------------------------------------------------------


def _line_commands(states, **kwargs):
    ctrl = control.FLController(K1, K2, KAPPA_HAT, **kwargs)

    def one(q):
        return control.fl_omega(LINE_X, q, frenet.project(LINE_X, q[:3]), ctrl, V)

    return jax.tree.map(np.asarray, fast_jit(jax.vmap(one))(jnp.asarray(states)))


_SINGULAR_STATES = np.array([
    [40.0, 2.0, 1.0, 0.3, 0.0],       # 0: sin(theta) = 0, off the path
    [40.0, 2.0, 1.0, 0.3, 1e-6],      # 1: sin(theta) = 1e-6
    [40.0, 0.0, 0.0, 0.0, 1e-300],    # 2: on the path, aligned to round-off
    [40.0, 0.0, 0.0, 1.0, 0.4],       # 3: on the path, misaligned
    [40.0, 5e-10, 0.0, 0.3, 0.3],     # 4: inside the dead zone (1e-9 mm)
    [40.0, 0.4, 0.0, 0.0, 0.3],       # 5: planar motion in the plane of the offset: a11 = 0 exactly
    [40.0, 0.3, -0.2, 0.7, 0.3],      # 6: generic
    [40.0, 0.003, -0.002, 0.7, 0.3],  # 7: generic, 100 times closer
    [40.0, 0.0, 3.0, math.pi / 2, math.pi / 2],  # 8: perpendicular to the path (C = 0), heading along d
    [40.0, 2.0, 1.0, 0.3, 2e-6],      # 9: sin(theta) = 2e-6
    [150.0, 1.0, 0.0, 0.0, 0.3],      # 10: 10 mm past the end of the path
])


def test_sec8_singular_states_on_a_straight_line():
    """Section 8: sin(theta) = 0 gives a11 = 0; a11 = O(|d|); the tip on the path; the dead zone;
    a11 = 0 off the path; C = 0; past the path end."""
    cmd = _line_commands(_SINGULAR_STATES)
    ch = cmd.chained
    # sin(theta) = 0: a11 = 0 exactly, and no rotation is commanded.
    np.testing.assert_array_equal(ch.a11[0], 0.0)
    np.testing.assert_array_equal(cmd.omega[0], 0.0)
    np.testing.assert_allclose(ch.a11[9], 2 * ch.a11[1], rtol=1e-5)  # a11 is proportional to sin(theta)
    assert 0 < abs(ch.a11[1]) < 1e-5
    # a11 is linear in d on a straight line (B = 1): 100 times closer, 100 times smaller.
    np.testing.assert_allclose(ch.a11[7], ch.a11[6] / 100, rtol=1e-12)
    np.testing.assert_array_equal(ch.tube, 1.0)
    # On the path: z2 = z3 = 0, a11 = 0, a12 = v S2 / C (0 when aligned), omega = 0 (dead zone).
    for k in (2, 3):
        assert ch.z2[k] == 0.0 and ch.z3[k] == 0.0 and ch.a11[k] == 0.0 and cmd.omega[k] == 0.0
    e = _heading(1.0, 0.4)
    np.testing.assert_allclose(ch.a12[3], V * (1 - e[0] ** 2) / e[0], rtol=1e-12)
    assert abs(ch.a12[2]) < 1e-280
    np.testing.assert_array_equal(cmd.omega[4], 0.0)
    # a11 = 0 exactly off the path with sin(theta) != 0: spins at the limit with sign(u2 - a12).
    assert ch.a11[5] == 0.0 and ch.distance[5] > 0.1
    np.testing.assert_array_equal(cmd.omega[5], 10.0 * np.sign(cmd.u2[5] - ch.a12[5]))
    # C = 0: reported unfloored, floored at MIN_ALIGNMENT inside z3 = A B / C; everything finite.
    assert abs(ch.alignment[8]) < 1e-15
    np.testing.assert_allclose(ch.z3[8], 3.0 / control.MIN_ALIGNMENT, rtol=1e-12)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(cmd))
    # Past the end: the closest point is the end (u = 140) and d.t = along = 10 mm != 0.
    assert ch.u[10] == 140.0
    np.testing.assert_allclose(ch.along[10], 10.0, rtol=1e-14)


def test_sec8_tube_and_start_checks():
    """Section 8: B = 1 - d.K = 1 - c dn reaches 0 at the centre of curvature; simulate refuses B <= 1e-3 starts."""
    arc = paths.Arc(start=[0.0, 0.0, 0.0], tangent=[1.0, 0.0, 0.0], bend=[0.0, 1.0, 0.0], radius=10.0, length=15.0)
    centre = np.array([0.0, 10.0, 0.0])
    angle = 0.5  # the closest point s = 5 mm
    toward_centre = np.array([-math.sin(angle), math.cos(angle), 0.0])
    point = centre - 10.0 * toward_centre
    depths = np.array([1.0, 5.0, 9.0, 9.9995])

    @fast_jit
    def tube(p):
        q = jnp.concatenate([p, jnp.array([0.0, 0.5])])
        u = frenet.project(arc, p, jnp.asarray(5.0))
        return control.chained_form(arc, q, u, kappa_hat=KAPPA_HAT, v=V).tube, u

    for depth in depths:
        b, u = (float(x) for x in tube(jnp.asarray(point + depth * toward_centre)))
        np.testing.assert_allclose(u, 5.0, atol=1e-9)
        np.testing.assert_allclose(b, 1 - depth / 10.0, rtol=1e-9)
    ctrl = control.FLController(K1, K2, KAPPA_HAT)
    inside = np.concatenate([point + depths[-1] * toward_centre, [0.0, 0.5]])
    with pytest.raises(ValueError, match="tube"):
        closed_loop.simulate(arc, inside, ctrl, kappa=KAPPA, num_steps=2)
    with pytest.raises(ValueError, match="sin"):
        closed_loop.simulate(arc, np.array([0.0, 0.1, 0.0, 0.0, 0.0]), ctrl, kappa=KAPPA, num_steps=2)


def test_sec7_sec8_straight_paths_need_no_small_curvature():
    """Sections 7 and 8: a Line has c = 0 exactly and a constant parallel-transport frame (+x: n = +y, b = +z)."""
    straight = paths.Bezier(control_points=[[0.0, 0.0, 0.0], [40.0, 0.0, 0.0], [90.0, 0.0, 0.0], [140.0, 0.0, 0.0]])

    @fast_jit
    def everything(q):
        return (frenet.frame(LINE_X, 30.0), LINE_X.geometry(30.0), frenet.path_errors(LINE_X, q),
                straight.geometry(0.4))

    f, g, err, g_bezier = jax.tree.map(np.asarray, everything(jnp.array([30.0, 0.7, -0.4, 0.2, 0.3])))
    np.testing.assert_array_equal(f.normal, [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(f.binormal, [0.0, 0.0, 1.0])
    for field in ("curvature", "torsion", "curvature_vector", "dcurvature_vector_ds", "dcurvature_ds"):
        np.testing.assert_array_equal(getattr(g, field), 0.0, err_msg=field)
    np.testing.assert_allclose([err.s, err.dn, err.db], [30.0, 0.7, -0.4], atol=1e-12)
    # A straight Bezier counts as straight too (its P' x P'' is round-off at most).
    assert g_bezier.curvature == 0.0 and g_bezier.torsion == 0.0


# --------------------------------------------------------------------------------------
# 9. One control period of the closed loop
# --------------------------------------------------------------------------------------


def test_sec9_one_control_period_of_simulate():
    """Section 9: q_hat = (p, phi, theta0_hat + kappa_hat v t), omega = fl_omega(q_hat), q' = step(q, omega, kappa)."""
    ctrl = control.FLController(K1, K2, KAPPA_HAT, omega_max=10.0)
    q0 = np.array([0.0, 1.0, -0.5, 0.3, 0.05])
    dt, num = 0.05, 40
    traj = jax.tree.map(np.asarray, closed_loop.simulate(LINE_X, q0, ctrl, kappa=KAPPA, num_steps=num, v=V, dt=dt,
                                                         theta0_hat=0.06))
    assert traj.status == closed_loop.Status.ok and np.all(traj.active[:num])
    t = np.arange(num + 1) * dt
    np.testing.assert_allclose(traj.time, t, rtol=1e-14)
    est = traj.state_estimate
    np.testing.assert_array_equal(est[:, :4], traj.state[:, :4])
    np.testing.assert_allclose(est[:, 4], 0.06 + KAPPA_HAT * V * t, rtol=1e-14)
    np.testing.assert_allclose(traj.state[:, 4], 0.05 + KAPPA * V * t, rtol=1e-13)  # the plant bends with kappa
    cmd = _line_commands(est[:num], omega_max=10.0)
    np.testing.assert_allclose(traj.omega[:num], cmd.omega, rtol=1e-9, atol=1e-12)
    stepped = np.asarray(_step_batch(jnp.asarray(traj.state[:num]), jnp.full(num, V), jnp.asarray(traj.omega[:num]),
                                     jnp.full(num, KAPPA), jnp.full(num, dt)))
    np.testing.assert_allclose(traj.state[1:], stepped, rtol=1e-13, atol=1e-13)
    assert np.ptp(traj.omega) > 1.0  # it steered


# --------------------------------------------------------------------------------------
# 10. The paper's scenarios and Table I
# --------------------------------------------------------------------------------------


def test_sec10_scenario_geometry_and_step_count():
    """Section 10: the obstacle arc's tangent and sagitta, the helix radius and torsion, and num_steps from the invariant."""
    from jneedle import scenarios

    obstacle, helix = scenarios.obstacle(), scenarios.helix()
    np.testing.assert_allclose(float(obstacle.q0[4]), math.asin(70 / 130), rtol=1e-12)
    sagitta = np.max(np.asarray(jax.vmap(obstacle.path.point)(jnp.linspace(0.0, float(obstacle.path.length), 20001)))[:, 1])
    np.testing.assert_allclose(sagitta, 130 - math.sqrt(130**2 - 70**2), rtol=1e-6)
    np.testing.assert_allclose(math.asin(math.sin(math.asin(70 / 130)) + 0.002 * 140), 0.96, atol=5e-3)
    geometry = helix.path.geometry(jnp.asarray(10.0))
    np.testing.assert_allclose(float(geometry.curvature), 1 / 600, rtol=1e-10)
    np.testing.assert_allclose(float(geometry.torsion), (1 / 600) / math.tan(0.1), rtol=1e-10)
    # a helix of curvature c and torsion tau has radius c / (c^2 + tau^2) = sin^2(alpha) / c
    c, tau = float(geometry.curvature), float(geometry.torsion)
    np.testing.assert_allclose(c / (c * c + tau * tau), math.sin(0.1) ** 2 * 600, rtol=1e-9)
    np.testing.assert_allclose(math.sin(0.1) ** 2 * 600, 5.98, atol=5e-3)
    np.testing.assert_allclose(float(geometry.tangent[0]), math.cos(0.1), rtol=1e-10)  # at alpha to the +x axis
    for scenario in scenarios.paper_scenarios().values():
        theta0 = float(scenario.q0[4])
        length = (math.asin(math.sin(theta0) + scenario.kappa * float(scenario.target[0])) - theta0) / scenario.kappa
        assert scenario.num_steps == math.ceil(1.1 * length / (scenario.v * scenario.dt))
        assert scenario.kappa == 0.002 and scenario.kappa_hat == pytest.approx(1.1 * 0.002) and scenario.omega_max == 10


# --------------------------------------------------------------------------------------
# The page and the tests stay in step
# --------------------------------------------------------------------------------------


def test_every_numbered_section_of_equations_md_is_named_by_a_test():
    """Every ``## N.`` section of docs/equations.md is named (``secN``) by at least one test here, and vice versa."""
    sections = [int(n) for n in re.findall(r"^## (\d+)\. ", DOC.read_text(), flags=re.MULTILINE)]
    assert sections == list(range(1, len(sections) + 1)), sections
    names = [name for name in dir(sys.modules[__name__]) if name.startswith("test_")]
    named = {int(n) for name in names for n in re.findall(r"sec(\d+)", name)}
    missing = sorted(set(sections) - named)
    assert not missing, f"sections of docs/equations.md without a test: {missing}"
    unknown = sorted(named - set(sections))
    assert not unknown, f"tests name sections that docs/equations.md does not have: {unknown}"
