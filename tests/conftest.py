"""Test configuration: float64 everywhere, enabled before JAX computes anything."""

import os

# No persistent compilation cache: with every program cached (min compile time 0) XLA's
# executable serialization segfaulted an xdist worker in 3 of 4 clean-clone runs on
# 2026-12-16 (compilation_cache.put_executable_and_time, tests/test_reference_rollouts.py).
# A developer may still set JAX_COMPILATION_CACHE_DIR for local runs.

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


# The files that take longest (worker seconds, measured on 2 cores on 2026-12-16), in that
# order, go to the xdist workers first: with `--dist loadfile` xdist otherwise sends the
# files with the most tests first, and a long file with few tests (test_distributed: one
# test, 75 s) started last kept one worker busy alone for a minute at the end of the run.
_LONGEST_FIRST = ("test_simulate.py", "test_optimize_gains.py", "test_totals.py", "test_needlebench.py",
                  "test_tuning.py", "test_control.py", "test_cli_reliability.py", "test_distributed.py",
                  "test_outputs.py", "test_tunable.py", "test_properties.py", "test_sensing.py",
                  "test_selection.py", "test_readme.py", "test_xla_flags.py", "test_model.py")


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist: keep the order below
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order


@pytest.fixture
def rng():
    """A NumPy random generator with a fixed seed (independent of the library)."""
    return np.random.default_rng(20261213)
