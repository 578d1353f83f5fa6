"""Anatomical obstacles the needle shaft must clear.

The needle shaft lies on the tip's past trajectory, so the clearance of a
rollout is the minimum over its active rows of the signed distance from the
tip to each obstacle's surface (negative inside).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from jneedle import _validate
from jneedle._pytree import pytree_dataclass
from jneedle.numerics import safe_norm, safe_normalize

__all__ = ["Cylinder", "Sphere", "signed_distance"]


@pytree_dataclass
class Sphere:
    """A spherical obstacle.

    Attributes:
        center: ``(3,)`` centre (mm).
        radius: radius (mm), > 0.
    """

    center: Any
    radius: Any

    def check(self) -> "Sphere":
        """Checks concrete values; returns ``self``."""
        if np.shape(self.center)[-1:] != (3,):
            raise ValueError(f"Sphere: `center` must have shape (3,), got shape {jnp.shape(self.center)}.")
        _validate.check_finite("center", self.center, "Sphere")
        _validate.check_positive("radius", self.radius, "Sphere", "mm")
        return self

    def signed_distance(self, p: ArrayLike) -> jax.Array:
        """Distance from ``p`` ``(3,)`` to the surface (mm); negative inside."""
        return jnp.linalg.norm(jnp.asarray(p) - jnp.asarray(self.center)) - self.radius


@pytree_dataclass
class Cylinder:
    """A cylindrical obstacle (a vessel, a nerve), infinite or finite.

    Attributes:
        center: ``(3,)`` a point on the axis; the middle of a finite cylinder (mm).
        axis: ``(3,)`` axis direction (normalized internally).
        radius: radius (mm), > 0.
        length: total length along the axis (mm); ``inf`` for an infinite cylinder.
    """

    center: Any
    axis: Any
    radius: Any
    length: Any = float("inf")

    def check(self) -> "Cylinder":
        """Checks concrete values; returns ``self``."""
        for name in ("center", "axis"):
            if np.shape(getattr(self, name))[-1:] != (3,):
                raise ValueError(f"Cylinder: `{name}` must have shape (3,), got shape {jnp.shape(getattr(self, name))}.")
            _validate.check_finite(name, getattr(self, name), "Cylinder")
        _validate.check_nonzero_vector("axis", self.axis, "Cylinder")
        _validate.check_positive("radius", self.radius, "Cylinder", "mm")
        if _validate.is_concrete(self.length) and not float(self.length) > 0:
            raise ValueError(f"Cylinder: `length` must be > 0 (mm) or inf, got {self.length!r}.")
        return self

    def signed_distance(self, p: ArrayLike) -> jax.Array:
        """Distance from ``p`` ``(3,)`` to the surface (mm); negative inside."""
        axis = safe_normalize(jnp.asarray(self.axis))
        offset = jnp.asarray(p) - jnp.asarray(self.center)
        along = jnp.dot(offset, axis)
        radial = safe_norm(offset - along * axis) - self.radius
        # Exact distance to a finite cylinder: beyond the caps, the distance to
        # the rim or the cap; inside, the nearer of the side and the caps.
        cap = jnp.abs(along) - 0.5 * self.length
        outside = safe_norm(jnp.stack([jnp.maximum(radial, 0.0), jnp.maximum(cap, 0.0)]))
        return jnp.where(jnp.isinf(self.length), radial, jnp.minimum(jnp.maximum(radial, cap), 0.0) + outside)


def signed_distance(obstacle: Any, p: ArrayLike) -> jax.Array:
    """Signed surface distance of ``p`` to any obstacle (mm), after the obstacle's checks (concrete values only)."""
    return obstacle.check().signed_distance(p)
