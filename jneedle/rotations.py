"""Elementary rotation matrices about the coordinate axes.

``rot_x(a) @ v`` rotates ``v`` by angle ``a`` (rad, right-handed) about the x
axis, and likewise for y and z. The needle orientation of the paper's eq. (2)
is ``rot_x(phi) @ rot_z(theta)``; the path-relative orientation of docs/equations.md sec. 3
is ``rot_z(theta_e) @ rot_y(psi_e) @ rot_x(phi_e)``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.typing import ArrayLike

__all__ = ["rot_x", "rot_y", "rot_z"]


def _rotation(angle: ArrayLike, axis: int) -> jnp.ndarray:
    angle = jnp.asarray(angle)
    c, s = jnp.cos(angle), jnp.sin(angle)
    one, zero = jnp.ones_like(c), jnp.zeros_like(c)
    # Rows of the rotation about `axis`, built so that the other two axes
    # (i, j) in cyclic order satisfy R e_i = c e_i + s e_j.
    i, j = (axis + 1) % 3, (axis + 2) % 3
    rows = [[zero, zero, zero] for _ in range(3)]
    rows[axis][axis] = one
    rows[i][i], rows[i][j] = c, -s
    rows[j][i], rows[j][j] = s, c
    return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


def rot_x(angle: ArrayLike) -> jnp.ndarray:
    """Rotation by ``angle`` (rad) about the x axis; shape ``angle.shape + (3, 3)``."""
    return _rotation(angle, 0)


def rot_y(angle: ArrayLike) -> jnp.ndarray:
    """Rotation by ``angle`` (rad) about the y axis; shape ``angle.shape + (3, 3)``."""
    return _rotation(angle, 1)


def rot_z(angle: ArrayLike) -> jnp.ndarray:
    """Rotation by ``angle`` (rad) about the z axis; shape ``angle.shape + (3, 3)``."""
    return _rotation(angle, 2)
