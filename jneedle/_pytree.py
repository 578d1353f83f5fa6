"""The one pytree convention of jneedle: frozen dataclasses registered with JAX.

Differentiable values (positions, lengths, curvatures, control points) are data
leaves; anything that changes the traced program (a degree, a number of
iterations) is static metadata, declared with :func:`static_field`, so new
numeric values never trigger a recompile.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax

_T = TypeVar("_T")


def pytree_dataclass(cls: type[_T]) -> type[_T]:
    """Makes ``cls`` a frozen dataclass and registers it as a JAX pytree.

    Fields declared with :func:`static_field` become pytree metadata (hashed,
    part of the jit cache key); every other field is a leaf.
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    return jax.tree_util.register_dataclass(cls)


def static_field(**kwargs: Any) -> Any:
    """A dataclass field stored as static pytree metadata (never traced)."""
    metadata = dict(kwargs.pop("metadata", {}))
    metadata["static"] = True
    return dataclasses.field(metadata=metadata, **kwargs)
