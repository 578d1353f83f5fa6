r"""The paper's three simulated scenarios (sec. V, Table I), made precise.

Common settings (docs/equations.md sec. 10): plant curvature ``kappa = 0.002`` /mm
(an 18G brachytherapy needle), controller estimate ``kappa_hat = 1.1 kappa``
(the paper's "10% error"), ``omega_max = 10`` rad/s, entry at the origin,
insertion along +x, ``phi0 = 0``. Choices the paper leaves open, ours:
``v = 1`` mm/s, ``dt = 0.01`` s, ``theta0`` per scenario (``theta = 0`` is
singular, eq. 17), the paths' exact placement, and the gains.

1. ``straight_line``: :class:`~jneedle.paths.Line` along +x to depth 140 mm,
   curvature exactly 0 (not the paper's 1e-4 hack); ``theta0 = 0.05`` rad.
2. ``obstacle``: a sphere of diameter 10 mm centred at (70, 0, 0) on the
   straight line to the target (140, 0, 0); desired path the planar arc of
   radius 130 mm in the x-y plane through the entry and the target, bulging
   to +y (sagitta 20.5 mm, initial tangent at ``asin(70/130) = 0.5686`` rad);
   ``theta0 = 0.5686`` rad (aligned with the arc). The arc's tangent angle
   falls from +0.569 to -0.569 rad while the needle's angle to the x axis
   grows (``sin(theta) - kappa x`` is constant): the second half is followed
   only on average, by spinning.
3. ``helix``: 3D curve of constant radius of curvature 600 mm, a right-handed
   helix with axis parallel to +x through the origin, tangent at
   ``alpha = 0.1`` rad to the axis (helix radius ``sin^2(alpha)/c`` = 6.0 mm,
   torsion ``c cot(alpha)`` = 0.0166 /mm), to depth 140 mm; ``theta0 = 0.1`` rad.

The number of steps covers the insertion length needed to reach the target
depth, from the invariant: ``L = (asin(sin(theta0) + kappa x) - theta0) / kappa``,
plus 10 %; trajectories stop at the path end.

Each scenario starts exactly on its path, where ``a11 = a12 = 0`` and the
closed loop is chaotic (docs/equations.md sec. 10): report Table I figures as the median
over a small ensemble of starts perturbed by ~1e-10 (:func:`perturbed_starts`).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jneedle import _validate
from jneedle._pytree import pytree_dataclass, static_field
from jneedle.control import FLController
from jneedle.obstacles import Sphere
from jneedle.paths import Arc, Helix, Line, Path
from jneedle.closed_loop import Trajectory, simulate, simulate_batch
from jneedle.frenet import project

__all__ = ["PAPER_TABLE_I", "SECOND_OBSTACLE", "Scenario", "ScenarioError", "TARGET_TOLERANCE", "TurningLimit",
           "helix", "obstacle", "paper_scenarios", "perturbed_starts", "required_steps", "straight_line",
           "tuning_scenarios", "turning_limit", "two_obstacles"]

#: Paper's Table I (mm): max |e_y|, max |e_z|, RMSE.
PAPER_TABLE_I = {
    "straight_line": (0.1, 0.076, 0.081),
    "obstacle": (0.18, 0.108, 0.12),
    "helix": (0.11, 0.095, 0.091),
}

KAPPA = 0.002  # 1/mm, the plant's curvature
KAPPA_ERROR = 0.10  # the controller believes 10 % more
OMEGA_MAX = 10.0  # rad/s
SPEED = 1.0  # mm/s
PERIOD = 0.01  # s
DEPTH = 140.0  # mm

# Gains (k1 1/mm^2, k2 1/mm): z2'' + k2 z2' + k1 z2 = 0 in s, critically damped
# (k1 = k2^2 / 4). Chosen by a sweep over (k1, k2) on 8-member perturbed-start
# ensembles (float64): on the line the RMSE is ~0.021 mm for any gains (the
# radius v sin(theta) / omega_max of the spinning tip's precession circle); on
# the helix (25, 10) beats stiffer gains (0.044 vs 0.045-0.046 mm); on the
# arc stiffer is better (RMSE 0.110, 0.101, 0.098 mm for k2 = 10, 20, 40) at
# the price of more time at saturation (31, 50, 74 %): (100, 20) is the middle.
DEFAULT_GAINS = {"straight_line": (25.0, 10.0), "obstacle": (100.0, 20.0), "helix": (25.0, 10.0)}


@pytree_dataclass
class Scenario:
    """A needle-steering scenario: path, start, plant, controller defaults and targets.

    Attributes:
        name: identifier (static).
        path: the desired :class:`~jneedle.paths.Path`.
        q0: ``(5,)`` initial state (mm, rad).
        kappa: plant curvature (1/mm).
        kappa_hat: the controller's curvature estimate (1/mm).
        v: insertion speed (mm/s).
        dt: control period (s).
        omega_max: rotation limit (rad/s).
        k1: default gain (1/mm^2).
        k2: default gain (1/mm).
        target: ``(3,)`` target point (mm).
        target_depth: the insertion stops at this depth x (mm).
        obstacles: tuple of obstacles.
        num_steps: number of control periods (static).
    """

    name: str = static_field()
    path: Path
    q0: Any
    kappa: Any
    kappa_hat: Any
    v: Any
    dt: Any
    omega_max: Any
    k1: Any
    k2: Any
    target: Any
    target_depth: Any
    obstacles: tuple = ()
    num_steps: int = static_field(default=1)

    def check(self) -> "Scenario":
        """Checks the values and how they fit together; returns ``self``.

        Besides each field's range: ``sin(theta0) != 0``, the path passes within
        :data:`TARGET_TOLERANCE` of the target, the target depth is
        beyond the entry and reachable (``sin(theta) - kappa x`` is constant and
        ``sin(theta) <= 1``), no obstacle contains the entry point or the target.
        A path that turns beyond what the needle can follow (:func:`turning_limit`)
        gets a ``UserWarning`` saying where: it may be what a tuner is asked to fix.
        Only concrete values are checked (nothing under ``jit``).

        Raises:
            ScenarioError: a ``ValueError`` naming the field, the value and what is allowed.
        """
        leaves = jax.tree.leaves(self)
        if not all(_validate.is_concrete(leaf) for leaf in leaves):
            return self
        owner = f"Scenario {self.name!r}"
        try:
            self.path.check()
        except ValueError as error:
            raise ScenarioError("path", str(error)) from None
        q0 = np.asarray(self.q0, dtype=float)
        if q0.shape != (5,) or not np.all(np.isfinite(q0)):
            raise ScenarioError("q0", f"must be 5 finite numbers (x, y, z mm; phi, theta rad), got {q0.tolist()}")
        if abs(math.sin(q0[4])) < 1e-12:
            raise ScenarioError("q0[4]", f"theta0 = {q0[4]:g} has sin(theta0) = 0, where the FL law is singular; "
                                          "use a small positive value such as 0.05 rad")
        for name in ("kappa", "kappa_hat", "v", "dt", "omega_max", "k1", "k2"):
            try:
                _validate.check_positive(name, getattr(self, name), owner)
            except ValueError:
                raise ScenarioError(name, f"must be finite and > 0, got {_validate.short(getattr(self, name))}") \
                    from None
        target = np.asarray(self.target, dtype=float)
        if target.shape != (3,) or not np.all(np.isfinite(target)):
            raise ScenarioError("target", f"must be 3 finite numbers (mm), got {target.tolist()}")
        target_depth = float(self.target_depth)
        entry = np.asarray(self.path.point(self.path.domain[0]), dtype=float)
        if not target_depth > entry[0]:
            raise ScenarioError("target_depth", f"must be beyond the entry depth x = {entry[0]:g} mm, "
                                                f"got {target_depth:g}")
        for index, obstacle in enumerate(self.obstacles):
            try:
                obstacle.check()
            except ValueError as error:
                raise ScenarioError(f"obstacles[{index}]", str(error)) from None
            for what, point in (("entry point", entry), ("target", target)):
                distance = float(obstacle.signed_distance(point))
                if distance <= 0:
                    raise ScenarioError(f"obstacles[{index}]", f"contains the {what} {np.round(point, 6).tolist()} "
                                                               f"(signed distance {distance:.6g} mm)")
        closest = np.asarray(_closest_point(self.path, jnp.asarray(target, jnp.asarray(self.q0).dtype)))
        miss = float(np.linalg.norm(closest - target))
        if miss > TARGET_TOLERANCE:
            raise ScenarioError("target", f"{np.round(target, 6).tolist()} is {miss:.4g} mm from the path (closest "
                                          f"point {np.round(closest, 3).tolist()}); the path must reach the target "
                                          f"(within {TARGET_TOLERANCE:g} mm)")
        try:
            if math.isfinite(target_depth):
                required_steps(abs(q0[4]), target_depth - q0[0], float(self.kappa))
        except ValueError:
            raise ScenarioError("target_depth", f"{target_depth:g} mm is beyond what the needle reaches from "
                                                f"theta0 = {q0[4]:g} rad (sin(theta) - kappa x is constant and "
                                                f"sin(theta) <= 1)") from None
        limit = turning_limit(self.path, q0, float(self.kappa))
        if limit is not None:
            warnings.warn(f"{owner}: {limit.message()}", UserWarning, stacklevel=2)
        return self

    def controller(self, **overrides: Any) -> FLController:
        """The scenario's :class:`~jneedle.control.FLController`; keywords override fields."""
        fields = dict(k1=self.k1, k2=self.k2, kappa_hat=self.kappa_hat, omega_max=self.omega_max)
        fields.update(overrides)
        return FLController(**fields)

    def run(self, controller: FLController | None = None, q0: Any = None, kappa: Any = None,
            **kwargs: Any) -> Trajectory:
        """Simulates the scenario after :meth:`check`: one needle, or a batch.

        Args:
            controller: default :meth:`controller` (the scenario's gains).
            q0: ``(5,)`` or ``(B, 5)`` starts; default the scenario's.
            kappa: the plant's curvature (1/mm), a scalar or ``(B,)`` (one per
                needle); default the scenario's.
            **kwargs: passed on to :func:`~jneedle.simulate` / :func:`~jneedle.simulate_batch`
                (``num_steps``, ``save_every``, ``position_noise``, ...).

        Returns:
            A :class:`~jneedle.closed_loop.Trajectory`, batched (leading axis B)
            when ``q0`` or ``kappa`` has a batch axis (an unbatched one is shared).
        """
        self.check()
        controller = self.controller() if controller is None else controller
        q0 = jnp.asarray(self.q0 if q0 is None else q0)
        kappa = self.kappa if kappa is None else kappa
        batch = jnp.shape(q0)[0] if jnp.ndim(q0) == 2 else jnp.shape(kappa)[0] if jnp.ndim(kappa) == 1 else None
        options = dict(num_steps=self.num_steps, v=self.v, dt=self.dt, target_depth=self.target_depth)
        options.update(kwargs)
        if batch is None:
            return simulate(self.path, q0, controller, kappa=kappa, **options)
        if jnp.ndim(q0) == 1:
            q0 = jnp.tile(q0, (batch, 1))
        return simulate_batch(self.path, q0, controller, kappa=kappa, **options)


#: A target farther than this (mm) from the path is refused by :meth:`Scenario.check`.
TARGET_TOLERANCE = 1.0


class ScenarioError(ValueError):
    """An invalid :class:`Scenario`; ``field`` names the field, ``reason`` says why."""

    def __init__(self, field: str, reason: str):
        self.field, self.reason = field, reason
        super().__init__(f"Scenario: `{field}`: {reason}")


@dataclasses.dataclass(frozen=True)
class TurningLimit:
    """Where a path turns beyond what the needle can follow (see :func:`turning_limit`).

    Attributes:
        u: path parameter of the first such point.
        depth: its depth x (mm).
        path_angle: angle between the path tangent and the x axis there (rad).
        needle_angle: the needle's angle to the x axis at that depth (rad).
    """

    u: float
    depth: float
    path_angle: float
    needle_angle: float

    def message(self) -> str:
        return (f"the path cannot be followed from depth x = {self.depth:.4g} mm (u = {self.u:.4g}): its tangent "
                f"makes {self.path_angle:.4g} rad with the x axis, more than the needle's {self.needle_angle:.4g} "
                f"rad there (sin(theta) - kappa x is constant along every trajectory, docs/equations.md sec. 2; "
                f"rotation only spins the heading about the x axis), so the tracking error will grow there")


@jax.jit
def _closest_point(path: Path, point: jax.Array) -> jax.Array:
    """``(3,)`` the point of ``path`` closest to ``point`` (mm), as one compiled program per path type."""
    return path.point(project(path, point))


@jax.jit
def _path_samples(path: Path, u: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Depth x, the unit tangent ``(n, 3)`` and the curvature at parameters ``u``: both reach checks' samples."""
    geometry = jax.vmap(path.geometry)(u)
    return geometry.point[:, 0], geometry.tangent, geometry.curvature


def turning_limit(path: Path, q0: Any, kappa: float, num_samples: int = 513,
                  tolerance: float = 1e-6) -> TurningLimit | None:
    """The first point where ``path`` turns beyond the reduced model's reach, or None.

    Along every trajectory ``sin(theta) - kappa x`` is constant (docs/equations.md sec. 2):
    at depth ``x`` the needle's angle to the x axis is ``theta(x) = asin(sin
    theta0 + kappa (x - x0))``, whatever the rotation does. A needle can follow
    a smaller angle on average, by spinning, but never a larger one. The path is
    sampled at ``num_samples`` parameters.

    Args:
        path: the desired :class:`~jneedle.paths.Path`.
        q0: ``(5,)`` start (x0 = ``q0[0]``, theta0 = ``q0[4]``).
        kappa: the plant's curvature (1/mm).
        num_samples: parameters sampled (static).
        tolerance: angle margin (rad) before a point counts.

    Returns:
        :class:`TurningLimit` of the first violating sample, or None.
    """
    q0 = np.asarray(q0, dtype=float)
    u_min, u_max = (float(x) for x in path.domain)
    u = np.linspace(u_min, u_max, num_samples)
    depth, tangent, _ = (np.asarray(x, dtype=float) for x in _path_samples(path, jnp.asarray(u)))
    # atan2 of the components, not arccos of the x component: near the axis arccos multiplies a float32
    # tangent's rounding by 1/sin(angle) (1.2e-6 rad at 0.05 rad, past the tolerance, for a path that
    # starts exactly along the heading).
    path_angle = np.arctan2(np.hypot(tangent[:, 1], tangent[:, 2]), tangent[:, 0])
    sine = np.clip(abs(math.sin(q0[4])) + kappa * (depth - q0[0]), -1.0, 1.0)
    needle_angle = np.arcsin(sine)
    bad = np.nonzero(path_angle > needle_angle + tolerance)[0]
    if not bad.size:
        return None
    i = int(bad[0])
    return TurningLimit(u=float(u[i]), depth=float(depth[i]), path_angle=float(path_angle[i]),
                        needle_angle=float(needle_angle[i]))


@dataclasses.dataclass(frozen=True)
class CurvatureLimit:
    """Where a path bends more than a 6-DOF needle can (see :func:`curvature_limit`).

    Attributes:
        u: path parameter of the first such point.
        depth: its depth x (mm).
        path_curvature: the path's curvature there (1/mm).
        needle_curvature: the needle's ``kappa`` (1/mm).
    """

    u: float
    depth: float
    path_curvature: float
    needle_curvature: float

    def message(self) -> str:
        return (f"the path bends more than the needle can from depth x = {self.depth:.4g} mm (u = {self.u:.4g}): "
                f"its curvature {self.path_curvature:.4g} 1/mm exceeds the needle's kappa = "
                f"{self.needle_curvature:.4g} 1/mm (radius {1 / self.path_curvature:.4g} mm < "
                f"{1 / self.needle_curvature:.4g} mm); a bevel-tip needle (the Unicycle plant) draws curvature at "
                f"most kappa, spinning only lowers it")


def curvature_limit(path: Path, kappa: float, num_samples: int = 513,
                    tolerance: float = 1e-9) -> CurvatureLimit | None:
    """The first point where ``path`` is more curved than ``kappa``: the 6-DOF needle's reach, or None.

    A bevel-tip needle (:class:`~jneedle.plants.Unicycle`, Webster et al. 2006)
    traces curvature ``kappa`` when it does not spin and less when it does
    (duty cycling), never more. :func:`turning_limit` is the reduced model's
    reach, which is wider: its rotation swings the heading (docs/plants.md).

    Args:
        path: the desired :class:`~jneedle.paths.Path`.
        kappa: the needle's curvature (1/mm), > 0.
        num_samples: parameters sampled.
        tolerance: curvature margin (1/mm) before a point counts.
    """
    _validate.check_positive("kappa", kappa, "curvature_limit", "1/mm")
    u_min, u_max = (float(x) for x in path.domain)
    u = np.linspace(u_min, u_max, num_samples)
    depth, _, curvature = (np.asarray(x, dtype=float) for x in _path_samples(path, jnp.asarray(u)))
    bad = np.nonzero(curvature > kappa + tolerance)[0]
    if not bad.size:
        return None
    i = int(bad[0])
    return CurvatureLimit(u=float(u[i]), depth=float(depth[i]), path_curvature=float(curvature[i]),
                          needle_curvature=float(kappa))


def required_steps(theta0: float, depth: float, kappa: float = KAPPA, v: float = SPEED, dt: float = PERIOD,
                   margin: float = 0.1) -> int:
    """Control periods to reach ``depth`` from the invariant ``sin(theta) - kappa x``, plus a margin."""
    sine = math.sin(theta0) + kappa * depth
    if sine >= 1:
        raise ValueError(f"required_steps: depth {depth} mm is unreachable from theta0 = {theta0} rad (sin theta > 1).")
    length = (math.asin(sine) - theta0) / kappa
    return int(math.ceil((1 + margin) * length / (v * dt)))


def _scenario(name: str, path: Path, theta0: float, target, obstacles=()) -> Scenario:
    k1, k2 = DEFAULT_GAINS[name]
    return Scenario(
        name=name,
        path=path,
        q0=jnp.array([0.0, 0.0, 0.0, 0.0, theta0]),
        kappa=KAPPA,
        kappa_hat=(1 + KAPPA_ERROR) * KAPPA,
        v=SPEED,
        dt=PERIOD,
        omega_max=OMEGA_MAX,
        k1=k1,
        k2=k2,
        target=jnp.asarray(target, dtype=jnp.result_type(float)),
        target_depth=DEPTH,
        obstacles=tuple(obstacles),
        num_steps=required_steps(theta0, DEPTH),
    )


def straight_line() -> Scenario:
    """Scenario 1: a straight line along +x to depth 140 mm."""
    path = Line(start=[0.0, 0.0, 0.0], direction=[1.0, 0.0, 0.0], length=DEPTH)
    return _scenario("straight_line", path, 0.05, [DEPTH, 0.0, 0.0])


def obstacle() -> Scenario:
    """Scenario 2: the R = 130 mm arc around a 10 mm obstacle at 70 mm depth."""
    radius = 130.0
    angle = math.asin(0.5 * DEPTH / radius)
    path = Arc(start=[0.0, 0.0, 0.0], tangent=[math.cos(angle), math.sin(angle), 0.0], bend=[0.0, -1.0, 0.0],
               radius=radius, length=2 * radius * angle)
    sphere = Sphere(center=jnp.array([0.5 * DEPTH, 0.0, 0.0]), radius=5.0)
    return _scenario("obstacle", path, angle, [DEPTH, 0.0, 0.0], obstacles=(sphere,))


def helix() -> Scenario:
    """Scenario 3: a helix of radius of curvature 600 mm about +x, to depth 140 mm."""
    alpha = 0.1
    path = Helix.from_axis(start=[0.0, 0.0, 0.0], axis=[1.0, 0.0, 0.0], side=[0.0, 1.0, 0.0],
                           tangent_angle=alpha, curvature=1 / 600, length=DEPTH / math.cos(alpha))
    end = np.asarray(path.point(path.length))
    return _scenario("helix", path, alpha, end)


def paper_scenarios() -> dict[str, Scenario]:
    """The three scenarios of the paper, by name."""
    return {"straight_line": straight_line(), "obstacle": obstacle(), "helix": helix()}


#: Where :func:`two_obstacles` puts its second sphere: depth (mm), radius (mm), surface distance to the arc (mm).
SECOND_OBSTACLE = (105.0, 3.0, 1.0)


def two_obstacles() -> Scenario:
    """The tuning demo: scenario 2 with a second sphere 1 mm from the arc, inside the 2 mm margin.

    A sphere of radius 3 mm whose surface lies 1 mm from the arc at depth
    105 mm, displaced from the arc along +z (the arc lies in z = 0): the
    untuned setup passes at ~1 mm, violating the tuner's default 2 mm margin,
    and misses the target by ~0.3 mm (scenario 2's spinning second half). The
    arc, start, plant and gains are scenario 2's.
    """
    base = obstacle()
    depth, radius, gap = SECOND_OBSTACLE
    arc_radius = 130.0
    centre_y = -math.sqrt(arc_radius**2 - (0.5 * DEPTH) ** 2)
    on_arc = np.array([depth, centre_y + math.sqrt(arc_radius**2 - (depth - 0.5 * DEPTH) ** 2), 0.0])
    sphere = Sphere(center=jnp.asarray(on_arc + [0.0, 0.0, radius + gap], dtype=jnp.result_type(float)),
                    radius=radius)
    return dataclasses.replace(base, name="two_obstacles", obstacles=base.obstacles + (sphere,))


def tuning_scenarios() -> dict[str, Scenario]:
    """Every built-in scenario by name: the paper's three and :func:`two_obstacles`."""
    return dict(paper_scenarios(), two_obstacles=two_obstacles())


def perturbed_starts(scenario: Scenario, key: jax.Array, num: int = 16, scale: float = 1e-10) -> jax.Array:
    """``(num, 5)`` copies of ``scenario.q0`` perturbed uniformly by ``+-scale`` (mm, rad); row 0 unperturbed."""
    q0 = jnp.asarray(scenario.q0)
    noise = jax.random.uniform(key, (num, 5), q0.dtype, -scale, scale)
    return q0 + noise.at[0].set(0.0)
