"""Past one device and past memory: throughput with 1 and 2 host devices, and a million trajectories in chunks.

* ``devices``: N = 16384 helix trajectories (1,000 steps by default) with the
  batch sharded over 1 and over 2 forced host CPU devices
  (``XLA_FLAGS=--xla_force_host_platform_device_count=2``), each in a fresh
  process; prints both throughputs and the ratio.
* ``huge``: N = 1,000,000 trajectories of 1,000 steps, chunked (``chunk_size``
  "auto", or ``--chunk``) with ``save_every = num_steps`` (start and end rows
  only); one call (compile included), its time and the peak resident memory
  of the process.
* ``hosts``: N = 2048 trajectories (``--n``) in 1 process, then sharded over
  2 local processes joined by ``jax.distributed`` (gloo collectives, one host
  device each, as two hosts would be); prints both throughputs and the ratio.
* ``chunks``: in one process, N = 1024 (one vmap), N = 16384 in chunks of
  1024 (``chunk_size="auto"``) and N = 16384 as one vmap, final state only,
  ``--rounds`` interleaved rounds (medians); prints each one's
  trajectory-steps/s and the ratio of the chunked batch to N = 1024 (the
  target: within 10 %). ``--fast-cpu-loops`` sets XLA's one-kernel loop first.
* ``single``: one configuration (``--n``, ``--chunk C|auto|none``, ``--devices``).

Run: ``python benchmarks/scale.py devices|hosts|huge|chunks|single [--n N] [--steps S] [--chunk C]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time


def _run(n: int, steps: int, devices: int, chunk: int | str | None, repeats: int = 1, outputs=None,
         platform: str | None = None) -> dict:
    """One batch of ``n`` helix trajectories: its first call, then the median of ``repeats`` calls (0: none).

    ``outputs``: :func:`jneedle.simulate_batch`'s (None: every row field, at the
    start and the end); ``platform``: run on that platform's first device.
    """
    import contextlib
    import statistics

    import jax
    import jax.numpy as jnp

    import jneedle
    from jneedle import scenarios

    scenario = scenarios.helix()
    controller = jneedle.FLController(k1=float(scenario.k1), k2=float(scenario.k2),
                                      kappa_hat=float(scenario.kappa_hat), lie_derivatives="closed_form")
    placed = jax.default_device(jax.devices(platform)[0]) if platform else contextlib.nullcontext()
    with placed:
        q0 = jnp.tile(jnp.asarray(scenario.q0), (n, 1))
        q0 = q0.at[:, 1].add(jnp.linspace(-0.1, 0.1, n, dtype=q0.dtype))

        def once():
            return jax.block_until_ready(jneedle.simulate_batch(
                scenario.path, q0, controller, kappa=float(scenario.kappa), num_steps=steps,
                target_depth=float(scenario.target_depth), save_every=steps, outputs=outputs,
                devices=jax.devices()[:devices] if devices > 1 else None, chunk_size=chunk))

        start = time.perf_counter()
        result = once()
        first = time.perf_counter() - start
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            result = once()
            times.append(time.perf_counter() - start)
    run = statistics.median(times) if times else first
    return {"n": n, "steps": steps, "devices": devices, "chunk_size": chunk, "first_call_s": first, "run_s": run,
            "trajectory_steps_per_s": n * steps / run, "succeeded": float(jnp.mean(result.succeeded)),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def _chunks(steps: int, rounds: int, fast_cpu_loops: bool, json_file: str | None = None) -> None:
    """N = 1024 against N = 16384 chunked and unchunked, interleaved; prints rows and the chunked ratio."""
    import statistics

    if fast_cpu_loops:
        from jneedle import xla_flags

        print(f"fast CPU loops: {xla_flags.use_fast_cpu_loops()}")
    configs = {"N = 1024, one vmap": (1024, None), "N = 16384, chunks of 1024": (16384, "auto"),
               "N = 16384, one vmap": (16384, None)}
    times = {name: [] for name in configs}
    first = {}
    for round_ in range(rounds + 1):  # round 0 compiles
        for name, (n, chunk) in configs.items():
            row = _run(n, steps, 1, chunk, repeats=0 if round_ == 0 else 1, outputs=())
            if round_ == 0:
                first[name] = row["first_call_s"]
            else:
                times[name].append(row["run_s"])
    rates, rows = {}, []
    for name, (n, chunk) in configs.items():
        run = statistics.median(times[name])
        rates[name] = n * steps / run
        rows.append({"config": name, "n": n, "chunk_size": chunk, "steps": steps, "first_call_s": first[name],
                     "run_s": run, "runs_s": times[name], "trajectory_steps_per_s": rates[name]})
        print(json.dumps(rows[-1]), flush=True)
    chunked = rates["N = 16384, chunks of 1024"] / rates["N = 1024, one vmap"]
    print(f"chunked 16384 / 1024, per trajectory-step: {chunked:.3f} (target >= 0.90); "
          f"one vmap of 16384 / 1024: {rates['N = 16384, one vmap'] / rates['N = 1024, one vmap']:.3f}")
    if json_file:
        with open(json_file, "w") as handle:
            json.dump({"fast_cpu_loops": fast_cpu_loops, "rows": rows, "chunked_over_1024": chunked}, handle, indent=2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("devices", "hosts", "huge", "chunks", "single", "host"))
    parser.add_argument("--rounds", type=int, default=5, help="chunks: interleaved rounds")
    parser.add_argument("--repeats", type=int, default=3, help="single, devices: timed calls after the first (median)")
    parser.add_argument("--fast-cpu-loops", action="store_true", help="chunks: XLA's one-kernel CPU loop")
    parser.add_argument("--json", help="chunks: also write the figures to this file")
    parser.add_argument("--n", type=int)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--chunk", default="auto", help="chunk size, 'auto' (default) or 'none' (one vmap)")
    parser.add_argument("--devices", type=int, default=1)
    parser.add_argument("--processes", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--process-id", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.chunk = None if args.chunk == "none" else args.chunk if args.chunk == "auto" else int(args.chunk)
    if args.what == "single":
        print(json.dumps(_run(args.n, args.steps, args.devices, args.chunk, repeats=args.repeats)))
        return
    if args.what == "chunks":
        _chunks(args.steps, args.rounds, args.fast_cpu_loops, args.json)
        return
    if args.what == "devices":
        rows = []
        for count in (1, 2):
            env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={count}")
            command = [sys.executable, __file__, "single", "--n", str(args.n or 16384), "--steps", str(args.steps),
                       "--devices", str(count), "--chunk", str(args.chunk).lower(), "--repeats", str(args.repeats)]
            done = subprocess.run(command, capture_output=True, text=True, env=env, check=True)
            rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
            print(json.dumps(rows[-1]), flush=True)
        print(f"2 devices / 1 device throughput: {rows[1]['trajectory_steps_per_s'] / rows[0]['trajectory_steps_per_s']:.2f}")
        return
    if args.what == "host":  # one of --processes local processes
        import jax

        if args.processes > 1:
            jax.config.update("jax_cpu_collectives_implementation", "gloo")
            jax.distributed.initialize(coordinator_address=f"127.0.0.1:{args.port}", num_processes=args.processes,
                                       process_id=args.process_id)
        row = _run(args.n, args.steps, len(jax.devices()), args.chunk)
        if args.process_id == 0:
            print(json.dumps(dict(row, processes=args.processes)))
        return
    if args.what == "hosts":
        import socket

        rows = []
        for processes in (1, 2):
            with socket.socket() as probe:
                probe.bind(("127.0.0.1", 0))
                port = probe.getsockname()[1]
            env = dict(os.environ)
            env.pop("XLA_FLAGS", None)
            started = [subprocess.Popen([sys.executable, __file__, "host", "--n", str(args.n or 2048), "--steps",
                                         str(args.steps), "--chunk", str(args.chunk).lower(), "--processes",
                                         str(processes), "--process-id", str(i), "--port", str(port)],
                                        stdout=subprocess.PIPE, text=True, env=env) for i in range(processes)]
            outputs = [process.communicate()[0] for process in started]
            if any(process.returncode for process in started):
                raise SystemExit(f"scale.py hosts: a process of the {processes}-process run failed")
            rows.append(json.loads(outputs[0].strip().splitlines()[-1]))
            print(json.dumps(rows[-1]), flush=True)
        print(f"2 processes / 1 process throughput: "
              f"{rows[1]['trajectory_steps_per_s'] / rows[0]['trajectory_steps_per_s']:.2f}")
        return
    row = _run(args.n or 1_000_000, args.steps, 1, args.chunk, repeats=0)
    print(json.dumps(row))


if __name__ == "__main__":
    main()
