"""Issue 13, item 4: the public surface is what the README says, and a scenario runs as users try it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jneedle
from jneedle import scenarios


@pytest.mark.parametrize("name", ["plotting", "planning", "estimators", "evaluation", "tuning", "scenario_file",
                                  "checkpoints", "objectives", "metrics"])
def test_every_module_is_reachable_from_the_package(name):
    module = getattr(jneedle, name)
    assert module.__name__ == f"jneedle.{name}"
    assert name in dir(jneedle)


def test_plot_rollout_through_the_package():
    assert callable(jneedle.plotting.plot_rollout)


def test_an_unknown_attribute_is_still_an_attribute_error():
    with pytest.raises(AttributeError, match="no_such_thing"):
        jneedle.no_such_thing  # noqa: B018


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_a_loaded_scenario_file_runs_and_samples():
    setup = jneedle.load_scenario("examples/scenarios/line_sphere.json")
    # Only the states are read: the other rows would only make the rollouts bigger to compile.
    trajectory = setup.run(num_steps=50, outputs=("state",))
    np.testing.assert_array_equal(trajectory.state, setup.scenario.run(num_steps=50, outputs=("state",)).state)
    needles = setup.sample(jax.random.key(0), 3)
    batch = setup.run(q0=needles["q0"], kappa=needles["kappa"], num_steps=50, outputs=("state",))
    assert batch.state.shape == (3, 51, 5)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_scenario_run_batches_over_kappa_alone():
    scenario = scenarios.tuning_scenarios()["two_obstacles"]
    kappas = scenario.kappa * jnp.array([0.9, 1.0, 1.1])
    batch = scenario.run(kappa=kappas, num_steps=40, outputs=("state",))  # the states are all that is read
    assert batch.state.shape == (3, 41, 5)
    single = scenario.run(kappa=kappas[2], num_steps=40, outputs=("state",))
    np.testing.assert_allclose(batch.state[2], single.state, rtol=0, atol=1e-12)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_scenario_run_takes_overrides_of_its_own_settings():
    scenario = scenarios.tuning_scenarios()["two_obstacles"]
    trajectory = scenario.run(num_steps=30, save_every=10, outputs=("state",))
    assert trajectory.state.shape == (4, 5)


def test_console_scripts_point_at_the_programs_the_checkout_scripts_run():
    import importlib
    import pathlib
    import re

    root = pathlib.Path(__file__).resolve().parent.parent
    text = (root / "pyproject.toml").read_text()
    scripts = dict(re.findall(r'^(jneedle-[a-z]+) = "([\w.:]+)"$', text, flags=re.MULTILINE))
    assert scripts == {"jneedle-tune": "jneedle.cli.tune:main", "jneedle-reproduce": "jneedle.cli.reproduce:main"}
    for target in scripts.values():
        module, function = target.split(":")
        assert callable(getattr(importlib.import_module(module), function))
    for shim, module in (("tuning/optimize_gains.py", "jneedle.cli.tune"),
                         ("examples/reproduce_paper.py", "jneedle.cli.reproduce")):
        assert f"from {module} import main" in (root / shim).read_text()
