"""Tuning checkpoints: the optimizer's whole state on disk, bit for bit, written atomically.

A checkpoint is one ``.npz`` file: every leaf of ``(params, opt_state,
best_params)`` as an array of its own dtype, named by its path
(:func:`leaf_names`: ``params.gains.log_k1``, ``opt_state.1.0.mu.path``, ...;
so a resumed run continues from
exactly the same numbers and the same selection), plus a JSON header with the
step, the loss and validation histories, the selected step and its objective,
and a ``fingerprint`` of the run's configuration. :func:`load_checkpoint` rebuilds
the pytrees on the structure of a template (the fresh ``params`` and
``optimizer.init(params)`` of the same run) and refuses, with one line naming
the file (:class:`CheckpointError`), a file it cannot read (truncated, corrupt,
empty), a header with fields of the wrong types, leaves, shapes, dtypes or a
fingerprint that differ, and NaN or infinite leaves. Writes go through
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

from jneedle import io as _files

__all__ = ["CheckpointError", "TuningState", "leaf_names", "load_checkpoint", "save_checkpoint"]

_FORMAT = "jneedle-tuning-checkpoint-v3"
#: Earlier formats still read: v2 named its arrays leaf_0, leaf_1, ... (same order).
_READABLE_FORMATS = ("jneedle-tuning-checkpoint-v2", _FORMAT)
_PARTS = ("params", "opt_state", "best_params")


def leaf_names(params: Any, opt_state: Any) -> list[str]:
    """The name of each array of a checkpoint, in order: ``params.gains.log_k1``, ``opt_state.1.0.mu.path``, ...

    The path of the leaf in ``(params, opt_state, best_params)``, so that a
    checkpoint opened with NumPy (``np.load``) says what each array is.
    """
    names = []
    for path, _ in jax.tree_util.tree_flatten_with_path((params, opt_state, params))[0]:
        part, *rest = jax.tree_util.keystr(path, simple=True, separator=".").split(".")
        names.append(".".join([_PARTS[int(part)], *rest]))
    return names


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
    """Writes ``state`` to ``filename`` atomically (see the module docstring).

    Raises:
        ValueError: a floating-point leaf holds NaN or infinity (nothing is written).
        OSError: the file could not be written (the previous one is intact).
    """
    best = state.params if state.best_params is None else state.best_params
    leaves = jax.tree.leaves((state.params, state.opt_state, best))
    bad = _first_nonfinite(leaves)
    if bad is not None:
        # Such a file could never be resumed (load_checkpoint refuses it); the previous one is kept.
        raise ValueError(f"save_checkpoint: array {bad} of the state of step {state.step} holds NaN or infinite "
                         f"values; not saved.")
    # JSON has no inf: an objective not yet set (or infeasible) is stored as null.
    objective = state.best_objective if math.isfinite(state.best_objective) else None
    header = {"format": _FORMAT, "step": int(state.step), "fingerprint": fingerprint,
              "history": list(state.history), "num_leaves": len(leaves), "best_step": int(state.best_step),
              "best_objective": objective, "tracks_best": state.best_params is not None,
              "validation": _files.json_safe(list(state.validation))}
    buffer = _io.BytesIO()
    arrays = dict(zip(leaf_names(state.params, state.opt_state), (np.asarray(leaf) for leaf in leaves)))
    np.savez(buffer, header=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8), **arrays)
    # Through the module (not a copied name), so one patch of jneedle.io reaches every writer.
    _files.write_bytes_atomic(filename, buffer.getvalue())


def load_checkpoint(filename: str | os.PathLike, params_template: Any, opt_state_template: Any,
                    fingerprint: str = "") -> TuningState:
    """Reads a checkpoint onto the structure of the templates.

    Nothing is written, whatever the file holds.

    Raises:
        CheckpointError: one line naming the file: it is unreadable (missing,
            truncated, corrupt, empty, not a checkpoint), its header fields have
            the wrong types, an array is missing, its leaves, shapes, dtypes or
            fingerprint do not match this run, or a floating-point leaf holds
            NaN or infinity (the run that wrote it diverged).
    """
    source = os.fspath(filename)
    try:
        with np.load(source, allow_pickle=False) as data:
            names = set(data.files)
            if "header" not in names:
                raise CheckpointError(f"{source}: not a jneedle tuning checkpoint (no header).")
            header = json.loads(bytes(data["header"]).decode())
            arrays = {name: data[name] for name in names - {"header"}}
    except CheckpointError:
        raise
    except Exception as error:  # noqa: BLE001
        # A cut-short, corrupt or foreign file fails in many ways (zipfile.BadZipFile,
        # EOFError, zlib.error, UnicodeDecodeError, JSONDecodeError, OSError, ...): all
        # mean the same to the caller.
        raise CheckpointError(f"{source}: cannot read the checkpoint ({type(error).__name__}: "
                              f"{str(error)[:200]}).") from None
    _check_header(header, source)
    if header["fingerprint"] != fingerprint:
        raise CheckpointError(f"{source}: the checkpoint was written by a run with another configuration "
                              f"(scenario, tuning choices, precision or seed); start a new run instead.")
    template_leaves, treedef = jax.tree.flatten((params_template, opt_state_template, params_template))
    if header["num_leaves"] != len(template_leaves):
        raise CheckpointError(f"{source}: {header['num_leaves']} arrays, this run has {len(template_leaves)}.")
    if header["format"] == _FORMAT:
        names = leaf_names(params_template, opt_state_template)
    else:
        names = [f"leaf_{index}" for index in range(len(template_leaves))]
    expected_names = set(names)
    if set(arrays) != expected_names:
        missing, extra = sorted(expected_names - set(arrays)), sorted(set(arrays) - expected_names)
        raise CheckpointError(f"{source}: the arrays do not match the header (missing {missing or 'none'}, "
                              f"unexpected {extra or 'none'}).")
    paths = [jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_flatten_with_path(
        (params_template, opt_state_template, params_template))[0]]
    leaves = []
    for index, template in enumerate(template_leaves):
        array = arrays[names[index]]
        expected = np.asarray(template)
        if array.shape != expected.shape or array.dtype != expected.dtype:
            raise CheckpointError(f"{source}: array {index} is {array.dtype}{list(array.shape)}, this run has "
                                  f"{expected.dtype}{list(expected.shape)}.")
        if _first_nonfinite([array]) is not None:
            # A run stops before saving a non-finite state, so such a file is damaged or
            # was written by a diverged run: resuming would only propagate the NaNs.
            raise CheckpointError(f"{source}: array {index} {paths[index]} holds NaN or infinite values; "
                                  f"it cannot be resumed (start a new run).")
        leaves.append(jax.numpy.asarray(array))
    params, opt_state, best = jax.tree.unflatten(treedef, leaves)
    objective = header["best_objective"]
    return TuningState(step=header["step"], params=params, opt_state=opt_state,
                       history=tuple(header["history"]), best_params=best if header["tracks_best"] else None,
                       best_step=header["best_step"], best_objective=math.inf if objective is None else objective,
                       validation=tuple(_restore_record(record) for record in header["validation"]))


def _first_nonfinite(leaves: list) -> int | None:
    """The index of the first floating-point leaf with a NaN or an infinity, or None."""
    for index, leaf in enumerate(leaves):
        array = np.asarray(leaf)
        if np.issubdtype(array.dtype, np.inexact) and not np.all(np.isfinite(array)):
            return index
    return None


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_header(header: Any, source: str) -> None:
    """Refuses a header whose fields have the wrong types or contradict each other (CheckpointError)."""
    if not isinstance(header, dict):
        raise CheckpointError(f"{source}: not a jneedle tuning checkpoint (the header is not a JSON object).")
    if header.get("format") not in _READABLE_FORMATS:
        raise CheckpointError(f"{source}: not a jneedle tuning checkpoint (format {header.get('format')!r}).")
    step = header.get("step")
    checks = (
        ("step", lambda x: _is_int(x) and x >= 0, "an int >= 0"),  # first: the checks below use it
        ("fingerprint", lambda x: isinstance(x, str), "a string"),
        ("num_leaves", lambda x: _is_int(x) and x >= 0, "an int >= 0"),
        ("history", lambda x: isinstance(x, list) and all(
            isinstance(row, dict) and all(v is None or _is_number(v) for v in row.values()) for row in x),
         "a list of dicts of numbers"),
        ("best_step", lambda x: _is_int(x) and -1 <= x <= step, f"an int in [-1, step = {step}]"),
        ("best_objective", lambda x: x is None or _is_number(x), "a number or null"),
        ("tracks_best", lambda x: isinstance(x, bool), "true or false"),
        ("validation", lambda x: isinstance(x, list) and all(
            isinstance(record, dict) and _is_int(record.get("step")) for record in x),
         "a list of records with an int `step`"),
    )
    for name, valid, allowed in checks:
        if name not in header:
            raise CheckpointError(f"{source}: the header has no `{name}` field.")
        if not valid(header[name]):
            shown = json.dumps(header[name])
            raise CheckpointError(f"{source}: the header field `{name}` must be {allowed}, got "
                                  f"{shown if len(shown) <= 60 else shown[:57] + '...'}.")


def _restore_record(record: dict) -> dict:
    """A validation record as it was: strict JSON stored a non-finite objective as null (infeasible: inf)."""
    restored = dict(record)
    for name, missing in (("objective", math.inf), ("raw_objective", math.nan)):
        if name in restored and restored[name] is None:
            restored[name] = missing
    return restored

