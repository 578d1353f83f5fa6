"""Helpers shared by the tests: independent NumPy rotation matrices, a cheaply compiled ``jit``, and a loader of
the benchmark scripts."""

from __future__ import annotations

import functools
import importlib.util
import math
import os
import sys
import types

import jax
import numpy as np

# The tests run small programs once: cheap XLA compilation (no LLVM optimization;
# IEEE semantics are unchanged) roughly halves the time of the files that use it.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
try:
    jax.jit(lambda x: x + 1, compiler_options=FAST_COMPILE)(1.0)
except Exception:  # an XLA without these options
    FAST_COMPILE = {}
fast_jit = functools.partial(jax.jit, compiler_options=FAST_COMPILE)

BENCHMARKS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks")


def load_benchmark(name: str) -> types.ModuleType:
    """The script ``benchmarks/<name>.py`` as a module (registered under ``name``: dataclasses look it up there)."""
    spec = importlib.util.spec_from_file_location(name, os.path.join(BENCHMARKS, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(name, module)
    spec.loader.exec_module(module)
    return module


def rx(a: float) -> np.ndarray:
    """Rotation by ``a`` (rad) about x."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def ry(a: float) -> np.ndarray:
    """Rotation by ``a`` (rad) about y."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rz(a: float) -> np.ndarray:
    """Rotation by ``a`` (rad) about z."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
