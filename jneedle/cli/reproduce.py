"""Reproduces the paper's three scenarios: Table I side by side and Fig. 4-style plots.

Each scenario starts exactly on its path, where the FL law is a 0/0 and the
closed loop is chaotic; following docs/equations.md sec. 10, each figure is the median (and
range) over an ensemble of starts perturbed by 1e-10 (mm, rad), one batched
``vmap`` call per scenario.

Run: ``jneedle-reproduce [--ensemble 16] [--scenarios straight_line,obstacle,helix] [--out out/reproduce]
[--no-x64]`` (installed), or ``python examples/reproduce_paper.py ...`` from a checkout: the same program.
Writes ``fig4_<scenario>.png`` and ``table.json`` (atomically) into ``--out``.
"""

import argparse
import io
import os
import time


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--x64", action=argparse.BooleanOptionalAction, default=True,
                        help="compute in float64 (default; --no-x64 for float32)")
    parser.add_argument("--ensemble", type=int, default=16, help="perturbed starts per scenario (default 16)")
    parser.add_argument("--scenarios", default="straight_line,obstacle,helix", help="comma-separated names")
    parser.add_argument("--out", default=os.path.join("out", "reproduce"), help="folder for PNGs and table.json")
    args = parser.parse_args(argv)
    if args.ensemble < 1:
        parser.error("--ensemble must be >= 1")

    import jax

    jax.config.update("jax_enable_x64", bool(args.x64))
    import matplotlib

    matplotlib.use("Agg")
    import numpy as np

    import jneedle.io
    from jneedle import metrics, plotting, scenarios
    from jneedle.closed_loop import Status

    all_scenarios = scenarios.paper_scenarios()
    names = [n.strip() for n in args.scenarios.split(",") if n.strip()]
    unknown = [n for n in names if n not in all_scenarios]
    if unknown:
        parser.error(f"unknown scenario(s) {unknown}; choose from {sorted(all_scenarios)}")
    os.makedirs(args.out, exist_ok=True)
    print(f"jneedle reproduce: scenarios {', '.join(names)}, {args.ensemble} perturbed starts each, "
          f"{'float64' if args.x64 else 'float32'}; figures and table.json go to {os.path.abspath(args.out)}",
          flush=True)

    rows, table = [], {}
    for name in names:
        scenario = all_scenarios[name]
        # Each scenario's starts come from its own key (its place among the paper's three), so a
        # scenario's figures do not depend on which others run or in what order.
        seed = list(all_scenarios).index(name)
        q0 = scenarios.perturbed_starts(scenario, jax.random.key(seed), args.ensemble)
        start = time.perf_counter()
        trajectories = scenario.run(q0=q0)
        jax.block_until_ready(trajectories)
        first = time.perf_counter() - start
        start = time.perf_counter()
        trajectories = jax.block_until_ready(scenario.run(q0=q0))
        run_time = time.perf_counter() - start
        summary = jax.vmap(lambda t: metrics.tracking_metrics(
            scenario.path, t, target=scenario.target, obstacles=scenario.obstacles,
            omega_max=scenario.omega_max))(trajectories)
        summary = jax.tree.map(np.asarray, summary)
        median = lambda x: float(np.median(x))
        paper = scenarios.PAPER_TABLE_I[name]
        table[name] = {
            "paper_mm": dict(zip(("max_abs_e_y", "max_abs_e_z", "rmse"), paper)),
            "jneedle_median_mm": {k: median(getattr(summary, k)) for k in
                                  ("max_abs_e_y", "max_abs_e_z", "rmse", "target_error", "clearance")},
            "jneedle_range_mm": {k: [float(np.min(getattr(summary, k))), float(np.max(getattr(summary, k)))]
                                 for k in ("max_abs_e_y", "max_abs_e_z", "rmse")},
            "saturated_fraction_median": median(summary.saturated_fraction),
            "status_counts": {Status(int(s)).name: int(np.sum(summary.status == s)) for s in np.unique(summary.status)},
            "gains": {"k1": float(scenario.k1), "k2": float(scenario.k2)},
            "ensemble": args.ensemble,
            "compile_plus_run_s": first,
            "run_s": run_time,
            "steps": scenario.num_steps,
        }
        rows.append((name, paper, summary, first, run_time))
        # Figure of the median-RMSE member.
        member = int(np.argsort(summary.rmse)[len(summary.rmse) // 2])
        one = jax.tree.map(lambda x: x[member], trajectories)
        figure = plotting.plot_rollout(
            scenario.path, one, obstacles=scenario.obstacles, omega_max=float(scenario.omega_max),
            title=f"{name}: k1={float(scenario.k1):g} /mm^2, k2={float(scenario.k2):g} /mm, "
                  f"RMSE {float(summary.rmse[member]):.3f} mm",
            member=f"ensemble member {member} of {args.ensemble} (median RMSE)",
            numbers={"k1": float(scenario.k1), "k2": float(scenario.k2),
                     **{key: float(getattr(summary, key)[member]) for key in
                        ("rmse", "max_abs_e_y", "max_abs_e_z", "target_error", "clearance", "saturated_fraction")},
                     "ensemble median RMSE (mm)": median(summary.rmse)})
        buffer = io.BytesIO()
        figure.savefig(buffer, format="png", dpi=110)
        matplotlib.pyplot.close(figure)
        jneedle.io.write_bytes_atomic(os.path.join(args.out, f"fig4_{name}.png"), buffer.getvalue())
        print(f"  {name}: median RMSE {median(summary.rmse):.3f} mm over {args.ensemble} needles "
              f"({first:.1f} s with compile)", flush=True)

    print(f"\nTable I (mm): paper vs jneedle, median [min, max] over {args.ensemble} perturbed starts, "
          f"{'float64' if args.x64 else 'float32'}")
    print(f"{'scenario':14s} {'':>6s} {'paper':>7s} {'jneedle':>8s} {'range':>18s}")
    for name, paper, summary, first, run_time in rows:
        for label, value, key in zip(("e_y", "e_z", "RMSE"), paper, ("max_abs_e_y", "max_abs_e_z", "rmse")):
            x = getattr(summary, key)
            print(f"{name:14s} {label:>6s} {value:7.3f} {np.median(x):8.3f}   [{x.min():.3f}, {x.max():.3f}]")
        print(f"{'':14s} target error {np.median(summary.target_error):.3f} mm, clearance "
              f"{np.median(summary.clearance):.2f} mm, saturated {np.median(summary.saturated_fraction):.0%}, "
              f"statuses {table[name]['status_counts']}")
        print(f"{'':14s} batch of {args.ensemble} x {table[name]['steps']} steps: "
              f"{first:.1f} s with compile, {run_time:.2f} s after")

    jneedle.io.write_json_atomic(os.path.join(args.out, "table.json"), table)
    print(f"\nfigures and table.json written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
