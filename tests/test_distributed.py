"""Past one machine (issue 16): a batch and a tuning gradient over 2 local processes with ``jax.distributed``.

Two CPU processes, one host device each, joined by ``jax.distributed.initialize``
(collectives over gloo) run one sharded ``simulate_batch`` and one tuning
gradient over the global batch; what they gather must equal one plain
process's numbers (float64, soft gains: to 1e-12).
"""

import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

_PROGRAM = textwrap.dedent("""
    import sys
    import jax
    jax.config.update("jax_enable_x64", True)
    port, processes, process_id, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    if processes > 1:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=processes,
                                   process_id=process_id)
    import dataclasses
    import jax.numpy as jnp
    import numpy as np
    from jax.experimental import multihost_utils
    import jneedle
    from jneedle import scenarios, tuning

    assert jax.process_count() == processes and len(jax.devices()) == processes, jax.devices()
    devices = jax.devices() if processes > 1 else None
    gather = (lambda x: multihost_utils.process_allgather(x, tiled=True)) if processes > 1 else np.asarray
    scenario = scenarios.helix()
    # Soft gains: the loop is smooth, so two programs agree to round-off over the horizon.
    controller = jneedle.FLController(k1=0.04, k2=0.4, kappa_hat=0.0022, lie_derivatives="closed_form")
    q0 = jnp.tile(scenario.q0, (6, 1)).at[:, 1].add(jnp.linspace(0.0, 0.1, 6))
    # Every row (save_every=1): one compile of the step (a save_every > 1 with rows compiles it 3 times).
    trajectories = jneedle.simulate_batch(scenario.path, q0, controller, kappa=jnp.linspace(0.0019, 0.0021, 6),
                                          num_steps=400, outputs=("state", "distance"), devices=devices)
    result = {"state": gather(trajectories.state), "distance": gather(trajectories.distance),
              "status": gather(trajectories.status), "final_state": gather(trajectories.final_state)}
    if processes > 1:
        # Really split: this process holds 3 of the 6 needles.
        assert {shard.data.shape[0] for shard in trajectories.state.addressable_shards} == {3}

    short = dataclasses.replace(scenario, num_steps=200)
    problem, params = tuning.problem_from_scenario(short, batch=6, truncate_gradient=0)
    if processes > 1:
        problem = dataclasses.replace(problem, devices=tuple(jax.devices()))
    loss, grads = jax.jit(jax.value_and_grad(lambda p: tuning.loss_and_metrics(p, jax.random.key(0), problem)[0]))(
        params)
    # The loss and gradient are replicated on every process: each reads its own copy.
    local = lambda x: np.asarray(x.addressable_data(0))
    result["loss"] = local(loss)
    for i, leaf in enumerate(jax.tree.leaves(grads)):
        result[f"grad{i}"] = local(leaf)
    if process_id == 0:
        np.savez(out, **{name: np.asarray(value) for name, value in result.items()})
    print("done", process_id)
""")


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _start(port, processes, process_id, out):
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)  # one host device per process
    return subprocess.Popen([sys.executable, "-c", _PROGRAM, str(port), str(processes), str(process_id), str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


@pytest.mark.slow
def test_two_processes_gather_the_single_process_numbers(tmp_path):
    port = _free_port()
    joined = [_start(port, 2, i, tmp_path / "joined.npz") for i in range(2)]
    alone = _start(port, 1, 0, tmp_path / "alone.npz")
    processes = joined + [alone]
    try:
        for process in processes:
            _, stderr = process.communicate(timeout=600)
            assert process.returncode == 0, stderr[-3000:]
    finally:
        for process in processes:  # a failed peer leaves the other waiting on the coordinator
            if process.poll() is None:
                process.kill()
    joined, alone = np.load(tmp_path / "joined.npz"), np.load(tmp_path / "alone.npz")
    assert set(joined.files) == set(alone.files)
    assert joined["state"].shape == (6, 401, 5)
    np.testing.assert_array_equal(joined["status"], alone["status"])
    for name in alone.files:
        np.testing.assert_allclose(joined[name], alone[name], rtol=1e-12, atol=1e-12, err_msg=name)
