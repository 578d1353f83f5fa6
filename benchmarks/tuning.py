"""The tuner's estimators compared: gradient quality, the objective reached at equal rollout budget, planning.

Three parts (run any subset):

* ``estimators``: on each scenario, at the tuner's start, each estimator
  (pathwise, zeroth-order, mixed; their default settings: 8 needles, 8
  antithetic pairs) is drawn ``--seeds`` times with independent needles and
  perturbations; its cosine to a reference gradient of the smoothed real
  objective is reported (mean and spread over seeds), in the scaled
  coordinates ``params / smoothing scale``. The reference is the mean of 16
  independent zeroth-order estimates of 8 pairs x 8 needles each (16x the
  samples of one estimate; the mean of unbiased estimates is unbiased); its
  own noise shows as the cosine between its two halves.
* ``budget``: each method tunes from the same start with the same budget of
  rollouts (trajectory-steps = rollouts x control periods): pathwise (8
  needles per step), zeroth-order (4 pairs x 8 needles), mixed (8 + 4 x 2 x 8),
  and the derivative-free baseline, an elitist random search
  (:func:`jneedle.tuning.make_random_search_update`, 8 candidates + the incumbent
  on 8 needles). All use the same selection (validation every 2 steps on 64
  fixed needles, not counted in the budget) and are scored on the same 256
  held-out test needles; reported: the selected setup's validation and test
  objective (with its paired 95 % interval against the untuned start), test
  success, and wall time.
* ``planning``: the default tuner (``tuning/optimize_gains.py`` defaults, ``--init
  straight``) on generated planning problems (:mod:`jneedle.planning`): solved
  means test-batch worst clearance >= the margin, >= 99 % of needles within
  0.5 mm of the target, and the path within reach.

* ``seeds`` (not run by default): the tuning script as a user runs it, over
  ``--seeds`` x ``--precisions`` x scenarios (the acceptance runs of issue 11):
  per run the selected candidate, validation and test objectives with the
  verdict, target error, success, the tuned clearance, whether any metric
  got significantly worse, and whether the returned path is within reach.

Run: ``python benchmarks/tuning.py [estimators] [budget] [planning] [seeds] [--seeds 5] [--budget 1024]
[--problems 8] [--x64] [--out FILE.json]``. Prints Markdown tables; ``--out`` writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

SCENARIOS = ("two_obstacles", "examples/scenarios/vessel.json", "examples/scenarios/line_sphere.json")


def _load(name):
    from jneedle import scenario_file, scenarios, tuning

    if name in scenarios.tuning_scenarios():
        return scenarios.tuning_scenarios()[name], tuning.Uncertainty(), tuning.LossWeights()
    setup = scenario_file.load_scenario(name)
    return setup.scenario, setup.uncertainty, setup.weights


def _problem(name, **kwargs):
    from jneedle import tuning

    scenario, uncertainty, weights = _load(name)
    return tuning.problem_from_scenario(scenario, uncertainty=uncertainty, weights=weights, **kwargs)


def _flat_scaled(tree, scale):
    import jax.flatten_util
    import numpy as np

    return np.asarray(jax.flatten_util.ravel_pytree(tree)[0] * jax.flatten_util.ravel_pytree(scale)[0])


def _cosine(a, b):
    import numpy as np

    return float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-300))


def estimators_table(names, seeds):
    import functools

    import jax
    import numpy as np

    from jneedle import estimators, tuning

    rows = []
    for name in names:
        problem, params = _problem(name)
        scale = tuning.smoothing_scale(problem, params)
        surrogate = functools.partial(tuning.surrogate_loss, problem=problem)
        objective = functools.partial(tuning.needle_objective, problem=problem)

        def draw(estimator, key):
            needles_key, perturbation_key = jax.random.split(key)
            needles = tuning.sample_conditions(needles_key, problem.scenario, problem.uncertainty, problem.batch)
            return estimator.estimate(surrogate, objective, params, needles, perturbation_key, scale)

        compiled = {}
        for estimator in (estimators.Pathwise(), estimators.ZerothOrder(8), estimators.Mixed(estimators.ZerothOrder(8))):
            compiled[estimator.name] = jax.jit(functools.partial(draw, estimator))
        started = time.perf_counter()
        reference_draws = [_flat_scaled(compiled["zeroth_order"](jax.random.key(10_000 + k))[0], scale)
                           for k in range(16)]
        reference = np.mean(reference_draws, axis=0)
        halves = _cosine(np.mean(reference_draws[:8], axis=0), np.mean(reference_draws[8:], axis=0))
        print(f"  {name}: reference gradient in {time.perf_counter() - started:.0f} s (halves' cosine "
              f"{halves:.3f})", file=sys.stderr, flush=True)
        for label, function in compiled.items():
            function(jax.random.key(0))[0]  # compile
            cosines, seconds, alphas = [], [], []
            for seed in range(seeds):
                started = time.perf_counter()
                gradient, info = jax.block_until_ready(function(jax.random.key(seed + 1)))
                seconds.append(time.perf_counter() - started)
                flat = _flat_scaled(gradient, scale)
                cosines.append(_cosine(flat, reference) if np.all(np.isfinite(flat)) else float("nan"))
                if "alpha" in info:
                    alphas.append(float(info["alpha"]))
            rollouts = {"pathwise": problem.batch, "zeroth_order": 2 * 8 * problem.batch,
                        "mixed": problem.batch + 2 * 8 * problem.batch}[label]
            row = {"scenario": name, "estimator": label, "cosine_mean": float(np.mean(cosines)),
                   "cosine_std": float(np.std(cosines)), "cosine_min": float(np.min(cosines)),
                   "seconds_median": statistics.median(seconds), "rollouts": rollouts,
                   "reference_halves_cosine": halves, "num_steps": problem.scenario.num_steps}
            if alphas:
                row["alpha_mean"] = float(np.mean(alphas))
            rows.append(row)
            print(f"  {name} {label}: cosine {row['cosine_mean']:.3f} +- {row['cosine_std']:.3f}, "
                  f"{row['seconds_median']:.2f} s", file=sys.stderr, flush=True)
    return rows


def _tune(problem, params, update, opt_state, steps, validation_needles, key):
    from jneedle import tuning

    state = tuning.initial_state(problem, params, opt_state, validation_needles)
    return tuning.optimize(update, state, steps=steps, key=key, validate_fn=tuning.validation_fn(problem,
                                                                                                 validation_needles),
                           validate_every=2)


def budget_table(names, budget):
    import jax

    from jneedle import estimators, tuning

    rows = []
    for name in names:
        problem, params = _problem(name)
        train_key, validation_key, test_key = jax.random.split(jax.random.key(0), 3)
        validation_needles = tuning.sample_conditions(validation_key, problem.scenario, problem.uncertainty, 64)
        optimizer = tuning.make_optimizer("both")
        methods = {
            "pathwise": (tuning.make_update(problem, optimizer, estimators.Pathwise()), problem.batch),
            "zeroth_order": (tuning.make_update(problem, optimizer, estimators.ZerothOrder(4)), 2 * 4 * problem.batch),
            "mixed": (tuning.make_update(problem, optimizer, estimators.Mixed(estimators.ZerothOrder(4))),
                      problem.batch + 2 * 4 * problem.batch),
            "random_search": (tuning.make_random_search_update(problem, 8), 9 * problem.batch),
        }
        for label, (update, per_step) in methods.items():
            steps = max(1, budget // per_step)
            started = time.perf_counter()
            opt_state = () if label == "random_search" else optimizer.init(params)
            state = _tune(problem, params, update, opt_state, steps, validation_needles, train_key)
            seconds = time.perf_counter() - started
            test = tuning.held_out_test(problem, state, test_key, 256)
            objective = test["comparison"]["objective"]
            rows.append({"scenario": name, "method": label, "steps": steps, "rollouts": steps * per_step,
                         "trajectory_steps": steps * per_step * problem.scenario.num_steps,
                         "validations": len(state.validation) - 1,
                         "validation_untuned": state.validation[0]["objective"],
                         "validation_selected": state.best_objective, "selected": test["selected"].label,
                         "test_untuned": objective["before"], "test_tuned": objective["after"],
                         "test_difference_low": objective["low"], "test_difference_high": objective["high"],
                         "test_verdict": objective["verdict"],
                         "success_untuned": test["summary"]["untuned"]["success_rate"],
                         "success_tuned": test["summary"]["tuned"]["success_rate"],
                         "target_error_tuned": test["summary"]["tuned"]["target_error_mean"],
                         "seconds": seconds})
            print(f"  {name} {label}: {steps} steps, validation {state.validation[0]['objective']:.4g} -> "
                  f"{state.best_objective:.4g}, test {objective['before']:.4g} -> {objective['after']:.4g} "
                  f"({objective['verdict']}), {seconds:.0f} s", file=sys.stderr, flush=True)
    return rows


def planning_table(problems, x64):
    import subprocess
    import tempfile

    import jax.numpy as jnp

    from jneedle import paths, planning, scenarios

    rows = []
    script = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, "tuning", "optimize_gains.py")
    for seed in range(problems):
        with tempfile.TemporaryDirectory() as folder:
            out = os.path.join(folder, "run")
            command = [sys.executable, script, "--scenario", f"planning-{seed}", "--init", "straight", "--no-plots",
                       "--out", out] + (["--x64"] if x64 else [])
            started = time.perf_counter()
            result = subprocess.run(command, capture_output=True, text=True)
            seconds = time.perf_counter() - started
            if result.returncode != 0:
                rows.append({"problem": seed, "error": _last_line(result.stderr), "seconds": seconds})
                continue
            with open(os.path.join(out, "result.json")) as handle:
                data = json.load(handle)
        tuned, untuned = data["test"]["tuned"], data["test"]["untuned"]
        margin = data["scenario"]["weights"]["margin"]
        problem = planning.planning_problem(seed)
        # Planning problems are Beziers from start to end (the straight start is one too).
        path = paths.Bezier(jnp.asarray(data["parameters"]["tuned"]["path"]["control_points"]))
        kappa_min = float(problem.scenario.kappa) * (1 - data["scenario"]["uncertainty"]["kappa_spread"])
        in_reach = scenarios.turning_limit(path, jnp.asarray(problem.scenario.q0), kappa_min) is None
        solved = tuned["clearance_min"] >= margin and tuned["reached_rate"] >= 0.99 and in_reach
        rows.append({"problem": seed, "obstacles": len(problem.scenario.obstacles),
                     "untuned_clearance_min": untuned["clearance_min"], "tuned_clearance_min": tuned["clearance_min"],
                     "tuned_reached_rate": tuned["reached_rate"], "tuned_success_rate": tuned["success_rate"],
                     "in_reach": in_reach, "solved": bool(solved), "selected": data["selection"]["selected"],
                     "seconds": seconds})
        print(f"  planning-{seed}: {'solved' if solved else 'NOT solved'} (clearance "
              f"{untuned['clearance_min']:.2f} -> {tuned['clearance_min']:.2f} mm, reached "
              f"{tuned['reached_rate']:.1%}, in reach {in_reach}), {seconds:.0f} s", file=sys.stderr, flush=True)
    return rows


def seeds_table(names, seeds, precisions, steps):
    """The tuning script as a user runs it, over seeds x precisions x scenarios; one row per run."""
    import subprocess
    import tempfile

    import jax.numpy as jnp

    from jneedle import scenario_file, scenarios

    rows = []
    script = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, "tuning", "optimize_gains.py")
    for name in names:
        for precision in precisions:
            for seed in range(seeds):
                with tempfile.TemporaryDirectory() as folder:
                    out = os.path.join(folder, "run")
                    command = [sys.executable, script, "--scenario", name, "--seed", str(seed), "--no-plots",
                               "--out", out, "--steps", str(steps)] + (["--x64"] if precision == "float64" else [])
                    started = time.perf_counter()
                    result = subprocess.run(command, capture_output=True, text=True)
                    seconds = time.perf_counter() - started
                    if result.returncode != 0:
                        rows.append({"scenario": name, "precision": precision, "seed": seed,
                                     "error": _last_line(result.stderr)})
                        continue
                    with open(os.path.join(out, "result.json")) as handle:
                        data = json.load(handle)
                    tuned_file = scenario_file.load_scenario(os.path.join(out, "tuned_scenario.json"))
                test, selection = data["test"], data["selection"]
                uncertainty = data["scenario"]["uncertainty"]
                kappa_min = data["scenario"]["needle"]["kappa"] * (1 - uncertainty["kappa_spread"])
                in_reach = scenarios.turning_limit(tuned_file.scenario.path, jnp.asarray(tuned_file.scenario.q0),
                                                   kappa_min) is None
                objective = test["comparison"]["objective"]
                rows.append({
                    "scenario": os.path.basename(name), "precision": precision, "seed": seed,
                    "selected": selection["selected"],
                    "validation_untuned": selection["validation_objective"]["untuned"],
                    "validation_tuned": selection["validation_objective"]["tuned"],
                    "test_objective_untuned": objective["before"], "test_objective_tuned": objective["after"],
                    "objective_verdict": objective["verdict"],
                    "target_error_untuned": test["untuned"]["target_error_mean"],
                    "target_error_tuned": test["tuned"]["target_error_mean"],
                    "target_verdict": test["comparison"]["target_error"]["verdict"],
                    "success_untuned": test["untuned"]["success_rate"], "success_tuned": test["tuned"]["success_rate"],
                    "success_verdict": test["comparison"]["success"]["verdict"],
                    "clearance_tuned": test["tuned"]["clearance_min"],
                    "worse_anywhere": any(entry["verdict"] == "worse" for entry in test["comparison"].values()),
                    "worse_metrics": ",".join(metric for metric, entry in test["comparison"].items()
                                              if entry["verdict"] == "worse"),
                    "in_reach": in_reach, "seconds": seconds})
                row = rows[-1]
                print(f"  {row['scenario']} {precision} seed {seed}: {row['selected']}, objective "
                      f"{row['test_objective_untuned']:.4g} -> {row['test_objective_tuned']:.4g} "
                      f"({row['objective_verdict']}), target {row['target_error_untuned']:.4f} -> "
                      f"{row['target_error_tuned']:.4f}, success {row['success_untuned']:.0%} -> "
                      f"{row['success_tuned']:.0%}, {seconds:.0f} s", file=sys.stderr, flush=True)
    return rows


def _last_line(text):
    lines = text.strip().splitlines()
    return lines[-1] if lines else "(no output)"


def _markdown(rows, columns):
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        cells = []
        for column in columns:
            value = row.get(column, "")
            cells.append(f"{value:.4g}" if isinstance(value, float) else str(value))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("parts", nargs="*", default=["estimators", "budget", "planning"],
                        choices=["estimators", "budget", "planning", "seeds"])
    parser.add_argument("--precisions", default="float32,float64", help="seeds part: comma-separated")
    parser.add_argument("--steps", type=int, default=40, help="seeds part: optimizer steps per run")
    parser.add_argument("--scenarios", default=",".join(SCENARIOS), help="comma-separated names or files")
    parser.add_argument("--seeds", type=int, default=5, help="estimator draws per scenario")
    parser.add_argument("--budget", type=int, default=1024, help="rollouts per tuning run (budget part)")
    parser.add_argument("--problems", type=int, default=8, help="generated planning problems")
    parser.add_argument("--x64", action="store_true")
    parser.add_argument("--out", help="write the numbers to this JSON file")
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", args.x64)
    names = args.scenarios.split(",")
    results = {"date": time.strftime("%Y-%m-%d"), "machine": f"{platform.machine()}, {os.cpu_count()} cores, "
               f"{platform.python_version()}, jax {jax.__version__}", "x64": args.x64}
    if "estimators" in args.parts:
        results["estimators"] = estimators_table(names, args.seeds)
        print("\n" + _markdown(results["estimators"], ["scenario", "estimator", "rollouts", "cosine_mean",
                                                       "cosine_std", "cosine_min", "alpha_mean", "seconds_median",
                                                       "reference_halves_cosine"]), flush=True)
    if "budget" in args.parts:
        results["budget"] = budget_table(names, args.budget)
        print("\n" + _markdown(results["budget"], ["scenario", "method", "steps", "rollouts", "validations",
                                                   "validation_untuned",
                                                   "validation_selected", "test_untuned", "test_tuned",
                                                   "test_verdict", "success_untuned", "success_tuned",
                                                   "target_error_tuned", "seconds"]), flush=True)
    if "planning" in args.parts:
        results["planning"] = planning_table(args.problems, args.x64)
        print("\n" + _markdown(results["planning"], ["problem", "obstacles", "untuned_clearance_min",
                                                     "tuned_clearance_min", "tuned_reached_rate",
                                                     "tuned_success_rate", "in_reach", "solved", "selected",
                                                     "seconds"]), flush=True)
        solved = sum(row.get("solved", False) for row in results["planning"])
        print(f"\nsolved {solved} of {len(results['planning'])} planning problems", flush=True)
    if "seeds" in args.parts:
        results["seeds"] = seeds_table(names, args.seeds, args.precisions.split(","), args.steps)
        print("\n" + _markdown(results["seeds"], ["scenario", "precision", "seed", "selected", "validation_untuned",
                                                  "validation_tuned", "test_objective_untuned", "test_objective_tuned",
                                                  "objective_verdict", "target_error_untuned", "target_error_tuned",
                                                  "success_untuned", "success_tuned", "clearance_tuned",
                                                  "worse_metrics", "in_reach", "seconds"]), flush=True)
    if args.out:
        from jneedle import io

        io.write_json_atomic(args.out, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
