"""jneedle: differentiable simulation and tuning of 3D bevel-tip needle steering in JAX.

Implements the reduced-order model, Frenet-Serret path-following transform and
feedback-linearization controller of "Feedback-Linearization-based 3D Needle
Steering in a Frenet-Serret Frame Using a Reduced Order Bicycle Model", with
the corrections of ``shared/design/EQUATIONS.md``.

The public API is re-exported here; modules: :mod:`jneedle.model` (eq. 1-6),
:mod:`jneedle.paths` (desired paths and their geometry), :mod:`jneedle.frenet`
(closest-point projection and path frame, eq. 8-11), :mod:`jneedle.numerics`
(NaN-safe operations), :mod:`jneedle.rotations`.

The library never enables float64 by itself: call
``jax.config.update("jax_enable_x64", True)`` before using JAX for float64.
"""

from jneedle import frenet, model, numerics, paths, rotations
from jneedle.frenet import PathErrors, PathFrame, frame, path_errors, project
from jneedle.model import dynamics, rollout_open_loop, rotation_matrix, step, tip_direction
from jneedle.paths import Arc, Bezier, Helix, Line, Path, PathGeometry

__version__ = "0.1.0"

__all__ = [
    "Arc",
    "Bezier",
    "Helix",
    "Line",
    "Path",
    "PathErrors",
    "PathFrame",
    "PathGeometry",
    "dynamics",
    "frame",
    "frenet",
    "model",
    "numerics",
    "path_errors",
    "paths",
    "project",
    "rollout_open_loop",
    "rotation_matrix",
    "rotations",
    "step",
    "tip_direction",
]
