r"""Closest-point projection onto a path and the path-relative needle coordinates.

**Projection.** The closest point of the tip ``p`` on a path ``P(u)`` minimizes
``f(u) = |P(u) - p|^2 / 2``. :func:`project` takes a fixed number of Newton
steps on ``f'(u) = (P - p) . P' = 0`` from a warm start (or from the best of a
coarse sampling of the domain), each safeguarded (curvature term of ``f''``
replaced by the Gauss-Newton one where it is not clearly positive, step
length bounded) and clamped to the domain. It is differentiable
by the implicit function theorem (a ``custom_jvp``): at an interior solution
``du = -(d f'(u; path, p)) / f''(u)``; at a clamped end the projection follows
that end of the domain. No ``while_loop`` is on any differentiated path.

**Path frame.** Where the path curves (c > 0) the frame is Frenet-Serret:
tangent ``t``, normal ``n = K / c``, binormal ``b = t x n``. Where it is
straight (c = 0, a :class:`~jneedle.paths.Line` or a straight Bezier) the
Frenet normal is undefined; there the frame is the rotation-minimizing
(parallel-transport) frame of a straight segment, which is constant: ``n`` is
the unit part orthogonal to ``t`` of the coordinate axis least aligned with
``t`` (for a path along +x: ``n = +y``, ``b = +z``). A curve whose curvature
vanishes only at isolated points (a planar S-shaped Bezier) keeps the Frenet
frame, whose normal flips sign there; the frame-free quantities ``|d|``, ``z2``
and ``z3`` do not depend on this choice.

**Errors (paper eq. 8-11, docs/equations.md sec. 3).** With ``p = P(s) + dn n + db b``
and the needle orientation ``R_N = Rx(phi) Rz(theta)`` (eq. 2),

    F_R_N = [t n b]^T R_N = Rz(theta_e) Ry(psi_e) Rx(phi_e)          (yaw-pitch-roll)
    psi_e = -asin(F_R_N[2,0]),  theta_e = atan2(F_R_N[1,0], F_R_N[0,0]),
    phi_e = atan2(F_R_N[2,1], F_R_N[2,2]).

Along the needle's motion these obey eq. (11a-c) as printed and the corrected
(11d-f) of docs/equations.md sec. 3 and 7; the tests check them against finite differences.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from jneedle import _validate
from jneedle._pytree import pytree_dataclass
from jneedle.model import _check_state, rotation_matrix
from jneedle.numerics import cast_floating, safe_atan2, safe_div, safe_norm, safe_normalize
from jneedle.paths import Path, PathGeometry

__all__ = ["PathErrors", "PathFrame", "frame", "frame_from_geometry", "path_errors", "project"]

#: Newton steps of :func:`project` when the caller does not say.
DEFAULT_NEWTON_STEPS = 8
#: Samples of the coarse global search used when no warm start is given.
DEFAULT_NUM_SAMPLES = 64
# Where f''(u) is below this fraction of |P'|^2 (beyond the centre of
# curvature f'' <= 0 and a plain Newton step would climb to a maximum), the
# step is the Gauss-Newton one, f'' replaced by |P'|^2. Above it the step is
# plain Newton, so convergence stays quadratic however small f'' is.
_MIN_CURVATURE_FACTOR = 1e-3
# |f'(u)| below this many ulps of |P'| (|P| + |p| + 1 mm) counts as zero when
# deciding whether the projection is clamped at an end.
_CLAMP_TOLERANCE = 1000
# A single Newton step moves at most this fraction of the domain.
_MAX_STEP_FRACTION = 0.25


@pytree_dataclass
class PathFrame:
    """The path's moving frame at one parameter value.

    Attributes:
        point: ``(3,)`` position on the path (mm).
        tangent: ``(3,)`` unit tangent t.
        normal: ``(3,)`` unit normal n (Frenet, or parallel-transport where straight).
        binormal: ``(3,)`` unit binormal b = t x n.
        curvature: c (1/mm).
        torsion: tau (1/mm).
    """

    point: jax.Array
    tangent: jax.Array
    normal: jax.Array
    binormal: jax.Array
    curvature: jax.Array
    torsion: jax.Array


@pytree_dataclass
class PathErrors:
    """Path-relative coordinates of a needle state (paper eq. 8-11).

    Attributes:
        u: path parameter of the closest point.
        s: arc length of the closest point from the path start (mm).
        dn: signed distance along the normal (mm).
        db: signed distance along the binormal (mm).
        distance: ``|p - P(u)|``, the closest-point distance (mm); equals
            ``sqrt(dn^2 + db^2)`` unless the projection is clamped at an end.
        phi_e: roll of the needle relative to the path frame (rad).
        psi_e: pitch (rad); the tip direction leaves the t-n plane by -psi_e.
        theta_e: yaw (rad) in the t-n plane.
    """

    u: jax.Array
    s: jax.Array
    dn: jax.Array
    db: jax.Array
    distance: jax.Array
    phi_e: jax.Array
    psi_e: jax.Array
    theta_e: jax.Array


def _check_point(p: ArrayLike, owner: str) -> jax.Array:
    if jnp.shape(p) != (3,):
        raise ValueError(f"{owner}: `p` must have shape (3,) (mm), got shape {jnp.shape(p)}; use jax.vmap for batches.")
    p = jnp.asarray(p)
    if not jnp.issubdtype(p.dtype, jnp.floating):
        p = p.astype(jnp.result_type(float))
    return p


def _check_path(path: Path, owner: str) -> Path:
    if not isinstance(path, Path):
        raise ValueError(f"{owner}: `path` must be a jneedle.paths.Path (Line, Arc, Helix, Bezier), got {type(path).__name__}.")
    return path.check()


def _newton_solve(path: Path, p: jax.Array, u0: jax.Array, newton_steps: int) -> jax.Array:
    u_min, u_max = path.domain
    max_step = _MAX_STEP_FRACTION * (u_max - u_min)

    def newton_step(_, u):
        point, d1, d2 = path.derivatives(u, 2)
        offset = point - p
        speed2 = jnp.dot(d1, d1)
        slope = jnp.dot(offset, d1)
        curvature_term = speed2 + jnp.dot(offset, d2)
        curvature_term = jnp.where(curvature_term > _MIN_CURVATURE_FACTOR * speed2, curvature_term, speed2)
        delta = jnp.clip(safe_div(slope, curvature_term), -max_step, max_step)
        return jnp.clip(u - delta, u_min, u_max)

    return jax.lax.fori_loop(0, newton_steps, newton_step, u0)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _project(newton_steps: int, path: Path, p: jax.Array, u0: jax.Array) -> jax.Array:
    return _newton_solve(path, p, u0, newton_steps)


@_project.defjvp
def _project_jvp(newton_steps, primals, tangents):
    path, p, u0 = primals
    path_dot, p_dot, _ = tangents
    u = _project(newton_steps, path, p, u0)

    def slope(path, p):
        # f'(u) at the solution u, as a function of the path and the tip only.
        point, d1 = path.derivatives(u, 1)
        return jnp.dot(point - p, d1)

    value, value_dot = jax.jvp(slope, (path, p), (path_dot, p_dot))
    point, d1, d2 = path.derivatives(u, 2)
    curvature_term = jnp.dot(d1, d1) + jnp.dot(point - p, d2)
    interior = -safe_div(value_dot, curvature_term)
    (u_min, u_max), (u_min_dot, u_max_dot) = jax.jvp(lambda path: path.domain, (path,), (path_dot,))
    # At an end where the unconstrained minimum lies outside, u moves with the
    # end. A slope of round-off size (a tip in the end's normal plane, as at
    # the start of a rollout) counts as interior, so that the one-sided
    # derivative for a tip moving into the path is the one taken.
    tolerance = _CLAMP_TOLERANCE * jnp.finfo(point.dtype).eps * safe_norm(d1) * (safe_norm(point) + safe_norm(p) + 1)
    clamped_low = (u <= u_min) & (value > tolerance)
    clamped_high = (u >= u_max) & (value < -tolerance)
    u_dot = jnp.where(clamped_low, u_min_dot, jnp.where(clamped_high, u_max_dot, interior))
    return u, u_dot


def _coarse_guess(path: Path, p: jax.Array, num_samples: int) -> jax.Array:
    u_min, u_max = path.domain
    grid = jnp.linspace(u_min, u_max, num_samples).astype(p.dtype)
    points = jax.vmap(path.point)(grid)
    best = jnp.argmin(jnp.sum((points - p) ** 2, axis=-1))
    return jax.lax.stop_gradient(grid[best])


def project(
    path: Path,
    p: ArrayLike,
    u_guess: ArrayLike | None = None,
    *,
    newton_steps: int = DEFAULT_NEWTON_STEPS,
    num_samples: int = DEFAULT_NUM_SAMPLES,
) -> jax.Array:
    """Parameter ``u`` of the point of ``path`` closest to ``p``.

    Args:
        path: any :class:`~jneedle.paths.Path`.
        p: ``(3,)`` tip position (mm).
        u_guess: warm start (e.g. the previous step's ``u``). If ``None``, the
            best of ``num_samples`` equally spaced parameters is used.
        newton_steps: number of safeguarded Newton steps (static). From a
            warm start one control period old, 2 or 3 reach round-off.
        num_samples: size of the coarse search when ``u_guess`` is ``None`` (static).

    Returns:
        Scalar ``u`` in the path's domain, differentiable in ``path`` and ``p``.

    Raises:
        ValueError: for a wrong shape of ``p`` or invalid path values.

    Example:
        >>> from jneedle import paths, frenet
        >>> line = paths.Line(start=[0., 0., 0.], direction=[1., 0., 0.], length=140.)
        >>> float(frenet.project(line, jnp.array([30., 2., 1.])))
        30.0
    """
    p = _check_point(p, "project")
    path = cast_floating(_check_path(path, "project"), p.dtype)  # the point sets the precision
    if not _validate.is_count(newton_steps, 1):
        raise ValueError(f"project: `newton_steps` must be an int >= 1, got {newton_steps!r}.")
    if u_guess is None:
        if not _validate.is_count(num_samples, 2):
            raise ValueError(f"project: `num_samples` must be an int >= 2, got {num_samples!r}.")
    else:
        u_guess = jnp.asarray(u_guess, p.dtype)
        if u_guess.shape != ():
            raise ValueError(f"project: `u_guess` must be a scalar, got shape {u_guess.shape}.")
    # num_samples is static and unused with a guess: None then, so that it keys no extra program.
    return _solve(path, p, u_guess, newton_steps, None if u_guess is not None else num_samples)


@functools.partial(jax.jit, static_argnums=(3, 4))
def _solve(path: Path, p: jax.Array, u_guess: jax.Array | None, newton_steps: int,
           num_samples: int | None) -> jax.Array:
    """:func:`project` after its checks, compiled once per path type and option.

    Called eagerly, the Newton ``fori_loop`` (a scan over a new closure) would
    compile again on every call, about 0.3 s each; inside a caller's ``jit``
    this is inlined.
    """
    if u_guess is None:
        u0 = _coarse_guess(path, p, num_samples)
    else:
        u_min, u_max = path.domain
        u0 = jnp.clip(u_guess, u_min, u_max)
    return _project(newton_steps, path, p, u0)


def frame(path: Path, u: ArrayLike) -> PathFrame:
    """The path frame (t, n, b) at parameter ``u``; see the module docstring.

    Args:
        path: any :class:`~jneedle.paths.Path`.
        u: scalar parameter.

    Returns:
        :class:`PathFrame`; orthonormal, finite, with finite gradients, on
        straight paths too.
    """
    u = jnp.asarray(u)
    if jnp.issubdtype(u.dtype, jnp.floating):
        path = cast_floating(path, u.dtype)  # the parameter sets the precision
    return frame_from_geometry(_check_path(path, "frame").geometry(u))


def frame_from_geometry(geometry: PathGeometry) -> PathFrame:
    """The path frame of :func:`frame`, from an already computed :class:`~jneedle.paths.PathGeometry`."""
    tangent = geometry.tangent
    straight = geometry.curvature == 0
    frenet_normal = safe_div(geometry.curvature_vector, geometry.curvature)
    # Parallel transport along a straight segment keeps any normal constant:
    # take the coordinate axis least aligned with t, made orthogonal to it.
    axis = jax.nn.one_hot(jnp.argmin(jnp.abs(tangent)), 3, dtype=tangent.dtype)
    straight_normal = safe_normalize(axis - jnp.dot(axis, tangent) * tangent)
    normal = jnp.where(straight, straight_normal, frenet_normal)
    return PathFrame(
        point=geometry.point,
        tangent=tangent,
        normal=normal,
        binormal=jnp.cross(tangent, normal),
        curvature=geometry.curvature,
        torsion=geometry.torsion,
    )


def path_errors(
    path: Path,
    q: ArrayLike,
    u_guess: ArrayLike | None = None,
    *,
    newton_steps: int = DEFAULT_NEWTON_STEPS,
    num_samples: int = DEFAULT_NUM_SAMPLES,
) -> PathErrors:
    """Path-relative coordinates ``(s, dn, db, phi_e, psi_e, theta_e)`` of a needle state.

    Args:
        path: any :class:`~jneedle.paths.Path`.
        q: state ``(5,)`` = (x, y, z [mm], phi, theta [rad]).
        u_guess: warm start for the projection, or ``None`` (see :func:`project`).
        newton_steps: Newton steps of the projection (static).
        num_samples: coarse-search size when ``u_guess`` is ``None`` (static).

    Returns:
        :class:`PathErrors`, differentiable in ``path`` and ``q``.
    """
    q = _check_state(q, "path_errors")
    path = cast_floating(path, q.dtype)  # the state sets the precision
    p = q[:3]
    u = project(path, p, u_guess, newton_steps=newton_steps, num_samples=num_samples)
    f = frame(path, u)
    offset = p - f.point
    # Rows t, n, b times R_N: the needle orientation seen in the path frame.
    relative = jnp.stack([f.tangent, f.normal, f.binormal]) @ rotation_matrix(q[3], q[4])
    return PathErrors(
        u=u,
        s=path.arc_length(u),
        dn=jnp.dot(offset, f.normal),
        db=jnp.dot(offset, f.binormal),
        distance=safe_norm(offset),
        phi_e=safe_atan2(relative[2, 1], relative[2, 2]),
        psi_e=safe_atan2(-relative[2, 0], safe_norm(relative[:2, 0])),
        theta_e=safe_atan2(relative[1, 0], relative[0, 0]),
    )
