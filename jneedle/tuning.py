r"""Gradient-based tuning of the FL gains and the planned path, robust over uncertain tissue.

Gradients flow through the whole closed loop: path -> projection -> FL
controller -> smooth saturation -> exact zero-order-hold model -> the loss
terms of :mod:`jneedle.objectives`. The loss is a mean over a batch of
uncertainty samples (plant curvature, initial tip offset and heading,
imaging noise) drawn from a ``jax.random`` key, one ``vmap``.

Parameters (a dict pytree, the optimizer's leaves):

* ``gains``: ``log_k1``, ``log_k2``: positive gains by reparametrization
  (``k = exp(log_k)``), never by clipping;
* ``path``: the free control points of a :class:`~jneedle.paths.Bezier`
  whose first two control points (entry point and entry tangent) and, by
  option, the last (the target) are fixed.

Optimizer (optax's shape): ``chain(clip_by_global_norm, partition(adam
for gains, adam for path))`` with a separate learning rate for each; a
frozen group gets ``set_to_zero``. :func:`make_update` returns the jitted
pure ``update(params, opt_state, key) -> (params, opt_state, metrics)``.

Training uses the smooth saturation ``omega_max tanh(omega / omega_max)``
(differentiable everywhere), the damped FL inversion (``TuningProblem.damping``;
the exact law jumps from +omega_max to -omega_max across the surface
``a11 = 0``, which makes the loop chaotic and its gradients explode) and the
closed-form a11/a12 (faster to compile and to differentiate twice);
:func:`evaluate` measures the tuned result with the hard-saturated controller
(same damping) on held-out samples.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jneedle import metrics as _metrics
from jneedle._pytree import pytree_dataclass, static_field
from jneedle.checkpoints import TuningState
from jneedle.closed_loop import Trajectory, simulate_batch
from jneedle.control import FLController
from jneedle.objectives import LossWeights, loss_terms, total_loss
from jneedle.paths import Bezier, Path
from jneedle.scenarios import Scenario

__all__ = [
    "TUNE_CHOICES",
    "TuningProblem",
    "Uncertainty",
    "bezier_from_path",
    "controller_from_params",
    "evaluate",
    "held_out_metrics",
    "initial_params",
    "loss_and_metrics",
    "make_optimizer",
    "make_update",
    "optimize",
    "path_from_params",
    "problem_from_scenario",
    "sample_conditions",
    "step_key",
]

#: What :class:`TuningProblem` may tune.
TUNE_CHOICES = ("gains", "path", "both")


@pytree_dataclass
class Uncertainty:
    """What varies between the needles of a batch.

    Attributes:
        kappa_spread: plant curvature uniform in ``kappa_hat (1 +- spread)`` (relative).
        offset_std: standard deviation of the initial tip offset in y and z (mm).
        heading_std: standard deviation of the initial ``theta`` and ``phi`` (rad);
            the controller still assumes the nominal ``theta0``.
        noise_std: standard deviation of the imaging noise on the tip position (mm);
            0 disables it (static: decides whether noise arrays exist).
    """

    kappa_spread: Any = 0.1
    offset_std: Any = 0.1
    heading_std: Any = 0.005
    noise_std: float = static_field(default=0.0)


def sample_conditions(key: jax.Array, scenario: Scenario, uncertainty: Uncertainty, batch: int) -> dict[str, Any]:
    """A batch of uncertain conditions: ``q0 (B, 5)``, ``kappa (B,)``, ``noise (B, N + 1, 3)`` or None."""
    q0 = jnp.asarray(scenario.q0)
    dtype = q0.dtype
    k_kappa, k_offset, k_heading, k_noise = jax.random.split(key, 4)
    spread = jnp.asarray(uncertainty.kappa_spread, dtype)
    kappa = scenario.kappa_hat * (1 + jax.random.uniform(k_kappa, (batch,), dtype, -1.0, 1.0) * spread)
    offsets = uncertainty.offset_std * jax.random.normal(k_offset, (batch, 2), dtype)
    headings = uncertainty.heading_std * jax.random.normal(k_heading, (batch, 2), dtype)
    starts = jnp.tile(q0, (batch, 1))
    starts = starts.at[:, 1:3].add(offsets).at[:, 3:5].add(headings)
    noise = None
    if uncertainty.noise_std > 0:
        noise = uncertainty.noise_std * jax.random.normal(k_noise, (batch, scenario.num_steps + 1, 3), dtype)
    return {"q0": starts, "kappa": kappa, "noise": noise}


def bezier_from_path(path: Path, degree: int = 5, fix_end: bool = True, num_samples: int = 200) -> Bezier:
    """Least-squares Bezier of ``degree`` through samples of ``path``, entry point and tangent kept.

    The first control point is the path's start, the second lies on its
    initial tangent at ``length / degree`` (the spacing of a curve
    parametrized nearly by arc length), the last (with ``fix_end``) is the
    path's end; the others minimize the squared distance to ``num_samples``
    points of the path at equally spaced arc lengths. Setup code (NumPy),
    not traced.
    """
    if degree < 3:
        raise ValueError(f"bezier_from_path: `degree` must be >= 3, got {degree}.")
    u_min, u_max = path.domain
    grid = np.linspace(float(u_min), float(u_max), 4 * num_samples)
    points = np.asarray(jax.vmap(path.point)(jnp.asarray(grid)))
    # Equal arc-length samples, from the cumulative chord length of a fine grid.
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    length = chord[-1]
    t = np.linspace(0.0, 1.0, num_samples)
    targets = np.stack([np.interp(t * length, chord, points[:, k]) for k in range(3)], axis=1)
    basis = np.stack([math.comb(degree, k) * t**k * (1 - t) ** (degree - k) for k in range(degree + 1)], axis=1)
    start = points[0]
    tangent = np.asarray(path.geometry(u_min).tangent)
    fixed = {0: start, 1: start + tangent * length / degree}
    if fix_end:
        fixed[degree] = points[-1]
    free = [k for k in range(degree + 1) if k not in fixed]
    rhs = targets - sum(np.outer(basis[:, k], value) for k, value in fixed.items())
    solution, *_ = np.linalg.lstsq(basis[:, free], rhs, rcond=None)
    control = np.zeros((degree + 1, 3))
    for k, value in fixed.items():
        control[k] = value
    control[free] = solution
    return Bezier(jnp.asarray(control, dtype=jnp.result_type(float)))


@pytree_dataclass
class TuningProblem:
    """Everything fixed during a tuning run.

    Attributes:
        scenario: the :class:`~jneedle.scenarios.Scenario` (its path is replaced by the tuned Bezier).
        head: ``(2, 3)`` fixed first two control points (entry, entry tangent) (mm).
        tail: ``(0 or 1, 3)`` fixed last control point (the target) (mm).
        uncertainty: :class:`Uncertainty` of the batch.
        weights: :class:`~jneedle.objectives.LossWeights`.
        damping: the controller's damped inversion ``epsilon`` (mm/rad), see
            :class:`~jneedle.control.FLController`: the exact law's jump across
            ``a11 = 0`` makes the closed loop chaotic and its gradients explode
            (~1e45 after 500 steps); ``epsilon = 0.01`` keeps them ~1e-2.
        tune: ``"gains"``, ``"path"`` or ``"both"`` (static).
        batch: uncertainty samples per step (static).
        checkpoint: ``jax.checkpoint`` the rollout's scan body (static).
        truncate_gradient: truncated backpropagation window in steps, 0 for
            exact gradients (static); see :func:`~jneedle.closed_loop.simulate`.
        fixed_path: if not None, the path used whatever ``params["path"]``
            holds (gains-only tuning on the scenario's own path, not a Bezier fit).
        devices: a tuple of devices to shard the batch over (static), see
            :func:`~jneedle.closed_loop.simulate_batch`; None: one device.
    """

    scenario: Scenario
    head: Any
    tail: Any
    uncertainty: Uncertainty
    weights: LossWeights
    damping: Any = 0.01
    tune: str = static_field(default="both")
    batch: int = static_field(default=8)
    checkpoint: bool = static_field(default=True)
    truncate_gradient: int = static_field(default=0)
    fixed_path: Any = None
    devices: tuple | None = static_field(default=None)


def problem_from_scenario(scenario: Scenario, *, uncertainty: Uncertainty | None = None,
                          weights: LossWeights | None = None, tune: str = "both", batch: int = 8,
                          degree: int = 5, fix_end: bool = True, damping: float = 0.01,
                          truncate_gradient: int = 200, checkpoint: bool = True
                          ) -> tuple[TuningProblem, dict[str, Any]]:
    """A :class:`TuningProblem` and its starting parameters for a scenario.

    The scenario's path becomes the starting Bezier (itself if it is one,
    else :func:`bezier_from_path` of ``degree``), the starting gains are the
    scenario's ``k1``, ``k2``. With ``tune="gains"`` the scenario's own path
    is used as it is (``TuningProblem.fixed_path``).

    Args:
        scenario: the :class:`~jneedle.scenarios.Scenario` to tune.
        uncertainty: default :class:`Uncertainty` ().
        weights: default :class:`~jneedle.objectives.LossWeights` ().
        tune: ``"gains"``, ``"path"`` or ``"both"``.
        batch: uncertainty samples per step.
        degree: Bezier degree when the path is not a Bezier (>= 3).
        fix_end: keep the path's last point (the target) fixed.
        damping: the controller's damped inversion (mm/rad), see :class:`TuningProblem`.
        truncate_gradient: truncated-backpropagation window (steps, 0: exact
            gradients). At the paper's stiff gains the exact gradient through
            20,000 steps reaches ~1e15 (chaotic spinning); 200 steps (2 mm of
            insertion, several closed-loop time constants) keeps it ~1e-2.
        checkpoint: ``jax.checkpoint`` the scan body.

    Raises:
        ValueError: an invalid choice, before anything is traced.
    """
    scenario.check()
    if tune not in TUNE_CHOICES:
        raise ValueError(f"problem_from_scenario: `tune` must be one of {TUNE_CHOICES}, got {tune!r}.")
    if not (isinstance(batch, int) and batch >= 1):
        raise ValueError(f"problem_from_scenario: `batch` must be an int >= 1, got {batch!r}.")
    if not (isinstance(truncate_gradient, int) and truncate_gradient >= 0):
        raise ValueError(f"problem_from_scenario: `truncate_gradient` must be an int >= 0, got {truncate_gradient!r}.")
    if not damping >= 0:
        raise ValueError(f"problem_from_scenario: `damping` must be >= 0 (mm/rad), got {damping!r}.")
    bezier = scenario.path if isinstance(scenario.path, Bezier) else bezier_from_path(scenario.path, degree, fix_end)
    points = jnp.asarray(bezier.control_points, jnp.asarray(scenario.q0).dtype)
    if points.shape[0] < (4 if fix_end else 3):
        raise ValueError(f"problem_from_scenario: the Bezier needs at least {4 if fix_end else 3} control points "
                         f"to have a free one, got {points.shape[0]}.")
    problem = TuningProblem(scenario=scenario, head=points[:2], tail=points[-1:] if fix_end else points[:0],
                            uncertainty=Uncertainty() if uncertainty is None else uncertainty,
                            weights=LossWeights() if weights is None else weights, damping=damping, tune=tune,
                            batch=batch, checkpoint=checkpoint, truncate_gradient=truncate_gradient,
                            fixed_path=scenario.path if tune == "gains" else None)
    return problem, initial_params(Bezier(points), scenario.k1, scenario.k2, fix_end)


def initial_params(problem_path: Bezier, k1: float, k2: float, fix_end: bool = True) -> dict[str, Any]:
    """The parameter pytree for a starting Bezier and gains."""
    points = jnp.asarray(problem_path.control_points)
    free = points[2:-1] if fix_end else points[2:]
    dtype = points.dtype
    return {"gains": {"log_k1": jnp.log(jnp.asarray(k1, dtype)), "log_k2": jnp.log(jnp.asarray(k2, dtype))},
            "path": free}


def path_from_params(problem: TuningProblem, params: dict[str, Any]) -> Path:
    """The Bezier of the current parameters (fixed head and tail around the free points).

    ``problem.fixed_path`` instead, when it is set.
    """
    if problem.fixed_path is not None:
        return problem.fixed_path
    return Bezier(jnp.concatenate([problem.head, params["path"], problem.tail], axis=0))


def controller_from_params(problem: TuningProblem, params: dict[str, Any], *, saturation: str = "smooth",
                           lie_derivatives: str = "closed_form") -> FLController:
    """The :class:`~jneedle.control.FLController` of the current gains."""
    scenario = problem.scenario
    return FLController(k1=jnp.exp(params["gains"]["log_k1"]), k2=jnp.exp(params["gains"]["log_k2"]),
                        kappa_hat=scenario.kappa_hat, omega_max=scenario.omega_max, damping=problem.damping,
                        saturation=saturation, lie_derivatives=lie_derivatives)


def _simulate(scenario: Scenario, path: Path, controller: FLController, conditions: dict, **kwargs) -> Trajectory:
    return simulate_batch(
        path, conditions["q0"], controller, kappa=conditions["kappa"], num_steps=scenario.num_steps,
        v=scenario.v, dt=scenario.dt, target_depth=scenario.target_depth, theta0_hat=scenario.q0[4],
        position_noise=conditions["noise"], **kwargs)


def _rollouts(problem: TuningProblem, params, key, batch: int, saturation: str, checkpoint: bool,
              truncate_gradient: int = 0):
    conditions = sample_conditions(key, problem.scenario, problem.uncertainty, batch)
    path = path_from_params(problem, params)
    controller = controller_from_params(problem, params, saturation=saturation)
    trajectories = _simulate(problem.scenario, path, controller, conditions, checkpoint=checkpoint,
                             truncate_gradient=truncate_gradient, devices=problem.devices)
    return path, trajectories


def loss_and_metrics(params: dict[str, Any], key: jax.Array, problem: TuningProblem):
    """The batch-mean loss and its terms (smooth saturation), for ``jax.value_and_grad(..., has_aux=True)``.

    Every term is the mean over the batch, but the target term, which is the
    mean over the members that reached the end (ok or reached_end status).
    """
    scenario = problem.scenario
    path, trajectories = _rollouts(problem, params, key, problem.batch, "smooth", problem.checkpoint,
                                   problem.truncate_gradient)
    terms = jax.vmap(lambda t: loss_terms(path, t, target=scenario.target, obstacles=scenario.obstacles,
                                          omega_max=scenario.omega_max, weights=problem.weights))(trajectories)
    mean_terms = jax.tree.map(jnp.mean, terms)
    # A member that stopped on a failure (singular alignment, left the tube)
    # is frozen short of the target: its target error measures where it
    # stopped, and its gradient, through the steps before the stop, says
    # nothing about the target. The target term averages the members that
    # got there; the alignment term is what steers the others away from failing.
    succeeded = trajectories.succeeded.astype(terms["target"].dtype)
    mean_terms["target"] = jnp.sum(succeeded * terms["target"]) / jnp.maximum(jnp.sum(succeeded), 1)
    loss = total_loss(mean_terms, problem.weights)
    aux = dict(mean_terms)
    aux["rmse"] = jnp.mean(jax.vmap(_metrics.rmse)(trajectories))
    aux["target_error"] = jnp.mean(jax.vmap(lambda t: _metrics.target_error(t, scenario.target))(trajectories))
    aux["clearance"] = jnp.min(jax.vmap(lambda t: _metrics.clearance(t, scenario.obstacles))(trajectories))
    aux["alignment"] = jnp.min(jnp.where(trajectories.active, trajectories.alignment, jnp.inf))
    aux["success"] = jnp.mean(trajectories.succeeded.astype(loss.dtype))
    aux["k1"] = jnp.exp(params["gains"]["log_k1"])
    aux["k2"] = jnp.exp(params["gains"]["log_k2"])
    return loss, aux


@functools.lru_cache(maxsize=None)
def make_optimizer(tune: str, lr_gains: float = 0.05, lr_path: float = 0.5, clip: float = 10.0):
    """``chain(clip_by_global_norm, partition(adam(lr_gains) | zero, adam(lr_path) | zero))``.

    The same arguments give the same (cached) object, so that the update
    jitted for it is compiled once per process (a resumed run, a test that
    tunes twice).
    """
    if tune not in TUNE_CHOICES:
        raise ValueError(f"make_optimizer: `tune` must be one of {TUNE_CHOICES}, got {tune!r}.")
    gains = optax.adam(lr_gains) if tune in ("gains", "both") else optax.set_to_zero()
    path = optax.adam(lr_path) if tune in ("path", "both") else optax.set_to_zero()
    labels = {"gains": {"log_k1": "gains", "log_k2": "gains"}, "path": "path"}
    return optax.chain(optax.clip_by_global_norm(clip), optax.partition({"gains": gains, "path": path}, labels))


@functools.partial(jax.jit, static_argnames="optimizer")
def _update(params, opt_state, key, problem, optimizer):
    (loss, aux), grads = jax.value_and_grad(loss_and_metrics, has_aux=True)(params, key, problem)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    params = optax.apply_updates(params, updates)
    aux = dict(aux, loss=loss, grad_norm=optax.tree.norm(grads))
    return params, opt_state, aux


def make_update(problem: TuningProblem, optimizer: optax.GradientTransformation) -> Callable:
    """The jitted pure ``update(params, opt_state, key) -> (params, opt_state, metrics)``.

    One module-level ``jit`` with the problem as a pytree argument: problems
    that differ only in array values (another scenario of the same shapes)
    and repeated calls share one compilation.
    """
    return functools.partial(_update, problem=problem, optimizer=optimizer)


def held_out_metrics(scenario: Scenario, path: Path, controller: FLController, uncertainty: Uncertainty,
                     key: jax.Array, batch: int) -> tuple[dict, Trajectory]:
    """Metrics of any path and controller on ``batch`` uncertainty samples drawn from ``key``.

    The same ``key`` and ``batch`` give the same samples whatever the path and
    controller, so untuned and tuned results compare on the same needles.

    Returns:
        ``(metrics, trajectories)``; metrics (floats, mm) has ``rmse``,
        ``target_error``, ``max_abs_e_y``, ``max_abs_e_z`` and
        ``saturated_fraction`` (means over the batch), ``rmse_worst`` and
        ``target_error_worst`` (maxima), ``clearance`` (the batch's minimum),
        ``success`` (fraction with status ok or reached end) and
        ``statuses`` (count per :class:`~jneedle.closed_loop.Status` name).
        A member that failed is included with the rows it ran.
    """
    from jneedle.closed_loop import Status

    conditions = sample_conditions(key, scenario, uncertainty, batch)
    trajectories = _simulate(scenario, path, controller, conditions)
    summary = jax.vmap(lambda t: _metrics.tracking_metrics(path, t, target=scenario.target,
                                                           obstacles=scenario.obstacles,
                                                           omega_max=scenario.omega_max))(trajectories)
    result = {name: float(jnp.mean(getattr(summary, name)))
              for name in ("rmse", "target_error", "max_abs_e_y", "max_abs_e_z", "saturated_fraction")}
    result["rmse_worst"] = float(jnp.max(summary.rmse))
    result["target_error_worst"] = float(jnp.max(summary.target_error))
    result["clearance"] = float(jnp.min(summary.clearance))
    result["success"] = float(jnp.mean(trajectories.succeeded))
    codes = np.asarray(trajectories.status)
    result["statuses"] = {status.name: int(np.sum(codes == status)) for status in Status if np.any(codes == status)}
    return result, trajectories


def evaluate(problem: TuningProblem, params: dict[str, Any], key: jax.Array, batch: int) -> tuple[dict, Trajectory]:
    """:func:`held_out_metrics` of the current parameters with the real (hard-saturated) controller."""
    return held_out_metrics(problem.scenario, path_from_params(problem, params),
                            controller_from_params(problem, params, saturation="hard"), problem.uncertainty, key,
                            batch)


def step_key(key: jax.Array, step: int) -> jax.Array:
    """The training key of optimizer step ``step``: ``fold_in(key, step)``.

    A function of the step alone, so a resumed run draws the same batches as
    an uninterrupted one.
    """
    return jax.random.fold_in(key, step)


def optimize(update: Callable, state: TuningState, *, steps: int, key: jax.Array,
             callback: Callable | None = None, checkpoint_every: int = 0,
             save: Callable | None = None) -> TuningState:
    """Runs ``update`` from ``state.step`` to ``steps``; resumable, interruptible.

    Args:
        update: from :func:`make_update`.
        state: a :class:`~jneedle.checkpoints.TuningState` (step 0 for a new run,
            or one loaded from a checkpoint).
        steps: total number of steps of the run.
        key: the run's training key; step ``k`` uses :func:`step_key` ``(key, k)``.
        callback: ``callback(state, metrics)`` after each step (progress lines).
        checkpoint_every: call ``save(state)`` every this many steps (0: never);
            ``save`` is also called after the last step and on ``KeyboardInterrupt``
            (then re-raised), so an interrupted run can resume where it stopped.
        save: ``save(state)``, e.g. :func:`~jneedle.checkpoints.save_checkpoint` bound to a file.

    Returns:
        The final state; ``history`` has one dict of floats per step.
    """
    params, opt_state, history = state.params, state.opt_state, list(state.history)
    step = state.step
    try:
        while step < steps:
            params, opt_state, metrics = update(params, opt_state, step_key(key, step))
            metrics = {name: float(value) for name, value in metrics.items()}
            step += 1
            history.append(metrics)
            state = TuningState(step=step, params=params, opt_state=opt_state, history=tuple(history))
            if callback is not None:
                callback(state, metrics)
            if save is not None and checkpoint_every and step % checkpoint_every == 0 and step < steps:
                save(state)
    except KeyboardInterrupt:
        if save is not None:
            save(state)
        raise
    if save is not None:
        save(state)
    return state
