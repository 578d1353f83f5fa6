r"""Honest evaluation of a tuned setup: per-needle outcomes, paired bootstrap intervals, verdicts.

A needle **succeeds** when it

* **reached** the target region: status ``reached_end`` (it got to the target
  depth) and a final tip within ``target_radius`` (default 0.5 mm) of the target;
* did not **collide**: exact clearance (the minimum over every saved row of
  the shaft, i.e. the tip's past positions, and every obstacle of the signed
  surface distance) ``> 0``;
* did not **violate the margin**: exact clearance ``>= margin``.

Each is reported on its own (:class:`Outcomes`), so that a collision can never
hide behind a reached target.

Before/after comparisons are **paired**: both setups run on the same needles
(common random numbers: the same plants, starts and noise), and the interval
is a percentile bootstrap of the mean per-needle difference (Efron and
Tibshirani, *An Introduction to the Bootstrap*, 1993, ch. 13), resampling
needles. :func:`verdict` reads it: "improved" when the whole interval lies on
the better side of 0, "worse" when it lies on the worse side, else "no
significant change". Setup code (NumPy), not traced.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import numpy as np

from jneedle import metrics as _metrics
from jneedle.closed_loop import Status, Trajectory
from jneedle.paths import Path

__all__ = ["BETTER", "Outcomes", "batch_outcomes", "compare", "outcomes", "paired_bootstrap", "summarize",
           "verdict"]

#: For each per-needle metric, whether "lower" or "higher" values are better.
BETTER = {"objective": "lower", "target_error": "lower", "rmse": "lower", "success": "higher", "reached": "higher",
          "collided": "lower", "margin_violated": "lower"}


@dataclasses.dataclass(frozen=True)
class Outcomes:
    """Per-needle results of one setup on a batch (each ``(B,)`` NumPy array; mm unless said).

    Attributes:
        target_error: final tip to target distance.
        rmse: RMSE of the closest-point distance to the path.
        clearance: exact minimum signed distance to the obstacle surfaces (inf without obstacles).
        max_abs_e_y, max_abs_e_z: Table I lateral errors.
        saturated_fraction: fraction of control periods at the rotation limit.
        status: :class:`~jneedle.closed_loop.Status` codes (int).
        reached: reached the target depth within ``target_radius`` of the target (float 0/1).
        collided: clearance ``<= 0`` (float 0/1).
        margin_violated: clearance ``< margin`` (float 0/1).
        success: reached, not collided, margin respected (float 0/1).
        objective: the per-needle tuning objective, when given (else None).
    """

    target_error: np.ndarray
    rmse: np.ndarray
    clearance: np.ndarray
    max_abs_e_y: np.ndarray
    max_abs_e_z: np.ndarray
    saturated_fraction: np.ndarray
    status: np.ndarray
    reached: np.ndarray
    collided: np.ndarray
    margin_violated: np.ndarray
    success: np.ndarray
    objective: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.status)


def outcomes(summary: _metrics.TrackingMetrics, *, margin: float, target_radius: float = 0.5,
             objective: Any = None) -> Outcomes:
    """:class:`Outcomes` of a batch from its per-needle metrics.

    Args:
        summary: batched :class:`~jneedle.metrics.TrackingMetrics` (each field ``(B,)``), e.g.
            ``jax.vmap(lambda t: tracking_metrics(path, t, target=..., obstacles=...))(trajectories)``.
        margin: required clearance (mm).
        target_radius: radius of the target region (mm).
        objective: optional ``(B,)`` per-needle objective values.
    """
    if not target_radius > 0:
        raise ValueError(f"outcomes: `target_radius` must be > 0 (mm), got {target_radius!r}.")
    values = {name: np.asarray(getattr(summary, name), dtype=float)
              for name in ("target_error", "rmse", "clearance", "max_abs_e_y", "max_abs_e_z", "saturated_fraction")}
    status = np.asarray(summary.status, dtype=int)
    # NaN compares False: a non-finite needle neither reaches nor clears.
    reached = (status == Status.reached_end) & (values["target_error"] <= target_radius)
    collided = ~(values["clearance"] > 0)
    violated = ~(values["clearance"] >= margin)
    success = reached & ~collided & ~violated
    return Outcomes(**values, status=status, reached=reached.astype(float), collided=collided.astype(float),
                    margin_violated=violated.astype(float), success=success.astype(float),
                    objective=None if objective is None else np.asarray(objective, dtype=float))


def batch_outcomes(path: Path, trajectories: Trajectory, *, target: Any, obstacles: Sequence[Any],
                   omega_max: float, margin: float, target_radius: float = 0.5, objective: Any = None) -> Outcomes:
    """:func:`outcomes` of a batch of trajectories (leading axis B) along ``path``."""
    summary = jax.vmap(lambda t: _metrics.tracking_metrics(path, t, target=target, obstacles=tuple(obstacles),
                                                           omega_max=omega_max))(trajectories)
    return outcomes(summary, margin=margin, target_radius=target_radius, objective=objective)


def summarize(result: Outcomes) -> dict[str, Any]:
    """Batch summary of :class:`Outcomes`: means, worst cases, rates and status counts (plain floats)."""
    summary: dict[str, Any] = {"needles": len(result)}
    for name in ("target_error", "rmse", "max_abs_e_y", "max_abs_e_z", "saturated_fraction"):
        summary[f"{name}_mean"] = float(np.mean(getattr(result, name)))
    summary["target_error_median"] = float(np.median(result.target_error))
    summary["target_error_worst"] = float(np.max(result.target_error))
    summary["rmse_worst"] = float(np.max(result.rmse))
    summary["clearance_min"] = float(np.min(result.clearance))
    summary["clearance_mean"] = float(np.mean(result.clearance))
    for name in ("success", "reached", "collided", "margin_violated"):
        summary[f"{name}_rate"] = float(np.mean(getattr(result, name)))
    if result.objective is not None:
        summary["objective_mean"] = float(np.mean(result.objective))
    summary["statuses"] = {status.name: int(np.sum(result.status == status)) for status in Status
                           if np.any(result.status == status)}
    return summary


def paired_bootstrap(before: Any, after: Any, *, level: float = 0.95, num_resamples: int = 4000,
                     seed: int = 0) -> dict[str, float]:
    """Percentile bootstrap interval of ``mean(after - before)`` over paired samples.

    Args:
        before, after: ``(B,)`` per-needle values of two setups on the same needles.
        level: confidence level of the interval.
        num_resamples: bootstrap resamples (of needles, with replacement).
        seed: NumPy seed of the resampling (the interval is reproducible).

    Returns:
        ``before``, ``after`` (means), ``difference`` (mean of after - before),
        ``low`` and ``high`` (the interval), ``level``.

    Raises:
        ValueError: shapes that differ, fewer than 2 samples, non-finite values or a bad level.
    """
    before, after = np.asarray(before, dtype=float), np.asarray(after, dtype=float)
    if before.shape != after.shape or before.ndim != 1 or before.size < 2:
        raise ValueError(f"paired_bootstrap: `before` and `after` must be (B,) with B >= 2 and the same shape, got "
                         f"{before.shape} and {after.shape}.")
    if not (np.all(np.isfinite(before)) and np.all(np.isfinite(after))):
        raise ValueError("paired_bootstrap: every value must be finite (a non-finite needle is a failure: "
                         "compare its success indicator instead).")
    if not 0 < level < 1:
        raise ValueError(f"paired_bootstrap: `level` must be in (0, 1), got {level!r}.")
    differences = after - before
    rng = np.random.default_rng(seed)
    indices = rng.integers(0, differences.size, size=(num_resamples, differences.size))
    means = differences[indices].mean(axis=1)
    low, high = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return {"before": float(before.mean()), "after": float(after.mean()), "difference": float(differences.mean()),
            "low": float(low), "high": float(high), "level": level}


def verdict(interval: dict[str, float], better: str) -> str:
    """"improved", "worse" or "no significant change" from a :func:`paired_bootstrap` interval.

    Args:
        interval: the paired interval of ``after - before``.
        better: ``"lower"`` or ``"higher"`` (which direction is an improvement).
    """
    if better not in ("lower", "higher"):
        raise ValueError(f"verdict: `better` must be 'lower' or 'higher', got {better!r}.")
    sign = 1.0 if better == "higher" else -1.0
    low, high = sorted((sign * interval["low"], sign * interval["high"]))
    if low > 0:
        return "improved"
    if high < 0:
        return "worse"
    return "no significant change"


def compare(before: Outcomes, after: Outcomes, *, level: float = 0.95, seed: int = 0) -> dict[str, dict]:
    """Paired intervals and verdicts of ``after`` against ``before``, for every metric of :data:`BETTER`.

    Non-finite values (a needle that went NaN) enter the rates only: such a
    needle counts as failed; the means of target error, RMSE and objective
    are then compared on the needles finite in both setups (their count is
    given), and a setup with more non-finite needles than the other is
    "worse" on that metric whatever the finite ones say.
    """
    if len(before) != len(after):
        raise ValueError(f"compare: the setups ran {len(before)} and {len(after)} needles; pair them on the same "
                         f"needles.")
    result = {}
    for name, better in BETTER.items():
        a, b = getattr(before, name), getattr(after, name)
        if a is None or b is None:
            continue
        finite = np.isfinite(a) & np.isfinite(b)
        lost, recovered = int(np.sum(np.isfinite(a) & ~np.isfinite(b))), int(np.sum(~np.isfinite(a) & np.isfinite(b)))
        if finite.sum() < 2:
            continue
        interval = paired_bootstrap(a[finite], b[finite], level=level, seed=seed)
        judged = "worse" if lost > recovered else verdict(interval, better)
        result[name] = dict(interval, better=better, needles=int(finite.sum()), nonfinite_after=lost,
                            nonfinite_before=recovered, verdict=judged)
    return result
