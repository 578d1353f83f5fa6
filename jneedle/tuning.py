r"""Tuning of a controller's parameters and the planned path, robust over uncertain tissue, that can be trusted.

What is tuned (a dict pytree, the optimizer's leaves):

* ``gains``: the controller's parameters, unconstrained by reparametrization,
  never by clipping (:mod:`jneedle.tunable`): for the paper's FL law
  (``controller="fl"``, the default) ``log_k1``, ``log_k2`` (``k = exp(log_k)``);
  for sliding mode (``"smc"``) ``log_lookahead``, ``log_tolerance``; for duty
  cycling (``"duty"``) ``log_gain``, ``log_lookahead``, ``logit_heading_gain``;
* ``path``: the free control points of a :class:`~jneedle.paths.Bezier`
  whose first two control points (entry point and entry tangent) and, by
  option, the last (the target) are fixed.

Two objectives of the same terms (:mod:`jneedle.objectives`), each a mean over
needles drawn from :class:`Uncertainty` (plant curvature around the
scenario's ``kappa``, entry offset and heading, imaging noise):

* the **objective** (:func:`needle_objective`): the deployed loop (for FL the
  paper's exact law with hard saturation, no damping; the other laws with
  hard switching), every needle's target error counted (a needle that failed
  stopped short of the target);
* the differentiable **surrogate** (:func:`surrogate_loss`): the smooth
  version of the same law (FL: smooth saturation ``omega_max tanh(omega /
  omega_max)`` and the damped inversion, ``TuningProblem.damping``: the exact
  law jumps across ``a11 = 0``, which makes the loop chaotic and its gradients
  explode; sliding mode and duty cycling: their smooth switches) and truncated
  backpropagation. Only the pathwise estimator uses it.

An estimator of :mod:`jneedle.estimators` turns them into a gradient; the
optimizer (optax's shape) is ``chain(clip_by_global_norm, partition(adam for
gains, adam for path))``. :func:`make_update` returns the jitted pure
``update(params, opt_state, key) -> (params, opt_state, metrics)``.

**Selection** (:func:`optimize`): every ``validate_every`` steps the current
parameters are scored by the objective on a fixed validation batch (the same
needles for every candidate: common random numbers) and checked for
feasibility (:func:`infeasibility`: the path within reach of the stiffest
plant, :meth:`~jneedle.scenarios.Scenario.check`, the deployed controller's own
check). The untuned scenario (its own path and the controller's untuned
parameters) is the first candidate (``best_step = -1``). The run returns the best feasible candidate, so
it never ends worse than its start on its own validation objective; before
and after are then measured on a separate test batch
(:mod:`jneedle.evaluation`). A step whose loss, metrics or parameters are not
finite ends the run (:class:`NonFiniteStep`, the last good state saved);
``should_stop`` ends it between steps (a signal handler's flag).

**Before anything compiles**, :func:`problem_from_scenario` checks the
choices and the uncertainty (:meth:`Uncertainty.check`: its extreme needles,
:data:`EXTREME_SIGMAS` standard deviations out, must be valid starts).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import time
import warnings
from typing import Any, Callable

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from jneedle import _validate, io
from jneedle import evaluation as _evaluation
from jneedle import metrics as _metrics
from jneedle._pytree import pytree_dataclass, static_field
from jneedle.checkpoints import TuningState
from jneedle.closed_loop import OUTPUTS, Trajectory, _check_start, simulate, simulate_batch
from jneedle.estimators import Pathwise
from jneedle.objectives import LOSS_OUTPUTS, LossWeights, loss_terms, weighted_terms
from jneedle.paths import Bezier, Path
from jneedle.plants import ReducedBicycle
from jneedle.scenarios import Scenario, ScenarioError, curvature_limit, turning_limit
from jneedle.tunable import Tunable, get_tunable, physical_values

__all__ = [
    "EXTREME_SIGMAS",
    "GRADIENT_METRICS",
    "MAX_NOISE_STD",
    "TUNE_CHOICES",
    "NoFeasibleCandidate",
    "NonFiniteStep",
    "Setup",
    "TuningProblem",
    "Uncertainty",
    "bezier_from_path",
    "controller_from_params",
    "deployed_controller",
    "evaluate",
    "held_out_test",
    "infeasibility",
    "initial_params",
    "initial_state",
    "kappa_range",
    "loss_and_metrics",
    "make_optimizer",
    "make_random_search_update",
    "make_update",
    "needle_objective",
    "nonfinite_reason",
    "optimize",
    "params_setup",
    "path_from_params",
    "problem_from_scenario",
    "sample_conditions",
    "selected_setup",
    "smoothing_scale",
    "step_key",
    "straight_bezier",
    "straight_control_points",
    "surrogate_loss",
    "untuned_setup",
    "validate",
    "validation_fn",
]

#: What :class:`TuningProblem` may tune.
TUNE_CHOICES = ("gains", "path", "both")


@pytree_dataclass
class Uncertainty:
    """What varies between the needles of a batch.

    Attributes:
        kappa_spread: plant curvature uniform in ``kappa (1 +- spread)`` around the
            scenario's ``kappa`` (relative); the controller keeps its belief ``kappa_hat``.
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

    def check(self, scenario: Scenario, path: Path | None = None) -> "Uncertainty":
        """Refuses an uncertainty whose needles the law cannot start from; returns ``self``.

        Every field must be a finite scalar in its range; the extreme needles
        are :data:`EXTREME_SIGMAS` standard deviations out:

        * ``kappa_spread`` in [0, 1) (relative): the softest and stiffest
          plants keep a curvature > 0;
        * ``heading_std`` in [0, h]: the extreme ``theta0 +- EXTREME_SIGMAS
          heading_std`` keep ``|sin(theta)| >= |sin(theta0)| / 4`` without
          crossing ``sin(theta) = 0`` (``a11``, the steering authority of the
          FL law, is proportional to ``sin(theta)``);
        * ``offset_std`` in [0, o]: the starts offset by ``EXTREME_SIGMAS
          offset_std`` in 16 directions of the y-z plane pass the start checks
          of :func:`~jneedle.closed_loop.simulate` (inside the tube of the path
          transform, not behind the path's start) on ``path`` (default: the
          scenario's) and on the scenario's path; ``o`` depends on the
          path's geometry at the entry and is found by bisection;
        * ``noise_std`` in [0, :data:`MAX_NOISE_STD`] (mm).

        Only concrete values are checked (nothing under ``jit``).

        Raises:
            ValueError: naming ``uncertainty.<field>``, the value and the allowed range.
        """
        values = {}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not _validate.is_concrete(value):
                return self
            array = np.asarray(value)
            if array.ndim != 0 or not np.issubdtype(array.dtype, np.number) or np.iscomplexobj(array):
                raise ValueError(f"uncertainty.{field.name}: must be a real number, got {_validate.short(value)}.")
            values[field.name] = float(array)
        for name, x in values.items():
            if not (math.isfinite(x) and x >= 0):
                raise ValueError(f"uncertainty.{name}: must be finite and >= 0, got {x!r}.")
        if not values["kappa_spread"] < 1:
            raise ValueError(f"uncertainty.kappa_spread = {values['kappa_spread']!r}: must be in [0, 1) "
                             f"(relative; the softest plant kappa (1 - spread) must keep a curvature > 0).")
        if values["noise_std"] > MAX_NOISE_STD:
            raise ValueError(f"uncertainty.noise_std = {values['noise_std']!r} mm: must be in [0, {MAX_NOISE_STD:g}] "
                             f"mm (needle-tip imaging is good to 0.1 - 1 mm; a larger noise exceeds the target region, "
                             f"0.5 mm in radius by default, and the objective cannot tell setups apart).")
        theta0 = float(np.asarray(scenario.q0)[4])
        heading_max = _heading_std_max(theta0)
        if values["heading_std"] > heading_max:
            raise ValueError(f"uncertainty.heading_std = {values['heading_std']!r} rad: must be in "
                             f"[0, {_round_down(heading_max)}] rad for theta0 = {theta0:.4g} rad (its "
                             f"{EXTREME_SIGMAS:g}-sigma headings must keep |sin(theta)| >= |sin(theta0)| / 4, away "
                             f"from sin(theta) = 0 where the FL law cannot steer).")
        for candidate in {id(p): p for p in (scenario.path, scenario.path if path is None else path)}.values():
            reason = _extreme_start_error(candidate, scenario, EXTREME_SIGMAS * values["offset_std"])
            if reason is not None:
                # The allowed range: the largest offset whose extreme starts are valid, by bisection
                # (the start itself, offset 0, is valid: Scenario.check puts it on the path's start).
                low, high = 0.0, EXTREME_SIGMAS * values["offset_std"]
                for _ in range(30):
                    middle = 0.5 * (low + high)
                    low, high = (middle, high) if _extreme_start_error(candidate, scenario, middle) is None else \
                        (low, middle)
                raise ValueError(
                    f"uncertainty.offset_std = {values['offset_std']!r} mm: must be in "
                    f"[0, {_round_down(low / EXTREME_SIGMAS)}] mm for scenario {scenario.name!r} (its "
                    f"{EXTREME_SIGMAS:g}-sigma starts, {EXTREME_SIGMAS * values['offset_std']:.4g} mm off the entry, "
                    f"must be valid starts; {reason})")
        return self


#: How many standard deviations out :meth:`Uncertainty.check` puts its extreme
#: needles. A test batch of 256 needles draws ~1,000 normal offsets and
#: headings: one lands beyond 4 sigma with probability ~6 %, beyond 5 sigma
#: with ~0.06 %.
EXTREME_SIGMAS = 5.0

#: The largest imaging noise ``Uncertainty.noise_std`` (mm): needle-tip
#: imaging (ultrasound, CT, electromagnetic tracking) is good to 0.1 - 1 mm,
#: and a larger noise is as large as the default target region (0.5 mm radius)
#: and clearance margin (2 mm), so the objective could not tell setups apart.
MAX_NOISE_STD = 1.0


def _round_down(x: float) -> str:
    """``x`` rounded down to 3 significant digits (an allowed maximum must stay allowed)."""
    if x <= 0:
        return "0"
    scale = 10.0 ** (math.floor(math.log10(x)) - 2)
    return f"{math.floor(x / scale) * scale:.3g}"


def _heading_std_max(theta0: float) -> float:
    """The largest ``heading_std`` whose extreme headings keep ``|sin| >= |sin(theta0)| / 4`` (see ``check``)."""
    edge = math.asin(abs(math.sin(theta0)) / 4)  # distance from a zero of sin to where |sin| = |sin(theta0)| / 4
    below = math.floor(theta0 / math.pi) * math.pi  # the zero of sin at or below theta0
    return max(0.0, min(theta0 - below - edge, below + math.pi - edge - theta0)) / EXTREME_SIGMAS


def _extreme_start_error(path: Path, scenario: Scenario, offset: float) -> str | None:
    """Why a start ``offset`` mm off ``scenario.q0`` in one of 16 y-z directions is refused, or None."""
    q0 = np.asarray(scenario.q0, dtype=float)
    angles = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
    starts = np.tile(q0, (angles.size, 1))
    starts[:, 1] += offset * np.cos(angles)
    starts[:, 2] += offset * np.sin(angles)
    try:
        _check_start(path, jnp.asarray(starts, jnp.asarray(scenario.q0).dtype), q0[4], "start")
    except ValueError as error:
        # The rows are this check's own starts, not the user's: drop the "start: " owner and the row.
        return re.sub(r" \(row \d+\)", "", str(error).removeprefix("start: ")).rstrip(".")
    return None


def kappa_range(scenario: Scenario, uncertainty: Uncertainty) -> tuple[Any, Any]:
    """``(kappa_min, kappa_max)`` of the plants drawn by :func:`sample_conditions` (1/mm)."""
    return scenario.kappa * (1 - uncertainty.kappa_spread), scenario.kappa * (1 + uncertainty.kappa_spread)


def sample_conditions(key: jax.Array, scenario: Scenario, uncertainty: Uncertainty, batch: int) -> dict[str, Any]:
    """A batch of uncertain conditions: ``q0 (B, 5)``, ``kappa (B,)``, ``noise (B, N + 1, 3)`` or None.

    The plant curvature is uniform in ``scenario.kappa (1 +- kappa_spread)``.
    """
    q0 = jnp.asarray(scenario.q0)
    dtype = q0.dtype
    k_kappa, k_offset, k_heading, k_noise = jax.random.split(key, 4)
    spread = jnp.asarray(uncertainty.kappa_spread, dtype)
    kappa = jnp.asarray(scenario.kappa, dtype) * (1 + jax.random.uniform(k_kappa, (batch,), dtype, -1.0, 1.0) * spread)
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


def straight_control_points(q0: Any, target: Any, degree: int = 5) -> np.ndarray:
    """``(degree + 1, 3)`` control points (float64 NumPy) of :func:`straight_bezier`."""
    if not (isinstance(degree, int) and degree >= 3):
        raise ValueError(f"straight_bezier: `degree` must be an int >= 3, got {degree!r}.")
    q0 = np.asarray(q0, dtype=float)
    entry, target = q0[:3], np.asarray(target, dtype=float)
    length = float(np.linalg.norm(target - entry))
    if not length > 0:
        raise ValueError("straight_bezier: the target coincides with the entry point.")
    # Setup code, in float64 NumPy whatever the JAX precision: the tip direction
    # e = (cos theta, sin theta cos phi, sin theta sin phi) of jneedle.model.tip_direction.
    phi, theta = q0[3], q0[4]
    heading = np.array([np.cos(theta), np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi)])
    second = entry + heading * length / degree
    rest = [second + (target - second) * k / (degree - 1) for k in range(1, degree)]
    return np.stack([entry, second, *rest])


def straight_bezier(q0: Any, target: Any, degree: int = 5) -> Bezier:
    """The planning start: a Bezier from the entry along the needle's heading, then straight to the target.

    Control point 0 is the entry (``q0[:3]``), 1 lies on the needle's initial
    direction (``q0[3:]``: phi, theta) at ``|target - entry| / degree``, the
    others are evenly spaced on the segment from point 1 to the target (the
    last). Obstacles are ignored: reshaping it around them is the tuner's job.

    Args:
        q0: ``(5,)`` the needle's start (mm, rad); its dtype is the Bezier's.
        target: ``(3,)`` the target (mm).
        degree: the Bezier's degree (>= 3).
    """
    dtype = jnp.asarray(q0).dtype
    return Bezier(jnp.asarray(straight_control_points(q0, target, degree), dtype=dtype))


@pytree_dataclass
class TuningProblem:
    """Everything fixed during a tuning run.

    Attributes:
        scenario: the :class:`~jneedle.scenarios.Scenario` (its path is replaced by the tuned Bezier).
        head: ``(2, 3)`` fixed first two control points (entry, entry tangent) (mm).
        tail: ``(0 or 1, 3)`` fixed last control point (the target) (mm).
        uncertainty: :class:`Uncertainty` of the batch.
        weights: :class:`~jneedle.objectives.LossWeights`.
        damping: the surrogate's damped inversion ``epsilon`` (mm/rad), see
            :class:`~jneedle.control.FLController`: the exact law's jump across
            ``a11 = 0`` makes the closed loop chaotic and its gradients explode
            (~1e45 after 500 steps); ``epsilon = 0.01`` keeps them ~1e-2.
            The objective (validation, test) always uses the exact law.
        sigma_gains: smoothing scale of the log-gains for the zeroth-order estimator.
        sigma_path: smoothing scale of the free control points (mm).
        target_radius: radius of the target region a needle must reach to succeed (mm).
        tune: ``"gains"``, ``"path"`` or ``"both"`` (static).
        batch: uncertainty samples per step (static).
        checkpoint: ``jax.checkpoint`` the surrogate rollout's scan body (static).
        truncate_gradient: truncated backpropagation window of the surrogate in
            steps, 0 for exact gradients (static); see :func:`~jneedle.closed_loop.simulate`.
        fixed_path: if not None, the path used whatever ``params["path"]``
            holds (gains-only tuning on the scenario's own path, not a Bezier fit).
        plant: the loop's plant part (:mod:`jneedle.plants`), None: the paper's
            reduced model. A plant without the reduced model's turning (the
            6-DOF :class:`~jneedle.plants.Unicycle`) makes feasibility the
            path's curvature (:func:`~jneedle.scenarios.curvature_limit`).
        controller: the :data:`~jneedle.tunable.TUNABLES` name of the tuned
            controller family, ``"fl"``, ``"smc"`` or ``"duty"`` (static).
        devices: a tuple of devices to shard the batched calls over (static: the
            validation and test batches and :func:`loss_and_metrics`; the
            estimators vmap :func:`~jneedle.closed_loop.simulate` on one
            device), see :func:`~jneedle.closed_loop.simulate_batch`; None: one device.
    """

    scenario: Scenario
    head: Any
    tail: Any
    uncertainty: Uncertainty
    weights: LossWeights
    damping: Any = 0.01
    sigma_gains: Any = 0.05
    sigma_path: Any = 0.5
    target_radius: Any = 0.5
    tune: str = static_field(default="both")
    batch: int = static_field(default=8)
    checkpoint: bool = static_field(default=True)
    truncate_gradient: int = static_field(default=0)
    fixed_path: Any = None
    devices: tuple | None = static_field(default=None)
    plant: Any = None
    controller: str = static_field(default="fl")

    @property
    def tunable(self) -> Tunable:
        """The :class:`~jneedle.tunable.Tunable` of ``controller``."""
        return get_tunable(self.controller)


def problem_from_scenario(scenario: Scenario, *, uncertainty: Uncertainty | None = None,
                          weights: LossWeights | None = None, tune: str = "both", batch: int = 8,
                          degree: int = 5, fix_end: bool = True, damping: float = 0.01,
                          truncate_gradient: int = 200, checkpoint: bool = True, init: str = "path",
                          sigma_gains: float = 0.05, sigma_path: float = 0.5, target_radius: float = 0.5,
                          controller: str = "fl", plant: Any = None) -> tuple[TuningProblem, dict[str, Any]]:
    """A :class:`TuningProblem` and its starting parameters for a scenario.

    The starting Bezier is the scenario's path (itself if it is one, else
    :func:`bezier_from_path` of ``degree``), or with ``init="straight"`` the
    planning start :func:`straight_bezier`; the starting parameters are the
    controller's untuned ones (:meth:`~jneedle.tunable.Tunable.initial`: FL the
    scenario's ``k1``, ``k2``). With ``tune="gains"`` the scenario's own path
    is used as it is (``TuningProblem.fixed_path``).

    Args:
        scenario: the :class:`~jneedle.scenarios.Scenario` to tune.
        uncertainty: default :class:`Uncertainty` ().
        weights: default :class:`~jneedle.objectives.LossWeights` ().
        tune: ``"gains"``, ``"path"`` or ``"both"``.
        batch: uncertainty samples per step.
        degree: Bezier degree when the path is not a Bezier (>= 3).
        fix_end: keep the path's last point (the target) fixed.
        damping: the surrogate's damped inversion (mm/rad), see :class:`TuningProblem`.
        truncate_gradient: the surrogate's truncated-backpropagation window
            (steps, 0: exact gradients). At the paper's stiff gains the exact
            gradient through 20,000 steps reaches ~1e15 (chaotic spinning); 200
            steps (2 mm of insertion) keeps it ~1e-2.
        checkpoint: ``jax.checkpoint`` the scan body.
        init: ``"path"`` (the scenario's path) or ``"straight"`` (:func:`straight_bezier`).
        sigma_gains, sigma_path, target_radius: see :class:`TuningProblem`.
        controller: ``"fl"``, ``"smc"`` or ``"duty"`` (:data:`~jneedle.tunable.TUNABLES`).
        plant: the loop's plant part, None: the reduced model (see :class:`TuningProblem`).

    Raises:
        ValueError: an invalid choice, or an uncertainty that :meth:`Uncertainty.check`
            refuses, before anything is traced.
    """
    scenario.check()
    tunable = get_tunable(controller)
    if plant is not None:
        plant.check()
    if tune not in TUNE_CHOICES:
        raise ValueError(f"problem_from_scenario: `tune` must be one of {TUNE_CHOICES}, got {tune!r}.")
    if not _follows_reduced_model(plant) and tune != "gains":
        # The reach term of the loss (objectives.reach_penalty) is the reduced model's invariant.
        raise ValueError(f"problem_from_scenario: a {type(plant).__name__} plant tunes the controller only "
                         f"(`tune='gains'`): the loss's reach term is the reduced model's, got `tune={tune!r}`.")
    if init not in ("path", "straight"):
        raise ValueError(f"problem_from_scenario: `init` must be 'path' or 'straight', got {init!r}.")
    if init == "straight" and tune == "gains":
        raise ValueError("problem_from_scenario: `init='straight'` plans a path; it needs `tune` 'path' or 'both'.")
    if not (isinstance(batch, int) and batch >= 1):
        raise ValueError(f"problem_from_scenario: `batch` must be an int >= 1, got {batch!r}.")
    if not (isinstance(truncate_gradient, int) and truncate_gradient >= 0):
        raise ValueError(f"problem_from_scenario: `truncate_gradient` must be an int >= 0, got {truncate_gradient!r}.")
    for name, value, low in (("damping", damping, 0.0), ("sigma_gains", sigma_gains, None),
                             ("sigma_path", sigma_path, None), ("target_radius", target_radius, None)):
        if not (math.isfinite(value) and (value >= low if low is not None else value > 0)):
            allowed = ">= 0" if low is not None else "> 0"
            raise ValueError(f"problem_from_scenario: `{name}` must be finite and {allowed}, got {value!r}.")
    if init == "straight":
        bezier = straight_bezier(scenario.q0, scenario.target, degree)
    else:
        bezier = scenario.path if isinstance(scenario.path, Bezier) else bezier_from_path(scenario.path, degree,
                                                                                          fix_end)
    points = jnp.asarray(bezier.control_points, jnp.asarray(scenario.q0).dtype)
    if points.shape[0] < (4 if fix_end else 3):
        raise ValueError(f"problem_from_scenario: the Bezier needs at least {4 if fix_end else 3} control points "
                         f"to have a free one, got {points.shape[0]}.")
    uncertainty = Uncertainty() if uncertainty is None else uncertainty
    # Before anything compiles: an uncertainty whose extreme needles cannot start would
    # otherwise run to the end on garbage (or NaN) rollouts.
    uncertainty.check(scenario, None if tune == "gains" else Bezier(points))
    problem = TuningProblem(scenario=scenario, head=points[:2], tail=points[-1:] if fix_end else points[:0],
                            uncertainty=uncertainty,
                            weights=LossWeights() if weights is None else weights, damping=damping,
                            sigma_gains=sigma_gains, sigma_path=sigma_path, target_radius=target_radius, tune=tune,
                            batch=batch, checkpoint=checkpoint, truncate_gradient=truncate_gradient,
                            fixed_path=scenario.path if tune == "gains" else None, plant=plant,
                            controller=controller)
    return problem, initial_params(Bezier(points), tunable.initial(scenario), fix_end, controller)


def initial_params(problem_path: Bezier, values: dict[str, float], fix_end: bool = True,
                   controller: str = "fl") -> dict[str, Any]:
    """The parameter pytree for a starting Bezier and the controller's physical parameter ``values``.

    Example: ``initial_params(bezier, {"k1": 100.0, "k2": 20.0})`` gives
    ``{"gains": {"log_k1": log 100, "log_k2": log 20}, "path": free control points}``.
    """
    points = jnp.asarray(problem_path.control_points)
    free = points[2:-1] if fix_end else points[2:]
    return {"gains": get_tunable(controller).leaves(values, points.dtype), "path": free}


def smoothing_scale(problem: TuningProblem, params: dict[str, Any]) -> dict[str, Any]:
    """Per-leaf scales like ``params``: ``sigma_gains``, ``sigma_path``, 0 for a group not tuned.

    The zeroth-order estimator perturbs by them; every estimator reports its
    variance in the coordinates ``params / scale``.
    """
    gains = problem.sigma_gains if problem.tune in ("gains", "both") else 0.0
    path = problem.sigma_path if problem.tune in ("path", "both") else 0.0
    return {"gains": jax.tree.map(lambda x: jnp.full_like(x, gains), params["gains"]),
            "path": jnp.full_like(params["path"], path)}


def path_from_params(problem: TuningProblem, params: dict[str, Any]) -> Path:
    """The Bezier of the current parameters (fixed head and tail around the free points).

    ``problem.fixed_path`` instead, when it is set.
    """
    if problem.fixed_path is not None:
        return problem.fixed_path
    return Bezier(jnp.concatenate([problem.head, params["path"], problem.tail], axis=0))


def _gains(params: dict[str, Any]) -> dict[str, jax.Array]:
    """The physical controller parameters of a parameter pytree (FL: ``k1`` (1/mm^2), ``k2`` (1/mm))."""
    return physical_values(params["gains"])


def controller_from_params(problem: TuningProblem, params: dict[str, Any], *, surrogate: bool = True) -> Any:
    """The controller of the current parameters: the surrogate's (default) or the deployed one.

    FL's surrogate has smooth saturation and ``problem.damping``; the other laws their smooth switches.
    """
    return problem.tunable.build(problem.scenario, problem.tunable.values(params["gains"]), surrogate=surrogate,
                                 damping=problem.damping)


def deployed_controller(problem: TuningProblem, params: dict[str, Any]) -> Any:
    """The controller the objective measures: FL's exact law with hard saturation and no damping; hard switching."""
    return controller_from_params(problem, params, surrogate=False)


#: The row fields the tuner's loss and metrics read; the rollouts keep only these.
_TUNER_OUTPUTS = tuple(sorted(set(LOSS_OUTPUTS) | set(_metrics.METRIC_OUTPUTS)))


def _run_kwargs(problem: TuningProblem, outputs: tuple[str, ...] | None = _TUNER_OUTPUTS) -> dict[str, Any]:
    scenario = problem.scenario
    return dict(num_steps=scenario.num_steps, v=scenario.v, dt=scenario.dt, target_depth=scenario.target_depth,
                theta0_hat=scenario.q0[4], plant=problem.plant, outputs=outputs)


def _needle_value(problem: TuningProblem, path: Path, trajectory: Trajectory, surrogate: bool):
    """``(objective value, aux)`` of one needle: the weighted terms, and the metrics for the progress line."""
    scenario = problem.scenario
    terms = loss_terms(path, trajectory, target=scenario.target, obstacles=scenario.obstacles,
                       omega_max=scenario.omega_max, weights=problem.weights, start=scenario.q0,
                       kappa_min=kappa_range(scenario, problem.uncertainty)[0])
    if surrogate:
        # A needle that stopped on a failure (singular alignment, left the
        # tube) is frozen short of the target: its error counts, but its
        # gradient, through the steps before the stop, says nothing about
        # the target; the alignment term is what steers it away from failing.
        terms["target"] = jnp.where(trajectory.succeeded, terms["target"], jax.lax.stop_gradient(terms["target"]))
    weighted = weighted_terms(terms, problem.weights)
    aux = {f"w_{name}": value for name, value in weighted.items()}
    aux.update(soft_clearance=terms["soft_clearance"], soft_alignment=terms["soft_alignment"],
               rmse=_metrics.rmse(trajectory), target_error=_metrics.target_error(trajectory, scenario.target),
               clearance=_metrics.clearance(trajectory, scenario.obstacles),
               succeeded=trajectory.succeeded.astype(trajectory.distance.dtype))
    return sum(weighted.values()), aux


def surrogate_loss(params: dict[str, Any], condition: dict[str, Any], problem: TuningProblem):
    """``(loss, aux)`` of one needle (``condition``: one row of :func:`sample_conditions`) for the surrogate loop.

    Smooth saturation, damped inversion, truncated backpropagation: the
    differentiable stand-in of :func:`needle_objective` that :class:`~jneedle.estimators.Pathwise` differentiates.
    """
    path = path_from_params(problem, params)
    trajectory = simulate(path, condition["q0"], controller_from_params(problem, params), kappa=condition["kappa"],
                          position_noise=condition["noise"], checkpoint=problem.checkpoint,
                          truncate_gradient=problem.truncate_gradient, **_run_kwargs(problem))
    return _needle_value(problem, path, trajectory, surrogate=True)


def needle_objective(params: dict[str, Any], condition: dict[str, Any], problem: TuningProblem):
    """``(objective, aux)`` of one needle for the deployed loop (:func:`deployed_controller`)."""
    path = path_from_params(problem, params)
    trajectory = simulate(path, condition["q0"], deployed_controller(problem, params), kappa=condition["kappa"],
                          position_noise=condition["noise"], **_run_kwargs(problem))
    return _needle_value(problem, path, trajectory, surrogate=False)


def loss_and_metrics(params: dict[str, Any], key: jax.Array, problem: TuningProblem):
    """The batch-mean surrogate loss and its terms, for ``jax.value_and_grad(..., has_aux=True)``.

    One :func:`~jneedle.closed_loop.simulate_batch` call (sharded over
    ``problem.devices``); its gradient is the :class:`~jneedle.estimators.Pathwise`
    estimate on the same needles.
    """
    conditions = sample_conditions(key, problem.scenario, problem.uncertainty, problem.batch)
    path = path_from_params(problem, params)
    trajectories = simulate_batch(path, conditions["q0"], controller_from_params(problem, params),
                                  kappa=conditions["kappa"], position_noise=conditions["noise"],
                                  checkpoint=problem.checkpoint, truncate_gradient=problem.truncate_gradient,
                                  devices=problem.devices, **_run_kwargs(problem))
    values, aux = jax.vmap(lambda t: _needle_value(problem, path, t, surrogate=True))(trajectories)
    aux = {name: jnp.mean(value) for name, value in aux.items()}
    return jnp.mean(values), aux


@functools.lru_cache(maxsize=None)
def make_optimizer(tune: str, lr_gains: float = 0.05, lr_path: float = 0.5, clip: float = 10.0):
    """``apply_if_finite(chain(clip_by_global_norm, partition(adam(lr_gains) | zero, adam(lr_path) | zero)))``.

    The same arguments give the same (cached) object, so that the update
    jitted for it is compiled once per process (a resumed run, a test that
    tunes twice).
    """
    if tune not in TUNE_CHOICES:
        raise ValueError(f"make_optimizer: `tune` must be one of {TUNE_CHOICES}, got {tune!r}.")
    gains = optax.adam(lr_gains) if tune in ("gains", "both") else optax.set_to_zero()
    path = optax.adam(lr_path) if tune in ("path", "both") else optax.set_to_zero()
    def labels(params):  # any controller's gains dict
        return {"gains": jax.tree.map(lambda _: "gains", params["gains"]), "path": "path"}

    chain = optax.chain(optax.clip_by_global_norm(clip), optax.partition({"gains": gains, "path": path}, labels))
    # A non-finite gradient (a chaotic surrogate, a NaN needle) skips its step
    # instead of turning Adam's moments NaN for the rest of the run; the
    # count of skipped steps is in the metrics (``skipped_steps``).
    return optax.apply_if_finite(chain, max_consecutive_errors=2**30)


@functools.partial(jax.jit, static_argnames=("optimizer", "estimator"))
def _update(params, opt_state, key, problem, optimizer, estimator):
    needles_key, perturbation_key = jax.random.split(key)
    conditions = sample_conditions(needles_key, problem.scenario, problem.uncertainty, problem.batch)
    scale = smoothing_scale(problem, params)
    grads, info = estimator.estimate(functools.partial(surrogate_loss, problem=problem),
                                     functools.partial(needle_objective, problem=problem), params, conditions,
                                     perturbation_key, scale)
    # A group that is not tuned must not inflate the global-norm clip.
    grads = jax.tree.map(lambda g, s: jnp.where(s > 0, g, 0.0), grads, scale)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    new_params = optax.apply_updates(params, updates)
    info = dict(info, loss=info["value"], grad_norm=optax.tree.norm(grads), **_gains(params))
    if hasattr(opt_state, "total_notfinite"):
        info["skipped_steps"] = opt_state.total_notfinite
    return new_params, opt_state, info


def make_update(problem: TuningProblem, optimizer: optax.GradientTransformation, estimator: Any = None) -> Callable:
    """The jitted pure ``update(params, opt_state, key) -> (params, opt_state, metrics)``.

    ``estimator``: one of :mod:`jneedle.estimators` (default
    :class:`~jneedle.estimators.Pathwise`). The metrics are those of the
    parameters the step starts from (``loss``: the estimator's mean value, the
    surrogate's for pathwise, the perturbed objective's otherwise; the weighted
    terms ``w_*``; ``grad_norm``; ``k1``, ``k2``). One module-level ``jit``
    with the problem as a pytree argument: problems that differ only in array
    values share one compilation.
    """
    return functools.partial(_update, problem=problem, optimizer=optimizer,
                             estimator=Pathwise() if estimator is None else estimator)


@functools.partial(jax.jit, static_argnames=("population",))
def _random_search_update(params, opt_state, key, problem, population):
    needles_key, perturbation_key = jax.random.split(key)
    conditions = sample_conditions(needles_key, problem.scenario, problem.uncertainty, problem.batch)
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    scale = jax.flatten_util.ravel_pytree(smoothing_scale(problem, params))[0].astype(flat.dtype)
    noise = jax.random.normal(perturbation_key, (population, flat.size), flat.dtype)
    # Row 0 is the incumbent: it is re-scored on this step's needles with the
    # candidates (common random numbers), so it is replaced only by a candidate
    # better on the same needles.
    points = jnp.concatenate([flat[None], flat + scale * noise])
    values, aux = jax.vmap(lambda point: jax.vmap(lambda c: needle_objective(unravel(point), c, problem))(
        conditions))(points)
    means = jnp.mean(values, axis=1)
    best = jnp.argmin(jnp.where(jnp.isfinite(means), means, jnp.inf))
    info = {name: jnp.mean(value[0]) for name, value in aux.items()}
    info.update(loss=means[0], value=means[0], grad_norm=jnp.linalg.norm((points[best] - flat) / jnp.where(
        scale > 0, scale, 1.0)), **_gains(params))
    return unravel(points[best]), opt_state, info


def make_random_search_update(problem: TuningProblem, population: int = 8) -> Callable:
    """The derivative-free baseline: an elitist random search, ``update(params, opt_state, key)`` like :func:`make_update`.

    Each step draws ``population`` candidates ``params + s eps`` (``s``:
    :func:`smoothing_scale`, ``eps ~ N(0, I)``) and moves to the best of them
    and the incumbent on the step's needles (the objective of the deployed
    loop; common random numbers). ``(population + 1) batch`` forward
    rollouts per step; ``opt_state`` is unused (pass ``()``). Plugs into
    :func:`optimize` (validation selection) like a gradient method; it is
    what the estimators must beat (``benchmarks/tuning.py``).
    """
    if isinstance(population, bool) or not isinstance(population, int) or population < 1:
        raise ValueError(f"make_random_search_update: `population` must be an int >= 1, got {population!r}.")
    return functools.partial(_random_search_update, problem=problem, population=population)


@functools.partial(jax.jit, static_argnames=("with_metrics", "keep_every"))
def _objective_batch(problem: TuningProblem, path: Path, controller: Any, conditions: dict,
                     with_metrics: bool = False, keep_every: int = 0):
    """Per-needle objective values and aux of the deployed loop; optionally Table I metrics and thinned rows.

    Only what is asked leaves the function: a full batch of trajectories
    (19 arrays of ``B x (N + 1)``) would cost more to write out than the
    rollout itself.
    """
    scenario = problem.scenario
    trajectories = simulate_batch(path, conditions["q0"], controller, kappa=conditions["kappa"],
                                  position_noise=conditions["noise"], devices=problem.devices,
                                  **_run_kwargs(problem, outputs=None if keep_every else _TUNER_OUTPUTS))
    values, aux = jax.vmap(lambda t: _needle_value(problem, path, t, surrogate=False))(trajectories)
    result = {"values": values, "aux": aux}
    if with_metrics:
        result["metrics"] = jax.vmap(lambda t: _metrics.tracking_metrics(
            path, t, target=scenario.target, obstacles=scenario.obstacles, omega_max=scenario.omega_max))(trajectories)
    if keep_every:
        # Thin the rows only: the per-needle fields (status, last state, totals) stay whole.
        result["trajectories"] = dataclasses.replace(trajectories, **{
            name: getattr(trajectories, name)[:, ::keep_every] for name in OUTPUTS
            if getattr(trajectories, name) is not None})
    return result


@dataclasses.dataclass(frozen=True)
class Setup:
    """A concrete candidate: a path and the deployed controller's physical parameters.

    Attributes:
        path: the planned path.
        gains: ``{name: value}`` of the tuned family's parameters (FL: ``k1``
            (1/mm^2), ``k2`` (1/mm)), plain floats.
        label: where it came from (``"untuned"``, ``"step 12"``).
    """

    path: Path
    gains: dict[str, float]
    label: str = ""

    def controller(self, problem: TuningProblem) -> Any:
        """The deployed controller with these parameters (FL: exact law, hard saturation; hard switching)."""
        return problem.tunable.build(problem.scenario, self.gains, surrogate=False)

    def describe(self, problem: TuningProblem) -> str:
        """``"k1 = 100 /mm^2, k2 = 20 /mm"``: the parameters with their units."""
        units = problem.tunable.units()
        return ", ".join(f"{name} = {value:.4g}{' ' + units[name] if units.get(name) else ''}"
                         for name, value in self.gains.items())


def untuned_setup(problem: TuningProblem) -> Setup:
    """The scenario as given: its own path and the controller's untuned parameters (FL: the scenario's gains)."""
    scenario = problem.scenario
    return Setup(scenario.path, {name: io.plain(value) for name, value in problem.tunable.initial(scenario).items()},
                 "untuned")


def params_setup(problem: TuningProblem, params: dict[str, Any], label: str = "") -> Setup:
    """The :class:`Setup` of a parameter pytree."""
    # Shortest decimals (io.plain): the same float32 values, without float64 noise in what is printed and stored.
    gains = {name: io.plain(value) for name, value in problem.tunable.values(params["gains"]).items()}
    return Setup(path_from_params(problem, params), gains, label)


def _follows_reduced_model(plant: Any) -> bool:
    """Whether the plant turns like the paper's reduced model (its reach is :func:`turning_limit`)."""
    while plant is not None and hasattr(plant, "plant"):  # wrappers (TorsionalLag) keep the base's reach
        plant = plant.plant
    return plant is None or isinstance(plant, ReducedBicycle)


def infeasibility(problem: TuningProblem, path: Path, gains: dict[str, float] | None = None) -> str | None:
    """Why ``path`` (and the controller parameters ``gains``) may not be returned, or None when they may.

    A path is feasible when the stiffest plant of the uncertainty
    (``kappa_min``) can follow it (the reduced model's
    :func:`~jneedle.scenarios.turning_limit`; for a 6-DOF plant
    :func:`~jneedle.scenarios.curvature_limit`, path curvature <= ``kappa_min``)
    and the scenario with this path passes :meth:`~jneedle.scenarios.Scenario.check`
    (target on the path, entry and target outside the obstacles, finite
    values). ``gains``, if given, must make a deployed controller that passes
    its own ``check`` and ``check_period(dt)``.
    """
    scenario = problem.scenario
    points = [np.asarray(leaf) for leaf in jax.tree.leaves(path)]
    if not all(np.all(np.isfinite(p)) for p in points):
        return "the path has non-finite values"
    kappa_min = float(kappa_range(scenario, problem.uncertainty)[0])
    if _follows_reduced_model(problem.plant):
        limit = turning_limit(path, scenario.q0, kappa_min)
    else:
        limit = curvature_limit(path, kappa_min)
    if limit is not None:
        return f"out of reach of the stiffest plant (kappa = {kappa_min:.4g} /mm): {limit.message()}"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            dataclasses.replace(scenario, path=path).check()
    except (ScenarioError, ValueError) as error:
        return str(error)
    if gains is not None:
        if not all(math.isfinite(value) for value in gains.values()):
            return f"the controller's parameters are not finite ({gains})"
        controller = problem.tunable.build(scenario, gains, surrogate=False)
        try:
            controller.check()
            if hasattr(controller, "check_period"):
                controller.check_period(scenario.dt)
        except ValueError as error:
            return f"the controller is invalid: {error}"
    return None


def validate(problem: TuningProblem, setup: Setup, conditions: dict[str, Any]) -> dict[str, Any]:
    """The objective of ``setup`` on fixed needles, and its feasibility.

    Returns:
        dict with ``objective`` (mean over the needles; ``inf`` when infeasible
        or not finite), ``feasible`` (bool), ``reason`` (None or why not), the
        mean weighted terms ``w_*``, ``completed`` (fraction of needles with
        status ok or reached end: ran without failing, not yet a success of
        :mod:`jneedle.evaluation`) and ``label``.
    """
    reason = infeasibility(problem, setup.path, setup.gains)
    result = _objective_batch(problem, setup.path, setup.controller(problem), conditions)
    values, aux = result["values"], result["aux"]
    objective = float(jnp.mean(values))
    if reason is None and not math.isfinite(objective):
        reason = "the objective is not finite"
    summary = {name: float(jnp.mean(value)) for name, value in aux.items() if name.startswith("w_")}
    return dict(summary, label=setup.label, objective=objective if reason is None else math.inf,
                raw_objective=objective, feasible=reason is None, reason=reason,
                completed=float(jnp.mean(aux["succeeded"])))


def evaluate(problem: TuningProblem, setup: Setup, key: jax.Array, batch: int, keep_every: int = 0
             ) -> tuple[_evaluation.Outcomes, Trajectory | None]:
    """Per-needle :class:`~jneedle.evaluation.Outcomes` of ``setup`` on ``batch`` needles drawn from ``key``.

    The same ``key`` and ``batch`` give the same needles whatever the setup,
    so setups compare paired (:func:`jneedle.evaluation.compare`). The
    deployed controller (exact law, hard saturation); the per-needle
    objective is included. Every row counts for the metrics (the clearance
    is the exact minimum over the shaft).

    Args:
        keep_every: if > 0, also return the trajectories with every
            ``keep_every``-th row (for plots); else None.
    """
    conditions = sample_conditions(key, problem.scenario, problem.uncertainty, batch)
    result = _objective_batch(problem, setup.path, setup.controller(problem), conditions, with_metrics=True,
                              keep_every=keep_every)
    outcomes = _evaluation.outcomes(result["metrics"], margin=float(problem.weights.margin),
                                    target_radius=float(problem.target_radius), objective=result["values"])
    return outcomes, result.get("trajectories")


def step_key(key: jax.Array, step: int) -> jax.Array:
    """The training key of optimizer step ``step``: ``fold_in(key, step)``.

    A function of the step alone, so a resumed run draws the same batches as
    an uninterrupted one.
    """
    return jax.random.fold_in(key, step)


class NoFeasibleCandidate(ValueError):
    """Every candidate of a run, the untuned scenario included, was infeasible or not finite."""


def selected_setup(problem: TuningProblem, state: TuningState) -> Setup:
    """The setup :func:`optimize` selected: the untuned scenario (``best_step = -1``) or the best iterate.

    Without selection (``state.best_params`` None) the last iterate.

    Raises:
        NoFeasibleCandidate: no candidate was feasible (an out-of-reach
            untuned path that no step repaired): nothing may be returned.
    """
    if state.best_params is None:
        return params_setup(problem, state.params, f"step {state.step} (last, not validated)")
    if not math.isfinite(state.best_objective):
        reasons = sorted({str(record.get("reason")) for record in state.validation if record.get("reason")})
        raise NoFeasibleCandidate(f"no feasible candidate in {len(state.validation)} validations "
                                  f"(the untuned scenario included): {'; '.join(reasons)[:400]}")
    if state.best_step < 0:
        return untuned_setup(problem)
    return params_setup(problem, state.best_params, f"step {state.best_step}")


#: Metrics that describe the gradient estimate, not the parameters: a non-finite
#: gradient only skips its step (``apply_if_finite`` in :func:`make_optimizer`),
#: so these may be NaN or infinite without stopping a run.
GRADIENT_METRICS = frozenset({"grad_norm", "variance", "alpha", "surrogate_value", "skipped_steps"})


class NonFiniteStep(ArithmeticError):
    """A step of :func:`optimize` produced a non-finite loss, metric or parameters.

    Attributes:
        step: the step that failed (1 for the first).
        reason: what was not finite.
        state: the last good :class:`~jneedle.checkpoints.TuningState` (``step - 1`` steps done).
    """

    def __init__(self, step: int, reason: str, state: TuningState):
        super().__init__(f"step {step}: {reason}")
        self.step, self.reason, self.state = step, reason, state


def nonfinite_reason(metrics: dict[str, float], params: dict[str, Any]) -> str | None:
    """Why a step's result may not be kept, or None.

    Not kept: a non-finite ``loss``, a NaN metric other than :data:`GRADIENT_METRICS`
    (an infinite one, such as the clearance without obstacles, is a value), a
    non-finite parameter, or gains (of a :func:`initial_params` pytree) that
    overflow (``exp(log_k)`` infinite or 0).
    """
    loss = metrics.get("loss")
    if loss is not None and not math.isfinite(loss):
        return f"the loss is {'NaN' if math.isnan(loss) else loss}"
    for name, value in metrics.items():
        if name not in GRADIENT_METRICS and math.isnan(value):
            return f"the metric `{name}` is NaN"
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        if not np.all(np.isfinite(np.asarray(leaf))):
            return f"the parameter {jax.tree_util.keystr(path)} is not finite"
    if not (isinstance(params, dict) and "gains" in params):  # optimize runs any pytree; only ours has gains
        return None
    gains = {name: float(value) for name, value in _gains(params).items()}
    if not all(math.isfinite(value) and value > 0 for value in gains.values()):
        return f"the gains overflowed ({', '.join(f'{name} = {value:.4g}' for name, value in gains.items())})"
    return None


def optimize(update: Callable, state: TuningState, *, steps: int, key: jax.Array,
             validate_fn: Callable | None = None, validate_every: int = 1, callback: Callable | None = None,
             validation_callback: Callable | None = None, checkpoint_every: int = 0,
             save: Callable | None = None, should_stop: Callable[[], bool] | None = None) -> TuningState:
    """Runs ``update`` from ``state.step`` to ``steps`` with validation selection; resumable, interruptible.

    Selection: ``validate_fn(params, step) -> dict`` (from :func:`validate`;
    ``objective`` inf when infeasible) scores the parameters after step 0 (the
    start), every ``validate_every`` steps and after the last; the state keeps
    the best (``best_params``, ``best_step``, ``best_objective``), the untuned
    candidate (``best_step = -1``) included when the caller seeded the state
    with it. Ties keep the earlier candidate, so a run where every step is
    worse returns its start.

    Args:
        update: from :func:`make_update`.
        state: a :class:`~jneedle.checkpoints.TuningState` (step 0 for a new run,
            or one loaded from a checkpoint).
        steps: total number of steps of the run.
        key: the run's training key; step ``k`` uses :func:`step_key` ``(key, k)``.
        validate_fn: the validation score; None: no selection (the last iterate).
        validate_every: steps between validations (>= 1).
        callback: ``callback(state, metrics)`` after each step (progress lines).
        validation_callback: ``validation_callback(state, record)`` after each validation.
        checkpoint_every: call ``save(state)`` every this many steps (0: never);
            ``save`` is also called at the end (the last step, or a stop), and on
            ``KeyboardInterrupt`` (then re-raised), so a run can resume where it stopped.
        save: ``save(state)``, e.g. :func:`~jneedle.checkpoints.save_checkpoint` bound to a file.
        should_stop: ``should_stop() -> bool``, asked between steps (after a
            step, its validation and its checkpoint): True ends the run early,
            after saving; the state returned then has ``step < steps``. A
            signal handler that sets a flag makes a run interruptible without
            raising inside XLA.

    Returns:
        The final state; ``history`` has one dict of floats per step,
        ``validation`` one record per validation.

    Raises:
        NonFiniteStep: a step's loss, metrics or parameters were not finite
            (:func:`nonfinite_reason`); the last good state is saved first (the
            bad one never is) and carried by the exception.
    """
    if not (isinstance(validate_every, int) and validate_every >= 1):
        raise ValueError(f"optimize: `validate_every` must be an int >= 1, got {validate_every!r}.")
    saved = [None]

    def checkpoint(state: TuningState) -> None:
        if save is not None and state is not saved[0]:
            save(state)
            saved[0] = state

    def validated(state: TuningState) -> TuningState:
        if validate_fn is None or any(record["step"] == state.step for record in state.validation):
            return state
        record = dict(validate_fn(state.params, state.step), step=state.step)
        improved = record["objective"] < state.best_objective
        state = dataclasses.replace(
            state, validation=state.validation + (record,),
            best_params=state.params if improved else state.best_params,
            best_step=state.step if improved else state.best_step,
            best_objective=record["objective"] if improved else state.best_objective)
        if validation_callback is not None:
            validation_callback(state, record)
        return state

    try:
        # Idempotent: a run resumed from a checkpoint saved between a step and
        # its validation validates it now, as the uninterrupted run did.
        if state.step == 0 or state.step % validate_every == 0 or state.step == steps:
            state = validated(state)
        while state.step < steps and not (should_stop is not None and should_stop()):
            params, opt_state, metrics = update(state.params, state.opt_state, step_key(key, state.step))
            metrics = {name: float(value) for name, value in metrics.items()}
            reason = nonfinite_reason(metrics, params)
            if reason is not None:
                checkpoint(state)
                raise NonFiniteStep(state.step + 1, reason, state)
            state = dataclasses.replace(state, step=state.step + 1, params=params, opt_state=opt_state,
                                        history=state.history + (metrics,))
            if callback is not None:
                callback(state, metrics)
            if state.step % validate_every == 0 or state.step == steps:
                state = validated(state)
            if checkpoint_every and state.step % checkpoint_every == 0 and state.step < steps:
                checkpoint(state)
    except KeyboardInterrupt:
        checkpoint(state)
        raise
    checkpoint(state)
    return state


def initial_state(problem: TuningProblem, params: dict[str, Any], opt_state: Any,
                  validation_needles: dict[str, Any]) -> TuningState:
    """A fresh run's :class:`~jneedle.checkpoints.TuningState`, the untuned scenario validated as candidate ``-1``."""
    record = dict(validate(problem, untuned_setup(problem), validation_needles), step=-1)
    return TuningState(step=0, params=params, opt_state=opt_state, best_params=params, best_step=-1,
                       best_objective=record["objective"], validation=(record,))


def validation_fn(problem: TuningProblem, validation_needles: dict[str, Any]) -> Callable:
    """``validate_fn(params, step)`` for :func:`optimize`: :func:`validate` of the parameters on fixed needles."""
    def validate_fn(params, step):
        return validate(problem, params_setup(problem, params, f"step {step}"), validation_needles)

    return validate_fn


def held_out_test(problem: TuningProblem, state: TuningState, key: jax.Array, batch: int,
                  keep_every: int = 0, progress: Callable[[str, float], None] | None = None) -> dict[str, Any]:
    """The untuned scenario and the selected setup on the same ``batch`` test needles, compared paired.

    ``progress(label, seconds)``, if given, is called after each setup's batch.

    Returns:
        dict with ``untuned`` and ``tuned`` (:class:`~jneedle.evaluation.Outcomes`),
        their ``summary`` dicts, ``comparison`` (:func:`jneedle.evaluation.compare`
        of tuned against untuned), ``selected`` (the :class:`Setup`) and, with
        ``keep_every``, the thinned ``trajectories`` of both.
    """
    untuned, selected = untuned_setup(problem), selected_setup(problem, state)
    results = []
    for setup in (untuned, selected):
        started = time.perf_counter()
        results.append(evaluate(problem, setup, key, batch, keep_every))
        if progress is not None:
            progress(setup.label, time.perf_counter() - started)
    (before, before_trajectories), (after, after_trajectories) = results
    return {"untuned": before, "tuned": after, "selected": selected,
            "summary": {"untuned": _evaluation.summarize(before), "tuned": _evaluation.summarize(after)},
            "comparison": _evaluation.compare(before, after),
            "trajectories": {"untuned": before_trajectories, "tuned": after_trajectories}}
