"""benchmarks/needlebench.py: the smoke run (every cell, finite numbers, common random numbers), its exact counters,
the vessel's raised Bezier, and the scenarios and needles it builds."""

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
from _reference import load_benchmark

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "benchmarks", "needlebench.py")


nb = load_benchmark("needlebench")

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
