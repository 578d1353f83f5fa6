"""benchmarks/needlebench.py: the smoke run (every cell, finite numbers, common random numbers), its exact counters,
the vessel's raised Bezier, and the scenarios and needles it builds."""

import importlib.util
import itertools
import json
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jneedle
from jneedle import scenarios

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "benchmarks", "needlebench.py")


def _module():
    spec = importlib.util.spec_from_file_location("needlebench", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("needlebench", module)  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


nb = _module()

NUMBERS = ("rmse_median", "rmse_p95", "target_error_median", "success", "reached", "reached_no_collision",
           "turns_median", "saturated_median", "wall_s", "compile_s")


@pytest.mark.slow
def test_quick_run_has_every_cell_finite_numbers_and_the_same_needles_everywhere(tmp_path):
    out = tmp_path / "out"
    json_path = tmp_path / "needlebench.json"
    # The untuned rows (the tuned ones: tests/test_needlebench_tuning.py). The run is its 12 rollouts' compiles
    # (the batches take 2 s): XLA's backend at optimization level 0 compiles them in 27 % less CPU time (125 s ->
    # 92 s for the test, measured); what the test checks (every cell, finite numbers, the same needles) is not
    # the compiler's optimizations.
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip())
    run = subprocess.run([sys.executable, SCRIPT, "--quick", "--no-tune", "--out", str(out), "--json",
                          str(json_path)], cwd=ROOT, capture_output=True, text=True, timeout=900, env=env)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert nb.TABLE_HEADER.splitlines()[0] in run.stdout
    assert "untuned rows;" in run.stdout
    with open(json_path, encoding="utf-8") as handle:
        results = json.load(handle)
    assert results["columns"] == "untuned" and results["tuning"] is None
    assert results["sizes"]["needles"] == 8 and results["dtype"] == "float32"
    cells = results["cells"]
    expected = set(itertools.product(nb.CONTROLLERS, nb.PLANTS, nb.SENSORS, nb.QUICK_SCENARIOS))
    found = [(c["controller"], c["plant"], c["sensor"], c["scenario"]) for c in cells]
    assert sorted(found) == sorted(expected), "every cell, once"
    built_in = scenarios.tuning_scenarios()
    for cell in cells:
        for name in NUMBERS:
            assert isinstance(cell[name], (int, float)) and math.isfinite(cell[name]), (cell, name)
        assert 0 <= cell["success"] <= cell["reached"] <= 1
        assert 0 <= cell["saturated_median"] <= 1 and cell["turns_median"] >= 0
        assert cell["rmse_median"] <= cell["rmse_p95"]
        assert cell["setting"] == "untuned" and cell["needles"] == 8
        assert sum(cell["statuses"].values()) == 8
        if built_in[cell["scenario"]].obstacles:
            for name in ("clearance_min", "margin_violated", "collided"):
                assert isinstance(cell[name], (int, float)) and math.isfinite(cell[name]), (cell, name)
    # Common random numbers: per scenario, one set of starts, curvatures and keys in every cell, and the
    # tips every plant started from (row 0) are the same.
    for name in nb.QUICK_SCENARIOS:
        mine = [c for c in cells if c["scenario"] == name]
        assert len({c["inputs_digest"] for c in mine}) == 1
        assert len({c["observed_starts_digest"] for c in mine}) == 1
    group = results["conditions"]["obstacle"]
    assert {c["inputs_digest"] for c in cells} == {group["inputs_digest"]}  # two_obstacles: the obstacle's needles
    low, high = group["kappa_range"]
    assert 0.0018 <= low < high <= 0.0022
    for name in nb.QUICK_SCENARIOS:
        figure = out / f"needlebench-{name}.png"
        assert figure.exists() and figure.stat().st_size > 1000


def _line_run(controller, save_every, num_steps=400):
    line = jneedle.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=140.0)
    q0 = jnp.array([0.0, 0.3, -0.2, 0.0, 0.05])
    wrapped = nb.instrumented_class()(inner=controller)
    return jneedle.simulate(line, q0, wrapped, kappa=0.002, num_steps=num_steps, save_every=save_every,
                            plant=jneedle.Unicycle())


@pytest.mark.parametrize("kind", ["fl", "duty"])
def test_the_counters_are_exact_in_every_period_whatever_the_rows_kept(kind):
    controller = (jneedle.FLController(k1=25.0, k2=10.0, kappa_hat=0.0022) if kind == "fl" else
                  jneedle.DutyCycling(kappa_hat=0.0022, cycle_steps=50))
    every = _line_run(controller, 1)
    active = np.asarray(every.active)
    omega = np.asarray(every.omega)[active]
    # The last active row is the period the loop stopped in (its command is zeroed); every earlier one was applied.
    turns = np.sum(np.abs(omega)) * 0.01
    assert float(every.u2[-1]) == pytest.approx(turns, rel=1e-12, abs=1e-12)
    periods = int(np.sum(active)) - 1
    saturated = np.sum(np.abs(omega[:periods]) >= 10.0 * (1 - 1e-6)) / periods
    assert saturated == 1.0 if kind == "fl" else 0 < saturated < 1  # FL spins at the limit near a line
    assert float(every.omega_raw[-1]) == pytest.approx(saturated, rel=1e-12)
    # The wrapper changes nothing of the dynamics, and with rows every 10 periods the totals are the same.
    plain = jneedle.simulate(jneedle.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=140.0),
                             jnp.array([0.0, 0.3, -0.2, 0.0, 0.05]), controller, kappa=0.002, num_steps=400,
                             plant=jneedle.Unicycle())
    np.testing.assert_array_equal(np.asarray(plain.state), np.asarray(every.state))
    np.testing.assert_array_equal(np.asarray(plain.omega), np.asarray(every.omega))
    sparse = _line_run(controller, 10)
    assert float(sparse.u2[-1]) == pytest.approx(float(every.u2[-1]), rel=1e-12)
    assert float(sparse.omega_raw[-1]) == pytest.approx(float(every.omega_raw[-1]), rel=1e-12)


def test_raising_the_vessels_bezier_keeps_the_curve():
    setup = jneedle.scenario_file.load_scenario(os.path.join(ROOT, nb.VESSEL_FILE))
    original = setup.scenario.path
    raised = nb.elevate(original)
    assert raised.control_points.shape[0] == original.control_points.shape[0] + 1
    u = jnp.linspace(0.0, 1.0, 101)
    np.testing.assert_allclose(np.asarray(jax.vmap(raised.point)(u)), np.asarray(jax.vmap(original.point)(u)),
                               atol=1e-12)


@pytest.mark.slow
def test_the_default_scenarios_and_their_needles():
    assert len(nb.DEFAULT_SCENARIOS) == 13  # the paper's 3, two obstacles, the vessel, 8 planning problems
    specs = nb.load_scenarios(nb.ALL_SCENARIOS)
    assert list(specs) == list(nb.ALL_SCENARIOS) and len(specs) == 17  # and 4 within a real needle's reach
    # The 6-DOF planning problems are within the needle's reach, the others are not.
    reach = nb.path_reach(specs)
    assert [name for name in specs if reach[name]["within_reach"]] == [
        "straight_line", "helix", "planning-6dof-0", "planning-6dof-1", "planning-6dof-2", "planning-6dof-3"]
    assert specs["two_obstacles"]["group"] == "obstacle"
    assert all(spec["group"] == name for name, spec in specs.items() if name != "two_obstacles")
    assert all(spec["margin"] == 2.0 for spec in specs.values())
    # The planning problems run on their feasible detour; the vessel and they share one compiled rollout.
    problem = jneedle.planning.planning_problem(3)
    np.testing.assert_array_equal(np.asarray(specs["planning-3"]["scenario"].path.control_points),
                                  np.asarray(problem.detour.control_points))
    shapes = {specs[name]["scenario"].path.control_points.shape for name in specs if name.startswith(("planning",
                                                                                                      "vessel"))}
    assert shapes == {(6, 3)}
    # A subset draws the same needles as the full list (keys follow a scenario's place in the default list).
    full = nb.draw_conditions(specs, 4, seed=0)
    subset = nb.draw_conditions({"helix": specs["helix"]}, 4, seed=0)
    np.testing.assert_array_equal(full["helix"]["q0"], subset["helix"]["q0"])
    np.testing.assert_array_equal(full["helix"]["kappa"], subset["helix"]["kappa"])
    assert "two_obstacles" not in full
    assert not np.array_equal(full["helix"]["q0"], full["straight_line"]["q0"])
