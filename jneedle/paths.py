r"""Desired needle paths: pytrees with a position and autodiff geometry.

Every path is a frozen-dataclass pytree with a parameter domain
``[u_min, u_max]`` and a position ``point(u) -> (3,)`` (mm). All of its
differential geometry is derived from ``point`` by automatic differentiation:
with ``P', P'', P'''`` the ``u``-derivatives (nested ``jax.jvp``),

    speed          sigma = |P'|                         (mm per unit u)
    tangent        t = P' / sigma
    curvature      c = |P' x P''| / sigma^3              (1/mm)
    curvature vec  K = dt/ds = (P' x P'') x P' / sigma^4 (= c n, 1/mm)
    torsion        tau = (P' x P'') . P''' / |P' x P''|^2   (1/mm; 0 where c = 0)
    dK/ds          [(P' x P''') x P' + (P' x P'') x P''] / sigma^5
                   - 4 (P' . P'') (P' x P'') x P' / sigma^7
    dc/ds          (P' x P'') . (P' x P''') / (|P' x P''| sigma^4)
                   - 3 |P' x P''| (P' . P'') / sigma^6       (0 where c = 0)

so a new path type only has to define ``point`` and ``domain``. Paths are
differentiable in their leaves (start points, directions, radii, lengths,
control points). A straight path gives ``P'' = 0`` exactly and therefore
``c = K = tau = dc/ds = 0`` exactly: no small-curvature hack is needed (the
paper, sec. V, uses c = 1e-4 for its straight line).

Path types: :class:`Line`, :class:`Arc` (planar circular arc), :class:`Helix`
(constant curvature and torsion; the paper's scenario 3), and :class:`Bezier`
(one Bezier curve of any degree, the geometry the tuner moves). Lines, arcs and
helices are parametrized by arc length (``u = s``, ``sigma = 1``); a Bezier by
``u`` in ``[0, 1]``, its arc length computed by Gauss-Legendre quadrature.

Reference: paper sec. III (curvilinear abscissa s, curvature c, torsion tau).
"""

from __future__ import annotations

import abc
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from jneedle import _validate
from jneedle._pytree import pytree_dataclass
from jneedle.numerics import safe_div, safe_norm, safe_normalize

__all__ = ["Arc", "Bezier", "Helix", "Line", "Path", "PathGeometry", "path_geometry"]

# Gauss-Legendre rule for the arc length of curves not parametrized by it. For
# the smooth, non-degenerate speed of a Bezier of moderate degree, 32 nodes give
# round-off accuracy (tested against scipy.integrate.quad).
_GAUSS_LEGENDRE_NODES, _GAUSS_LEGENDRE_WEIGHTS = np.polynomial.legendre.leggauss(32)


# Sine of the angle between P' and P'', in units of machine epsilon, below which
# a point counts as straight (zero curvature); see path_geometry.
_STRAIGHT_SINE = 1000


def _as_float_array(x: Any) -> Any:
    """Converts lists, tuples and NumPy arrays to floating JAX arrays.

    Anything else (JAX arrays, tracers, Python scalars, and the placeholders
    that pytree utilities such as ``vmap``'s ``in_axes`` put in the leaves) is
    kept as it is, since dataclass construction also runs on unflattening.
    """
    if not isinstance(x, (list, tuple, np.ndarray)):
        return x
    array = jnp.asarray(x)
    if not jnp.issubdtype(array.dtype, jnp.floating):
        array = array.astype(jnp.result_type(float))
    return array


# What each kind of field must look like: (trailing shape, value check).
_VECTOR, _POSITIVE, _SCALAR, _POINTS = "vector", "positive", "scalar", "points"
_UNITS = {"radius": "mm", "length": "mm", "curvature": "1/mm"}


@pytree_dataclass
class PathGeometry:
    """Differential geometry of a path at one parameter value (all derived from ``point``).

    Attributes:
        point: ``(3,)`` position P(u) (mm).
        tangent: ``(3,)`` unit tangent t.
        speed: arc-length rate ``|P'(u)| = ds/du`` (mm per unit u).
        curvature_vector: ``(3,)`` K = dt/ds = c n (1/mm).
        curvature: c = |K| (1/mm).
        torsion: tau (1/mm); 0 where c = 0.
        dcurvature_vector_ds: ``(3,)`` dK/ds (1/mm^2).
        dcurvature_ds: dc/ds (1/mm^2); 0 where c = 0.
    """

    point: jax.Array
    tangent: jax.Array
    speed: jax.Array
    curvature_vector: jax.Array
    curvature: jax.Array
    torsion: jax.Array
    dcurvature_vector_ds: jax.Array
    dcurvature_ds: jax.Array


class Path(abc.ABC):
    """Base class of all paths: subclasses define ``point`` and ``domain``.

    Subclasses are decorated with ``@pytree_dataclass``; their fields are leaves.
    Every path also has a ``length`` (total arc length, mm): a field of
    :class:`Line`, :class:`Arc` and :class:`Helix`, a property of :class:`Bezier`.
    """

    #: True when ``u`` is the arc length from the start (``|P'| = 1``).
    arc_length_parametrized: bool = False
    #: Field name -> kind (vector, positive, scalar, points), for the checks.
    _field_kinds: dict[str, str] = {}

    def __post_init__(self):
        # Runs on every construction, unflattening included (gradients, optax
        # states, vmap axis specs): convert user lists and check shapes only.
        # Values are checked by `check`, which consumers call before tracing.
        owner = type(self).__name__
        for name, kind in self._field_kinds.items():
            value = _as_float_array(getattr(self, name))
            object.__setattr__(self, name, value)
            if not isinstance(value, (jax.Array, np.ndarray)):
                continue
            shape = value.shape
            if kind == _VECTOR and (len(shape) == 0 or shape[-1] != 3):
                raise ValueError(f"{owner}: `{name}` must have shape (3,), got shape {shape}.")
            if kind == _POINTS and (len(shape) < 2 or shape[-1] != 3 or shape[-2] < 2):
                raise ValueError(f"{owner}: `{name}` must have shape (n + 1, 3) with n >= 1, got shape {shape}.")

    def check(self) -> "Path":
        """Checks the values of a concretely valued path; returns it unchanged.

        Called by the public functions that take a path, before tracing.
        Traced leaves (inside ``jit``/``vmap``) are skipped.

        Raises:
            ValueError: naming the field, its value and the allowed range.
        """
        owner = type(self).__name__
        for name, kind in self._field_kinds.items():
            value = getattr(self, name)
            # Exact shapes (static, so traced leaves too): construction accepts
            # leading batch axes for vmap, a consumer takes one path.
            shape = jnp.shape(value)
            expected = {_VECTOR: shape == (3,), _POINTS: len(shape) == 2}.get(kind, shape == ())
            if not expected:
                wanted = {_VECTOR: "(3,)", _POINTS: "(n + 1, 3)"}.get(kind, "() (a scalar)")
                raise ValueError(f"{owner}: `{name}` must have shape {wanted} for one path, got shape {shape}; "
                                 f"for a batch of paths, jax.vmap the function over the path.")
            if not _validate.is_concrete(value):
                continue
            _validate.check_finite(name, value, owner)
            if kind == _POSITIVE:
                _validate.check_positive(name, value, owner, _UNITS.get(name, ""))
        self._check_values()
        return self

    def _check_values(self) -> None:
        """Subclass hook for checks that involve several fields."""

    @property
    @abc.abstractmethod
    def domain(self) -> tuple[jax.Array, jax.Array]:
        """The parameter interval ``(u_min, u_max)``."""

    @abc.abstractmethod
    def point(self, u: ArrayLike) -> jax.Array:
        """Position ``P(u)``, ``(3,)`` in mm, for a scalar ``u`` in the domain."""

    # ----- derived by autodiff -------------------------------------------------

    def derivatives(self, u: ArrayLike, order: int = 3) -> tuple[jax.Array, ...]:
        """``(P, P', ..., P^(order))`` at scalar ``u`` by nested forward-mode autodiff.

        Args:
            u: scalar parameter.
            order: highest derivative, 0 to 3 (static).

        Returns:
            ``order + 1`` arrays of shape ``(3,)``.
        """
        _check_order(order)
        u = _as_parameter(u)

        def taylor(k: int, u):
            # Returns (P, ..., P^(k)); each level differentiates the one below.
            if k == 0:
                return (self.point(u),)
            values, tangents = jax.jvp(lambda w: taylor(k - 1, w), (u,), (jnp.ones_like(u),))
            return values + (tangents[-1],)

        return taylor(order, u)

    def geometry(self, u: ArrayLike) -> PathGeometry:
        """Everything in :class:`PathGeometry` at scalar ``u``, from one set of derivatives.

        Under ``jit`` the fields a caller does not use are pruned, so
        ``path.geometry(u).tangent`` costs no more than a tangent alone.
        """
        return path_geometry(*self.derivatives(u, 3))

    def arc_length(self, u: ArrayLike) -> jax.Array:
        """Arc length from ``u_min`` to ``u`` (mm).

        Exact for arc-length-parametrized paths; otherwise a 32-node
        Gauss-Legendre quadrature of ``|P'|``.
        """
        u = jnp.asarray(u)
        u_min, _ = self.domain
        if self.arc_length_parametrized:
            return u - u_min
        nodes = jnp.asarray(_GAUSS_LEGENDRE_NODES, dtype=u.dtype)
        weights = jnp.asarray(_GAUSS_LEGENDRE_WEIGHTS, dtype=u.dtype)
        half = 0.5 * (u - u_min)
        speeds = jax.vmap(lambda w: safe_norm(self.derivatives(w, 1)[1]))(u_min + half * (nodes + 1))
        return half * jnp.sum(weights * speeds)

    def sample(self, num: int) -> jax.Array:
        """``(num, 3)`` points at ``num`` equally spaced parameter values (for plots)."""
        u_min, u_max = self.domain
        return jax.vmap(self.point)(jnp.linspace(u_min, u_max, num))


def _check_order(order: int) -> None:
    if order not in (0, 1, 2, 3):
        raise ValueError(f"Path.derivatives: `order` must be 0, 1, 2 or 3, got {order}.")


def _as_parameter(u: ArrayLike) -> jax.Array:
    u = jnp.asarray(u)
    return u if jnp.issubdtype(u.dtype, jnp.floating) else u.astype(jnp.result_type(float))


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.cross(a, b)


def path_geometry(p: jax.Array, d1: jax.Array, d2: jax.Array, d3: jax.Array) -> PathGeometry:
    """Differential geometry from a point and its first three parameter derivatives.

    Implements the formulas of the module docstring; every division that is
    singular on a straight path (``P' x P'' = 0``) is a safe division with 0
    as the value there. Where the sine of the angle between ``P'`` and ``P''``
    is below ``1000 eps`` (round-off of a straight curve), the point counts
    as straight: ``c = tau = dc/ds = 0``; ``K`` and ``dK/ds`` are then of
    round-off size (exactly 0 for a :class:`Line`), with exact gradients.

    Args:
        p, d1, d2, d3: ``(3,)`` arrays ``P, P', P'', P'''``.

    Returns:
        :class:`PathGeometry`.
    """
    speed = safe_norm(d1)
    inv_speed = safe_div(1.0, speed)
    raw_cross = _cross(d1, d2)
    # A straight curve can give P' x P'' of round-off size instead of exactly 0
    # (a Bezier through collinear points); its direction is noise, and the
    # torsion formula would divide noise by noise. Below _STRAIGHT_SINE times
    # |P'| |P''| the curve is treated as straight at this point: c, tau and
    # dc/ds (which divide by |P' x P''|) are 0. The curvature vector K and dK/ds
    # are polynomial in the derivatives and use the raw product, so their
    # gradients (a straight Bezier starting to bend) stay exact.
    tolerance = _STRAIGHT_SINE * jnp.finfo(speed.dtype).eps * speed * safe_norm(d2)
    cross = jnp.where(safe_norm(raw_cross) <= tolerance, jnp.zeros_like(raw_cross), raw_cross)
    cross_norm = safe_norm(cross)
    d1_dot_d2 = jnp.dot(d1, d2)
    cross_cross_d1 = _cross(raw_cross, d1)
    # K = dt/ds; d/du of it by the product rule, then divided by ds/du.
    curvature_vector = cross_cross_d1 * inv_speed**4
    dk_du = (_cross(_cross(d1, d3), d1) + _cross(raw_cross, d2)) * inv_speed**4 - 4 * d1_dot_d2 * cross_cross_d1 * inv_speed**6
    curvature = cross_norm * inv_speed**3
    dc_du = safe_div(jnp.dot(cross, _cross(d1, d3)), cross_norm) * inv_speed**3 - 3 * cross_norm * d1_dot_d2 * inv_speed**5
    return PathGeometry(
        point=p,
        tangent=d1 * inv_speed,
        speed=speed,
        curvature_vector=curvature_vector,
        curvature=curvature,
        torsion=safe_div(jnp.dot(cross, d3), cross_norm**2),
        dcurvature_vector_ds=dk_du * inv_speed,
        dcurvature_ds=dc_du * inv_speed,
    )


def _check_not_parallel(owner: str, name_a: str, a: Any, name_b: str, b: Any) -> None:
    if not (_validate.is_concrete(a) and _validate.is_concrete(b)):
        return
    a, b = np.asarray(a, float), np.asarray(b, float)
    norms = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
    if np.any(np.linalg.norm(np.cross(a, b), axis=-1) <= 1e-12 * norms) or np.any(norms == 0):
        raise ValueError(f"{owner}: `{name_b}` {b.tolist()} must be nonzero and not parallel to `{name_a}` {a.tolist()}.")


def _orthonormal(direction: jax.Array, hint: jax.Array) -> jax.Array:
    """Unit vector along the part of ``hint`` orthogonal to unit ``direction``."""
    return safe_normalize(hint - jnp.dot(hint, direction) * direction)


@pytree_dataclass
class Line(Path):
    """Straight segment ``P(s) = start + s d / |d|``, ``s`` in ``[0, length]``.

    Curvature, torsion and their derivatives are exactly 0.

    Attributes:
        start: ``(3,)`` first point (mm).
        direction: ``(3,)`` direction, any nonzero length (normalized internally).
        length: length of the segment (mm), > 0.
    """

    start: jax.Array
    direction: jax.Array
    length: jax.Array

    arc_length_parametrized = True

    _field_kinds = {"start": _VECTOR, "direction": _VECTOR, "length": _POSITIVE}

    def _check_values(self):
        if _validate.is_concrete(self.direction):
            _validate.check_nonzero_vector("direction", self.direction, "Line")

    @property
    def domain(self):
        return jnp.zeros_like(self.length), self.length

    def point(self, u):
        return self.start + u * safe_normalize(self.direction)

    def derivatives(self, u, order=3):
        # Closed form (cheaper than nested autodiff in the hot loop); tested against it.
        _check_order(order)
        u = _as_parameter(u)
        direction = safe_normalize(self.direction)
        zero = jnp.zeros_like(direction)
        return (self.start + u * direction, direction, zero, zero)[: order + 1]


@pytree_dataclass
class Arc(Path):
    """Planar circular arc of a given radius, parametrized by arc length.

    ``P(s) = start + R sin(s/R) t0 + 2 R sin^2(s / 2R) n0`` for ``s`` in
    ``[0, length]``, with ``t0`` the unit initial tangent and ``n0`` the unit
    part of ``bend`` orthogonal to it (the direction toward the centre).

    Attributes:
        start: ``(3,)`` first point (mm).
        tangent: ``(3,)`` initial tangent direction (normalized internally).
        bend: ``(3,)`` bending direction; only its part orthogonal to ``tangent`` counts.
        radius: radius of curvature R (mm), > 0.
        length: arc length (mm), > 0.
    """

    start: jax.Array
    tangent: jax.Array
    bend: jax.Array
    radius: jax.Array
    length: jax.Array

    arc_length_parametrized = True

    _field_kinds = {"start": _VECTOR, "tangent": _VECTOR, "bend": _VECTOR, "radius": _POSITIVE, "length": _POSITIVE}

    def _check_values(self):
        _check_not_parallel("Arc", "tangent", self.tangent, "bend", self.bend)

    @property
    def domain(self):
        return jnp.zeros_like(self.length), self.length

    def point(self, u):
        return self.derivatives(u, 0)[0]

    def derivatives(self, u, order=3):
        # Closed form (cheaper than nested autodiff in the hot loop); tested against it.
        _check_order(order)
        u = _as_parameter(u)
        t0 = safe_normalize(self.tangent)
        n0 = _orthonormal(t0, self.bend)
        angle = u / self.radius
        sin, cos = jnp.sin(angle), jnp.cos(angle)
        # 1 - cos written as 2 sin^2 to avoid cancellation near the start.
        point = self.start + self.radius * (sin * t0 + 2 * jnp.sin(0.5 * angle) ** 2 * n0)
        d1 = cos * t0 + sin * n0
        d2 = (cos * n0 - sin * t0) / self.radius
        d3 = -d1 / self.radius**2
        return (point, d1, d2, d3)[: order + 1]


@pytree_dataclass
class Helix(Path):
    r"""Curve of constant curvature c > 0 and torsion tau (a circular helix).

    Solving the Frenet-Serret equations with constant ``c``, ``tau``: the frame
    turns about the fixed Darboux axis ``a = (tau t0 + c b0) / w`` at rate
    ``w = sqrt(c^2 + tau^2)``, so

        P(s) = start + (tau / w^2) s (tau t0 + c b0)
               + (c / w^3) sin(w s) (c t0 - tau b0) + (2 c / w^2) sin^2(w s / 2) n0,

    with ``t0`` the unit initial tangent, ``n0`` the unit part of ``normal``
    orthogonal to it, and ``b0 = t0 x n0``. ``tau = 0`` is a circle; ``tau > 0``
    is right-handed. The helix radius is ``c / w^2`` and its axis is parallel to ``a``.

    Attributes:
        start: ``(3,)`` first point (mm).
        tangent: ``(3,)`` initial tangent direction (normalized internally).
        normal: ``(3,)`` initial principal normal direction (orthogonalized internally).
        curvature: c (1/mm), > 0.
        torsion: tau (1/mm), any sign.
        length: arc length (mm), > 0.
    """

    start: jax.Array
    tangent: jax.Array
    normal: jax.Array
    curvature: jax.Array
    torsion: jax.Array
    length: jax.Array

    arc_length_parametrized = True

    _field_kinds = {
        "start": _VECTOR,
        "tangent": _VECTOR,
        "normal": _VECTOR,
        "curvature": _POSITIVE,
        "torsion": _SCALAR,
        "length": _POSITIVE,
    }

    def _check_values(self):
        _check_not_parallel("Helix", "tangent", self.tangent, "normal", self.normal)

    @classmethod
    def from_axis(
        cls,
        start: ArrayLike,
        axis: ArrayLike,
        side: ArrayLike,
        tangent_angle: ArrayLike,
        curvature: ArrayLike,
        length: ArrayLike,
    ) -> "Helix":
        """Right-handed helix whose tangent makes a constant angle with an axis.

        The initial tangent is ``cos(alpha) a + sin(alpha) m`` with ``a`` the unit
        axis and ``m`` the unit part of ``side`` orthogonal to it; the torsion is
        ``c cot(alpha)`` and the helix radius ``sin(alpha)^2 / c``.

        Args:
            start: ``(3,)`` first point (mm).
            axis: ``(3,)`` direction of the helix axis.
            side: ``(3,)`` direction (orthogonal part counts) of the initial tangent's tilt.
            tangent_angle: alpha in ``(0, pi/2]`` (rad), the angle of the tangent to the axis.
            curvature: c (1/mm), > 0.
            length: arc length (mm), > 0.
        """
        if _validate.is_concrete(tangent_angle) and not 0 < float(tangent_angle) <= math.pi / 2:
            raise ValueError(f"Helix.from_axis: `tangent_angle` must be in (0, pi/2] rad, got {float(tangent_angle)}.")
        axis_unit = safe_normalize(jnp.asarray(axis, dtype=jnp.result_type(float)))
        side_unit = _orthonormal(axis_unit, jnp.asarray(side, dtype=axis_unit.dtype))
        tangent = jnp.cos(tangent_angle) * axis_unit + jnp.sin(tangent_angle) * side_unit
        return cls(
            start=start,
            tangent=tangent,
            normal=jnp.cross(axis_unit, side_unit),
            curvature=curvature,
            torsion=curvature / jnp.tan(tangent_angle),
            length=length,
        )

    @property
    def domain(self):
        return jnp.zeros_like(self.length), self.length

    def point(self, u):
        return self.derivatives(u, 0)[0]

    def derivatives(self, u, order=3):
        # Closed form (cheaper than nested autodiff in the hot loop); tested against it.
        _check_order(order)
        u = _as_parameter(u)
        t0 = safe_normalize(self.tangent)
        n0 = _orthonormal(t0, self.normal)
        b0 = jnp.cross(t0, n0)
        c, tau = self.curvature, self.torsion
        w2 = c * c + tau * tau
        w = jnp.sqrt(w2)
        angle = w * u
        sin, cos = jnp.sin(angle), jnp.cos(angle)
        axis = (tau / w2) * (tau * t0 + c * b0)
        turn = c * t0 - tau * b0
        point = self.start + u * axis + (c / (w2 * w)) * sin * turn + (2 * c / w2) * jnp.sin(0.5 * angle) ** 2 * n0
        d1 = axis + (c / w2) * cos * turn + (c / w) * sin * n0
        d2 = c * (cos * n0 - (sin / w) * turn)
        d3 = -c * (cos * turn + w * sin * n0)
        return (point, d1, d2, d3)[: order + 1]


@pytree_dataclass
class Bezier(Path):
    """A single Bezier curve of any degree ``n >= 1``; ``u`` in ``[0, 1]``.

    Smooth everywhere, so curvature, torsion and dc/ds exist at every ``u``
    where ``P' != 0``. The entry point is ``control_points[0]`` and the entry
    tangent points along ``control_points[1] - control_points[0]``: the tuner
    keeps those two fixed. Evaluated by de Casteljau's algorithm (numerically
    stable); the arc length by Gauss-Legendre quadrature.

    Attributes:
        control_points: ``(n + 1, 3)`` control points (mm).
    """

    control_points: jax.Array

    _field_kinds = {"control_points": _POINTS}

    def _check_values(self):
        if not _validate.is_concrete(self.control_points):
            return
        points = np.asarray(self.control_points, float)
        if np.any(np.linalg.norm(points[..., 1, :] - points[..., 0, :], axis=-1) == 0):
            raise ValueError(
                "Bezier: `control_points[1]` must differ from `control_points[0]` "
                f"(together they fix the entry tangent), got {points[..., 0, :].tolist()} for both."
            )
        if points.ndim == 2:
            # |P'(u)| on a grid, in NumPy (cheap, before any tracing): repeated
            # control points can make the speed vanish, where the tangent and
            # the curvature are undefined. P' is the degree n - 1 Bezier of
            # n (P[i + 1] - P[i]), evaluated here in the Bernstein basis.
            n = len(points) - 1
            u = np.linspace(0.0, 1.0, 129)[:, None]
            bernstein = np.stack([math.comb(n - 1, i) * u[:, 0] ** i * (1 - u[:, 0]) ** (n - 1 - i)
                                  for i in range(n)], axis=1)
            speed = np.linalg.norm(bernstein @ (n * np.diff(points, axis=0)), axis=1)
            if np.min(speed) <= 1e-9 * max(np.max(speed), 1e-300):
                where = float(u[np.argmin(speed), 0])
                raise ValueError(
                    f"Bezier: `control_points` give zero speed |P'(u)| = 0 near u = {where:.3g} (repeated or "
                    "folded-back control points): the tangent and the curvature are undefined there.")

    @property
    def length(self) -> jax.Array:
        """Total arc length (mm), by quadrature."""
        return self.arc_length(1.0)

    @property
    def degree(self) -> int:
        """Polynomial degree n (static: the number of control points minus one)."""
        return self.control_points.shape[-2] - 1

    @property
    def domain(self):
        zero = jnp.zeros((), self.control_points.dtype)
        return zero, zero + 1

    def point(self, u):
        return self.derivatives(u, 0)[0]

    def derivatives(self, u, order=3):
        r"""``(P, ..., P^(order))`` at ``u`` in closed form, from one de Casteljau pass.

        After ``n - k`` rounds of de Casteljau at ``u`` the ``k + 1`` points
        left, ``b_0 ... b_k``, give ``P^(k)(u) = n! / (n - k)! \Delta^k b_0``
        (forward differences); ``P^(k) = 0`` for ``k > n``. About four times
        cheaper than the nested forward-mode autodiff of :meth:`Path.derivatives`
        (which it matches to round-off, tested), and the closed loop on a Bezier
        evaluates it at every Newton step of every control period.
        """
        _check_order(order)
        u = _as_parameter(u)
        points, n = self.control_points, self.degree
        stages = {}  # k -> the k + 1 points left after n - k rounds
        while True:
            k = points.shape[-2] - 1
            if k <= order:
                stages[k] = points
            if k == 0:
                break
            # One round of linear interpolation between neighbours.
            points = points[:-1] + u * (points[1:] - points[:-1])
        result = []
        for k in range(order + 1):
            if k > n:
                result.append(jnp.zeros_like(stages[0][0]))
                continue
            differences = stages[k]
            for _ in range(k):
                differences = differences[1:] - differences[:-1]
            result.append(math.perm(n, k) * differences[0])
        return tuple(result)
