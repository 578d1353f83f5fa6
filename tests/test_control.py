"""Tests of :mod:`jneedle.control`: chained form, Lie derivatives and the FL law.

References independent of the control module:

* ``z2, z3, u1`` by the *frame-based* eq. (13) / (11a) of docs/equations.md sec. 3, from
  ``frenet.path_errors`` (dn, db, theta_e, psi_e) and the frame curvature,
  not from the frame-free ``A B / C`` the library uses;
* ``a11 = L_g2 z3`` and ``a12 = v L_g1 z3`` by central finite differences
  (Richardson-extrapolated) of that frame-based ``z3``, stepping ``phi`` for
  ``g2`` and moving exactly along the flow of ``g1`` (``model.step`` with
  ``omega = 0``, ``kappa = kappa_hat``) for ``g1``;
* ``omega = (u2 - a12) / a11`` recomposed from those, with eq. (16) written out;
* the saturations, the drilling ramp and the dead zone written out in NumPy,
  with tips placed at known distances from a line, a Bezier and an arc.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from jneedle import control, frenet, model, paths
from _reference import fast_jit  # noqa: E402


V = 1.5  # insertion speed, mm/s
K1, K2, KAPPA_HAT = 0.04, 0.4, 0.0125  # 1/mm^2, 1/mm, 1/mm
OMEGA_MAX = 10.0

# --------------------------------------------------------------------------------------
# Paths and random states
# --------------------------------------------------------------------------------------

# A tangent tilted from the x axis (theta ~ 0.6), so that headings within 0.6 rad
# of the path tangent have theta in (0.05, 1.2).
_TILT = [math.cos(0.6), math.sin(0.6) * math.cos(0.4), math.sin(0.6) * math.sin(0.4)]
_BEZIER3 = [[0.0, 0.0, 0.0], [30.0, 20.0, 8.0], [62.0, 38.0, 20.0], [95.0, 52.0, 38.0]]
_BEZIER5 = [
    [0.0, 0.0, 0.0],
    [20.0, 12.0, 5.0],
    [42.0, 22.0, 14.0],
    [62.0, 36.0, 20.0],
    [84.0, 46.0, 32.0],
    [105.0, 58.0, 38.0],
]


def _make(name):
    if name == "line":
        return paths.Line(start=[1.0, -2.0, 3.0], direction=[2.0, 1.2, 0.5], length=100.0)
    if name == "arc":
        return paths.Arc(start=[0.0, 1.0, -1.0], tangent=_TILT, bend=[0.0, 0.0, 1.0], radius=70.0, length=50.0)
    if name == "helix":
        return paths.Helix(start=[2.0, 0.0, 1.0], tangent=_TILT, normal=[0.0, -0.3, 1.0], curvature=0.02,
                           torsion=0.012, length=60.0)
    if name == "bezier3":
        return paths.Bezier(control_points=_BEZIER3)
    if name == "bezier5":
        return paths.Bezier(control_points=_BEZIER5)
    raise KeyError(name)


PATH_NAMES = ["line", "arc", "helix", "bezier3", "bezier5"]


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _heading(phi, theta):
    """e = Rx(phi) Rz(theta) e1, written out."""
    return np.array([math.cos(theta), math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi)])


@functools.lru_cache(maxsize=None)
def _points_fn():
    return fast_jit(jax.vmap(lambda path, u: path.point(u), in_axes=(None, 0)))


def _random_states(path, rng, num, max_angle=0.6, offsets=(0.5, 10.0), theta_range=(0.05, 1.2)):
    """Tips 0.5-10 mm off the path near interior points u0, headings near the tangent.

    The tangent is a central difference of ``path.point``; the offset is
    orthogonal to it, so the closest point is (very near) ``u0``.
    """
    lo, hi = (float(x) for x in path.domain)
    u0 = lo + (hi - lo) * rng.uniform(0.3, 0.7, size=4 * num)
    du = 1e-4 * (hi - lo)
    pts = np.asarray(_points_fn()(path, jnp.asarray(np.concatenate([u0, u0 - du, u0 + du]))))
    points, tangents = pts[: 4 * num], pts[2 * 4 * num:] - pts[4 * num: 2 * 4 * num]
    states = []
    for point, t in zip(points, tangents):
        t = _unit(t)
        w = _unit(rng.normal(size=3))
        offset = _unit(w - np.dot(w, t) * t)
        p = point + rng.uniform(*offsets) * offset
        for _ in range(1000):
            theta = rng.uniform(*theta_range)
            phi = rng.uniform(-math.pi, math.pi)
            if math.acos(np.clip(np.dot(_heading(phi, theta), t), -1, 1)) < max_angle:
                states.append(np.concatenate([p, [phi, theta]]))
                break
        if len(states) == num:
            return np.asarray(states)
    raise AssertionError("could not draw the states")


_project_batch = fast_jit(jax.vmap(lambda path, p: frenet.project(path, p), in_axes=(None, 0)))


def _tree_finite(tree):
    # NumPy: jnp would compile an isfinite and an all per leaf shape.
    return all(bool(np.all(np.isfinite(np.asarray(leaf)))) for leaf in jax.tree_util.tree_leaves(tree))


# --------------------------------------------------------------------------------------
# The frame-based reference and the finite-difference Lie derivatives
# --------------------------------------------------------------------------------------


def _frame_based(path, q, u_guess, v):
    """z2, z3 (eq. 13) and u1 (eq. 11a) from the path frame and the path errors."""
    err = frenet.path_errors(path, q, u_guess, newton_steps=12)
    c = frenet.frame(path, err.u).curvature
    dn, db, th, ps = err.dn, err.db, err.theta_e, err.psi_e
    tube = 1 - c * dn
    z2 = 0.5 * (dn**2 + db**2)
    z3 = tube * (dn * jnp.tan(th) - db * jnp.tan(ps) / jnp.cos(th))
    u1 = v * jnp.cos(th) * jnp.cos(ps) / tube
    return z2, z3, u1


def _fd_reference(path, q, u, v, kappa_hat, k1, k2, h_phi=1e-3, h_s=1e-3):
    e_phi = jnp.zeros(5).at[3].set(1.0)
    # The state, phi +- h and +- h/2 (g2 = d/dphi), and +- h, +- h/2 along the
    # flow of g1 = (e, 0, kappa_hat): model.step with omega = 0, kappa =
    # kappa_hat, v = +-h and dt = 1 moves exactly a "time" +-h along it.
    perturbed = [q]
    for h in (h_phi, h_phi / 2):
        perturbed += [q + h * e_phi, q - h * e_phi]
    for h in (h_s, h_s / 2):
        perturbed += [model.step(q, h, 0.0, kappa_hat, 1.0), model.step(q, -h, 0.0, kappa_hat, 1.0)]
    z2s, z3s, u1s = jax.vmap(lambda qq: _frame_based(path, qq, u, v))(jnp.stack(perturbed))
    z2, z3, u1 = z2s[0], z3s[0], u1s[0]
    d_phi_h, d_phi_h2 = (z3s[1] - z3s[2]) / (2 * h_phi), (z3s[3] - z3s[4]) / h_phi
    d_g1_h, d_g1_h2 = (z3s[5] - z3s[6]) / (2 * h_s), (z3s[7] - z3s[8]) / h_s
    # Richardson: the O(h^2) error of the central differences cancels.
    a11 = (4 * d_phi_h2 - d_phi_h) / 3
    a12 = v * (4 * d_g1_h2 - d_g1_h) / 3
    u2 = -u1 * k1 * z2 - abs(u1) * k2 * z3
    omega = (u2 - a12) / a11
    return dict(z2=z2, z3=z3, u1=u1, a11=a11, a12=a12, u2=u2, omega=omega)


def _library(path, q, u, v, lie):
    ctrl = control.FLController(K1, K2, KAPPA_HAT, saturation="none", lie_derivatives=lie)
    return control.fl_omega(path, q, u, ctrl, v)


@fast_jit
def _all_numbers(path, states, us):
    def one(q, u):
        ref = _fd_reference(path, q, u, V, KAPPA_HAT, K1, K2)
        lib = {lie: _library(path, q, u, V, lie) for lie in control.LIE_DERIVATIVES}
        return ref, lib

    return jax.vmap(one)(states, us)


@functools.lru_cache(maxsize=None)
def _numbers(name):
    path = _make(name)
    rng = np.random.default_rng(1234 + PATH_NAMES.index(name))
    states = jnp.asarray(_random_states(path, rng, 16))
    us = _project_batch(path, states[:, :3])
    ref, lib = _all_numbers(path, states, us)
    return path, states, us, jax.tree_util.tree_map(np.asarray, ref), jax.tree_util.tree_map(np.asarray, lib)


def _rel_err(a, b, floor):
    a, b = np.asarray(a), np.asarray(b)
    return np.abs(a - b) / (np.maximum(np.abs(a), np.abs(b)) + floor)


_WORST: dict[str, float] = {}


def _record(key, value):
    _WORST[key] = max(_WORST.get(key, 0.0), float(np.max(value)))


@pytest.fixture(scope="module", autouse=True)
def _print_worst():
    yield
    if _WORST:
        print("\nworst agreement in test_control:")
        for key, value in sorted(_WORST.items()):
            print(f"  {key}: {value:.3e}")


# --------------------------------------------------------------------------------------
# 1. autodiff and closed-form Lie derivatives agree
# --------------------------------------------------------------------------------------


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
@pytest.mark.parametrize("name", PATH_NAMES)
def test_states_are_interior_closest_points(name):
    path, states, us, _, lib = _numbers(name)
    lo, hi = (float(x) for x in path.domain)
    chained = lib["autodiff"].chained
    assert np.all((np.asarray(us) > lo) & (np.asarray(us) < hi))
    # Interior closest point: the offset is orthogonal to the tangent.
    np.testing.assert_allclose(chained.along, 0.0, atol=1e-9)
    assert np.all((chained.distance > 0.49) & (chained.distance < 10.01))
    assert np.all(chained.tube > 0.5) and np.all(chained.alignment > math.cos(0.6) - 1e-12)
    theta = np.asarray(states[:, 4])
    assert np.all((theta > 0.05) & (theta < 1.2))


@pytest.mark.parametrize("name", PATH_NAMES)
def test_autodiff_and_closed_form_lie_derivatives_agree(name):
    _, _, _, _, lib = _numbers(name)
    ad, cf = lib["autodiff"].chained, lib["closed_form"].chained
    for field in ("u", "z2", "z3", "u1", "distance", "tube", "alignment"):
        np.testing.assert_array_equal(getattr(ad, field), getattr(cf, field), err_msg=field)
    for field in ("a11", "a12"):
        a, b = getattr(ad, field), getattr(cf, field)
        floor = 1e-12 * np.max(np.abs(a))
        err = _rel_err(a, b, floor)
        _record(f"autodiff vs closed form {field} (rel)", err)
        assert np.all(err <= 1e-8), (field, err.max())
    if name == "line":
        # A straight line has c = 0 exactly: the tube factor is exactly 1.
        np.testing.assert_array_equal(ad.tube, 1.0)


# --------------------------------------------------------------------------------------
# 2-3. frame-based chained coordinates and finite-difference Lie derivatives
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("lie", control.LIE_DERIVATIVES)
@pytest.mark.parametrize("name", PATH_NAMES)
def test_chained_coordinates_match_frame_based_eq13(name, lie):
    _, _, _, ref, lib = _numbers(name)
    chained = lib[lie].chained
    for field in ("z2", "z3", "u1"):
        err = np.abs(getattr(chained, field) - ref[field])
        _record(f"frame-based {field} (abs)", err)
        np.testing.assert_allclose(getattr(chained, field), ref[field], rtol=1e-10, atol=1e-10, err_msg=field)


@pytest.mark.parametrize("lie", control.LIE_DERIVATIVES)
@pytest.mark.parametrize("name", PATH_NAMES)
def test_lie_derivatives_and_omega_match_finite_differences(name, lie):
    _, _, _, ref, lib = _numbers(name)
    cmd = lib[lie]
    chained = cmd.chained
    for field in ("a11", "a12"):
        a, b = getattr(chained, field), ref[field]
        err = _rel_err(a, b, 1e-9 * np.max(np.abs(b)))
        _record(f"finite difference {field} (rel)", err)
        assert np.all(err <= 1e-7), (field, err.max())
    np.testing.assert_allclose(cmd.u2, ref["u2"], rtol=1e-9, atol=1e-12)
    err = _rel_err(cmd.omega_raw, ref["omega"], 0.0)
    _record("finite difference omega_raw (rel)", err)
    np.testing.assert_allclose(cmd.omega_raw, ref["omega"], rtol=1e-6)
    # saturation "none": the command is the raw quotient; the limit is omega_max.
    np.testing.assert_array_equal(cmd.omega, cmd.omega_raw)
    np.testing.assert_array_equal(cmd.limit, OMEGA_MAX)


# --------------------------------------------------------------------------------------
# 4. Guards at the singular states
# --------------------------------------------------------------------------------------

_LINE_X = dict(start=[0.0, 0.0, 0.0], direction=[1.0, 0.0, 0.0], length=100.0)
# Same treedef and shapes: a curved Bezier that starts along x, and a collinear
# (straight) Bezier along a tilted direction, with non-uniform speed.
_BEZ_CURVED = [[0.0, 0.0, 0.0], [30.0, 0.0, 0.0], [60.0, 8.0, 3.0], [100.0, 20.0, 10.0]]
_DIR = np.array([1.0, 0.3, -0.2])
_BEZ_STRAIGHT = [list(k * _DIR) for k in (0.0, 30.0, 70.0, 100.0)]


def _line_guard_states():
    e = 1e-8
    return np.array([
        [40.0, 2.0, 1.0, 0.3, 1e-6],   # theta = 1e-6
        [40.0, 2.0, 1.0, 0.7, 0.0],    # theta = 0 exactly
        [40.0, 0.0, 0.0, 0.0, 0.0],    # on the path, aligned (theta = 0)
        [40.0, 0.0, 0.0, 1.0, 0.4],    # on the path, misaligned
        [40.0, e, 0.0, 0.5, 0.3],      # a11 tiny: 1e-8 mm off, misaligned
        [40.0, 0.0, e, math.pi / 2, 0.05],  # 1e-8 mm off, heading away from the path
        [40.0, 0.0, -e, math.pi / 2, 1e-6],  # 1e-8 mm off, nearly aligned
        [40.0, 5e-10, 0.0, 0.3, 0.3],  # inside the dead zone (1e-9 mm)
        [40.0, 3.0, -2.0, 2.0, 0.3],   # generic
        [40.0, 0.2, 0.1, 0.3, 0.02],   # generic, near the path
    ])


def _de_casteljau(control_points, u):
    """Point and derivative of a Bezier curve, in NumPy (P' = n * curve of the differences)."""
    cp = np.asarray(control_points, float)

    def curve(points):
        while len(points) > 1:
            points = points[:-1] + u * (points[1:] - points[:-1])
        return points[0]

    return curve(cp), (len(cp) - 1) * curve(np.diff(cp, axis=0))


def _bezier_guard_cases():
    """(control points, state) pairs; the curved and the collinear Bezier share the treedef."""
    p0, _ = _de_casteljau(_BEZ_CURVED, 0.05)
    p1, t1 = _de_casteljau(_BEZ_CURVED, 0.5)
    t1 = _unit(t1)
    n1 = _unit(np.cross(t1, [0.0, 0.0, 1.0]))  # a unit vector orthogonal to the tangent
    th_t, ph_t = math.acos(t1[0]), math.atan2(t1[2], t1[1])
    cases = [
        (_BEZ_CURVED, np.concatenate([p0 + [0.0, 1.0, 0.5], [0.4, 1e-6]])),  # theta = 1e-6
        (_BEZ_CURVED, np.concatenate([p0 + [0.0, 1.0, 0.5], [0.4, 0.0]])),   # theta = 0
        (_BEZ_CURVED, np.concatenate([p1, [ph_t, th_t]])),                  # on the path, aligned
        (_BEZ_CURVED, np.concatenate([p1, [ph_t + 1.0, th_t + 0.3]])),      # on the path, misaligned
        (_BEZ_CURVED, np.concatenate([p1 + 1e-8 * n1, [ph_t, th_t]])),      # a11 tiny, aligned
        (_BEZ_CURVED, np.concatenate([p1 + 1e-8 * n1, [ph_t + 0.5, th_t - 0.1]])),
        (_BEZ_CURVED, np.concatenate([p1 + 2.0 * n1, [ph_t + 0.5, th_t + 0.1]])),  # generic
    ]
    s0, _ = _de_casteljau(_BEZ_STRAIGHT, 0.4)
    d = _unit(_DIR)
    perp = _unit(np.cross(d, [0.0, 0.0, 1.0]))
    th_d, ph_d = math.acos(d[0]), math.atan2(d[2], d[1])
    cases += [
        (_BEZ_STRAIGHT, np.concatenate([s0, [ph_d, th_d]])),                     # on the path, aligned
        (_BEZ_STRAIGHT, np.concatenate([s0, [ph_d - 0.7, th_d + 0.2]])),         # on the path, misaligned
        (_BEZ_STRAIGHT, np.concatenate([s0 + 1e-8 * perp, [ph_d - 0.7, th_d]])),  # a11 tiny
        (_BEZ_STRAIGHT, np.concatenate([s0 + 3.0 * perp, [ph_d + 0.3, th_d + 0.1]])),  # generic
        (_BEZ_STRAIGHT, np.concatenate([s0 + 3.0 * perp, [0.3, 1e-6]])),        # theta = 1e-6
    ]
    cps = np.asarray([c for c, _ in cases])
    qs = np.asarray([q for _, q in cases])
    return cps, qs


_SATURATIONS = ("hard", "smooth")


def _omega_and_commands(path, q, k1, k2, kappa_hat, *, lie, saturation):
    """omega for `saturation`, and (aux) the commands of both saturations from the same chained form."""
    u = frenet.project(path, q[:3])
    cmds = {
        s: control.fl_omega(path, q, u, control.FLController(k1, k2, kappa_hat, saturation=s, lie_derivatives=lie), V)
        for s in _SATURATIONS
    }
    return cmds[saturation].omega, cmds


@functools.lru_cache(maxsize=None)
def _guard_fn(lie, saturation, batched_paths):
    """jit(vmap(grad)) of omega w.r.t. path, q, k1, k2 and kappa_hat."""
    f = functools.partial(_omega_and_commands, lie=lie, saturation=saturation)
    grad = jax.grad(f, argnums=(0, 1, 2, 3, 4), has_aux=True)
    return fast_jit(jax.vmap(grad, in_axes=(0 if batched_paths else None, 0, None, None, None)))


def _check_guard_results(cmd):
    omega = np.asarray(cmd.omega)
    assert _tree_finite(cmd)
    assert np.all(np.abs(omega) <= OMEGA_MAX)
    chained = cmd.chained
    distance = np.asarray(chained.distance)
    a11 = np.asarray(chained.a11)
    num = np.asarray(cmd.u2) - np.asarray(chained.a12)
    inside = distance <= 1e-9
    np.testing.assert_array_equal(omega[inside], 0.0)
    # Outside the dead zone, the rotation never drives z3 away from its target
    # rate: a11 omega has the sign of u2 - a12 (or is 0).
    assert np.all(a11 * omega * num >= 0)
    huge = (~inside) & (np.abs(num) > 100 * OMEGA_MAX * np.abs(a11)) & (a11 != 0)
    np.testing.assert_array_equal(omega[huge], OMEGA_MAX * np.sign(num[huge]) * np.sign(a11[huge]))
    # Where a11 = 0 exactly (theta = 0), no rotation helps: the command is 0.
    np.testing.assert_array_equal(omega[(~inside) & (a11 == 0)], 0.0)
    return inside, huge


@functools.lru_cache(maxsize=None)
def _guard_results(kind, lie, saturation):
    if kind == "line":
        return _guard_fn(lie, saturation, False)(paths.Line(**_LINE_X), jnp.asarray(_line_guard_states()),
                                                 K1, K2, KAPPA_HAT)
    cps, qs = _bezier_guard_cases()
    return _guard_fn(lie, saturation, True)(paths.Bezier(control_points=jnp.asarray(cps)), jnp.asarray(qs),
                                            K1, K2, KAPPA_HAT)


# Gradients are taken for one saturation per (path, lie) pair, so that every
# combination is differentiated once; the values are checked for both.
_LINE_PAIRS = [("autodiff", "hard"), ("closed_form", "smooth")]
_BEZIER_PAIRS = [("autodiff", "smooth"), ("closed_form", "hard")]


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
@pytest.mark.parametrize("lie, saturation", _LINE_PAIRS)
def test_guards_line(lie, saturation):
    grads, cmds = _guard_results("line", lie, saturation)
    assert _tree_finite(grads), grads
    for cmd in cmds.values():
        inside, huge = _check_guard_results(cmd)
        np.testing.assert_array_equal(inside, [False, False, True, True, False, False, False, True, False, False])
        # theta = 1e-6 and the 1e-8 mm offsets (misaligned) are saturated by the guard.
        assert huge[0] and huge[4] and huge[5]
        np.testing.assert_array_equal(np.abs(np.asarray(cmd.omega))[[0, 4, 5]], OMEGA_MAX)
        np.testing.assert_array_equal(np.asarray(cmd.chained.a11)[[1, 2]], 0.0)
        np.testing.assert_array_equal(np.asarray(cmd.chained.tube), 1.0)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
@pytest.mark.parametrize("lie, saturation", _BEZIER_PAIRS)
def test_guards_bezier_curved_and_collinear(lie, saturation):
    grads, cmds = _guard_results("bezier", lie, saturation)
    assert _tree_finite(grads), grads
    for cmd in cmds.values():
        inside, huge = _check_guard_results(cmd)
        np.testing.assert_array_equal(
            inside, [False, False, True, True, False, False, False, True, True, False, False, False])
        assert huge[0] and huge[9] and huge[11]
        np.testing.assert_array_equal(np.asarray(cmd.chained.a11)[1], 0.0)
        # The collinear Bezier counts as straight: B = 1 - d.K = 1.
        np.testing.assert_array_equal(np.asarray(cmd.chained.tube)[7:], 1.0)


@pytest.mark.parametrize("kind, pairs", [("line", _LINE_PAIRS), ("bezier", _BEZIER_PAIRS)])
def test_guard_states_autodiff_matches_closed_form(kind, pairs):
    ad = _guard_results(kind, *pairs[0])[1]["hard"].chained
    cf = _guard_results(kind, *pairs[1])[1]["hard"].chained
    for field in ("a11", "a12"):
        a, b = np.asarray(getattr(ad, field)), np.asarray(getattr(cf, field))
        # Relative 1e-8 with an absolute floor for the round-off zeros on the path.
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-14, err_msg=field)
    np.testing.assert_array_equal(ad.z3, cf.z3)


# --------------------------------------------------------------------------------------
# 5. Saturation
# --------------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    # XLA on CPU flushes subnormals to zero: they are not a saturation question.
    omega=st.floats(-1e12, 1e12, allow_nan=False, allow_subnormal=False),
    omega_max=st.floats(0.01, 100.0),
)
def test_saturate_formulas(omega, omega_max):
    hard = float(control.saturate(omega, omega_max, "hard"))
    assert hard == min(max(omega, -omega_max), omega_max)
    smooth = float(control.saturate(omega, omega_max, "smooth"))
    np.testing.assert_allclose(smooth, omega_max * math.tanh(omega / omega_max), rtol=1e-14, atol=1e-300)
    assert abs(smooth) <= omega_max
    assert float(control.saturate(omega, omega_max, "none")) == omega


def test_saturate_smooth_gradient_is_finite_everywhere():
    grad = fast_jit(jax.vmap(jax.grad(lambda w: control.saturate(w, OMEGA_MAX, "smooth"))))
    omegas = jnp.asarray([0.0, 1e-300, 3.0, -25.0, 1e3, -1e6, 1e30, -1e300, 1.7e308])
    g = np.asarray(grad(omegas))
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, 1 - np.tanh(np.asarray(omegas) / OMEGA_MAX) ** 2, rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="kind"):
        control.saturate(1.0, 1.0, "soft")


def test_fl_omega_smooth_is_differentiable_in_gains():
    path = _make("arc")
    q = jnp.asarray(_random_states(path, np.random.default_rng(7), 1, offsets=(2.0, 3.0))[0])
    u = frenet.project(path, q[:3])

    def command(k1, k2):
        ctrl = control.FLController(k1, k2, KAPPA_HAT, saturation="smooth", lie_derivatives="closed_form")
        return control.fl_omega(path, q, u, ctrl, V)

    f = jax.jit(lambda k1, k2: command(k1, k2).omega)  # check_grads nests it: no compiler_options
    cmd = fast_jit(command)(K1, K2)
    # Not beyond the flat part of tanh: the derivative is the one of the quotient.
    assert 1e-3 < abs(float(cmd.omega_raw)) / OMEGA_MAX < 5
    check_grads(f, (K1, K2), order=1, modes=("fwd", "rev"))
    # The chain rule through tanh of the raw quotient (u2 - a12) / a11, du2/dk1 = -u1 z2.
    gk1 = float(jax.grad(f)(K1, K2))
    x = float(cmd.omega_raw) / OMEGA_MAX
    du2_dk1 = -float(cmd.chained.u1) * float(cmd.chained.z2)
    np.testing.assert_allclose(gk1, (1 - math.tanh(x) ** 2) * du2_dk1 / float(cmd.chained.a11), rtol=1e-9)


# --------------------------------------------------------------------------------------
# 6. Drilling limit
# --------------------------------------------------------------------------------------

_DRILL_DISTANCES = (0.0, 0.25, 0.5, 0.999, 1.0, 2.5)
_ARC_X = dict(start=[0.0, 0.0, 0.0], tangent=[1.0, 0.0, 0.0], bend=[0.0, 1.0, 0.0], radius=50.0, length=60.0)


def _drill_states():
    """Tips at known distances from the arc about (0, 50, 0): radius R - dist from the centre."""
    centre = np.array([0.0, 50.0, 0.0])
    states = []
    for k, dist in enumerate(_DRILL_DISTANCES):
        a = 0.5 + 0.05 * k
        p = centre + (50.0 - dist) * np.array([math.sin(a), -math.cos(a), 0.0])
        states.append(np.concatenate([p, [2.5 - 0.4 * k, 0.7]]))
    return np.asarray(states)


def _drill_commands(path, q):
    u = frenet.project(path, q[:3])
    return tuple(
        control.fl_omega(path, q, u, control.FLController(
            K1, K2, KAPPA_HAT, omega_max=OMEGA_MAX, drill_radius=1.0, drill_omega_max=2.0, saturation=s,
            lie_derivatives="closed_form"), V)
        for s in _SATURATIONS
    )


_drill_batch = fast_jit(jax.vmap(_drill_commands, in_axes=(None, 0)))


def test_drilling_limit():
    control.FLController(K1, K2, KAPPA_HAT, drill_radius=1.0, drill_omega_max=2.0).check()
    states = _drill_states()
    dist = np.asarray(_DRILL_DISTANCES)
    expected = 2.0 + (OMEGA_MAX - 2.0) * np.minimum(dist, 1.0)
    np.testing.assert_allclose(expected[2], 6.0, rtol=1e-15)  # 2 + (10 - 2) * 0.5
    hard, smooth = _drill_batch(paths.Arc(**_ARC_X), jnp.asarray(states))
    for saturation, cmd in zip(_SATURATIONS, (hard, smooth)):
        np.testing.assert_allclose(cmd.chained.distance, dist, atol=1e-12)
        np.testing.assert_allclose(cmd.limit, expected, rtol=1e-11)
        omega, raw = np.asarray(cmd.omega), np.asarray(cmd.omega_raw)
        assert np.all(np.abs(omega) <= np.asarray(cmd.limit) * (1 + 1e-15))
        assert omega[0] == 0.0  # on the path: the dead zone
        if saturation == "hard":
            np.testing.assert_allclose(omega[1:], np.clip(raw, -expected, expected)[1:], rtol=1e-12)
            # Some commands are cut to the ramped limit.
            assert np.any(np.abs(raw[1:]) > expected[1:])
        else:
            np.testing.assert_allclose(omega[1:], (expected * np.tanh(raw / expected))[1:], rtol=1e-12)
    # drill_radius = 0 (the default, the FD tests above) leaves the limit at omega_max.


# --------------------------------------------------------------------------------------
# 7. Validation
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(k1=0.0), "k1"),
        (dict(k1=-1.0), "k1"),
        (dict(k2=0.0), "k2"),
        (dict(k2=-0.1), "k2"),
        (dict(kappa_hat=0.0), "kappa_hat"),
        (dict(kappa_hat=-0.01), "kappa_hat"),
        (dict(omega_max=0.0), "omega_max"),
        (dict(omega_max=-5.0), "omega_max"),
        (dict(k1=float("nan")), "k1"),
        (dict(dead_zone=-1e-9), "dead_zone"),
        (dict(drill_radius=-1.0), "drill_radius"),
        (dict(drill_omega_max=-1.0), "drill_omega_max"),
        (dict(saturation="soft"), "saturation"),
        (dict(lie_derivatives="symbolic"), "lie_derivatives"),
        (dict(newton_steps=0), "newton_steps"),
        (dict(newton_steps=2.5), "newton_steps"),
    ],
)
def test_controller_check_rejects(kwargs, field):
    base = dict(k1=K1, k2=K2, kappa_hat=KAPPA_HAT)
    base.update(kwargs)
    with pytest.raises(ValueError, match=field):
        control.FLController(**base).check()


def test_controller_check_accepts_valid():
    ctrl = control.FLController(K1, K2, KAPPA_HAT, dead_zone=0.0, drill_radius=1.0, drill_omega_max=2.0,
                                saturation="smooth", lie_derivatives="closed_form", newton_steps=1)
    assert ctrl.check() is ctrl


def test_chained_form_rejects_bad_input():
    path = _make("arc")
    for shape in [(4,), (6,), (2, 5), ()]:
        with pytest.raises(ValueError, match="shape"):
            control.chained_form(path, jnp.zeros(shape), 0.0, kappa_hat=KAPPA_HAT, v=V)
    with pytest.raises(ValueError, match="lie_derivatives"):
        control.chained_form(path, jnp.asarray([1.0, 2.0, 3.0, 0.1, 0.2]), 0.0, kappa_hat=KAPPA_HAT, v=V,
                             lie_derivatives="numeric")


# --------------------------------------------------------------------------------------
# 8. jit, vmap, float32
# --------------------------------------------------------------------------------------


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_jit_and_vmap_match_plain_calls(rng):
    path = _make("arc")
    states = jnp.asarray(_random_states(path, rng, 3))
    us = _project_batch(path, states[:, :3])
    fields = ("omega", "omega_raw", "u2", "limit")
    chained_fields = ("z2", "z3", "u1", "a11", "a12", "distance")
    # closed form: plain (eager) calls, jit and jit(vmap).
    ctrl = control.FLController(K1, K2, KAPPA_HAT, saturation="hard", lie_derivatives="closed_form")
    plain = [control.fl_omega(path, q, u, ctrl, V) for q, u in zip(states, us)]
    jitted = fast_jit(control.fl_omega)
    batched = fast_jit(jax.vmap(control.fl_omega, in_axes=(None, 0, 0, None, None)))(path, states, us, ctrl, V)
    for k, (q, u) in enumerate(zip(states, us)):
        one = jitted(path, q, u, ctrl, V)
        for field in fields:
            for got in (getattr(one, field), getattr(batched, field)[k]):
                np.testing.assert_allclose(float(got), float(getattr(plain[k], field)), rtol=1e-12, atol=1e-13,
                                           err_msg=field)
        for field in chained_fields:
            np.testing.assert_allclose(float(getattr(batched.chained, field)[k]),
                                       float(getattr(plain[k].chained, field)), rtol=1e-12, atol=1e-13)
    # autodiff: single jitted calls against the jit(vmap) batch of the FD test.
    _, states, us, _, lib = _numbers("arc")
    ctrl = control.FLController(K1, K2, KAPPA_HAT, saturation="none", lie_derivatives="autodiff")
    for k in range(3):
        one = jitted(path, states[k], us[k], ctrl, V)
        for field in fields:
            np.testing.assert_allclose(float(getattr(one, field)), getattr(lib["autodiff"], field)[k],
                                       rtol=1e-12, atol=1e-13, err_msg=field)
        for field in chained_fields:
            np.testing.assert_allclose(float(getattr(one.chained, field)), getattr(lib["autodiff"].chained, field)[k],
                                       rtol=1e-12, atol=1e-13, err_msg=field)


def _both_modes(path, q):
    u = frenet.project(path, q[:3])
    return tuple(
        control.fl_omega(path, q, u, control.FLController(K1, K2, KAPPA_HAT, saturation=s, lie_derivatives=lie), V)
        for lie, s in (("autodiff", "none"), ("closed_form", "none"))
    )


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_float32_smoke():
    f32 = jnp.float32
    path64 = _make("arc")
    path32 = paths.Arc(start=jnp.asarray(path64.start, f32), tangent=jnp.asarray(path64.tangent, f32),
                       bend=jnp.asarray(path64.bend, f32), radius=jnp.asarray(70.0, f32),
                       length=jnp.asarray(50.0, f32))
    q64 = _random_states(path64, np.random.default_rng(3), 1, offsets=(3.0, 5.0))[0]
    q32 = jnp.asarray(q64, f32)
    q64 = jnp.asarray(np.asarray(q32, np.float64))  # the same state in both precisions
    fn = fast_jit(_both_modes)
    out32, out64 = fn(path32, q32), fn(path64, q64)
    for leaf in jax.tree_util.tree_leaves(out32):
        assert leaf.dtype == f32
    assert _tree_finite(out32)
    for c32, c64 in zip(out32, out64):
        for field in ("omega", "omega_raw", "u2"):
            np.testing.assert_allclose(float(getattr(c32, field)), float(getattr(c64, field)), rtol=1e-3,
                                       err_msg=field)
        for field in ("z2", "z3", "u1", "a11", "a12"):
            a, b = float(getattr(c32.chained, field)), float(getattr(c64.chained, field))
            _record(f"float32 vs float64 {field} (rel)", abs(a - b) / abs(b))
            np.testing.assert_allclose(a, b, rtol=1e-3, err_msg=field)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
@pytest.mark.parametrize("lie", ["autodiff", "closed_form"])
def test_exactly_symmetric_planar_state_still_rotates(lie):
    """a11 = 0 exactly off the path while rotation acts (planar motion in the path's plane):
    the command must not be 0, or the needle would never leave the plane of symmetry."""
    line = paths.Line(start=[0.0, 0.0, 0.0], direction=[1.0, 0.0, 0.0], length=140.0)
    controller = control.FLController(k1=25.0, k2=10.0, kappa_hat=0.0022, lie_derivatives=lie)
    # One program per dtype, the projection included; the theta = 0 case below reuses the float64 one.
    command = fast_jit(lambda line, q, ctrl: control.fl_omega(line, q, frenet.project(line, q[:3]), ctrl, 1.0))
    cast = {dtype: (lambda tree, dtype=dtype: jax.tree.map(lambda x: jnp.asarray(x, dtype), tree))
            for dtype in (jnp.float32, jnp.float64)}
    for dtype in (jnp.float32, jnp.float64):
        q = jnp.array([10.0, 0.5, 0.0, 0.0, 0.05], dtype)
        cmd = command(cast[dtype](line), q, cast[dtype](controller))
        assert float(cmd.chained.a11) == 0.0
        assert abs(float(cmd.omega)) == pytest.approx(10.0)
    # theta = 0: rotation cannot act, so no rotation is commanded.
    q = jnp.array([10.0, 0.5, 0.0, 0.0, 0.0])
    cmd = command(cast[jnp.float64](line), q, cast[jnp.float64](controller))
    assert float(cmd.omega) == 0.0


def test_damped_inversion_is_smooth_across_a11_zero():
    """damping > 0: omega = (u2 - a12) a11 / (a11^2 + eps^2), continuous where the exact law jumps."""
    line = paths.Line(start=[0.0, 0.0, 0.0], direction=[1.0, 0.0, 0.0], length=140.0)
    exact = control.FLController(k1=25.0, k2=10.0, kappa_hat=0.0022, saturation="none", lie_derivatives="closed_form")
    damped = control.FLController(k1=25.0, k2=10.0, kappa_hat=0.0022, saturation="none",
                                  lie_derivatives="closed_form", damping=0.01)
    command = fast_jit(lambda q, c: control.fl_omega(line, q, frenet.project(line, q[:3]), c, 1.0))
    # Turning phi moves a11 through 0 (near phi = 0.95 for this state).
    commands = [command(jnp.array([10.0, 0.5, 0.7, phi, 0.3]), damped) for phi in np.linspace(0.85, 1.05, 81)]
    a11 = np.array([float(c.chained.a11) for c in commands])
    omega = np.array([float(c.omega) for c in commands])
    numerator = np.array([float(c.u2 - c.chained.a12) for c in commands])
    assert a11.min() < 0 < a11.max()
    assert np.all(np.isfinite(omega))
    # x / (x^2 + eps^2) is 1/eps^2-Lipschitz: no jump where a11 changes sign.
    bound = np.abs(numerator).max() / 0.01**2 * np.abs(np.diff(a11)) + np.abs(np.diff(numerator)) / 0.02
    assert np.all(np.abs(np.diff(omega)) <= 1.1 * bound)
    # Far from a11 = 0 (|a11| >> eps) the damped law is the exact one.
    q = jnp.array([10.0, 0.5, 0.7, 0.1, 0.3])
    c_exact, c_damped = command(q, exact), command(q, damped)
    a11 = float(c_exact.chained.a11)
    assert abs(a11) > 0.05
    np.testing.assert_allclose(float(c_damped.omega), float(c_exact.omega), rtol=(0.01 / a11) ** 2 * 2)
    with pytest.raises(ValueError, match="`damping`"):
        control.FLController(k1=1.0, k2=1.0, kappa_hat=0.002, damping=-1.0).check()
