"""NaN-safe elementary operations (the double-``where`` pattern).

``jnp.where(mask, f(x), g(x))`` alone is not enough at a singular point: the
gradient of the branch that is *not* selected still flows through the
multiplication by zero and turns ``0 * inf`` into NaN. Each function here first
replaces the singular input by a harmless value, evaluates on that, and only
then selects; values *and* gradients are finite everywhere. Tests assert both.

The singular case is always tested as *equality* (``x == 0``), never as
``x > 0``: a NaN input compares False with everything, so it takes the regular
branch and comes out as NaN. A guard written as ``x > 0`` would send NaN to the
fallback and hide it (a NaN tip would look exactly on the path).

This is the only module that should need these guards; everything else calls it.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

__all__ = ["cast_floating", "compensated_add", "safe_atan2", "safe_div", "safe_norm", "safe_normalize", "safe_sqrt", "sinc"]



def _sinc_series_radius(dtype) -> float:
    """|x| below which the 4-term Taylor series of sin(x)/x is used.

    There its truncation error x**8 / 9! is below half an ulp (0.04 in
    float64, 0.5 in float32), and it avoids the cancellation in the derivative
    (x cos x - sin x) / x**2 of the direct formula, which is worst just above
    the switch.
    """
    return 0.8 * (float(jnp.finfo(dtype).eps) * 362880.0) ** 0.125


def safe_norm(x: ArrayLike, axis: int = -1, keepdims: bool = False) -> jnp.ndarray:
    """Euclidean norm whose gradient at ``x = 0`` is 0 instead of NaN; NaN for a NaN entry.

    Args:
        x: array of any shape.
        axis: the axis reduced.
        keepdims: keep the reduced axis with length 1.

    Returns:
        ``|x|`` along ``axis``.
    """
    x = jnp.asarray(x)
    squared = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    zero = squared == 0
    return jnp.where(zero, 0, jnp.sqrt(jnp.where(zero, 1, squared)))


def safe_sqrt(x: ArrayLike) -> jnp.ndarray:
    """``sqrt(max(x, 0))`` with a zero (not infinite) gradient at ``x <= 0``; NaN for NaN."""
    x = jnp.asarray(x)
    nonpositive = x <= 0
    return jnp.where(nonpositive, 0, jnp.sqrt(jnp.where(nonpositive, 1, x)))


def safe_div(numerator: ArrayLike, denominator: ArrayLike, fallback: ArrayLike = 0.0) -> jnp.ndarray:
    """``numerator / denominator``, or ``fallback`` where the denominator is exactly 0."""
    denominator = jnp.asarray(denominator)
    zero = denominator == 0
    quotient = jnp.asarray(numerator) / jnp.where(zero, 1, denominator)
    return jnp.where(zero, fallback, quotient)


def safe_normalize(x: ArrayLike, fallback: ArrayLike | None = None, axis: int = -1) -> jnp.ndarray:
    """Unit vector ``x / |x|``; ``fallback`` (default: zeros) where ``x = 0``; NaN where ``x`` has a NaN.

    Args:
        x: vectors along ``axis``.
        fallback: returned where ``|x| = 0``; broadcast against ``x``.
        axis: the vector axis.
    """
    x = jnp.asarray(x)
    norm = safe_norm(x, axis=axis, keepdims=True)
    zero = norm == 0
    unit = x / jnp.where(zero, 1, norm)
    if fallback is None:
        fallback = jnp.zeros_like(x)
    return jnp.where(zero, fallback, unit)


def safe_atan2(y: ArrayLike, x: ArrayLike) -> jnp.ndarray:
    """``atan2(y, x)``, 0 with zero gradient at the undefined point ``x = y = 0``."""
    y, x = jnp.asarray(y), jnp.asarray(x)
    origin = (x == 0) & (y == 0)
    return jnp.where(origin, 0, jnp.arctan2(jnp.where(origin, 0, y), jnp.where(origin, 1, x)))


def sinc(x: ArrayLike) -> jnp.ndarray:
    """Unnormalized sinc ``sin(x) / x`` with ``sinc(0) = 1``, smooth to all orders.

    Note ``jnp.sinc`` is the *normalized* ``sin(pi x) / (pi x)``.
    """
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    small = jnp.abs(x) < _sinc_series_radius(x.dtype)
    x_small = jnp.where(small, x, 0)
    x2 = x_small * x_small
    series = 1 - x2 / 6 * (1 - x2 / 20 * (1 - x2 / 42))
    x_large = jnp.where(small, 1, x)
    return jnp.where(small, series, jnp.sin(x_large) / x_large)


def compensated_add(total: jax.Array, compensation: jax.Array, increment: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One step of Kahan's compensated summation: ``(total + increment, new compensation)``.

    A long rollout adds ~1e-2 mm per step to a position of up to ~1e4 mm; in
    float32 each plain addition rounds away up to half an ulp of the total
    (~5e-4 mm at 1e4 mm), always in the same direction when the increment is
    constant, so the error grows linearly with the number of steps. Carrying
    the rounding error in ``compensation`` and feeding it back into the next
    increment keeps the sum within a few ulp of the exact one, independent of
    the number of steps (Kahan, "Further remarks on reducing truncation
    errors", Commun. ACM 8(1), 1965). The first call takes ``compensation = 0``.
    Exact in value for the tangents too: the compensation's derivative is 0.

    Args:
        total: the running sum, any shape.
        compensation: the rounding error carried from the last step (same shape).
        increment: what to add (same shape).

    Returns:
        ``(new_total, new_compensation)``.
    """
    corrected = increment - compensation
    new_total = total + corrected
    return new_total, (new_total - total) - corrected


def cast_floating(tree: Any, dtype) -> Any:
    """Floating leaves of ``tree`` (Python floats included) as arrays of ``dtype``; other leaves unchanged.

    The library's precision rule: the state (or point) sets the dtype, and
    paths, controllers and scalars follow it, so that a float32 state gives a
    float32 result whatever the other inputs are (and one jit cache entry
    whether a value came as a Python float or an array).
    """

    if not jnp.issubdtype(dtype, jnp.floating):
        return tree

    def cast(leaf):
        python_number = isinstance(leaf, (int, float)) and not isinstance(leaf, bool)
        if python_number or (hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jnp.floating)):
            return jnp.asarray(leaf, dtype)
        return leaf

    return jax.tree.map(cast, tree)
