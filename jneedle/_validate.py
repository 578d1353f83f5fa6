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
    return isinstance(x, (int, float, complex, np.ndarray, np.generic, jax.Array, list, tuple))


def is_array_like(x: Any) -> bool:
    """True for anything that can stand as an array leaf (tracers included)."""
    return isinstance(x, (jax.core.Tracer, jax.Array, np.ndarray, np.generic, int, float, complex, list, tuple))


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
    check_real(name, x, owner)
    array = np.asarray(x, dtype=float)
    if not np.all(np.isfinite(array) & (array > 0)):
        unit = f" ({unit})" if unit else ""
        raise ValueError(f"{owner}: `{name}` must be finite and > 0{unit}, got {short(array)}.")


def check_finite(name: str, x: Any, owner: str) -> None:
    """Raises ``ValueError`` unless every entry of a concrete ``x`` is real and finite."""
    if not is_concrete(x):
        return
    check_real(name, x, owner)
    array = np.asarray(x, dtype=float)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{owner}: `{name}` must be finite, got {short(array)}.")


def check_real(name: str, x: Any, owner: str) -> None:
    """Raises ``ValueError`` for a concrete complex ``x`` (a cast to float would drop its imaginary part)."""
    if is_concrete(x) and np.iscomplexobj(np.asarray(x)):
        raise ValueError(f"{owner}: `{name}` must be real, got the complex value {short(x)}.")


#: The least precision a rollout accepts: float16/bfloat16 positions stall
#: (1 mm at 1e3 mm is below their resolution of a 1e-2 mm step).
MIN_FLOAT_BITS = 32


def check_precision(name: str, dtype: Any, owner: str) -> None:
    """Raises ``ValueError`` for a floating dtype narrower than float32."""
    dtype = np.dtype(dtype)
    if dtype.kind == "V" or dtype.itemsize * 8 < MIN_FLOAT_BITS:
        raise ValueError(f"{owner}: `{name}` has dtype {dtype.name}; jneedle computes in float32 or float64 "
                         f"(a step of ~1e-2 mm is below the resolution of {dtype.name} at the depths of a needle); "
                         f"cast it with .astype(jnp.float32).")


def check_fits(name: str, x: Any, dtype: Any, owner: str, allow_inf: bool = False) -> None:
    """Raises ``ValueError`` unless a concrete real ``x`` stays finite (not NaN) once cast to ``dtype``.

    A value finite in float64 can overflow float32 (``k1 = 1e300``, a length of
    1e40 mm) and would run as ``inf``; ``allow_inf`` accepts an infinity given
    as such (a target depth of ``inf``: no depth stop), never a NaN.
    """
    if not is_concrete(x):
        return
    check_real(name, x, owner)
    array = np.asarray(x)
    if not np.issubdtype(array.dtype, np.floating):
        array = array.astype(float)
    if np.any(np.isnan(array)):
        raise ValueError(f"{owner}: `{name}` must not be NaN, got {short(array)}.")
    infinite = np.isinf(array)
    if np.any(infinite) and not allow_inf:
        raise ValueError(f"{owner}: `{name}` must be finite, got {short(array)}.")
    with np.errstate(over="ignore"):
        cast = array.astype(np.dtype(dtype))
    if np.any(np.isinf(cast) & ~infinite):
        limit = float(np.finfo(np.dtype(dtype)).max)
        raise ValueError(f"{owner}: `{name}` = {short(array)} overflows {np.dtype(dtype).name} (largest "
                         f"{limit:.3g}); use float64 (jax_enable_x64) or rescale.")


def check_nonzero_vector(name: str, x: Any, owner: str) -> None:
    """Raises ``ValueError`` if a concrete vector (last axis) has zero length."""
    if not is_concrete(x):
        return
    array = np.asarray(x, dtype=float)
    if np.any(np.linalg.norm(array, axis=-1) == 0):
        raise ValueError(f"{owner}: `{name}` must be a nonzero vector, got {short(array)}.")


def is_count(x: Any, minimum: int) -> bool:
    """True for an integer (Python ``int`` or NumPy integer scalar, not ``bool``) that is at least ``minimum``.

    Callers convert with ``int(x)`` where the value is static (a jit cache key).
    """
    integral = isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))
    return integral and int(x) >= minimum
