r"""Scenario files: a needle-steering problem as JSON, validated before any JAX work.

A scenario file is one JSON object (units mm, s, rad); the allowed range of
every number is on its line::

    {
      "name": "obstacle",                      // optional, default: the file's stem (see below)
      "needle": {
        "kappa": 0.002,                        // plant curvature (1/mm), in [1e-6, 1]
        "kappa_hat": 0.0022,                   // the controller's estimate (1/mm), in [1e-6, 1]
        "theta0": 0.5686,                      // initial theta (rad), in (0, pi/2)
        "k1": 100.0, "k2": 20.0,               // FL gains (1/mm^2, 1/mm), in [1e-6, 1e6]
        "phi0": 0.0,                           // optional, initial phi (rad), in [-2 pi, 2 pi], default 0
        "v": 1.0,                              // optional, speed (mm/s), in [1e-3, 1000], default 1
        "dt": 0.01,                            // optional, control period (s), in [1e-5, 1], default 0.01
        "omega_max": 10.0                      // optional, rotation limit (rad/s), in [1e-3, 1e4], default 10
      },
      "path": {"type": "arc", "start": [0, 0, 0], "tangent": [0.84, 0.54, 0],
               "bend": [0, -1, 0], "radius": 130.0, "length": 147.8},   // optional, see below
      "entry": [0, 0, 0],                      // only without "path": the entry point (mm), default 0
      "target": [140, 0, 0],                   // (3,) target point (mm)
      "target_depth": 140.0,                   // optional, stop depth x (mm), in [-1e4, 1e4], default target[0]
      "num_steps": 21457,                      // optional, an integer in [1, 1e7], default: enough to
                                               // reach target_depth (plus 10 %)
      "obstacles": [{"type": "sphere", "center": [70, 0, 0], "radius": 5.0},
                    {"type": "cylinder", "center": [...], "axis": [...], "radius": 1.0,
                     "length": 20.0}],         // at most 100; radius and length (mm) in [1e-3, 1e4];
                                               // cylinder length optional (default infinite)
      "uncertainty": {"kappa_spread": 0.1,     // optional: in [0, 1) (relative)
                      "offset_std": 0.1,       // in [0, 100] (mm)
                      "heading_std": 0.005,    // in [0, 1] (rad)
                      "noise_std": 0.0},       // in [0, 100] (mm)
      "weights": {"margin": 2.0, ...}          // optional, any LossWeights field (ranges below)
    }

(JSON has no comments; they are here for the reader.) Path types and their
fields are those of the classes: ``line`` (start, direction, length), ``arc``
(start, tangent, bend, radius, length), ``helix`` (start, tangent, normal,
curvature, torsion, length), ``bezier`` (control_points ``(M, 3)``,
2 <= M <= 64). Lengths are in [1e-3, 1e4] mm, ``radius`` in [1e-3, 1e6] mm, the
helix ``curvature`` in [1e-6, 1] 1/mm and ``torsion`` in [-1, 1] 1/mm. Every
point and direction (``start``, ``entry``, ``target``, ``center``, the
control points, ...) is an array of 3 numbers in [-1e4, 1e4]; a direction
(``direction``, ``tangent``, ``bend``, ``normal``, ``axis``) needs a norm
>= 1e-6. Weights: ``margin`` in [0, 100] mm; ``softness``,
``clearance_bias`` in [1e-6, 100] mm; ``curvature_max``, ``alignment_softness``
in [1e-6, 1]; ``alignment_min`` in [0, 1]; ``reach_margin`` in [0, 1); the
others in [0, 1e6]. The work is bounded too: ``num_steps * (1 + number of
obstacles) <= 2e7``, whether ``num_steps`` is given or the default.

The needle starts at the path's first point with heading ``(theta0, phi0)``.
Without ``path`` the file is a planning problem: the path is the straight
start of :func:`jneedle.tuning.straight_bezier` (from ``entry`` along the
needle's heading, then straight to the target), which the tuner reshapes
(``TuningSetup.path_given`` is False; the tuning script then plans from it).

``name`` becomes the default output folder ``runs/tune-<name>`` of the tuning
script, so it is 1 to 64 characters from ``A-Z a-z 0-9 . _ -`` and space, not
starting with a dot or a space and not ending with a space (no path
separators, no ``..`` escapes, no control characters). Without ``name`` the
file's stem is used, with any other character replaced by ``_``.

The file itself must be a regular file of at most 10 MB of UTF-8 JSON (a
UTF-8 byte-order mark is ignored), strict JSON: no ``NaN`` or ``Infinity``,
no key twice in one object. A number is a JSON number (not a string, not
``true``/``false``); ``num_steps`` is a JSON integer (``21457``, not
``21457.0`` or ``1e12``).

:func:`load_scenario` checks every field in plain Python first (a missing or
unknown field, a wrong type, a duplicate key, a non-finite number, a value out
of range), before anything is built with JAX; only the checks across fields
(:meth:`jneedle.scenarios.Scenario.check`: the target on the path, a
reachable depth, obstacles clear of the entry point and the target) come
after. Each failure raises :class:`ScenarioFileError`, one line naming the
file and the field (``the file`` for what is wrong before any field:
unreadable, too large, not UTF-8, invalid JSON with its line and column,
nested too deeply).
:func:`scenario_to_dict` writes the same schema (:func:`load_scenario` reads
it back unchanged).
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import os
import re
import stat
from typing import Any, NamedTuple

import numpy as np

from jneedle.io import plain as _plain  # float32 values as their shortest decimals

__all__ = ["ScenarioFileError", "TuningSetup", "load_scenario", "parse_scenario", "path_to_dict", "scenario_to_dict"]

#: The largest scenario file read (bytes).
MAX_FILE_BYTES = 10_000_000
#: The most control periods (``num_steps``, given or the default).
MAX_STEPS = 10_000_000
#: The most ``num_steps * (1 + number of obstacles)``: what one rollout costs.
MAX_WORK = 20_000_000
#: The most obstacles in a file.
MAX_OBSTACLES = 100
#: The most Bezier control points in a file.
MAX_CONTROL_POINTS = 64
#: The largest absolute coordinate of a point or direction (mm).
MAX_COORDINATE = 1e4
#: The smallest norm of a direction vector.
MIN_DIRECTION_NORM = 1e-6
#: The most characters of a ``name``.
MAX_NAME_LENGTH = 64
#: Integers with more digits than this are not even converted (no field allows them).
_MAX_INT_DIGITS = 100

_NAME_PATTERN = re.compile(r"[A-Za-z0-9_-](?:[A-Za-z0-9._ -]*[A-Za-z0-9._-])?")
_NAME_RULE = (f"1 to {MAX_NAME_LENGTH} characters from A-Z a-z 0-9 . _ - and space, not starting with a dot or a "
              f"space and not ending with a space (it names the output folder runs/tune-<name>)")

_PATH_FIELDS = {
    "line": ("start", "direction", "length"),
    "arc": ("start", "tangent", "bend", "radius", "length"),
    "helix": ("start", "tangent", "normal", "curvature", "torsion", "length"),
    "bezier": ("control_points",),
}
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

    def run(self, *args: Any, **kwargs: Any) -> Any:
        """The scenario's :meth:`~jneedle.scenarios.Scenario.run` (same arguments)."""
        return self.scenario.run(*args, **kwargs)

    def sample(self, key: Any, batch: int) -> dict:
        """``batch`` needles drawn from the file's uncertainty: :func:`jneedle.tuning.sample_conditions`."""
        from jneedle import tuning

        return tuning.sample_conditions(key, self.scenario, self.uncertainty, batch)


class _Range(NamedTuple):
    """An interval of allowed values, written as in the docstring: ``(0, 1]``."""

    low: float
    high: float
    low_open: bool = False
    high_open: bool = False
    unit: str = ""
    text: str = ""  # the interval as written, where its bounds are not plain numbers (pi/2)

    def __contains__(self, x: float) -> bool:
        above = x > self.low if self.low_open else x >= self.low
        below = x < self.high if self.high_open else x <= self.high
        return above and below

    def __str__(self) -> str:
        interval = self.text or (f"{'(' if self.low_open else '['}{_bound(self.low)}, {_bound(self.high)}"
                                 f"{')' if self.high_open else ']'}")
        return f"{interval} ({self.unit})" if self.unit else interval


def _bound(x: float) -> str:
    """A bound as the docstring writes it: 100, 0.5, 1e4, 1e-5."""
    if x == int(x) and abs(x) < 1e4:
        return str(int(x))
    if 1e-2 <= abs(x) < 1e4:
        return f"{x:g}"
    mantissa, exponent = f"{x:e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"


_COORDINATE = _Range(-MAX_COORDINATE, MAX_COORDINATE)
# Positive quantities have a small positive lower bound, not 0: a denormal speed
# or curvature would divide to infinity (the step count, the FL law).
_NEEDLE_RANGES = {
    "kappa": _Range(1e-6, 1.0, unit="1/mm"),
    "kappa_hat": _Range(1e-6, 1.0, unit="1/mm"),
    "theta0": _Range(0.0, math.pi / 2, True, True, "rad", "(0, pi/2)"),
    "k1": _Range(1e-6, 1e6, unit="1/mm^2"),
    "k2": _Range(1e-6, 1e6, unit="1/mm"),
    "phi0": _Range(-2 * math.pi, 2 * math.pi, unit="rad", text="[-2 pi, 2 pi]"),
    "v": _Range(1e-3, 1e3, unit="mm/s"),
    "dt": _Range(1e-5, 1.0, unit="s"),
    "omega_max": _Range(1e-3, 1e4, unit="rad/s"),
}
_NEEDLE_NOTES = {"theta0": " (theta = 0 is singular for the FL law; use a small positive value such as 0.05)"}
_PATH_RANGES = {
    "length": _Range(1e-3, 1e4, unit="mm"),
    "radius": _Range(1e-3, 1e6, unit="mm"),
    "curvature": _Range(1e-6, 1.0, unit="1/mm"),
    "torsion": _Range(-1.0, 1.0, unit="1/mm"),
}
_DEPTH_RANGE = _Range(-MAX_COORDINATE, MAX_COORDINATE, unit="mm")
_OBSTACLE_RANGES = {"radius": _Range(1e-3, 1e4, unit="mm"), "length": _Range(1e-3, 1e4, unit="mm")}
_STEPS_RANGE = _Range(1, MAX_STEPS)
_UNCERTAINTY_RANGES = {
    "kappa_spread": _Range(0.0, 1.0, high_open=True, unit="relative"),
    "offset_std": _Range(0.0, 100.0, unit="mm"),
    "heading_std": _Range(0.0, 1.0, unit="rad"),
    "noise_std": _Range(0.0, 100.0, unit="mm"),
}
_WEIGHT_RANGES = {
    "margin": _Range(0.0, 100.0, unit="mm"),
    "softness": _Range(1e-6, 100.0, unit="mm"),
    "clearance_bias": _Range(1e-6, 100.0, unit="mm"),
    "curvature_max": _Range(1e-6, 1.0, unit="1/mm"),
    "alignment_softness": _Range(1e-6, 1.0),
    "alignment_min": _Range(0.0, 1.0),
    "reach_margin": _Range(0.0, 1.0, high_open=True, unit="relative"),
}
_WEIGHT_DEFAULT_RANGE = _Range(0.0, 1e6)


class _Unusable:
    """What the JSON decoder puts where a value cannot be a Python number: the field check then names the field.

    ``finite`` is False for ``NaN``/``Infinity`` and float literals beyond the float range.
    """

    def __init__(self, text: str, finite: bool):
        self.text, self.finite = text, finite

    def __repr__(self) -> str:
        return self.text


def _parse_int(text: str) -> Any:
    digits = len(text.lstrip("-"))
    return int(text) if digits <= _MAX_INT_DIGITS else _Unusable(f"an integer of {digits} digits", True)


def _parse_float(text: str) -> Any:
    x = float(text)
    return x if math.isfinite(x) else _Unusable(f"{_clip(text, 24)} (beyond the float range)", False)


def _parse_constant(text: str) -> Any:
    return _Unusable(f"{text} (not a JSON number)", False)


class _Object(dict):
    """A JSON object that remembers the keys given more than once (the decoder's ``object_pairs_hook``)."""

    def __init__(self, pairs: list):
        super().__init__(pairs)
        seen: set = set()
        self.duplicates = [key for key, _ in pairs if key in seen or seen.add(key)]


def _clip(text: str, width: int) -> str:
    return text if len(text) <= width else text[: width - 3] + "..."


def _clean(text: str) -> str:
    """``text`` on one printable line: control characters, line breaks and lone surrogates escaped."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else c.encode("unicode_escape", "backslashreplace").decode("ascii")
                   for c in text)


def _digits(value: int) -> int:
    value = abs(value)
    digits = int(value.bit_length() * math.log10(2)) + 1
    return digits - 1 if digits > 1 and 10 ** (digits - 1) > value else digits


def _render(value: Any, depth: int) -> str:
    if isinstance(value, _Unusable):
        return value.text
    if value is None:
        return "null"
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, numbers.Integral):
        value = int(value)
        return str(value) if abs(value) < 10**20 else f"an integer of {_digits(value)} digits"
    if isinstance(value, numbers.Real):
        x = float(value)
        return "NaN" if math.isnan(x) else ("Infinity" if x > 0 else "-Infinity") if math.isinf(x) else repr(x)
    if isinstance(value, str):
        return json.dumps(_clip(value, 40), ensure_ascii=False)
    if isinstance(value, np.ndarray):
        value = value.tolist() if value.size <= 64 else value.ravel()[:5].tolist() + ["..."]
    if isinstance(value, (list, tuple)):
        if depth <= 0:
            return "[...]"
        items = [_render(item, depth - 1) for item in value[:4]] + (["..."] if len(value) > 4 else [])
        return "[" + ", ".join(items) + "]"
    if isinstance(value, dict):
        if depth <= 0:
            return "{...}"
        items = [f"{_render(key, 0)}: {_render(item, depth - 1)}" for key, item in list(value.items())[:3]]
        return "{" + ", ".join(items + (["..."] if len(value) > 3 else [])) + "}"
    return f"a Python {type(value).__name__}"


def _show(value: Any) -> str:
    """A short one-line rendering of a decoded value for a message (never the whole of a large one)."""
    return _clip(_render(value, 2), 80)


def _kind(value: Any) -> str:
    """The JSON type of a decoded value, with its article."""
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, (list, tuple, np.ndarray)):
        return "an array"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (bool, np.bool_)):
        return "a boolean"
    if value is None:
        return "null"
    if isinstance(value, (numbers.Number, _Unusable)):
        return "a number"
    return f"a Python {type(value).__name__}"


def _got(value: Any) -> str:
    """``an array [1, 2]``, ``a string "x"``, ``null``: what a message says was found."""
    if isinstance(value, _Unusable):
        return value.text
    kind = _kind(value)
    return kind if value is None else f"{kind} {_show(value)}"


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


class _Reader:
    """Field access with errors that name the file and the dotted field."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, field: str, message: str) -> None:
        where = f"field `{_clip(field, 120)}`: " if field else ""
        raise ScenarioFileError(_clean(f"{self.source}: {where}{message}"))

    def mapping(self, value: Any, field: str, required: tuple, optional: tuple) -> dict:
        if not isinstance(value, dict):
            self.fail(field, f"must be a JSON object, got {_got(value)}")
        prefix = f"{field}." if field else ""
        for key in value:
            if not isinstance(key, str):
                self.fail(field, f"keys must be strings, got {_show(key)}")
        duplicates = getattr(value, "duplicates", ())
        if duplicates:
            self.fail(prefix + _clip(duplicates[0], 40), "duplicate key (given more than once in this object)")
        for name in required:
            if name not in value:
                self.fail(prefix + name, "missing (required)")
        unknown = sorted(set(value) - set(required) - set(optional))
        if unknown:
            allowed = ", ".join(sorted(set(required) | set(optional)))
            self.fail(prefix + _clip(unknown[0], 40), f"unknown field (allowed here: {allowed})")
        return value

    def number(self, value: Any, field: str, allowed: _Range, *, allow_inf: bool = False, note: str = "") -> float:
        if isinstance(value, _Unusable):
            if not value.finite:
                self.fail(field, f"must be finite, got {value.text}")
            self.fail(field, f"must be a number in {allowed}, got {value.text}")
        if not _is_number(value):
            self.fail(field, f"must be a number in {allowed}, got {_got(value)}")
        try:
            x = float(value)
        except OverflowError:
            self.fail(field, f"must be a number in {allowed}, got {_show(value)}")
        if allow_inf and x == math.inf:
            return x
        if not math.isfinite(x):
            self.fail(field, f"must be finite, got {_show(x)}")
        if x not in allowed:
            self.fail(field, f"must be in {allowed}, got {_show(value)}{note}")
        return x

    def integer(self, value: Any, field: str, allowed: _Range) -> int:
        if not isinstance(value, numbers.Integral) or isinstance(value, (bool, np.bool_)) or \
                int(value) not in allowed:
            shown = value.text if isinstance(value, _Unusable) else _show(value)
            self.fail(field, f"must be an integer in {allowed} (a JSON integer such as 1000, not 1e3 or 1000.0), "
                             f"got {shown}")
        return int(value)

    def string(self, value: Any, field: str) -> str:
        if not isinstance(value, str):
            self.fail(field, f"must be a string, got {_got(value)}")
        return value

    def choice(self, value: Any, field: str, options: Any) -> str:
        if not isinstance(value, str) or value not in options:
            self.fail(field, f"must be one of {sorted(options)}, got {_show(value)}")
        return value

    def sequence(self, value: Any, field: str, rule: str) -> list:
        if isinstance(value, np.ndarray):  # the Python API may pass arrays
            value = value.tolist()
        if not isinstance(value, (list, tuple)):
            self.fail(field, f"{rule}, got {_got(value)}")
        return list(value)

    def vector(self, value: Any, field: str, *, direction: bool = False) -> np.ndarray:
        shape = "must have shape (3,) (an array of 3 numbers)"
        items = self.sequence(value, field, shape)
        if len(items) != 3:
            self.fail(field, f"{shape}, got {_show(value)}")
        allowed = _COORDINATE if direction else _COORDINATE._replace(unit="mm")
        vector = np.array([self.number(item, f"{field}[{i}]", allowed) for i, item in enumerate(items)])
        if direction and not np.linalg.norm(vector) >= MIN_DIRECTION_NORM:
            self.fail(field, f"must be a nonzero vector (norm >= {_bound(MIN_DIRECTION_NORM)}), got {_show(value)}")
        return vector

    def points(self, value: Any, field: str) -> np.ndarray:
        shape = f"must have shape (M, 3) with 2 <= M <= {MAX_CONTROL_POINTS} (an array of M arrays of 3 numbers)"
        items = self.sequence(value, field, shape)
        if not 2 <= len(items) <= MAX_CONTROL_POINTS:
            self.fail(field, f"{shape}, got {len(items)} point{'s' * (len(items) != 1)}: {_show(value)}")
        return np.stack([self.vector(item, f"{field}[{i}]") for i, item in enumerate(items)])


def _path_values(reader: _Reader, spec: Any) -> tuple[str, dict]:
    """The path's type and checked fields, in plain NumPy."""
    reader.mapping(spec, "path", ("type",), sum(_PATH_FIELDS.values(), ()))
    kind = reader.choice(spec["type"], "path.type", _PATH_FIELDS)
    fields = _PATH_FIELDS[kind]
    reader.mapping(spec, "path", ("type",) + fields, ())
    values = {}
    for name in fields:
        field = f"path.{name}"
        if name == "control_points":
            values[name] = reader.points(spec[name], field)
        elif name in ("start", *_NONZERO_PATH_VECTORS):
            values[name] = reader.vector(spec[name], field, direction=name in _NONZERO_PATH_VECTORS)
        else:
            values[name] = reader.number(spec[name], field, _PATH_RANGES[name])
    if kind == "bezier":
        points = values["control_points"]
        if np.all(np.linalg.norm(points - points[0], axis=1) == 0):
            reader.fail("path.control_points", "all control points coincide (a path of zero length)")
        if np.linalg.norm(points[1] - points[0]) == 0:
            reader.fail("path.control_points", "the first two coincide (zero speed, no entry tangent)")
    return kind, values


def _build_path(reader: _Reader, kind: str, values: dict):
    from jneedle import paths

    cls = {"line": paths.Line, "arc": paths.Arc, "helix": paths.Helix, "bezier": paths.Bezier}[kind]
    path = cls(**values)
    try:
        path.check()
    except ValueError as error:
        reader.fail("path", str(error))
    return path


def _obstacle_values(reader: _Reader, specs: Any) -> list:
    """``(type, fields)`` of each obstacle, checked in plain NumPy."""
    specs = reader.sequence(specs, "obstacles", "must be a JSON array of obstacle objects")
    if len(specs) > MAX_OBSTACLES:
        reader.fail("obstacles", f"at most {MAX_OBSTACLES} obstacles, got {len(specs)}")
    parsed = []
    for index, spec in enumerate(specs):
        field = f"obstacles[{index}]"
        reader.mapping(spec, field, ("type",), ("center", "axis", "radius", "length"))
        kind = reader.choice(spec["type"], f"{field}.type", _OBSTACLE_FIELDS)
        required, optional = _OBSTACLE_FIELDS[kind]
        reader.mapping(spec, field, ("type",) + required, optional)
        values = {}
        for name in required + optional:
            if name not in spec:
                continue
            if name in ("center", "axis"):
                values[name] = reader.vector(spec[name], f"{field}.{name}", direction=name == "axis")
            else:
                values[name] = reader.number(spec[name], f"{field}.{name}", _OBSTACLE_RANGES[name],
                                             allow_inf=name == "length")
        parsed.append((kind, values))
    return parsed


def _parse_name(reader: _Reader, data: dict, source: str) -> str:
    if "name" not in data:
        stem = os.path.splitext(os.path.basename(source))[0]
        name = re.sub(r"[^A-Za-z0-9._ -]", "_", stem).lstrip(". ")[:MAX_NAME_LENGTH].rstrip(" ")
        return name or "scenario"
    name = reader.string(data["name"], "name")
    if not (len(name) <= MAX_NAME_LENGTH and _NAME_PATTERN.fullmatch(name)):
        length = f" ({len(name)} characters)" if len(name) > MAX_NAME_LENGTH else ""
        reader.fail("name", f"must be {_NAME_RULE}, got {_show(name)}{length}")
    return name


def _check_work(reader: _Reader, num_steps: int, num_obstacles: int, what: str) -> None:
    work = num_steps * (1 + num_obstacles)
    if work > MAX_WORK:
        reader.fail("num_steps", f"{what}{num_steps} control periods x (1 + {num_obstacles} obstacles) = {work} "
                                 f"is more than {_bound(MAX_WORK)} (a bound on one rollout's work and memory)")


def parse_scenario(data: Any, source: str = "<scenario>") -> TuningSetup:
    """Validates a decoded scenario object and builds the scenario, uncertainty and weights.

    Every field is checked (type, range) in plain Python before anything is
    built with JAX; then :meth:`jneedle.scenarios.Scenario.check` checks the
    fields together.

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
    values = {}
    for name in _NEEDLE_REQUIRED + tuple(_NEEDLE_OPTIONAL):
        values[name] = reader.number(needle.get(name, _NEEDLE_OPTIONAL.get(name)), f"needle.{name}",
                                     _NEEDLE_RANGES[name], note=_NEEDLE_NOTES.get(name, ""))
    name = _parse_name(reader, data, source)
    target = reader.vector(data["target"], "target")
    path_spec = None
    if "path" in data:
        if "entry" in data:
            reader.fail("entry", "give either `path` (the needle enters at its first point) or `entry`, not both")
        path_spec = _path_values(reader, data["path"])
        kind, path_values = path_spec
        entry = path_values["control_points"][0] if kind == "bezier" else path_values["start"]
    else:
        entry = reader.vector(data.get("entry", [0.0, 0.0, 0.0]), "entry")
        if np.linalg.norm(target - entry) == 0:
            reader.fail("target", "coincides with the entry point")
    target_depth = reader.number(data.get("target_depth", float(target[0])), "target_depth", _DEPTH_RANGE)
    obstacle_specs = _obstacle_values(reader, data["obstacles"])
    num_steps = reader.integer(data["num_steps"], "num_steps", _STEPS_RANGE) if "num_steps" in data else None

    uncertainty_fields = [f.name for f in dataclasses.fields(tuning.Uncertainty)]
    spec = reader.mapping(data.get("uncertainty", {}), "uncertainty", (), tuple(uncertainty_fields))
    uncertainty = {name: reader.number(value, f"uncertainty.{name}", _UNCERTAINTY_RANGES.get(name, _Range(0, 1e6)))
                   for name, value in spec.items()}
    weight_fields = [f.name for f in dataclasses.fields(objectives.LossWeights)]
    spec = reader.mapping(data.get("weights", {}), "weights", (), tuple(weight_fields))
    weights = {name: reader.number(value, f"weights.{name}", _WEIGHT_RANGES.get(name, _WEIGHT_DEFAULT_RANGE))
               for name, value in spec.items()}

    def default_steps() -> int:
        return scenarios.required_steps(values["theta0"], target_depth - entry[0], values["kappa"], values["v"],
                                        values["dt"])

    if num_steps is not None:
        _check_work(reader, num_steps, len(obstacle_specs), "")
    else:
        try:
            steps = default_steps()
        except ValueError:  # an unreachable depth: Scenario.check says so, below
            steps = 0
        except (ZeroDivisionError, OverflowError):  # not within the ranges above; kept for safety
            steps = MAX_STEPS + 1
        if steps > MAX_STEPS:
            reader.fail("num_steps", f"the default (enough control periods of dt = {values['dt']:g} s at v = "
                                     f"{values['v']:g} mm/s to reach target_depth = {target_depth:g} mm, plus 10 %) "
                                     f"is {steps}, more than {MAX_STEPS}: use a larger dt or a shallower depth")
        _check_work(reader, max(steps, 1), len(obstacle_specs), "the default ")

    # Every field is valid: build the JAX-backed objects and check them together.
    from jneedle import obstacles as obstacle_types

    q0 = np.concatenate([entry, [values["phi0"], values["theta0"]]])
    if path_spec is not None:
        path = _build_path(reader, *path_spec)
    else:
        path = tuning.straight_bezier(q0, target)
    built = tuple({"sphere": obstacle_types.Sphere, "cylinder": obstacle_types.Cylinder}[kind](**fields)
                  for kind, fields in obstacle_specs)
    scenario = scenarios.Scenario(
        name=name, path=path, q0=q0, kappa=values["kappa"], kappa_hat=values["kappa_hat"], v=values["v"],
        dt=values["dt"], omega_max=values["omega_max"], k1=values["k1"], k2=values["k2"], target=target,
        target_depth=target_depth, obstacles=built)
    try:
        # The checks across fields (entry, target, obstacles, reachable depth)
        # are the Scenario's own; here they name the file too.
        scenario.check()
    except scenarios.ScenarioError as error:
        reader.fail(error.field, error.reason)
    scenario = dataclasses.replace(scenario, num_steps=default_steps() if num_steps is None else num_steps)
    return TuningSetup(scenario=scenario, uncertainty=tuning.Uncertainty(**uncertainty),
                       weights=objectives.LossWeights(**weights), path_given=path_spec is not None)


def _describe_os_error(error: Exception) -> str:
    return getattr(error, "strerror", None) or str(error) or type(error).__name__


def load_scenario(filename: str | os.PathLike) -> TuningSetup:
    """Reads and validates a scenario file (schema and allowed ranges in the module docstring).

    Raises:
        ScenarioFileError: one line: a missing, unreadable or non-regular file, one over
            :data:`MAX_FILE_BYTES`, one that is not UTF-8, invalid JSON (with line and
            column), or any invalid field (named).
    """
    source = os.fspath(filename)
    shown = _clean(str(source))

    def fail(message: str) -> None:
        raise ScenarioFileError(_clean(f"{shown}: {message}"))

    try:
        info = os.stat(source)
    except (OSError, ValueError) as error:  # ValueError: an embedded NUL in the name
        fail(f"cannot read the scenario file ({_describe_os_error(error)})")
    if stat.S_ISDIR(info.st_mode):
        fail("cannot read the scenario file (it is a directory)")
    if not stat.S_ISREG(info.st_mode):
        fail("cannot read the scenario file (not a regular file)")
    if info.st_size > MAX_FILE_BYTES:
        fail(f"the file is too large for a scenario file ({info.st_size} bytes, at most {MAX_FILE_BYTES})")
    try:
        with open(source, "rb") as handle:
            raw = handle.read(MAX_FILE_BYTES + 1)
    except OSError as error:
        fail(f"cannot read the scenario file ({_describe_os_error(error)})")
    if len(raw) > MAX_FILE_BYTES:
        fail(f"the file is too large for a scenario file (more than {MAX_FILE_BYTES} bytes)")
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")) or b"\x00" in raw:
        fail("the file is not UTF-8 JSON (it contains NUL bytes or a UTF-16 byte-order mark: UTF-16 or binary "
             "data?); save it as UTF-8")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        fail(f"the file is not UTF-8 JSON (byte 0x{raw[error.start]:02x} at offset {error.start} is not valid "
             f"UTF-8: Latin-1 or binary data?); save it as UTF-8")
    try:
        data = json.loads(text, object_pairs_hook=_Object, parse_int=_parse_int, parse_float=_parse_float,
                          parse_constant=_parse_constant)
    except json.JSONDecodeError as error:
        fail(f"invalid JSON at line {error.lineno}, column {error.colno}: {error.msg}")
    except RecursionError:
        fail("the file is nested too deeply to read (the schema needs 4 levels)")
    return parse_scenario(data, source)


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
