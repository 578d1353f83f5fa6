r"""Scenario files: a needle-steering problem as JSON, validated before any JAX work.

A scenario file is one JSON object (units mm, s, rad)::

    {
      "name": "obstacle",                      // optional, default: the file's stem
      "needle": {
        "kappa": 0.002,                        // plant curvature (1/mm), > 0
        "kappa_hat": 0.0022,                   // the controller's estimate (1/mm), > 0
        "theta0": 0.5686,                      // initial theta (rad), 0 < theta0 < pi/2
        "k1": 100.0, "k2": 20.0,               // FL gains (1/mm^2, 1/mm), > 0
        "phi0": 0.0,                           // optional, initial phi (rad), default 0
        "v": 1.0, "dt": 0.01,                  // optional, speed (mm/s) and period (s), > 0
        "omega_max": 10.0                      // optional, rotation limit (rad/s), > 0
      },
      "path": {"type": "arc", "start": [0, 0, 0], "tangent": [0.84, 0.54, 0],
               "bend": [0, -1, 0], "radius": 130.0, "length": 147.8},   // optional, see below
      "entry": [0, 0, 0],                      // only without "path": the entry point (mm), default 0
      "target": [140, 0, 0],                   // (3,) target point (mm)
      "target_depth": 140.0,                   // optional, stop depth x (mm), default target[0]
      "num_steps": 21457,                      // optional, default: enough to reach target_depth
      "obstacles": [{"type": "sphere", "center": [70, 0, 0], "radius": 5.0},
                    {"type": "cylinder", "center": [...], "axis": [...], "radius": 1.0,
                     "length": 20.0}],         // cylinder length optional (default infinite)
      "uncertainty": {"kappa_spread": 0.1, "offset_std": 0.1,
                      "heading_std": 0.005, "noise_std": 0.0},   // optional
      "weights": {"margin": 2.0, ...}          // optional, any LossWeights field
    }

(JSON has no comments; they are here for the reader.) Path types and their
fields are those of the classes: ``line`` (start, direction, length), ``arc``
(start, tangent, bend, radius, length), ``helix`` (start, tangent, normal,
curvature, torsion, length), ``bezier`` (control_points ``(M, 3)``, M >= 2).
The needle starts at the path's first point with heading ``(theta0, phi0)``.
Without ``path`` the file is a planning problem: the path is the straight
start of :func:`jneedle.tuning.straight_bezier` (from ``entry`` along the
needle's heading, then straight to the target), which the tuner reshapes
(``TuningSetup.path_given`` is False; the tuning script then plans from it).

:func:`load_scenario` checks everything in plain Python first (a missing or
unknown field, a wrong type, a non-finite number, a value out of range, an
obstacle that contains the entry point or the target) and raises
:class:`ScenarioFileError`, one line naming the file and the field (and the
line and column of a JSON syntax error). :func:`scenario_to_dict` writes the
same schema (:func:`load_scenario` reads it back unchanged).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any

import numpy as np

__all__ = ["ScenarioFileError", "TuningSetup", "load_scenario", "parse_scenario", "path_to_dict", "scenario_to_dict"]

_PATH_FIELDS = {
    "line": ("start", "direction", "length"),
    "arc": ("start", "tangent", "bend", "radius", "length"),
    "helix": ("start", "tangent", "normal", "curvature", "torsion", "length"),
    "bezier": ("control_points",),
}
_POSITIVE_PATH_FIELDS = {"length", "radius", "curvature"}
_NONZERO_PATH_VECTORS = {"direction", "tangent", "bend", "normal"}
_NEEDLE_REQUIRED = ("kappa", "kappa_hat", "theta0", "k1", "k2")
_NEEDLE_OPTIONAL = {"phi0": 0.0, "v": 1.0, "dt": 0.01, "omega_max": 10.0}
_TOP_REQUIRED = ("needle", "target", "obstacles")
_TOP_OPTIONAL = ("name", "path", "entry", "target_depth", "num_steps", "uncertainty", "weights")
_OBSTACLE_FIELDS = {"sphere": (("center", "radius"), ()), "cylinder": (("center", "axis", "radius"), ("length",))}


class ScenarioFileError(ValueError):
    """A scenario file that cannot be used; the message is one line naming the file and the field."""


@dataclasses.dataclass(frozen=True)
class TuningSetup:
    """What a scenario file describes: the scenario and the tuning's uncertainty and loss weights.

    ``path_given`` is False for a planning problem (a file without ``path``).
    """

    scenario: Any
    uncertainty: Any
    weights: Any
    path_given: bool = True


class _Reader:
    """Field access with errors that name the file and the dotted field."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, field: str, message: str) -> None:
        where = f"field `{field}`: " if field else ""
        raise ScenarioFileError(f"{self.source}: {where}{message}")

    def mapping(self, value: Any, field: str, required: tuple, optional: tuple) -> dict:
        if not isinstance(value, dict):
            self.fail(field, f"must be a JSON object, got {type(value).__name__}")
        prefix = f"{field}." if field else ""
        for name in required:
            if name not in value:
                self.fail(prefix + name, "missing (required)")
        unknown = sorted(set(value) - set(required) - set(optional))
        if unknown:
            allowed = ", ".join(sorted(set(required) | set(optional)))
            self.fail(prefix + unknown[0], f"unknown field (allowed here: {allowed})")
        return value

    def number(self, value: Any, field: str, *, positive: bool = False, low: float | None = None,
               high: float | None = None, allow_inf: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(field, f"must be a number, got {json.dumps(value)}")
        x = float(value)
        if math.isnan(x) or (math.isinf(x) and not (allow_inf and x > 0)):
            self.fail(field, f"must be finite, got {x}")
        if positive and not x > 0:
            self.fail(field, f"must be > 0, got {x}")
        if low is not None and not x > low:
            self.fail(field, f"must be > {low}, got {x}")
        if high is not None and not x < high:
            self.fail(field, f"must be < {high}, got {x}")
        return x

    def count(self, value: Any, field: str, minimum: int = 1) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            self.fail(field, f"must be an integer >= {minimum}, got {json.dumps(value)}")
        return value

    def array(self, value: Any, field: str, shape: str) -> np.ndarray:
        try:
            array = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            self.fail(field, f"must be {shape} numbers, got {json.dumps(value)}")
        valid = array.shape == (3,) if shape == "(3,)" else (array.ndim == 2 and array.shape[1] == 3
                                                               and array.shape[0] >= 2)
        if isinstance(value, (str, bool)) or not valid:
            self.fail(field, f"must have shape {shape}, got {json.dumps(value)}")
        if not np.all(np.isfinite(array)):
            self.fail(field, f"must be finite, got {json.dumps(array.tolist())}")
        return array


def _parse_path(reader: _Reader, spec: Any):
    from jneedle import paths

    reader.mapping(spec, "path", ("type",), sum(_PATH_FIELDS.values(), ()))
    kind = spec["type"]
    if kind not in _PATH_FIELDS:
        reader.fail("path.type", f"must be one of {sorted(_PATH_FIELDS)}, got {json.dumps(kind)}")
    fields = _PATH_FIELDS[kind]
    reader.mapping(spec, "path", ("type",) + fields, ())
    values = {}
    for name in fields:
        field = f"path.{name}"
        if name == "control_points":
            values[name] = reader.array(spec[name], field, "(M, 3) with M >= 2")
        elif name in ("start", *_NONZERO_PATH_VECTORS):
            values[name] = reader.array(spec[name], field, "(3,)")
            if name in _NONZERO_PATH_VECTORS and np.linalg.norm(values[name]) == 0:
                reader.fail(field, "must be a nonzero vector")
        else:
            values[name] = reader.number(spec[name], field, positive=name in _POSITIVE_PATH_FIELDS)
    if kind == "bezier":
        points = values["control_points"]
        if np.all(np.linalg.norm(points - points[0], axis=1) == 0):
            reader.fail("path.control_points", "all control points coincide (a path of zero length)")
        if np.linalg.norm(points[1] - points[0]) == 0:
            reader.fail("path.control_points", "the first two coincide (zero speed, no entry tangent)")
    cls = {"line": paths.Line, "arc": paths.Arc, "helix": paths.Helix, "bezier": paths.Bezier}[kind]
    path = cls(**values)
    try:
        path.check()
    except ValueError as error:
        reader.fail("path", str(error))
    return path


def _parse_obstacles(reader: _Reader, specs: Any) -> tuple:
    from jneedle import obstacles

    if not isinstance(specs, list):
        reader.fail("obstacles", f"must be a JSON list, got {type(specs).__name__}")
    parsed = []
    for index, spec in enumerate(specs):
        field = f"obstacles[{index}]"
        reader.mapping(spec, field, ("type",), ("center", "axis", "radius", "length"))
        kind = spec["type"]
        if kind not in _OBSTACLE_FIELDS:
            reader.fail(f"{field}.type", f"must be one of {sorted(_OBSTACLE_FIELDS)}, got {json.dumps(kind)}")
        required, optional = _OBSTACLE_FIELDS[kind]
        reader.mapping(spec, field, ("type",) + required, optional)
        values = {}
        for name in required + optional:
            if name not in spec:
                continue
            if name in ("center", "axis"):
                values[name] = reader.array(spec[name], f"{field}.{name}", "(3,)")
            else:
                values[name] = reader.number(spec[name], f"{field}.{name}", positive=True,
                                             allow_inf=name == "length")
        if kind == "cylinder" and np.linalg.norm(values["axis"]) == 0:
            reader.fail(f"{field}.axis", "must be a nonzero vector")
        cls = obstacles.Sphere if kind == "sphere" else obstacles.Cylinder
        parsed.append(cls(**values))
    return tuple(parsed)


def parse_scenario(data: Any, source: str = "<scenario>") -> TuningSetup:
    """Validates a decoded scenario object and builds the scenario, uncertainty and weights.

    Args:
        data: the decoded JSON object.
        source: the file name used in error messages.

    Raises:
        ScenarioFileError: one line naming ``source`` and the field.
    """
    from jneedle import objectives, scenarios, tuning

    reader = _Reader(source)
    reader.mapping(data, "", _TOP_REQUIRED, _TOP_OPTIONAL)
    needle = reader.mapping(data["needle"], "needle", _NEEDLE_REQUIRED, tuple(_NEEDLE_OPTIONAL))
    values = {name: reader.number(needle[name], f"needle.{name}", positive=name != "theta0")
              for name in _NEEDLE_REQUIRED}
    if not 0 < values["theta0"] < math.pi / 2:
        reader.fail("needle.theta0", f"must be in (0, pi/2) rad (theta = 0 is singular for the FL law; "
                                     f"use a small positive value such as 0.05), got {values['theta0']}")
    for name, default in _NEEDLE_OPTIONAL.items():
        values[name] = reader.number(needle.get(name, default), f"needle.{name}", positive=name != "phi0")
    target = reader.array(data["target"], "target", "(3,)")
    if "path" in data:
        if "entry" in data:
            reader.fail("entry", "give either `path` (the needle enters at its first point) or `entry`, not both")
        path = _parse_path(reader, data["path"])
    else:
        entry = reader.array(data.get("entry", [0.0, 0.0, 0.0]), "entry", "(3,)")
        if np.linalg.norm(target - entry) == 0:
            reader.fail("target", "coincides with the entry point")
        path = tuning.straight_bezier(np.concatenate([entry, [values["phi0"], values["theta0"]]]), target)
    target_depth = reader.number(data.get("target_depth", float(target[0])), "target_depth")
    obstacles = _parse_obstacles(reader, data["obstacles"])

    entry = np.asarray(path.point(path.domain[0]), dtype=float)
    q0 = np.concatenate([entry, [values["phi0"], values["theta0"]]])
    name = data.get("name", os.path.splitext(os.path.basename(source))[0])
    if not isinstance(name, str):
        reader.fail("name", f"must be a string, got {json.dumps(name)}")
    scenario = scenarios.Scenario(
        name=name, path=path, q0=q0, kappa=values["kappa"], kappa_hat=values["kappa_hat"], v=values["v"],
        dt=values["dt"], omega_max=values["omega_max"], k1=values["k1"], k2=values["k2"], target=target,
        target_depth=target_depth, obstacles=obstacles)
    try:
        # The checks across fields (entry, target, obstacles, reachable depth)
        # are the Scenario's own; here they name the file too.
        scenario.check()
    except scenarios.ScenarioError as error:
        reader.fail(error.field, error.reason)
    num_steps = (reader.count(data["num_steps"], "num_steps") if "num_steps" in data else
                 scenarios.required_steps(values["theta0"], target_depth - entry[0], values["kappa"], values["v"],
                                          values["dt"]))
    scenario = dataclasses.replace(scenario, num_steps=num_steps)

    uncertainty_fields = [f.name for f in dataclasses.fields(tuning.Uncertainty)]
    spec = reader.mapping(data.get("uncertainty", {}), "uncertainty", (), tuple(uncertainty_fields))
    uncertainty = tuning.Uncertainty(**{name: reader.number(value, f"uncertainty.{name}", low=-1e-300)
                                        if name != "kappa_spread" else
                                        _spread(reader, value) for name, value in spec.items()})
    weight_fields = [f.name for f in dataclasses.fields(objectives.LossWeights)]
    spec = reader.mapping(data.get("weights", {}), "weights", (), tuple(weight_fields))
    positive = {"softness", "curvature_max", "clearance_bias", "alignment_softness"}
    weights = objectives.LossWeights(**{
        name: reader.number(value, f"weights.{name}", positive=name in positive)
        for name, value in spec.items()})
    for name, value in spec.items():
        if name not in positive and name != "margin" and value < 0:
            reader.fail(f"weights.{name}", f"must be >= 0, got {value}")
    if not float(weights.reach_margin) < 1:
        reader.fail("weights.reach_margin", f"must be in [0, 1) (relative), got {weights.reach_margin}")
    return TuningSetup(scenario=scenario, uncertainty=uncertainty, weights=weights, path_given="path" in data)


def _spread(reader: _Reader, value: Any) -> float:
    x = reader.number(value, "uncertainty.kappa_spread")
    if not 0 <= x < 1:
        reader.fail("uncertainty.kappa_spread", f"must be in [0, 1) (relative), got {x}")
    return x


def load_scenario(filename: str | os.PathLike) -> TuningSetup:
    """Reads and validates a scenario file (schema in the module docstring).

    Raises:
        ScenarioFileError: a missing file, invalid JSON (with line and column),
            or any invalid field (named).
    """
    source = os.fspath(filename)
    try:
        with open(source, encoding="utf-8") as handle:
            text = handle.read()
    except OSError as error:
        raise ScenarioFileError(f"{source}: cannot read the scenario file ({error.strerror})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise ScenarioFileError(f"{source}: invalid JSON at line {error.lineno}, column {error.colno}: "
                                f"{error.msg}") from None
    return parse_scenario(data, source)


def _plain(value: Any) -> Any:
    array = np.asarray(value, dtype=float)
    return array.item() if array.ndim == 0 else array.tolist()


def path_to_dict(path: Any) -> dict:
    """A line, arc, helix or Bezier in the file schema's ``path`` form."""
    from jneedle import paths

    kinds = {paths.Line: "line", paths.Arc: "arc", paths.Helix: "helix", paths.Bezier: "bezier"}
    kind = kinds.get(type(path))
    if kind is None:
        raise ValueError(f"path_to_dict: path type {type(path).__name__} has no file form "
                         f"(one of {sorted(kinds.values())}).")
    return {"type": kind, **{name: _plain(getattr(path, name)) for name in _PATH_FIELDS[kind]}}


def scenario_to_dict(scenario: Any, uncertainty: Any = None, weights: Any = None) -> dict:
    """The scenario (and optionally the uncertainty and weights) in the file schema.

    The needle's start must be the path's first point (as :func:`parse_scenario` builds it).
    """
    from jneedle import obstacles

    q0 = np.asarray(scenario.q0, dtype=float)
    data: dict[str, Any] = {
        "name": scenario.name,
        "needle": {"kappa": _plain(scenario.kappa), "kappa_hat": _plain(scenario.kappa_hat),
                   "theta0": float(q0[4]), "phi0": float(q0[3]), "k1": _plain(scenario.k1),
                   "k2": _plain(scenario.k2), "v": _plain(scenario.v), "dt": _plain(scenario.dt),
                   "omega_max": _plain(scenario.omega_max)},
        "path": path_to_dict(scenario.path),
        "target": _plain(scenario.target),
        "target_depth": _plain(scenario.target_depth),
        "num_steps": int(scenario.num_steps),
        "obstacles": [],
    }
    for obstacle in scenario.obstacles:
        if isinstance(obstacle, obstacles.Sphere):
            data["obstacles"].append({"type": "sphere", "center": _plain(obstacle.center),
                                      "radius": _plain(obstacle.radius)})
        else:
            spec = {"type": "cylinder", "center": _plain(obstacle.center), "axis": _plain(obstacle.axis),
                    "radius": _plain(obstacle.radius)}
            if math.isfinite(float(obstacle.length)):
                spec["length"] = _plain(obstacle.length)
            data["obstacles"].append(spec)
    if uncertainty is not None:
        data["uncertainty"] = {f.name: _plain(getattr(uncertainty, f.name)) for f in dataclasses.fields(uncertainty)}
    if weights is not None:
        data["weights"] = {f.name: _plain(getattr(weights, f.name)) for f in dataclasses.fields(weights)}
    return data
