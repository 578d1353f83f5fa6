"""jneedle: differentiable simulation and tuning of 3D bevel-tip needle steering in JAX.

Implements the reduced-order model, Frenet-Serret path-following transform and
feedback-linearization controller of "Feedback-Linearization-based 3D Needle
Steering in a Frenet-Serret Frame Using a Reduced Order Bicycle Model", with
the corrections of ``docs/equations.md`` (in the repository; sec. 7 lists what the paper printed).

Modules: :mod:`jneedle.model` (eq. 1-6), :mod:`jneedle.paths` (desired paths
and their geometry), :mod:`jneedle.frenet` (closest-point projection and path
frame, eq. 8-11), :mod:`jneedle.control` (chained form and FL law, eq. 12-17),
:mod:`jneedle.closed_loop` (the closed-loop rollout, composed of parts:
:mod:`jneedle.plants` with :mod:`jneedle.se3` for the 6-DOF needle, :mod:`jneedle.sensing`,
:mod:`jneedle.state_estimation` with :mod:`jneedle.ekf`; docs/closed-loop.md), :mod:`jneedle.metrics`
(Table I), :mod:`jneedle.obstacles`, :mod:`jneedle.scenarios` (the paper's
three), :mod:`jneedle.plotting`, :mod:`jneedle.objectives` and :mod:`jneedle.tuning`
(differentiable tuning), :mod:`jneedle.scenario_file` (JSON scenarios),
:mod:`jneedle.checkpoints` (tuning state on disk), :mod:`jneedle.io` (atomic writes),
:mod:`jneedle.numerics` (NaN-safe operations), :mod:`jneedle.rotations`.

The library never enables float64 by itself: call
``jax.config.update("jax_enable_x64", True)`` before using JAX for float64.
"""

from jneedle import (checkpoints, closed_loop, control, duty_cycling, ekf, frenet, io, metrics, model, numerics,
                     objectives, obstacles, paths, plants, rotations, scenario_file, scenarios, se3, sensing,
                     sliding_mode, state_estimation, tunable, tuning, xla_flags)
from jneedle.closed_loop import OUTPUTS, TOTALS, Status, Trajectory, shard_batch, simulate, simulate_batch
from jneedle.control import ChainedForm, FLCommand, FLController, chained_form, fl_omega, saturate
from jneedle.duty_cycling import DutyCycling
from jneedle.ekf import ExtendedKalman, UnicycleKalman
from jneedle.frenet import PathErrors, PathFrame, frame, path_errors, project
from jneedle.metrics import TrackingMetrics, tracking_metrics
from jneedle.model import dynamics, rollout_open_loop, rotation_matrix, step, tip_direction
from jneedle.objectives import LossWeights
from jneedle.obstacles import Cylinder, Sphere
from jneedle.paths import Arc, Bezier, Helix, Line, Path, PathGeometry
from jneedle.plants import DepthLayers, ReducedBicycle, TorsionalLag, Unicycle
from jneedle.scenario_file import ScenarioFileError, load_scenario
from jneedle.scenarios import Scenario, ScenarioError, curvature_limit, paper_scenarios, turning_limit
from jneedle.sensing import Frame, Imaging, PerfectSensor
from jneedle.sliding_mode import SlidingMode
from jneedle.state_estimation import IntegratedCurvature
from jneedle.xla_flags import use_fast_cpu_loops

__version__ = "0.1.0"

#: Modules imported on first use (``jneedle.plotting`` imports matplotlib).
_LAZY_MODULES = ("estimators", "evaluation", "planning", "plotting")


def __getattr__(name: str):
    if name in _LAZY_MODULES:
        import importlib

        return importlib.import_module(f"jneedle.{name}")
    raise AttributeError(f"module 'jneedle' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY_MODULES))

__all__ = [
    "Arc",
    "Bezier",
    "ChainedForm",
    "Cylinder",
    "DepthLayers",
    "DutyCycling",
    "ExtendedKalman",
    "FLCommand",
    "FLController",
    "Frame",
    "Helix",
    "Imaging",
    "IntegratedCurvature",
    "Line",
    "LossWeights",
    "OUTPUTS",
    "Path",
    "PathErrors",
    "PathFrame",
    "PathGeometry",
    "PerfectSensor",
    "ReducedBicycle",
    "Scenario",
    "ScenarioError",
    "ScenarioFileError",
    "SlidingMode",
    "Sphere",
    "Status",
    "TOTALS",
    "TorsionalLag",
    "TrackingMetrics",
    "Trajectory",
    "Unicycle",
    "UnicycleKalman",
    "chained_form",
    "checkpoints",
    "closed_loop",
    "control",
    "curvature_limit",
    "duty_cycling",
    "dynamics",
    "ekf",
    "fl_omega",
    "frame",
    "frenet",
    "io",
    "load_scenario",
    "metrics",
    "model",
    "numerics",
    "objectives",
    "obstacles",
    "paper_scenarios",
    "path_errors",
    "paths",
    "plants",
    "project",
    "rollout_open_loop",
    "rotation_matrix",
    "rotations",
    "saturate",
    "scenario_file",
    "scenarios",
    "se3",
    "sensing",
    "shard_batch",
    "simulate",
    "sliding_mode",
    "simulate_batch",
    "state_estimation",
    "step",
    "tip_direction",
    "tracking_metrics",
    "tunable",
    "tuning",
    "turning_limit",
    "use_fast_cpu_loops",
    "xla_flags",
]
