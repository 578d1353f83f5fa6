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


# The heaviest files first (seconds per file, measured in a full run on 2 cores, 2026-12-17). `--dist
# loadfile` hands whole files to the workers in collection order once xdist's own reordering (by number of
# tests, which put the heaviest few-test files last) is off: longest first, then the small files fill the
# gaps, so both workers finish together. A stale list only costs time, never a result.
_HEAVIEST_FIRST = (
    "test_optimize_gains.py", "test_simulate.py", "test_tuning.py", "test_control.py", "test_totals.py",
    "test_properties.py", "test_sensing.py", "test_readme.py", "test_tunable.py", "test_outputs.py",
    "test_distributed.py", "test_needlebench.py", "test_composition.py", "test_cli_reliability.py",
    "test_frenet.py", "test_unicycle_kalman.py", "test_paths.py", "test_needlebench_tuning.py",
    "test_reference_rollouts.py", "test_selection.py", "test_sliding_mode.py", "test_duty_cycling.py",
    "test_ekf.py", "test_sharding.py",
)


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    rank = {name: place for place, name in enumerate(_HEAVIEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order
