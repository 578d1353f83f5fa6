"""Forward vs forward+backward time and peak memory of the tuning loss, with and without jax.checkpoint.

The loss of :func:`jneedle.tuning.loss_and_metrics` (gains and path, the
helix scenario fitted by a quintic Bezier, 14,000 steps, truncated
backpropagation off so the whole horizon is differentiated) for batches of
64 and 256 needles. Each configuration runs in a fresh process so that its
peak resident memory (``resource.getrusage``) is its own; the gradients of
the checkpointed and plain runs are compared.

``--profile`` instead traces one forward and one forward+backward run of
batch ``--batches``' first entry (``jax.profiler``, XLA's default loop) and
prints the kernels per step of each compiled loop and the costliest kernels in
ns per trajectory-step (``kernels.py``'s counters), to show where the
backward pass spends its time.

Run: ``python benchmarks/gradient.py [--batches 64,256] [--steps 14000] [--repeats 3] [--profile]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time


def _loss(batch: int, steps: int, checkpoint: bool):
    """``(loss(params), params)``: the tuning loss of ``batch`` needles on the helix over ``steps`` steps, untruncated."""
    import jax

    from jneedle import scenarios, tuning

    scenario = scenarios.helix()
    scenario = type(scenario)(**{**{f: getattr(scenario, f) for f in scenario.__dataclass_fields__},
                                 "num_steps": steps})
    problem, params = tuning.problem_from_scenario(scenario, tune="both", batch=batch, truncate_gradient=0,
                                                   checkpoint=checkpoint)
    key = jax.random.key(0)
    return (lambda p: tuning.loss_and_metrics(p, key, problem)[0]), params


def single(batch: int, steps: int, checkpoint: bool, repeats: int, x64: bool, grad_file: str) -> dict:
    import jax

    jax.config.update("jax_enable_x64", x64)
    import numpy as np

    loss, params = _loss(batch, steps, checkpoint)
    forward = jax.jit(loss)
    backward = jax.jit(jax.grad(loss))
    result = {"batch": batch, "steps": steps, "checkpoint": checkpoint}
    for name, function in (("forward", forward), ("forward_backward", backward)):
        start = time.perf_counter()
        value = jax.block_until_ready(function(params))
        first = time.perf_counter() - start
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            value = jax.block_until_ready(function(params))
            times.append(time.perf_counter() - start)
        result[f"{name}_s"] = statistics.median(times)
        result[f"{name}_compile_s"] = first - result[f"{name}_s"]
    flat = np.concatenate([np.ravel(np.asarray(leaf)) for leaf in jax.tree.leaves(value)])
    np.save(grad_file, flat)
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return result


def profile(batch: int, steps: int, top: int = 12) -> None:
    """Prints, for the forward and the forward+backward run, the loop's kernel counts and its costliest kernels."""
    import jax

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import kernels

    loss, params = _loss(batch, steps, checkpoint=True)
    for name, function in (("forward", loss), ("forward+backward", jax.grad(loss))):
        compiled = jax.jit(function).lower(params).compile()
        jax.block_until_ready(compiled(params))
        profile = kernels.profile_run(jax, lambda: jax.block_until_ready(compiled(params)), compiled.as_text(),
                                      batch * steps, top=top)
        counts = kernels.loop_profile(compiled.as_text())
        print(f"{name}: {profile['total_ns_per_trajectory_step']:.0f} ns per trajectory-step in "
              f"kernels; its largest loop body: {counts['fusions_per_step']} fusions, "
              f"{counts['transcendentals_per_step']} transcendentals per step")
        for row in profile["kernels"]:
            print(f"  {row['ns_per_trajectory_step']:7.1f} ns/ts {row['calls']:6d} calls {row['operations']:4d} ops "
                  f"{row['kernel']} ({row['shape']})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", default="64,256")
    parser.add_argument("--steps", type=int, default=14_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--x64", action="store_true")
    parser.add_argument("--single", nargs=3, metavar=("BATCH", "CHECKPOINT", "GRAD_FILE"), help=argparse.SUPPRESS)
    parser.add_argument("--json", help="also write the figures to this file")
    parser.add_argument("--profile", action="store_true", help="trace forward and forward+backward instead")
    args = parser.parse_args()
    if args.profile:
        jax_x64 = args.x64
        if jax_x64:
            import jax

            jax.config.update("jax_enable_x64", True)
        profile(int(args.batches.split(",")[0]), args.steps)
        return
    if args.single:
        batch, checkpoint, grad_file = int(args.single[0]), args.single[1] == "1", args.single[2]
        print(json.dumps(single(batch, args.steps, checkpoint, args.repeats, args.x64, grad_file)))
        return

    import numpy as np

    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for batch in (int(b) for b in args.batches.split(",")):
            gradients = {}
            for checkpoint in (True, False):
                grad_file = os.path.join(folder, f"g{batch}{int(checkpoint)}.npy")
                command = [sys.executable, __file__, "--steps", str(args.steps), "--repeats", str(args.repeats),
                           "--single", str(batch), str(int(checkpoint)), grad_file] + (["--x64"] if args.x64 else [])
                done = subprocess.run(command, capture_output=True, text=True)
                if done.returncode != 0:
                    row = {"batch": batch, "checkpoint": checkpoint, "failed": done.stderr.strip().splitlines()[-1:]}
                else:
                    row = json.loads(done.stdout.strip().splitlines()[-1])
                    row["backward_over_forward"] = row["forward_backward_s"] / row["forward_s"]
                    gradients[checkpoint] = np.load(grad_file)
                rows.append(row)
                print(json.dumps(row), flush=True)
            if len(gradients) == 2:
                difference = float(np.max(np.abs(gradients[True] - gradients[False])))
                scale = float(np.max(np.abs(gradients[False])))
                print(f"batch {batch}: max |grad(checkpoint) - grad(plain)| = {difference:.3e} "
                      f"(largest component {scale:.3e})", flush=True)
                rows.append({"batch": batch, "gradient_difference": difference, "gradient_scale": scale})
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(rows, handle, indent=2)


if __name__ == "__main__":
    main()
