"""Test configuration: float64 everywhere, enabled before JAX computes anything."""

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def rng():
    """A NumPy random generator with a fixed seed (independent of the library)."""
    return np.random.default_rng(20261213)
