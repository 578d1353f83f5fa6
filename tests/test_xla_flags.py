"""XLA's one-kernel CPU loop option (issue 16): opt-in, never over a user's flags, round-off changes only."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from jneedle import xla_flags

OPTION = f"{xla_flags.FAST_CPU_LOOPS_OPTION}={xla_flags.FAST_CPU_LOOPS_VALUE}"


def test_added_to_an_empty_environment():
    environ = {}
    assert xla_flags.use_fast_cpu_loops(environ) == "added"
    assert environ["XLA_FLAGS"] == f"--xla_backend_extra_options={OPTION}"


def test_other_flags_are_kept():
    environ = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert xla_flags.use_fast_cpu_loops(environ) == "added"
    assert environ["XLA_FLAGS"] == f"--xla_force_host_platform_device_count=2 --xla_backend_extra_options={OPTION}"


def test_merged_into_the_users_own_extra_options():
    environ = {"XLA_FLAGS": "--xla_backend_extra_options=xla_cpu_use_thunk_runtime=true --xla_dump_to=/tmp/d"}
    assert xla_flags.use_fast_cpu_loops(environ) == "added"
    assert environ["XLA_FLAGS"] == (f"--xla_backend_extra_options=xla_cpu_use_thunk_runtime=true,{OPTION} "
                                    "--xla_dump_to=/tmp/d")


def test_a_users_own_threshold_is_left_alone():
    mine = f"--xla_backend_extra_options={xla_flags.FAST_CPU_LOOPS_OPTION}=4096"
    environ = {"XLA_FLAGS": mine}
    assert xla_flags.use_fast_cpu_loops(environ) == "user's"
    assert environ["XLA_FLAGS"] == mine


def test_too_late_once_the_backend_runs(monkeypatch):
    import jax.numpy as jnp

    jnp.zeros(1).block_until_ready()  # this process's backend has started
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/d")
    with pytest.raises(RuntimeError, match="already started"):
        xla_flags.use_fast_cpu_loops()
    assert xla_flags.use_fast_cpu_loops(strict=False) == "too late"
    assert os.environ["XLA_FLAGS"] == "--xla_dump_to=/tmp/d"


_PROGRAM = textwrap.dedent("""
    import sys
    import jax
    from jneedle import xla_flags
    print(xla_flags.use_fast_cpu_loops() if sys.argv[1] == "fast" else "default")
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    import jneedle
    from jneedle import scenarios

    rows = []
    for scenario in (scenarios.obstacle(), scenarios.helix()):
        # Soft gains: the loop is smooth, so round-off stays round-off (at the paper's
        # saturated gains it is chaotic: any two programs' runs part after a few hundred steps).
        controller = jneedle.FLController(k1=0.04, k2=0.4, kappa_hat=scenario.kappa_hat)
        q0 = jnp.tile(scenario.q0, (3, 1)).at[:, 1].add(jnp.array([0.0, 0.05, -0.05]))
        # Only the rows compared below: smaller loop bodies, quicker compiles, the same loops.
        batch = jneedle.simulate_batch(scenario.path, q0, controller, kappa=scenario.kappa, num_steps=3000,
                                       save_every=100, target_depth=scenario.target_depth,
                                       outputs=("state", "omega"))
        one = jneedle.simulate(scenario.path, q0[0], controller, kappa=scenario.kappa, num_steps=3000,
                               outputs=("state", "distance"))
        rows += [np.asarray(batch.state).ravel(), np.asarray(batch.omega).ravel(), np.asarray(one.state).ravel(),
                 np.asarray(one.distance).ravel()]
    np.save(sys.argv[2], np.concatenate(rows))
""")


@pytest.mark.slow
def test_the_option_changes_numbers_by_round_off_only(tmp_path):
    results = {}
    for config in ("default", "fast"):
        env = dict(os.environ)
        env.pop("XLA_FLAGS", None)
        out = tmp_path / f"{config}.npy"
        done = subprocess.run([sys.executable, "-c", _PROGRAM, config, str(out)], capture_output=True, text=True,
                              env=env, timeout=600)
        assert done.returncode == 0, done.stderr[-3000:]
        assert done.stdout.split()[0] == ("added" if config == "fast" else "default")
        results[config] = np.load(out)
    # float64 over 3,000 steps: the one-kernel loop rounds differently (its last bits), nothing more.
    np.testing.assert_allclose(results["fast"], results["default"], rtol=1e-8, atol=1e-8)
