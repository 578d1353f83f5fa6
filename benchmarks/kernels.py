"""The closed loop at the speed of its arithmetic (issue 16): kernels per step, outputs on demand, XLA's loop option.

For the paper's helix (float32, closed-form a11/a12, 14,000 steps) it measures, in
a fresh process per XLA configuration (the option is read when the backend starts):

* the compiled program: operations per step of the time loop (top-level HLO
  instructions in the time step's ``while`` body: each is one dispatched kernel
  on CPU unless the loop is compiled whole), fusions, inner loops (the Newton
  projection), transcendentals written per step (inside the fused computations
  too, not inside the inner loops);
* one trajectory (N = 1): all rows (the default), the rows the metrics read
  (``outputs=METRIC_OUTPUTS``), and the outcome and final state only
  (``outputs=(), save_every=num_steps``); medians of ``--repeats`` interleaved rounds;
* a batch (N = ``--batch``, ``--batch-steps`` steps): trajectory-steps/s, final state only;
* with ``--profile`` (XLA's defaults only: the one-kernel loop has no parts
  to time), where the batch's time goes: ``jax.profiler`` traces one batch
  run and reports each compiled kernel's time in ns per trajectory-step, the
  largest first, with what it computes (its fused operations);
* a lean-step floor written here: a ``lax.scan`` over one ``(N, 5)`` carry
  with 12 transcendentals per step and no loop logic, same N and steps; every
  contender is printed as a ratio to it.

Configurations: XLA's defaults, and ``jneedle.xla_flags.use_fast_cpu_loops()``
(``xla_cpu_small_while_loop_byte_threshold``). Also checks that both give the
final states (float32, printed: the one-kernel loop rounds differently, and
the paper's gains are chaotic, so they agree only at first).

Run: ``python benchmarks/kernels.py [--repeats 5] [--batch 1024] [--profile] [--json FILE]``
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

_TRIVIAL = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast"}
_TRANSCENDENTAL = ("sine", "cosine", "exponential", "exponential-minus-one", "log", "log-plus-one", "atan2", "sqrt",
                   "rsqrt", "power", "tan", "tanh", "logistic", "cbrt")


def _computations(text: str) -> dict[str, list[str]]:
    """``{name: instruction lines}`` of an HLO module's text."""
    blocks, name = {}, None
    text = re.sub(r"/\*.*?\*/", "", text)  # /*index=5*/ inside tuple types
    for line in text.splitlines():
        header = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$", line)
        if header:
            name = header.group(1)
            blocks[name] = []
        elif line.startswith("}"):
            name = None
        elif name is not None and "=" in line:
            blocks[name].append(line.strip())
    return blocks


def _opcode(line: str) -> str:
    match = re.search(r"=\s*(?:\([^=]*\)|[\w\[\]{},:]+)\s+([\w\-]+)\(", line)
    return match.group(1) if match else "?"


def _called(line: str) -> list[str]:
    return re.findall(r"(?:calls|body|condition|to_apply|true_computation|false_computation|branch_computations)="
                      r"\{?%?([\w.\-]+(?:, %?[\w.\-]+)*)\}?", line)


def loop_profile(text: str) -> dict:
    """Per-step counts of the largest ``while`` body (the time step) of a compiled HLO module."""
    blocks = _computations(text)
    bodies = []
    for lines in blocks.values():
        for line in lines:
            if _opcode(line) == "while":
                body = re.search(r"body=%?([\w.\-]+)", line).group(1)
                bodies.append(body)
    # The per-step body: the largest one (the chunk loop of save_every only calls it; the
    # Newton projection's loops inside it are counted as inner loops).
    body = max(bodies, key=lambda b: len(blocks.get(b, [])))

    def transcendentals(name, seen):
        count = 0
        for line in blocks.get(name, []):
            op = _opcode(line)
            count += op in _TRANSCENDENTAL
            for group in _called(line):
                for callee in group.replace("%", "").split(", "):
                    if callee not in seen and op != "while":
                        seen.add(callee)
                        count += transcendentals(callee, seen)
        return count

    ops = [_opcode(line) for line in blocks[body]]
    kernels = [op for op in ops if op not in _TRIVIAL]
    def runs_a_loop(line):  # a while, or a call of the computation XLA wraps a while in
        if _opcode(line) == "while":
            return True
        callee = re.search(r"to_apply=%?([\w.\-]+)", line) if _opcode(line) == "call" else None
        return bool(callee) and any(_opcode(inner) == "while" for inner in blocks.get(callee.group(1), []))

    return {"while_loops": len(bodies), "inner_loops_per_step": sum(map(runs_a_loop, blocks[body])),
            "ops_per_step": len(kernels),
            "fusions_per_step": sum(op == "fusion" for op in kernels),
            "concatenates_per_step": sum(op == "concatenate" for op in kernels),
            "transcendentals_per_step": transcendentals(body, set())}


def _lean_floor(jax, jnp, n, steps, dtype):
    """A scan step with 12 transcendentals on one ``(n, 5)`` carry: what a step cannot beat."""

    def step(q, _):
        c3, s3, c4, s4 = jnp.cos(q[:, 3]), jnp.sin(q[:, 3]), jnp.cos(q[:, 4]), jnp.sin(q[:, 4])
        w = 0.01 * jnp.tanh(q[:, 1] - jnp.sin(q[:, 2])) + 0.001 * jnp.exp(-q[:, 0] * 1e-3)
        r = jnp.sqrt(1.0 + q[:, 1] ** 2) * jnp.cos(q[:, 2] * 1e-3) + jnp.log1p(jnp.abs(q[:, 0])) * 1e-6
        dq = jnp.stack([c4, s4 * c3, s4 * s3, w, 0.002 * r + jnp.arctan2(q[:, 1], 1.0 + q[:, 0]) * 1e-6], axis=1)
        return q + 0.01 * dq, None

    run = jax.jit(lambda q: jax.lax.scan(step, q, None, length=steps)[0])
    return run, jnp.tile(jnp.asarray([0.0, 0.1, 0.0, 0.0, 0.1], dtype), (n, 1))


def kernel_times(trace_events: list[dict], hlo_text: str, trajectory_steps: int, top: int = 12) -> list[dict]:
    """The ``top`` costliest kernels of a profiled run: ns per trajectory-step, calls, what each fuses.

    Args:
        trace_events: the ``traceEvents`` of a ``jax.profiler`` trace (complete events, ``ph = "X"``, us).
        hlo_text: the compiled module's text, to name what each kernel computes.
        trajectory_steps: trajectories x steps of the profiled run.
        top: how many kernels to report.
    """
    import collections

    total, calls = collections.Counter(), collections.Counter()
    for event in trace_events:
        name = event.get("name", "")
        # Python frames ($...), the executor's own spans and the loops (which contain the kernels).
        if event.get("ph") != "X" or name.startswith(("$", "Thunk", "Pjit")) or name.startswith("while"):
            continue
        total[name] += event["dur"]
        calls[name] += 1
    blocks = _computations(hlo_text)
    rows = []
    for name, microseconds in total.most_common(top):
        line = next((line for block in blocks.values() for line in block
                     if re.match(r"(ROOT )?%?" + re.escape(name) + r" =", line)), "")
        callee = re.search(r"calls=%?([\w.\-]+)", line)
        inner = [_opcode(inner) for inner in blocks.get(callee.group(1), [])] if callee else [_opcode(line)]
        fused = collections.Counter(op for op in inner if op not in _TRIVIAL | {"broadcast", "slice"})
        rows.append({"kernel": name, "ns_per_trajectory_step": 1e3 * microseconds / trajectory_steps,
                     "calls": calls[name], "transcendentals": sum(fused[op] for op in _TRANSCENDENTAL),
                     "operations": sum(fused.values()), "concatenate": fused["concatenate"] > 0,
                     "shape": (re.search(r"=\s*(\([^=]*?\)|\S+)", line).group(1) if line else "")})
    return rows


def profile_run(jax, run_batch, lowered_text, trajectory_steps, top: int = 15) -> dict:
    """Traces one run of ``run_batch``: its ``top`` costliest :func:`kernel_times` and the total kernel time."""
    import glob
    import gzip
    import tempfile

    with tempfile.TemporaryDirectory() as directory:
        with jax.profiler.trace(directory):
            run_batch()
        trace = glob.glob(os.path.join(directory, "**", "*.trace.json.gz"), recursive=True)
        with gzip.open(trace[0]) as handle:
            events = json.load(handle)["traceEvents"]
    everything = kernel_times(events, lowered_text, trajectory_steps, top=10_000)
    return {"kernels": everything[:top],
            "total_ns_per_trajectory_step": sum(row["ns_per_trajectory_step"] for row in everything)}


def _time(call, repeats):
    """(first call s, median of ``repeats`` later calls s)."""
    start = time.perf_counter()
    call()
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return first, statistics.median(times) if times else first


def child(args) -> dict:
    import jax

    fast = args.config == "fast"
    if fast:
        from jneedle import xla_flags

        outcome = xla_flags.use_fast_cpu_loops()
    else:
        outcome = "default"
    import jax.numpy as jnp
    import numpy as np

    import jneedle
    from jneedle import closed_loop, metrics, scenarios

    scenario = scenarios.helix()
    dtype = jnp.float32
    steps = args.steps
    controller = jneedle.FLController(k1=float(scenario.k1), k2=float(scenario.k2),
                                      kappa_hat=float(scenario.kappa_hat), omega_max=float(scenario.omega_max),
                                      lie_derivatives="closed_form")
    options = dict(kappa=float(scenario.kappa), v=float(scenario.v), dt=float(scenario.dt),
                   target_depth=float(scenario.target_depth))
    q0 = jnp.asarray(scenario.q0, dtype)
    variants = {"all rows": dict(), "metric rows": dict(outputs=metrics.METRIC_OUTPUTS),
                "final only": dict(outputs=(), save_every=steps)}
    result = {"config": args.config, "use_fast_cpu_loops": outcome, "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
              "steps": steps, "dtype": jnp.dtype(dtype).name, "single": {}, "profile": {}}

    # Compiled-program counts (the same HLO with or without the option: it changes code generation).
    f32 = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    from jneedle import plants, sensing, state_estimation

    lowered_args = [jax.tree.map(f32, scenario.path), q0, jax.tree.map(f32, controller), f32(scenario.kappa),
                    f32(scenario.v), f32(scenario.dt), f32(scenario.target_depth), q0[4], None, None,
                    plants.ReducedBicycle(), sensing.PerfectSensor(), state_estimation.IntegratedCurvature()]
    for name, variant in variants.items():
        outputs = closed_loop._check_outputs(variant.get("outputs"), "kernels")
        text = closed_loop._rollout_jit.lower(*lowered_args, num_steps=steps, checkpoint=False,
                                              save_every=variant.get("save_every", 1), outputs=outputs
                                              ).compile().as_text()
        result["profile"][name] = loop_profile(text)

    run_single = {name: (lambda variant=variant: jax.block_until_ready(
        jneedle.simulate(scenario.path, q0, controller, num_steps=steps, **options, **variant)))
        for name, variant in variants.items()}
    floor_single, floor_q0 = _lean_floor(jax, jnp, 1, steps, dtype)
    run_single["lean-step floor"] = lambda: jax.block_until_ready(floor_single(floor_q0))
    compile_s = {name: _time(call, 0)[0] for name, call in run_single.items()}
    rounds = {name: [] for name in run_single}
    for _ in range(args.repeats):  # interleaved, so that machine noise hits every contender alike
        for name, call in run_single.items():
            rounds[name].append(_time(call, 1)[1])
    for name in run_single:
        result["single"][name] = {"first_call_s": compile_s[name], "run_s": statistics.median(rounds[name]),
                                  "runs_s": rounds[name]}
    final = run_single["final only"]()
    result["final_state"] = np.asarray(final.final_state, float).tolist()

    n, batch_steps = args.batch, args.batch_steps
    rng = np.random.default_rng(0)
    starts = np.tile(np.asarray(scenario.q0, float), (n, 1))
    starts[:, 1:3] += rng.uniform(-0.1, 0.1, (n, 2))
    starts = jnp.asarray(starts, dtype)
    run_batch = lambda: jax.block_until_ready(jneedle.simulate_batch(  # noqa: E731
        scenario.path, starts, controller, num_steps=batch_steps, outputs=(), save_every=batch_steps, **options))
    floor_batch, floor_starts = _lean_floor(jax, jnp, n, batch_steps, dtype)
    batch_calls = {"final only": run_batch, "lean-step floor": lambda: jax.block_until_ready(floor_batch(floor_starts))}
    for call in batch_calls.values():
        call()
    batch_rounds = {name: [] for name in batch_calls}
    for _ in range(args.repeats):
        for name, call in batch_calls.items():
            batch_rounds[name].append(_time(call, 1)[1])
    result["batch"] = {name: {"N": n, "steps": batch_steps, "run_s": statistics.median(times),
                              "trajectory_steps_per_s": n * batch_steps / statistics.median(times)}
                       for name, times in batch_rounds.items()}
    if args.profile and not fast:
        # The traced program and the text that names its kernels must be the same executable.
        batch_jit = jax.jit(lambda starts: jneedle.simulate_batch(
            scenario.path, starts, controller, num_steps=batch_steps, outputs=(), save_every=batch_steps, **options))
        compiled = batch_jit.lower(starts).compile()
        jax.block_until_ready(compiled(starts))
        result["batch_profile"] = profile_run(jax, lambda: jax.block_until_ready(compiled(starts)),
                                                 compiled.as_text(), n * batch_steps)
    return result


def _print(results: list[dict]) -> None:
    print(f"\n{'config':8s} {'N = 1 contender':16s} {'ops/step':>8s} {'fusions':>7s} {'transc.':>7s} "
          f"{'first s':>8s} {'run ms':>8s} {'x floor':>8s}")
    for result in results:
        floor = result["single"]["lean-step floor"]["run_s"]
        for name, timing in result["single"].items():
            profile = result["profile"].get(name, {})
            print(f"{result['config']:8s} {name:16s} {profile.get('ops_per_step', ''):>8} "
                  f"{profile.get('fusions_per_step', ''):>7} {profile.get('transcendentals_per_step', ''):>7} "
                  f"{timing['first_call_s']:8.2f} {1e3 * timing['run_s']:8.1f} {timing['run_s'] / floor:8.1f}")
    print(f"\n{'config':8s} {'batch contender':16s} {'N':>6s} {'steps':>6s} {'traj-steps/s':>13s} {'of floor':>8s}")
    for result in results:
        floor = result["batch"]["lean-step floor"]["trajectory_steps_per_s"]
        for name, timing in result["batch"].items():
            print(f"{result['config']:8s} {name:16s} {timing['N']:6d} {timing['steps']:6d} "
                  f"{timing['trajectory_steps_per_s']:13.3e} {timing['trajectory_steps_per_s'] / floor:8.2f}")
    for result in results:
        if "batch_profile" in result:
            profile = result["batch_profile"]
            print(f"\nwhere the batch's time goes ({result['config']}, N = {result['batch']['final only']['N']}): "
                  f"{profile['total_ns_per_trajectory_step']:.0f} ns per trajectory-step in kernels")
            print(f"{'ns/ts':>7s} {'calls':>6s} {'transc.':>7s} {'ops':>4s} {'concat':>6s} kernel (shape)")
            for row in profile["kernels"]:
                print(f"{row['ns_per_trajectory_step']:7.1f} {row['calls']:6d} {row['transcendentals']:7d} "
                      f"{row['operations']:4d} {'yes' if row['concatenate'] else '':>6s} {row['kernel']} "
                      f"({row['shape']})")
    if len(results) == 2:
        default, fast = results
        for name in ("all rows", "metric rows", "final only"):
            print(f"fast/default, N = 1, {name}: x{default['single'][name]['run_s'] / fast['single'][name]['run_s']:.1f}")
        ratio = (fast["batch"]["final only"]["trajectory_steps_per_s"]
                 / default["batch"]["final only"]["trajectory_steps_per_s"])
        print(f"fast/default, batch: x{ratio:.2f}")
        import numpy as np

        gap = float(np.max(np.abs(np.asarray(default["final_state"]) - np.asarray(fast["final_state"]))))
        print(f"final state, fast vs default (float32): max |difference| = {gap:.3g}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=14_000)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--batch-steps", type=int, default=2_000)
    parser.add_argument("--configs", default="default,fast")
    parser.add_argument("--config", help=argparse.SUPPRESS)
    parser.add_argument("--profile", action="store_true",
                        help="trace the batch (default XLA config) and print each kernel's ns per trajectory-step")
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    if args.config:
        print(json.dumps(child(args)))
        return 0
    from rollout import _machine

    results = []
    for config in args.configs.split(","):
        environment = dict(os.environ)
        command = [sys.executable, os.path.abspath(__file__), "--config", config, "--repeats", str(args.repeats),
                   "--steps", str(args.steps), "--batch", str(args.batch), "--batch-steps", str(args.batch_steps)]
        command += ["--profile"] if args.profile else []
        output = subprocess.run(command, env=environment, check=True, capture_output=True, text=True).stdout
        results.append(json.loads(output.strip().splitlines()[-1]))
        print(f"{config}: done ({results[-1]['use_fast_cpu_loops']})", flush=True)
    _print(results)
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"machine": _machine(), "results": results}, handle, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
