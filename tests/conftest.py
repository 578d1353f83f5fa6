"""Test configuration: float64 everywhere, enabled before JAX computes anything."""

import os
import tempfile

# One compilation cache for the session, shared with the scripts the tests run
# in subprocesses (they inherit the environment): a script that compiles what
# an earlier test compiled loads it instead. Fresh per session, so CI starts cold.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="jneedle-jax-cache-"))

import jax  # noqa: E402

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
