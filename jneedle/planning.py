r"""Seeded generator of feasible path-planning problems for the tuner.

Each problem (:func:`planning_problem`) is a :class:`~jneedle.scenarios.Scenario`
whose path is the planning start of :func:`jneedle.tuning.straight_bezier` (entry
along the needle's heading, then straight to the target), with 1 to 3 spheres
whose surfaces lie within 1 mm of that straight path (some cut it), so the
start collides or violates the margin, and a **known feasible detour**: a
Bezier with the same entry, entry tangent and target, within reach of the
stiffest plant (``(1 - reach_margin) kappa_min``, the tuner's own reach
constraint, :func:`jneedle.objectives.reach_penalty`), that clears every sphere
by at least 3 mm. So every problem has a solution the tuner can find, and a
tuner that fails one has failed, not the problem.

Construction (all draws from ``numpy.random.default_rng(seed)``):

* needle: ``theta0 = 0.3`` rad, ``phi0 = 0``, ``kappa = 0.002`` /mm,
  ``kappa_hat = 1.1 kappa``, gains (25, 10), the paper's ``v``, ``dt``,
  ``omega_max``;
* target at depth 80 mm, at an angle ``gamma`` in [0.1, 0.22] rad from the
  entry, in a direction ``psi`` in [-60, 60] deg about the needle's heading plane;
* detour: the straight Bezier's free control points ``k = 2 .. n - 1`` moved
  by ``A sin(pi (k - 1) / (n - 1))`` (A in [5, 8] mm) along a random unit
  vector normal to the straight line;
* spheres: radius in [1.5, 3] mm, centred at depths 30 % to 75 % of the way
  on the side of the line away from the detour, surface -0.5 to 1 mm from the
  line.

Draws that break a condition (reach, 3 mm from the detour, obstacles apart,
entry and target outside) are redrawn, up to a bound; the seed fixes the
outcome.

**Problems within a real needle's reach** (``reach="6dof"``): the detours
above bend 6 to 15 times more than a bevel-tip needle can (the reduced model's
rotation swings its heading, docs/plants.md), so on the 6-DOF
:class:`~jneedle.plants.Unicycle` no controller can follow them. With
``reach="6dof"`` the detour's curvature is at most ``(1 - reach_margin)
kappa_min`` everywhere (:func:`~jneedle.scenarios.curvature_limit`), which a
gentle bend needs room for: depth 200 mm, entry 0.05 rad off the insertion
axis (``theta0``; FL is singular at 0), the target within 0.03 rad of the entry
heading in any direction, detour
amplitude in [3.5, 5] mm, spheres centred 35 % to 65 % of the way with their
surface within 0.5 mm of the straight line; the same 3 mm detour clearance.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from jneedle.obstacles import Sphere
from jneedle.paths import Bezier
from jneedle.scenarios import (KAPPA, KAPPA_ERROR, OMEGA_MAX, PERIOD, SPEED, Scenario, curvature_limit,
                                required_steps, turning_limit)
from jneedle.tuning import straight_control_points

__all__ = ["DETOUR_CLEARANCE", "REACHES", "PlanningProblem", "planning_problem"]

#: The known detour clears every obstacle surface by at least this (mm).
DETOUR_CLEARANCE = 3.0
_DEGREE = 5
_REACH_MARGIN = 0.1  # the tuner's default LossWeights.reach_margin
_KAPPA_SPREAD = 0.1  # the tuner's default Uncertainty.kappa_spread


@dataclasses.dataclass(frozen=True)
class _Design:
    """The ranges a problem is drawn from (module docstring): one per ``reach``."""

    depth: float  # mm
    theta0: float  # rad
    gamma: tuple[float, float]  # the target's angle from the entry axis (rad)
    psi: tuple[float, float]  # its direction about the axis (rad)
    amplitude: tuple[float, float]  # the detour's bump (mm)
    fraction: tuple[float, float]  # where the spheres sit along the line
    gap: tuple[float, float]  # their surface's distance from the line (mm)
    name: str


_DESIGNS = {
    "reduced": _Design(80.0, 0.3, (0.1, 0.22), (-math.pi / 3, math.pi / 3), (5.0, 8.0), (0.3, 0.75), (-0.5, 1.0),
                       "planning-{seed}"),
    "6dof": _Design(200.0, 0.05, (0.0, 0.03), (-math.pi, math.pi), (3.5, 5.0), (0.35, 0.65), (-0.5, 0.5),
                    "planning-6dof-{seed}"),
}
#: The ``reach`` choices of :func:`planning_problem`.
REACHES = tuple(_DESIGNS)


@dataclasses.dataclass(frozen=True)
class PlanningProblem:
    """A generated planning problem.

    Attributes:
        scenario: the scenario; its path is the straight planning start.
        detour: a feasible :class:`~jneedle.paths.Bezier` (same entry, tangent, target).
        seed: the seed that made it.
    """

    scenario: Scenario
    detour: Bezier
    seed: int


def _clearance(points: np.ndarray, centre: np.ndarray, radius: float) -> float:
    return float(np.min(np.linalg.norm(points - centre, axis=1)) - radius)


def _unit_normal(rng: np.random.Generator, direction: np.ndarray) -> np.ndarray:
    vector = rng.normal(size=3)
    vector -= vector @ direction * direction
    return vector / np.linalg.norm(vector)


def planning_problem(seed: int, max_draws: int = 200, reach: str = "reduced") -> PlanningProblem:
    """The planning problem of ``seed`` (see the module docstring).

    Args:
        seed: any int >= 0; the same seed gives the same problem.
        max_draws: redraws allowed before giving up.
        reach: ``"reduced"`` (the detour within the reduced model's reach,
            :func:`~jneedle.scenarios.turning_limit`; the scenario is named
            ``planning-SEED``) or ``"6dof"`` (within a real needle's, path
            curvature, :func:`~jneedle.scenarios.curvature_limit`; ``planning-6dof-SEED``).

    Raises:
        ValueError: a bad seed or reach, or no valid problem within ``max_draws`` (not seen for seeds 0-99).
    """
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"planning_problem: `seed` must be an int >= 0, got {seed!r}.")
    if reach not in _DESIGNS:
        raise ValueError(f"planning_problem: `reach` must be one of {REACHES}, got {reach!r}.")
    design = _DESIGNS[reach]
    rng = np.random.default_rng(seed)
    dtype = jnp.result_type(float)
    q0 = np.array([0.0, 0.0, 0.0, 0.0, design.theta0])
    kappa_min = KAPPA * (1 - _KAPPA_SPREAD) * (1 - _REACH_MARGIN)
    for _ in range(max_draws):
        gamma, psi = rng.uniform(*design.gamma), rng.uniform(*design.psi)
        if reach == "reduced":  # gamma from the insertion axis
            target = design.depth * np.array([1.0, math.tan(gamma) * math.cos(psi), math.tan(gamma) * math.sin(psi)])
        else:  # gamma from the entry heading (a real needle cannot turn sharply at the entry)
            heading = np.array([math.cos(design.theta0), math.sin(design.theta0), 0.0])
            normal = np.array([-math.sin(design.theta0), math.cos(design.theta0), 0.0])
            aim = math.cos(gamma) * heading + math.sin(gamma) * (math.cos(psi) * normal
                                                                 + math.sin(psi) * np.array([0.0, 0.0, 1.0]))
            target = design.depth / aim[0] * aim
        straight = straight_control_points(q0, target, _DEGREE)
        second = straight[1]
        line = (target - second) / np.linalg.norm(target - second)
        away = _unit_normal(rng, line)
        amplitude = rng.uniform(*design.amplitude)
        detour = straight.copy()
        for k in range(2, _DEGREE):
            detour[k] += amplitude * math.sin(math.pi * (k - 1) / (_DEGREE - 1)) * away
        detour_path = Bezier(jnp.asarray(detour, dtype))
        limit = (turning_limit(detour_path, q0, kappa_min) if reach == "reduced" else
                 curvature_limit(detour_path, kappa_min))
        if limit is not None:
            continue
        straight_samples = np.asarray(Bezier(jnp.asarray(straight, dtype)).sample(2001))
        detour_samples = np.asarray(detour_path.sample(2001))
        spheres = []
        for _ in range(int(rng.integers(1, 4))):
            for _ in range(max_draws):
                fraction = rng.uniform(*design.fraction)
                on_line = straight_samples[int(fraction * (len(straight_samples) - 1))]
                radius = rng.uniform(1.5, 3.0)
                side = _unit_normal(rng, line)
                if side @ away > 0:  # the obstacle sits on the side away from the detour
                    side = -side
                centre = on_line + (radius + rng.uniform(*design.gap)) * side
                gap = _clearance(straight_samples, centre, radius)
                if not (gap <= 1.0 and _clearance(detour_samples, centre, radius) >= DETOUR_CLEARANCE):
                    continue
                if np.linalg.norm(centre) <= radius + 1.0 or np.linalg.norm(centre - target) <= radius + 1.0:
                    continue
                if any(np.linalg.norm(centre - np.asarray(s.center)) < radius + float(s.radius) + 1.0
                       for s in spheres):
                    continue
                spheres.append(Sphere(center=jnp.asarray(centre, dtype), radius=float(radius)))
                break
        if not spheres:
            continue
        scenario = Scenario(name=design.name.format(seed=seed), path=Bezier(jnp.asarray(straight, dtype)),
                            q0=jnp.asarray(q0, dtype), kappa=KAPPA, kappa_hat=(1 + KAPPA_ERROR) * KAPPA, v=SPEED,
                            dt=PERIOD, omega_max=OMEGA_MAX, k1=25.0, k2=10.0, target=jnp.asarray(target, dtype),
                            target_depth=design.depth, obstacles=tuple(spheres),
                            num_steps=required_steps(design.theta0, design.depth))
        return PlanningProblem(scenario=scenario.check(), detour=detour_path, seed=seed)
    raise ValueError(f"planning_problem: no valid problem for seed {seed} in {max_draws} draws.")
