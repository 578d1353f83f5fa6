"""Stored rollouts of today's loop, to keep a refactor of it honest (issue 14: "bit-identical on today's setup").

``compute()`` runs a fixed set of closed-loop rollouts (the paper's three
scenarios from perturbed and from 1 mm-off starts, float64 and float32, with
imaging noise, with a wrong ``theta0_hat``, with ``save_every``) and returns
their rows and statuses. ``tests/data/reference_rollouts.npz`` holds what
this code gave when the file was written (``python tests/test_reference_rollouts.py
--write``, only after a change that is meant to change the numbers, said so in
its commit).

* On a machine like the one that wrote the file (same CPU model and jax
  version, stored with the arrays) every array must be bit-identical: XLA
  compiles the same program to the same instructions.
* Anywhere, the non-chaotic cases (the obstacle arc from 1 mm off at soft
  gains, where the loop is smooth: a 1e-13 change of the start stays below
  1e-10 mm) must agree to 1e-7 mm in float64 (1e-3 in float32) with the same
  statuses and active rows; the chaotic ones (on-path starts, and the line and
  the helix, where the needle spins at the limit) in status only, since a
  last-bit difference (another CPU's instruction selection) grows there.
"""

from __future__ import annotations

import os
import platform
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jneedle import scenarios

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "reference_rollouts.npz")
STEPS = 4000  # 40 mm of insertion: long enough to saturate and steer, short enough to be cheap
SAVE = 40


def _machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as handle:
            model = next(line.split(":", 1)[1].strip() for line in handle if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{model} | jax {jax.__version__} | {jax.default_backend()}"


def _cases():
    """(name, chaotic, thunk) for every stored rollout."""
    cases = []
    for index, (name, scenario) in enumerate(scenarios.paper_scenarios().items()):
        starts = scenarios.perturbed_starts(scenario, jax.random.key(index), 4)
        cases.append((f"{name}_on_path", True, lambda s=scenario, q=starts: s.run(q0=q, num_steps=STEPS,
                                                                                    save_every=SAVE)))
        off = jnp.tile(jnp.asarray(scenario.q0), (3, 1)).at[:, 2].add(jnp.array([1.0, -1.0, 0.5]))
        soft = scenario.controller(k1=1.0, k2=2.0)
        # Only the obstacle arc is smooth at soft gains: on the line and the helix the needle spins at
        # the limit all along, and a 1e-13 change of the start moves the tip by 0.1 mm within 40 mm.
        cases.append((f"{name}_off_path", name != "obstacle", lambda s=scenario, q=off, c=soft: s.run(
            controller=c, q0=q, kappa=jnp.array([0.0019, 0.002, 0.0021]), num_steps=STEPS, save_every=SAVE)))
    arc = scenarios.obstacle()
    soft = arc.controller(k1=1.0, k2=2.0)
    off = jnp.asarray(arc.q0).at[2].add(1.0)
    noise = 0.01 * jax.random.normal(jax.random.key(7), (STEPS + 1, 3))
    cases += [
        ("obstacle_float32_off_path", False, lambda: arc.run(controller=soft, q0=off.astype(jnp.float32),
                                                             num_steps=STEPS, save_every=SAVE)),
        ("obstacle_noise_off_path", False, lambda: arc.run(controller=soft, q0=off, num_steps=STEPS,
                                                           position_noise=noise, save_every=SAVE)),
        ("obstacle_theta0_hat_off_path", False, lambda: arc.run(controller=soft, q0=off, num_steps=STEPS,
                                                                theta0_hat=0.6, save_every=SAVE)),
        ("obstacle_every_row_off_path", False, lambda: arc.run(controller=soft, q0=off, num_steps=400)),
    ]
    return cases


FIELDS = ("state", "omega", "distance", "u", "active")


def compute() -> dict[str, np.ndarray]:
    """Every case's rows (:data:`FIELDS`) and status, as NumPy arrays keyed ``case/field``."""
    arrays = {}
    for name, _, run in _cases():
        trajectory = run()
        for field in FIELDS + ("status",):
            arrays[f"{name}/{field}"] = np.asarray(getattr(trajectory, field))
    return arrays


@pytest.fixture(scope="module")
def stored():
    if not os.path.exists(DATA):
        pytest.fail(f"{DATA} is missing: write it with `python tests/test_reference_rollouts.py --write`")
    with np.load(DATA) as data:
        return {name: data[name] for name in data.files}


@pytest.fixture(scope="module")
def current():
    return compute()


def _compare(stored, current, exact):
    assert sorted(current) == sorted(name for name in stored if name != "machine")
    for name, chaotic, _ in _cases():
        for field in FIELDS + ("status",):
            key = f"{name}/{field}"
            discrete = field == "status" or (field == "active" and not chaotic)
            if exact or discrete:
                np.testing.assert_array_equal(current[key], stored[key], err_msg=key)
            elif not chaotic:
                tolerance = 1e-7 if current[key].dtype == np.float64 else 1e-3
                np.testing.assert_allclose(current[key], stored[key], rtol=0, atol=tolerance, err_msg=key)


@pytest.mark.slow
def test_the_loop_reproduces_its_stored_rollouts(stored, current):
    """Bit for bit on the machine that wrote the file; to 1e-7 mm (float64) where the loop is smooth, elsewhere."""
    _compare(stored, current, exact=False)
    if str(stored["machine"]) == _machine():
        _compare(stored, current, exact=True)


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        raise SystemExit("usage: python tests/test_reference_rollouts.py --write")
    jax.config.update("jax_enable_x64", True)  # as tests/conftest.py
    from jneedle import io

    arrays = compute()
    buffer = __import__("io").BytesIO()
    np.savez_compressed(buffer, machine=np.asarray(_machine()), **arrays)
    io.write_bytes_atomic(DATA, buffer.getvalue())
    print(f"wrote {len(arrays)} arrays to {DATA} ({_machine()})")
