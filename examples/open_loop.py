"""Open-loop needle insertion against the paper's obstacle-avoiding arc.

Inserts a needle from the start of the paper's scenario-2 arc (R = 130 mm)
with two open-loop rotation schedules, prints the path-relative errors (eq. 8-11) every
20 s of insertion and saves a plot. Run: ``python examples/open_loop.py [--x64] [--out DIR]``.
"""

import argparse
import os

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--x64", action="store_true", help="compute in float64")
    parser.add_argument("--out", default="out", help="folder for the PNG (default: out)")
    args = parser.parse_args()

    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import jneedle

    kappa, v, dt, steps = 0.002, 1.0, 0.01, 14_000  # 1/mm, mm/s, s: 140 s of insertion
    theta0 = float(np.arcsin(70 / 130))  # aligned with the arc's initial tangent
    arc = jneedle.Arc(start=[0.0, 0.0, 0.0], tangent=[np.cos(theta0), np.sin(theta0), 0.0],
                      bend=[0.0, -1.0, 0.0], radius=130.0, length=2 * 130 * theta0).check()
    q0 = jnp.array([0.0, 0.0, 0.0, 0.0, theta0])
    schedules = {
        "no rotation (circle of radius 1/kappa = 500 mm)": jnp.zeros(steps),
        "spinning at 10 rad/s (duty-cycling: straight on average)": jnp.full(steps, 10.0),
    }

    errors_along = jax.jit(jax.vmap(lambda q: jneedle.path_errors(arc, q)))
    results = {}
    for name, omegas in schedules.items():
        states = jneedle.rollout_open_loop(q0, v, omegas, kappa, dt)
        errors = errors_along(states)
        results[name] = (np.asarray(states), errors)
        print(f"\n{name}")
        print(f"{'depth x (mm)':>12} {'s (mm)':>8} {'dn (mm)':>9} {'db (mm)':>9} {'theta_e (rad)':>13}")
        for k in range(0, steps + 1, 2000):
            print(f"{float(states[k, 0]):12.1f} {float(errors.s[k]):8.2f} {float(errors.dn[k]):9.3f} "
                  f"{float(errors.db[k]):9.3f} {float(errors.theta_e[k]):13.4f}")
        invariant = np.sin(states[:, 4]) - kappa * states[:, 0]
        print(f"sin(theta) - kappa x drift: {np.ptp(np.asarray(invariant)):.2e}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(args.out, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4))
    path_points = np.asarray(arc.sample(200))
    ax.plot(path_points[:, 0], path_points[:, 1], "k--", label="desired arc (R = 130 mm)")
    for name, (states, _) in results.items():
        ax.plot(states[:, 0], states[:, 1], label=name)
    ax.add_patch(plt.Circle((70, 0), 5, color="tab:red", alpha=0.4, label="obstacle"))
    ax.set_title("open loop: the needle cannot follow the arc without feedback")
    ax.set_xlabel("depth x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_aspect("equal")
    ax.legend(fontsize=8)
    path = os.path.join(args.out, "open_loop.png")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    print(f"\nplot written to {path}")


if __name__ == "__main__":
    main()
