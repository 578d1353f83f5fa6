r"""Tracking metrics of a closed-loop :class:`~jneedle.closed_loop.Trajectory` (paper Table I).

Definitions (docs/equations.md sec. 10):

* ``e_y``, ``e_z``: lateral deviation of the tip from the path *at the same
  depth* x: ``y - y_path(x)``, ``z - z_path(x)``, where ``P(u_x)`` is the path
  point with ``P_x(u_x) = x`` (paths monotone in x). Table I reports
  ``max |e_y|`` and ``max |e_z|`` over the insertion.
* RMSE: root mean square over time of the closest-point distance ``|d|``.
* target error: distance from the final tip position to the target (default:
  the path end).
* clearance: minimum over the trajectory of the signed distance to each
  obstacle surface (the shaft lies on the tip's past trajectory).
* saturated fraction: fraction of control periods with ``|omega|`` at the limit.

Only the ``active`` rows (reached before the trajectory stopped) count.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from jneedle._pytree import pytree_dataclass
from jneedle.paths import Path
from jneedle.closed_loop import Trajectory

__all__ = ["METRIC_OUTPUTS", "TrackingMetrics", "clearance", "depth_parameter", "lateral_errors", "rmse",
           "saturated_fraction", "target_error", "tracking_metrics"]

#: The row fields :func:`tracking_metrics` reads (``simulate(outputs=METRIC_OUTPUTS)``).
METRIC_OUTPUTS = ("state", "omega", "distance", "active")

# Bisection halvings of the domain for depth_parameter: 2^-60 of any domain
# is below float64 resolution.
_BISECTIONS = 60


@pytree_dataclass
class TrackingMetrics:
    """Summary of one trajectory (mm unless said).

    Attributes:
        max_abs_e_y: Table I ``e_y``.
        max_abs_e_z: Table I ``e_z``.
        rmse: Table I RMSE of the closest-point distance.
        target_error: final tip to target distance.
        clearance: minimum signed distance to the obstacle surfaces (inf without obstacles).
        saturated_fraction: fraction of periods at the rotation limit (dimensionless).
        final_depth: x of the final tip position.
        status: :class:`~jneedle.closed_loop.Status` code.
    """

    max_abs_e_y: jax.Array
    max_abs_e_z: jax.Array
    rmse: jax.Array
    target_error: jax.Array
    clearance: jax.Array
    saturated_fraction: jax.Array
    final_depth: jax.Array
    status: jax.Array


def depth_parameter(path: Path, x: ArrayLike) -> jax.Array:
    """Parameter ``u`` with ``P_x(u) = x``, for a path whose x grows along it.

    Bisection over the domain (clamped at its ends), then one Newton step so
    that the result is differentiable in ``x`` and the path.
    """
    x = jnp.asarray(x)
    u_min, u_max = path.domain

    def halve(_, bounds):
        low, high = bounds
        mid = 0.5 * (low + high)
        below = path.point(mid)[0] < x
        return jnp.where(below, mid, low), jnp.where(below, high, mid)

    low, high = jax.lax.fori_loop(0, _BISECTIONS, halve, (u_min + 0 * x, u_max + 0 * x))
    u = jax.lax.stop_gradient(0.5 * (low + high))
    point, d1 = path.derivatives(u, 1)
    return jnp.clip(u - (point[0] - x) / d1[0], u_min, u_max)


def lateral_errors(path: Path, trajectory: Trajectory) -> tuple[jax.Array, jax.Array]:
    """``(e_y, e_z)``, each ``(N + 1,)`` (mm): tip minus path at the same depth."""
    positions = trajectory.require("state", owner="lateral_errors").state[:, :3]
    reference = jax.vmap(lambda p: path.point(depth_parameter(path, p[0])))(positions)
    return positions[:, 1] - reference[:, 1], positions[:, 2] - reference[:, 2]


def _active_mean(values, active):
    weights = active.astype(values.dtype)
    return jnp.sum(values * weights) / jnp.maximum(jnp.sum(weights), 1)


def rmse(trajectory: Trajectory) -> jax.Array:
    """Root mean square over the active rows of the closest-point distance (mm)."""
    trajectory.require("distance", "active", owner="rmse")
    return jnp.sqrt(_active_mean(trajectory.distance**2, trajectory.active))


def target_error(trajectory: Trajectory, target: ArrayLike) -> jax.Array:
    """Distance from the final tip position to ``target`` ``(3,)`` (mm)."""
    return jnp.linalg.norm(trajectory.final_state[:3] - jnp.asarray(target))


def clearance(trajectory: Trajectory, obstacles: Sequence[Any]) -> jax.Array:
    """Minimum over active rows and obstacles of the signed surface distance (mm); inf if none.

    Raises:
        ValueError: an obstacle with a concrete NaN, non-positive or otherwise invalid field.
    """
    for obstacle in obstacles:
        obstacle.check()
    positions = trajectory.require("state", "active", owner="clearance").state[:, :3]
    result = jnp.asarray(jnp.inf, positions.dtype)
    for obstacle in obstacles:
        distances = jax.vmap(obstacle.signed_distance)(positions)
        result = jnp.minimum(result, jnp.min(jnp.where(trajectory.active, distances, jnp.inf)))
    return result


def saturated_fraction(trajectory: Trajectory, omega_max: ArrayLike, relative_tolerance: float = 1e-6) -> jax.Array:
    """Fraction of active rows with ``|omega| >= omega_max (1 - relative_tolerance)``."""
    trajectory.require("omega", "active", owner="saturated_fraction")
    saturated = jnp.abs(trajectory.omega) >= jnp.asarray(omega_max) * (1 - relative_tolerance)
    return _active_mean(saturated.astype(trajectory.omega.dtype), trajectory.active)


def tracking_metrics(
    path: Path,
    trajectory: Trajectory,
    *,
    target: ArrayLike | None = None,
    obstacles: Sequence[Any] = (),
    omega_max: ArrayLike = 10.0,
) -> TrackingMetrics:
    """All of :class:`TrackingMetrics` for one trajectory (jitted; vmap it for a batch).

    Args:
        path: the desired path.
        trajectory: an unbatched :class:`~jneedle.closed_loop.Trajectory`.
        target: ``(3,)`` target (mm); default: the path end.
        obstacles: obstacles with a ``signed_distance(p)`` method.
        omega_max: the rotation limit used (rad/s).

    Raises:
        ValueError: an invalid concrete obstacle (checked before tracing).
    """
    for obstacle in obstacles:
        obstacle.check()
    return _tracking_metrics(path, trajectory, target=target, obstacles=obstacles, omega_max=omega_max)


@jax.jit
def _tracking_metrics(path, trajectory, *, target, obstacles, omega_max) -> TrackingMetrics:
    if trajectory.require(*METRIC_OUTPUTS, owner="tracking_metrics").state.ndim != 2:
        raise ValueError("tracking_metrics: pass one trajectory; use jax.vmap for a batch.")
    e_y, e_z = lateral_errors(path, trajectory)
    active = trajectory.active
    if target is None:
        target = path.point(path.domain[1])
    return TrackingMetrics(
        max_abs_e_y=jnp.max(jnp.where(active, jnp.abs(e_y), 0.0)),
        max_abs_e_z=jnp.max(jnp.where(active, jnp.abs(e_z), 0.0)),
        rmse=rmse(trajectory),
        target_error=target_error(trajectory, target),
        clearance=clearance(trajectory, obstacles),
        saturated_fraction=saturated_fraction(trajectory, omega_max),
        final_depth=trajectory.final_state[0],
        status=trajectory.status,
    )
