"""Checkpoint arrays are named after their parameters (issue 13, item 7); the previous format still loads."""

from __future__ import annotations

import io
import json

import jax.numpy as jnp
import numpy as np
import optax

from jneedle import checkpoints


def _state():
    params = {"gains": {"log_k1": jnp.log(100.0), "log_k2": jnp.log(20.0)}, "path": jnp.arange(6.0).reshape(2, 3)}
    optimizer = optax.chain(optax.clip_by_global_norm(10.0), optax.adam(0.05))
    return checkpoints.TuningState(step=3, params=params, opt_state=optimizer.init(params), best_params=params,
                                   best_step=2, best_objective=0.5), optimizer


def test_arrays_are_named_by_their_path(tmp_path):
    state, _ = _state()
    filename = tmp_path / "checkpoint.npz"
    checkpoints.save_checkpoint(filename, state, "f")
    with np.load(filename) as data:
        names = [name for name in data.files if name != "header"]
        np.testing.assert_array_equal(data["params.path"], state.params["path"])
        np.testing.assert_array_equal(data["best_params.gains.log_k1"], state.params["gains"]["log_k1"])
    assert sorted(names) == sorted(checkpoints.leaf_names(state.params, state.opt_state))
    assert "params.gains.log_k1" in names and any(name.startswith("opt_state.") and name.endswith(".mu.path")
                                                  for name in names)


def test_a_version_2_checkpoint_still_loads(tmp_path):
    state, optimizer = _state()
    filename = tmp_path / "checkpoint.npz"
    checkpoints.save_checkpoint(filename, state, "f")
    with np.load(filename) as data:
        header = json.loads(bytes(data["header"]).decode())
        order = checkpoints.leaf_names(state.params, state.opt_state)
        arrays = {f"leaf_{index}": data[name] for index, name in enumerate(order)}
    header["format"] = "jneedle-tuning-checkpoint-v2"
    buffer = io.BytesIO()
    np.savez(buffer, header=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8), **arrays)
    old = tmp_path / "old.npz"
    old.write_bytes(buffer.getvalue())
    loaded = checkpoints.load_checkpoint(old, state.params, optimizer.init(state.params), "f")
    np.testing.assert_array_equal(loaded.params["path"], state.params["path"])
    assert loaded.step == 3 and loaded.best_step == 2
