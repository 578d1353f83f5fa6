"""Test configuration: float64 everywhere, enabled before JAX computes anything."""

import os

# No persistent compilation cache: with every program cached (min compile time 0) XLA's
# executable serialization segfaulted an xdist worker in 3 of 4 clean-clone runs on
# 2026-12-16 (compilation_cache.put_executable_and_time, tests/test_reference_rollouts.py).
# A developer may still set JAX_COMPILATION_CACHE_DIR for local runs.

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

# Property tests draw the same examples on every run (CI must not flake);
# HYPOTHESIS_PROFILE=explore draws fresh ones.
settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("explore", deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture
def rng():
    """A NumPy random generator with a fixed seed (independent of the library)."""
    return np.random.default_rng(20261213)
