"""Eager input checks, run in plain Python before anything is traced.

Every check names the field, the offending value and the allowed range. Value
checks run only on concrete inputs: inside ``jit``/``vmap`` the values are
tracers (and pytree unflattening may pass placeholders), so only shapes, which
are static, can be checked there.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np


def is_concrete(x: Any) -> bool:
    """True for Python numbers and concrete (non-traced) NumPy/JAX arrays."""
    if isinstance(x, jax.core.Tracer):
        return False
    return isinstance(x, (int, float, np.ndarray, np.generic, jax.Array, list, tuple))


def is_array_like(x: Any) -> bool:
    """True for anything that can stand as an array leaf (tracers included)."""
    return isinstance(x, (jax.core.Tracer, jax.Array, np.ndarray, np.generic, int, float, list, tuple))


def short(value: Any) -> str:
    """A value as an error message shows it (scalars, small arrays, else the shape)."""
    array = np.asarray(value)
    if array.ndim == 0:
        return repr(array.item())
    if array.size <= 6:
        return np.array2string(array, precision=6, separator=", ")
    return f"array of shape {array.shape}"


def check_positive(name: str, x: Any, owner: str, unit: str = "") -> None:
    """Raises ``ValueError`` unless every entry of a concrete ``x`` is finite and > 0."""
    if not is_concrete(x):
        return
    array = np.asarray(x, dtype=float)
    if not np.all(np.isfinite(array) & (array > 0)):
        unit = f" ({unit})" if unit else ""
        raise ValueError(f"{owner}: `{name}` must be finite and > 0{unit}, got {short(array)}.")


def check_finite(name: str, x: Any, owner: str) -> None:
    """Raises ``ValueError`` unless every entry of a concrete ``x`` is finite."""
    if not is_concrete(x):
        return
    array = np.asarray(x, dtype=float)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{owner}: `{name}` must be finite, got {short(array)}.")


def check_nonzero_vector(name: str, x: Any, owner: str) -> None:
    """Raises ``ValueError`` if a concrete vector (last axis) has zero length."""
    if not is_concrete(x):
        return
    array = np.asarray(x, dtype=float)
    if np.any(np.linalg.norm(array, axis=-1) == 0):
        raise ValueError(f"{owner}: `{name}` must be a nonzero vector, got {short(array)}.")


def is_count(x: Any, minimum: int) -> bool:
    """True for a Python ``int`` (not ``bool``) that is at least ``minimum``."""
    return isinstance(x, int) and not isinstance(x, bool) and x >= minimum
