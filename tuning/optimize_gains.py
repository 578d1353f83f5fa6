"""Tunes the FL gains k1, k2 and the planned path, robustly over uncertain tissue, with honest before/after.

With no arguments: the built-in scenario ``two_obstacles`` (the paper's arc
around a 10 mm sphere, plus a 3 mm sphere 1 mm from the arc, inside the 2 mm
margin), tuning gains and path (a quintic Bezier fitted to the arc; entry
point, entry tangent and target fixed) for clearance, reach, tracking, target
error and rotation effort, over needles with +-10 % plant curvature, 0.1 mm
entry offsets and 5 mrad heading errors.

Each step estimates the gradient (--estimator: pathwise through a smooth
surrogate, the default; zeroth-order on the real loop; mixed) or, with
--estimator random_search, moves to the best of --pairs random candidates. Every --validate-every
steps the current setup is scored on a fixed validation batch with the real
controller (the paper's exact law, hard saturation) and checked for reach;
the run returns the best feasible candidate, the untuned scenario included,
so it never ends worse than its start on validation. Before and after are
then measured on a separate test batch (--test-batch needles, not used for
training or selection), paired, with 95 % bootstrap intervals and a verdict
per metric. Writes into --out: config.json, checkpoint.npz (every
--checkpoint-every steps, atomically), result.json, tuned_scenario.json (the
selected setup as a ready-to-run scenario file), paths.png and loss.png.

Run: python tuning/optimize_gains.py [--scenario FILE.json|NAME] [--tune both] [--estimator mixed]
     [--steps 40] [--batch 8] [--seed 0] [--x64] [--out DIR] [--resume]
Exit status: 0 done, 2 bad input (one line on stderr), 3 no feasible candidate (the untuned path is out of
reach and no step repaired it; result.json says why), 130 interrupted (checkpoint saved).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import shlex
import sys
import time

DEFAULT_OUT = os.path.join("runs", "tune")
#: Chosen by the tables of benchmarks/tuning.py (docs/tuning.md): at equal rollouts pathwise is best or within
#: 12 % of the best on the three scenarios, and the cheapest per step.
DEFAULT_ESTIMATOR = "pathwise"


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--scenario", metavar="FILE.json|NAME", default="two_obstacles",
                        help="a scenario file (schema: README), a built-in scenario by name (two_obstacles, "
                             "straight_line, obstacle, helix), or planning-SEED (a generated planning problem)")
    parser.add_argument("--tune", choices=("gains", "path", "both"), default="both", help="what to tune")
    parser.add_argument("--init", choices=("path", "straight"), default=None,
                        help="start from the scenario's path, or plan from the straight entry-to-target Bezier "
                             "(default: path; straight for a scenario file without a path)")
    parser.add_argument("--estimator", choices=("pathwise", "zeroth_order", "mixed", "random_search"),
                        default=DEFAULT_ESTIMATOR,
                        help="gradient estimator, or the derivative-free random search (benchmarks/tuning.py "
                             "compares them)")
    parser.add_argument("--pairs", type=int, default=8,
                        help="antithetic pairs of the zeroth-order estimator; candidates of the random search")
    parser.add_argument("--steps", type=int, default=40, help="optimizer steps")
    parser.add_argument("--batch", type=int, default=8, help="training needles per step")
    parser.add_argument("--val-batch", type=int, default=64, help="validation needles (fixed, for selection)")
    parser.add_argument("--validate-every", type=int, default=2, help="steps between validations")
    parser.add_argument("--test-batch", type=int, default=256, help="held-out test needles for before/after")
    parser.add_argument("--lr", type=float, default=0.05, help="Adam learning rate of the log-gains")
    parser.add_argument("--lr-path", type=float, default=0.5, help="Adam learning rate of the control points (mm)")
    parser.add_argument("--clip", type=float, default=10.0, help="global gradient-norm clip")
    parser.add_argument("--sigma-gains", type=float, default=0.05,
                        help="zeroth-order smoothing scale of the log-gains")
    parser.add_argument("--sigma-path", type=float, default=0.5,
                        help="zeroth-order smoothing scale of the control points (mm)")
    parser.add_argument("--truncate", type=int, default=200,
                        help="pathwise: truncated-backpropagation window (steps; 0: exact gradients, which "
                             "explode over long saturated horizons)")
    parser.add_argument("--damping", type=float, default=0.01,
                        help="pathwise: the surrogate's damped FL inversion epsilon (mm/rad)")
    parser.add_argument("--degree", type=int, default=5, help="Bezier degree fitted to a non-Bezier path")
    parser.add_argument("--free-end", action="store_true", help="let the path's last point move")
    parser.add_argument("--seed", type=int, default=0, help="training, validation and test needles")
    parser.add_argument("--x64", action="store_true", help="compute in float64 (default float32)")
    parser.add_argument("--out", help=f"output folder; default {DEFAULT_OUT}-<scenario>, numbered -2, -3, ... "
                        "when it exists (an explicit --out that exists is refused unless --resume)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    parser.add_argument("--checkpoint-every", type=int, default=5, help="steps between checkpoints")
    parser.add_argument("--print-every", type=int, default=1, help="steps between progress lines")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    args = parser.parse_args(argv)
    for name, minimum in (("steps", 0), ("batch", 1), ("val_batch", 2), ("test_batch", 2), ("truncate", 0),
                          ("degree", 3), ("checkpoint_every", 0), ("print_every", 1), ("validate_every", 1),
                          ("pairs", 1)):
        if getattr(args, name) < minimum:
            parser.error(f"--{name.replace('_', '-')} must be >= {minimum}, got {getattr(args, name)}")
    for name in ("lr", "lr_path", "clip", "sigma_gains", "sigma_path"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            parser.error(f"--{name.replace('_', '-')} must be finite and > 0, got {value}")
    if not (math.isfinite(args.damping) and args.damping >= 0):
        parser.error(f"--damping must be finite and >= 0, got {args.damping}")
    if args.init == "straight" and args.tune == "gains":
        parser.error("--init straight plans a path: use --tune path or --tune both")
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


_TERMS = (("tracking", "w_tracking"), ("target", "w_target"), ("clearance", "w_clearance_penalty"),
          ("reach", "w_reach"), ("alignment", "w_alignment_penalty"), ("effort", "w_effort"),
          ("saturation", "w_saturation"), ("curvature", "w_curvature"))


def progress_line(state, metrics, steps, elapsed, per_step) -> str:
    eta = f"{(steps - state.step) * per_step:.0f} s" if per_step else "?"
    terms = " + ".join(f"{label} {metrics[key]:.3g}" for label, key in _TERMS if key in metrics)
    alpha = f" alpha {metrics['alpha']:.2f}" if "alpha" in metrics else ""
    return (f"step {state.step:4d}/{steps} loss {metrics['loss']:.4g} = {terms} | |grad| {metrics['grad_norm']:.2e}"
            f"{alpha} | clearance {metrics['clearance']:.2f} mm rmse {metrics['rmse']:.4f} mm "
            f"target err {metrics['target_error']:.4f} mm | k1 {metrics['k1']:.4g} k2 {metrics['k2']:.4g} | "
            f"{elapsed:.0f} s, ETA {eta}")


def validation_line(state, record) -> str:
    where = "untuned" if record["step"] < 0 else f"step {record['step']}"
    if record["feasible"]:
        status = f"objective {record['objective']:.5g}, completed {record['completed']:.0%}"
    else:
        status = f"infeasible ({record['reason'][:160]})"
    best = "untuned" if state.best_step < 0 else f"step {state.best_step}"
    return f"  validation {where}: {status} | best so far: {best} ({state.best_objective:.5g})"


def load_setup(args):
    """The scenario, uncertainty, weights, and whether a path was given (exits 2 on bad input)."""
    from jneedle import planning, scenario_file, scenarios, tuning

    built_in = scenarios.tuning_scenarios()
    if args.scenario in built_in:
        return built_in[args.scenario], tuning.Uncertainty(), tuning.LossWeights(), True
    if args.scenario.startswith("planning-"):
        seed = args.scenario[len("planning-"):]
        if not seed.isdigit():
            fail(f"--scenario {args.scenario!r}: planning-SEED needs an integer seed >= 0")
        return planning.planning_problem(int(seed)).scenario, tuning.Uncertainty(), tuning.LossWeights(), True
    try:
        setup = scenario_file.load_scenario(args.scenario)
    except scenario_file.ScenarioFileError as error:
        fail(str(error))
    return setup.scenario, setup.uncertainty, setup.weights, setup.path_given


#: Units of the numbers in result.json.
UNITS = {"target_error, rmse, max_abs_e_y, max_abs_e_z, clearance, margin, target_radius": "mm",
         "k1": "1/mm^2", "k2": "1/mm", "objective, loss and its terms": "dimensionless (weighted)",
         "*_rate, success, reached, collided, margin_violated, saturated_fraction": "fraction in [0, 1]",
         "timing_s": "s", "path control points": "mm"}


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", bool(args.x64))
    from jneedle import checkpoints, estimators, io, scenario_file, tuning

    started = time.perf_counter()
    scenario, uncertainty, weights, path_given = load_setup(args)
    if args.init is None:
        args.init = "path" if path_given else "straight"
    if args.init == "straight" and args.tune == "gains":
        fail(f"{args.scenario}: a scenario without a path needs a planned one: use --tune path or --tune both")
    try:
        problem, params0 = tuning.problem_from_scenario(
            scenario, uncertainty=uncertainty, weights=weights, tune=args.tune, batch=args.batch,
            degree=args.degree, fix_end=not args.free_end, damping=args.damping, truncate_gradient=args.truncate,
            init=args.init, sigma_gains=args.sigma_gains, sigma_path=args.sigma_path)
    except ValueError as error:
        fail(str(error))
    estimator = None if args.estimator == "random_search" else estimators.estimator_from_name(args.estimator,
                                                                                              args.pairs)
    scenario_dict = scenario_file.scenario_to_dict(scenario, uncertainty, weights)
    config = {name: getattr(args, name) for name in (
        "tune", "init", "estimator", "pairs", "batch", "val_batch", "validate_every", "test_batch", "lr", "lr_path",
        "clip", "sigma_gains", "sigma_path", "truncate", "damping", "degree", "free_end", "seed", "x64")}
    fingerprint = hashlib.sha256(json.dumps([scenario_dict, config], sort_keys=True).encode()).hexdigest()
    out = choose_out(args, scenario.name)
    os.makedirs(out, exist_ok=True)
    checkpoint_file = os.path.join(out, "checkpoint.npz")
    if not args.resume:
        io.write_json_atomic(os.path.join(out, "config.json"), {"config": config, "scenario": scenario_dict})
    per_step_rollouts = (args.pairs + 1) * args.batch if estimator is None else estimator.rollouts(args.batch)
    print(f"jneedle tuning: scenario {scenario.name!r}, tune {args.tune} (init {args.init}), estimator "
          f"{args.estimator}, {args.steps} steps x {per_step_rollouts} rollouts x {scenario.num_steps} control "
          f"periods, validation {args.val_batch} needles every {args.validate_every} steps, test "
          f"{args.test_batch} needles, {'float64' if args.x64 else 'float32'}, out {out}", flush=True)

    train_key, validation_key, test_key = jax.random.split(jax.random.key(args.seed), 3)
    validation_needles = tuning.sample_conditions(validation_key, scenario, uncertainty, args.val_batch)
    optimizer = tuning.make_optimizer(args.tune, lr_gains=args.lr, lr_path=args.lr_path, clip=args.clip)
    if args.resume:
        for name in os.listdir(out):  # temporary files of writes cut short by a kill
            if name.startswith(".") and name.endswith(".tmp"):
                os.unlink(os.path.join(out, name))
        try:
            state = checkpoints.load_checkpoint(checkpoint_file, params0, optimizer.init(params0), fingerprint)
        except checkpoints.CheckpointError as error:
            fail(str(error))
        print(f"resuming from step {state.step}", flush=True)
    else:
        print("validating the untuned scenario (compiling the validation rollout) ...", flush=True)
        try:
            state = tuning.initial_state(problem, params0, optimizer.init(params0), validation_needles)
        except KeyboardInterrupt:
            # Nothing to resume yet: the folder holds only config.json; say how to start over.
            print(f"\ninterrupted before the first step; remove {out} (or pass another --out) to start again",
                  file=sys.stderr)
            return 130
        checkpoints.save_checkpoint(checkpoint_file, state, fingerprint)  # resumable from here on
        print(validation_line(state, state.validation[0]), flush=True)
    if estimator is None:
        update = tuning.make_random_search_update(problem, args.pairs)
    else:
        update = tuning.make_update(problem, optimizer, estimator)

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

    def report_validation(state, record):
        latest[0] = state
        print(validation_line(state, record), flush=True)
        last[0] = time.perf_counter()

    def save(state):
        checkpoints.save_checkpoint(checkpoint_file, state, fingerprint)

    if args.steps > state.step:
        print(f"compiling the {args.estimator} update (the first step includes it) ...", flush=True)
    train_started = time.perf_counter()
    try:
        state = tuning.optimize(update, state, steps=args.steps, key=train_key,
                                validate_fn=tuning.validation_fn(problem, validation_needles),
                                validate_every=args.validate_every, callback=report,
                                validation_callback=report_validation, checkpoint_every=args.checkpoint_every,
                                save=save)
    except KeyboardInterrupt:
        command = [sys.executable, *sys.argv] if argv is None else ["tuning/optimize_gains.py", *argv]
        command = [c for c in command if c != "--resume"]
        if "--out" not in command:
            command += ["--out", out]
        print(f"\ninterrupted after step {latest[0].step}; checkpoint saved to "
              f"{checkpoint_file}. Resume with:\n  {shlex.join(command + ['--resume'])}", file=sys.stderr)
        return 130
    train_seconds = time.perf_counter() - train_started

    # Held-out test: the same needles for both setups, none used for training or selection.
    try:
        selected = tuning.selected_setup(problem, state)
    except tuning.NoFeasibleCandidate as error:
        io.write_json_atomic(os.path.join(out, "result.json"), {
            "units": UNITS, "scenario": scenario_dict, "config": dict(config, steps=args.steps),
            "selection": {"selected": None, "reason": str(error), "validation": list(state.validation)},
            "loss_history": list(state.history)})
        print(f"optimize_gains: {error}; nothing returned (result.json says why)", file=sys.stderr)
        return 3
    print(f"selected: {selected.label} (validation objective {state.best_objective:.5g}, untuned "
          f"{state.validation[0]['objective']:.5g}); testing both on {args.test_batch} held-out needles ...",
          flush=True)
    keep = 0 if args.no_plots else max(1, scenario.num_steps // 2000)  # rows kept for the figures
    test = tuning.held_out_test(problem, state, test_key, args.test_batch, keep)
    untuned, comparison = tuning.untuned_setup(problem), test["comparison"]
    tuned_scenario = scenario_file.scenario_to_dict(
        dataclasses.replace(scenario, name=f"{scenario.name}-tuned", path=selected.path, k1=selected.k1,
                                   k2=selected.k2), uncertainty, weights)
    result = {
        "units": UNITS,
        "scenario": scenario_dict,
        "config": dict(config, steps=args.steps),
        "parameters": {"untuned": _describe(untuned), "tuned": dict(_describe(selected), selected=selected.label)},
        "selection": {"selected_step": state.best_step, "selected": selected.label,
                      "validation_objective": {"untuned": state.validation[0]["objective"],
                                               "tuned": state.best_objective},
                      "validation_needles": args.val_batch, "validation": list(state.validation)},
        "test": {"needles": args.test_batch,
                 "untuned": dict(test["summary"]["untuned"], controller="the scenario's path and gains, exact law"),
                 "tuned": dict(test["summary"]["tuned"], controller="the selected path and gains, exact law"),
                 "comparison": comparison,
                 "verdicts": {name: entry["verdict"] for name, entry in comparison.items()}},
        "loss_history": list(state.history),
        "timing_s": {"total": time.perf_counter() - started, "training": train_seconds,
                     "first_step_with_compile": timing["first_step_s"], "per_step": per_step[0]},
    }
    io.write_json_atomic(os.path.join(out, "result.json"), result)
    io.write_json_atomic(os.path.join(out, "tuned_scenario.json"), tuned_scenario)
    if not args.no_plots:
        print("plotting ...", flush=True)
        _plots(out, scenario, untuned, selected, state, test["trajectories"]["untuned"],
               test["trajectories"]["tuned"])
    print(f"\nheld-out test batch of {args.test_batch} needles (mm), exact law:")
    print(f"{'':9s} {'objective':>10s} {'target':>8s} {'RMSE':>8s} {'min clear':>9s} {'reached':>8s} "
          f"{'collided':>8s} {'margin!':>8s} {'success':>8s}")
    for label, summary in (("untuned", result["test"]["untuned"]), ("tuned", result["test"]["tuned"])):
        print(f"{label:9s} {summary['objective_mean']:10.4g} {summary['target_error_mean']:8.4f} "
              f"{summary['rmse_mean']:8.4f} {summary['clearance_min']:9.3f} {summary['reached_rate']:8.1%} "
              f"{summary['collided_rate']:8.1%} {summary['margin_violated_rate']:8.1%} {summary['success_rate']:8.1%}")
    print("tuned - untuned, paired 95 % bootstrap interval:")
    for name, entry in comparison.items():
        print(f"  {name:16s} {entry['difference']:+.4g} [{entry['low']:+.4g}, {entry['high']:+.4g}] "
              f"({entry['better']} is better): {entry['verdict']}")
    print(f"selected {selected.label}: k1 = {selected.k1:.4g} /mm^2, k2 = {selected.k2:.4g} /mm; wrote "
          f"{out}/result.json and {out}/tuned_scenario.json in {result['timing_s']['total']:.0f} s")
    return 0


def _describe(setup) -> dict:
    from jneedle import scenario_file

    return {"k1": setup.k1, "k2": setup.k2, "path": scenario_file.path_to_dict(setup.path)}


def _plots(out, scenario, untuned, selected, state, before_trajectories, after_trajectories, shown=32) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import jax
    import matplotlib.pyplot as plt

    from jneedle import io, plotting

    first = lambda trajectories: jax.tree.map(lambda x: x[:shown], trajectories)  # noqa: E731
    figures = {
        "paths.png": plotting.plot_tuning(
            [("untuned", untuned.path, first(before_trajectories)),
             (f"tuned ({selected.label})", selected.path, first(after_trajectories))],
            obstacles=scenario.obstacles, target=scenario.target,
            title=f"{scenario.name}: {shown} held-out test needles before and after tuning"),
        "loss.png": plotting.plot_loss_history(
            state.history, [key for _, key in _TERMS if state.history and key in state.history[0]],
            title="training loss and its weighted terms"),
    }
    for name, figure in figures.items():
        import io as _io

        buffer = _io.BytesIO()
        figure.savefig(buffer, format="png", dpi=110)
        plt.close(figure)
        io.write_bytes_atomic(os.path.join(out, name), buffer.getvalue())


if __name__ == "__main__":
    sys.exit(main())
