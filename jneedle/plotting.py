"""Figures of closed-loop rollouts and tuning runs (matplotlib, imported lazily).

Functions return a ``matplotlib.figure.Figure`` (or draw on an axes given to
them); saving is the caller's job (scripts write files, the library does not).

Spatial panels are to scale: the 2D views (y and z against the depth x) have
equal aspect and the 3D view a box aspect equal to its data ranges, so a
sphere is a circle and a ball. Where a panel must exaggerate an axis (a
lateral offset of 0.1 mm against 140 mm of depth, an error against depth),
its axis label says by how much. Each obstacle is drawn as its true
projection on each panel's plane (:func:`projected_outline`), with the
safety margin (:attr:`jneedle.objectives.LossWeights.margin`) as a band
around it.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Mapping, Sequence

import numpy as np

from jneedle.closed_loop import Trajectory
from jneedle.metrics import depth_parameter, lateral_errors
from jneedle.objectives import WEIGHTED_TERMS, LossWeights
from jneedle.paths import Path

__all__ = ["distance_bands", "plot_distance_bands", "plot_loss_history", "plot_rollout", "plot_tuning",
           "projected_outline"]

#: The default safety margin drawn around obstacles (mm): :class:`~jneedle.objectives.LossWeights`' default.
DEFAULT_MARGIN = float(LossWeights().margin)

#: The weighted terms in the order the tuning script's progress line prints them.
_CONSOLE_ORDER = ("tracking", "target", "clearance_penalty", "reach", "alignment_penalty", "effort", "saturation",
                  "curvature")

#: Panel planes: name of the lateral axis -> state index.
_LATERAL = {"y": 1, "z": 2}

_OBSTACLE_COLOUR = "tab:red"
_RUN_COLOURS = ("tab:gray", "tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown")

#: A lateral extent below this fraction of the depth range is exaggerated (and labelled) rather than drawn to scale.
_TO_SCALE_FRACTION = 0.02


# ----------------------------------------------------------------------------------------------------------------
# Geometry: outlines of obstacles projected on a panel's plane.


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise vertices of the convex hull of ``points`` ``(n, 2)`` (Andrew's monotone chain)."""
    points = np.unique(np.asarray(points, float), axis=0)
    if len(points) <= 2:
        return points

    def chain(sequence):
        out: list = []
        for p in sequence:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = chain(points), chain(points[::-1])
    return np.array(lower[:-1] + upper[:-1])


def _clip_to_box(polygon: np.ndarray, box: Sequence[float]) -> np.ndarray:
    """A convex polygon ``(n, 2)`` clipped to ``box = (x_min, x_max, y_min, y_max)`` (Sutherland-Hodgman)."""
    x_min, x_max, y_min, y_max = box
    for axis, bound, sign in ((0, x_min, 1.0), (0, x_max, -1.0), (1, y_min, 1.0), (1, y_max, -1.0)):
        if len(polygon) == 0:
            break
        inside = sign * (polygon[:, axis] - bound)
        out = []
        for i in range(len(polygon)):
            j = (i + 1) % len(polygon)
            if inside[i] >= 0:
                out.append(polygon[i])
            if (inside[i] >= 0) != (inside[j] >= 0):
                out.append(polygon[i] + (polygon[j] - polygon[i]) * inside[i] / (inside[i] - inside[j]))
        polygon = np.array(out, float).reshape(-1, 2)
    return polygon


def _offset(polygon: np.ndarray, margin: float, num: int) -> np.ndarray:
    """The convex ``polygon`` grown by ``margin`` (its Minkowski sum with a disk), as a polygon."""
    if margin <= 0 or len(polygon) == 0:
        return polygon
    angles = np.linspace(0, 2 * np.pi, num, endpoint=False)
    normals = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    support = polygon[np.argmax(normals @ polygon.T, axis=1)] + margin * normals
    # The translated edges, exactly: both ends of each edge moved along its outward normal.
    edges = np.roll(polygon, -1, axis=0) - polygon
    lengths = np.linalg.norm(edges, axis=1, keepdims=True)
    edge_normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1) / np.where(lengths > 0, lengths, 1.0)
    moved = np.concatenate([polygon + margin * edge_normals, np.roll(polygon, -1, axis=0) + margin * edge_normals])
    return _convex_hull(np.concatenate([support, moved[np.repeat(lengths[:, 0] > 0, 2)]]))


def _is_cylinder(obstacle: Any) -> bool:
    return hasattr(obstacle, "axis")


def _unit(vector) -> np.ndarray:
    vector = np.asarray(vector, float)
    return vector / np.linalg.norm(vector)


def _perpendiculars(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to the unit ``axis`` and to each other."""
    helper = np.eye(3)[np.argmin(np.abs(axis))]
    first = _unit(np.cross(axis, helper))
    return first, np.cross(axis, first)


def projected_outline(obstacle: Any, plane: Sequence[int] = (0, 1), *, margin: float = 0.0,
                      box: Sequence[float] | None = None, num: int = 256) -> np.ndarray:
    """The outline of an obstacle's orthographic projection on a coordinate plane.

    A sphere projects to a circle; a finite cylinder to the convex hull of its
    two end disks' ellipses (a rectangle with elliptic ends, a circle when its
    axis is normal to the plane); an infinite cylinder to a band, clipped to
    ``box``. With ``margin`` the outline is that of every point within
    ``margin`` of the obstacle (its projection grown by ``margin``). Vertices
    lie on the true outline, so the polygon is inscribed: within about
    ``r (pi / num)^2 / 2`` of it.

    Args:
        obstacle: a :class:`~jneedle.obstacles.Sphere` or :class:`~jneedle.obstacles.Cylinder`
            (anything with ``center``, ``radius`` and, for a cylinder, ``axis`` and ``length``).
        plane: the two coordinate indices of the panel (0 = x, 1 = y, 2 = z), horizontal first.
        margin: distance added around the obstacle (mm), >= 0.
        box: ``(h_min, h_max, v_min, v_max)`` panel limits (mm) that an infinite
            cylinder is clipped to; required for one, optional (a clip) otherwise.
        num: points per circle or ellipse.

    Returns:
        ``(K, 2)`` counter-clockwise vertices (mm) in the panel's coordinates;
        empty when the projection misses ``box``.

    Raises:
        ValueError: an infinite cylinder without ``box``, a negative margin or a bad plane.
    """
    plane = tuple(int(k) for k in plane)
    if len(plane) != 2 or plane[0] == plane[1] or not set(plane) <= {0, 1, 2}:
        raise ValueError(f"projected_outline: `plane` must be two different indices of x, y, z, got {plane!r}.")
    if not (margin >= 0 and math.isfinite(margin)):
        raise ValueError(f"projected_outline: `margin` must be finite and >= 0 (mm), got {margin!r}.")
    center, radius = np.asarray(obstacle.center, float), float(obstacle.radius)
    projection = np.eye(3)[list(plane)]  # (2, 3) rows: the panel's axes
    angles = np.linspace(0, 2 * np.pi, num, endpoint=False)
    circle = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    if not _is_cylinder(obstacle):
        outline = projection @ center + (radius + margin) * circle
        return outline if box is None else _clip_to_box(outline, box)
    axis = _unit(obstacle.axis)
    length = float(obstacle.length)
    if math.isfinite(length):
        half = 0.5 * length
    else:
        if box is None:
            raise ValueError("projected_outline: an infinite cylinder needs `box`, the panel limits it is clipped to.")
        shadow = np.linalg.norm(projection @ axis)
        corners = np.array([[box[0], box[2]], [box[0], box[3]], [box[1], box[2]], [box[1], box[3]]])
        reach = np.max(np.linalg.norm(corners - projection @ center, axis=1)) + radius + margin
        half = 0.0 if shadow < 1e-12 else reach / shadow + radius
    first, second = _perpendiculars(axis)
    ellipse = radius * (circle[:, :1] * (projection @ first) + circle[:, 1:] * (projection @ second))
    ends = [projection @ (center + sign * half * axis) for sign in (-1.0, 1.0)]
    outline = _offset(_convex_hull(np.concatenate([end + ellipse for end in ends])), margin, num)
    return outline if box is None else _clip_to_box(outline, box)


def _obstacle_bounds(obstacle: Any, margin: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Axis-aligned bounds ``(low, high)`` (mm) of a finite obstacle grown by ``margin``; None if infinite."""
    center, radius = np.asarray(obstacle.center, float), float(obstacle.radius)
    if not _is_cylinder(obstacle):
        extent = np.full(3, radius + margin)
    elif math.isfinite(float(obstacle.length)):
        axis = _unit(obstacle.axis)
        extent = 0.5 * float(obstacle.length) * np.abs(axis) + radius * np.sqrt(np.clip(1 - axis**2, 0, 1)) + margin
    else:
        return None
    return center - extent, center + extent


def _line_in_box(point: np.ndarray, direction: np.ndarray, low: np.ndarray, high: np.ndarray):
    """The parameter interval ``(t0, t1)`` of ``point + t direction`` inside the box; None if it misses."""
    t0, t1 = -np.inf, np.inf
    for k in range(3):
        if abs(direction[k]) < 1e-12:
            if not low[k] <= point[k] <= high[k]:
                return None
            continue
        a, b = sorted(((low[k] - point[k]) / direction[k], (high[k] - point[k]) / direction[k]))
        t0, t1 = max(t0, a), min(t1, b)
    return (t0, t1) if t0 < t1 else None


# ----------------------------------------------------------------------------------------------------------------
# Panels.


def _content_bounds(points: Sequence[np.ndarray], obstacles: Sequence[Any], margin: float):
    """``(low, high)`` ``(3,)`` of the finite points and of the finite obstacles grown by ``margin`` (mm)."""
    chunks = [np.asarray(p, float).reshape(-1, 3) for p in points if np.size(p)]
    data = np.concatenate(chunks) if chunks else np.zeros((1, 3))
    data = data[np.all(np.isfinite(data), axis=1)]
    if not len(data):
        data = np.zeros((1, 3))
    low, high = data.min(axis=0), data.max(axis=0)
    for obstacle in obstacles:
        bounds = _obstacle_bounds(obstacle, margin)
        if bounds is not None:
            low, high = np.minimum(low, bounds[0]), np.maximum(high, bounds[1])
    return low, high


def _padded(low: float, high: float, span: float, fraction: float = 0.04) -> tuple[float, float]:
    pad = fraction * span if span > 0 else 1.0
    return low - pad, high + pad


def _setup_plane(ax, k: int, low: np.ndarray, high: np.ndarray, to_scale: bool | None) -> bool:
    """Limits of a depth-against-lateral panel (x horizontal, coordinate ``k`` vertical); returns whether to scale.

    A panel to scale gets equal aspect once the layout is done (:func:`_finish_planes`).
    """
    depth_span, lateral_span = high[0] - low[0], high[k] - low[k]
    if to_scale is None:
        to_scale = lateral_span >= _TO_SCALE_FRACTION * depth_span
    span = max(depth_span, lateral_span) if to_scale else None
    ax.set_xlim(*_padded(low[0], high[0], span or depth_span))
    ax.set_ylim(*_padded(low[k], high[k], span or max(lateral_span, 1e-9 * max(depth_span, 1.0))))
    return bool(to_scale)


def _equal_scale(ax) -> None:
    """Grows one of the panel's limits so that a mm is as long across as up, and keeps it so (aspect 1)."""
    figure = ax.get_figure()
    width, height = figure.get_size_inches()
    position = ax.get_position()
    width, height = position.width * width, position.height * height
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    per_inch = max((x1 - x0) / width, (y1 - y0) / height)
    middle_x, middle_y = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    ax.set_xlim(middle_x - 0.5 * per_inch * width, middle_x + 0.5 * per_inch * width)
    ax.set_ylim(middle_y - 0.5 * per_inch * height, middle_y + 0.5 * per_inch * height)
    ax.set_aspect("equal", adjustable="box")


def _clip_box(ax) -> tuple[float, float, float, float]:
    """The panel's limits, grown so that any later equal-aspect expansion stays inside (mm)."""
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    grow = 2.0 * max(x1 - x0, y1 - y0)
    return x0 - grow, x1 + grow, y0 - grow, y1 + grow


def _draw_obstacles_2d(ax, k: int, obstacles: Sequence[Any], margin: float) -> None:
    """Each obstacle's projection on the (x, coordinate ``k``) panel, and its margin band."""
    from matplotlib.patches import Polygon

    box = _clip_box(ax)
    for index, obstacle in enumerate(obstacles):
        outline = projected_outline(obstacle, (0, k), box=box)
        if len(outline) >= 3:
            ax.add_patch(Polygon(outline, closed=True, facecolor=_OBSTACLE_COLOUR, edgecolor=_OBSTACLE_COLOUR,
                                 alpha=0.4, lw=0.8, zorder=1.5, label="obstacle" if index == 0 else None))
        if margin and margin > 0:
            ring = projected_outline(obstacle, (0, k), margin=margin, box=box)
            if len(ring) >= 3:
                ax.add_patch(Polygon(ring, closed=True, facecolor=_OBSTACLE_COLOUR, alpha=0.1, lw=0, zorder=1.4,
                                     label=f"safety margin {margin:g} mm" if index == 0 else None))
                ax.add_patch(Polygon(ring, closed=True, fill=False, edgecolor=_OBSTACLE_COLOUR, ls="--", lw=0.7,
                                     zorder=1.4))


def _draw_obstacles_3d(ax, obstacles: Sequence[Any], low: np.ndarray, high: np.ndarray, n: int = 24) -> None:
    """Surfaces of the obstacles; infinite cylinders cut to the box ``[low, high]`` (mm)."""
    for obstacle in obstacles:
        center, radius = np.asarray(obstacle.center, float), float(obstacle.radius)
        angles = np.linspace(0, 2 * np.pi, n)
        if _is_cylinder(obstacle):
            axis = _unit(obstacle.axis)
            first, second = _perpendiculars(axis)
            if math.isfinite(float(obstacle.length)):
                interval = (-0.5 * float(obstacle.length), 0.5 * float(obstacle.length))
            else:
                interval = _line_in_box(center, axis, low - radius, high + radius)
                if interval is None:
                    continue
            ring = np.cos(angles)[None, :, None] * first + np.sin(angles)[None, :, None] * second  # (1, n, 3)
            heights = np.array(interval)[:, None, None] * axis  # (2, 1, 3)
            side = center + heights + radius * ring
            surfaces = [side]
            if math.isfinite(float(obstacle.length)):
                radii = np.array([0.0, radius])[:, None, None]
                surfaces += [center + height + radii * ring for height in heights]
        else:
            u, v = np.meshgrid(angles, np.linspace(0, np.pi, n))
            surfaces = [center + radius * np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], -1)]
        for surface in surfaces:
            ax.plot_surface(surface[..., 0], surface[..., 1], surface[..., 2], color=_OBSTACLE_COLOUR, alpha=0.35,
                            linewidth=0, shade=True)


def _setup_3d(ax, low: np.ndarray, high: np.ndarray, min_fraction: float = 0.15, zoom: float = 1.1,
              elev: float = 22.0, azim: float = -70.0) -> None:
    """Limits around ``[low, high]`` and a box aspect equal to their ranges: the 3D view is to scale."""
    span = float(np.max(high - low)) or 1.0
    middle, half = 0.5 * (low + high), 0.5 * np.maximum(high - low, min_fraction * span) + 0.03 * span
    lower, upper = middle - half, middle + half
    ax.set_xlim(lower[0], upper[0])
    ax.set_ylim(lower[1], upper[1])
    ax.set_zlim(lower[2], upper[2])
    ax.set_box_aspect(tuple(upper - lower), zoom=zoom)
    ax.view_init(elev=elev, azim=azim)
    from matplotlib.ticker import MaxNLocator

    for axis, extent in zip((ax.xaxis, ax.yaxis, ax.zaxis), upper - lower):
        axis.set_major_locator(MaxNLocator(nbins=max(2, int(round(7 * extent / np.max(upper - lower)))),
                                           steps=[1, 2, 5, 10]))
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")


def _exaggeration(ax) -> float:
    """How many times the vertical scale (mm per inch) of a panel is stretched relative to the horizontal."""
    figure = ax.get_figure()
    width, height = figure.get_size_inches()
    position = ax.get_position()
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    return ((x1 - x0) / (position.width * width)) / ((y1 - y0) / (position.height * height))


def _not_to_scale(label: str, factor: float) -> str:
    return f"{label}\nnot to scale: vertical \u00d7{factor:,.0f}" if factor >= 10 else \
        f"{label}\nnot to scale: vertical \u00d7{factor:.2g}"


def _provisional_label(ax, label: str) -> None:
    """A label as long as the final one, so that the layout leaves room for it."""
    ax.set_ylabel(_not_to_scale(label, 1000.0))


def _finish_planes(panels: Sequence[tuple[Any, str, bool]]) -> None:
    """After the layout: panels to scale get equal aspect, the others a label saying how much they exaggerate."""
    for ax, label, to_scale in panels:
        if to_scale:
            _equal_scale(ax)
        else:
            ax.set_ylabel(_not_to_scale(label, _exaggeration(ax)))


# ----------------------------------------------------------------------------------------------------------------
# Key numbers.

#: Known keys of a numbers dict: (label with unit, kind) where kind is "mm", "rate", "gain1", "gain2" or "".
_NUMBERS = {
    "k1": ("k1 (1/mm^2)", ""), "k2": ("k2 (1/mm)", ""),
    "rmse": ("RMSE (mm)", "mm"), "rmse_mean": ("RMSE, mean (mm)", "mm"), "rmse_worst": ("RMSE, worst (mm)", "mm"),
    "target_error": ("target error (mm)", "mm"), "target_error_mean": ("target error, mean (mm)", "mm"),
    "target_error_median": ("target error, median (mm)", "mm"),
    "target_error_worst": ("target error, worst (mm)", "mm"),
    "clearance": ("worst clearance (mm)", "mm"), "clearance_min": ("worst clearance (mm)", "mm"),
    "clearance_mean": ("clearance, mean (mm)", "mm"),
    "max_abs_e_y": ("max |e_y| (mm)", "mm"), "max_abs_e_z": ("max |e_z| (mm)", "mm"),
    "max_abs_e_y_mean": ("max |e_y|, mean (mm)", "mm"), "max_abs_e_z_mean": ("max |e_z|, mean (mm)", "mm"),
    "success_rate": ("success", "rate"), "reached_rate": ("reached target", "rate"),
    "collided_rate": ("collided", "rate"), "margin_violated_rate": ("margin violated", "rate"),
    "saturated_fraction": ("time saturated", "rate"), "saturated_fraction_mean": ("time saturated, mean", "rate"),
    "objective": ("objective", ""), "objective_mean": ("objective, mean", ""), "needles": ("needles", ""),
}


def _format_value(value: Any, kind: str) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    try:
        value = float(value)
    except (TypeError, ValueError):
        return str(value)
    if kind == "rate" and math.isfinite(value):
        return f"{100 * value:.3g} %"
    return f"{value:.4g}"


def _number_rows(numbers: Mapping[str, Any]) -> list[tuple[str, Any, str]]:
    """``(label, value, kind)`` of each entry, known keys first in their order."""
    known = [key for key in _NUMBERS if key in numbers]
    rest = [key for key in numbers if key not in _NUMBERS]
    return ([(_NUMBERS[key][0], numbers[key], _NUMBERS[key][1]) for key in known]
            + [(key, numbers[key], "") for key in rest])


def _numbers_table(numbers: Mapping[str, Any]) -> str:
    """A monospace table: a flat dict gives ``label  value`` lines; a dict of dicts one column per entry."""
    if not numbers:
        return ""
    if all(isinstance(value, Mapping) for value in numbers.values()):
        columns = list(numbers)
        labels: dict[str, str] = {}
        kinds: dict[str, str] = {}
        for column in columns:
            for label, _, kind in _number_rows(numbers[column]):
                labels.setdefault(label, label)
                kinds.setdefault(label, kind)
        cells = {column: {label: _format_value(value, kind) for label, value, kind in _number_rows(numbers[column])}
                 for column in columns}
        width = max(len(label) for label in labels)
        widths = [max(len(column), *(len(cell) for cell in cells[column].values())) for column in columns]
        lines = [" " * width + "".join(f"  {column:>{w}s}" for column, w in zip(columns, widths))]
        for label in labels:
            lines.append(f"{label:<{width}s}" + "".join(f"  {cells[column].get(label, '-'):>{w}s}"
                                                        for column, w in zip(columns, widths)))
        return "\n".join(lines)
    rows = [(label, _format_value(value, kind)) for label, value, kind in _number_rows(numbers)]
    width = max(len(label) for label, _ in rows)
    return "\n".join(f"{label:<{width}s}  {value}" for label, value in rows)


def _member_text(member: Any) -> str:
    if member is None:
        return ""
    if isinstance(member, (int, np.integer)):
        return f"ensemble member {int(member)}"
    return str(member)


# ----------------------------------------------------------------------------------------------------------------
# Distance to the path against depth, over an ensemble.


def distance_bands(depth, distance, active=None, *, bins: int | Sequence[float] = 60,
                   percentiles: Sequence[float] = (5.0, 95.0), statistic: str = "max") -> dict[str, np.ndarray]:
    """Median and percentile band over needles of the distance to the path, at common depth bins.

    Each needle contributes one value per depth bin it has active rows in:
    the ``statistic`` (``"max"``, ``"mean"`` or ``"rms"``) of its distance over
    those rows; the median and the percentiles are then taken over the
    needles with a value in that bin (NumPy's ``median`` and ``percentile``,
    linear interpolation).

    Args:
        depth: ``(B, N)`` or ``(N,)`` tip depth x of each row (mm).
        distance: same shape, the tip's distance to the path (mm), e.g. ``Trajectory.distance``.
        active: same shape, bool: rows that count (``Trajectory.active``); default all.
            Rows with a non-finite depth or distance never count.
        bins: number of equal bins over the active depth range, or the bin edges (mm, increasing).
        percentiles: the band's lower and upper percentiles (in [0, 100]).
        statistic: the per-needle value in a bin.

    Returns:
        dict of NumPy arrays: ``edges`` ``(M + 1,)`` and ``centers`` ``(M,)``
        (mm), ``median``, ``low``, ``high`` ``(M,)`` (mm; NaN where no needle
        has a row) and ``count`` ``(M,)``, the needles with a value in each bin.

    Raises:
        ValueError: shapes that differ, a bad ``statistic``, ``percentiles`` or ``bins``.
    """
    depth, distance = np.atleast_2d(np.asarray(depth, float)), np.atleast_2d(np.asarray(distance, float))
    active = np.ones(depth.shape, bool) if active is None else np.atleast_2d(np.asarray(active, bool))
    if not depth.shape == distance.shape == active.shape or depth.ndim != 2:
        raise ValueError(f"distance_bands: `depth`, `distance` and `active` must have one shape (B, N) or (N,), got "
                         f"{depth.shape}, {distance.shape} and {active.shape}.")
    if statistic not in ("max", "mean", "rms"):
        raise ValueError(f"distance_bands: `statistic` must be 'max', 'mean' or 'rms', got {statistic!r}.")
    low_q, high_q = (float(q) for q in percentiles)
    if not 0 <= low_q <= high_q <= 100:
        raise ValueError(f"distance_bands: `percentiles` must be (low, high) in [0, 100], got {percentiles!r}.")
    valid = active & np.isfinite(depth) & np.isfinite(distance)
    if np.ndim(bins) == 0:
        if int(bins) < 1:
            raise ValueError(f"distance_bands: `bins` must be >= 1 or the edges, got {bins!r}.")
        values = depth[valid]
        first, last = (values.min(), values.max()) if values.size else (0.0, 1.0)
        edges = np.linspace(first, last if last > first else first + 1.0, int(bins) + 1)
    else:
        edges = np.asarray(bins, float)
        if edges.ndim != 1 or len(edges) < 2 or not np.all(np.diff(edges) > 0):
            raise ValueError("distance_bands: bin edges must be a 1D increasing array of at least 2 depths (mm).")
    count_bins = len(edges) - 1
    index = np.searchsorted(edges, depth, side="right") - 1
    index = np.where(depth == edges[-1], count_bins - 1, index)
    valid &= (index >= 0) & (index < count_bins)
    needle = np.broadcast_to(np.arange(depth.shape[0])[:, None], depth.shape)
    where = (needle[valid], index[valid])
    rows = np.zeros((depth.shape[0], count_bins))
    np.add.at(rows, where, 1.0)
    if statistic == "max":
        per_needle = np.full(rows.shape, -np.inf)
        np.maximum.at(per_needle, where, distance[valid])
    else:
        sums = np.zeros(rows.shape)
        np.add.at(sums, where, distance[valid] if statistic == "mean" else distance[valid] ** 2)
        with np.errstate(invalid="ignore", divide="ignore"):
            per_needle = sums / rows
        if statistic == "rms":
            per_needle = np.sqrt(per_needle)
    median, low, high = (np.full(count_bins, np.nan) for _ in range(3))
    count = np.sum(rows > 0, axis=0)
    for b in np.flatnonzero(count):
        values = per_needle[rows[:, b] > 0, b]
        median[b] = np.median(values)
        low[b], high[b] = np.percentile(values, [low_q, high_q])
    return {"edges": edges, "centers": 0.5 * (edges[1:] + edges[:-1]), "median": median, "low": low, "high": high,
            "count": count}


def plot_distance_bands(ax, depth, distance, label: str, *, active=None, bins: int | Sequence[float] = 60,
                        percentiles: Sequence[float] = (5.0, 95.0), statistic: str = "max", color: Any = None,
                        alpha: float = 0.25) -> dict[str, np.ndarray]:
    """Draws the ensemble's median distance to the path against depth, with its percentile band.

    See :func:`distance_bands` for the arguments and the returned numbers.
    The median is a line labelled ``"{label}: median"``, the band a shaded
    area labelled ``"{label}: 5-95 % of needles"``; the axis labels are set
    if empty.

    Args:
        ax: a matplotlib 2D axes.
        label: the ensemble's name in the legend.
        color: line and band colour (matplotlib's next one if None).
        alpha: the band's opacity.
    """
    bands = distance_bands(depth, distance, active, bins=bins, percentiles=percentiles, statistic=statistic)
    line, = ax.plot(bands["centers"], bands["median"], color=color, lw=1.6, zorder=3, label=f"{label}: median")
    low_q, high_q = percentiles
    ax.fill_between(bands["centers"], bands["low"], bands["high"], color=line.get_color(), alpha=alpha, lw=0,
                    zorder=2, label=f"{label}: {low_q:g}-{high_q:g} % of needles")
    if not ax.get_xlabel():
        ax.set_xlabel("depth x (mm)")
    if not ax.get_ylabel():
        ax.set_ylabel(f"distance to path, {statistic} per depth bin (mm)")
    return bands


# ----------------------------------------------------------------------------------------------------------------
# Figures.


def _rolling_mean(values: np.ndarray, half: int) -> np.ndarray:
    """Centred moving average over ``2 half + 1`` samples (fewer at the ends)."""
    if half <= 0 or len(values) == 0:
        return values.astype(float)
    sums = np.concatenate([[0.0], np.cumsum(values, dtype=float)])
    index = np.arange(len(values))
    lo, hi = np.maximum(index - half, 0), np.minimum(index + half + 1, len(values))
    return (sums[hi] - sums[lo]) / (hi - lo)


def plot_rollout(path: Path, trajectory: Trajectory, *, title: str = "", obstacles: Sequence[Any] = (),
                 omega_max: float | None = None, margin: float | None = DEFAULT_MARGIN,
                 numbers: Mapping[str, Any] | None = None, member: int | str | None = None,
                 omega_window: float = 1.0, to_scale: bool | None = None):
    """One needle (Fig. 4 style): y and z against depth, a 3D view, omega over time, errors against depth.

    The desired path is drawn over the needle. The y and z panels are to
    scale (equal aspect) unless the lateral extent is under 2 % of the depth
    (the straight line), where the label says how much the vertical is
    stretched; the 3D view is always to scale. The bang-bang omega is shown
    as its rolling mean (its duty: ``omega_max`` times the fraction of time
    at ``+omega_max`` less that at ``-omega_max``) and the rolling mean of
    ``|omega|`` (how much it spins), with the raw command faint behind.

    Args:
        path: the desired path.
        trajectory: one (unbatched) :class:`~jneedle.closed_loop.Trajectory`.
        title: figure title.
        obstacles: spheres and cylinders, drawn as their projections.
        omega_max: draws the rotation limit on the omega panel (rad/s).
        margin: safety margin drawn around each obstacle (mm); None or 0 for none.
        numbers: key numbers shown in a text box, e.g. ``{"k1": 100, "k2": 20,
            "rmse": 0.101, "target_error": 0.19, "clearance": 15.2}`` (mm; the
            keys of :func:`jneedle.evaluation.summarize` are known too).
        member: which ensemble member this is, added to the title (an int
            gives ``"ensemble member i"``, a string is shown as is).
        omega_window: width of omega's centred rolling mean (s; the odd number of rows nearest it).
        to_scale: force (True) or forbid (False) equal aspect in the y and z panels; None decides.
    """
    import jax
    import matplotlib.pyplot as plt

    margin = float(margin or 0.0)
    active = np.asarray(trajectory.active)
    states = np.asarray(trajectory.state)[active]
    time = np.asarray(trajectory.time)[active]
    omega = np.asarray(trajectory.omega)[active]
    e_y, e_z = (np.asarray(e)[active] for e in lateral_errors(path, trajectory))
    depth = states[:, 0]
    desired = np.asarray(jax.vmap(lambda x: path.point(depth_parameter(path, x)))(depth))
    samples = np.asarray(path.sample(300))

    fig = plt.figure(figsize=(15, 10))
    grid = fig.add_gridspec(3, 2, width_ratios=(1.6, 1))
    ax_y, ax_z = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[1, 0])
    ax_3d = fig.add_subplot(grid[2, 0], projection="3d")
    ax_w, ax_e = fig.add_subplot(grid[0, 1]), fig.add_subplot(grid[1, 1])
    ax_text = fig.add_subplot(grid[2, 1])
    ax_text.set_axis_off()
    low, high = _content_bounds([states[:, :3], desired, samples], obstacles, margin)
    planes = []
    for ax, name in ((ax_y, "y"), (ax_z, "z")):
        k = _LATERAL[name]
        ax.plot(depth, states[:, k], color="tab:blue", lw=0.8, zorder=2, label="needle tip")
        ax.plot(depth, desired[:, k], "k--", lw=1.3, zorder=4, label="desired path")
        scaled = _setup_plane(ax, k, low, high, to_scale)
        _draw_obstacles_2d(ax, k, obstacles, margin)
        ax.set_xlabel("depth x (mm)")
        ax.set_ylabel(f"{name} (mm)")
        if not scaled:
            _provisional_label(ax, f"{name} (mm)")
        ax.grid(alpha=0.3)
        planes.append((ax, f"{name} (mm)", scaled))
    _setup_3d(ax_3d, low, high, zoom=1.45)
    _draw_obstacles_3d(ax_3d, obstacles, *_limits_3d(ax_3d))
    ax_3d.plot(states[:, 0], states[:, 1], states[:, 2], color="tab:blue", lw=0.8, zorder=2)
    ax_3d.plot(samples[:, 0], samples[:, 1], samples[:, 2], "k--", lw=1.3, zorder=4)
    handles, labels = ax_y.get_legend_handles_labels()
    ax_text.legend(handles, labels, loc="upper left", fontsize=8, frameon=False)
    text = _numbers_table(numbers or {})
    if text:
        ax_text.text(0.0, 0.0, text, transform=ax_text.transAxes, va="bottom", ha="left", family="monospace",
                     fontsize=8.5, bbox=dict(boxstyle="round", facecolor="white", alpha=0.9, edgecolor="0.7"))

    step = float(np.median(np.diff(time))) if len(time) > 1 else 1.0
    half = int(round(omega_window / step / 2)) if step > 0 else 0  # window: 2 half + 1 samples
    ax_w.plot(time, omega, color="tab:green", lw=0.3, alpha=0.2, zorder=1, rasterized=True, label="omega (raw)")
    ax_w.plot(time, _rolling_mean(omega, half), color="tab:green", lw=1.4, zorder=3,
              label=f"omega, {omega_window:g} s rolling mean")
    ax_w.plot(time, _rolling_mean(np.abs(omega), half), color="k", lw=1.0, ls="-.", zorder=3,
              label=f"|omega|, {omega_window:g} s rolling mean")
    if omega_max is not None:
        for sign in (-1, 1):
            ax_w.axhline(sign * omega_max, color="gray", ls=":", lw=1, label="omega_max" if sign > 0 else None)
    ax_w.set_xlabel("time (s)")
    ax_w.set_ylabel("omega (rad/s)")
    ax_w.grid(alpha=0.3)
    ax_w.legend(fontsize=7, loc="lower left")
    ax_e.plot(depth, e_y, lw=0.6, alpha=0.7, zorder=2, label="e_y (same depth)")
    ax_e.plot(depth, e_z, lw=0.6, alpha=0.7, zorder=2, label="e_z (same depth)")
    ax_e.plot(depth, np.asarray(trajectory.distance)[active], "k", lw=0.8, zorder=3, label="|d| (closest point)")
    ax_e.set_xlabel("depth x (mm)")
    _provisional_label(ax_e, "tracking error (mm)")
    ax_e.grid(alpha=0.3)
    ax_e.legend(fontsize=7)
    heading = " | ".join(part for part in (title, _member_text(member)) if part)
    if heading:
        fig.suptitle(heading)
    fig.tight_layout()
    _finish_planes(planes + [(ax_e, "tracking error (mm)", False)])
    return fig


def _limits_3d(ax) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` ``(3,)`` limits of a 3D axes (mm)."""
    limits = np.array([ax.get_xlim(), ax.get_ylim(), ax.get_zlim()])
    return limits[:, 0], limits[:, 1]


def plot_tuning(runs: Sequence[tuple[str, Path, Trajectory]], *, obstacles: Sequence[Any] = (),
                target: Any = None, title: str = "", margin: float | None = DEFAULT_MARGIN,
                numbers: Mapping[str, Any] | None = None, max_needles: int | None = None,
                bins: int | Sequence[float] = 60, percentiles: Sequence[float] = (5.0, 95.0),
                statistic: str = "max", to_scale: bool | None = None):
    """Paths and needles before and after tuning: y and z against depth, 3D, distance to the path against depth.

    Each run's path is drawn (dashed) over its needles, the spatial panels to
    scale (see :func:`plot_rollout`), obstacles as their projections with the
    safety margin around them. The distance panel shows, per run, the median
    over needles and the 5-95 % band of each needle's largest distance to its
    path in each depth bin (:func:`plot_distance_bands`, over all the
    needles given, only active rows). The key numbers are a table beside
    the legend.

    Args:
        runs: ``(label, path, trajectories)`` per colour, trajectories batched
            ``(B, N + 1, ...)``; each member is drawn up to where it stopped.
        obstacles: spheres and cylinders to draw.
        target: ``(3,)`` target point (mm), drawn as a cross.
        title: figure title.
        margin: safety margin drawn around each obstacle (mm), the tuning's
            :attr:`~jneedle.objectives.LossWeights.margin`; None or 0 for none.
        numbers: key numbers: ``{run label: {"k1": ..., "k2": ..., "rmse_mean": ...,
            "target_error_mean": ..., "clearance_min": ..., "success_rate": ...}}``
            (one column per run; the keys of :func:`jneedle.evaluation.summarize`
            get labels and units, rates show as percent) or one flat dict.
        max_needles: needles drawn as lines per run (the first ones; default
            all); the distance bands use every needle.
        bins, percentiles, statistic: of the distance bands (:func:`distance_bands`).
        to_scale: force (True) or forbid (False) equal aspect in the y and z panels; None decides.
    """
    import matplotlib.pyplot as plt

    margin = float(margin or 0.0)
    fig = plt.figure(figsize=(15, 10.5))
    grid = fig.add_gridspec(3, 2, width_ratios=(1.5, 1))
    ax_y, ax_z, ax_d = (fig.add_subplot(grid[row, 0]) for row in range(3))
    ax_3d = fig.add_subplot(grid[:2, 1], projection="3d")
    ax_text = fig.add_subplot(grid[2, 1])
    ax_text.set_axis_off()
    target = None if target is None else np.asarray(target, float)

    data = []
    for index, (label, path, trajectories) in enumerate(runs):
        colour = _RUN_COLOURS[index % len(_RUN_COLOURS)]
        samples = np.asarray(path.sample(300))
        states, active = np.asarray(trajectories.state), np.asarray(trajectories.active)
        if states.ndim == 2:
            states, active = states[None], active[None]
        data.append((label, colour, samples, states, active, np.asarray(trajectories.distance).reshape(active.shape)))
    points = [samples for _, _, samples, _, _, _ in data]
    points += [states[..., :3][active] for _, _, _, states, active, _ in data]
    if target is not None:
        points.append(target)
    low, high = _content_bounds(points, obstacles, margin)

    planes = []
    for ax, name in ((ax_y, "y"), (ax_z, "z")):
        k = _LATERAL[name]
        for label, colour, samples, states, active, _ in data:
            for member in range(states.shape[0] if max_needles is None else min(max_needles, states.shape[0])):
                tip = states[member][active[member]]
                ax.plot(tip[:, 0], tip[:, k], color=colour, lw=0.5, alpha=0.6, zorder=2,
                        label=f"{label}: needles" if member == 0 else None)
            ax.plot(samples[:, 0], samples[:, k], "--", color=colour, lw=1.6, zorder=4,
                    path_effects=_halo(), label=f"{label}: path")
        scaled = _setup_plane(ax, k, low, high, to_scale)
        _draw_obstacles_2d(ax, k, obstacles, margin)
        if target is not None:
            ax.plot(target[0], target[k], "kx", ms=8, mew=1.5, zorder=5, label="target")
        ax.set_xlabel("depth x (mm)")
        ax.set_ylabel(f"{name} (mm)")
        if not scaled:
            _provisional_label(ax, f"{name} (mm)")
        ax.grid(alpha=0.3)
        planes.append((ax, f"{name} (mm)", scaled))

    _setup_3d(ax_3d, low, high, zoom=0.95)
    _draw_obstacles_3d(ax_3d, obstacles, *_limits_3d(ax_3d))
    for label, colour, samples, states, active, _ in data:
        for member in range(states.shape[0] if max_needles is None else min(max_needles, states.shape[0])):
            tip = states[member][active[member]]
            ax_3d.plot(tip[:, 0], tip[:, 1], tip[:, 2], color=colour, lw=0.5, alpha=0.6)
        ax_3d.plot(samples[:, 0], samples[:, 1], samples[:, 2], "--", color=colour, lw=1.6)
    if target is not None:
        ax_3d.scatter(*target, color="k", marker="x", s=40)

    if np.ndim(bins) == 0:  # common bins for every run, over every active row
        depths = [states[..., 0][active] for _, _, _, states, active, _ in data]
        depths = np.concatenate(depths) if depths else np.zeros(0)
        depths = depths[np.isfinite(depths)]
        edges = (np.linspace(depths.min(), max(depths.max(), depths.min() + 1e-9), int(bins) + 1) if depths.size
                 else int(bins))
    else:
        edges = bins
    for label, colour, _, states, active, distance in data:
        plot_distance_bands(ax_d, states[..., 0], distance, label, active=active, bins=edges,
                            percentiles=percentiles, statistic=statistic, color=colour)
    ax_d.set_xlabel("depth x (mm)")
    distance_label = f"distance to path (mm),\n{statistic} per needle and depth bin"
    _provisional_label(ax_d, distance_label)
    ax_d.set_ylim(bottom=0)
    ax_d.grid(alpha=0.3)
    ax_d.legend(fontsize=7, loc="upper left")

    handles, labels = ax_y.get_legend_handles_labels()
    ax_text.legend(handles, labels, loc="upper left", fontsize=8, ncol=2, frameon=False)
    text = _numbers_table(numbers or {})
    if text:
        ax_text.text(0.0, 0.0, text, transform=ax_text.transAxes, va="bottom", ha="left", family="monospace",
                     fontsize=8.5, bbox=dict(boxstyle="round", facecolor="white", alpha=0.9, edgecolor="0.7"))
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    _finish_planes(planes)
    ax_d.set_xlim(*_padded(low[0], high[0], high[0] - low[0]))  # the depth range of the content
    _finish_planes([(ax_d, distance_label, False)])
    return fig


def _halo():
    """A thin white outline, so a dashed path stays visible over the needles."""
    from matplotlib import patheffects

    return [patheffects.withStroke(linewidth=3.0, foreground="white", alpha=0.8)]


def _term_label(key: str) -> str:
    """The console's name of a history key: ``w_clearance_penalty`` -> ``clearance``."""
    name = key[2:] if key.startswith("w_") else key
    return WEIGHTED_TERMS.get(name, key)


def plot_loss_history(history: Sequence[Mapping[str, float]], terms: Sequence[str] = (), *, title: str = "",
                      validation: Sequence[Mapping[str, Any]] | None = None,
                      labels: Mapping[str, str] | None = None):
    """The total loss, each weighted term and the validation objective against the optimizer step (log scale).

    Terms are named as the tuning script's progress line names them
    (tracking, target, clearance, reach, alignment, effort, saturation,
    curvature: the :class:`~jneedle.objectives.LossWeights` field of each of
    :data:`~jneedle.objectives.WEIGHTED_TERMS`). A term that is 0 at a step
    leaves a gap (a log scale has no 0); one that is 0 throughout says so in
    the legend.

    Args:
        history: one dict per optimizer step with ``loss`` and the weighted
            terms ``w_<term>`` (:attr:`~jneedle.checkpoints.TuningState.history`).
        terms: the keys to draw; default every ``w_<term>`` of
            :data:`~jneedle.objectives.WEIGHTED_TERMS` in the history.
        title: axes title.
        validation: records with ``step`` (-1 for the untuned start, drawn at
            step 0) and ``objective`` (``inf`` when infeasible, drawn as a
            cross at the top) (:attr:`~jneedle.checkpoints.TuningState.validation`);
            the best one is starred as selected.
        labels: legend names overriding the console's.
    """
    import matplotlib.pyplot as plt
    from matplotlib import transforms
    from matplotlib.ticker import MaxNLocator

    history = list(history)
    labels = dict(labels or {})
    if not terms:
        present = set(history[0]) if history else set()
        order = list(_CONSOLE_ORDER) + [name for name in WEIGHTED_TERMS if name not in _CONSOLE_ORDER]
        terms = [f"w_{name}" for name in order if f"w_{name}" in present]
    fig, ax = plt.subplots(figsize=(10.5, 5))
    steps = np.arange(1, len(history) + 1)

    def positive(key):
        values = np.array([float(h.get(key, np.nan)) for h in history], float)
        return np.where(values > 0, values, np.nan)

    ax.plot(steps, positive("loss"), "k", lw=2.2, zorder=4, label="total loss (training batch)")
    colours = plt.get_cmap("tab10").colors
    for index, key in enumerate(terms):
        values = positive(key)
        name = labels.get(key, _term_label(key))
        if history and np.all(np.isnan(values)):
            name += " (0 at every step)"
        ax.plot(steps, values, color=colours[index % len(colours)], lw=1.1, ls=("-", "--", "-.", ":")[index // 10 % 4],
                zorder=3, label=name)
    if validation:
        records = sorted(validation, key=lambda r: r["step"])
        x = np.array([max(int(r["step"]), 0) for r in records])
        y = np.array([float(r["objective"]) for r in records])
        good = np.isfinite(y)
        ax.plot(x[good], y[good], "o:", color="k", mfc="white", ms=5, lw=1.4, zorder=5, label="validation objective")
        if np.any(~good):
            top = transforms.blended_transform_factory(ax.transData, ax.transAxes)
            ax.plot(x[~good], np.full((~good).sum(), 0.97), "x", color="k", ms=7, mew=1.5, transform=top, zorder=5,
                    label="validation: infeasible")
        if np.any(good):
            best = int(np.argmin(np.where(good, y, np.inf)))
            where = "untuned" if records[best]["step"] < 0 else f"step {records[best]['step']}"
            ax.plot(x[best], y[best], "*", color="gold", mec="k", ms=13, zorder=6, label=f"selected ({where})")
    ax.set_yscale("log")
    # A term that collapses (a clearance penalty at 1e-36 once the margin is met) would stretch the
    # axis over tens of decades and flatten everything that matters: show 8 decades below the
    # largest value; lower values sit at the bottom edge, clipped.
    finite = [np.asarray(line.get_ydata(), float) for line in ax.get_lines()]
    finite = [values[np.isfinite(values)] for values in finite]
    top = max((float(values.max()) for values in finite if values.size), default=np.nan)
    if np.isfinite(top) and top > 0:
        bottom = max(ax.get_ylim()[0], top * 1e-8)
        ax.set_ylim(bottom, ax.get_ylim()[1])
        for line in ax.get_lines():
            if line.get_transform() is ax.transData:
                line.set_ydata(np.clip(np.asarray(line.get_ydata(), float), bottom, None))
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("weighted term, training batch mean\n(log scale, 8 decades; lower values at the bottom edge)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    if title:
        ax.set_title(title)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # an empty history has nothing to scale
        fig.tight_layout()
    return fig
