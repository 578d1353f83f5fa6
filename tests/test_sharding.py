"""The batch sharded over several (forced host) devices gives the unsharded numbers: simulate and the tuning gradient."""

import os
import subprocess
import sys
import textwrap

import pytest

_PROGRAM = textwrap.dedent("""
    import os
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    import dataclasses
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    import jneedle
    from jneedle import objectives, scenarios, tuning

    assert len(jax.devices()) == 4, jax.devices()
    scenario = scenarios.helix()
    controller = jneedle.FLController(k1=25.0, k2=10.0, kappa_hat=0.0022, lie_derivatives="closed_form")
    # 12 members, 3 per device (the tuning batch of 6 below is padded to 8).
    q0 = jnp.tile(scenario.q0, (12, 1)).at[:, 1].add(jnp.linspace(0.0, 0.1, 12))
    common = dict(kappa=jnp.linspace(0.0019, 0.0021, 12), num_steps=300, target_depth=140.0)
    plain = jneedle.simulate_batch(scenario.path, q0, controller, **common)
    sharded = jneedle.simulate_batch(scenario.path, q0, controller, devices=jax.devices(), **common)
    for name in plain.__dataclass_fields__:
        a, b = np.asarray(getattr(plain, name)), np.asarray(getattr(sharded, name))
        assert a.shape == b.shape, name
        np.testing.assert_allclose(b.astype(float), a.astype(float), rtol=1e-12, atol=1e-12, err_msg=name)
    # Really split over the devices: each holds 3 of the 12 rows.
    assert len(sharded.state.sharding.device_set) == 4
    assert {shard.data.shape[0] for shard in sharded.state.addressable_shards} == {3}, sharded.state.sharding
    # Sharded and chunked (each device loops over chunks of its own 3 rows: 2, then the remainder of 1).
    # Vectors of another width round the last bits differently: the raw FL quotient near its singular
    # points (|omega_raw| ~ 1e5) shows it at 3e-12 relative.
    chunked = jneedle.simulate_batch(scenario.path, q0, controller, devices=jax.devices(), chunk_size=2, **common)
    for name in plain.__dataclass_fields__:
        a, b = np.asarray(getattr(plain, name)), np.asarray(getattr(chunked, name))
        np.testing.assert_allclose(b.astype(float), a.astype(float), rtol=1e-10, atol=1e-12, err_msg=name)
    assert {shard.data.shape[0] for shard in chunked.state.addressable_shards} == {3}, chunked.state.sharding

    short = dataclasses.replace(scenario, num_steps=200)
    problem, params = tuning.problem_from_scenario(short, batch=6, truncate_gradient=0)
    split = dataclasses.replace(problem, devices=tuple(jax.devices()))
    key = jax.random.key(0)
    grads = [jax.jit(jax.grad(lambda p, problem=prob: tuning.loss_and_metrics(p, key, problem)[0]))(params)
             for prob in (problem, split)]
    for a, b in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1])):
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12)
    print("sharded == unsharded")
""")


@pytest.mark.slow
def test_sharded_batch_equals_unsharded_on_four_host_devices():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    result = subprocess.run([sys.executable, "-c", _PROGRAM], capture_output=True, text=True, timeout=900, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "sharded == unsharded" in result.stdout
