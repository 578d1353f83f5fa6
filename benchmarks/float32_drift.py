"""float32 against float64 over long runs: how far the final tip drifts, with and without compensated sums.

A straight line along x, the needle starting 0.1 mm off it, ``kappa = 1e-5``
/mm (so the reduced model can follow a line for ~95 m: ``sin(theta) - kappa x``
is constant), ``v = 1`` mm/s, ``dt = 0.01`` s; ``num_steps`` from 1e3 to 1e6
(10 mm to 10 m). Two measurements per length:

* ``closed_loop``: :func:`jneedle.simulate` (``save_every = num_steps``) in
  float32 and float64; the distance between their final tip positions.
* ``open_loop``: the same open-loop input (``omega = 0``) accumulated by a
  plain ``q + increment`` scan and by :func:`jneedle.model.rollout_open_loop`
  (Kahan-compensated), float32 against float64: the cause of the closed-loop
  drift, isolated.

Run: ``python benchmarks/float32_drift.py [--json FILE]``
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)  # both precisions in one process

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jneedle  # noqa: E402
from jneedle import model  # noqa: E402

KAPPA, KAPPA_HAT, V, DT = 1e-5, 1.1e-5, 1.0, 0.01


def _closed_loop(num_steps: int, dtype) -> np.ndarray:
    line = jneedle.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=num_steps * V * DT + 5)
    controller = jneedle.FLController(k1=25.0, k2=10.0, kappa_hat=KAPPA_HAT)
    q0 = jnp.array([0.0, 0.1, 0, 0, 0.05], dtype)
    trajectory = jneedle.simulate(line, q0, controller, kappa=KAPPA, v=V, dt=DT, num_steps=num_steps,
                                  save_every=num_steps)
    return np.asarray(trajectory.final_state[:3], float)


def _plain_open_loop(q0, num_steps):
    def body(q, _):
        return model.step(q, V, 0.0, KAPPA, DT), None

    return jax.lax.scan(body, q0, None, length=num_steps)[0]


_plain_open_loop = jax.jit(_plain_open_loop, static_argnums=1)


def _open_loop(num_steps: int, dtype, compensated: bool) -> np.ndarray:
    q0 = jnp.array([0.0, 0.1, 0, 0, 0.05], dtype)
    if compensated:
        final = model.rollout_open_loop(q0, V, jnp.zeros(num_steps, dtype), KAPPA, DT)[-1]
    else:
        final = _plain_open_loop(q0, num_steps)
    return np.asarray(final[:3], float)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the figures to this file")
    args = parser.parse_args()
    rows = []
    print(f"{'steps':>9s} {'depth mm':>9s} {'closed loop':>12s} {'open, plain':>12s} {'open, Kahan':>12s}  (mm, "
          f"|float32 - float64| of the final tip)")
    for num_steps in (1_000, 10_000, 100_000, 1_000_000):
        start = time.perf_counter()
        closed = np.linalg.norm(_closed_loop(num_steps, jnp.float32) - _closed_loop(num_steps, jnp.float64))
        plain = np.linalg.norm(_open_loop(num_steps, jnp.float32, False) - _open_loop(num_steps, jnp.float64, False))
        kahan = np.linalg.norm(_open_loop(num_steps, jnp.float32, True) - _open_loop(num_steps, jnp.float64, True))
        depth = float(_closed_loop(num_steps, jnp.float64)[0])
        rows.append({"num_steps": num_steps, "depth_mm": depth, "closed_loop_mm": float(closed),
                     "open_loop_plain_mm": float(plain), "open_loop_compensated_mm": float(kahan),
                     "seconds": time.perf_counter() - start})
        print(f"{num_steps:9d} {depth:9.1f} {closed:12.3g} {plain:12.3g} {kahan:12.3g}", flush=True)
    if args.json:
        from jneedle import io

        io.write_json_atomic(args.json, {"benchmark": "float32_drift", "jax": jax.__version__,
                                         "backend": jax.default_backend(), "rows": rows})


if __name__ == "__main__":
    main()
