r"""Smooth, differentiable loss terms of a closed-loop rollout, for tuning.

Each term is a pure function of a :class:`~jneedle.closed_loop.Trajectory`
(one needle; ``vmap`` for a batch) and the scenario's geometry. Only the
``active`` rows count. With ``T`` a softness length (mm):

* tracking: mean over time of ``|d|^2`` (mm^2), the squared RMSE;
* target: ``|p_final - target|^2`` (mm^2);
* soft clearance: ``-T logsumexp(-sd_k / T)`` over the ``n`` rows ``k`` and
  all obstacles, a smooth lower bound of the exact minimum signed distance
  ``sd`` (the shaft lies on the tip's past trajectory) that lies within
  ``T log n`` of it; the temperature is ``T = bias / log n``, so whatever the
  row count the soft minimum sits at most ``bias`` (default 0.05 mm) below the
  exact one. The hinge ``h softplus((margin - clearance) / h)`` (mm, ``h`` =
  0.02 mm) is ~0 once the clearance exceeds the margin by a few ``h``: together,
  the penalty at ``margin + 0.2`` mm is below 1e-4 of its value at ``margin - 1``
  mm, for any number of rows (tested with 20,000);
* reach: the needle's angle to the insertion axis at depth ``x`` is
  ``asin(sin theta0 + kappa (x - x0))`` whatever the rotation does (the
  invariant ``sin(theta) - kappa x`` of eq. 1-6, :mod:`jneedle.model`): a path whose
  tangent is steeper cannot be followed. :func:`reach_penalty` is the mean over
  the path of ``(relu(path angle - allowed angle) / 0.1 rad)^2``, exactly 0 on a
  reachable path, with the allowed angle that of the stiffest plant
  ``kappa_min`` less a relative margin;
* effort: mean of ``(omega / omega_max)^2`` (spinning drills tissue), and
  the smooth time at saturation, mean of ``sigmoid((|omega_raw| / omega_max - 1) / h)``;
* alignment: the hinge ``T_a softplus((C_min - C_soft) / T_a)`` on the soft
  minimum ``C_soft`` over the rows of ``C = e.t``, the cosine between the tip
  direction and the path tangent. The FL law is singular at ``C = 0``
  (eq. 17 divides by it) and a trajectory that gets there stops with status
  ``singular_controller``; a path that keeps ``C`` away from 0 for every
  plant in the batch is one the needle can follow to the end. (In the
  paper's obstacle scenario the needle's angle grows to ~1 rad while the
  arc's tangent falls to -0.57 rad: a plant 8 % stiffer than nominal gets
  there before the target.)
* path curvature: mean over the path of the smooth hinge
  ``h softplus((c / c_max - 1) / h)``, ~0 below ``c_max``, so that the path
  transform stays valid for the tube ``|dn| < 1/c`` the needle needs.

:class:`LossWeights` combines them; :func:`loss_terms` returns all of them.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from jneedle._pytree import pytree_dataclass
from jneedle.closed_loop import Trajectory
from jneedle.numerics import safe_atan2, safe_norm
from jneedle.paths import Path

__all__ = [
    "LOSS_OUTPUTS",
    "LossWeights",
    "clearance_penalty",
    "curvature_penalty",
    "effort",
    "loss_terms",
    "reach_penalty",
    "saturation_time",
    "soft_alignment",
    "soft_clearance",
    "target_loss",
    "total_loss",
    "tracking_loss",
    "weighted_terms",
    "WEIGHTED_TERMS",
]


#: The row fields :func:`loss_terms` reads (``simulate(outputs=LOSS_OUTPUTS)``).
LOSS_OUTPUTS = ("state", "omega", "omega_raw", "distance", "alignment", "active")


@pytree_dataclass
class LossWeights:
    """Weights and shapes of the tuning loss (all differentiable leaves).

    Attributes:
        tracking: weight of the mean squared distance (1/mm^2).
        target: weight of the squared target error (1/mm^2).
        clearance: weight of the clearance hinge (1/mm).
        effort: weight of the mean ``(omega / omega_max)^2``.
        saturation: weight of the smooth fraction of time at saturation.
        curvature: weight of the path-curvature penalty.
        margin: required clearance from every obstacle surface (mm).
        softness: width ``h`` of the clearance hinge (mm).
        clearance_bias: the most the soft minimum over the rows may sit below the
            exact clearance (mm); sets its temperature ``bias / log(rows)``.
        curvature_max: path curvature above which the penalty grows (1/mm).
        alignment: weight of the alignment hinge.
        alignment_min: required smallest cosine ``e.t`` between tip and path tangent.
        alignment_softness: softness ``T_a`` of the alignment soft-min and hinge.
        reach: weight of :func:`reach_penalty`.
        reach_margin: relative curvature margin of the reach constraint: the path
            must be followable by a plant of curvature ``(1 - reach_margin) kappa_min``.
    """

    tracking: Any = 10.0
    target: Any = 1.0
    clearance: Any = 10.0
    effort: Any = 1e-3
    saturation: Any = 1e-3
    curvature: Any = 1.0
    margin: Any = 2.0
    softness: Any = 0.02
    clearance_bias: Any = 0.05
    curvature_max: Any = 0.02
    alignment: Any = 1.0
    alignment_min: Any = 0.2
    alignment_softness: Any = 0.02
    reach: Any = 10.0
    reach_margin: Any = 0.1


def _weights(trajectory: Trajectory, field: str, owner: str) -> tuple[jax.Array, jax.Array]:
    """The active rows' weights and the row field ``field`` that ``owner`` averages over them."""
    values = getattr(trajectory.require(field, "active", owner=owner), field)
    return trajectory.active.astype(values.dtype), values


def tracking_loss(trajectory: Trajectory) -> jax.Array:
    """Mean over the active rows of the squared closest-point distance (mm^2)."""
    weights, distance = _weights(trajectory, "distance", "tracking_loss")
    return jnp.sum(weights * distance**2) / jnp.maximum(jnp.sum(weights), 1)


def target_loss(trajectory: Trajectory, target: ArrayLike) -> jax.Array:
    """Squared distance from the final tip position to ``target`` (mm^2)."""
    offset = trajectory.final_state[:3] - jnp.asarray(target)
    return jnp.dot(offset, offset)


def soft_clearance(trajectory: Trajectory, obstacles: Sequence[Any], bias: ArrayLike = 0.05) -> jax.Array:
    """Smooth minimum over active rows and obstacles of the signed surface distance (mm).

    ``-T logsumexp(-sd / T)`` with ``T = bias / log(n)`` for ``n`` rows times
    obstacles: between ``min(sd) - bias`` and ``min(sd)``, a conservative
    clearance whose error does not grow with the number of rows. ``inf``-free:
    without obstacles it returns a large positive number (1e6 mm).
    """
    positions = trajectory.require("state", "active", owner="soft_clearance").state[:, :3]
    if not obstacles:
        return jnp.asarray(1e6, positions.dtype)
    distances = jnp.stack([jax.vmap(obstacle.signed_distance)(positions) for obstacle in obstacles])
    # Inactive rows (after the stop) are moved far away rather than dropped,
    # which keeps shapes static.
    distances = jnp.where(trajectory.active[None, :], distances, 1e6)
    temperature = bias / math.log(max(distances.size, 2))
    return -temperature * jax.nn.logsumexp(-distances / temperature)


def clearance_penalty(clearance: ArrayLike, margin: ArrayLike, softness: ArrayLike = 0.02) -> jax.Array:
    """``T softplus((margin - clearance) / T)`` (mm): ~0 once clear, linear when violated."""
    return softness * jax.nn.softplus((margin - clearance) / softness)


def effort(trajectory: Trajectory, omega_max: ArrayLike) -> jax.Array:
    """Mean over the active rows of ``(omega / omega_max)^2`` (dimensionless, in [0, 1])."""
    weights, omega = _weights(trajectory, "omega", "effort")
    return jnp.sum(weights * (omega / omega_max) ** 2) / jnp.maximum(jnp.sum(weights), 1)


def saturation_time(trajectory: Trajectory, omega_max: ArrayLike, sharpness: float = 0.05) -> jax.Array:
    """Smooth fraction of the active rows at saturation: mean of ``sigmoid((|omega_raw| / omega_max - 1) / h)``."""
    weights, omega_raw = _weights(trajectory, "omega_raw", "saturation_time")
    excess = jnp.abs(omega_raw) / omega_max - 1
    return jnp.sum(weights * jax.nn.sigmoid(excess / sharpness)) / jnp.maximum(jnp.sum(weights), 1)


def soft_alignment(trajectory: Trajectory, softness: ArrayLike = 0.02) -> jax.Array:
    """Smooth minimum over the active rows of ``C = e.t`` (``-T logsumexp(-C / T)``)."""
    trajectory.require("alignment", "active", owner="soft_alignment")
    alignment = jnp.where(trajectory.active, trajectory.alignment, 1e3)
    return -softness * jax.nn.logsumexp(-alignment / softness)


def curvature_penalty(path: Path, curvature_max: ArrayLike, num: int = 33, sharpness: float = 0.05) -> jax.Array:
    """Mean over ``num`` parameter values of ``h softplus((c / c_max - 1) / h)`` (dimensionless).

    A smooth hinge of width ``h = sharpness``: ``< 1e-5`` wherever ``c <=
    c_max / 2``, ``c / c_max - 1`` once ``c`` exceeds ``c_max`` by a few ``h``.
    """
    u_min, u_max = path.domain
    curvatures = jax.vmap(lambda u: path.geometry(u).curvature)(jnp.linspace(u_min, u_max, num))
    excess = curvatures / curvature_max - 1
    return jnp.mean(sharpness * jax.nn.softplus(excess / sharpness))


def reach_penalty(path: Path, start: ArrayLike, kappa_min: ArrayLike, margin: ArrayLike = 0.1,
                  num: int = 129, scale: float = 0.1) -> jax.Array:
    """Mean over ``num`` path parameters of ``(relu(alpha - beta) / scale)^2`` (dimensionless).

    ``alpha`` is the angle between the path tangent and the insertion axis x;
    ``beta = asin(sin theta0 + (1 - margin) kappa_min (x - x0))`` the largest
    angle a plant of the stiffest curvature ``kappa_min`` (less a relative
    ``margin``) can have at the path point's depth ``x`` (``sin(theta) -
    kappa x`` is constant along the model of :mod:`jneedle.model`, eq. 1-6). Exactly 0 on a reachable
    path, smooth (C1) across the boundary. :func:`jneedle.scenarios.turning_limit`
    is the exact check.

    Args:
        path: the desired path.
        start: ``(5,)`` the needle's start (``x0 = start[0]``, ``theta0 = start[4]``) (mm, rad).
        kappa_min: the smallest plant curvature of the uncertainty (1/mm).
        margin: relative curvature margin.
        num: parameters sampled (static).
        scale: angle scale of the penalty (rad).
    """
    start = jnp.asarray(start)
    u_min, u_max = path.domain
    geometry = jax.vmap(path.geometry)(jnp.linspace(u_min, u_max, num))
    tangent = geometry.tangent
    alpha = safe_atan2(safe_norm(tangent[:, 1:]), tangent[:, 0])
    sine = jnp.abs(jnp.sin(start[4])) + (1 - margin) * kappa_min * (geometry.point[:, 0] - start[0])
    # Beyond sin = 1 every angle up to pi/2 is reachable; the clip has no
    # gradient there, and none is needed.
    beta = jnp.arcsin(jnp.clip(sine, -1.0, 1.0))
    return jnp.mean((jax.nn.relu(alpha - beta) / scale) ** 2)


def loss_terms(
    path: Path,
    trajectory: Trajectory,
    *,
    target: ArrayLike,
    obstacles: Sequence[Any],
    omega_max: ArrayLike,
    weights: LossWeights,
    start: ArrayLike | None = None,
    kappa_min: ArrayLike | None = None,
) -> dict[str, jax.Array]:
    """Every term of the loss for one trajectory (unweighted), plus its soft clearance.

    Args:
        start, kappa_min: the nominal start ``(5,)`` and the stiffest plant
            curvature (1/mm) of :func:`reach_penalty`; without them the reach term is 0.

    Returns:
        dict with ``tracking`` (mm^2), ``target`` (mm^2), ``clearance_penalty``
        (mm), ``effort``, ``saturation``, ``curvature``, ``alignment_penalty``,
        ``reach``, and the soft minima ``soft_clearance`` (mm) and ``soft_alignment``.
    """
    clearance = soft_clearance(trajectory, obstacles, weights.clearance_bias)
    alignment = soft_alignment(trajectory, weights.alignment_softness)
    reach = (jnp.zeros((), trajectory.final_state.dtype) if start is None or kappa_min is None
             else reach_penalty(path, start, kappa_min, weights.reach_margin))
    return {
        "tracking": tracking_loss(trajectory),
        "target": target_loss(trajectory, target),
        "clearance_penalty": clearance_penalty(clearance, weights.margin, weights.softness),
        "effort": effort(trajectory, omega_max),
        "saturation": saturation_time(trajectory, omega_max),
        "curvature": curvature_penalty(path, weights.curvature_max),
        "alignment_penalty": clearance_penalty(alignment, weights.alignment_min, weights.alignment_softness),
        "reach": reach,
        "soft_clearance": clearance,
        "soft_alignment": alignment,
    }


#: The weighted terms of :func:`total_loss`, with the :class:`LossWeights` field of each.
WEIGHTED_TERMS = {"tracking": "tracking", "target": "target", "clearance_penalty": "clearance", "effort": "effort",
                  "saturation": "saturation", "curvature": "curvature", "alignment_penalty": "alignment",
                  "reach": "reach"}


def weighted_terms(terms: dict[str, jax.Array], weights: LossWeights) -> dict[str, jax.Array]:
    """Each term of :func:`loss_terms` (or its batch mean) times its weight; they sum to :func:`total_loss`."""
    return {name: getattr(weights, field) * terms[name] for name, field in WEIGHTED_TERMS.items()}


def total_loss(terms: dict[str, jax.Array], weights: LossWeights) -> jax.Array:
    """Weighted sum of the terms of :func:`loss_terms` (each may be a batch mean)."""
    return sum(weighted_terms(terms, weights).values())
