r"""Closed-loop rollout: FL controller + exact zero-order-hold model, one ``lax.scan``.

Each control period of length ``dt`` (paper sec. V):

1. the controller sees the imaged tip position ``(x, y, z)`` (plus optional
   measurement noise), ``phi`` from the rotation encoder, and the estimate
   ``theta_hat = theta0_hat + kappa_hat * (inserted length)`` (integrating eq. 1
   with its own curvature estimate);
2. it projects the imaged tip on the path (warm-started Newton, see
   :func:`jneedle.frenet.project`) and computes the FL command (eq. 16-17)
   with :func:`jneedle.control.fl_omega`;
3. the plant, with the true curvature ``kappa``, advances by the exact
   zero-order-hold step :func:`jneedle.model.step`, accumulated with Kahan's
   compensated sum (:func:`jneedle.model.compensated_step`) so that float32
   does not drift over long runs.

A trajectory stops advancing (``active`` becomes False; the state freezes)
when the tip passes the end of the path (the projection is clamped at the end
and the tip lies beyond its normal plane), when ``x >= target_depth``, or on a
failure; each trajectory carries a :class:`Status`. Failures are judged on what
the controller sees (a non-finite command, its tip outside the tube, the law's
singularity) *and* on the true tip (outside the tube, or turned past 90
degrees from the insertion axis x, ``cos(theta) <= 0``, where the reduced
model no longer advances in depth), since the estimate ``theta_hat`` can be
wrong. A NaN anywhere (an imaging dropout, a NaN path leaf under ``jit``)
makes the command NaN and the status ``nonfinite``; it is never absorbed. Row ``k`` of every output
is the state at time ``k dt`` and the command computed from it; rows after a
stop repeat the final state with ``active = False`` and ``omega = 0``.

Batching: :func:`simulate` is for one needle. ``jax.vmap`` it at the edge
(``jax.vmap(lambda q0, kappa: simulate(path, q0, controller, kappa=kappa,
num_steps=n))``), or call :func:`simulate_batch`. New numeric values of the
gains, curvatures, speeds or path leaves never recompile; ``num_steps``, the
controller's static choices and ``checkpoint`` do.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from jneedle import _validate
from jneedle._pytree import pytree_dataclass
from jneedle.control import MIN_ALIGNMENT, MIN_TUBE, FLController
from jneedle.frenet import _check_path, frame_from_geometry, project
from jneedle.numerics import cast_floating, compensated_add
from jneedle.paths import Path
from jneedle.plants import ReducedBicycle
from jneedle.sensing import PerfectSensor
from jneedle.state_estimation import IntegratedCurvature

__all__ = ["AUTO_CHUNK_SIZE", "OUTPUTS", "START_BEHIND_TOLERANCE", "Status", "TOTALS", "Trajectory", "shard_batch",
           "simulate", "simulate_batch"]



class Status(enum.IntEnum):
    """Per-trajectory outcome; each member's name is its message.

    ``ok`` and ``reached_end`` are successes; the others freeze the
    trajectory at its last good state.
    """

    ok = 0  #: ran all steps without reaching the path end
    reached_end = 1  #: the tip passed the end of the path or the target depth
    left_tube = 2  #: left the valid tube |dn| < 1/c of the path transform
    singular_controller = 3  #: tip direction (nearly) perpendicular to the path
    nonfinite = 4  #: a non-finite command or state
    tip_left_tube = 5  #: the true tip left the tube while the controller's view of it had not
    tip_turned_back = 6  #: the true tip turned past 90 degrees from the insertion axis x (cos theta <= 0)

    @property
    def message(self) -> str:
        return self.name.replace("_", " ")


#: The per-row fields of a :class:`Trajectory`, in order; ``simulate(outputs=...)`` picks among them.
OUTPUTS = ("time", "state", "state_estimate", "omega", "omega_raw", "u", "s", "dn", "db", "distance", "z2", "z3",
           "u1", "u2", "a11", "a12", "alignment", "active")

#: Running totals over every period the needle advanced, whatever ``save_every`` keeps
#: (one value per trajectory); ``simulate(outputs=...)`` picks among them like rows.
TOTALS = ("rotation", "saturated_steps", "active_steps")

#: Every name ``outputs`` accepts, in the order the loop keeps them.
_OUTPUT_NAMES = OUTPUTS + TOTALS

#: ``|omega| >= limit (1 - this)`` counts as saturated (the tolerance of :func:`jneedle.metrics.saturated_fraction`).
SATURATION_TOLERANCE = 1e-6


@pytree_dataclass
class Trajectory:
    """A closed-loop rollout; every row field has ``num_steps + 1`` rows (row k: time k dt).

    With ``save_every = se > 1`` the rows are those of steps ``0, se, 2 se, ...``
    up to the first multiple of ``se`` at or beyond ``num_steps`` (``N`` below
    stands for the number of rows less one). A row field that the rollout was
    not asked for (``simulate(outputs=...)``) is None; ``status`` and
    ``last_state`` are always there. The totals (:data:`TOTALS`) count every
    period the needle advanced, including those between saved rows.

    Attributes:
        status: ``()`` int, a :class:`Status` code.
        last_state: ``(5,)`` the true state where the trajectory stopped (or after the last step).
        time: ``(N + 1,)`` time (s).
        state: ``(N + 1, 5)`` true state (x, y, z mm; phi, theta rad).
        state_estimate: ``(N + 1, 5)`` what the controller used (imaged position, theta_hat).
        omega: ``(N + 1,)`` applied rotation command (rad/s); 0 once stopped.
        omega_raw: ``(N + 1,)`` unsaturated FL quotient (rad/s).
        u: ``(N + 1,)`` path parameter of the closest point (controller's view).
        s: ``(N + 1,)`` arc length of the closest point (mm).
        dn: ``(N + 1,)`` signed normal distance (mm).
        db: ``(N + 1,)`` signed binormal distance (mm).
        distance: ``(N + 1,)`` distance of the true tip to the path (mm).
        z2: ``(N + 1,)`` chained coordinate ``|d|^2 / 2`` (mm^2).
        z3: ``(N + 1,)`` chained coordinate ``dz2/ds`` (mm).
        u1: ``(N + 1,)`` ``ds/dt`` (mm/s).
        u2: ``(N + 1,)`` desired ``dz3/dt`` (mm/s).
        a11: ``(N + 1,)`` (mm/rad).
        a12: ``(N + 1,)`` (mm/s).
        alignment: ``(N + 1,)`` ``e.t``, cosine between the (estimated) tip direction and
            the path tangent; the law is singular where it reaches 0.
        active: ``(N + 1,)`` bool, True for rows reached before the trajectory stopped.
        rotation: ``()`` total rotation ``sum |omega| dt`` over the periods applied (rad; Kahan-summed).
        saturated_steps: ``()`` int, periods applied with a nonzero ``|omega|`` at the limit the
            controller's command had in force (``>= limit (1 - 1e-6)``, the drilling limit included;
            0 for a command without a limit). Not :func:`jneedle.metrics.saturated_fraction`, which
            compares the saved rows with ``omega_max`` and counts the row the needle stopped in.
        active_steps: ``()`` int, periods applied (the needle advanced; the period it stopped in is
            not); the saturated share is ``saturated_steps / active_steps``.
    """

    status: jax.Array
    last_state: jax.Array | None = None
    time: jax.Array | None = None
    state: jax.Array | None = None
    state_estimate: jax.Array | None = None
    omega: jax.Array | None = None
    omega_raw: jax.Array | None = None
    u: jax.Array | None = None
    s: jax.Array | None = None
    dn: jax.Array | None = None
    db: jax.Array | None = None
    distance: jax.Array | None = None
    z2: jax.Array | None = None
    z3: jax.Array | None = None
    u1: jax.Array | None = None
    u2: jax.Array | None = None
    a11: jax.Array | None = None
    a12: jax.Array | None = None
    alignment: jax.Array | None = None
    active: jax.Array | None = None
    rotation: jax.Array | None = None
    saturated_steps: jax.Array | None = None
    active_steps: jax.Array | None = None

    def require(self, *fields: str, owner: str) -> "Trajectory":
        """Returns ``self``; raises if a field that ``owner`` reads was not saved (``simulate(outputs=...)``)."""
        missing = [name for name in fields if getattr(self, name) is None]
        if missing:
            kind = "totals" if set(missing) <= set(TOTALS) else "rows"
            raise ValueError(f"{owner}: needs the trajectory's {', '.join(repr(name) for name in missing)} {kind}, "
                             f"which this rollout did not save; simulate with `outputs` including them "
                             f"(or outputs=None, every field).")
        return self

    @property
    def final_state(self) -> jax.Array:
        """``(..., 5)`` the state where the trajectory stopped (or the last one)."""
        if self.last_state is not None:
            return self.last_state
        return self.require("state", owner="Trajectory.final_state").state[..., -1, :]

    @property
    def succeeded(self) -> jax.Array:
        """True where the status is ``ok`` or ``reached_end``."""
        return self.status <= Status.reached_end


def _rollout(path, q0, controller, kappa, v, dt, target_depth, theta0_hat, position_noise, key, plant, sensor,
             estimator, num_steps, checkpoint, truncate=0, save_every=1, outputs=OUTPUTS):
    dtype = q0.dtype
    # The row fields the loop keeps (the arc length is computed from u after it).
    saved = (set(outputs) - set(TOTALS)) | ({"u"} if "s" in outputs else set())
    totals = tuple(name for name in TOTALS if name in outputs)
    kappa, v, dt, target_depth, theta0_hat = (jnp.asarray(x, dtype) for x in (kappa, v, dt, target_depth, theta0_hat))
    _, u_max = path.domain
    noisy = position_noise is not None
    newton_steps = getattr(controller, "newton_steps", 3)
    # Whether the controller's position is the true tip's (then its closest
    # point is the true one, and the true tip needs no second projection).
    exact_view = (not noisy and getattr(sensor, "exact_position", False)
                  and getattr(estimator, "exact_position", False))
    hold_command = getattr(sensor, "hold_command", False)
    plant_state = plant.init(q0)
    position0 = plant.tip(plant_state)[:3]
    noise0 = position_noise[0] if noisy else None
    sensor_state = sensor.init(position0, noise0, key)
    u_start = project(path, (position0 + noise0) if noisy else position0)
    k0 = jnp.asarray(0, _step_index_dtype())
    _, frame0 = sensor.read(sensor_state, position0, k0, noise0, key)
    estimator_state = estimator.init(frame0, plant.encoder(plant_state), theta0_hat)

    def body(carry, noise):
        plant_state, sensor_state, estimator_state, memory, last_omega, u_guess, done, status, k, sums = carry
        if truncate:
            # Truncated backpropagation: every `truncate` steps the carried
            # state stops the gradient (values unchanged), so gradients only
            # flow through windows shorter than the loop's chaotic growth.
            cut = (k > 0) & (jnp.remainder(k, truncate) == 0)
            plant_state, estimator_state, memory, u_guess = jax.tree.map(
                lambda x: jnp.where(cut, jax.lax.stop_gradient(x), x), (plant_state, estimator_state, memory, u_guess))
        # The step index is an integer: a float32 counter stops counting at 2**24 steps.
        elapsed = k.astype(dtype) * dt
        q = plant.tip(plant_state)
        sensor_next, frame = sensor.read(sensor_state, q[:3], k, noise, key)
        estimator_seen, q_hat = estimator.estimate(estimator_state, frame, plant.encoder(plant_state),
                                                   elapsed=elapsed, v=v, dt=dt, kappa_hat=controller.kappa_hat)
        u = project(path, q_hat[:3], u_guess, newton_steps=newton_steps)
        command, memory_next = controller.command(path, q_hat, u, v, memory, dt=dt)
        chained = command.chained
        # The controller's geometry at u, reused for the frame (not recomputed).
        geometry = chained.geometry
        path_frame = frame_from_geometry(geometry)
        offset = q_hat[:3] - geometry.point
        # The true tip against the path: its distance and its tube coordinate
        # B = 1 - d.K. When the controller sees the true position its closest
        # point is the true one; otherwise the true tip is projected again
        # (warm-started from the controller's).
        if exact_view:
            distance, true_tube = chained.distance, chained.tube
        else:
            true_u = project(path, q[:3], u, newton_steps=newton_steps)
            true_geometry = path.geometry(true_u)
            true_offset = q[:3] - true_geometry.point
            distance = jnp.linalg.norm(true_offset)
            true_tube = 1 - jnp.dot(true_offset, true_geometry.curvature_vector)

        # Why this row is the last one, first reason wins: what the controller
        # sees, then what the true tip does (the estimate can be wrong).
        reached = ((u >= u_max) & (chained.along > 0)) | (q[0] >= target_depth)
        failure = jnp.select(
            [~jnp.isfinite(command.omega), chained.tube <= MIN_TUBE, chained.alignment <= MIN_ALIGNMENT,
             ~(true_tube > MIN_TUBE), ~(jnp.cos(q[4]) > 0)],
            [Status.nonfinite, Status.left_tube, Status.singular_controller, Status.tip_left_tube,
             Status.tip_turned_back], Status.ok)
        reason = jnp.where(failure != Status.ok, failure, jnp.where(reached, Status.reached_end, Status.ok))
        stop = done | (reason != Status.ok) | (k >= num_steps)
        omega = jnp.where(stop, 0.0, jnp.where(jnp.isfinite(command.omega), command.omega, 0.0))
        if hold_command:
            # Between new frames the last command is held (the first period always computes one).
            omega = jnp.where(frame.fresh | (k == 0) | stop, omega, last_omega)
        plant_next = plant.step(plant_state, v, omega, kappa, dt)
        bad_next = ~jnp.all(jnp.isfinite(plant.tip(plant_next)))
        new_status = jnp.where(done, status, jnp.where(reason != Status.ok, reason,
                                                       jnp.where(bad_next & ~stop, Status.nonfinite, status)))
        frozen = stop | bad_next
        estimator_next = estimator.advance(estimator_seen, q_hat, v=v, omega=omega, dt=dt,
                                           kappa_hat=controller.kappa_hat)
        keep = lambda old, new: jax.tree.map(lambda a, b: jnp.where(frozen, a, b), old, new)  # noqa: E731
        if totals:
            # Only periods that moved the needle count (a frozen one applies nothing).
            rotation, compensation, saturated, applied = sums
            magnitude = jnp.where(frozen, 0.0, jnp.abs(omega))
            rotation, compensation = compensated_add(rotation, compensation, magnitude * dt)
            if "saturated_steps" in totals and command.limit is not None:
                # At the limit in force (the drilling limit included); a zero command never is,
                # even under a zero limit. A command without a limit is never saturated.
                at_limit = ~frozen & (magnitude > 0) & (magnitude >= command.limit * (1 - SATURATION_TOLERANCE))
                saturated = saturated + at_limit.astype(jnp.int32)
            sums = (rotation, compensation, saturated, applied + (~frozen).astype(jnp.int32))
        carry = (keep(plant_state, plant_next), keep(sensor_state, sensor_next),
                 keep(estimator_state, estimator_next), keep(memory, memory_next),
                 omega if hold_command else last_omega,
                 jnp.where(frozen, u_guess, u), done | frozen, new_status, k + 1, sums)
        row = dict(
            time=elapsed,
            state=q,
            state_estimate=q_hat,
            omega=omega,
            omega_raw=command.omega_raw,
            u=u,
            dn=jnp.dot(offset, path_frame.normal),
            db=jnp.dot(offset, path_frame.binormal),
            distance=distance,
            z2=chained.z2,
            z3=chained.z3,
            u1=chained.u1,
            u2=command.u2,
            a11=chained.a11,
            a12=chained.a12,
            alignment=chained.alignment,
            active=~done,
        )
        # Only the asked-for fields leave the step: XLA drops the rest's arithmetic.
        return carry, {name: value for name, value in row.items() if name in saved}

    if checkpoint:
        body = jax.checkpoint(body)
    # The last command is carried only by a sensor that holds it between frames.
    last_omega = jnp.zeros((), dtype) if hold_command else ()
    zero, count = jnp.zeros((), dtype), jnp.zeros((), jnp.int32)
    sums = (zero, zero, count, count) if totals else ()
    init = (plant_state, sensor_state, estimator_state, controller.init(), last_omega, u_start, jnp.asarray(False),
            jnp.asarray(Status.ok, jnp.int32), k0, sums)
    status_index = 7
    # Rows are saved every `save_every` steps, at k = 0, se, ..., M with M the
    # multiple of se at or above num_steps; steps past num_steps are frozen
    # no-ops, so the last row holds the final state. Between saved rows an
    # inner scan keeps only the carry, and XLA drops the unused row fields.
    # The step index lives in the carry and the noise (if any) is the only
    # scanned input, so memory is bounded by the saved rows, not num_steps.
    if save_every == 1 or not saved:
        # With no rows kept the stride changes nothing (its padded steps would be frozen no-ops), and one
        # scan compiles the step once instead of three times (row, inner scan, last row): 1.3 -> 0.8 s
        # forward, 5.9 -> 3.3 s for a gradient, measured on the helix.
        carry, rows = jax.lax.scan(body, init, position_noise if noisy else None, length=num_steps + 1)
        status = carry[status_index]
    else:
        chunks = -(-num_steps // save_every)
        total = chunks * save_every
        noise = None
        if noisy:
            noise = jnp.concatenate([position_noise, jnp.zeros((total - num_steps, 3), dtype)])

        def chunk(carry, chunk_noise):
            carry, row = body(carry, None if chunk_noise is None else chunk_noise[0])
            carry, _ = jax.lax.scan(lambda c, x: (body(c, x)[0], None), carry,
                                    None if chunk_noise is None else chunk_noise[1:], length=save_every - 1)
            return carry, row

        carry, rows = jax.lax.scan(chunk, init, None if noise is None else noise[:-1].reshape(chunks, save_every, 3),
                                   length=chunks)
        carry, last = body(carry, None if noise is None else noise[-1])
        status = carry[status_index]
        rows = jax.tree.map(lambda rows, last: jnp.concatenate([rows, last[None]]), rows, last)
    if "s" in outputs:
        # Arc lengths after the loop, vectorized: a Bezier's needs a quadrature,
        # and nothing inside the loop depends on it.
        rows["s"] = jax.vmap(path.arc_length)(rows["u"])
    rows = {name: value for name, value in rows.items() if name in outputs}
    if totals:
        rotation, _, saturated, applied = carry[-1]
        rows.update({name: value for name, value in zip(TOTALS, (rotation, saturated, applied)) if name in totals})
    return Trajectory(status=status, last_state=plant.tip(carry[0]), **rows)


def _step_index_dtype():
    """The step counter's dtype: int64 under x64, else int32 (num_steps is capped to fit it)."""
    return jnp.int64 if jax.config.jax_enable_x64 else jnp.int32


_rollout_jit = jax.jit(_rollout, static_argnames=("num_steps", "checkpoint", "truncate", "save_every", "outputs"))


@functools.partial(jax.jit, static_argnames=("in_axes", "num_steps", "checkpoint", "truncate", "save_every",
                                             "chunk_size", "outputs", "mesh"))
def _rollout_batch(path, q0, controller, kappa, v, dt, target_depth, theta0_hat, position_noise, key, plant,
                   sensor, estimator, *, in_axes, num_steps, checkpoint, truncate=0, save_every=1, chunk_size=None,
                   outputs=OUTPUTS, mesh=None):
    batched, shared, merge = _split_batched((q0, controller, kappa, v, dt, target_depth, theta0_hat,
                                             position_noise, key, plant, sensor, estimator), in_axes)
    # The leaves shared by every needle (the path too) are passed explicitly, so a shard_map replicates them.
    shared = (path, shared)

    def single(batched_leaves, shared_leaves):
        path, rest = shared_leaves
        return _rollout(path, *merge(batched_leaves, rest), num_steps=num_steps, checkpoint=checkpoint,
                        truncate=truncate, save_every=save_every, outputs=outputs)

    def run(batched_leaves, shared_leaves):
        if chunk_size is None:
            return jax.vmap(single, in_axes=(0, None))(batched_leaves, shared_leaves)
        # A loop over chunks of `chunk_size` vmapped trajectories: the working
        # memory of one chunk, whatever the batch.
        return jax.lax.map(lambda leaves: single(leaves, shared_leaves), batched_leaves, batch_size=chunk_size)

    if mesh is None or chunk_size is None:
        return run(batched, shared)
    # Sharded and chunked: each device loops over chunks of its own shard.
    from jax.sharding import PartitionSpec

    # No collectives inside (each needle is independent), so the replication check is not needed: the
    # loop's constant initial flags would otherwise have to be marked as varying over the batch axis.
    return jax.shard_map(run, mesh=mesh, in_specs=(PartitionSpec("batch"), PartitionSpec()),
                         out_specs=PartitionSpec("batch"), check_vma=False)(batched, shared)


def _split_batched(arguments: Any, in_axes: Any) -> tuple[list, list, Any]:
    """``(batched, shared, merge)``: the leaves of ``arguments`` with ``in_axes`` 0, the others, and
    ``merge(batched, shared)`` that puts both back in place."""
    flat, treedef = jax.tree.flatten(arguments, is_leaf=lambda x: x is None)
    axes = jax.tree.flatten(in_axes, is_leaf=lambda x: x is None)[0]

    def merge(batched_leaves, shared_leaves):
        batched, shared = iter(batched_leaves), iter(shared_leaves)
        return jax.tree.unflatten(treedef, [next(batched) if ax == 0 else next(shared) for ax in axes])

    return ([leaf for leaf, ax in zip(flat, axes) if ax == 0], [leaf for leaf, ax in zip(flat, axes) if ax != 0],
            merge)


def _place(x: Any, sharding) -> Any:
    """``x`` laid out with ``sharding``: a transfer for arrays, a constraint under ``jit``."""
    if isinstance(x, jax.core.Tracer):
        return jax.lax.with_sharding_constraint(x, sharding)
    return jax.device_put(x, sharding)


def shard_batch(tree: Any, devices: Any, batch: int) -> tuple[Any, Any]:
    """Pads the leading (batch) axis of every array leaf to a multiple of ``len(devices)`` and shards it.

    One ``Mesh`` with a single ``"batch"`` axis over ``devices``; each leaf is
    split along its first axis (``NamedSharding(mesh, P("batch"))``), padded by
    repeating its last row. Returns ``(sharded tree, mesh)``.
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = list(devices)
    mesh = Mesh(np.asarray(devices), ("batch",))
    padded = -(-batch // len(devices)) * len(devices)

    def pad_and_place(x):
        x = jnp.asarray(x)
        if padded > batch:
            x = jnp.concatenate([x, jnp.repeat(x[-1:], padded - batch, axis=0)])
        return _place(x, NamedSharding(mesh, PartitionSpec("batch")))

    return jax.tree.map(pad_and_place, tree), mesh


def _check_part(name: str, part: Any, methods: tuple[str, ...], owner: str) -> None:
    """Refuses a loop part without the methods the loop calls; runs its own ``check()``."""
    missing = [method for method in methods + ("check",) if not callable(getattr(part, method, None))]
    if missing or not dataclasses.is_dataclass(part):
        raise ValueError(f"{owner}: `{name}` must be a jneedle {name} part (a pytree dataclass with "
                         f"{', '.join(methods)} and check), got {type(part).__name__}"
                         + (f" (missing {', '.join(missing)})." if missing else "."))
    part.check()


def _parts(plant, sensor, estimator, key, owner):
    """The loop's parts with today's defaults, checked; and the key (a typed key, or None)."""
    plant = ReducedBicycle() if plant is None else plant
    sensor = PerfectSensor() if sensor is None else sensor
    estimator = IntegratedCurvature() if estimator is None else estimator
    _check_part("plant", plant, ("init", "step", "tip", "encoder", "pose"), owner)
    _check_part("sensor", sensor, ("init", "read"), owner)
    _check_part("estimator", estimator, ("init", "estimate", "advance"), owner)
    if key is not None:
        key = jnp.asarray(key) if isinstance(key, jax.Array) else key
        if not (isinstance(key, jax.Array) and jnp.issubdtype(key.dtype, jax.dtypes.prng_key)):
            raw = np.asarray(key)
            if raw.dtype != np.uint32 or raw.shape[-1:] != (2,):
                raise ValueError(f"{owner}: `key` must be a jax.random.key (or a raw uint32 (2,) PRNGKey), "
                                 f"got {type(key).__name__} {getattr(raw, 'shape', '')}.")
            key = jax.random.wrap_key_data(jnp.asarray(raw))
    elif not isinstance(sensor, PerfectSensor):
        # Deterministic by default; pass a key to draw other frames.
        key = jax.random.key(0)
    return plant, sensor, estimator, key


def _check_inputs(path, controller, kappa, v, dt, num_steps, owner):
    _check_path(path, owner)
    _check_part("controller", controller, ("init", "command"), owner)
    if callable(getattr(controller, "check_period", None)):
        controller.check_period(dt)  # a controller whose law depends on the control period
    if not hasattr(controller, "kappa_hat"):
        raise ValueError(f"{owner}: `controller` must have a `kappa_hat` (its curvature estimate, 1/mm) for the "
                         f"estimator, got {type(controller).__name__}.")
    _validate.check_positive("kappa", kappa, owner, "1/mm")
    _validate.check_positive("v", v, owner, "mm/s")
    _validate.check_positive("dt", dt, owner, "s")
    if not _validate.is_count(num_steps, 1):
        raise ValueError(f"{owner}: `num_steps` must be an int >= 1, got {num_steps!r}.")
    if num_steps > MAX_STEPS:
        raise ValueError(f"{owner}: `num_steps` = {num_steps} is more than the step counter holds "
                         f"({MAX_STEPS}); split the run.")
    return int(num_steps)


def _named_leaves(name: str, tree: Any) -> list[tuple[str, Any]]:
    """``[("controller.k1", leaf), ...]``: each leaf of ``tree`` named by its path, for error messages."""
    return [(name + jax.tree_util.keystr(key), leaf) for key, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _check_numbers(owner, q0, path, controller, kappa, v, dt, target_depth, theta0_hat, position_noise, batched,
                   parts=()):
    """Refuses complex values, NaN, values that overflow the state's dtype and a target depth at or behind the start.

    Runs before the cast to the state's dtype, on concrete values only; for
    one needle (``batched`` False) every scalar input must be a scalar.
    """
    named = [("kappa", kappa), ("v", v), ("dt", dt), ("theta0_hat", theta0_hat)]
    named += _named_leaves("controller", controller)
    for part_name, part in parts:
        named += _named_leaves(part_name, part)
    if not batched:
        for name, value in named + [("target_depth", target_depth)]:
            if jnp.ndim(value) != 0:
                raise ValueError(f"{owner}: `{name}` must be a scalar for one needle, got shape {jnp.shape(value)}; "
                                 f"use simulate_batch (or jax.vmap) for a batch.")
    if position_noise is not None:
        named.append(("position_noise", position_noise))
    for name, value in named + _named_leaves("path", path):
        _validate.check_fits(name, value, q0.dtype, owner)
    _validate.check_fits("target_depth", target_depth, q0.dtype, owner, allow_inf=True)
    if _validate.is_concrete(target_depth) and _validate.is_concrete(q0):
        start = np.atleast_1d(np.asarray(q0, dtype=float)[..., 0])
        depth = np.broadcast_to(np.asarray(target_depth, dtype=float), start.shape)
        behind = np.nonzero(depth <= start)[0]
        if behind.size:
            i = int(behind[0])
            row = f" (row {i})" if batched else ""
            raise ValueError(f"{owner}: `target_depth`{row} = {depth[i]:g} mm is at or behind the start "
                             f"x = {start[i]:g} mm; it must be beyond it (inf: no depth stop).")


#: Chunk size of ``simulate_batch(chunk_size="auto")`` on CPU. Measured on 2
#: cores (helix, float32, 1,000 steps): a vmapped batch of 1024 runs at 2.4e6
#: trajectory-steps/s, one of 2048 or 16384 at 1.2e6 (its working set leaves
#: the 1 MB L2 cache); 16384 in chunks of 256-1024 at 2.0e6.
AUTO_CHUNK_SIZE = 1024

#: The most control periods of one rollout: the step counter is an int32 without x64.
MAX_STEPS = 2**31 - 2

#: A start more than this far (mm) behind the plane normal to the path at its
#: start is refused: the controller would see an error it cannot steer out of.
START_BEHIND_TOLERANCE = 1.0


@jax.jit
def _start_offsets(path: Path, q0: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``B = 1 - d.K`` and ``d.t`` at the closest points of ``(B, 5)`` starts."""

    def one(q):
        geometry = path.geometry(project(path, q[:3]))
        d = q[:3] - geometry.point
        return 1 - jnp.dot(d, geometry.curvature_vector), jnp.dot(d, geometry.tangent)

    return jax.vmap(one)(q0)


def _check_start(path: Path, q0: jax.Array, theta0_hat: Any, owner: str) -> None:
    """Refuses starts the law cannot work from (concrete inputs only).

    ``sin(theta) = 0`` makes a11 vanish (rotation cannot steer); a tip outside
    the tube ``|dn| < 1/c`` has no valid path transform; a tip far behind the
    path's start has a closest point clamped at the start.
    """
    for name, theta in (("q0[..., 4] (theta0)", q0[..., 4]), ("theta0_hat", theta0_hat)):
        if _validate.is_concrete(theta):
            sine = np.abs(np.sin(np.asarray(theta, dtype=float)))
            if np.any(sine < 1e-12):
                raise ValueError(
                    f"{owner}: `{name}` = {_validate.short(theta)} has sin(theta) = 0, where the FL law is singular "
                    f"(a11 = L_g2 z3 is proportional to sin(theta): rotation cannot steer); "
                    f"use a small positive value such as 0.05 rad.")
    if not (_validate.is_concrete(q0) and all(_validate.is_concrete(leaf) for leaf in jax.tree.leaves(path))):
        return
    starts = q0.reshape(-1, 5)
    count = starts.shape[0]
    # Padded to a power of two so that the check compiles once per few batch sizes.
    padded = 1 << (count - 1).bit_length()
    starts = jnp.concatenate([starts, jnp.repeat(starts[-1:], padded - count, axis=0)])
    tube, along = (np.asarray(x)[:count] for x in _start_offsets(path, starts))
    where = (lambda i: f" (row {i})") if q0.ndim == 2 else (lambda i: "")
    outside = np.nonzero(tube <= MIN_TUBE)[0]
    if outside.size:
        i = int(outside[0])
        raise ValueError(
            f"{owner}: the tip `q0`{where(i)} starts outside the valid tube of the path transform "
            f"(B = 1 - d.K = {tube[i]:.3g} <= {MIN_TUBE:g}: its normal offset is at least the local radius of "
            f"curvature 1/c); start it closer to the path.")
    behind = np.nonzero(along < -START_BEHIND_TOLERANCE)[0]
    if behind.size:
        i = int(behind[0])
        raise ValueError(
            f"{owner}: the tip `q0`{where(i)} starts {-along[i]:.3g} mm behind the path's start (allowed: up to "
            f"{START_BEHIND_TOLERANCE:g} mm); start it at or after the path's entry point.")


def _check_truncate(truncate_gradient, owner) -> int:
    if not _validate.is_count(truncate_gradient, 0):
        raise ValueError(f"{owner}: `truncate_gradient` must be an int >= 0 (0: exact gradients), "
                         f"got {truncate_gradient!r}.")
    return int(truncate_gradient)


def _check_save_every(save_every, outputs, owner) -> int:
    """``save_every`` as the loop's static stride: 1 when ``outputs`` keeps no rows (the stride then changes
    nothing, and one compiled program serves every ``save_every``)."""
    if not _validate.is_count(save_every, 1):
        raise ValueError(f"{owner}: `save_every` must be an int >= 1, got {save_every!r}.")
    return int(save_every) if set(outputs) - set(TOTALS) else 1


def _check_outputs(outputs, owner) -> tuple[str, ...]:
    """``outputs`` as a tuple in :data:`OUTPUTS` then :data:`TOTALS` order (None: all of them)."""
    if outputs is None:
        return _OUTPUT_NAMES
    names = tuple(outputs) if isinstance(outputs, (tuple, list, set, frozenset)) else None
    if names is None or not all(isinstance(name, str) for name in names):
        raise ValueError(f"{owner}: `outputs` must be a sequence of field names such as ('state', 'distance'), "
                         f"or None for all; got {outputs!r}.")
    unknown = [name for name in names if name not in _OUTPUT_NAMES]
    if unknown:
        raise ValueError(f"{owner}: `outputs` has unknown field(s) {', '.join(map(repr, unknown))}; "
                         f"allowed: rows {', '.join(OUTPUTS)}; totals {', '.join(TOTALS)} "
                         f"(status and last_state are always returned).")
    return tuple(name for name in _OUTPUT_NAMES if name in names)


def _prepare(q0, owner, batched):
    q0 = jnp.asarray(q0)
    expected = "(B, 5)" if batched else "(5,)"
    if q0.shape[-1:] != (5,) or q0.ndim != (2 if batched else 1):
        raise ValueError(f"{owner}: `q0` must have shape {expected} = (x, y, z, phi, theta), got shape {q0.shape}.")
    _validate.check_real("q0", q0, owner)
    if not jnp.issubdtype(q0.dtype, jnp.floating):
        q0 = q0.astype(jnp.result_type(float))
    _validate.check_precision("q0", q0.dtype, owner)
    _validate.check_finite("q0", q0, owner)
    return q0


def simulate(
    path: Path,
    q0: ArrayLike,
    controller: FLController,
    *,
    kappa: ArrayLike,
    num_steps: int,
    v: ArrayLike = 1.0,
    dt: ArrayLike = 0.01,
    target_depth: ArrayLike = math.inf,
    theta0_hat: ArrayLike | None = None,
    position_noise: ArrayLike | None = None,
    checkpoint: bool = False,
    truncate_gradient: int = 0,
    save_every: int = 1,
    outputs: Any = None,
    plant: Any = None,
    sensor: Any = None,
    estimator: Any = None,
    key: Any = None,
) -> Trajectory:
    """Closed-loop FL needle steering along ``path`` for one needle.

    Args:
        path: the desired :class:`~jneedle.paths.Path`.
        q0: initial true state ``(5,)`` (mm, rad); its dtype is the rollout's
            precision (float leaves of the other inputs are cast to it).
        controller: :class:`~jneedle.control.FLController` (gains, ``kappa_hat``,
            ``omega_max``, saturation kind, ...).
        kappa: the plant's (true) needle curvature (1/mm).
        num_steps: number of control periods (static).
        v: insertion speed (mm/s), constant.
        dt: control period (s).
        target_depth: stop once ``x >= target_depth`` (mm); default: only the path end stops.
        theta0_hat: the controller's initial ``theta`` (rad); default: the true ``q0[4]``.
        position_noise: optional ``(num_steps + 1, 3)`` imaging error added to the
            tip position the controller sees (mm).
        checkpoint: ``jax.checkpoint`` the scan body (less memory for gradients
            through long horizons, same values and gradients).
        truncate_gradient: if > 0, truncated backpropagation: the carried
            state stops the gradient at steps ``W, 2W, ...`` (``W =
            truncate_gradient``; values unchanged, gradients with respect to
            ``q0`` flow through the first window only). The saturated closed loop is chaotic and its exact
            gradients grow exponentially with the horizon; truncated ones stay
            bounded, at the price of a bias (effects that outlive a window are
            dropped). Static.
        save_every: keep every ``save_every``-th row (static): rows at steps
            ``0, se, 2 se, ..., M`` with ``M`` the first multiple of ``se`` at or
            beyond ``num_steps`` (the last row is the final state). Long
            horizons and large batches need far less memory; ``save_every =
            num_steps`` keeps the start and the end only. The dynamics are
            unchanged: the same states at the saved steps.
        outputs: the row fields to compute and keep (static), a sequence of
            names from :data:`OUTPUTS`, e.g. ``("state", "distance", "active")``,
            and of the running totals :data:`TOTALS` (``"rotation"``,
            ``"saturated_steps"``, ``"active_steps"``: over every period, whatever
            ``save_every`` keeps); the others are None in the result and cost
            nothing. Default None: every field and total. ``status`` and ``last_state`` are always returned, so
            ``outputs=()`` is the cheapest run (the outcome and the final
            state); with no rows kept ``save_every`` changes nothing, and
            every value of it shares one compiled program. The states are the same whatever
            is asked for.
        plant: the needle (:mod:`jneedle.plants`); default
            :class:`~jneedle.plants.ReducedBicycle` (the paper's model). Its
            leaves are scalars (per needle: ``(B,)`` in :func:`simulate_batch`).
        sensor: what the controller sees and when (:mod:`jneedle.sensing`);
            default :class:`~jneedle.sensing.PerfectSensor` (the position every period).
        estimator: the state the controller acts on (:mod:`jneedle.state_estimation`);
            default :class:`~jneedle.state_estimation.IntegratedCurvature`
            (``theta_hat = theta0_hat + kappa_hat v t``).
        key: ``jax.random.key`` for a sensor that draws noise or dropouts
            (default ``jax.random.key(0)``; unused by the perfect sensor).

    With the defaults the loop is the paper's, to the last bit.

    Returns:
        :class:`Trajectory` with ``num_steps + 1`` rows.

    Raises:
        ValueError: invalid shapes or values, before anything is traced.

    Example:
        >>> line = jneedle.Line(start=[0., 0, 0], direction=[1., 0, 0], length=140.)
        >>> controller = jneedle.FLController(k1=25., k2=10., kappa_hat=0.0022)
        >>> q0 = jnp.array([0., 1., 0., 0., 0.05])           # 1 mm off the line
        >>> trajectory = jneedle.simulate(line, q0, controller, kappa=0.002, num_steps=15_000)
        >>> jneedle.Status(int(trajectory.status)).name
        'reached_end'
    """
    q0 = _prepare(q0, "simulate", batched=False)
    num_steps = _check_inputs(path, controller, kappa, v, dt, num_steps, "simulate")
    outputs = _check_outputs(outputs, "simulate")
    theta0_hat = q0[4] if theta0_hat is None else theta0_hat
    plant, sensor, estimator, key = _parts(plant, sensor, estimator, key, "simulate")
    if key is not None and key.ndim != 0:
        raise ValueError(f"simulate: `key` must be one key for one needle, got shape {key.shape}.")
    _check_numbers("simulate", q0, path, controller, kappa, v, dt, target_depth, theta0_hat, position_noise,
                   batched=False, parts=(("plant", plant), ("sensor", sensor), ("estimator", estimator)))
    if position_noise is not None:
        position_noise = jnp.asarray(position_noise, q0.dtype)
        if position_noise.shape != (num_steps + 1, 3):
            raise ValueError(
                f"simulate: `position_noise` must have shape (num_steps + 1, 3) = {(num_steps + 1, 3)}, "
                f"got {position_noise.shape}."
            )
    path, controller, kappa, v, dt, target_depth, theta0_hat, plant, sensor, estimator = cast_floating(
        (path, controller, kappa, v, dt, target_depth, theta0_hat, plant, sensor, estimator), q0.dtype)
    _check_start(path, q0, theta0_hat, "simulate")
    return _rollout_jit(path, q0, controller, kappa, v, dt, target_depth, theta0_hat, position_noise, key,
                        plant, sensor, estimator,
                        num_steps=num_steps, checkpoint=bool(checkpoint),
                        truncate=_check_truncate(truncate_gradient, "simulate"),
                        save_every=_check_save_every(save_every, outputs, "simulate"), outputs=outputs)


def simulate_batch(
    path: Path,
    q0: ArrayLike,
    controller: FLController,
    *,
    kappa: ArrayLike,
    num_steps: int,
    v: ArrayLike = 1.0,
    dt: ArrayLike = 0.01,
    target_depth: ArrayLike = math.inf,
    theta0_hat: ArrayLike | None = None,
    position_noise: ArrayLike | None = None,
    checkpoint: bool = False,
    truncate_gradient: int = 0,
    save_every: int = 1,
    outputs: Any = None,
    plant: Any = None,
    sensor: Any = None,
    estimator: Any = None,
    key: Any = None,
    devices: Any = None,
    chunk_size: int | None | str = "auto",
) -> Trajectory:
    """:func:`simulate` for a batch of needles, by one ``jax.vmap``.

    Every numeric argument may carry a leading batch axis of a common size B
    (``q0`` ``(B, 5)``, ``kappa`` ``(B,)``, controller leaves ``(B,)``,
    ``position_noise`` ``(B, N + 1, 3)``, ...); unbatched ones are shared. The
    path is shared (vmap :func:`simulate` yourself to batch paths). The
    parts' leaves (``plant``, ``sensor``, ``estimator``) batch the same way:
    a scalar is shared, a ``(B,)`` leaf is per needle. One ``key`` gives
    needle ``i`` the key ``fold_in(key, i)``; ``(B,)`` keys are used as they are. Compiled
    once per ``num_steps``, static choices and pattern of batched arguments.

    Extra arguments:
        devices: a sequence of devices (``jax.devices()``) to split the batch
            over: one ``jax.sharding.Mesh`` with a ``"batch"`` axis, the batched
            arguments sharded along it (padded to a multiple of the device
            count), the rest replicated; XLA partitions the rollout, and the
            numbers are those of the unsharded run. Several CPU devices:
            ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` before
            importing jax; several hosts: ``jax.distributed.initialize()`` first,
            then ``devices=jax.devices()`` (all hosts' devices).
        chunk_size: run the batch as a loop over chunks of this many vmapped
            trajectories (``jax.lax.map(..., batch_size=chunk_size)``): working
            memory of one chunk whatever the batch size; with ``save_every`` this
            bounds the memory of millions of trajectories. ``"auto"`` (default):
            chunks of :data:`AUTO_CHUNK_SIZE` on CPU where a device's share of
            the batch is larger (there a vmapped batch much larger than that
            leaves the cache and runs at half the rate), else one vmap; ``None``:
            always one vmap. Sharded over ``devices``, each device loops over
            chunks of its own shard (``jax.shard_map``). Chunked and vmapped runs
            give the same numbers.

    Returns:
        :class:`Trajectory` whose arrays have a leading axis B.
    """
    q0 = _prepare(q0, "simulate_batch", batched=True)
    num_steps = _check_inputs(path, controller, kappa, v, dt, num_steps, "simulate_batch")
    outputs = _check_outputs(outputs, "simulate_batch")
    batch = q0.shape[0]

    def axis(name: str, x: Any, single_ndim: int):
        if x is None:
            return None
        ndim = jnp.ndim(x)
        if ndim == single_ndim:
            return None
        if ndim == single_ndim + 1 and jnp.shape(x)[0] == batch:
            return 0
        raise ValueError(
            f"simulate_batch: `{name}` has shape {jnp.shape(x)}; expected {single_ndim} dimensions, "
            f"or a leading batch axis of {batch} (the batch of `q0`)."
        )

    theta0_hat = q0[:, 4] if theta0_hat is None else theta0_hat
    plant, sensor, estimator, key = _parts(plant, sensor, estimator, key, "simulate_batch")
    if key is not None and key.ndim == 0:
        key = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(batch))
    parts = (("plant", plant), ("sensor", sensor), ("estimator", estimator))
    _check_numbers("simulate_batch", q0, path, controller, kappa, v, dt, target_depth, theta0_hat, position_noise,
                   batched=True, parts=parts)
    if position_noise is not None:
        position_noise = jnp.asarray(position_noise, q0.dtype)
        if position_noise.shape[-2:] != (num_steps + 1, 3):
            raise ValueError(
                f"simulate_batch: `position_noise` must have shape ([B,] num_steps + 1, 3), got {position_noise.shape}."
            )
    def leaf_axes(name, tree):
        return jax.tree_util.tree_map_with_path(lambda where, leaf: axis(name + jax.tree_util.keystr(where), leaf, 0),
                                                tree)

    in_axes = (0, leaf_axes("controller", controller), axis("kappa", kappa, 0), axis("v", v, 0), axis("dt", dt, 0),
               axis("target_depth", target_depth, 0), axis("theta0_hat", theta0_hat, 0),
               axis("position_noise", position_noise, 2), axis("key", key, 0),
               *(leaf_axes(name, part) for name, part in parts))
    path, controller, kappa, v, dt, target_depth, theta0_hat, plant, sensor, estimator = cast_floating(
        (path, controller, kappa, v, dt, target_depth, theta0_hat, plant, sensor, estimator), q0.dtype)
    _check_start(path, q0, theta0_hat, "simulate_batch")
    if chunk_size == "auto":
        on_cpu = jax.default_backend() == "cpu" if devices is None else all(
            device.platform == "cpu" for device in devices)
        # Per device: a sharded batch is chunked within each device's shard.
        share = -(-batch // len(list(devices))) if devices is not None else batch
        chunk_size = AUTO_CHUNK_SIZE if on_cpu and share > AUTO_CHUNK_SIZE else None
    if chunk_size is not None and not _validate.is_count(chunk_size, 1):
        raise ValueError(f"simulate_batch: `chunk_size` must be an int >= 1, None or \"auto\", got {chunk_size!r}.")
    arguments = (q0, controller, kappa, v, dt, target_depth, theta0_hat, position_noise, key, plant, sensor, estimator)
    sharded = devices is not None and len(list(devices)) > 1
    mesh = None
    if sharded:
        # Only the batched leaves are split over the devices; the rest is replicated.
        batched, shared, merge = _split_batched(arguments, in_axes)
        placed, mesh = shard_batch(batched, devices, batch)
        arguments = merge(placed, shared)
    trajectories = _rollout_batch(path, *arguments, in_axes=in_axes, num_steps=num_steps,
                                  checkpoint=bool(checkpoint),
                                  truncate=_check_truncate(truncate_gradient, "simulate_batch"),
                                  save_every=_check_save_every(save_every, outputs, "simulate_batch"),
                                  chunk_size=chunk_size, outputs=outputs, mesh=mesh)
    if sharded:
        trajectories = jax.tree.map(lambda x: x[:batch], trajectories)
    return trajectories
