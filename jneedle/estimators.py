r"""Gradient estimators for objectives that are means over random samples (needles).

Every estimator answers one question: given parameters ``theta`` (a pytree),
a batch of samples ``xi_1..xi_B`` (the needles of one step: plants, starts,
noise) and a key, what is the gradient of the objective ``F(theta) = E_xi
f(theta, xi)``? They return ``(gradient, info)`` with the gradient a pytree
like ``theta`` and ``info`` a dict of scalars, among them ``variance``, the
estimated variance of the gradient (trace, in the scaled coordinates
``theta / scale``), which the mixed estimator uses.

* :class:`Pathwise`: the mean over samples of ``grad f_s(theta, xi_b)`` of a
  differentiable *surrogate* ``f_s`` (smooth saturation, damped inversion,
  truncated backpropagation in jneedle's tuning); exact for the surrogate,
  biased for the real loop, and its variance explodes where the loop is
  chaotic.
* :class:`ZerothOrder`: the antithetic Gaussian-smoothing estimator
  (Nesterov and Spokoiny, "Random gradient-free minimization of convex
  functions", 2017; Salimans et al., "Evolution strategies as a scalable
  alternative to reinforcement learning", 2017) of the *real* objective ``f``:
  ``g = 1 / M sum_i (f(theta + s eps_i) - f(theta - s eps_i)) / 2 * eps_i / s``
  with ``eps_i ~ N(0, I)`` and per-leaf scales ``s``, an unbiased estimate of
  the gradient of the smoothed objective ``E_eps F(theta + s eps)``. Every
  perturbation runs on the same samples (common random numbers), so the
  sample noise cancels in the differences. Needs only forward rollouts: it
  trains on the hard-saturated exact law.
* :class:`Mixed`: the convex combination ``alpha g_pathwise + (1 - alpha)
  g_zeroth`` with the inverse-variance weight ``alpha = v_0 / (v_0 + v_1)``,
  set to 0 when the pathwise gradient is not finite or lies far outside the
  zeroth-order one's spread (``|g_1 - g_0|^2 > bias_test (v_0 + v_1)``: the
  surrogate is biased or chaotic there), after Suh et al., "Do
  differentiable simulators give better policy gradients?", ICML 2022 (their
  alpha-order estimator). The weight is estimated from the same samples as
  the gradients, which biases the combination slightly (~5 % smaller on a
  toy quadratic-plus-cubic loss); the variances count both noise sources
  (perturbations and needles) and only the tuned coordinates.

The functions are pure and jit-compatible; estimators are frozen dataclasses
of static settings (hashable: pass them as static arguments).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.flatten_util
import jax.numpy as jnp

__all__ = ["ESTIMATORS", "Mixed", "Pathwise", "ZerothOrder", "estimator_from_name"]


def _scaled_flat(tree: Any, scale: Any) -> tuple[jax.Array, jax.Array]:
    flat = jax.flatten_util.ravel_pytree(tree)[0]
    flat_scale = jax.flatten_util.ravel_pytree(scale)[0]
    return flat, flat_scale


def _variance_of_mean(scaled: jax.Array, axis: int) -> jax.Array:
    """Variance of the mean along ``axis`` (trace over the other axes); ``inf`` from a single sample."""
    count = scaled.shape[axis]
    if count < 2:  # no evidence of the spread: never trust such an estimate more than another
        return jnp.asarray(jnp.inf, scaled.dtype)
    return jnp.sum(jnp.var(scaled, axis=axis, ddof=1)) / count


def _tree_mean_and_variance(per_sample: Any, scale: Any) -> tuple[Any, jax.Array]:
    """Mean over the leading axis, and the variance of that mean (trace, scaled coordinates)."""
    mean = jax.tree.map(lambda x: jnp.mean(x, axis=0), per_sample)
    # Frozen leaves (scale 0) drop out: x * 0.
    variance = sum(jax.tree.leaves(jax.tree.map(lambda x, s: _variance_of_mean(x * s, 0), per_sample, scale)))
    return mean, variance


@dataclasses.dataclass(frozen=True)
class Pathwise:
    """Mean of per-sample gradients of a differentiable surrogate (see the module docstring)."""

    name = "pathwise"
    uses_surrogate = True
    uses_objective = False

    def rollouts(self, batch: int) -> int:
        """Rollouts per estimate (each forward and backward)."""
        return batch

    def estimate(self, surrogate: Callable, objective: Callable, params: Any, samples: Any, key: jax.Array,
                 scale: Any) -> tuple[Any, dict]:
        """``surrogate(params, sample) -> (value, aux)``; ``objective`` unused.

        Returns the mean gradient and ``info`` with ``value`` (mean surrogate),
        ``variance``, and the means of ``aux``.
        """
        del objective, key
        (values, aux), grads = jax.vmap(jax.value_and_grad(surrogate, has_aux=True), in_axes=(None, 0))(params,
                                                                                                       samples)
        gradient, variance = _tree_mean_and_variance(grads, scale)
        info = {name: jnp.mean(value) for name, value in aux.items()}
        info.update(value=jnp.mean(values), variance=variance)
        return gradient, info


@dataclasses.dataclass(frozen=True)
class ZerothOrder:
    """Antithetic Gaussian-smoothing gradient of the real objective (see the module docstring).

    Attributes:
        num_pairs: antithetic pairs ``M`` per estimate (``2 M B`` forward rollouts).
    """

    num_pairs: int = 8
    name = "zeroth_order"
    uses_surrogate = False
    uses_objective = True

    def __post_init__(self):
        if isinstance(self.num_pairs, bool) or not isinstance(self.num_pairs, int) or self.num_pairs < 1:
            raise ValueError(f"ZerothOrder: `num_pairs` must be an int >= 1, got {self.num_pairs!r}.")

    def rollouts(self, batch: int) -> int:
        """Rollouts per estimate (forward only)."""
        return 2 * self.num_pairs * batch

    def estimate(self, surrogate: Callable, objective: Callable, params: Any, samples: Any, key: jax.Array,
                 scale: Any) -> tuple[Any, dict]:
        """``objective(params, sample) -> (value, aux)``; ``surrogate`` unused.

        ``scale`` is a pytree like ``params`` of smoothing scales ``s`` (0 for
        a frozen leaf, which is then never perturbed and gets gradient 0).
        Returns the gradient of the smoothed objective and ``info`` with
        ``value`` (mean objective over the perturbed points), ``variance`` and
        the means of ``aux``.
        """
        del surrogate
        flat, unravel = jax.flatten_util.ravel_pytree(params)
        flat_scale = jax.flatten_util.ravel_pytree(scale)[0].astype(flat.dtype)
        noise = jax.random.normal(key, (self.num_pairs, flat.size), flat.dtype)
        points = jnp.concatenate([flat + flat_scale * noise, flat - flat_scale * noise])

        def at(point):
            return jax.vmap(objective, in_axes=(None, 0))(unravel(point), samples)

        values, aux = jax.vmap(at)(points)  # (2M, B)
        plus, minus = values[: self.num_pairs], values[self.num_pairs:]
        # Common samples: the sample noise cancels in each difference.
        half_differences = 0.5 * (plus - minus)  # (M, B)
        live = flat_scale > 0  # frozen leaves are never perturbed and carry no variance
        terms = half_differences[:, :, None] * jnp.where(live, noise, 0.0)[:, None, :]  # (M, B, P), scaled coords
        safe_scale = jnp.where(live, flat_scale, 1.0)
        gradient = jnp.where(live, jnp.mean(terms, axis=(0, 1)) / safe_scale, 0.0)
        # Two sources of noise, perturbations and needles (shared by every
        # pair): the spread over pairs of the needle means, plus the spread
        # over needles of the pair means.
        variance = (_variance_of_mean(jnp.mean(terms, axis=1), 0) + _variance_of_mean(jnp.mean(terms, axis=0), 0))
        info = {name: jnp.mean(value) for name, value in aux.items()}
        info.update(value=jnp.mean(values), variance=variance)
        return unravel(gradient), info


@dataclasses.dataclass(frozen=True)
class Mixed:
    """Inverse-variance combination of :class:`Pathwise` and :class:`ZerothOrder` with a bias test.

    Attributes:
        zeroth: the zeroth-order part.
        bias_test: ``alpha = 0`` when ``|g_1 - g_0|^2 > bias_test (v_0 + v_1)``
            (scaled coordinates); ``E |g_1 - g_0|^2 = v_0 + v_1`` for two unbiased estimates.
    """

    zeroth: ZerothOrder = ZerothOrder()
    bias_test: float = 4.0
    name = "mixed"
    uses_surrogate = True
    uses_objective = True

    def rollouts(self, batch: int) -> int:
        return batch + self.zeroth.rollouts(batch)

    def estimate(self, surrogate: Callable, objective: Callable, params: Any, samples: Any, key: jax.Array,
                 scale: Any) -> tuple[Any, dict]:
        first, first_info = Pathwise().estimate(surrogate, objective, params, samples, key, scale)
        zeroth, zeroth_info = self.zeroth.estimate(surrogate, objective, params, samples, key, scale)
        g1, s = _scaled_flat(first, scale)
        g0, _ = _scaled_flat(zeroth, scale)
        v1, v0 = first_info["variance"], zeroth_info["variance"]
        # A non-finite or unmeasured (single-sample, inf variance) pathwise part gets weight 0.
        finite = jnp.all(jnp.isfinite(g1)) & jnp.isfinite(v1)
        safe_g1, safe_v1 = jnp.where(finite, g1, 0.0), jnp.where(finite, v1, 0.0)
        gap = jnp.sum(((safe_g1 - g0) * s) ** 2)
        consistent = finite & (gap <= self.bias_test * (v0 + safe_v1))
        weight = jnp.where(jnp.isinf(v0), 1.0, v0 / jnp.maximum(v0 + safe_v1, 1e-300))
        alpha = jnp.where(consistent, weight, 0.0)
        gradient = jax.tree.map(lambda a, b: alpha * jnp.where(finite, a, 0.0) + (1 - alpha) * b, first, zeroth)
        info = dict(zeroth_info)
        # (as if the two were independent; they share the needles)
        info.update(alpha=alpha, variance=alpha**2 * safe_v1 + (1 - alpha) ** 2 * v0,
                    surrogate_value=first_info["value"])
        return gradient, info


#: Estimators by name, as the tuning script offers them.
ESTIMATORS = ("pathwise", "zeroth_order", "mixed")


def estimator_from_name(name: str, num_pairs: int = 8):
    """The estimator called ``name`` (one of :data:`ESTIMATORS`)."""
    if name == "pathwise":
        return Pathwise()
    if name == "zeroth_order":
        return ZerothOrder(num_pairs)
    if name == "mixed":
        return Mixed(ZerothOrder(num_pairs))
    raise ValueError(f"estimator_from_name: `name` must be one of {ESTIMATORS}, got {name!r}.")
