"""Issue 13, item 3: figures that show what happened, checked numerically.

Obstacle outlines against brute-force projections of sampled surface points,
equal scales, distance bands against NumPy, the key numbers in the figure's
texts, the desired path drawn over the needle, one labelled line per
weighted loss term. Synthetic trajectories: nothing is simulated.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402
from scipy.spatial import ConvexHull  # noqa: E402

from jneedle import plotting  # noqa: E402
from jneedle.closed_loop import Trajectory  # noqa: E402
from jneedle.objectives import WEIGHTED_TERMS  # noqa: E402
from jneedle.obstacles import Cylinder, Sphere  # noqa: E402
from jneedle.paths import Line  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _trajectory(states, distance=None, active=None, omega=None, dt=0.01):
    """A Trajectory with the given rows (``(..., N, 5)`` states); the fields a figure does not read are zero."""
    states = np.asarray(states, float)
    shape = states.shape[:-1]
    zeros = np.zeros(shape)
    return Trajectory(
        time=np.broadcast_to(np.arange(shape[-1]) * dt, shape), state=states, state_estimate=states,
        omega=zeros if omega is None else np.asarray(omega, float), omega_raw=zeros, u=zeros, s=zeros, dn=zeros,
        db=zeros, distance=np.abs(states[..., 1]) if distance is None else np.asarray(distance, float), z2=zeros,
        z3=zeros, u1=zeros, u2=zeros, a11=zeros, a12=zeros, alignment=np.ones(shape),
        active=np.ones(shape, bool) if active is None else np.asarray(active, bool),
        status=np.zeros(shape[:-1], int))


# ------------------------------------------------------------------------------------------------------------
# Outlines: true projections.


def _surface_points(obstacle, margin=0.0, n=241):
    """Points sampled on the surface of the obstacle grown by ``margin`` (brute force, 3D)."""
    center, radius = np.asarray(obstacle.center, float), float(obstacle.radius)
    if isinstance(obstacle, Sphere):
        u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0, np.pi, n))
        directions = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], -1).reshape(-1, 3)
        return center + (radius + margin) * directions
    axis = np.asarray(obstacle.axis, float) / np.linalg.norm(obstacle.axis)
    first = np.cross(axis, np.eye(3)[np.argmin(np.abs(axis))])
    first /= np.linalg.norm(first)
    second = np.cross(axis, first)
    angles = np.linspace(0, 2 * np.pi, n)
    ring = np.cos(angles)[:, None] * first + np.sin(angles)[:, None] * second
    half = 0.5 * float(obstacle.length)
    side = (center + np.linspace(-half, half, 41)[:, None, None] * axis + radius * ring[None]).reshape(-1, 3)
    caps = (center + np.array([-half, half])[:, None, None, None] * axis
            + np.linspace(0, radius, 11)[None, :, None, None] * ring[None, None]).reshape(-1, 3)
    points = np.concatenate([side, caps])
    if margin:
        # The grown surface: the convex body's points moved by `margin` along every direction of a sphere.
        points = points[ConvexHull(points).vertices]
        k = np.arange(3000) + 0.5
        polar, azimuth = np.arccos(1 - 2 * k / len(k)), np.pi * (1 + 5**0.5) * k
        ball = np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], -1)
        points = (points[:, None] + margin * ball[None]).reshape(-1, 3)
    return points


def _hull_vertices(points):
    """The vertices of the convex hull of 2D points (SciPy): what containment and support depend on."""
    return points[ConvexHull(points).vertices]


def _support(points, directions):
    return np.max(points @ directions.T, axis=0)


def _inside(polygon, points, tol):
    """Whether every point lies in the convex counter-clockwise polygon, to within ``tol`` (mm)."""
    edges = np.roll(polygon, -1, axis=0) - polygon
    lengths = np.linalg.norm(edges, axis=1)
    keep = lengths > 1e-12
    edges, vertices, lengths = edges[keep], polygon[keep], lengths[keep]
    cross = edges[:, 0, None] * (points[None, :, 1] - vertices[:, 1, None]) - \
        edges[:, 1, None] * (points[None, :, 0] - vertices[:, 0, None])
    return np.all(cross / lengths[:, None] >= -tol)


DIRECTIONS = np.stack([np.cos(a := np.linspace(0, 2 * np.pi, 720, endpoint=False)), np.sin(a)], axis=1)

OBSTACLES = {
    "sphere": Sphere(center=np.array([70.0, 3.0, -2.0]), radius=5.0),
    "cylinder along y": Cylinder(center=np.array([30.0, 0.0, 8.0]), axis=np.array([0.0, 1.0, 0.0]), radius=1.5,
                                 length=40.0),
    "cylinder along x": Cylinder(center=np.array([50.0, 6.0, 1.0]), axis=np.array([1.0, 0.0, 0.0]), radius=2.0,
                                 length=30.0),
    "oblique cylinder": Cylinder(center=np.array([40.0, 5.0, -3.0]), axis=np.array([1.0, 2.0, -0.7]), radius=2.5,
                                 length=12.0),
    "nearly edge-on cylinder": Cylinder(center=np.array([10.0, -4.0, 2.0]), axis=np.array([1.0, 0.02, 0.0]),
                                        radius=3.0, length=8.0),
}


@pytest.mark.parametrize("plane", [(0, 1), (0, 2)])
@pytest.mark.parametrize("margin", [0.0, 2.0])
@pytest.mark.parametrize("name", sorted(OBSTACLES))
def test_outline_contains_every_projected_surface_point_and_is_tight(name, margin, plane):
    obstacle = OBSTACLES[name]
    outline = plotting.projected_outline(obstacle, plane, margin=margin)
    projected = _hull_vertices(_surface_points(obstacle, margin)[:, list(plane)])
    assert _inside(outline, projected, tol=2e-3)
    # Convex sets are equal when their support functions are: the outline is tight.
    gap = _support(outline, DIRECTIONS) - _support(projected, DIRECTIONS)
    assert np.max(np.abs(gap)) < 5e-3


def test_margin_grows_the_outline_by_the_margin_in_every_direction():
    for obstacle in OBSTACLES.values():
        bare = plotting.projected_outline(obstacle, (0, 2))
        grown = plotting.projected_outline(obstacle, (0, 2), margin=2.0)
        np.testing.assert_allclose(_support(grown, DIRECTIONS), _support(bare, DIRECTIONS) + 2.0, atol=1e-3)


def test_cylinder_along_y_is_a_circle_in_the_xz_panel_and_a_rectangle_in_the_xy_panel():
    cylinder = OBSTACLES["cylinder along y"]
    circle = plotting.projected_outline(cylinder, (0, 2))
    np.testing.assert_allclose(np.linalg.norm(circle - [30.0, 8.0], axis=1), 1.5, atol=1e-9)
    np.testing.assert_allclose(_support(circle, DIRECTIONS), [30.0, 8.0] @ DIRECTIONS.T + 1.5, atol=1.5 * (np.pi / 256) ** 2)
    rectangle = plotting.projected_outline(cylinder, (0, 1))
    np.testing.assert_allclose([rectangle[:, 0].min(), rectangle[:, 0].max(), rectangle[:, 1].min(),
                                rectangle[:, 1].max()], [28.5, 31.5, -20.0, 20.0], atol=1e-9)
    x, y = rectangle.T
    assert 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) == pytest.approx(3.0 * 40.0)


def test_infinite_cylinder_is_a_band_clipped_to_the_box():
    cylinder = Cylinder(center=np.array([0.0, 5.0, 0.0]), axis=np.array([1.0, 0.0, 0.0]), radius=2.0)
    box = (-10.0, 150.0, -30.0, 30.0)
    band = plotting.projected_outline(cylinder, (0, 1), box=box)
    np.testing.assert_allclose([band[:, 0].min(), band[:, 0].max(), band[:, 1].min(), band[:, 1].max()],
                               [-10.0, 150.0, 3.0, 7.0], atol=1e-9)
    wide = plotting.projected_outline(cylinder, (0, 1), box=box, margin=2.0)
    np.testing.assert_allclose([wide[:, 1].min(), wide[:, 1].max()], [1.0, 9.0], atol=1e-9)
    # Seen along its axis, it is its circle; along y in the x-z panel too.
    np.testing.assert_allclose(np.linalg.norm(plotting.projected_outline(cylinder, (1, 2), box=box) - [5.0, 0.0],
                                              axis=1), 2.0, atol=1e-9)
    across = Cylinder(center=np.array([30.0, 0.0, 8.0]), axis=np.array([0.0, 1.0, 0.0]), radius=1.5)
    np.testing.assert_allclose(np.linalg.norm(plotting.projected_outline(across, (0, 2), box=box) - [30.0, 8.0],
                                              axis=1), 1.5, atol=1e-9)
    assert len(plotting.projected_outline(cylinder, (0, 1), box=(0.0, 10.0, 20.0, 30.0))) == 0  # misses the box
    with pytest.raises(ValueError, match="box"):
        plotting.projected_outline(cylinder, (0, 1))


# ------------------------------------------------------------------------------------------------------------
# Distance bands.


@pytest.mark.parametrize("statistic", ["max", "mean", "rms"])
def test_distance_bands_are_numpy_median_and_percentiles_over_needles(rng, statistic):
    needles, rows = 40, 300
    depth = np.sort(rng.uniform(0, 100, (needles, rows)), axis=1)
    distance = rng.gamma(2.0, 0.05, (needles, rows))
    active = np.arange(rows)[None] < rng.integers(50, rows + 1, needles)[:, None]  # needles that stopped early
    distance[~active] = 1e3  # must never count
    edges = np.linspace(0, 100, 11)
    bands = plotting.distance_bands(depth, distance, active, bins=edges, statistic=statistic)
    reduce = {"max": np.max, "mean": np.mean, "rms": lambda v: np.sqrt(np.mean(v**2))}[statistic]
    for b in range(10):
        values = []
        for i in range(needles):
            inside = active[i] & (depth[i] >= edges[b]) & ((depth[i] < edges[b + 1]) | (b == 9))
            if inside.any():
                values.append(reduce(distance[i][inside]))
        assert bands["count"][b] == len(values)
        assert bands["median"][b] == pytest.approx(np.median(values), rel=1e-12)
        np.testing.assert_allclose([bands["low"][b], bands["high"][b]], np.percentile(values, [5, 95]), rtol=1e-12)
    np.testing.assert_allclose(bands["centers"], edges[:-1] + 5.0)


def test_plot_distance_bands_draws_the_median_and_the_band(rng):
    depth = np.tile(np.linspace(0, 50, 200), (7, 1))
    distance = rng.uniform(0, 0.2, depth.shape)
    fig, ax = plt.subplots()
    bands = plotting.plot_distance_bands(ax, depth, distance, "tuned", bins=20)
    line, = [line for line in ax.get_lines() if line.get_label() == "tuned: median"]
    np.testing.assert_array_equal(line.get_ydata(), bands["median"])
    assert [c.get_label() for c in ax.collections] == ["tuned: 5-95 % of needles"]
    empty = plotting.distance_bands(depth, distance, bins=[60.0, 70.0])
    assert empty["count"][0] == 0 and np.isnan(empty["median"][0])
    with pytest.raises(ValueError, match="statistic"):
        plotting.distance_bands(depth, distance, statistic="p99")


# ------------------------------------------------------------------------------------------------------------
# plot_tuning.


def _tuning_runs(rng, needles=6, rows=400):
    """Two runs along a planar bulge to y = 20 mm, the needles wobbling by ~0.1 mm."""
    x = np.linspace(0, 140, rows)
    path_y = 20.0 * np.sin(np.pi * x / 140)

    class Polyline:
        def __init__(self, y, z):
            self.y, self.z = y, z

        def sample(self, num):
            xs = np.linspace(0, 140, num)
            return np.stack([xs, np.interp(xs, x, self.y), np.interp(xs, x, self.z)], axis=1)

    runs = []
    for label, dip, wobble in (("untuned", 0.0, 0.3), ("tuned", -4.0 * np.sin(np.pi * x / 140), 0.1)):
        z = np.zeros(rows) + dip
        states = np.zeros((needles, rows, 5))
        states[..., 0] = x
        noise = wobble * rng.standard_normal((needles, 1)) * np.sin(x / 3.0)
        states[..., 1] = path_y + noise
        states[..., 2] = z
        active = np.ones((needles, rows), bool)
        active[0, rows // 2:] = False  # one needle stopped half way
        runs.append((label, Polyline(path_y, z), _trajectory(states, distance=np.abs(noise), active=active)))
    return runs


def _scale_ratio(ax):
    """mm per pixel across over mm per pixel up: 1 when the panel is to scale."""
    box = ax.get_window_extent()
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    return ((x1 - x0) / box.width) / ((y1 - y0) / box.height)


NUMBERS = {"untuned": {"k1": 100.0, "k2": 20.0, "rmse_mean": 0.1021, "target_error_mean": 0.155,
                       "clearance_min": 0.91, "success_rate": 0.0},
           "tuned": {"k1": 123.8, "k2": 18.1, "rmse_mean": 0.0996, "target_error_mean": 0.102,
                     "clearance_min": 5.03, "success_rate": 1.0}}


def test_plot_tuning_is_to_scale_with_true_projections_bands_and_numbers(rng):
    runs = _tuning_runs(rng)
    cylinder = OBSTACLES["cylinder along y"]
    sphere = Sphere(center=np.array([70.0, 0.0, 0.0]), radius=5.0)
    fig = plotting.plot_tuning(runs, obstacles=(sphere, cylinder), target=[140.0, 0.0, 0.0], title="two runs",
                               margin=2.0, numbers=NUMBERS, max_needles=3)
    fig.canvas.draw()
    ax_y, ax_z, ax_d = fig.axes[0], fig.axes[1], fig.axes[2]
    ax_3d = next(ax for ax in fig.axes if ax.name == "3d")
    for ax in (ax_y, ax_z):
        assert ax.get_aspect() == 1.0
        assert _scale_ratio(ax) == pytest.approx(1.0, rel=1e-3)
    ranges = np.array([np.diff(ax_3d.get_xlim())[0], np.diff(ax_3d.get_ylim())[0], np.diff(ax_3d.get_zlim())[0]])
    np.testing.assert_allclose(np.asarray(ax_3d.get_box_aspect()) / np.linalg.norm(ax_3d.get_box_aspect()),
                               ranges / np.linalg.norm(ranges), rtol=1e-9)

    # The cylinder along y: a circle of its radius at (x, z) = (30, 8); its margin a circle of radius 3.5.
    radii = [np.linalg.norm(p.get_xy() - [30.0, 8.0], axis=1) for p in ax_z.patches if isinstance(p, Polygon)]
    assert any(np.allclose(r, 1.5, atol=1e-9) for r in radii)
    assert any(np.allclose(r, 3.5, atol=1e-3) for r in radii)  # inscribed: within r (pi / 256)^2 / 2
    labels = [p.get_label() for p in ax_y.patches]
    assert "obstacle" in labels and "safety margin 2 mm" in labels

    # Paths over their needles; max_needles lines per run, the bands over every needle.
    needles = [line for line in ax_y.get_lines() if line.get_linestyle() == "-" and line.get_lw() == 0.5]
    paths = [line for line in ax_y.get_lines() if line.get_linestyle() == "--"]
    assert len(needles) == 6 and len(paths) == 2
    assert min(p.get_zorder() for p in paths) > max(n.get_zorder() for n in needles)
    for label, _, trajectories in runs:
        line, = [line for line in ax_d.get_lines() if line.get_label() == f"{label}: median"]
        edges = np.linspace(0, 140, 61)
        expected = plotting.distance_bands(trajectories.state[..., 0], trajectories.distance, trajectories.active,
                                           bins=edges)
        np.testing.assert_allclose(line.get_ydata(), expected["median"], rtol=1e-12)
    assert "not to scale" in ax_d.get_ylabel()

    texts = "\n".join(t.get_text() for t in fig.findobj(matplotlib.text.Text))
    for needle in ("two runs", "k1", "k2", "123.8", "18.1", "0.0996", "0.102", "5.03", "100 %", "0 %",
                   "worst clearance", "success", "RMSE"):
        assert needle in texts, needle


def test_plot_tuning_keeps_the_old_call_and_clips_infinite_cylinders(rng):
    runs = _tuning_runs(rng, needles=3, rows=200)
    sphere = Sphere(center=np.array([70.0, 0.0, 0.0]), radius=5.0)
    fig = plotting.plot_tuning(runs, obstacles=(sphere,), target=np.array([140.0, 0.0, 0.0]), title="old call")
    fig.canvas.draw()
    limits = [fig.axes[0].get_xlim(), fig.axes[0].get_ylim()]
    vessel = Cylinder(center=np.array([0.0, 25.0, 0.0]), axis=np.array([1.0, 0.0, 0.0]), radius=1.0)
    fig = plotting.plot_tuning(runs, obstacles=(sphere, vessel), target=np.array([140.0, 0.0, 0.0]))
    fig.canvas.draw()
    ax_y = fig.axes[0]
    # The infinite cylinder does not widen the view (the layout may move the panel by a few pixels).
    assert ax_y.get_xlim() == pytest.approx(limits[0])
    assert np.ptp(ax_y.get_ylim()) == pytest.approx(np.ptp(limits[1]), rel=0.1)
    band = max((p.get_xy() for p in ax_y.patches if isinstance(p, Polygon)), key=lambda xy: np.ptp(xy[:, 0]))
    assert band[:, 1].min() == pytest.approx(24.0) and band[:, 1].max() == pytest.approx(26.0)
    assert band[:, 0].min() <= ax_y.get_xlim()[0] and band[:, 0].max() >= ax_y.get_xlim()[1]  # across the panel
    assert np.all(np.isfinite(band)) and np.ptp(band[:, 0]) < 10 * np.ptp(ax_y.get_xlim())  # clipped, not huge


# ------------------------------------------------------------------------------------------------------------
# plot_rollout.


def test_plot_rollout_desired_path_on_top_rolling_omega_member_and_numbers():
    rows = 2000
    x = np.linspace(0, 140, rows)
    states = np.zeros((rows, 5))
    states[:, 0] = x
    states[:, 1] = 0.03 * np.sin(x * 10)  # a precession of 0.03 mm: exaggerated, and said so
    states[:, 2] = 0.03 * np.cos(x * 10)
    omega = np.where(np.arange(rows) % 4 == 0, -10.0, 10.0)  # duty: mean 5 rad/s
    trajectory = _trajectory(states, distance=np.full(rows, 0.03), omega=omega, dt=0.07)
    path = Line(start=np.zeros(3), direction=np.array([1.0, 0.0, 0.0]), length=140.0)
    fig = plotting.plot_rollout(path, trajectory, omega_max=10.0, title="straight_line", member=7,
                                numbers={"k1": 25.0, "k2": 10.0, "rmse": 0.02079, "target_error": 0.03382})
    fig.canvas.draw()
    ax_y, ax_z = fig.axes[0], fig.axes[1]
    for ax in (ax_y, ax_z):
        desired, = [line for line in ax.get_lines() if line.get_label() == "desired path"]
        needle, = [line for line in ax.get_lines() if line.get_label() == "needle tip"]
        assert desired.get_zorder() > needle.get_zorder()
        factor = float(ax.get_ylabel().split("\u00d7")[1].replace(",", ""))
        assert "not to scale" in ax.get_ylabel() and factor == pytest.approx(_scale_ratio(ax), rel=0.01)
    ax_w = next(ax for ax in fig.axes if ax.get_ylabel() == "omega (rad/s)")
    mean, = [line for line in ax_w.get_lines() if line.get_label() == "omega, 1 s rolling mean"]
    window = 2 * round(1.0 / 0.07 / 2) + 1  # rows: the odd number nearest 1 s
    centred = np.convolve(omega, np.ones(window) / window, "valid")  # entry j is centred on row j + window // 2
    np.testing.assert_allclose(mean.get_ydata()[window // 2:rows - window // 2], centred, rtol=1e-12)
    texts = "\n".join(t.get_text() for t in fig.findobj(matplotlib.text.Text))
    for needle in ("straight_line", "ensemble member 7", "k1", "25", "0.02079", "0.03382", "target error"):
        assert needle in texts, needle


def test_plot_rollout_spatial_panels_are_to_scale_around_a_sphere():
    rows = 500
    x = np.linspace(0, 140, rows)
    states = np.zeros((rows, 5))
    states[:, 0] = x
    path = Line(start=np.zeros(3), direction=np.array([1.0, 0.0, 0.0]), length=140.0)
    sphere = Sphere(center=np.array([70.0, 10.0, 0.0]), radius=5.0)
    fig = plotting.plot_rollout(path, _trajectory(states), obstacles=(sphere,), member="median-RMSE member")
    fig.canvas.draw()
    for ax, centre in ((fig.axes[0], [70.0, 10.0]), (fig.axes[1], [70.0, 0.0])):
        assert _scale_ratio(ax) == pytest.approx(1.0, rel=1e-3)
        radii = [np.linalg.norm(p.get_xy() - centre, axis=1) for p in ax.patches if isinstance(p, Polygon)]
        assert any(np.allclose(r, 5.0, atol=1e-9) for r in radii)
        assert any(np.allclose(r, 7.0, atol=1e-9) for r in radii)  # the default 2 mm margin (a sphere: exact)
    assert "median-RMSE member" in [t.get_text() for t in fig.findobj(matplotlib.text.Text)]


# ------------------------------------------------------------------------------------------------------------
# plot_loss_history.


def test_plot_loss_history_has_every_weighted_term_labelled_total_and_validation():
    steps = 12
    history = []
    for step in range(steps):
        terms = {f"w_{name}": 10.0 ** (-i) * np.exp(-0.1 * step) for i, name in enumerate(WEIGHTED_TERMS)}
        terms["w_reach"] = 0.0  # zero throughout: said so, no log-scale disaster
        history.append(dict(terms, loss=sum(terms.values()), rmse=0.1, k1=100.0))
    validation = [{"step": -1, "objective": 11.3}, {"step": 4, "objective": float("inf")},
                  {"step": 8, "objective": 0.28}, {"step": 12, "objective": 0.31}]
    fig = plotting.plot_loss_history(history, title="training", validation=validation)
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    labels = {line.get_label(): line for line in ax.get_lines()}
    for name, field in WEIGHTED_TERMS.items():
        label = field + (" (0 at every step)" if name == "reach" else "")
        assert label in labels, label
        if name != "reach":
            np.testing.assert_allclose(labels[label].get_ydata(), [h[f"w_{name}"] for h in history])
    assert {"clearance", "alignment"} <= set(labels)  # the console's names, not clearance_penalty
    np.testing.assert_allclose(labels["total loss (training batch)"].get_ydata(), [h["loss"] for h in history])
    np.testing.assert_allclose(labels["validation objective"].get_xdata(), [0, 8, 12])
    np.testing.assert_allclose(labels["validation objective"].get_ydata(), [11.3, 0.28, 0.31])
    assert "validation: infeasible" in labels and "selected (step 8)" in labels
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend[:3] == ["total loss (training batch)", "tracking", "target"]


def test_plot_loss_history_keeps_the_old_call():
    history = [{"loss": 2.0 - 0.1 * i, "w_tracking": 1.0, "w_clearance_penalty": 0.5 / (i + 1)} for i in range(5)]
    fig = plotting.plot_loss_history(history, ["w_tracking", "w_clearance_penalty"], title="old")
    labels = [line.get_label() for line in fig.axes[0].get_lines()]
    assert labels == ["total loss (training batch)", "tracking", "clearance"]
    plotting.plot_loss_history([], [], title="no steps")  # --steps 0
