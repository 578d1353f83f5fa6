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

__all__ = ["plot_rollout"]


def _sphere_mesh(center, radius, n=16):
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0, np.pi, n))
    return (center[0] + radius * np.cos(u) * np.sin(v), center[1] + radius * np.sin(u) * np.sin(v),
            center[2] + radius * np.cos(v))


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
    for obstacle in obstacles:
        center, radius = np.asarray(obstacle.center), float(obstacle.radius)
        ax_y.add_patch(plt.Circle((center[0], center[1]), radius, color="tab:red", alpha=0.35))
        ax_z.add_patch(plt.Circle((center[0], center[2]), radius, color="tab:red", alpha=0.35))
        ax_3d.plot_surface(*_sphere_mesh(center, radius), color="tab:red", alpha=0.3, linewidth=0)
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
