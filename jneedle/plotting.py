"""Fig. 4-style figures of closed-loop rollouts (matplotlib, imported lazily).

Functions return a ``matplotlib.figure.Figure``; saving is the caller's job
(scripts write files, the library does not).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from jneedle.metrics import depth_parameter, lateral_errors
from jneedle.paths import Path
from jneedle.closed_loop import Trajectory

__all__ = ["plot_loss_history", "plot_rollout", "plot_tuning"]


def _sphere_mesh(center, radius, n=16):
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0, np.pi, n))
    return (center[0] + radius * np.cos(u) * np.sin(v), center[1] + radius * np.sin(u) * np.sin(v),
            center[2] + radius * np.cos(v))


def _cylinder_mesh(center, axis, radius, length, extent, n=16):
    axis = axis / np.linalg.norm(axis)
    side = np.linalg.svd(axis[None])[2][1:]
    half = 0.5 * length if np.isfinite(length) else extent
    angles, heights = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(-half, half, 2))
    points = (center[:, None, None] + heights * axis[:, None, None]
              + radius * (np.cos(angles) * side[0][:, None, None] + np.sin(angles) * side[1][:, None, None]))
    return points[0], points[1], points[2]


def _draw_obstacles(obstacles: Sequence[Any], ax_y, ax_z, ax_3d, extent: float = 200.0) -> None:
    """Spheres and cylinders: their outlines projected on (x, y) and (x, z), and surfaces in 3D."""
    import matplotlib.pyplot as plt

    for obstacle in obstacles:
        center, radius = np.asarray(obstacle.center, float), float(obstacle.radius)
        if hasattr(obstacle, "axis"):
            mesh = _cylinder_mesh(center, np.asarray(obstacle.axis, float), radius, float(obstacle.length), extent)
            for ax, k in ((ax_y, 1), (ax_z, 2)):
                ax.fill(mesh[0].ravel()[[0, 8, -8, -1]], mesh[k].ravel()[[0, 8, -8, -1]], color="tab:red",
                        alpha=0.3)
        else:
            mesh = _sphere_mesh(center, radius)
            ax_y.add_patch(plt.Circle((center[0], center[1]), radius, color="tab:red", alpha=0.35))
            ax_z.add_patch(plt.Circle((center[0], center[2]), radius, color="tab:red", alpha=0.35))
        ax_3d.plot_surface(*mesh, color="tab:red", alpha=0.3, linewidth=0)


def plot_rollout(path: Path, trajectory: Trajectory, *, title: str = "", obstacles: Sequence[Any] = (),
                 omega_max: float | None = None):
    """One figure: y and z deflection against depth, a 3D view, omega over time, error against depth.

    Args:
        path: the desired path.
        trajectory: one (unbatched) :class:`~jneedle.closed_loop.Trajectory`.
        title: figure title.
        obstacles: spheres (``center``, ``radius``) drawn in the views.
        omega_max: draws the rotation limit on the omega panel.
    """
    import jax
    import matplotlib.pyplot as plt

    active = np.asarray(trajectory.active)
    states = np.asarray(trajectory.state)[active]
    time = np.asarray(trajectory.time)[active]
    omega = np.asarray(trajectory.omega)[active]
    e_y, e_z = (np.asarray(e)[active] for e in lateral_errors(path, trajectory))
    depth = states[:, 0]
    desired = np.asarray(jax.vmap(lambda x: path.point(depth_parameter(path, x)))(depth))
    samples = np.asarray(path.sample(300))

    fig = plt.figure(figsize=(13, 7.5))
    grid = fig.add_gridspec(2, 3)
    ax_y, ax_z = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[1, 0])
    ax_3d = fig.add_subplot(grid[:, 1], projection="3d")
    ax_w, ax_e = fig.add_subplot(grid[0, 2]), fig.add_subplot(grid[1, 2])
    for ax, k, name in ((ax_y, 1, "y"), (ax_z, 2, "z")):
        ax.plot(depth, desired[:, k], "k--", lw=1.5, label="desired")
        ax.plot(depth, states[:, k], "tab:blue", lw=1.0, label="needle tip")
        ax.set_xlabel("depth x (mm)")
        ax.set_ylabel(f"{name} deflection (mm)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    _draw_obstacles(obstacles, ax_y, ax_z, ax_3d)
    ax_3d.plot(samples[:, 0], samples[:, 1], samples[:, 2], "k--", lw=1.5, label="desired path")
    ax_3d.plot(states[:, 0], states[:, 1], states[:, 2], "tab:blue", lw=1.0, label="needle tip")
    ax_3d.set_xlabel("x (mm)")
    ax_3d.set_ylabel("y (mm)")
    ax_3d.set_zlabel("z (mm)")
    ax_3d.legend(fontsize=8)
    ax_w.plot(time, omega, "tab:green", lw=0.6)
    if omega_max is not None:
        for sign in (-1, 1):
            ax_w.axhline(sign * omega_max, color="gray", ls=":", lw=1)
    ax_w.set_xlabel("time (s)")
    ax_w.set_ylabel("omega (rad/s)")
    ax_w.grid(alpha=0.3)
    ax_e.plot(depth, e_y, lw=0.8, label="e_y")
    ax_e.plot(depth, e_z, lw=0.8, label="e_z")
    ax_e.plot(depth, np.asarray(trajectory.distance)[active], "k", lw=0.8, label="|d| (closest point)")
    ax_e.set_xlabel("depth x (mm)")
    ax_e.set_ylabel("tracking error (mm)")
    ax_e.legend(fontsize=8)
    ax_e.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_tuning(runs: Sequence[tuple[str, Path, Trajectory]], *, obstacles: Sequence[Any] = (),
                target: Any = None, title: str = ""):
    """Paths and executed needle trajectories, before and after tuning: 3D, and y and z against depth.

    Args:
        runs: ``(label, path, trajectories)`` per panel colour, trajectories
            batched ``(B, N + 1, ...)``; each member is drawn up to where it stopped.
        obstacles: spheres and cylinders to draw.
        target: ``(3,)`` target point (mm), drawn as a cross.
        title: figure title.
    """
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(14, 6.5))
    grid = fig.add_gridspec(2, 2, width_ratios=(1, 1.2))
    ax_y, ax_z = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[1, 0])
    ax_3d = fig.add_subplot(grid[:, 1], projection="3d")
    colours = ("tab:gray", "tab:blue", "tab:green", "tab:purple")
    for (label, path, trajectories), colour in zip(runs, colours):
        samples = np.asarray(path.sample(300))
        for ax, k in ((ax_y, 1), (ax_z, 2)):
            ax.plot(samples[:, 0], samples[:, k], "--", color=colour, lw=1.8, label=f"{label}: path")
        ax_3d.plot(samples[:, 0], samples[:, 1], samples[:, 2], "--", color=colour, lw=1.8, label=f"{label}: path")
        states, active = np.asarray(trajectories.state), np.asarray(trajectories.active)
        for member in range(states.shape[0]):
            tip = states[member][active[member]]
            name = f"{label}: needles" if member == 0 else None
            for ax, k in ((ax_y, 1), (ax_z, 2)):
                ax.plot(tip[:, 0], tip[:, k], color=colour, lw=0.5, alpha=0.6, label=name)
            ax_3d.plot(tip[:, 0], tip[:, 1], tip[:, 2], color=colour, lw=0.5, alpha=0.6)
    _draw_obstacles(obstacles, ax_y, ax_z, ax_3d)
    if target is not None:
        target = np.asarray(target, float)
        for ax, k in ((ax_y, 1), (ax_z, 2)):
            ax.plot(target[0], target[k], "kx", ms=8, label="target")
        ax_3d.scatter(*target, color="k", marker="x", s=40)
    for ax, name in ((ax_y, "y"), (ax_z, "z")):
        ax.set_xlabel("depth x (mm)")
        ax.set_ylabel(f"{name} (mm)")
        ax.grid(alpha=0.3)
        ax.set_aspect("equal", adjustable="datalim")
    ax_y.legend(fontsize=7, ncol=2)
    ax_3d.set_xlabel("x (mm)")
    ax_3d.set_ylabel("y (mm)")
    ax_3d.set_zlabel("z (mm)")
    ax_3d.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_loss_history(history: Sequence[dict], terms: Sequence[str] = (), *, title: str = ""):
    """The total loss and the named terms against the optimizer step (log scale)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    steps = np.arange(1, len(history) + 1)
    ax.semilogy(steps, [max(h["loss"], 1e-12) for h in history], "k", lw=2, label="loss")
    for name in terms:
        ax.semilogy(steps, [max(h[name], 1e-12) for h in history], lw=1, label=name)
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("value (training batch)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig
