"""benchmarks/kernels.py counts what a compiled loop does per step: checked on programs whose content is known."""

import jax
import jax.numpy as jnp

from _reference import load_benchmark

kernels = load_benchmark("kernels")


def _profile(step, carry):
    compiled = jax.jit(lambda c: jax.lax.scan(lambda c, _: (step(c), None), c, None, length=7)[0]).lower(carry)
    return kernels.loop_profile(compiled.compile().as_text())


def test_counts_the_transcendentals_written_in_a_step():
    one = _profile(lambda c: jnp.sin(c) + 1.0, jnp.ones(3))
    three = _profile(lambda c: jnp.sin(c) + jnp.cos(2 * c) * jnp.exp(-c), jnp.ones(3))
    assert one["while_loops"] >= 1 and one["ops_per_step"] >= 1
    assert one["transcendentals_per_step"] == 1
    assert three["transcendentals_per_step"] == 3


def test_a_loop_inside_the_step_is_counted_as_an_inner_loop():
    def step(c):  # a data-dependent inner loop XLA cannot unroll away
        return jax.lax.while_loop(lambda x: x[0] < 10.0, lambda x: x * 1.5 + 1.0, c)

    profile = _profile(lambda c: jnp.tanh(step(c)), jnp.ones(3))
    assert profile["inner_loops_per_step"] == 1
    assert profile["transcendentals_per_step"] == 1  # the tanh; the inner loop's body has none
