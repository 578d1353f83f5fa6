r"""NeedleBench: FL against sliding mode against duty cycling, on the same needles.

Three steering laws run the same needles through every scenario, on two plants
and behind two sensors, with their published or documented defaults
(untuned rows) and with the parameters the tuner (:mod:`jneedle.tuning`, ``--controller``) finds on
training needles of its own (tuned rows, scored on the table's needles with paired intervals):

* controllers: ``fl`` (the scenario's :class:`jneedle.control.FLController`,
  its gains), ``smc`` (:class:`jneedle.sliding_mode.SlidingMode` of Rucker et al.
  2013, ``kappa_hat`` and ``omega_max`` of the scenario, every other field its
  default), ``duty`` (:class:`jneedle.duty_cycling.DutyCycling`, the same, and
  the loop passes it ``dt``);
* plants: :class:`jneedle.plants.ReducedBicycle` (the paper's model) and
  :class:`jneedle.plants.Unicycle` (the 6-DOF needle);
* sensors: ``ideal`` (:class:`jneedle.sensing.PerfectSensor`) and ``imaging``
  (``Imaging.from_rates(dt, rate_hz=20, latency_s=0.1, noise_std=0.1)``: 20 Hz,
  100 ms, 0.1 mm, one key per needle);
* scenarios: the paper's three, ``two_obstacles``, ``examples/scenarios/vessel.json``
  the generated planning problems ``planning-0`` ... ``planning-7``
  (:func:`jneedle.planning.planning_problem`) and four within a real needle's reach,
  ``planning-6dof-0`` ... ``-3`` (``reach="6dof"``), on their known feasible detour
  (``--planning-path straight``: on the tuner's straight start, which cuts the obstacles).

**Common random numbers.** Per scenario one batch of needles is drawn once, by
:func:`jneedle.tuning.sample_conditions` with the scenario's uncertainty (the
scenario-file defaults: curvature uniform in ``kappa (1 +- 10 %)``, entry offsets
of 0.1 mm and heading errors of 0.005 rad, standard deviations), and one imaging
key; every controller, plant and sensor runs exactly those starts, curvatures and
keys (the JSON records their digests per cell). ``two_obstacles`` has the
obstacle scenario's path, start and needles: it reuses that scenario's
trajectories and differs in its obstacles only. The vessel's degree-4 Bezier is
raised to degree 5 (the same curve, point for point) so that it shares the
planning problems' compiled rollout.

**Per cell** (controller x plant x sensor x scenario): the RMSE of the distance to
the path (median, 95th percentile), the target error (median), the worst
clearance (min over needles) and the share of needles within the margin (2 mm,
``LossWeights.margin``) where there are obstacles, success as
:mod:`jneedle.evaluation` defines it (reached the target depth within 0.5 mm of
the target, no collision, margin kept; share), the total shaft rotation
(``sum |omega| dt / 2 pi`` turns, median), the time at saturation (share of
periods at ``|omega| = omega_max``, median) and the wall time of the batch
(after compile; the compile time is reported on its own). Rows are saved every
``--save-every`` periods; the rotation and the saturation are nevertheless
exact: the loop's running totals (``jneedle.TOTALS``: ``rotation``,
``saturated_steps``, ``active_steps``) count every period the needle advanced.

Outputs: a Markdown table (printed, and the page ``--docs``), the JSON
``--json`` (atomic write) and one PNG per scenario in ``--out``: the
controllers' distance-to-path bands against depth, one panel per plant and
sensor.

Run: ``python benchmarks/needlebench.py`` (float32, 256 needles per cell,
2 worker processes; see docs/needlebench.md for its run time), ``--quick`` for
the smoke test (2 scenarios, 8 needles, 300 periods).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import hashlib
import math
import multiprocessing
import os
import platform
import re
import resource
import shlex
import shutil
import sys
import time

CONTROLLERS = ("fl", "smc", "duty")
PLANTS = ("ReducedBicycle", "Unicycle")
SENSORS = ("ideal", "imaging")
PAPER = ("straight_line", "obstacle", "helix")
#: The issue's 13: the paper's three, the second obstacle, the vessel, 8 generated problems.
DEFAULT_SCENARIOS = PAPER + ("two_obstacles", "vessel") + tuple(f"planning-{seed}" for seed in range(8))
#: ``--scenarios all``: also 4 generated problems within a real (6-DOF) needle's reach, 200 mm deep.
ALL_SCENARIOS = DEFAULT_SCENARIOS + tuple(f"planning-6dof-{seed}" for seed in range(4))
QUICK_SCENARIOS = ("obstacle", "two_obstacles")
VESSEL_FILE = os.path.join("examples", "scenarios", "vessel.json")
TARGET_RADIUS = 0.5  # mm, jneedle.evaluation's default
FIGURE_SCENARIO = "helix"  # the figure copied next to the JSON for docs/needlebench.md
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# ------------------------------------------------------------------------------------------------------------------
# Scenarios, conditions, parts.


def elevate(bezier):
    """The same Bezier curve with one more control point (degree elevation: exact, point for point)."""
    import jax.numpy as jnp
    import numpy as np

    from jneedle.paths import Bezier

    points = np.asarray(bezier.control_points, dtype=float)
    n = len(points) - 1
    raised = [points[0]] + [k / (n + 1) * points[k - 1] + (1 - k / (n + 1)) * points[k] for k in range(1, n + 1)]
    raised.append(points[n])
    return Bezier(jnp.asarray(np.stack(raised), jnp.asarray(bezier.control_points).dtype))


def load_scenarios(names, planning_path="detour"):
    """``{name: dict(scenario, uncertainty, margin, group, note)}``; ``group`` names whose trajectories it uses."""
    from jneedle import objectives, planning, scenario_file, scenarios, tuning

    built_in = scenarios.tuning_scenarios()
    default_weights = objectives.LossWeights()
    out = {}
    for name in names:
        note = ""
        if name in built_in:
            scenario, uncertainty, weights = built_in[name], tuning.Uncertainty(), default_weights
        elif name == "vessel":
            setup = scenario_file.load_scenario(os.path.join(ROOT, VESSEL_FILE))
            scenario = dataclasses.replace(setup.scenario, path=elevate(setup.scenario.path))
            uncertainty, weights = setup.uncertainty, setup.weights
            note = "degree-4 Bezier raised to degree 5 (the same curve)"
        elif (match := re.fullmatch(r"planning-(6dof-)?(\d+)", name)):
            problem = planning.planning_problem(int(match.group(2)), reach="6dof" if match.group(1) else "reduced")
            scenario = problem.scenario
            if planning_path == "detour":
                scenario = dataclasses.replace(scenario, path=problem.detour)
                note = "on its known feasible detour"
            else:
                note = "on the tuner's straight start"
            uncertainty, weights = tuning.Uncertainty(), default_weights
        else:
            raise SystemExit(f"needlebench: unknown scenario {name!r} (known: {', '.join(ALL_SCENARIOS)})")
        scenario.check()
        uncertainty.check(scenario)
        out[name] = dict(scenario=scenario, uncertainty=uncertainty, weights=weights, margin=float(weights.margin),
                         group=name, note=note)
    if "two_obstacles" in out and "obstacle" in out:
        out["two_obstacles"]["group"] = "obstacle"
        out["two_obstacles"]["note"] = "the obstacle scenario's needles and trajectories, its own obstacles"
    return out


def horizon(scenario, save_every, max_steps):
    """The periods run: the scenario's, capped by ``max_steps``, rounded up to a multiple of ``save_every``."""
    steps = scenario.num_steps if not max_steps else min(scenario.num_steps, max_steps)
    return -(-steps // save_every) * save_every


def draw_conditions(specs, needles, seed):
    """Per group: ``q0 (B, 5)``, ``kappa (B,)`` and the imaging key data ``(2,)``, NumPy, drawn once."""
    import jax
    import numpy as np

    from jneedle import tuning

    groups = [name for name, spec in specs.items() if spec["group"] == name]
    out = {}
    for index, name in enumerate(groups):
        spec = specs[name]
        # Keys from the scenario's place in the default list, so that a subset draws the same needles.
        place = scenario_place(name, index)
        drawn = tuning.sample_conditions(jax.random.fold_in(jax.random.key(seed), place), spec["scenario"],
                                         spec["uncertainty"], needles)
        key = jax.random.key_data(jax.random.fold_in(jax.random.key(seed + 1), place))
        out[name] = dict(q0=np.asarray(drawn["q0"]), kappa=np.asarray(drawn["kappa"]), key=np.asarray(key))
    return out


def scenario_place(name, index):
    """A scenario's stream of random numbers: its place in the default list (a subset draws the same needles)."""
    return ALL_SCENARIOS.index(name) if name in ALL_SCENARIOS else 100 + index


def digest(*arrays) -> str:
    import numpy as np

    h = hashlib.sha256()
    for array in arrays:
        array = np.ascontiguousarray(np.asarray(array))
        h.update(str(array.dtype).encode() + str(array.shape).encode() + array.tobytes())
    return h.hexdigest()[:16]


def make_controller(name, scenario, gains=None):
    """The deployed controller ``name`` with ``gains`` (the tuner's physical parameters), default its untuned ones."""
    from jneedle.tunable import get_tunable

    family = get_tunable(name)
    return family.build(scenario, family.initial(scenario) if gains is None else gains, surrogate=False)


def make_plant(name):
    from jneedle import plants

    return {"ReducedBicycle": plants.ReducedBicycle, "Unicycle": plants.Unicycle}[name]()


def make_sensor(name, scenario):
    from jneedle import sensing

    if name == "ideal":
        return sensing.PerfectSensor()
    return sensing.Imaging.from_rates(dt=float(scenario.dt), rate_hz=20.0, latency_s=0.1, noise_std=0.1)


# ------------------------------------------------------------------------------------------------------------------
# The tuned columns: the tuner (jneedle.tuning, --controller) on training needles of its own.

#: The tuner's budget per controller x plant x scenario (``--quick``: QUICK_TUNER). Random search: ``steps``
#: steps of ``population`` candidates and the incumbent on ``batch`` fresh needles each; validation on
#: ``val_batch`` fixed needles every ``validate_every`` steps, the untuned parameters the first candidate.
TUNER = dict(estimator="random_search", population=4, batch=8, steps=12, val_batch=32, validate_every=4, lr=0.1)
QUICK_TUNER = dict(TUNER, population=1, batch=2, steps=1, val_batch=4, validate_every=1)
#: The tuner's needles come from ``key(seed + TUNING_SEED_OFFSET)``, the table's from ``key(seed)`` and
#: ``key(seed + 1)``: no needle the table is scored on was used for training or selection.
TUNING_SEED_OFFSET = 1000


def tune_task(task):
    """Tunes one controller's parameters on one plant, for every scenario; returns ``{scenario: record}``.

    Gains only (the path is the scenario's, the same for every controller), ideal sensor, the scenario's
    uncertainty and weights, the horizon the table runs. A path beyond the plant's reach
    (:func:`jneedle.tuning.infeasibility`: for the 6-DOF needle its curvature) is not tuned: the record says why.
    """
    import jax

    from jneedle import tuning

    controller_name, plant_name = task["cell"]
    settings = task["tuner"]
    cache_key = (tuple(task["scenarios"]), task["planning_path"])
    if cache_key not in _SPECS:
        _SPECS[cache_key] = load_scenarios(*cache_key)
    records = {}
    for index, (name, spec) in enumerate(_SPECS[cache_key].items()):
        if task["tune_scenarios"] is not None and name not in task["tune_scenarios"]:
            continue
        started, compiled = time.perf_counter(), _COMPILE_SECONDS[0]
        scenario = dataclasses.replace(spec["scenario"],
                                       num_steps=horizon(spec["scenario"], task["save_every"], task["max_steps"]))
        plant = None if plant_name == "ReducedBicycle" else make_plant(plant_name)
        problem, params = tuning.problem_from_scenario(scenario, uncertainty=spec["uncertainty"],
                                                       weights=spec["weights"], tune="gains",
                                                       batch=settings["batch"], controller=controller_name,
                                                       plant=plant)
        untuned = tuning.untuned_setup(problem)
        reason = tuning.infeasibility(problem, scenario.path, untuned.gains)
        record = dict(untuned=untuned.gains, gains=None, reason=reason)
        if reason is None:
            key = jax.random.fold_in(jax.random.key(task["seed"] + TUNING_SEED_OFFSET), scenario_place(name, index))
            train_key, validation_key = jax.random.split(key)
            needles = tuning.sample_conditions(validation_key, scenario, spec["uncertainty"], settings["val_batch"])
            if settings["estimator"] == "random_search":
                update, opt_state = tuning.make_random_search_update(problem, settings["population"]), ()
            else:
                optimizer = tuning.make_optimizer("gains", lr_gains=settings["lr"])
                update, opt_state = tuning.make_update(problem, optimizer), optimizer.init(params)
            state = tuning.initial_state(problem, params, opt_state, needles)
            state = tuning.optimize(update, state, steps=settings["steps"], key=train_key,
                                    validate_fn=tuning.validation_fn(problem, needles),
                                    validate_every=settings["validate_every"])
            try:
                selected = tuning.selected_setup(problem, state)
                record.update(gains=selected.gains, selected=selected.label)
            except tuning.NoFeasibleCandidate as error:
                record.update(reason=str(error))
            record.update(validation_untuned=state.validation[0]["objective"],
                          validation_tuned=state.best_objective)
        record.update(seconds=round(time.perf_counter() - started, 2),
                      compile_s=round(_COMPILE_SECONDS[0] - compiled, 2))
        records[name] = record
        what = (f"{record.get('selected')}: " + ", ".join(f"{k} {v:.4g}" for k, v in record["gains"].items())
                if record["gains"] else f"not tuned ({record['reason'][:60]})")
        print(f"  tuned {controller_name:4s} {plant_name:14s} {name:14s} {record['seconds']:6.1f} s: {what}",
              flush=True)
    return dict(cell=task["cell"], records=records)


# ------------------------------------------------------------------------------------------------------------------
# A worker: one controller x plant x sensor over every scenario.

_COMPILE_SECONDS = [0.0]
_SPECS: dict = {}  # a worker's scenarios, built once


def _worker_init(x64: bool) -> None:
    import jax

    if x64:
        jax.config.update("jax_enable_x64", True)
    jax.monitoring.register_event_duration_secs_listener(_on_event)


def _on_event(name, seconds, **_):
    if name.startswith("/jax/core/compile/"):
        _COMPILE_SECONDS[0] += seconds


def _percentile(values, q):
    import numpy as np

    values = np.asarray(values, float)
    return float(np.percentile(values, q)) if values.size else float("nan")


def _run_batch(task, scenario, controller, conditions):
    """One batch: ``(trajectories, wall s after compile, compile s)``."""
    import jax

    controller_name, plant_name, sensor_name = task["cell"]
    q0 = jax.numpy.asarray(conditions["q0"])  # drawn in the run's precision
    kappa = jax.numpy.asarray(conditions["kappa"])
    key = jax.random.wrap_key_data(jax.numpy.asarray(conditions["key"]))
    steps = horizon(scenario, task["save_every"], task["max_steps"])
    compiled_before = _COMPILE_SECONDS[0]
    clock = time.perf_counter()
    trajectories = scenario.run(controller=controller, q0=q0, kappa=kappa,
                                num_steps=steps, save_every=task["save_every"], plant=make_plant(plant_name),
                                sensor=make_sensor(sensor_name, scenario), key=key)
    jax.block_until_ready(trajectories)
    compile_seconds = _COMPILE_SECONDS[0] - compiled_before
    return trajectories, time.perf_counter() - clock - compile_seconds, compile_seconds


def _score(task, spec, trajectories, conditions, wall, compile_seconds, shared_run, setting):
    """``(cell dict, Outcomes, distance bands)`` of one scenario's batch."""
    import numpy as np

    from jneedle import evaluation
    from jneedle.closed_loop import Status
    from jneedle.plotting import distance_bands

    controller_name, plant_name, sensor_name = task["cell"]
    member = spec["scenario"]
    rotation = np.asarray(trajectories.rotation, float) / (2 * math.pi)
    saturated = (np.asarray(trajectories.saturated_steps, float)
                 / np.maximum(np.asarray(trajectories.active_steps, float), 1))
    clock, compiled = time.perf_counter(), _COMPILE_SECONDS[0]
    result = evaluation.batch_outcomes(member.path, trajectories, target=member.target, obstacles=member.obstacles,
                                       omega_max=float(member.omega_max), margin=spec["margin"],
                                       target_radius=TARGET_RADIUS)
    evaluation_seconds, evaluation_compile = time.perf_counter() - clock, _COMPILE_SECONDS[0] - compiled
    has_obstacles = len(member.obstacles) > 0
    cell = dict(
        controller=controller_name, plant=plant_name, sensor=sensor_name, scenario=spec["name"],
        setting=setting, needles=int(trajectories.distance.shape[0]),
        num_steps=horizon(member, task["save_every"], task["max_steps"]),
        rmse_median=_percentile(result.rmse, 50), rmse_p95=_percentile(result.rmse, 95),
        target_error_median=_percentile(result.target_error, 50),
        clearance_min=float(np.min(result.clearance)) if has_obstacles else None,
        margin=spec["margin"] if has_obstacles else None,
        margin_violated=float(np.mean(result.margin_violated)) if has_obstacles else None,
        success=float(np.mean(result.success)), reached=float(np.mean(result.reached)),
        collided=float(np.mean(result.collided)) if has_obstacles else None,
        reached_no_collision=float(np.mean(result.reached * (1 - result.collided))),
        turns_median=_percentile(rotation, 50), saturated_median=_percentile(saturated, 50),
        wall_s=round(wall, 3), compile_s=round(compile_seconds, 3), shared_run=shared_run,
        evaluation_s=round(evaluation_seconds, 3), evaluation_compile_s=round(evaluation_compile, 3),
        statuses={status.name: int(np.sum(result.status == status)) for status in Status
                  if np.any(result.status == status)},
        inputs_digest=digest(conditions["q0"], conditions["kappa"], conditions["key"]),
        observed_starts_digest=digest(np.asarray(trajectories.state[:, 0, :4])),
    )
    edges = np.linspace(float(np.asarray(member.q0)[0]), float(member.target_depth), 57)
    found = distance_bands(np.asarray(trajectories.state[..., 0]), np.asarray(trajectories.distance),
                           np.asarray(trajectories.active), bins=edges, statistic="max")
    return cell, result, {k: np.asarray(found[k]).tolist() for k in ("centers", "median", "low", "high")}


#: The metrics of the tuned-vs-untuned paired comparison on the table's needles.
COMPARED = ("rmse", "target_error", "success", "margin_violated")


def run_task(task):
    """Runs one (controller, plant, sensor) over every scenario group, untuned and tuned; cells and bands.

    The tuned controller of a scenario (``task["tuned"]``: its parameters, or none) runs the same needles
    as the untuned one, on that scenario alone (``two_obstacles`` has parameters of its own).
    """
    from jneedle import evaluation

    controller_name, plant_name, sensor_name = task["cell"]
    cache_key = (tuple(task["scenarios"]), task["planning_path"])
    if cache_key not in _SPECS:
        _SPECS[cache_key] = load_scenarios(*cache_key)
    specs = _SPECS[cache_key]
    cells, bands = [], {}
    for group in [name for name, spec in specs.items() if spec["group"] == name]:
        conditions = task["conditions"][group]
        trajectories, wall, compile_seconds = _run_batch(task, specs[group]["scenario"], make_controller(
            controller_name, specs[group]["scenario"]), conditions)
        for name in [name for name, other in specs.items() if other["group"] == group]:
            spec = dict(specs[name], name=name)
            cell, untuned, bands[name] = _score(task, spec, trajectories, conditions, wall, compile_seconds,
                                                None if name == group else group, "untuned")
            cells.append(cell)
            gains = task["tuned"].get(name)
            if gains is None:
                continue
            tuned_trajectories, tuned_wall, tuned_compile = _run_batch(
                task, spec["scenario"], make_controller(controller_name, spec["scenario"], gains), conditions)
            cell, tuned, bands[f"{name}/tuned"] = _score(task, spec, tuned_trajectories, conditions, tuned_wall,
                                                         tuned_compile, None, "tuned")
            comparison = evaluation.compare(untuned, tuned)
            cell.update(gains=gains, comparison={k: comparison[k] for k in COMPARED if k in comparison})
            cells.append(cell)
        print(f"  {controller_name:4s} {plant_name:14s} {sensor_name:7s} {group:14s} {wall:6.1f} s "
              f"+ compile {compile_seconds:5.1f} s", flush=True)
    return dict(cell=task["cell"], cells=cells, bands=bands)


# ------------------------------------------------------------------------------------------------------------------
# Output: table, figures, page.


def fmt(value, digits=3, percent=False):
    if value is None:
        return "-"
    if isinstance(value, float) and not math.isfinite(value):
        return "nan"
    if percent:
        return f"{100 * value:.0f} %"
    if abs(value) >= 100:
        return f"{value:.0f}"
    return f"{value:.{digits}g}"


TABLE_HEADER = ("| scenario | plant | sensor | controller | setting | RMSE median | RMSE p95 | target error median | "
                "worst clearance | margin violated | success | turns | time saturated | wall s | "
                "tuned - untuned, paired 95 % |\n"
                "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
SETTINGS = ("untuned", "tuned")


def _setting(cell):
    return cell.get("setting", "untuned")


def paired_text(cell):
    """``RMSE -0.012 [-0.015, -0.009] mm, success +3 % [0, 6]``: the tuned cell's paired intervals."""
    parts = []
    for name, label, scale, unit in (("rmse", "RMSE", 1, " mm"), ("success", "success", 100, " %")):
        entry = (cell.get("comparison") or {}).get(name)
        if entry is None:
            continue
        word = {"improved": "better", "worse": "worse"}.get(entry["verdict"], "n.s.")
        parts.append(f"{label} {scale * entry['difference']:+.3g} [{scale * entry['low']:+.3g}, "
                     f"{scale * entry['high']:+.3g}]{unit} {word}")
    return ", ".join(parts) or "-"


def table_rows(cells, scenario_order):
    order = {name: i for i, name in enumerate(scenario_order)}
    rows = []
    key = lambda c: (order[c["scenario"]], PLANTS.index(c["plant"]), SENSORS.index(c["sensor"]),  # noqa: E731
                     SETTINGS.index(_setting(c)), CONTROLLERS.index(c["controller"]))
    best = {}
    for c in cells:
        group = (c["scenario"], c["plant"], c["sensor"], _setting(c))
        best.setdefault(group, []).append(c)
    for c in sorted(cells, key=key):
        group = best[(c["scenario"], c["plant"], c["sensor"], _setting(c))]
        lowest = min(o["rmse_median"] for o in group)
        highest = max(o["success"] for o in group)
        rmse = fmt(c["rmse_median"])
        rmse = f"**{rmse}**" if c["rmse_median"] == lowest and len(group) > 1 else rmse
        success = fmt(c["success"], percent=True)
        success = f"**{success}**" if c["success"] == highest and highest > 0 and len(group) > 1 else success
        wall = f"{c['wall_s']:.1f}" + (" (shared)" if c["shared_run"] else "")
        rows.append(f"| {c['scenario']} | {c['plant']} | {c['sensor']} | {c['controller']} | {_setting(c)} | "
                    f"{rmse} | {fmt(c['rmse_p95'])} | {fmt(c['target_error_median'])} | {fmt(c['clearance_min'])} | "
                    f"{fmt(c['margin_violated'], percent=True)} | {success} | {fmt(c['turns_median'])} | "
                    f"{fmt(c['saturated_median'], percent=True)} | {wall} | {paired_text(c)} |")
    return rows


def summary_rows(cells, setting="untuned"):
    """Per plant x sensor x controller: mean success over scenarios, scenarios where it is best.

    ``setting="tuned"``: over the scenarios where every controller has a tuned cell.
    """
    rows = []
    for plant in PLANTS:
        for sensor in SENSORS:
            chosen = [c for c in cells if c["plant"] == plant and c["sensor"] == sensor and _setting(c) == setting]
            counts = {}
            for c in chosen:
                counts[c["scenario"]] = counts.get(c["scenario"], 0) + 1
            complete = max(counts.values(), default=0)
            chosen = [c for c in chosen if counts[c["scenario"]] == complete]
            scenarios = sorted({c["scenario"] for c in chosen})
            if not scenarios:
                continue
            for controller in CONTROLLERS:
                mine = {c["scenario"]: c for c in chosen if c["controller"] == controller}
                if not mine:
                    continue
                wins_rmse = wins_success = 0
                for name in scenarios:
                    others = [c for c in chosen if c["scenario"] == name]
                    if mine[name]["rmse_median"] == min(o["rmse_median"] for o in others):
                        wins_rmse += 1
                    top = max(o["success"] for o in others)
                    if top > 0 and mine[name]["success"] == top:
                        wins_success += 1
                success = sum(c["success"] for c in mine.values()) / len(mine)
                rmse = sorted(c["rmse_median"] for c in mine.values())[len(mine) // 2]
                turns = sorted(c["turns_median"] for c in mine.values())[len(mine) // 2]
                rows.append(f"| {plant} | {sensor} | {setting} | {controller} | {100 * success:.0f} % | {wins_success} / "
                            f"{len(scenarios)} | {wins_rmse} / {len(scenarios)} | {fmt(rmse)} | {fmt(turns)} |")
    return rows


SUMMARY_HEADER = ("| plant | sensor | setting | controller | mean success | best success in | lowest median RMSE in | "
                  "median of the median RMSEs (mm) | median turns |\n|---|---|---|---|---|---|---|---|---|")


def fl_verdicts(cells, setting="untuned"):
    """Lines that say, with numbers, where FL beats both others and where it loses to one of them."""
    groups = {}
    for c in (c for c in cells if _setting(c) == setting):
        groups.setdefault((c["scenario"], c["plant"], c["sensor"]), {})[c["controller"]] = c
    wins, losses = [], []
    for (scenario, plant, sensor), by in groups.items():
        if "fl" not in by or len(by) < 2:
            continue
        fl = by["fl"]
        others = {k: v for k, v in by.items() if k != "fl"}
        where = f"{scenario}, {plant}, {sensor}"
        best_other = max(others.values(), key=lambda c: (c["success"], -c["rmse_median"]))
        if fl["success"] > best_other["success"]:
            wins.append((fl["success"] - best_other["success"],
                         f"{where}: success {100 * fl['success']:.0f} % vs {best_other['controller']} "
                         f"{100 * best_other['success']:.0f} % (RMSE {fmt(fl['rmse_median'])} vs "
                         f"{fmt(best_other['rmse_median'])} mm)"))
        elif fl["success"] < best_other["success"]:
            losses.append((best_other["success"] - fl["success"],
                           f"{where}: success {100 * fl['success']:.0f} % vs {best_other['controller']} "
                           f"{100 * best_other['success']:.0f} % (RMSE {fmt(fl['rmse_median'])} vs "
                           f"{fmt(best_other['rmse_median'])} mm)"))
    wins.sort(key=lambda item: -item[0])
    losses.sort(key=lambda item: -item[0])
    return [text for _, text in wins], [text for _, text in losses]


def plot_scenario(name, bands_by_cell, path_png, spec):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    colours = {"fl": "tab:blue", "smc": "tab:orange", "duty": "tab:green"}
    fig, axes = plt.subplots(len(PLANTS), len(SENSORS), figsize=(11, 6.5), sharex=True, squeeze=False)
    for i, plant in enumerate(PLANTS):
        for j, sensor in enumerate(SENSORS):
            ax = axes[i][j]
            for controller in CONTROLLERS:
                bands = bands_by_cell.get((controller, plant, sensor))
                if bands is None:
                    continue
                centers = np.asarray(bands["centers"], float)
                floor = 1e-4  # mm: the log axis' bottom
                median, low, high = (np.maximum(np.asarray(bands[k], float), floor) for k in ("median", "low", "high"))
                ax.plot(centers, median, color=colours[controller], lw=1.5, label=f"{controller}: median")
                ax.fill_between(centers, low, high, color=colours[controller], alpha=0.2, lw=0,
                                label=f"{controller}: 5-95 % of needles")
            ax.set_yscale("log")
            ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
            ax.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))
            ax.yaxis.set_minor_formatter(NullFormatter())
            ax.set_title(f"{plant}, {sensor}", fontsize=10)
            ax.grid(alpha=0.3, which="both")
            if i == len(PLANTS) - 1:
                ax.set_xlabel("depth x (mm)")
            if j == 0:
                ax.set_ylabel("distance to path (mm)\nmax per needle and bin")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, ncol=6, loc="lower center", frameon=False)
    fig.suptitle(f"{name}: distance to the path against depth, untuned controllers, "
                 f"{spec['needles']} needles (common random numbers)", fontsize=11)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path_png, dpi=72)
    plt.close(fig)


PAGE = """# NeedleBench: FL against sliding mode against duty cycling

[README](../README.md) · [the loop's parts](closed-loop.md) · [plants](plants.md) · [tuning](tuning.md)

`benchmarks/needlebench.py` runs the paper's feedback-linearization controller (`fl`), the sliding-mode law of
Rucker et al. 2013 (`smc`, `jneedle.sliding_mode.SlidingMode`) and duty-cycled spinning (`duty`,
`jneedle.duty_cycling.DutyCycling`) on the same needles: per scenario one batch drawn once
(`jneedle.tuning.sample_conditions` with the scenario-file defaults: curvature uniform in kappa (1 +- 10 %), entry
offsets 0.1 mm and heading errors 0.005 rad, standard deviations) and one imaging key per needle, run by every
controller on both plants (`ReducedBicycle`, the paper's model; `Unicycle`, the 6-DOF needle) behind both sensors
(`ideal`: `PerfectSensor`; `imaging`: 20 Hz, 100 ms latency, 0.1 mm noise). The JSON records, per cell, the digest
of the starts, curvatures and keys it ran and of the row-0 tips it started from: they are the same in every cell of
a scenario.

**Untuned rows.** Every controller runs with its published or documented defaults: FL with the
scenario's gains, `SlidingMode(kappa_hat, omega_max)` and `DutyCycling(kappa_hat, omega_max)` with every other
field at its default (look-ahead 5 mm and 20 mm, hold band 0.1 rad, cycle 2 s, ...). So FL runs with gains picked
by a sweep on the paper's scenarios (the vessel and the planning problems carry the helix's gains, 25 and 10), the
other two at their documented defaults; none was tuned for these needles.

**Tuned rows.** The tuner is the same for the three laws: the derivative-free random search
(`--estimator random_search` of `tuning/optimize_gains.py`) by default, because the pathwise gradient through the
smooth surrogates of sliding mode and duty cycling points away from the hard law's objective (helix, 10 steps of 8
needles: sliding mode's validation objective 1.49 untuned -> 3.39 after pathwise steps, 0.59 after random search;
`--tune-estimator pathwise` runs it). Tuning is the benchmark's training stage: its record
(`benchmarks/results/needlebench-DATE-tuning.json`) is kept, and a run scores the newest one made for its settings
and tuner budget on the table's own needles (`--tuned JSON` names one; `--retune` tunes again: 26 min on 2 shared
cores when the stored record was made).

{tuned}

The planning problems run on their known feasible detour (`PlanningProblem.detour`: the same entry, heading and
target, 3 mm clear of every sphere), not on the tuner's straight start, which cuts or grazes the spheres by
construction (`--planning-path straight` runs that instead). Rerun:

```bash
python benchmarks/needlebench.py          # the default size: the 13 scenarios of the issue, 256 needles, about 12 min
python benchmarks/needlebench.py --scenarios all  # and the 4 planning-6dof problems: this page, about 20 min
python benchmarks/needlebench.py --quick  # smoke test (tests/test_needlebench.py): 2 scenarios, 8 needles, 300 periods
python benchmarks/needlebench.py --from-json benchmarks/results/needlebench-DATE.json  # the page again, no runs
```

## How it was run

{run}

The rotation (turns, `sum |omega| dt / 2 pi`) and the time at saturation (share of periods with
`|omega| = omega_max`) are counted in every period, not on the saved rows (a wrapper around the controller keeps
the totals). Success is `jneedle.evaluation`'s: reached the target depth within 0.5 mm of the target, no collision,
and the margin (2 mm) kept; "margin violated" is the share of needles that came within the margin of an obstacle.
Wall times are per batch of {needles} needles after compile, measured in one of {workers} worker processes that
shared the machine's cores; `two_obstacles` reuses the obstacle scenario's trajectories
(same path, start and needles) and is evaluated on its own obstacles, so its wall time is that run's.

## Summary

{headline}

{summary_header}
{summary}

**Where FL wins, untuned** (its success share above both others'; the largest differences first):

{wins}

**Where FL loses, untuned** (another controller's success share above FL's):

{losses}

**After tuning** (tuned rows, where all three laws were tuned): FL wins {tuned_wins}; FL loses {tuned_losses}.

{discussion}

## The distance to the path, {figure_name}

{figure}

## Every cell

Median and 95th percentile over the needles of each needle's RMSE (mm) of the distance to the path; median target
error (mm); worst clearance (min over needles, mm, obstacle scenarios only); share of needles within the margin;
success share; median shaft rotation (turns); median share of periods at the rotation limit; wall time of the batch
(s, after compile); for a tuned row, the paired 95 % bootstrap intervals (same needles) of the change in mean RMSE
and in success share against the untuned row, "better"/"worse" where the interval excludes 0. Bold: the lowest median
RMSE and the highest success of the three controllers in that row group (scenario, plant, sensor, setting).

{table_header}
{table}
"""

DISCUSSION = """**Why.** On the paper's model (`ReducedBicycle`) FL is the law the model was linearized for: a rotation
swings the tip direction about the x axis at `omega sin(theta)`, so FL follows curves no real needle can, the
obstacle arc and the planning detours included, and it pays in rotation (tens to hundreds of turns) and time at the
limit. Sliding mode and duty cycling assume what a real bevel-tip needle does, that spinning lowers the effective
curvature, which the reduced model does not do (`sin(theta) - kappa x` is constant whatever the rotation,
docs/plants.md): on it duty cycling's spins only precess the tip, and it drifts off the path. On the 6-DOF
`Unicycle` FL's model is wrong (its `theta_hat` keeps growing while the real needle's heading does not), and the
laws that only choose a bending direction do better, but only where the path is within the needle's reach: the
obstacle arc, the vessel and the planning detours were built for the reduced model's reach
(`jneedle.scenarios.turning_limit`) and bend 4 to 15 times more than a real needle can, so on the 6-DOF needle every
controller misses them by millimetres; they measure the scenarios, not the controllers. Within reach, with the
ideal sensor, FL loses every 6-DOF cell (16 to 56 % success against 100 % for the best other law, 2026-12-16 run).
Imaging at 20 Hz with 100 ms latency and 0.1 mm noise hurts `smc` most, whose tip direction is the chord between
successive images (the noise swamps a chord of 0.05 mm), and FL least: on the reduced model, and on the 6-DOF helix
and planning problems, where untuned FL succeeds on 37 % and 81-83 % of the needles against 0 % and 9-37 % for
duty cycling, whose dead-reckoned frame drifts (on the 6-DOF straight line duty cycling still wins, 100 % against
19 %). `two_obstacles` is the tuner's demo: the untuned arc passes ~1 mm from the second sphere, so every controller
violates its 2 mm margin on the reduced model (worst clearance with the ideal sensor: sliding mode 1.05 mm, FL
0.91 mm; duty cycling, and under imaging sliding mode, hit it), and no controller succeeds there with the scenario's
path; the tuned FL of the README, which also moves the path, does (100 %).

**Tuning** (gains only, on the scenario's path) changes little for FL on the reduced model (mean success 93 % ->
93 %; paired RMSE 16 cells better, 13 worse, 5 unchanged): the scenarios' gains were already picked for these
paths. It helps the other two most (all 34 reduced-model cells better in RMSE for each; duty cycling's success
27 % -> 49 %). On the 6-DOF needle tuned FL rises from 54 % to 71 % mean success but tuned duty cycling rises from
66 % to 90 %, and takes FL's imaging lead on the 6-DOF planning problems (87-99 % against FL's 80-86 %); FL keeps the
6-DOF helix (36 % against 0 %).

**Run time.** The run line above gives this page's wall and CPU time; the default size (the 13 scenarios, 256
needles, the stored tuning) takes about 12 min on 2 idle cores, the page's `--scenarios all` about 20 min (the four
planning-6dof problems are 22,930 periods of the 6-DOF needle each), tuning again (`--retune`) took 26 min more
when the stored record was made (2 cores shared with other jobs, 59 % of it compiling).
About a third of the CPU time is compiling (the vessel and the 8 planning problems share one program per cell, as do
`obstacle` and `two_obstacles`). `--quick` (12 rollouts of 8 needles for 300 periods, one tuning step) takes about
a minute; tests/test_needlebench.py runs it."""


def _mean(values):
    values = [v for v in values if v is not None]
    return sum(values) / len(values) if values else float("nan")


def _median(values):
    values = sorted(v for v in values if v is not None)
    if not values:
        return float("nan")
    middle = len(values) // 2
    return values[middle] if len(values) % 2 else 0.5 * (values[middle - 1] + values[middle])


def tuned_headline(cells, tuning):
    """What tuning changed, per controller and plant, judged by the paired intervals on the table's needles."""
    if not tuning:
        return ["- **Tuned columns**: not run (`--no-tune`)."]
    settings = tuning["settings"]
    out = [f"- **Tuned columns**: each controller's parameters (the path is the scenario's) tuned by "
           f"`jneedle.tuning` ({settings['estimator']}, {settings['steps']} steps"
           + (f" of {settings['population']} candidates" if settings["estimator"] == "random_search" else "")
           + f" on {settings['batch']} fresh needles each, validation selection on {settings['val_batch']} fixed "
           f"needles every {settings['validate_every']} steps, the untuned parameters the first candidate) on the "
           f"plant of the column with the ideal sensor, on needles of their own (seed + {tuning['seed_offset']}); "
           f"the table scores them on its own needles, behind both sensors"
           + (f"; tuning took {tuning['wall_s']:.0f} s wall" if "wall_s" in tuning else "") + "."]
    for plant in PLANTS:
        for controller in CONTROLLERS:
            # The scenarios of this table (a stored tuning may cover more).
            records = {name: record for name, record in tuning["records"].get(f"{controller}/{plant}", {}).items()
                       if any(c["scenario"] == name for c in cells)}
            if not records:
                continue
            tuned = [c for c in cells if _setting(c) == "tuned" and c["plant"] == plant
                     and c["controller"] == controller]
            skipped = sorted(name for name, record in records.items() if not record.get("gains"))
            kept = sorted(name for name, record in records.items()
                          if record.get("gains") and record.get("selected") == "untuned")
            verdicts = {}
            for c in tuned:
                entry = (c.get("comparison") or {}).get("rmse")
                word = entry["verdict"] if entry else "n/a"
                verdicts[word] = verdicts.get(word, 0) + 1
            pairs = [(u, t) for t in tuned for u in cells if _setting(u) == "untuned" and
                     all(u[k] == t[k] for k in ("scenario", "plant", "sensor", "controller"))]
            before = _mean([u["success"] for u, _ in pairs])
            after = _mean([t["success"] for _, t in pairs])
            line = (f"  - {controller} on {plant}: {len(records) - len(skipped)} of {len(records)} scenarios tuned"
                    + (f" ({len(kept)} kept the untuned parameters on validation)" if kept else "")
                    + (f"; not tuned, path beyond the needle's reach: {', '.join(skipped)}" if skipped else ""))
            if pairs:
                line += (f"; over their {len(pairs)} cells mean success {100 * before:.0f} % -> {100 * after:.0f} "
                         f"%, paired RMSE verdicts: " + ", ".join(f"{v} {n}" for v, n in sorted(verdicts.items())))
            out.append(line)
    return out


def headline(cells, reach):
    """The page's key findings (untuned cells), each with its numbers, computed from the cells."""
    cells = [c for c in cells if _setting(c) == "untuned"]

    def select(**where):
        return [c for c in cells if all(c[k] == v for k, v in where.items())]

    def pct(x):
        return f"{100 * x:.0f} %"

    out = []
    scenarios_all = sorted({c["scenario"] for c in cells})
    n = len(scenarios_all)
    present = [c for c in CONTROLLERS if select(controller=c)]
    if "ReducedBicycle" in {c["plant"] for c in cells} and "fl" in present:
        parts = []
        for sensor in SENSORS:
            chosen = select(plant="ReducedBicycle", sensor=sensor)
            if not chosen:
                continue
            best = sum(1 for name in scenarios_all if (group := [c for c in chosen if c["scenario"] == name]) and
                       min(group, key=lambda c: c["rmse_median"])["controller"] == "fl")
            rmse = {k: _median([c["rmse_median"] for c in chosen if c["controller"] == k]) for k in present}
            success = {k: _mean([c["success"] for c in chosen if c["controller"] == k]) for k in present}
            parts.append(f"with {sensor} sensing FL has the lowest median RMSE in {best} of {n} scenarios (median "
                         f"over scenarios " + ", ".join(f"{k} {fmt(rmse[k])} mm" for k in present) +
                         ") and a mean success of " + ", ".join(f"{k} {pct(success[k])}" for k in present))
        if parts:
            out.append("- **The paper's model (ReducedBicycle)**: " + "; ".join(parts) + ".")
    if "Unicycle" in {c["plant"] for c in cells} and reach:
        feasible = [name for name in scenarios_all if reach.get(name, {}).get("within_reach")]
        beyond = [name for name in scenarios_all if name not in feasible]
        for label, names in (("within the needle's reach", feasible), ("beyond it", beyond)):
            if not names:
                continue
            parts = []
            for sensor in SENSORS:
                chosen = [c for c in select(plant="Unicycle", sensor=sensor) if c["scenario"] in names]
                if not chosen:
                    continue
                success = {k: _mean([c["success"] for c in chosen if c["controller"] == k]) for k in present}
                rmse = {k: _median([c["rmse_median"] for c in chosen if c["controller"] == k]) for k in present}
                turns = {k: _median([c["turns_median"] for c in chosen if c["controller"] == k]) for k in present}
                parts.append(f"{sensor}: success " + ", ".join(f"{k} {pct(success[k])}" for k in present) +
                             "; median RMSE " + ", ".join(f"{k} {fmt(rmse[k])}" for k in present) +
                             " mm; median turns " + ", ".join(f"{k} {fmt(turns[k])}" for k in present))
            ratios = [reach[name]["ratio"] for name in names if name in reach]
            what = (f"{', '.join(names)} (path curvature at most the stiffest needle's "
                    f"kappa (1 - 10 %))" if label.startswith("within") else
                    f"the other {len(names)} (largest path curvature {min(ratios):.1f} to {max(ratios):.1f} times the "
                    f"stiffest needle's)")
            out.append(f"- **The 6-DOF needle (Unicycle), scenarios {label}**: {what}. " + "; ".join(parts) + ".")
    if "ReducedBicycle" in {c["plant"] for c in cells}:
        change = []
        for k in present:
            ideal = _mean([c["success"] for c in select(plant="ReducedBicycle", sensor="ideal", controller=k)])
            imaged = _mean([c["success"] for c in select(plant="ReducedBicycle", sensor="imaging", controller=k)])
            change.append(f"{k} {pct(ideal)} -> {pct(imaged)}")
        out.append("- **Imaging (20 Hz, 100 ms, 0.1 mm) on the reduced model**, mean success ideal -> imaging: "
                   + ", ".join(change) + ".")
    turns = {k: _median([c["turns_median"] for c in select(controller=k)]) for k in present}
    saturated = {k: _median([c["saturated_median"] for c in select(controller=k)]) for k in present}
    out.append("- **Effort**, median over every cell of the median needle: shaft turns " +
               ", ".join(f"{k} {fmt(turns[k])}" for k in present) + "; time at the rotation limit " +
               ", ".join(f"{k} {pct(saturated[k])}" for k in present) + ".")
    return out


def path_reach(specs):
    """Per scenario: the path's largest curvature and whether a real needle (the stiffest drawn) can follow it."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    out = {}
    for name, spec in specs.items():
        scenario = spec["scenario"]
        low, high = (float(x) for x in scenario.path.domain)
        u = jnp.linspace(low, high, 2001, dtype=jnp.asarray(scenario.q0).dtype)
        curvature = float(np.max(np.linalg.norm(np.asarray(jax.vmap(scenario.path.geometry)(u).curvature_vector),
                                                axis=1)))
        kappa_min = float(scenario.kappa) * (1 - float(spec["uncertainty"].kappa_spread))
        out[name] = dict(max_curvature=curvature, kappa_min=kappa_min, ratio=curvature / kappa_min,
                         within_reach=bool(curvature <= kappa_min))
    return out


def write_page(path, results, cells, scenario_order, figure_link):
    sizes, timing = results["sizes"], results["timing"]
    run = "\n".join([
        f"- date: {results['date']}; machine: {results['machine']}; jax {results['jax']}; {results['dtype']}",
        f"- command: `{results['command']}`",
        f"- sizes: {sizes['needles']} needles per cell, {len(scenario_order)} scenarios x {len(CONTROLLERS)} "
        f"controllers x {len(PLANTS)} plants x {len(SENSORS)} sensors = {len(cells)} cells; rows saved every "
        f"{sizes['save_every']} periods (dt = 0.01 s); periods per scenario: "
        + ", ".join(f"{name} {steps}" for name, steps in sizes["num_steps"].items()),
        f"- run time: {timing['total_s']:.0f} s wall in all, {timing['cpu_s']:.0f} s of CPU ({timing['workers']} "
        f"worker processes; compile {timing['compile_s']:.0f} s and batches {timing['batches_s']:.0f} s, wall, "
        f"summed over the workers); load average (1, 5, 15 min) {timing['load_before']} before the run and "
        f"{timing['load_after']} after it"
        + ("" if timing.get("fast_cpu_loops") is None else f"; XLA's one-kernel CPU loop: {timing['fast_cpu_loops']}"),
        "- scenarios: " + "; ".join(f"{name}" + (f" ({note})" if note else "")
                                    for name, note in results["notes"].items()),
        f"- JSON: `{results['json']}`",
    ])
    wins, losses = fl_verdicts(cells)
    tuned_wins, tuned_losses = fl_verdicts(cells, "tuned")
    text = PAGE.format(
        tuned="\n".join(tuned_headline(cells, results.get("tuning"))), run=run, needles=sizes["needles"],
        workers=results["timing"]["workers"], tuned_wins="; ".join(tuned_wins) or "nowhere",
        tuned_losses="; ".join(tuned_losses) or "nowhere",
        summary_header=SUMMARY_HEADER, summary="\n".join(summary_rows(cells) + summary_rows(cells, "tuned")),
        wins="\n".join(f"- {line}" for line in wins) or "- nowhere",
        losses="\n".join(f"- {line}" for line in losses) or "- nowhere",
        discussion=DISCUSSION, headline="\n".join(headline(cells, results.get("reach", {}))),
        figure_name=FIGURE_SCENARIO,
        figure=(f"![{FIGURE_SCENARIO}]({figure_link})\n\nMedian and 5-95 % band over the needles of each needle's "
                f"largest distance to the path in each depth bin (log scale); the other scenarios' figures are "
                f"written to `--out`." if figure_link else "(no figure)"),
        table_header=TABLE_HEADER, table="\n".join(table_rows(cells, scenario_order)))
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as handle:
        handle.write(text)
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------------------------------------


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help=f"smoke test: scenarios {','.join(QUICK_SCENARIOS)}, 8 needles, 300 periods")
    parser.add_argument("--needles", type=int, default=None, help="needles per scenario (default 256; quick 8)")
    parser.add_argument("--scenarios", default=None,
                        help="comma-separated, or 'all' (the 13 defaults and 4 planning-6dof problems)")
    parser.add_argument("--controllers", default=",".join(CONTROLLERS))
    parser.add_argument("--plants", default=",".join(PLANTS))
    parser.add_argument("--sensors", default=",".join(SENSORS))
    parser.add_argument("--max-steps", type=int, default=None,
                        help="cap on the periods per scenario (default: the scenario's; quick 300)")
    parser.add_argument("--save-every", type=int, default=None, help="rows saved every N periods (default 10; quick 1)")
    parser.add_argument("--planning-path", choices=("detour", "straight"), default="detour",
                        help="the planning problems' path: their known feasible detour, or the tuner's straight start")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                        help="worker processes (default: min(2, cores)); 1 runs in this process")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--x64", action="store_true", help="float64 (default float32)")
    parser.add_argument("--fast-cpu-loops", action=argparse.BooleanOptionalAction, default=True,
                        help="XLA's one-kernel CPU loop (jneedle.use_fast_cpu_loops; default on: 1.4x on batches, "
                             "the rounding differs in the last bits)")
    parser.add_argument("--out", default=os.path.join("out", "needlebench"), help="folder of the PNG figures")
    parser.add_argument("--json", default=None,
                        help="JSON output (default benchmarks/results/needlebench-<date>.json; quick: in --out)")
    parser.add_argument("--docs", default=None,
                        help="Markdown page to write (default docs/needlebench.md; quick: none); '' for none")
    parser.add_argument("--no-tune", action="store_true", help="untuned columns only (no tuning stage)")
    parser.add_argument("--tuned", default=None, metavar="JSON",
                        help="tuned parameters from an earlier run's JSON (its 'tuning' section) instead of tuning; "
                             "default: the newest benchmarks/results/needlebench-*-tuning.json made for these "
                             "settings, else tune first")
    parser.add_argument("--retune", action="store_true", help="tune first even when a stored tuning matches")
    parser.add_argument("--tune-estimator", choices=("random_search", "pathwise"), default="random_search",
                        help="the tuner's estimator for every controller (docs/needlebench.md says why the default)")
    parser.add_argument("--from-json", default=None,
                        help="no simulation: the table, figures and page from this JSON (and --out's bands file)")
    args = parser.parse_args(argv)
    args.needles = args.needles or (8 if args.quick else 256)
    args.max_steps = args.max_steps if args.max_steps is not None else (300 if args.quick else 0)
    args.save_every = args.save_every or (1 if args.quick else 10)
    if args.scenarios == "all":
        args.scenarios = ",".join(ALL_SCENARIOS)
    args.scenarios = [n for n in (args.scenarios or ",".join(QUICK_SCENARIOS if args.quick else DEFAULT_SCENARIOS))
                      .split(",") if n]
    for name, allowed in (("controllers", CONTROLLERS), ("plants", PLANTS), ("sensors", SENSORS)):
        values = [n for n in getattr(args, name).split(",") if n]
        unknown = [n for n in values if n not in allowed]
        if unknown or not values:
            parser.error(f"--{name}: {unknown or 'none'} (allowed: {', '.join(allowed)})")
        setattr(args, name, values)
    if args.needles < 2:
        parser.error("--needles must be >= 2")
    if args.workers < 1 or args.save_every < 1 or args.max_steps < 0:
        parser.error("--workers and --save-every must be >= 1, --max-steps >= 0")
    return args


def load_tuned(path, expected):
    """The ``tuning`` section of an earlier run's JSON, refused unless it was made for these settings."""
    import json

    with open(path, encoding="utf-8") as handle:
        record = json.load(handle).get("tuning")
    if not record:
        raise SystemExit(f"needlebench: {path} has no tuned parameters (it was run with --no-tune)")
    different = {k: (record.get(k), v) for k, v in expected.items()
                 if k != "scenarios" and record.get(k) != v}
    missing = [name for name in expected["scenarios"] if name not in record["scenarios"]]
    if different or missing:
        raise SystemExit(f"needlebench: the tuned parameters in {path} were made for other settings "
                         f"({', '.join(f'{k}: {a!r} there, {b!r} here' for k, (a, b) in different.items())}"
                         f"{'; scenarios missing: ' + ', '.join(missing) if missing else ''})")
    return record


def stored_tuning(expected, tuner):
    """The newest committed tuning record made for these settings and this tuner budget, or None.

    Tuning is the benchmark's training stage (about 20 min on 2 cores); its
    record is kept in ``benchmarks/results`` so that a default run scores it on
    the table's own needles without redoing it (``--retune`` redoes it).
    """
    import glob
    import json

    for path in sorted(glob.glob(os.path.join(ROOT, "benchmarks", "results", "needlebench-*-tuning.json")),
                       reverse=True):
        with open(path, encoding="utf-8") as handle:
            record = json.load(handle).get("tuning") or {}
        same = all(record.get(k) == v for k, v in expected.items() if k != "scenarios")
        if same and record.get("settings") == tuner and set(expected["scenarios"]) <= set(record.get("scenarios", ())):
            return os.path.relpath(path)
    return None


def render(results, bands, args, docs_path):
    """Figures (from the bands), the printed tables and the page, from the results."""
    cells, scenario_order = results["cells"], results["scenarios"]
    os.makedirs(args.out, exist_ok=True)
    figures = {}
    for name in scenario_order:
        by_cell = {tuple(entry["cell"]): entry["bands"] for entry in bands if entry["scenario"] == name}
        if not by_cell:
            continue
        figure = os.path.join(args.out, f"needlebench-{name}.png")
        plot_scenario(name, by_cell, figure, dict(needles=results["sizes"]["needles"]))
        figures[name] = figure
    figure_link = ""
    if docs_path and FIGURE_SCENARIO in figures:
        committed = os.path.join(os.path.dirname(results["json"]) or ".", f"needlebench-{FIGURE_SCENARIO}.png")
        shutil.copyfile(figures[FIGURE_SCENARIO], committed)
        figure_link = os.path.relpath(os.path.abspath(committed), os.path.dirname(os.path.abspath(docs_path)))
    print("\n".join([TABLE_HEADER] + table_rows(cells, scenario_order)))
    print("\n" + SUMMARY_HEADER + "\n" + "\n".join(summary_rows(cells) + summary_rows(cells, "tuned")))
    print("\n" + "\n".join(headline(cells, results.get("reach", {})) + tuned_headline(cells, results.get("tuning"))))
    for setting in SETTINGS:
        wins, losses = fl_verdicts(cells, setting)
        print(f"\nFL wins ({setting}, success): " + ("; ".join(wins) or "nowhere"))
        print(f"FL loses ({setting}, success): " + ("; ".join(losses) or "nowhere"))
    timing = results["timing"]
    print(f"\n{results['columns']} rows; {results['sizes']['needles']} needles per cell; "
          f"{results['machine']}; jax {results['jax']}; {timing['total_s']:.0f} s in all (load average before: "
          f"{timing['load_before']}); JSON {results['json']}; figures in {args.out}")
    if docs_path:
        write_page(docs_path, results, cells, scenario_order, figure_link)
        print(f"wrote {docs_path}")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    started = time.perf_counter()
    load_before = ", ".join(f"{x:.1f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    date = time.strftime("%Y-%m-%d")
    json_path = args.json or (os.path.join(args.out, f"needlebench-{date}.json") if args.quick else
                              os.path.join("benchmarks", "results", f"needlebench-{date}.json"))
    docs_path = args.docs if args.docs is not None else ("" if args.quick else os.path.join("docs", "needlebench.md"))
    bands_path = os.path.join(args.out, "needlebench-bands.json")

    import json

    if args.from_json:
        with open(args.from_json, encoding="utf-8") as handle:
            results = json.load(handle)
        bands = []
        if os.path.exists(bands_path):
            with open(bands_path, encoding="utf-8") as handle:
                bands = json.load(handle)
        render(results, bands, args, docs_path)
        return 0

    import jax

    fast_cpu_loops = None
    if args.fast_cpu_loops:
        from jneedle import xla_flags

        # Before the first computation; the spawned workers inherit XLA_FLAGS. Called in a running
        # session (a test), it is "too late" and changes nothing; the JSON says which.
        fast_cpu_loops = xla_flags.use_fast_cpu_loops(strict=False)
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    from jneedle import io

    specs = load_scenarios(args.scenarios, args.planning_path)
    conditions = draw_conditions(specs, args.needles, args.seed)
    common = dict(scenarios=args.scenarios, planning_path=args.planning_path, save_every=args.save_every,
                  max_steps=args.max_steps, seed=args.seed)
    tuner = dict(QUICK_TUNER if args.quick else TUNER, estimator=args.tune_estimator)
    if not (args.tuned or args.no_tune or args.retune or args.quick):
        args.tuned = stored_tuning(dict(common, dtype="float64" if args.x64 else "float32"), tuner)
    if args.tuned:
        tuning_record = load_tuned(args.tuned, dict(common, dtype="float64" if args.x64 else "float32"))
    elif args.no_tune:
        tuning_record = None
    else:
        tuning_record = dict(settings=tuner, seed_offset=TUNING_SEED_OFFSET, sensor="ideal", tune="gains",
                             dtype="float64" if args.x64 else "float32", **common, records={})
    # --quick tunes its first scenario only (a smoke test of the stage; each scenario kind compiles the tuner).
    tune_tasks = [dict(common, cell=(c, p), tuner=tuner, tune_scenarios=args.scenarios[:1] if args.quick else None)
                  for p in reversed(args.plants) for c in args.controllers]
    tasks = [dict(common, cell=(c, p, s), conditions=conditions)
             for p in reversed(args.plants) for s in reversed(args.sensors) for c in args.controllers]
    print(f"needlebench: {len(tasks)} controller x plant x sensor runs over {len(args.scenarios)} scenarios, "
          f"{args.needles} needles, {'float64' if args.x64 else 'float32'}, {args.workers} workers; tuned columns: "
          f"{'none' if tuning_record is None else 'from ' + args.tuned if args.tuned else 'tuning first'}",
          flush=True)
    pool = None
    if args.workers == 1:
        _worker_init(args.x64)
        mapper = map
    else:
        context = multiprocessing.get_context("spawn")
        # A fresh process per task: a worker's compiled programs (dozens per task) are freed with it, so
        # memory stays that of one task (a run that reused workers ran out of 24 GiB beside other jobs).
        # --quick's tasks are small: there the workers are reused (each fresh process costs an import of JAX).
        pool = concurrent.futures.ProcessPoolExecutor(args.workers, mp_context=context, initializer=_worker_init,
                                                      initargs=(args.x64,),
                                                      max_tasks_per_child=None if args.quick else 1)
        mapper = pool.map
    try:
        tuning_started = time.perf_counter()
        if tuning_record is not None and not args.tuned:
            for output in mapper(tune_task, tune_tasks):
                tuning_record["records"]["/".join(output["cell"])] = output["records"]
            tuning_record["wall_s"] = round(time.perf_counter() - tuning_started, 1)
            # Saved before the table's runs, so that a run cut short keeps its tuning (--tuned FILE).
            tuned_path = os.path.splitext(json_path)[0] + "-tuning.json"
            os.makedirs(os.path.dirname(tuned_path) or ".", exist_ok=True)
            io.write_json_atomic(tuned_path, {"tuning": tuning_record})
            print(f"tuned parameters saved to {tuned_path} (--tuned {tuned_path} reuses them)", flush=True)
        for task in tasks:
            records = (tuning_record or {}).get("records", {}).get("/".join(task["cell"][:2]), {})
            task["tuned"] = {name: record["gains"] for name, record in records.items() if record.get("gains")}
        outputs = list(mapper(run_task, tasks))
    finally:
        if pool is not None:
            pool.shutdown()
    cells = [cell for output in outputs for cell in output["cells"]]
    usage = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    cpu = sum(u.ru_utime + u.ru_stime for u in usage)
    bands = [dict(cell=list(output["cell"]), scenario=name, bands=found)
             for output in outputs for name, found in output["bands"].items()]
    total = time.perf_counter() - started

    machine = (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {platform.system()}, "
               f"{jax.default_backend()}")
    num_steps = {name: horizon(specs[name]["scenario"], args.save_every, args.max_steps) for name in args.scenarios}
    results = dict(
        benchmark="needlebench", date=date, machine=machine, jax=jax.__version__,
        command="python benchmarks/needlebench.py" + "".join(" " + shlex.quote(a) for a in argv),
        dtype="float64" if args.x64 else "float32",
        columns="untuned" if tuning_record is None else "untuned and tuned", tuning=tuning_record,
        controllers=args.controllers, plants=args.plants, sensors=args.sensors, scenarios=args.scenarios,
        sizes=dict(needles=args.needles, save_every=args.save_every, num_steps=num_steps,
                   planning_path=args.planning_path, seed=args.seed),
        notes={name: specs[name]["note"] for name in args.scenarios},
        reach=path_reach(specs),
        conditions={name: dict(inputs_digest=digest(c["q0"], c["kappa"], c["key"]),
                               kappa_range=[float(np.min(c["kappa"])), float(np.max(c["kappa"]))],
                               uncertainty={f: float(getattr(specs[name]["uncertainty"], f))
                                            for f in ("kappa_spread", "offset_std", "heading_std", "noise_std")},
                               first_starts=np.asarray(c["q0"][:2], float).tolist())
                    for name, c in conditions.items()},
        timing=dict(total_s=round(total, 1), cpu_s=round(cpu, 1), workers=args.workers, fast_cpu_loops=fast_cpu_loops,
                    load_before=load_before,
                    load_after=", ".join(f"{x:.1f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a",
                    compile_s=round(sum(c["compile_s"] for c in cells if not c["shared_run"]), 1),
                    batches_s=round(sum(c["wall_s"] for c in cells if not c["shared_run"]), 1)),
        json=json_path,
        cells=cells,
    )
    os.makedirs(args.out, exist_ok=True)
    os.makedirs(os.path.dirname(json_path) or ".", exist_ok=True)
    io.write_json_atomic(json_path, results)
    rounded = lambda x: None if x is None or not math.isfinite(x) else float(f"{x:.5g}")  # noqa: E731
    io.write_json_atomic(bands_path, [dict(entry, bands={k: [rounded(x) for x in v] for k, v in entry["bands"].items()})
                                      for entry in bands], indent=None)
    render(results, bands, args, docs_path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
