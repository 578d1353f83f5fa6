"""Test configuration: float64 everywhere, enabled before JAX computes anything."""

import os
import tempfile

# One compilation cache for the session, shared with the scripts the tests run
# in subprocesses (they inherit the environment): a script that compiles what
# an earlier test compiled loads it instead. Fresh per session, so CI starts cold.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="jneedle-jax-cache-"))
# Every program, not only those that took >= 1 s (JAX's default): a script run
# in a subprocess recompiles its hundreds of small programs (eager operations,
# the closures jitted per call), and so do the two xdist workers. Measured on
# test_io.py + test_cli_reliability.py: 104 s of CPU with the default, 58 s.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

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
