"""The rollout on a GPU (issue 16): throughput at N = 1e3 ... 1e6 and the CPU/GPU crossover batch size.

The paper's helix, float32, closed-form a11/a12, ``--steps`` periods
(default 1,000), outputs: the outcome and the final state only
(``outputs=(), save_every=num_steps``), on every platform the process sees
(``cpu`` always; ``gpu`` when JAX has one). For each platform and N: the
first call (compile included), the median of ``--repeats`` later calls and
trajectory-steps/s; then the smallest N at which the GPU beats the CPU.
Batches are chunked on CPU (``chunk_size="auto"``) and one vmap on the GPU.
``--fast-cpu-loops`` runs the CPU with ``jneedle.use_fast_cpu_loops()``.
Needs no GPU: without one it measures the CPU and says so.

Run: ``python benchmarks/gpu.py [--sizes 1000,10000,100000,1000000] [--steps 1000] [--json FILE]``
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def measure(platform: str, n: int, steps: int, repeats: int) -> dict:
    """``scale.py``'s helix batch on ``platform``, the outcome and final state only."""
    from scale import _run

    row = _run(n, steps, 1, "auto" if platform == "cpu" else None, repeats=repeats, outputs=(), platform=platform)
    return dict(row, platform=platform)


def crossover_n(rows: list[dict]) -> int | None:
    """The smallest N timed on both platforms at which the GPU's rate beats the CPU's, or None.

    Args:
        rows: :func:`measure`'s rows (``platform``, ``n``, ``trajectory_steps_per_s``).
    """
    rate = {(row["platform"], row["n"]): row["trajectory_steps_per_s"] for row in rows}
    both = sorted(n for platform, n in rate if platform == "gpu" and ("cpu", n) in rate)
    return next((n for n in both if rate["gpu", n] > rate["cpu", n]), None)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1000,10000,100000,1000000")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cpu-max", type=int, default=100_000, help="largest N timed on the CPU")
    parser.add_argument("--fast-cpu-loops", action="store_true", help="XLA's one-kernel CPU loop")
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    if args.fast_cpu_loops:
        from jneedle import xla_flags

        xla_flags.use_fast_cpu_loops()
    import jax

    from rollout import _machine

    platforms = ["cpu"]
    try:
        if jax.devices("gpu"):
            platforms.append("gpu")
    except RuntimeError:
        print("gpu.py: no GPU in this process; CPU only")
    rows = []
    print(f"{'platform':8s} {'N':>9s} {'first s':>8s} {'run s':>8s} {'traj-steps/s':>13s}")
    for platform in platforms:
        for n in (int(x) for x in args.sizes.split(",")):
            if platform == "cpu" and n > args.cpu_max:
                continue
            row = measure(platform, n, args.steps, args.repeats)
            rows.append(row)
            print(f"{platform:8s} {n:9d} {row['first_call_s']:8.2f} {row['run_s']:8.3f} "
                  f"{row['trajectory_steps_per_s']:13.3e}", flush=True)
    crossover = crossover_n(rows)
    if "gpu" in platforms:
        print(f"crossover: the GPU beats the CPU from N = {crossover}" if crossover else
              "crossover: the GPU did not beat the CPU at the sizes timed on both")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"machine": _machine(), "jax": jax.__version__, "platforms": platforms,
                       "fast_cpu_loops": args.fast_cpu_loops, "rows": rows,
                       "crossover_N": crossover}, handle, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
