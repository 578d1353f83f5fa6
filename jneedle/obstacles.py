"""Anatomical obstacles the needle shaft must clear.

The needle shaft lies on the tip's past trajectory, so the clearance of a
rollout is the minimum over its active rows of the signed distance from the
tip to each obstacle's surface (negative inside).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from jneedle import _validate
from jneedle._pytree import pytree_dataclass

__all__ = ["Sphere", "signed_distance"]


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
        if jnp.shape(self.center)[-1:] != (3,):
            raise ValueError(f"Sphere: `center` must have shape (3,), got shape {jnp.shape(self.center)}.")
        _validate.check_finite("center", self.center, "Sphere")
        _validate.check_positive("radius", self.radius, "Sphere", "mm")
        return self

    def signed_distance(self, p: ArrayLike) -> jax.Array:
        """Distance from ``p`` ``(3,)`` to the surface (mm); negative inside."""
        return jnp.linalg.norm(jnp.asarray(p) - jnp.asarray(self.center)) - self.radius


def signed_distance(obstacle: Any, p: ArrayLike) -> jax.Array:
    """Signed surface distance of ``p`` to any obstacle (mm)."""
    return obstacle.signed_distance(p)
