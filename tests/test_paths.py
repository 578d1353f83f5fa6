"""Paths: geometry from autodiff against closed forms, independent NumPy formulas and finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate
from scipy.special import comb

from jneedle import paths
from _reference import fast_jit  # noqa: E402

ARC = dict(start=[1.0, -2.0, 0.5], tangent=[1.0, 0.2, -0.1], bend=[0.0, 1.0, 0.3], radius=130.0, length=140.0)


# Eager JAX dispatches op by op (compiling every primitive anew); jitting the geometry keeps the suite fast.
geometry = fast_jit(lambda path, u: path.geometry(u))
point = fast_jit(lambda path, u: path.point(u))
sample = fast_jit(lambda path, num: path.sample(num), static_argnums=1)


def bernstein_derivatives(points, u, order):
    """Independent NumPy evaluation of a Bezier's k-th derivative by the Bernstein form."""
    points = np.asarray(points, float)
    for _ in range(order):
        n = len(points) - 1
        points = n * (points[1:] - points[:-1])
    n = len(points) - 1
    basis = np.array([comb(n, k) * u**k * (1 - u) ** (n - k) for k in range(n + 1)])
    return basis @ points


def numpy_geometry(d1, d2, d3):
    cross = np.cross(d1, d2)
    speed = np.linalg.norm(d1)
    return dict(
        curvature=np.linalg.norm(cross) / speed**3,
        torsion=np.dot(cross, d3) / np.dot(cross, cross),
        tangent=d1 / speed,
        speed=speed,
    )


CUBIC = np.array([[0.0, 0.0, 0.0], [40.0, 10.0, 0.0], [100.0, 30.0, 5.0], [140.0, 0.0, -8.0]])
QUINTIC = np.array([[0, 0, 0], [25, 5, 1], [55, 15, -4], [80, 20, 6], [115, 8, 2], [140, 0, 0.0]])


def test_arc_curvature_torsion_equal_construction():
    arc = paths.Arc(**ARC).check()
    for u in [0.0, 17.3, 70.0, 140.0]:
        g = geometry(arc, u)
        assert abs(g.curvature - 1 / 130) < 1e-12
        assert abs(g.torsion) < 1e-12
        assert abs(g.dcurvature_ds) < 1e-12
        assert abs(g.speed - 1) < 1e-12
        np.testing.assert_allclose(g.dcurvature_vector_ds, -(1 / 130) ** 2 * g.tangent, atol=1e-12)


def test_arc_is_circle_of_given_radius():
    arc = paths.Arc(**ARC)
    t0 = np.array(ARC["tangent"]) / np.linalg.norm(ARC["tangent"])
    bend = np.array(ARC["bend"])
    n0 = bend - bend.dot(t0) * t0
    n0 /= np.linalg.norm(n0)
    centre = np.array(ARC["start"]) + 130.0 * n0
    points = np.asarray(sample(arc, 50))
    np.testing.assert_allclose(np.linalg.norm(points - centre, axis=1), 130.0, atol=1e-10)
    # planar: every point is in the plane through the start spanned by t0, n0.
    np.testing.assert_allclose((points - np.array(ARC["start"])) @ np.cross(t0, n0), 0.0, atol=1e-10)
    # arc length: chord of the end point is 2 R sin(L / 2R).
    chord = np.linalg.norm(points[-1] - points[0])
    assert abs(chord - 2 * 130 * np.sin(140 / 260)) < 1e-10


@pytest.mark.parametrize("curvature, torsion", [(1 / 600, 0.0166), (0.02, -0.013), (0.05, 0.0), (0.001, 0.3)])
def test_helix_curvature_torsion_equal_construction(curvature, torsion):
    helix = paths.Helix(start=[2.0, 1.0, -1.0], tangent=[0.3, 1.0, 0.2], normal=[1.0, 0.0, 0.5],
                        curvature=curvature, torsion=torsion, length=140.0).check()
    for u in [0.0, 33.3, 140.0]:
        g = geometry(helix, u)
        assert abs(g.curvature - curvature) < 1e-12
        assert abs(g.torsion - torsion) < 1e-12
        assert abs(g.speed - 1) < 1e-12
        assert abs(g.dcurvature_ds) < 1e-12
    t0 = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    np.testing.assert_allclose(geometry(helix, 0.0).tangent, t0, atol=1e-14)
    np.testing.assert_allclose(point(helix, 0.0), [2.0, 1.0, -1.0], atol=1e-14)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_helix_from_axis_matches_paper_scenario_geometry():
    alpha, c = 0.1, 1 / 600
    helix = paths.Helix.from_axis(start=[0.0, 0.0, 0.0], axis=[1.0, 0.0, 0.0], side=[0.0, 1.0, 0.0],
                                  tangent_angle=alpha, curvature=c, length=140.0).check()
    g0 = geometry(helix, 0.0)
    np.testing.assert_allclose(g0.tangent, [np.cos(alpha), np.sin(alpha), 0.0], atol=1e-14)
    assert abs(helix.torsion - c / np.tan(alpha)) < 1e-15
    # Distance to the helix axis (parallel to x) is the helix radius sin^2(alpha)/c everywhere,
    # and the tangent keeps the angle alpha with the axis.
    points = np.asarray(sample(helix, 200))
    radius = np.sin(alpha) ** 2 / c
    # n0 = axis x side = +z: the axis passes through (., 0, radius).
    np.testing.assert_allclose(np.linalg.norm(points[:, 1:] - [0.0, radius], axis=1), radius, atol=1e-10)
    tangents = np.asarray(fast_jit(jax.vmap(lambda u: helix.geometry(u).tangent))(jnp.linspace(0, 140, 20)))
    np.testing.assert_allclose(tangents[:, 0], np.cos(alpha), atol=1e-12)


@pytest.mark.parametrize("points", [CUBIC, QUINTIC], ids=["cubic", "quintic"])
def test_bezier_geometry_against_bernstein_formulas(points):
    bezier = paths.Bezier(points).check()
    assert bezier.degree == len(points) - 1
    for u in [0.0, 0.13, 0.5, 0.77, 1.0]:
        p = bernstein_derivatives(points, u, 0)
        d1, d2, d3 = (bernstein_derivatives(points, u, k) for k in (1, 2, 3))
        ref = numpy_geometry(d1, d2, d3)
        g = geometry(bezier, u)
        np.testing.assert_allclose(g.point, p, atol=1e-12)
        np.testing.assert_allclose(g.tangent, ref["tangent"], atol=1e-13)
        np.testing.assert_allclose(g.speed, ref["speed"], rtol=1e-13)
        np.testing.assert_allclose(g.curvature, ref["curvature"], rtol=1e-11)
        np.testing.assert_allclose(g.torsion, ref["torsion"], rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("points", [CUBIC, QUINTIC], ids=["cubic", "quintic"])
def test_bezier_arc_length_against_quad(points):
    bezier = paths.Bezier(points)
    for u in [0.2, 0.6, 1.0]:
        ref, _ = integrate.quad(lambda w: np.linalg.norm(bernstein_derivatives(points, w, 1)), 0, u,
                                epsabs=1e-13, epsrel=1e-13, limit=200)
        np.testing.assert_allclose(bezier.arc_length(u), ref, rtol=1e-12)
    np.testing.assert_allclose(bezier.length, bezier.arc_length(1.0), rtol=0)


def _central(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


@pytest.mark.parametrize("kind", ["arc", "helix", "cubic", "quintic"])
def test_derived_quantities_match_central_differences(kind):
    """Tangent, curvature vector, dK/ds and dc/ds against differences of lower-order quantities."""
    if kind == "arc":
        path, us, h = paths.Arc(**ARC), [10.0, 77.0], 1e-3
    elif kind == "helix":
        path, us, h = paths.Helix([0.0, 0, 0], [1.0, 0.3, 0], [0, 0, 1.0], 0.01, 0.02, 140.0), [5.0, 90.0], 1e-3
    else:
        pts = CUBIC if kind == "cubic" else QUINTIC
        path, us, h = paths.Bezier(pts), [0.21, 0.64], 1e-5
    point_at = lambda u: np.asarray(point(path, u))
    geom = lambda u: geometry(path, u)
    for u in us:
        g = geom(u)
        dp = _central(point_at, u, h)
        np.testing.assert_allclose(g.speed, np.linalg.norm(dp), rtol=1e-7)
        np.testing.assert_allclose(g.tangent, dp / np.linalg.norm(dp), atol=1e-7)
        # K = dt/ds, dK/ds, dc/ds: differences of the computed lower-order fields, divided by ds/du.
        dt_du = _central(lambda w: np.asarray(geom(w).tangent), u, h)
        np.testing.assert_allclose(g.curvature_vector, dt_du / g.speed, rtol=1e-6, atol=1e-10)
        dk_du = _central(lambda w: np.asarray(geom(w).curvature_vector), u, h)
        np.testing.assert_allclose(g.dcurvature_vector_ds, dk_du / g.speed, rtol=1e-5, atol=1e-12)
        dc_du = _central(lambda w: float(geom(w).curvature), u, h)
        np.testing.assert_allclose(g.dcurvature_ds, dc_du / g.speed, rtol=1e-5, atol=1e-12)
        # Torsion from the Frenet-Serret relation db/ds = -tau n.
        def binormal(w):
            gw = geom(w)
            n = np.asarray(gw.curvature_vector) / float(gw.curvature)
            return np.cross(np.asarray(gw.tangent), n)
        db_ds = _central(binormal, u, h) / g.speed
        n = np.asarray(g.curvature_vector) / float(g.curvature)
        np.testing.assert_allclose(-np.dot(db_ds, n), g.torsion, rtol=1e-5, atol=1e-10)


def test_line_curvature_is_exactly_zero_and_gradients_finite():
    line = paths.Line(start=[1.0, 2.0, 3.0], direction=[2.0, -1.0, 0.5], length=140.0).check()
    g = geometry(line, 42.0)
    for field in ("curvature", "torsion", "dcurvature_ds"):
        assert float(getattr(g, field)) == 0.0
    assert np.all(np.asarray(g.curvature_vector) == 0.0)
    assert np.all(np.asarray(g.dcurvature_vector_ds) == 0.0)
    d = np.array([2.0, -1.0, 0.5])
    np.testing.assert_allclose(g.point, np.array([1.0, 2, 3]) + 42 * d / np.linalg.norm(d), atol=1e-13)

    def total(line, u):
        g = line.geometry(u)
        return g.curvature + g.torsion + g.dcurvature_ds + jnp.sum(g.curvature_vector) + jnp.sum(g.tangent)

    grads = fast_jit(jax.grad(total, argnums=(0, 1)))(line, 42.0)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(grads))


def test_collinear_bezier_has_zero_curvature_and_finite_everything():
    direction = np.array([1.0, 2.0, 3.0])
    bezier = paths.Bezier(np.outer([0.0, 0.7, 2.1, 5.0], direction) + np.array([1.0, -1.0, 0.5])).check()
    for u in [0.0, 0.3, 0.999]:
        g = geometry(bezier, u)
        assert float(g.curvature) < 1e-12
        assert abs(float(g.torsion)) < 1e-12
        assert abs(float(g.dcurvature_ds)) < 1e-12
        assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(g))
        np.testing.assert_allclose(g.tangent, direction / np.linalg.norm(direction), atol=1e-14)

    def total(b):
        g = b.geometry(0.3)
        return g.curvature + g.torsion + g.dcurvature_ds + jnp.sum(g.curvature_vector) + jnp.sum(g.dcurvature_vector_ds)

    grad = fast_jit(jax.grad(total))(bezier)
    assert np.all(np.isfinite(grad.control_points))


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_paths_are_differentiable_in_their_leaves():
    from jax.test_util import check_grads

    def arc_point(radius, length, start):
        return paths.Arc(start, ARC["tangent"], ARC["bend"], radius, length).point(50.0)

    check_grads(jax.jit(arc_point), (130.0, 140.0, jnp.array(ARC["start"])), order=2, modes=("fwd", "rev"))

    def helix_curv(c, tau):
        return paths.Helix([0.0, 0, 0], [1.0, 0.3, 0], [0, 0, 1.0], c, tau, 140.0).point(60.0)

    check_grads(jax.jit(helix_curv), (0.01, 0.02), order=2, modes=("fwd", "rev"), eps=1e-6)

    def bezier_kappa(points):
        return paths.Bezier(points).geometry(0.4).curvature

    check_grads(jax.jit(bezier_kappa), (jnp.asarray(CUBIC),), order=1, modes=("fwd", "rev"))

    def bezier_length(points):
        return paths.Bezier(points).length

    check_grads(jax.jit(bezier_length), (jnp.asarray(QUINTIC),), order=1, modes=("fwd", "rev"))


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_jit_and_vmap_match_plain_call():
    arcs = paths.Arc(start=jnp.zeros((4, 3)), tangent=jnp.tile(jnp.array([1.0, 0, 0]), (4, 1)),
                     bend=jnp.tile(jnp.array([0.0, 1, 0]), (4, 1)), radius=jnp.array([50.0, 100, 130, 600]),
                     length=jnp.full(4, 140.0))
    batched = fast_jit(jax.vmap(lambda a: a.geometry(30.0).curvature))(arcs)
    np.testing.assert_allclose(batched, 1 / np.array([50.0, 100, 130, 600]), rtol=1e-14)
    bezier = paths.Bezier(CUBIC)
    us = jnp.linspace(0, 1, 7)
    plain = np.stack([np.asarray(bezier.geometry(u).torsion) for u in us])
    np.testing.assert_allclose(fast_jit(jax.vmap(lambda u: bezier.geometry(u).torsion))(us), plain, rtol=1e-13)
    # in_axes given as a path of axis numbers works: construction tolerates placeholders.
    out = jax.eval_shape(jax.vmap(lambda a: a.point(1.0), in_axes=(paths.Arc(0, 0, 0, 0, 0),)), arcs)
    assert out.shape == (4, 3)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_float32_smoke():
    for path, u in [
        (paths.Line(np.zeros(3, np.float32), np.array([1, 0, 0], np.float32), np.float32(140)), np.float32(3)),
        (paths.Arc(*(np.asarray(x, np.float32) for x in ARC.values())), np.float32(30)),
        (paths.Helix(*(np.asarray(x, np.float32) for x in ([0, 0, 0], [1, 0.3, 0], [0, 0, 1], 0.01, 0.02, 140))),
         np.float32(30)),
        (paths.Bezier(CUBIC.astype(np.float32)), np.float32(0.4)),
    ]:
        g = geometry(path, jnp.asarray(u))
        for leaf in jax.tree.leaves(g):
            assert leaf.dtype == jnp.float32, type(path).__name__
            assert np.all(np.isfinite(leaf))
        assert jax.eval_shape(path.arc_length, jnp.asarray(u)).dtype == jnp.float32  # the plain call's dtype
        g64 = jax.tree.map(lambda x: x.astype(np.float64), path)
        np.testing.assert_allclose(g.curvature, geometry(g64, float(u)).curvature, rtol=1e-4)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: paths.Line([0.0, 0.0], [1.0, 0, 0], 1.0), "`start` must have shape (3,)"),
        (lambda: paths.Line([0.0, 0, 0], [0.0, 0, 0], 1.0).check(), "`direction` must be a nonzero vector"),
        (lambda: paths.Line([0.0, 0, 0], [1.0, 0, 0], -2.0).check(), "`length` must be finite and > 0 (mm), got -2.0"),
        (lambda: paths.Arc([0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], 10.0, 5.0).check(), "not parallel to `tangent`"),
        (lambda: paths.Arc([0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0], 0.0, 5.0).check(), "`radius` must be finite and > 0"),
        (lambda: paths.Arc([0.0, np.nan, 0], [1.0, 0, 0], [0.0, 1, 0], 1.0, 5.0).check(), "`start` must be finite"),
        (lambda: paths.Helix([0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0], -0.1, 0.0, 5.0).check(), "`curvature` must be"),
        (lambda: paths.Helix.from_axis([0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0], 0.0, 0.1, 5.0), "`tangent_angle`"),
        (lambda: paths.Bezier([[0.0, 0, 0]]), "`control_points` must have shape (n + 1, 3)"),
        (lambda: paths.Bezier([[0.0, 0, 0], [0.0, 0, 0], [1.0, 0, 0]]).check(), "`control_points[1]` must differ"),
    ],
)
def test_bad_input_raises_clear_error(make, message):
    with pytest.raises(ValueError) as info:
        make()
    assert message in str(info.value)


@fast_jit
def _closed_and_nested(path, us):
    """Closed-form and nested-jvp derivatives at each of ``us``, and their gradients in the leaves at u = 11.

    One program per path type: called eagerly, every primitive of the nested jvp would compile on its own.
    """
    def total(p, method):
        return sum(jnp.sum(jnp.sin(d)) for d in method(p, 11.0, 3))

    closed = [path.derivatives(u, 3) for u in us]
    reference = [paths.Path.derivatives(path, u, 3) for u in us]
    grads = (jax.grad(lambda p: total(p, type(p).derivatives))(path),
             jax.grad(lambda p: total(p, paths.Path.derivatives))(path))
    return closed, reference, grads


@pytest.mark.parametrize("make", [
    lambda: paths.Line(start=[1.0, -2.0, 0.5], direction=[0.3, 1.0, -0.2], length=40.0),
    lambda: paths.Arc(start=[0.0, 1.0, 0.0], tangent=[1.0, 0.2, 0.0], bend=[0.0, 0.3, 1.0], radius=60.0, length=90.0),
    lambda: paths.Helix(start=[0.0, 0.0, 1.0], tangent=[1.0, 0.1, 0.0], normal=[0.0, 0.0, 1.0], curvature=0.02,
                        torsion=-0.05, length=120.0),
    lambda: paths.Bezier([[0.0, 0, 0], [15.0, 5.0, 0], [40.0, 9.0, 3.0], [60.0, 6.0, 5.0], [80.0, 0.0, 2.0]]),
    lambda: paths.Bezier([[0.0, 0, 0], [1.0, 2.0, 3.0]]),  # degree 1: second and third derivatives 0
])
@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_closed_form_derivatives_match_nested_autodiff(make):
    """Line, Arc, Helix and Bezier override `derivatives` with closed forms; the base class's nested jvp is the
    reference (for a Bezier, that of its de Casteljau point)."""
    path = make()
    scale = float(path.domain[1]) / 40.0  # parameters inside and beyond the domain
    us = (0.0, 7.3 * scale, 33.0 * scale)
    closed_all, reference_all, (closed_grad, reference_grad) = _closed_and_nested(path, jnp.asarray(us))
    for k, u in enumerate(us):
        for order, (a, b) in enumerate(zip(closed_all[k], reference_all[k])):
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15 * 10**order)
        for order in range(3):
            assert len(jax.eval_shape(lambda: path.derivatives(u, order))) == order + 1
    # Gradients with respect to the path's leaves agree too (at u = 11, beyond a Bezier's domain).
    for a, b in zip(jax.tree.leaves(closed_grad), jax.tree.leaves(reference_grad)):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-14)

