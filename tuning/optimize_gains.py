"""Tunes the FL gains k1, k2 and the planned path by gradient, robustly over uncertain tissue.

With no arguments: the paper's obstacle scenario (the R = 130 mm arc around a
10 mm sphere), tuning gains and path (a quintic Bezier fitted to the arc,
entry point, entry tangent and target fixed) for 2 mm clearance, tracking,
target error, rotation effort and the controller's alignment, over batches of
plants with +-10 % curvature, 0.1 mm entry offsets and 5 mrad heading errors.

Before and after are measured on a held-out batch (other samples than
training) with the real hard-saturated controller, next to the untuned paper
setup (the exact arc and the paper's exact law). Writes into --out:
config.json, checkpoint.npz (every --checkpoint-every steps, atomically),
result.json, paths.png (3D and y, z against depth, before and after, with the
obstacles) and loss.png.

Run: python tuning/optimize_gains.py [--scenario FILE.json] [--tune both] [--steps 40] [--batch 8]
     [--lr 0.05] [--lr-path 0.5] [--seed 0] [--x64] [--out DIR] [--resume]
Exit status: 0 done, 2 bad input (one line on stderr), 130 interrupted (checkpoint saved).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import shlex
import sys
import time

DEFAULT_OUT = os.path.join("runs", "tune")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--scenario", metavar="FILE.json|NAME", default="obstacle",
                        help="a scenario file (schema: README), or one of the paper's scenarios by name: "
                             "straight_line, obstacle, helix")
    parser.add_argument("--tune", choices=("gains", "path", "both"), default="both", help="what to tune")
    parser.add_argument("--steps", type=int, default=40, help="optimizer steps")
    parser.add_argument("--batch", type=int, default=8, help="uncertainty samples per step")
    parser.add_argument("--eval-batch", type=int, default=32, help="held-out samples for before/after")
    parser.add_argument("--lr", type=float, default=0.05, help="Adam learning rate of the log-gains")
    parser.add_argument("--lr-path", type=float, default=0.5, help="Adam learning rate of the control points (mm)")
    parser.add_argument("--clip", type=float, default=10.0, help="global gradient-norm clip")
    parser.add_argument("--truncate", type=int, default=200,
                        help="truncated-backpropagation window (steps; 0: exact gradients, which explode "
                             "over long saturated horizons)")
    parser.add_argument("--damping", type=float, default=0.01, help="damped FL inversion epsilon (mm/rad)")
    parser.add_argument("--degree", type=int, default=5, help="Bezier degree fitted to a non-Bezier path")
    parser.add_argument("--free-end", action="store_true", help="let the path's last point move")
    parser.add_argument("--seed", type=int, default=0, help="training and held-out samples")
    parser.add_argument("--x64", action="store_true", help="compute in float64 (default float32)")
    parser.add_argument("--out", help=f"output folder; default {DEFAULT_OUT}-<scenario>, numbered -2, -3, ... "
                        "when it exists (an explicit --out that exists is refused unless --resume)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    parser.add_argument("--checkpoint-every", type=int, default=5, help="steps between checkpoints")
    parser.add_argument("--print-every", type=int, default=1, help="steps between progress lines")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    args = parser.parse_args(argv)
    for name, minimum in (("steps", 0), ("batch", 1), ("eval_batch", 1), ("truncate", 0), ("degree", 3),
                          ("checkpoint_every", 0), ("print_every", 1)):
        if getattr(args, name) < minimum:
            parser.error(f"--{name.replace('_', '-')} must be >= {minimum}, got {getattr(args, name)}")
    for name in ("lr", "lr_path", "clip"):
        if not getattr(args, name) > 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if not args.damping >= 0:
        parser.error(f"--damping must be >= 0, got {args.damping}")
    if args.resume and not args.out:
        parser.error("--resume needs --out DIR (the folder of the run to continue)")
    return args


def fail(message: str) -> None:
    print(f"optimize_gains: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def choose_out(args, name: str) -> str:
    """The output folder: never an existing one, unless resuming it."""
    if args.resume:
        if not os.path.isfile(os.path.join(args.out, "checkpoint.npz")):
            fail(f"--resume: no checkpoint.npz in {args.out!r}")
        return args.out
    if args.out:
        if os.path.exists(args.out) and (not os.path.isdir(args.out) or os.listdir(args.out)):
            fail(f"--out {args.out!r} exists and is not empty; refusing to overwrite it (pass --resume to "
                 f"continue that run, or choose another folder)")
        return args.out
    base = f"{DEFAULT_OUT}-{name}"
    out, number = base, 1
    while os.path.exists(out):
        number += 1
        out = f"{base}-{number}"
    return out


def progress_line(state, metrics, steps, elapsed, per_step) -> str:
    eta = f"{(steps - state.step) * per_step:.0f} s" if per_step else "?"
    return (f"step {state.step:4d}/{steps} loss {metrics['loss']:.4g} | tracking {metrics['tracking']:.3g} "
            f"target {metrics['target']:.3g} clearance {metrics['clearance_penalty']:.3g} "
            f"effort {metrics['effort']:.3g} saturated {metrics['saturation']:.2f} curvature {metrics['curvature']:.2g} "
            f"alignment {metrics['alignment_penalty']:.3g} | |grad| {metrics['grad_norm']:.2e} | "
            f"min clearance {metrics['clearance']:.2f} mm rmse {metrics['rmse']:.4f} mm "
            f"target err {metrics['target_error']:.4f} mm | k1 {metrics['k1']:.4g} k2 {metrics['k2']:.4g} | "
            f"{elapsed:.0f} s, ETA {eta}")


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", bool(args.x64))
    from jneedle import checkpoints, io, scenario_file, scenarios, tuning

    started = time.perf_counter()
    built_in = scenarios.paper_scenarios()
    if args.scenario in built_in:
        scenario, uncertainty, weights = built_in[args.scenario], tuning.Uncertainty(), tuning.LossWeights()
    else:
        try:
            setup = scenario_file.load_scenario(args.scenario)
        except scenario_file.ScenarioFileError as error:
            fail(str(error))
        scenario, uncertainty, weights = setup.scenario, setup.uncertainty, setup.weights
    try:
        problem, params0 = tuning.problem_from_scenario(
            scenario, uncertainty=uncertainty, weights=weights, tune=args.tune, batch=args.batch,
            degree=args.degree, fix_end=not args.free_end, damping=args.damping, truncate_gradient=args.truncate)
    except ValueError as error:
        fail(str(error))
    scenario_dict = scenario_file.scenario_to_dict(scenario, uncertainty, weights)
    config = {name: getattr(args, name) for name in ("tune", "batch", "eval_batch", "lr", "lr_path", "clip",
                                                    "truncate", "damping", "degree", "free_end", "seed", "x64")}
    fingerprint = hashlib.sha256(json.dumps([scenario_dict, config], sort_keys=True).encode()).hexdigest()
    out = choose_out(args, scenario.name)
    os.makedirs(out, exist_ok=True)
    checkpoint_file = os.path.join(out, "checkpoint.npz")
    if not args.resume:
        io.write_json_atomic(os.path.join(out, "config.json"), {"config": config, "scenario": scenario_dict})
    print(f"jneedle tuning: scenario {scenario.name!r}, tune {args.tune}, {args.steps} steps x {args.batch} "
          f"needles x {scenario.num_steps} control periods, {'float64' if args.x64 else 'float32'}, out {out}",
          flush=True)

    optimizer = tuning.make_optimizer(args.tune, lr_gains=args.lr, lr_path=args.lr_path, clip=args.clip)
    state = checkpoints.TuningState(step=0, params=params0, opt_state=optimizer.init(params0))
    if args.resume:
        for name in os.listdir(out):  # temporary files of writes cut short by a kill
            if name.startswith(".") and name.endswith(".tmp"):
                os.unlink(os.path.join(out, name))
        try:
            state = checkpoints.load_checkpoint(checkpoint_file, state.params, state.opt_state, fingerprint)
        except checkpoints.CheckpointError as error:
            fail(str(error))
        print(f"resuming from step {state.step}", flush=True)
    train_key, held_out_key = jax.random.split(jax.random.key(args.seed))
    update = tuning.make_update(problem, optimizer)

    timing = {"first_step_s": None}
    latest = [state]
    last = [time.perf_counter()]
    per_step = [0.0]

    def report(state, metrics):
        latest[0] = state
        now = time.perf_counter()
        duration, last[0] = now - last[0], now
        if timing["first_step_s"] is None:
            timing["first_step_s"] = duration  # compile + one step
        else:
            per_step[0] = duration if per_step[0] == 0 else 0.8 * per_step[0] + 0.2 * duration
        if state.step % args.print_every == 0 or state.step == args.steps:
            print(progress_line(state, metrics, args.steps, now - started, per_step[0]), flush=True)

    def save(state):
        checkpoints.save_checkpoint(checkpoint_file, state, fingerprint)

    train_started = time.perf_counter()
    try:
        state = tuning.optimize(update, state, steps=args.steps, key=train_key, callback=report,
                                checkpoint_every=args.checkpoint_every, save=save)
    except KeyboardInterrupt:
        command = [sys.executable, *sys.argv] if argv is None else ["tuning/optimize_gains.py", *argv]
        command = [c for c in command if c != "--resume"]
        if "--out" not in command:
            command += ["--out", out]
        print(f"\ninterrupted after step {latest[0].step}; checkpoint saved to "
              f"{checkpoint_file}. Resume with:\n  {shlex.join(command + ['--resume'])}", file=sys.stderr)
        return 130
    train_seconds = time.perf_counter() - train_started

    # Held-out before/after, on the same samples for every row.
    untuned, _ = tuning.held_out_metrics(scenario, scenario.path, scenario.controller(), uncertainty,
                                         held_out_key, args.eval_batch)
    start_metrics, start_trajectories = tuning.evaluate(problem, params0, held_out_key, args.eval_batch)
    tuned_metrics, tuned_trajectories = tuning.evaluate(problem, state.params, held_out_key, args.eval_batch)
    exact, _ = tuning.held_out_metrics(
        scenario, tuning.path_from_params(problem, state.params),
        dataclasses.replace(tuning.controller_from_params(problem, state.params, saturation="hard"), damping=0.0),
        uncertainty, held_out_key, args.eval_batch)
    numeric = [name for name, value in untuned.items() if isinstance(value, float)]
    result = {
        "scenario": scenario_dict,
        "config": dict(config, steps=args.steps),
        "parameters": {"initial": _describe(problem, params0), "tuned": _describe(problem, state.params)},
        "held_out": {
            "samples": args.eval_batch,
            "untuned_paper": dict(untuned, controller="paper's exact law (no damping), scenario path and gains"),
            "initial": dict(start_metrics, controller="the tuning's start: its path and the scenario's gains, "
                                                      "damped law"),
            "tuned": dict(tuned_metrics, controller="tuned path and gains, damped law"),
            "tuned_exact_law": dict(exact, controller="tuned path and gains, the paper's exact law"),
            "change_vs_untuned_paper": {name: tuned_metrics[name] - untuned[name] for name in numeric},
            "change_vs_initial": {name: tuned_metrics[name] - start_metrics[name] for name in numeric},
        },
        "loss_history": list(state.history),
        "timing_s": {"total": time.perf_counter() - started, "training": train_seconds,
                     "first_step_with_compile": timing["first_step_s"], "per_step": per_step[0]},
    }
    io.write_json_atomic(os.path.join(out, "result.json"), result)
    if not args.no_plots:
        _plots(out, scenario, problem, params0, state, start_trajectories, tuned_trajectories)
    rows = (("untuned paper", untuned), ("start", start_metrics), ("tuned", tuned_metrics),
            ("tuned, exact", exact))
    print(f"\nheld-out batch of {args.eval_batch} (mm):")
    print(f"{'':15s} {'clearance':>10s} {'RMSE':>8s} {'target':>8s} {'max|e_y|':>9s} {'max|e_z|':>9s} "
          f"{'saturated':>9s} {'success':>8s}")
    for label, m in rows:
        print(f"{label:15s} {m['clearance']:10.3f} {m['rmse']:8.4f} {m['target_error']:8.4f} "
              f"{m['max_abs_e_y']:9.4f} {m['max_abs_e_z']:9.4f} {m['saturated_fraction']:9.1%} {m['success']:8.1%}")
    k1, k2 = result["parameters"]["tuned"]["k1"], result["parameters"]["tuned"]["k2"]
    print(f"tuned gains k1 = {k1:.4g} /mm^2, k2 = {k2:.4g} /mm; wrote {out}/result.json "
          f"in {result['timing_s']['total']:.0f} s")
    return 0


def _describe(problem, params) -> dict:
    import numpy as np
    from jneedle import scenario_file, tuning

    return {"k1": float(np.exp(params["gains"]["log_k1"])), "k2": float(np.exp(params["gains"]["log_k2"])),
            "path": scenario_file.path_to_dict(tuning.path_from_params(problem, params))}


def _plots(out, scenario, problem, params0, state, start_trajectories, tuned_trajectories) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jneedle import io, plotting, tuning

    figures = {
        "paths.png": plotting.plot_tuning(
            [("start", tuning.path_from_params(problem, params0), start_trajectories),
             ("tuned", tuning.path_from_params(problem, state.params), tuned_trajectories)],
            obstacles=scenario.obstacles, target=scenario.target,
            title=f"{scenario.name}: held-out needles before and after tuning"),
        "loss.png": plotting.plot_loss_history(
            state.history, ("tracking", "target", "clearance_penalty", "alignment_penalty", "effort"),
            title="training loss"),
    }
    for name, figure in figures.items():
        import io as _io

        buffer = _io.BytesIO()
        figure.savefig(buffer, format="png", dpi=110)
        plt.close(figure)
        io.write_bytes_atomic(os.path.join(out, name), buffer.getvalue())


if __name__ == "__main__":
    sys.exit(main())
