"""Closed-loop rollout throughput: jneedle against a vectorized NumPy loop and solve_ivp.

The paper's helix scenario (scenario 3) for 14,000 steps (140 mm at v = 1
mm/s, dt = 0.01 s): projection, closed-form FL law, hard saturation, exact
zero-order-hold step, for N trajectories (starts perturbed by 0.1 mm so the
members differ). Prints compile time apart from run time (median of
--repeats runs after a warm-up) and trajectory-steps per second, with every
ratio to the baselines:

(a) ``benchmarks/baselines.py:numpy_rollout``, the same discretization in
    NumPy arrays over the batch with a Python loop over time; first checked
    to reproduce jneedle's trajectories (float64);
(b) ``solve_ivp_rollout``: one ``scipy.integrate.solve_ivp`` (RK45, rtol
    1e-6) per trajectory with a Python right-hand side, timed on a few
    trajectories over a shorter horizon and extrapolated linearly (said so).

Run: ``python benchmarks/rollout.py [--sizes 1,64,1024,16384] [--repeats 3] [--dtypes float32,float64]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def _machine() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "nproc": os.cpu_count(), "date": time.strftime("%Y-%m-%d")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1,64,1024,16384")
    parser.add_argument("--dtypes", default="float32,float64")
    parser.add_argument("--steps", type=int, default=14_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--numpy-max", type=int, default=16384, help="largest N timed for the NumPy baseline")
    parser.add_argument("--numpy-steps", type=int, default=2000,
                        help="NumPy baseline horizon (time per step is constant; extrapolated to --steps)")
    parser.add_argument("--ivp-trajectories", type=int, default=1)
    parser.add_argument("--ivp-seconds", type=float, default=1.0, help="simulated seconds per solve_ivp call")
    parser.add_argument("--json", help="also write the figures to this file")
    args = parser.parse_args()
    sizes = [int(x) for x in args.sizes.split(",")]
    dtypes = args.dtypes.split(",")

    import jax

    jax.config.update("jax_enable_x64", True)  # float64 available; each run picks its dtype
    import jax.numpy as jnp
    import numpy as np

    import baselines
    import jneedle
    from jneedle import scenarios

    scenario = scenarios.helix()
    controller_args = dict(k1=float(scenario.k1), k2=float(scenario.k2), kappa_hat=float(scenario.kappa_hat),
                           omega_max=float(scenario.omega_max))
    helix = scenario.path
    reference_geometry = baselines.HelixGeometry(*(np.asarray(getattr(helix, name), float) for name in
                                                   ("start", "tangent", "normal", "curvature", "torsion", "length")))

    def starts(n, dtype):
        rng = np.random.default_rng(0)
        q0 = np.tile(np.asarray(scenario.q0, float), (n, 1))
        q0[:, 1:3] += rng.uniform(-0.1, 0.1, (n, 2))
        return jnp.asarray(q0, dtype)

    def run_jneedle(q0, steps):
        controller = jneedle.FLController(**controller_args, lie_derivatives="closed_form")
        trajectories = jneedle.simulate_batch(helix, q0, controller, kappa=float(scenario.kappa), num_steps=steps,
                                              v=float(scenario.v), dt=float(scenario.dt),
                                              target_depth=float(scenario.target_depth), save_every=steps)
        return jax.block_until_ready(trajectories)

    def run_numpy(q0, steps):
        return baselines.numpy_rollout(reference_geometry, np.asarray(q0, float), **controller_args,
                                       kappa=float(scenario.kappa), v=float(scenario.v), dt=float(scenario.dt),
                                       num_steps=steps, target_depth=float(scenario.target_depth))

    # (a) reproduces jneedle, float64, before any timing. At the paper's gains
    # the saturated loop is chaotic: round-off differences of 1e-17 mm grow
    # past 1e-8 mm after ~500 steps, in any two implementations. The check
    # therefore runs at soft gains, where the loop is not saturated, over the
    # whole horizon (the code path is the same: only k1, k2 differ).
    check_args = dict(controller_args, k1=0.04, k2=0.4)
    check_q0 = starts(8, jnp.float64)
    controller = jneedle.FLController(**check_args, lie_derivatives="closed_form")
    full = jneedle.simulate_batch(helix, check_q0, controller, kappa=float(scenario.kappa), num_steps=args.steps,
                                  v=float(scenario.v), dt=float(scenario.dt),
                                  target_depth=float(scenario.target_depth))
    ours = np.asarray(full.state[:, :, :3]).transpose(1, 0, 2)
    theirs = baselines.numpy_rollout(reference_geometry, np.asarray(check_q0), **check_args,
                                     kappa=float(scenario.kappa), v=float(scenario.v), dt=float(scenario.dt),
                                     num_steps=args.steps, target_depth=float(scenario.target_depth))
    deviation = float(np.max(np.abs(ours - theirs)))
    print(f"NumPy baseline vs jneedle (float64, gains (0.04, 0.4), 8 trajectories x {args.steps} steps): "
          f"max |dp| = {deviation:.2e} mm")
    if not deviation < 1e-8:
        raise SystemExit("the NumPy baseline does not reproduce jneedle; not timing it")

    results = {"machine": _machine(), "steps": args.steps, "numpy_check_mm": deviation, "rows": []}
    print(json.dumps(results["machine"]))
    print(f"{'dtype':8s} {'N':>6s} {'compile s':>10s} {'run s':>9s} {'traj-steps/s':>13s} {'numpy s':>9s} "
          f"{'x numpy':>8s}")
    for dtype_name in dtypes:
        dtype = jnp.dtype(dtype_name)
        for n in sizes:
            q0 = starts(n, dtype)
            start = time.perf_counter()
            run_jneedle(q0, args.steps)
            first = time.perf_counter() - start
            runs = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                run_jneedle(q0, args.steps)
                runs.append(time.perf_counter() - start)
            run = statistics.median(runs)
            row = {"dtype": dtype_name, "N": n, "compile_s": first - run, "run_s": run,
                   "trajectory_steps_per_s": n * args.steps / run}
            if n <= args.numpy_max:
                steps = min(args.numpy_steps, args.steps)
                times = []
                for _ in range(max(1, min(args.repeats, 3))):
                    start = time.perf_counter()
                    run_numpy(np.asarray(q0, float), steps)
                    times.append(time.perf_counter() - start)
                row["numpy_s"] = statistics.median(times) * args.steps / steps
                row["numpy_extrapolated_from_steps"] = steps
                row["speedup_vs_numpy"] = row["numpy_s"] / run
            results["rows"].append(row)
            print(f"{dtype_name:8s} {n:6d} {row['compile_s']:10.2f} {run:9.3f} {row['trajectory_steps_per_s']:13.3e} "
                  f"{row.get('numpy_s', float('nan')):9.2f} {row.get('speedup_vs_numpy', float('nan')):8.1f}",
                  flush=True)

    # (b) solve_ivp, a few trajectories over a shorter horizon, extrapolated to --steps.
    q0 = np.asarray(starts(args.ivp_trajectories, jnp.float64))
    start = time.perf_counter()
    evaluations = 0
    for member in range(args.ivp_trajectories):
        solution = baselines.solve_ivp_rollout(reference_geometry, q0[member], **controller_args,
                                               kappa=float(scenario.kappa), v=float(scenario.v),
                                               duration=args.ivp_seconds)
        evaluations += solution.nfev
    per_trajectory = (time.perf_counter() - start) / args.ivp_trajectories
    simulated = args.steps * float(scenario.dt)
    ivp_per_trajectory = per_trajectory * simulated / args.ivp_seconds
    results["solve_ivp"] = {"seconds_per_trajectory_extrapolated": ivp_per_trajectory,
                            "timed_trajectories": args.ivp_trajectories, "timed_seconds": args.ivp_seconds,
                            "rhs_evaluations": evaluations}
    print(f"solve_ivp: {per_trajectory:.2f} s per trajectory for {args.ivp_seconds:g} s simulated "
          f"({evaluations / args.ivp_trajectories:.0f} right-hand sides), extrapolated to {simulated:g} s: "
          f"{ivp_per_trajectory:.1f} s per trajectory")
    for row in results["rows"]:
        row["speedup_vs_solve_ivp"] = ivp_per_trajectory * row["N"] / row["run_s"]
        print(f"{row['dtype']:8s} N={row['N']:6d}: x{row['speedup_vs_solve_ivp']:.0f} vs solve_ivp "
              f"(N trajectories one by one)")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(results, handle, indent=2)


if __name__ == "__main__":
    main()
