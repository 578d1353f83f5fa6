"""Gradient estimators against exact gradients: zeroth-order mean, pathwise, the mixed weight and its bias test."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jneedle import estimators

# A smooth loss quadratic in the parameters, random in its samples:
#   f(theta, xi) = 1/2 (theta - xi)^T A (theta - xi) + b . theta + c |theta["w"]|^2 xi_0
_A = jnp.array([[2.0, 0.3, 0.0], [0.3, 1.0, -0.2], [0.0, -0.2, 0.5]])
_B = jnp.array([0.5, -1.0, 0.25])


def _flat(params):
    return jnp.concatenate([params["w"], params["s"][None]])


def _loss(params, sample):
    x = _flat(params) - sample
    value = 0.5 * x @ _A @ x + _B @ _flat(params) + 0.1 * jnp.sum(params["w"] ** 2) * sample[0]
    return value, {"value_again": value}


_PARAMS = {"w": jnp.array([0.3, -0.7]), "s": jnp.asarray(1.2)}
_SCALE = {"w": jnp.array([0.1, 0.2]), "s": jnp.asarray(0.05)}


def _samples(count, seed=0):
    return 0.1 * jax.random.normal(jax.random.key(seed), (count, 3))


# Under jit, as the tuner runs them: one program per call, not a compile per eager operation.
@jax.jit
def _exact_mean_gradient(samples):
    return jax.grad(lambda p: jnp.mean(jax.vmap(lambda s: _loss(p, s)[0])(samples)))(_PARAMS)


@functools.partial(jax.jit, static_argnames=("estimator", "surrogate", "objective"))
def _estimate(estimator, surrogate, objective, samples, key, scale=_SCALE):
    """``estimator.estimate`` of ``_PARAMS``: one program per estimator and functions, shared by the tests."""
    return estimator.estimate(surrogate, objective, _PARAMS, samples, key, scale)


def test_zeroth_order_mean_matches_the_exact_gradient_of_a_quadratic():
    """Antithetic smoothing of a quadratic is unbiased: its mean over many pairs is the exact gradient (1 %)."""
    samples = _samples(4)
    estimator = estimators.ZerothOrder(num_pairs=200_000)
    gradient, info = jax.jit(lambda key: estimator.estimate(None, _loss, _PARAMS, samples, key, _SCALE))(
        jax.random.key(1))
    exact = _exact_mean_gradient(samples)
    got, want = (np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)]) for g in (gradient, exact))
    np.testing.assert_allclose(got, want, rtol=0.01, atol=0.01 * np.abs(want).max())
    assert float(info["variance"]) > 0 and np.isfinite(float(info["value_again"]))


def test_zeroth_order_never_moves_a_frozen_leaf():
    scale = {"w": jnp.array([0.1, 0.0]), "s": jnp.asarray(0.0)}
    gradient, _ = _estimate(estimators.ZerothOrder(num_pairs=64), None, _loss, _samples(4), jax.random.key(0), scale)
    assert float(gradient["w"][1]) == 0.0 and float(gradient["s"]) == 0.0
    assert float(gradient["w"][0]) != 0.0


def test_pathwise_is_the_exact_mean_gradient_and_its_variance_is_the_sample_variance():
    samples = _samples(16)
    gradient, info = _estimate(estimators.Pathwise(), _loss, None, samples, jax.random.key(0))
    exact = _exact_mean_gradient(samples)
    for a, b in zip(jax.tree.leaves(gradient), jax.tree.leaves(exact)):
        np.testing.assert_allclose(a, b, rtol=1e-12)
    per_sample = jax.jit(jax.vmap(jax.grad(lambda p, s: _loss(p, s)[0]), in_axes=(None, 0)))(_PARAMS, samples)
    scaled = np.concatenate([np.asarray(per_sample["w"] * _SCALE["w"]), np.asarray(per_sample["s"] * _SCALE["s"])[:, None]],
                            axis=1)
    np.testing.assert_allclose(float(info["variance"]), np.sum(np.var(scaled, axis=0, ddof=1)) / 16, rtol=1e-10)


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_mixed_weights_by_inverse_variance_and_falls_back_when_the_surrogate_fails():
    samples = _samples(16)
    mixed = estimators.Mixed(estimators.ZerothOrder(num_pairs=32))
    gradient, info = _estimate(mixed, _loss, _loss, samples, jax.random.key(0))
    first, first_info = _estimate(estimators.Pathwise(), _loss, None, samples, jax.random.key(0))
    zeroth, zeroth_info = _estimate(mixed.zeroth, None, _loss, samples, jax.random.key(0))
    v1, v0 = float(first_info["variance"]), float(zeroth_info["variance"])
    alpha = float(info["alpha"])
    np.testing.assert_allclose(alpha, v0 / (v0 + v1), rtol=1e-9)  # the same function: consistent
    for g, a, b in zip(*(jax.tree.leaves(x) for x in (gradient, first, zeroth))):
        np.testing.assert_allclose(g, alpha * a + (1 - alpha) * b, rtol=1e-9)

    def broken(params, sample):  # a surrogate whose gradient is NaN
        value, aux = _loss(params, sample)
        return value + jnp.sqrt(-jnp.abs(params["s"]) - 1.0), aux

    gradient, info = _estimate(mixed, broken, _loss, samples, jax.random.key(0))
    assert float(info["alpha"]) == 0.0
    for g, b in zip(jax.tree.leaves(gradient), jax.tree.leaves(zeroth)):
        np.testing.assert_allclose(g, b, rtol=1e-12)

    def biased(params, sample):  # a surrogate whose gradient is far off the real one
        value, aux = _loss(params, sample)
        return value + 100.0 * params["s"], aux

    _, info = _estimate(mixed, biased, _loss, samples, jax.random.key(0))
    assert float(info["alpha"]) == 0.0


def test_estimator_names_and_bad_settings():
    assert [estimators.estimator_from_name(name).name for name in estimators.ESTIMATORS] == list(estimators.ESTIMATORS)
    with pytest.raises(ValueError, match="`name`"):
        estimators.estimator_from_name("adjoint")
    with pytest.raises(ValueError, match="`num_pairs`"):
        estimators.ZerothOrder(num_pairs=0)
    assert estimators.Mixed().rollouts(8) == 8 + 2 * 8 * 8


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_a_single_sample_has_no_measured_variance_and_is_not_trusted():
    samples = _samples(1)
    _, info = _estimate(estimators.Pathwise(), _loss, None, samples, jax.random.key(0))
    assert float(info["variance"]) == float("inf")
    _, info = _estimate(estimators.Mixed(estimators.ZerothOrder(num_pairs=8)), _loss, _loss, samples,
                        jax.random.key(0))
    assert float(info["alpha"]) == 0.0  # the pathwise part, unmeasured, gets no weight
