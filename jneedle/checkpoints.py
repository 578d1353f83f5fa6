"""Tuning checkpoints: the optimizer's whole state on disk, bit for bit, written atomically.

A checkpoint is one ``.npz`` file: every leaf of ``(params, opt_state,
best_params)`` as an array of its own dtype (so a resumed run continues from
exactly the same numbers and the same selection), plus a JSON header with the
step, the loss and validation histories, the selected step and its objective,
and a ``fingerprint`` of the run's configuration. :func:`load_checkpoint` rebuilds
the pytrees on the structure of a template (the fresh ``params`` and
``optimizer.init(params)`` of the same run) and refuses a file whose leaves,
shapes, dtypes or fingerprint differ. Writes go through
:func:`jneedle.io.write_bytes_atomic` (temporary file, fsync, rename): a run
killed mid-write leaves the previous checkpoint intact.
"""

from __future__ import annotations

import dataclasses
import io as _io
import json
import math
import os
from typing import Any

import jax
import numpy as np

from jneedle.io import json_safe, write_bytes_atomic

__all__ = ["CheckpointError", "TuningState", "load_checkpoint", "save_checkpoint"]

_FORMAT = "jneedle-tuning-checkpoint-v2"


class CheckpointError(ValueError):
    """A checkpoint that does not belong to this run or cannot be read."""


@dataclasses.dataclass(frozen=True)
class TuningState:
    """Where a tuning run stands.

    Attributes:
        step: optimizer steps done.
        params: the parameter pytree after ``step`` steps.
        opt_state: the optax state after ``step`` steps.
        history: one dict of floats per step done (loss, terms, gradient norm, ...).
        best_params: the parameters of the best validated candidate so far
            (None: not tracked; then ``params`` is saved in their place).
        best_step: its step; -1 for the untuned start (the scenario's own path and gains).
        best_objective: its validation objective (inf before any validation).
        validation: one dict per validation (step, objective, feasibility, terms).
    """

    step: int
    params: Any
    opt_state: Any
    history: tuple = ()
    best_params: Any = None
    best_step: int = -1
    best_objective: float = math.inf
    validation: tuple = ()


def save_checkpoint(filename: str | os.PathLike, state: TuningState, fingerprint: str = "") -> None:
    """Writes ``state`` to ``filename`` atomically (see the module docstring)."""
    best = state.params if state.best_params is None else state.best_params
    leaves = jax.tree.leaves((state.params, state.opt_state, best))
    # JSON has no inf: an objective not yet set (or infeasible) is stored as null.
    objective = state.best_objective if math.isfinite(state.best_objective) else None
    header = {"format": _FORMAT, "step": int(state.step), "fingerprint": fingerprint,
              "history": list(state.history), "num_leaves": len(leaves), "best_step": int(state.best_step),
              "best_objective": objective, "tracks_best": state.best_params is not None,
              "validation": json_safe(list(state.validation))}
    buffer = _io.BytesIO()
    arrays = {f"leaf_{index}": np.asarray(leaf) for index, leaf in enumerate(leaves)}
    np.savez(buffer, header=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8), **arrays)
    write_bytes_atomic(filename, buffer.getvalue())


def load_checkpoint(filename: str | os.PathLike, params_template: Any, opt_state_template: Any,
                    fingerprint: str = "") -> TuningState:
    """Reads a checkpoint onto the structure of the templates.

    Raises:
        CheckpointError: the file is unreadable, or its leaves, shapes, dtypes
            or fingerprint do not match this run.
    """
    source = os.fspath(filename)
    try:
        with np.load(source, allow_pickle=False) as data:
            header = json.loads(bytes(data["header"]).decode())
            arrays = {name: data[name] for name in data.files if name != "header"}
    except (OSError, ValueError, KeyError) as error:
        raise CheckpointError(f"{source}: cannot read the checkpoint ({error}).") from None
    if header.get("format") != _FORMAT:
        raise CheckpointError(f"{source}: not a jneedle tuning checkpoint (format {header.get('format')!r}).")
    if header.get("fingerprint") != fingerprint:
        raise CheckpointError(f"{source}: the checkpoint was written by a run with another configuration "
                              f"(scenario, tuning choices, precision or seed); start a new run instead.")
    template_leaves, treedef = jax.tree.flatten((params_template, opt_state_template, params_template))
    if header.get("num_leaves") != len(template_leaves):
        raise CheckpointError(f"{source}: {header.get('num_leaves')} arrays, this run has {len(template_leaves)}.")
    leaves = []
    for index, template in enumerate(template_leaves):
        array = arrays[f"leaf_{index}"]
        expected = np.asarray(template)
        if array.shape != expected.shape or array.dtype != expected.dtype:
            raise CheckpointError(f"{source}: array {index} is {array.dtype}{list(array.shape)}, this run has "
                                  f"{expected.dtype}{list(expected.shape)}.")
        leaves.append(jax.numpy.asarray(array))
    params, opt_state, best = jax.tree.unflatten(treedef, leaves)
    objective = header["best_objective"]
    return TuningState(step=int(header["step"]), params=params, opt_state=opt_state,
                       history=tuple(header["history"]), best_params=best if header["tracks_best"] else None,
                       best_step=int(header["best_step"]), best_objective=math.inf if objective is None else objective,
                       validation=tuple(_restore_record(record) for record in header["validation"]))


def _restore_record(record: dict) -> dict:
    """A validation record as it was: strict JSON stored a non-finite objective as null (infeasible: inf)."""
    restored = dict(record)
    for name, missing in (("objective", math.inf), ("raw_objective", math.nan)):
        if name in restored and restored[name] is None:
            restored[name] = missing
    return restored

