"""Tests of :mod:`jneedle.frenet`: projection, path frame and path-relative errors.

Every reference here is independent of the library: the paths are re-evaluated
in NumPy from their own closed forms (line, circle, helix about its axis, and
Bernstein polynomials for Bezier curves), closest points are found by dense
sampling refined with ``scipy.optimize.brentq``, rotations are built in NumPy,
and the time derivatives of eq. (11) and (13) are checked against finite
differences of the exact zero-order-hold motion of ``model.step``.
"""

from __future__ import annotations

import dataclasses
import math
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.optimize
import scipy.special
from jax.test_util import check_grads

from jneedle import frenet, model, paths
from _reference import rx, ry, rz  # noqa: E402

# --------------------------------------------------------------------------------------
# Independent NumPy references
# --------------------------------------------------------------------------------------


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _perp_unit(v, d):
    """Unit part of v orthogonal to the unit vector d."""
    v = np.asarray(v, float)
    w = v - np.dot(v, d) * d
    return w / np.linalg.norm(w)




class RefLine:
    def __init__(self, start, direction, length):
        self.start, self.d, self.length = np.asarray(start, float), _unit(direction), float(length)
        self.domain = (0.0, self.length)

    def point(self, u):
        u = np.asarray(u, float)
        return self.start + u[..., None] * self.d

    def deriv(self, u):
        u = np.asarray(u, float)
        return np.broadcast_to(self.d, u.shape + (3,))


class RefArc:
    """Circle of radius R about the centre start + R n0 (n0: unit part of bend orthogonal to t0)."""

    def __init__(self, start, tangent, bend, radius, length):
        self.start = np.asarray(start, float)
        self.t0 = _unit(tangent)
        self.n0 = _perp_unit(bend, self.t0)
        self.radius, self.length = float(radius), float(length)
        self.centre = self.start + self.radius * self.n0
        self.domain = (0.0, self.length)

    def point(self, u):
        a = np.asarray(u, float)[..., None] / self.radius
        return self.centre + self.radius * (np.sin(a) * self.t0 - np.cos(a) * self.n0)

    def deriv(self, u):
        a = np.asarray(u, float)[..., None] / self.radius
        return np.cos(a) * self.t0 + np.sin(a) * self.n0


class RefHelix:
    """Circular helix C + r (cos phi e1 + sin phi e2) + h phi a, parametrized by arc length.

    Curvature r / (r^2 + h^2), torsion h / (r^2 + h^2), arc length per radian sqrt(r^2 + h^2).
    """

    def __init__(self, centre, e1, e2, a, r, h, length):
        self.centre, self.e1, self.e2, self.a = (np.asarray(x, float) for x in (centre, e1, e2, a))
        self.r, self.h, self.length = float(r), float(h), float(length)
        self.per_radian = math.hypot(self.r, self.h)
        self.domain = (0.0, self.length)
        self.curvature = self.r / self.per_radian**2
        self.torsion = self.h / self.per_radian**2

    @classmethod
    def from_axis(cls, start, axis, side, tangent_angle, curvature, length):
        # Tangent at phi = 0 is proportional to r e2 + h a, so e2 = side and
        # tan(alpha) = r / h; right-handed: a = e1 x e2, hence e1 = e2 x a.
        a = _unit(axis)
        e2 = _perp_unit(side, a)
        e1 = np.cross(e2, a)
        sa, ca = math.sin(tangent_angle), math.cos(tangent_angle)
        r = sa * sa / curvature
        h = sa * ca / curvature
        return cls(np.asarray(start, float) - r * e1, e1, e2, a, r, h, length)

    @classmethod
    def from_frame(cls, start, tangent, normal, curvature, torsion, length):
        # Given t0, n0, c, tau: r = c / w^2, h = tau / w^2 (w^2 = c^2 + tau^2), the
        # normal at phi = 0 is -e1 (it points to the axis), and the axis a is the
        # unit vector with a.t0 = h / sqrt(r^2 + h^2) = tau / w, a.n0 = 0, a.b0 = c / w.
        t0 = _unit(tangent)
        n0 = _perp_unit(normal, t0)
        b0 = np.cross(t0, n0)
        w = math.hypot(curvature, torsion)
        r, h = curvature / w**2, torsion / w**2
        a = (torsion * t0 + curvature * b0) / w
        e1 = -n0
        e2 = np.cross(a, e1)
        return cls(np.asarray(start, float) + r * n0, e1, e2, a, r, h, length)

    def _phi(self, u):
        return np.asarray(u, float)[..., None] / self.per_radian

    def point(self, u):
        phi = self._phi(u)
        return self.centre + self.r * (np.cos(phi) * self.e1 + np.sin(phi) * self.e2) + self.h * phi * self.a

    def deriv(self, u):
        phi = self._phi(u)
        return (self.r * (-np.sin(phi) * self.e1 + np.cos(phi) * self.e2) + self.h * self.a) / self.per_radian

    def toward_axis(self, u):
        phi = self._phi(u)
        return -(np.cos(phi) * self.e1 + np.sin(phi) * self.e2)


class RefBezier:
    """Bezier curve by Bernstein polynomials (scipy.special.comb)."""

    def __init__(self, control_points):
        self.cp = np.asarray(control_points, float)
        self.n = len(self.cp) - 1
        self.domain = (0.0, 1.0)

    @staticmethod
    def _bernstein_sum(points, u):
        m = len(points) - 1
        u = np.asarray(u, float)[..., None]
        out = 0.0
        for i in range(m + 1):
            out = out + scipy.special.comb(m, i) * u**i * (1 - u) ** (m - i) * points[i]
        return out

    def _diff_points(self, order):
        points, factor = self.cp, 1.0
        for k in range(order):
            factor *= self.n - k
            points = np.diff(points, axis=0)
        return factor * points

    def derivative(self, u, order):
        if order > self.n:
            return np.zeros(np.shape(u) + (3,))
        return self._bernstein_sum(self._diff_points(order), u)

    def point(self, u):
        return self.derivative(u, 0)

    def deriv(self, u):
        return self.derivative(u, 1)

    def curvature_torsion(self, u):
        d1, d2, d3 = (self.derivative(u, k) for k in (1, 2, 3))
        cross = np.cross(d1, d2)
        c = np.linalg.norm(cross) / np.linalg.norm(d1) ** 3
        tau = np.dot(cross, d3) / np.dot(cross, cross)
        return c, tau

    def arc_length(self, u):
        value, _ = scipy.integrate.quad(lambda w: np.linalg.norm(self.deriv(w)), 0.0, u, epsabs=1e-13, epsrel=1e-13)
        return value


def brute_force_closest(ref, p, num=20001):
    """Global closest point of ``ref`` to ``p`` by dense sampling and brentq refinement.

    Returns ``(u, distance, minima)`` with ``minima`` the sorted list of
    ``(distance, u)`` of every refined local minimum (endpoints included).
    """
    p = np.asarray(p, float)
    lo, hi = ref.domain
    grid = np.linspace(lo, hi, num)
    d2 = np.sum((ref.point(grid) - p) ** 2, axis=-1)

    def slope(u):
        return float(np.dot(ref.point(u) - p, ref.deriv(u)))

    def root(a, b):
        return scipy.optimize.brentq(slope, a, b, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=200)

    def refine(k):
        if k == 0:
            return lo if slope(lo) >= 0 else root(grid[0], grid[1])
        if k == num - 1:
            return hi if slope(hi) <= 0 else root(grid[-2], grid[-1])
        a, m, b = grid[k - 1], grid[k], grid[k + 1]
        fa, fm, fb = slope(a), slope(m), slope(b)
        if fm == 0:
            return m
        if fa <= 0 <= fb and fm < 0:
            return root(m, b)
        if fa <= 0 <= fb:
            return root(a, m)
        return m  # not reached for a smooth isolated minimum

    left = np.concatenate([[np.inf], d2[:-1]])
    right = np.concatenate([d2[1:], [np.inf]])
    candidates = np.nonzero((d2 <= left) & (d2 <= right))[0]
    minima = []
    for k in candidates:
        u = refine(int(k))
        minima.append((float(np.linalg.norm(ref.point(u) - p)), float(u)))
    minima.sort()
    return minima[0][1], minima[0][0], minima


# --------------------------------------------------------------------------------------
# The paths under test, each with its independent reference
# --------------------------------------------------------------------------------------

_ARC_TANGENT_ANGLE = math.asin(70 / 130)
_BEZIER3 = [[0.0, 0.0, 0.0], [40.0, 5.0, 2.0], [90.0, 25.0, -10.0], [140.0, 20.0, 15.0]]
_BEZIER5 = [
    [0.0, 0.0, 0.0],
    [25.0, 3.0, 1.0],
    [55.0, -8.0, 10.0],
    [85.0, 10.0, 18.0],
    [115.0, 30.0, 5.0],
    [140.0, 22.0, -6.0],
]


def _arrays(path):
    """The path with every leaf a float64 JAX array (one jit signature per path type)."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), path)


def _make(name):
    """(library path with array leaves, NumPy reference) for a named test path."""
    path, ref = _make_raw(name)
    return _arrays(path), ref


def _make_raw(name):
    if name == "line":
        kw = dict(start=[1.0, -2.0, 3.0], direction=[2.0, 0.5, -0.3], length=140.0)
        return paths.Line(**kw), RefLine(**kw)
    if name == "arc":
        a = _ARC_TANGENT_ANGLE
        kw = dict(
            start=[0.0, 0.0, 0.0],
            tangent=[math.cos(a), math.sin(a), 0.05],
            bend=[math.sin(a), -math.cos(a), 0.3],
            radius=130.0,
            length=140.0,
        )
        return paths.Arc(**kw), RefArc(**kw)
    if name == "helix":  # the paper's scenario 3
        kw = dict(start=[0.0, 0.0, 0.0], axis=[1.0, 0.0, 0.0], side=[0.0, 1.0, 0.0], tangent_angle=0.1,
                  curvature=1 / 600, length=140.0)
        return paths.Helix.from_axis(**kw), RefHelix.from_axis(**kw)
    if name == "tight_helix":
        kw = dict(start=[2.0, 1.0, -1.0], axis=[1.0, 0.2, -0.1], side=[0.0, 0.3, 1.0], tangent_angle=0.7,
                  curvature=0.02, length=140.0)
        return paths.Helix.from_axis(**kw), RefHelix.from_axis(**kw)
    if name == "left_helix":  # the plain constructor, negative torsion
        kw = dict(start=[0.0, 1.0, 0.0], tangent=[1.0, 0.3, 0.2], normal=[0.0, 1.0, -0.5], curvature=0.01,
                  torsion=-0.008, length=140.0)
        return paths.Helix(**kw), RefHelix.from_frame(**kw)
    if name == "bezier3":
        return paths.Bezier(control_points=_BEZIER3), RefBezier(_BEZIER3)
    if name == "bezier5":
        return paths.Bezier(control_points=_BEZIER5), RefBezier(_BEZIER5)
    raise KeyError(name)


ALL_PATHS = ["line", "arc", "helix", "tight_helix", "left_helix", "bezier3", "bezier5"]

# Jitted entry points shared by the tests: one compilation per path type, since
# compiling (derivatives of) path_errors takes seconds. The path is an argument,
# so its leaves are traced; plain (eager) calls are compared with these in sec. 6.
_project = jax.jit(frenet.project, static_argnames=("newton_steps", "num_samples"))
_frame = jax.jit(frenet.frame)
_step = jax.jit(model.step)
_arc_length = jax.jit(lambda path, u: path.arc_length(u))

FIELDS = ("u", "s", "dn", "db", "distance", "phi_e", "psi_e", "theta_e")
_ANGLES = np.array([f in ("phi_e", "psi_e", "theta_e") for f in FIELDS])


def _error_vector(path, q, u_guess=None):
    err = frenet.path_errors(path, q, u_guess)
    return jnp.stack([getattr(err, f) for f in FIELDS])


_error_vec = jax.jit(_error_vector)
_error_jac_rev = jax.jit(jax.jacrev(_error_vector, argnums=(0, 1)))
_project_grad_tip = jax.jit(jax.grad(lambda path, p: frenet.project(path, p), argnums=1))


def _errors(path, q):
    """path_errors (jitted, cold start) as a namespace of Python floats."""
    return types.SimpleNamespace(**dict(zip(FIELDS, np.asarray(_error_vec(path, jnp.asarray(q)), float).tolist())))


def _state(p, angles=(0.0, 0.0)):
    return jnp.asarray(np.concatenate([np.asarray(p, float), np.asarray(angles, float)]))


def _random_unit(rng, size=None):
    v = rng.normal(size=(3,) if size is None else (size, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _param_step(ref, u, mm):
    """Parameter change that moves about ``mm`` along the path from ``u``."""
    return mm / float(np.linalg.norm(ref.deriv(u)))


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


_WORST = {}


def _record(key, value):
    _WORST[key] = max(_WORST.get(key, 0.0), float(value))


@pytest.fixture(scope="module", autouse=True)
def _print_worst():
    """Prints the worst measured errors (visible with ``pytest -s``)."""
    yield
    if _WORST:
        print("\nworst errors in test_frenet:")
        for key, value in sorted(_WORST.items()):
            print(f"  {key}: {value:.3e}")


# --------------------------------------------------------------------------------------
# 1. Projection against brute force
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ALL_PATHS)
def test_projection_matches_brute_force(name, rng):
    path, ref = _make(name)
    lo, hi = ref.domain
    num_tips = 24
    # Tips within 20 mm of random points of the path, in random 3D directions.
    anchors = rng.uniform(lo, hi, num_tips)
    tips = ref.point(anchors) + rng.uniform(0, 20, (num_tips, 1)) * _random_unit(rng, num_tips)
    for p in tips:
        u_true, d_true, minima = brute_force_closest(ref, p)
        # Two (nearly) equally distant closest points: only the distance is defined.
        ambiguous = len(minima) > 1 and minima[1][0] - minima[0][0] < 1e-6
        # A warm start a few mm from the answer.
        u_warm = float(np.clip(u_true + _param_step(ref, u_true, rng.uniform(-3, 3)), lo, hi))
        for label, u_guess in (("cold", None), ("warm", u_warm)):
            u = float(_project(path, jnp.asarray(p), u_guess))
            assert lo <= u <= hi
            d = np.linalg.norm(ref.point(u) - p)
            assert abs(d - d_true) <= 1e-9, (name, label, p, u, u_true, d, d_true, minima[:3])
            _record("projection distance error (mm)", abs(d - d_true))
            if not ambiguous:
                gap = np.linalg.norm(ref.point(u) - ref.point(u_true))
                assert gap <= 1e-9, (name, label, p, u, u_true, gap, minima[:3])
                _record("projection point error (mm)", gap)
        err = _errors(path, _state(p))
        assert abs(err.distance - d_true) <= 1e-9
        _record("path_errors.distance error (mm)", abs(err.distance - d_true))


def test_projection_near_a_helix_axis(rng):
    """Tips within 2 mm of the axis of a multi-turn helix (radius r = 17.4 mm, 1.2 turns).

    With phi the helix angle, |p - P|^2 / 2 = const - r delta cos(phi - phi_p) + h^2 (phi - phi_z)^2 / 2
    for a tip at distance delta from the axis (h = 6.75 mm/rad): strictly convex in phi
    for delta < h^2 / r = 2.6 mm, so the closest point (15-20 mm away) is unique. But
    f''(u) = |P'|^2 + (P - p).P'' there is small, down to (h^2 - r delta) / (r^2 + h^2):
    0.08 at delta = 1 mm, 0.03 at delta = 2 mm. The projection must still converge to
    round-off with the default Newton steps.
    """
    kw = dict(start=[0.0, 0.0, 0.0], axis=[1.0, 0.0, 0.0], side=[0.0, 1.0, 0.0], tangent_angle=1.2,
              curvature=0.05, length=140.0)
    path, ref = _arrays(paths.Helix.from_axis(**kw)), RefHelix.from_axis(**kw)
    axial_length = ref.h * ref.length / ref.per_radian
    # Deterministic tips: by symmetry the closest point is exactly u = 70.
    phi0 = 70.0 / ref.per_radian
    radial = math.cos(phi0) * ref.e1 + math.sin(phi0) * ref.e2
    tips = [ref.centre + ref.h * phi0 * ref.a - delta * radial for delta in (0.0, 1.0, 2.0)]
    tips += [ref.centre + rng.uniform(0.1, 0.9) * axial_length * ref.a + rng.uniform(0, 2) * _random_unit(rng)
             for _ in range(12)]
    failures = []
    for k, p in enumerate(tips):
        u_true, d_true, minima = brute_force_closest(ref, p)
        if k < 3:
            np.testing.assert_allclose(u_true, 70.0, atol=1e-9)
        ambiguous = len(minima) > 1 and minima[1][0] - minima[0][0] < 1e-6
        for u_guess in (None, u_true + 3.0):
            u = float(_project(path, jnp.asarray(p), u_guess))
            d = np.linalg.norm(ref.point(u) - p)
            gap = 0.0 if ambiguous else np.linalg.norm(ref.point(u) - ref.point(u_true))
            _record("near-axis projection point error (mm)", gap)
            _record("near-axis projection distance error (mm)", abs(d - d_true))
            if max(gap, abs(d - d_true)) > 1e-9:
                failures.append(f"p={np.round(p, 6).tolist()} u_guess={u_guess}: u={u:.9f} vs {u_true:.9f}, "
                                f"point off {gap:.2e} mm, distance off {d - d_true:.2e} mm")
    assert not failures, "projection not converged near the helix axis:\n" + "\n".join(failures)


def test_projection_with_equidistant_points():
    """Tip at the centre of an arc: every point is closest; only the distance is defined."""
    path, ref = _make("arc")
    for u_guess in (None, 12.0, 130.0):
        u = float(_project(path, jnp.asarray(ref.centre), u_guess))
        assert 0.0 <= u <= 140.0
        np.testing.assert_allclose(np.linalg.norm(ref.point(u) - ref.centre), 130.0, rtol=0, atol=1e-9)
    err = _errors(path, _state(ref.centre, (0.1, 0.2)))
    assert all(np.isfinite(list(vars(err).values()))) and abs(err.distance - 130.0) <= 1e-9


@pytest.mark.parametrize("name", ALL_PATHS)
def test_projection_clamps_beyond_the_ends(name, rng):
    path, ref = _make(name)
    lo, hi = ref.domain
    for end, sign in ((lo, -1.0), (hi, 1.0)):
        t_end = _unit(ref.deriv(end))
        for _ in range(4):
            lateral = _perp_unit(rng.normal(size=3), t_end) * rng.uniform(0, 10)
            p = ref.point(end) + sign * rng.uniform(1, 20) * t_end + lateral
            u_true, d_true, _ = brute_force_closest(ref, p)
            assert u_true == end
            for u_guess in (None, end - sign * _param_step(ref, end, 3.0)):
                u = float(_project(path, jnp.asarray(p), u_guess))
                assert u == end, (name, p, u, end)
            err = _errors(path, _state(p))
            assert err.u == end
            assert abs(err.distance - d_true) <= 1e-9
            # dn, db are the components orthogonal to the end tangent only.
            np.testing.assert_allclose(math.hypot(err.dn, err.db), np.linalg.norm(lateral), atol=1e-9)


@pytest.mark.parametrize("name", ["bezier3", "bezier5"])
def test_bezier_arc_length_matches_quadrature(name, rng):
    path, ref = _make(name)
    for u in [0.0, 1.0, *rng.uniform(0, 1, 4)]:
        np.testing.assert_allclose(float(_arc_length(path, u)), ref.arc_length(u), rtol=1e-12, atol=1e-10)
    for _ in range(3):
        u0 = rng.uniform(0.1, 0.9)
        p = ref.point(u0) + 5 * _perp_unit(rng.normal(size=3), _unit(ref.deriv(u0)))
        err = _errors(path, _state(p))
        u_true, _, _ = brute_force_closest(ref, p)
        np.testing.assert_allclose(err.s, ref.arc_length(u_true), rtol=1e-12, atol=1e-9)


# --------------------------------------------------------------------------------------
# 2. Differentiability against central finite differences
# --------------------------------------------------------------------------------------


def _central_fd(f, x, h, angles=None):
    """Central-difference Jacobian of f (NumPy in, NumPy out); angle outputs unwrapped."""
    x = np.asarray(x, float)
    f0 = np.atleast_1d(np.asarray(f(x), float))
    jac = np.zeros(f0.shape + x.shape)
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = h
        diff = np.atleast_1d(np.asarray(f(x + e))) - np.atleast_1d(np.asarray(f(x - e)))
        if angles is not None:
            diff = np.where(angles, _wrap(diff), diff)
        jac[(...,) + idx] = diff / (2 * h)
    return jac


def _interior_tip(ref, rng, offset=6.0):
    lo, hi = ref.domain
    u0 = lo + rng.uniform(0.25, 0.75) * (hi - lo)
    return ref.point(u0) + offset * _perp_unit(rng.normal(size=3), _unit(ref.deriv(u0)))


def _assert_jac_close(jac, fd, key, rtol=1e-6, atol_factor=1e-8):
    scale = max(float(np.abs(fd).max()), 1e-300)
    np.testing.assert_allclose(jac, fd, rtol=rtol, atol=atol_factor * scale)
    _record(key, np.abs(jac - fd).max() / scale)


@pytest.mark.parametrize("name", ["line", "arc", "tight_helix", "left_helix", "bezier3", "bezier5"])
def test_project_gradient_wrt_tip(name, rng):
    path, ref = _make(name)
    p = _interior_tip(ref, rng, offset=5.0)
    grad = np.asarray(_project_grad_tip(path, jnp.asarray(p)))
    # Against central differences of the library and of the independent brute-force projection.
    fd = _central_fd(lambda x: _project(path, jnp.asarray(x)), p, 1e-4)[0]
    _assert_jac_close(grad, fd, "project grad vs FD (rel)")
    fd_ref = _central_fd(lambda x: brute_force_closest(ref, x, num=2001)[0], p, 1e-4)[0]
    _assert_jac_close(grad, fd_ref, "project grad vs brute-force FD (rel)")


@pytest.mark.parametrize("name", ["line", "arc", "bezier3"])
def test_path_errors_gradient_wrt_state(name, rng):
    path, ref = _make(name)
    q = _state(_interior_tip(ref, rng, offset=5.0), (0.7, 0.35))
    # Every field of path_errors w.r.t. the state: reverse mode vs central differences.
    _, jac_q = _error_jac_rev(path, q)
    fd = _central_fd(lambda x: _error_vec(path, jnp.asarray(x)), np.asarray(q), 1e-5, _ANGLES)
    _assert_jac_close(np.asarray(jac_q), fd, "path_errors grad wrt state vs FD (rel)")
    np.testing.assert_allclose(np.asarray(jac_q)[0, :3], np.asarray(_project_grad_tip(path, q[:3])), rtol=1e-12)


def test_check_grads_project_on_helix(rng):
    path, ref = _make("helix")
    p = jnp.asarray(_interior_tip(ref, rng, offset=3.0))
    check_grads(lambda p: _project(path, p), (p,), order=1, modes=("fwd", "rev"), eps=1e-4)


@pytest.mark.slow
def test_check_grads_path_errors_forward_and_reverse(rng):
    path, ref = _make("tight_helix")
    q = _state(_interior_tip(ref, rng, offset=3.0), (0.3, 0.12))
    check_grads(lambda q: _error_vec(path, q), (q,), order=1, modes=("fwd", "rev"), eps=1e-5)


def _leaf_gradient_check(path, field, q, h, rows=None):
    """d(path_errors fields)/d(one path leaf): reverse mode against central differences."""
    jac_path, _ = _error_jac_rev(path, q)
    jac = np.asarray(getattr(jac_path, field))
    leaf = np.asarray(getattr(path, field), float)
    fd = _central_fd(lambda x: _error_vec(dataclasses.replace(path, **{field: jnp.asarray(x)}), q), leaf, h, _ANGLES)
    rows = slice(None) if rows is None else list(rows)
    _assert_jac_close(jac[rows], fd[rows], "path-leaf grad vs FD (rel)")
    return jac


def test_gradient_wrt_arc_radius(rng):
    path, ref = _make("arc")
    q = _state(_interior_tip(ref, rng), (0.2, 0.5))
    jac = _leaf_gradient_check(path, "radius", q, 1e-3)
    assert np.all(np.abs(jac[[0, 2, 3, 4, 7]]) > 0)
    _leaf_gradient_check(path, "bend", q, 1e-6)


def test_gradient_wrt_bezier_control_points(rng):
    path, ref = _make("bezier3")
    q = _state(_interior_tip(ref, rng, offset=4.0), (0.1, 0.2))
    jac = _leaf_gradient_check(path, "control_points", q, 1e-4)
    assert np.all(np.isfinite(jac)) and np.abs(jac[0]).max() > 0


def test_gradient_wrt_line_direction_and_length(rng):
    path, ref = _make("line")
    p = _interior_tip(ref, rng)
    jac = _leaf_gradient_check(path, "direction", _state(p, (0.4, 0.3)), 1e-5)
    # Analytic: u = (p - start).d/|d|  =>  du/dd = (p - start - u dhat)/|d|.
    rel = p - ref.start
    np.testing.assert_allclose(jac[0], (rel - (rel @ ref.d) * ref.d) / np.linalg.norm(path.direction), rtol=1e-10)
    # A tip beyond the end: u = length, so du/dlength = 1 and the distance follows the end point.
    p_far = ref.point(140.0) + 7.0 * ref.d + 3.0 * _perp_unit([0.0, 0.0, 1.0], ref.d)
    end = ref.point(140.0)
    jac = _leaf_gradient_check(path, "length", _state(p_far, (0.4, 0.3)), 1e-4, rows=range(5))
    np.testing.assert_allclose(jac[0], 1.0, rtol=1e-12)
    np.testing.assert_allclose(jac[4], -np.dot(p_far - end, ref.d) / np.linalg.norm(p_far - end), rtol=1e-10)
    # With a warm start too (project alone).
    du_dlength = jax.grad(lambda L: _project(dataclasses.replace(path, length=L), jnp.asarray(p_far), 130.0))
    np.testing.assert_allclose(float(du_dlength(path.length)), 1.0, rtol=1e-12)


# --------------------------------------------------------------------------------------
# 3. Round trip: p = P(u) + dn n + db b and R_N = [t n b] Rz Ry Rx
# --------------------------------------------------------------------------------------


def _random_state_near(ref, rng, max_offset=10.0, max_angle=0.5, min_offset=0.0, margin=0.15):
    """A state whose tip is near an interior point and whose heading is near the tangent."""
    lo, hi = ref.domain
    u0 = lo + rng.uniform(margin, 1 - margin) * (hi - lo)
    t = _unit(ref.deriv(u0))
    p = ref.point(u0) + rng.uniform(min_offset, max_offset) * _perp_unit(rng.normal(size=3), t)
    # Heading: t tilted by up to max_angle toward a random direction orthogonal to it.
    tilt = rng.uniform(0, max_angle)
    e = math.cos(tilt) * t + math.sin(tilt) * _perp_unit(rng.normal(size=3), t)
    theta = math.acos(np.clip(e[0], -1, 1))
    phi = math.atan2(e[2], e[1])
    return np.concatenate([p, [phi, theta]])


@pytest.mark.parametrize("name", ALL_PATHS)
def test_round_trip_position_and_orientation(name, rng):
    path, ref = _make(name)
    for _ in range(16):
        q = _random_state_near(ref, rng)
        err = _errors(path, q)
        fr = _frame(path, err.u)
        point, t, n, b = (np.asarray(x) for x in (fr.point, fr.tangent, fr.normal, fr.binormal))
        np.testing.assert_allclose(point, ref.point(err.u), atol=1e-10)
        p_back = point + err.dn * n + err.db * b
        assert np.abs(p_back - q[:3]).max() <= 1e-9
        _record("round-trip position error (mm)", np.abs(p_back - q[:3]).max())
        np.testing.assert_allclose(math.hypot(err.dn, err.db), err.distance, atol=1e-12)
        r_back = np.stack([t, n, b], axis=1) @ rz(err.theta_e) @ ry(err.psi_e) @ rx(err.phi_e)
        r_needle = rx(q[3]) @ rz(q[4])
        np.testing.assert_allclose(np.asarray(model.rotation_matrix(q[3], q[4])), r_needle, atol=1e-15)
        assert np.abs(r_back - r_needle).max() <= 1e-9
        _record("round-trip rotation error", np.abs(r_back - r_needle).max())
        # Angles in their principal ranges (yaw-pitch-roll convention of docs/equations.md sec. 3).
        assert abs(err.psi_e) <= math.pi / 2 and abs(err.theta_e) <= math.pi and abs(err.phi_e) <= math.pi
        assert abs(err.theta_e) < 0.6 and abs(err.psi_e) < 0.6


# --------------------------------------------------------------------------------------
# 4. Eq. (11a-f) and (13) against finite differences along the exact motion
# --------------------------------------------------------------------------------------


def _coords_around(path, q, v, omega, kappa, h):
    """(s, dn, db, phi_e, psi_e, theta_e, z2) at t = -2h, -h, h, 2h along the exact motion."""
    rows = []
    for dt in (-2 * h, -h, h, 2 * h):
        e = _errors(path, _step(jnp.asarray(q), v, omega, kappa, dt))
        rows.append([e.s, e.dn, e.db, e.phi_e, e.psi_e, e.theta_e, 0.5 * (e.dn**2 + e.db**2)])
    return np.array(rows)


def _fd_rates(values, h):
    """Fourth-order central difference (angles unwrapped)."""
    m2, m1, p1, p2 = np.asarray(values)
    return (8 * _wrap(p1 - m1) - _wrap(p2 - m2)) / (12 * h)


def _eq11(err, fr, q, v, omega, kappa):
    """Right-hand sides of eq. (11a-c) as printed, the corrected (11d-f), and z3 of eq. (13)."""
    c, tau = float(fr.curvature), float(fr.torsion)
    dn, db = float(err.dn), float(err.db)
    ph, ps, th = float(err.phi_e), float(err.psi_e), float(err.theta_e)
    theta = q[4]
    s_dot = v * math.cos(th) * math.cos(ps) / (1 - c * dn)
    dn_dot = tau * s_dot * db + v * math.cos(ps) * math.sin(th)
    db_dot = -tau * s_dot * dn - v * math.sin(ps)
    phi_dot = (
        omega * math.cos(theta)
        - tau * s_dot * math.cos(th) / math.cos(ps)
        + kappa * v * math.cos(ph) * math.tan(ps)
        - omega * math.sin(theta) * math.sin(ph) * math.tan(ps)
    )
    psi_dot = -omega * math.sin(theta) * math.cos(ph) - kappa * v * math.sin(ph) + tau * s_dot * math.sin(th)
    theta_dot = (
        kappa * v * math.cos(ph) - omega * math.sin(theta) * math.sin(ph) - tau * s_dot * math.sin(ps) * math.cos(th)
    ) / math.cos(ps) - c * s_dot
    z3 = (1 - c * dn) * (dn * math.tan(th) - db * math.tan(ps) / math.cos(th))
    return np.array([s_dot, dn_dot, db_dot, phi_dot, psi_dot, theta_dot]), z3


_RATE_NAMES = ("s", "dn", "db", "phi_e", "psi_e", "theta_e")


@pytest.mark.parametrize("name", ALL_PATHS)
def test_eq11_and_eq13_along_trajectories(name, rng):
    path, ref = _make(name)
    lo, hi = ref.domain
    h = 1e-3  # s; fourth-order differences: truncation ~h^4, round-off ~1e-16 |s| / h
    for _ in range(4):
        q = _random_state_near(ref, rng, max_offset=5.0, min_offset=1.0, max_angle=0.5, margin=0.3)
        v, omega, kappa = rng.uniform(0.5, 2.0), rng.uniform(-4.0, 4.0), rng.uniform(0.001, 0.01)
        for _ in range(3):  # a short open-loop window with constant inputs
            err = _errors(path, q)
            fr = _frame(path, err.u)
            assert lo < err.u < hi
            fd = _fd_rates(_coords_around(path, q, v, omega, kappa, h), h)
            rates, z3 = _eq11(err, fr, q, v, omega, kappa)
            for i, label in enumerate(_RATE_NAMES):
                tol = 1e-6 * abs(rates[i]) + 1e-8 * max(1.0, abs(v), abs(omega))
                assert abs(fd[i] - rates[i]) <= tol, (name, label, fd[i], rates[i], q, v, omega, kappa)
                _record(f"eq11 {label} rate error (rel)", abs(fd[i] - rates[i]) / max(abs(rates[i]), 1e-12))
            z3_fd = fd[6] / fd[0]  # (dz2/dt) / (ds/dt) = dz2/ds
            assert abs(z3_fd - z3) <= 1e-6 * abs(z3) + 1e-8, (name, z3_fd, z3)
            _record("eq13 z3 error (rel)", abs(z3_fd - z3) / max(abs(z3), 1e-12))
            q = np.asarray(_step(jnp.asarray(q), v, omega, kappa, 0.4))


# --------------------------------------------------------------------------------------
# 5. Frame properties
# --------------------------------------------------------------------------------------


def _frame_np(path, u):
    return jax.tree_util.tree_map(np.asarray, _frame(path, u))


@pytest.mark.parametrize("name", ALL_PATHS)
def test_frame_orthonormal_right_handed_and_matches_reference(name, rng):
    path, ref = _make(name)
    lo, hi = ref.domain
    for u in [lo, hi, *rng.uniform(lo, hi, 6)]:
        fr = _frame_np(path, u)
        t, n, b = fr.tangent, fr.normal, fr.binormal
        basis = np.stack([t, n, b], axis=1)
        np.testing.assert_allclose(basis.T @ basis, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(np.cross(t, n), b, atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(basis), 1.0, atol=1e-12)
        np.testing.assert_allclose(fr.point, ref.point(u), atol=1e-10)
        np.testing.assert_allclose(t, _unit(ref.deriv(u)), atol=1e-12)
        if name == "line":
            assert fr.curvature == 0 and fr.torsion == 0
        elif name == "arc":
            np.testing.assert_allclose(fr.curvature, 1 / 130, rtol=1e-10)
            np.testing.assert_allclose(fr.torsion, 0, atol=1e-12)
            # The normal points toward the centre of the circle.
            np.testing.assert_allclose(n, (ref.centre - ref.point(u)) / ref.radius, atol=1e-12)
        elif "helix" in name:
            np.testing.assert_allclose(fr.curvature, ref.curvature, rtol=1e-9)
            np.testing.assert_allclose(fr.torsion, ref.torsion, rtol=1e-9)
            # The normal points at the helix axis.
            np.testing.assert_allclose(n, ref.toward_axis(u), atol=1e-12)
        else:
            c, tau = ref.curvature_torsion(u)
            np.testing.assert_allclose(fr.curvature, c, rtol=1e-10)
            np.testing.assert_allclose(fr.torsion, tau, rtol=1e-8, atol=1e-14)
            d1, d2 = ref.derivative(u, 1), ref.derivative(u, 2)
            np.testing.assert_allclose(n, _perp_unit(d2, _unit(d1)), atol=1e-10)


def test_helix_scenario_geometry():
    path, ref = _make("helix")
    # docs/equations.md sec. 10: helix radius sin^2(alpha)/c, torsion c cot(alpha), tangent at alpha to +x.
    np.testing.assert_allclose(ref.r, math.sin(0.1) ** 2 * 600, rtol=1e-14)
    fr = _frame_np(path, 50.0)
    np.testing.assert_allclose(fr.torsion, (1 / 600) / math.tan(0.1), rtol=1e-10)
    np.testing.assert_allclose(fr.tangent[0], math.cos(0.1), atol=1e-12)


def test_line_frame_along_x_is_y_z():
    line = _arrays(paths.Line(start=[0.0, 0.0, 0.0], direction=[1.0, 0.0, 0.0], length=140.0))
    for u in (0.0, 37.5, 140.0):
        fr = _frame_np(line, u)
        np.testing.assert_allclose(fr.tangent, [1, 0, 0], atol=1e-15)
        np.testing.assert_allclose(fr.normal, [0, 1, 0], atol=1e-15)
        np.testing.assert_allclose(fr.binormal, [0, 0, 1], atol=1e-15)
    err = _errors(line, jnp.asarray([30.0, 2.0, -1.5, 0.3, 0.2]))
    np.testing.assert_allclose([err.u, err.dn, err.db], [30.0, 2.0, -1.5], atol=1e-12)
    # Along +x the path frame is the world frame: the errors are the Euler angles of R_N itself.
    r = rx(0.3) @ rz(0.2)
    np.testing.assert_allclose(err.theta_e, math.atan2(r[1, 0], r[0, 0]), atol=1e-14)
    np.testing.assert_allclose(err.psi_e, -math.asin(r[2, 0]), atol=1e-14)
    np.testing.assert_allclose(err.phi_e, math.atan2(r[2, 1], r[2, 2]), atol=1e-14)


def test_line_frame_is_constant():
    path, _ = _make("line")
    frames = [_frame_np(path, u) for u in (0.0, 10.0, 77.0, 140.0)]
    for fr in frames[1:]:
        for key in ("tangent", "normal", "binormal"):
            np.testing.assert_allclose(getattr(fr, key), getattr(frames[0], key), atol=1e-15)


def _all_finite(tree):
    return all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(tree))


def test_straight_bezier_is_finite_and_matches_line():
    d = _unit([1.0, 0.4, -0.2])
    start = np.array([1.0, 2.0, 3.0])
    # Collinear, unevenly spaced control points: P'' is parallel to P' and nonzero.
    cps = start + np.array([0.0, 10.0, 70.0, 140.0])[:, None] * d
    bez = _arrays(paths.Bezier(control_points=cps))
    line = _arrays(paths.Line(start=start, direction=d, length=140.0))
    line_fr = _frame_np(line, 0.0)
    for u in (0.0, 0.3, 0.71, 1.0):
        fr = _frame_np(bez, u)
        assert _all_finite(fr)
        assert fr.curvature == 0 and fr.torsion == 0
        for key in ("tangent", "normal", "binormal"):
            np.testing.assert_allclose(getattr(fr, key), getattr(line_fr, key), atol=1e-12)
    q = _state(start + 60 * d + 3 * _perp_unit([0.0, 0.0, 1.0], d), (0.4, 0.5))
    vec_b, vec_l = np.asarray(_error_vec(bez, q)), np.asarray(_error_vec(line, q))
    np.testing.assert_allclose(vec_b[1:], vec_l[1:], atol=1e-9)  # all but u (its parameter differs)
    assert _all_finite(_error_jac_rev(bez, q))
    frame_jac = jax.jit(jax.jacrev(lambda cp, u: frenet.frame(paths.Bezier(control_points=cp), u), argnums=(0, 1)))(
        jnp.asarray(cps), 0.4
    )
    assert _all_finite(frame_jac)
    # The gradient of u with respect to the tip is the line's, over the Bezier's speed.
    _, jac_q = _error_jac_rev(bez, q)
    speed = np.linalg.norm(RefBezier(cps).deriv(vec_b[0]))
    np.testing.assert_allclose(np.asarray(jac_q)[0, :3], d / speed, rtol=1e-9)


# --------------------------------------------------------------------------------------
# 6. jit and vmap agree with plain calls
# --------------------------------------------------------------------------------------


@pytest.mark.slow  # eager (un-jitted) calls dispatch op by op: ~5-10 s
def test_jit_and_vmap_match_plain_calls(rng):
    path, ref = _make("arc")
    states = np.stack([_random_state_near(ref, rng) for _ in range(4)])
    tips = jnp.asarray(states[:, :3])
    # Plain (eager, un-jitted) calls on the first state; eager dispatch is slow, so one each.
    plain_err = frenet.path_errors(path, jnp.asarray(states[0]))
    plain_u = float(plain_err.u)
    guess = plain_u + 0.01 * (ref.domain[1] - ref.domain[0])
    plain_warm = float(frenet.project(path, tips[0], guess, newton_steps=5))
    plain_frame = frenet.frame(path, plain_u)
    np.testing.assert_allclose(plain_warm, plain_u, rtol=1e-12, atol=1e-12)

    # jit of single calls against the plain ones...
    jit_u = np.array([float(_project(path, p)) for p in tips])
    np.testing.assert_allclose(jit_u[0], plain_u, rtol=1e-13, atol=1e-13)
    jit_err = np.stack([np.asarray(_error_vec(path, jnp.asarray(q))) for q in states])
    np.testing.assert_allclose(jit_err[0], [float(getattr(plain_err, f)) for f in FIELDS], rtol=1e-12, atol=1e-12)
    jit_frame = _frame(path, plain_u)
    for key in ("point", "tangent", "normal", "binormal", "curvature", "torsion"):
        np.testing.assert_allclose(np.asarray(getattr(jit_frame, key)), np.asarray(getattr(plain_frame, key)),
                                   atol=1e-14)
    # ... and vmap over the batch against the single calls.
    vmapped = jax.jit(jax.vmap(lambda p: frenet.project(path, p)))(tips)
    np.testing.assert_allclose(np.asarray(vmapped), jit_u, rtol=1e-13, atol=1e-13)
    guesses = jnp.asarray(jit_u + 0.01 * (ref.domain[1] - ref.domain[0]))
    warm = jax.jit(jax.vmap(lambda p, g: frenet.project(path, p, g, newton_steps=5)))(tips, guesses)
    np.testing.assert_allclose(np.asarray(warm), jit_u, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(float(warm[0]), plain_warm, rtol=1e-13, atol=1e-13)
    batched = jax.jit(jax.vmap(lambda q: frenet.path_errors(path, q)))(jnp.asarray(states))
    for i, field in enumerate(FIELDS):
        np.testing.assert_allclose(np.asarray(getattr(batched, field)), jit_err[:, i], rtol=1e-12, atol=1e-12)
    frames = jax.jit(jax.vmap(lambda u: frenet.frame(path, u)))(jnp.asarray(jit_u))
    for k, u in enumerate(jit_u):
        fr = _frame(path, u)
        for key in ("point", "tangent", "normal", "binormal", "curvature", "torsion"):
            np.testing.assert_allclose(np.asarray(getattr(frames, key)[k]), np.asarray(getattr(fr, key)), atol=1e-14)


def test_vmap_over_a_batch_of_paths():
    path, _ = _make("arc")
    radii = np.array([90.0, 130.0, 200.0])
    p = jnp.asarray([60.0, 20.0, 5.0])
    batched = jax.jit(jax.vmap(lambda r: frenet.project(dataclasses.replace(path, radius=r), p)))(jnp.asarray(radii))
    for k, r in enumerate(radii):
        kw = dict(start=np.asarray(path.start), tangent=np.asarray(path.tangent), bend=np.asarray(path.bend),
                  radius=r, length=140.0)
        u_ref, _, _ = brute_force_closest(RefArc(**kw), np.asarray(p))
        np.testing.assert_allclose(float(batched[k]), u_ref, atol=1e-9)
        np.testing.assert_allclose(float(batched[k]), float(_project(_arrays(paths.Arc(**kw)), p)), atol=1e-12)


# --------------------------------------------------------------------------------------
# 7. Tip exactly on the path
# --------------------------------------------------------------------------------------


def test_tip_exactly_on_the_path():
    line = _arrays(paths.Line(start=[0.0, 0.0, 0.0], direction=[1.0, 0.0, 0.0], length=140.0))
    arc, _ = _make("arc")
    bez, _ = _make("bezier3")
    cases = [
        (line, [30.0, 0.0, 0.0, 0.3, 0.1]),
        (line, [0.0, 0.0, 0.0, 0.3, 0.1]),  # at the start, where f'(0) = 0
        (line, [140.0, 0.0, 0.0, -1.0, 0.05]),  # at the end
        (arc, [*np.asarray(arc.point(70.0)), 0.2, 0.6]),
        (bez, [*np.asarray(bez.point(0.4)), 0.2, 0.3]),
        (bez, [*np.asarray(bez.control_points[0]), 0.2, 0.1]),
    ]
    for path, q in cases:
        q = jnp.asarray(q)
        vec = np.asarray(_error_vec(path, q))
        assert np.all(np.isfinite(vec))
        assert np.abs(vec[2:5]).max() <= 1e-12  # dn, db, distance
        assert _all_finite(_error_jac_rev(path, q))
        assert _all_finite(_project_grad_tip(path, q[:3]))
    # Exactly zero offset: the distance and its (safe_norm) gradient are exactly 0,
    # and dn, db keep their gradients (ddn/dy = 1, ddb/dz = 1 on a line along +x).
    q = jnp.asarray([30.0, 0.0, 0.0, 0.3, 0.1])
    vec = np.asarray(_error_vec(line, q))
    assert vec[2] == 0 and vec[3] == 0 and vec[4] == 0
    _, jac_q = _error_jac_rev(line, q)
    jac_q = np.asarray(jac_q)
    np.testing.assert_array_equal(jac_q[4], np.zeros(5))
    np.testing.assert_allclose(jac_q[2], [0, 1, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(jac_q[3], [0, 0, 1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(jac_q[0], [1, 0, 0, 0, 0], atol=1e-15)


# --------------------------------------------------------------------------------------
# 8. float32
# --------------------------------------------------------------------------------------


def _arc32(path64):
    f32 = jnp.float32
    return paths.Arc(
        start=jnp.asarray(path64.start, f32),
        tangent=jnp.asarray(path64.tangent, f32),
        bend=jnp.asarray(path64.bend, f32),
        radius=jnp.asarray(130.0, f32),
        length=jnp.asarray(140.0, f32),
    )


def test_eager_projections_compile_once_per_path_type_and_option():
    """Called eagerly (a notebook loop), new tips, guesses and path values reuse one compiled projection."""
    helix = paths.Helix(start=jnp.zeros(3), tangent=jnp.array([1.0, 0.0, 0.0]), normal=jnp.array([0.0, 1.0, 0.0]),
                        curvature=0.02, torsion=0.01, length=100.0)
    frenet.project(helix, jnp.array([1.0, 2.0, 3.0]))
    frenet.project(helix, jnp.array([1.0, 2.0, 3.0]), 0.5)
    before = frenet._solve._cache_size()
    for shift in (0.5, 1.0, 2.0):
        other = dataclasses.replace(helix, curvature=jnp.asarray(0.02 + 0.01 * shift))
        frenet.project(other, jnp.array([1.0, 2.0 + shift, 3.0]))
        frenet.project(other, jnp.array([1.0, 2.0, 3.0 + shift]), shift)
    assert frenet._solve._cache_size() == before
    frenet.project(helix, jnp.array([1.0, 2.0, 3.0]), newton_steps=4)  # a static option: one more program
    assert frenet._solve._cache_size() == before + 1


def test_float32_smoke(rng):
    path64, ref = _make("arc")
    path32 = _arc32(path64)
    f32 = jnp.float32
    for _ in range(4):
        q32 = jnp.asarray(_random_state_near(ref, rng, max_offset=8.0), f32)
        q64 = jnp.asarray(np.asarray(q32, np.float64))  # the same state in both precisions
        assert _project(path32, q32[:3]).dtype == f32
        vec32 = _error_vec(path32, q32)
        assert vec32.dtype == f32 and np.all(np.isfinite(np.asarray(vec32)))
        vec64 = np.asarray(_error_vec(path64, q64))
        np.testing.assert_allclose(np.asarray(vec32, np.float64), vec64, atol=1e-3)
        _record("float32 vs float64 (mm)", np.abs(np.asarray(vec32, np.float64) - vec64)[:5].max())
        fr = _frame(path32, vec32[0])
        assert all(leaf.dtype == f32 for leaf in jax.tree_util.tree_leaves(fr)) and _all_finite(fr)


# --------------------------------------------------------------------------------------
# 9. Bad input
# --------------------------------------------------------------------------------------


def test_bad_input_raises_value_error():
    path, _ = _make("arc")
    with pytest.raises(ValueError, match=r"`p` must have shape \(3,\)"):
        frenet.project(path, jnp.zeros(2))
    with pytest.raises(ValueError, match=r"`p` must have shape \(3,\)"):
        frenet.project(path, jnp.zeros((4, 3)))
    with pytest.raises(ValueError, match="must be a jneedle.paths.Path"):
        frenet.project(object(), jnp.zeros(3))
    with pytest.raises(ValueError, match="must be a jneedle.paths.Path"):
        frenet.project(np.zeros(3), jnp.zeros(3))
    with pytest.raises(ValueError, match="must be a jneedle.paths.Path"):
        frenet.path_errors({"start": [0, 0, 0]}, jnp.zeros(5))
    with pytest.raises(ValueError, match="newton_steps"):
        frenet.project(path, jnp.zeros(3), newton_steps=0)
    with pytest.raises(ValueError, match="newton_steps"):
        frenet.path_errors(path, jnp.zeros(5), newton_steps=0)
    with pytest.raises(ValueError, match=r"shape \(5,\)"):
        frenet.path_errors(path, jnp.zeros(3))
    with pytest.raises(ValueError, match="u_guess"):
        frenet.project(path, jnp.zeros(3), jnp.zeros(2))
    with pytest.raises(ValueError, match="num_samples"):
        frenet.project(path, jnp.zeros(3), num_samples=1)
