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

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jneedle import metrics as _metrics
from jneedle._pytree import pytree_dataclass, static_field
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
    "initial_params",
    "loss_and_metrics",
    "make_optimizer",
    "make_update",
    "path_from_params",
    "sample_conditions",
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


def initial_params(problem_path: Bezier, k1: float, k2: float, fix_end: bool = True) -> dict[str, Any]:
    """The parameter pytree for a starting Bezier and gains."""
    points = jnp.asarray(problem_path.control_points)
    free = points[2:-1] if fix_end else points[2:]
    dtype = points.dtype
    return {"gains": {"log_k1": jnp.log(jnp.asarray(k1, dtype)), "log_k2": jnp.log(jnp.asarray(k2, dtype))},
            "path": free}


def path_from_params(problem: TuningProblem, params: dict[str, Any]) -> Bezier:
    """The Bezier of the current parameters (fixed head and tail around the free points)."""
    return Bezier(jnp.concatenate([problem.head, params["path"], problem.tail], axis=0))


def controller_from_params(problem: TuningProblem, params: dict[str, Any], *, saturation: str = "smooth",
                           lie_derivatives: str = "closed_form") -> FLController:
    """The :class:`~jneedle.control.FLController` of the current gains."""
    scenario = problem.scenario
    return FLController(k1=jnp.exp(params["gains"]["log_k1"]), k2=jnp.exp(params["gains"]["log_k2"]),
                        kappa_hat=scenario.kappa_hat, omega_max=scenario.omega_max, damping=problem.damping,
                        saturation=saturation, lie_derivatives=lie_derivatives)


def _rollouts(problem: TuningProblem, params, key, batch: int, saturation: str, checkpoint: bool):
    scenario = problem.scenario
    conditions = sample_conditions(key, scenario, problem.uncertainty, batch)
    path = path_from_params(problem, params)
    controller = controller_from_params(problem, params, saturation=saturation)
    trajectories = simulate_batch(
        path, conditions["q0"], controller, kappa=conditions["kappa"], num_steps=scenario.num_steps,
        v=scenario.v, dt=scenario.dt, target_depth=scenario.target_depth, theta0_hat=scenario.q0[4],
        position_noise=conditions["noise"], checkpoint=checkpoint)
    return path, trajectories


def loss_and_metrics(params: dict[str, Any], key: jax.Array, problem: TuningProblem):
    """The batch-mean loss and its terms (smooth saturation), for ``jax.value_and_grad(..., has_aux=True)``."""
    scenario = problem.scenario
    path, trajectories = _rollouts(problem, params, key, problem.batch, "smooth", problem.checkpoint)
    terms = jax.vmap(lambda t: loss_terms(path, t, target=scenario.target, obstacles=scenario.obstacles,
                                          omega_max=scenario.omega_max, weights=problem.weights))(trajectories)
    mean_terms = jax.tree.map(jnp.mean, terms)
    loss = total_loss(mean_terms, problem.weights)
    aux = dict(mean_terms)
    aux["rmse"] = jnp.mean(jax.vmap(_metrics.rmse)(trajectories))
    aux["target_error"] = jnp.mean(jax.vmap(lambda t: _metrics.target_error(t, scenario.target))(trajectories))
    aux["clearance"] = jnp.min(jax.vmap(lambda t: _metrics.clearance(t, scenario.obstacles))(trajectories))
    aux["k1"] = jnp.exp(params["gains"]["log_k1"])
    aux["k2"] = jnp.exp(params["gains"]["log_k2"])
    return loss, aux


def make_optimizer(tune: str, lr_gains: float = 0.05, lr_path: float = 0.5, clip: float = 10.0):
    """``chain(clip_by_global_norm, partition(adam(lr_gains) | zero, adam(lr_path) | zero))``."""
    if tune not in TUNE_CHOICES:
        raise ValueError(f"make_optimizer: `tune` must be one of {TUNE_CHOICES}, got {tune!r}.")
    gains = optax.adam(lr_gains) if tune in ("gains", "both") else optax.set_to_zero()
    path = optax.adam(lr_path) if tune in ("path", "both") else optax.set_to_zero()
    labels = {"gains": {"log_k1": "gains", "log_k2": "gains"}, "path": "path"}
    return optax.chain(optax.clip_by_global_norm(clip), optax.partition({"gains": gains, "path": path}, labels))


def make_update(problem: TuningProblem, optimizer: optax.GradientTransformation) -> Callable:
    """The jitted pure ``update(params, opt_state, key) -> (params, opt_state, metrics)``."""

    @jax.jit
    def update(params, opt_state, key):
        (loss, aux), grads = jax.value_and_grad(loss_and_metrics, has_aux=True)(params, key, problem)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        aux = dict(aux, loss=loss, grad_norm=optax.tree.norm(grads))
        return params, opt_state, aux

    return update


def evaluate(problem: TuningProblem, params: dict[str, Any], key: jax.Array, batch: int) -> tuple[dict, Trajectory]:
    """Held-out metrics with the real (hard-saturated) controller: means, and the worst clearance.

    Returns:
        ``(metrics, trajectories)``; metrics has ``rmse``, ``target_error``,
        ``max_abs_e_y``, ``max_abs_e_z`` and ``saturated_fraction`` (batch means),
        ``clearance`` (batch minimum, mm), ``success`` (fraction ok or reached end).
    """
    scenario = problem.scenario
    path, trajectories = _rollouts(problem, params, key, batch, "hard", False)
    summary = jax.vmap(lambda t: _metrics.tracking_metrics(path, t, target=scenario.target,
                                                           obstacles=scenario.obstacles,
                                                           omega_max=scenario.omega_max))(trajectories)
    result = {name: float(jnp.mean(getattr(summary, name)))
              for name in ("rmse", "target_error", "max_abs_e_y", "max_abs_e_z", "saturated_fraction")}
    result["clearance"] = float(jnp.min(summary.clearance))
    result["success"] = float(jnp.mean(trajectories.succeeded))
    return result, trajectories
