r"""The reduced-order bevel-tip needle model (paper eq. 1-6) and its exact step.

State ``q = (x, y, z, phi, theta)``: tip position (mm), axial rotation ``phi``
(rad) and bending angle ``theta`` (rad). Inputs: insertion speed ``v`` (mm/s)
and rotation speed ``omega`` (rad/s); ``kappa`` (1/mm) is the needle's
curvature in tissue. The orientation of the tip frame is (eq. 2)

    R_N(phi, theta) = Rx(phi) Rz(theta),

and the kinematics (eq. 6) are

    x' = v cos(theta),  y' = v sin(theta) cos(phi),  z' = v sin(theta) sin(phi),
    phi' = omega,       theta' = kappa v.

**Exact zero-order-hold step.** For ``v`` and ``omega`` held constant over a
step of length ``h`` (the way a digital controller drives the robot), ``theta``
and ``phi`` are linear in time, ``theta(t) = theta0 + a t`` with ``a = kappa v``
and ``phi(t) = phi0 + w t`` with ``w = omega``. Writing the products
``sin(theta) cos(phi)`` and ``sin(theta) sin(phi)`` by the product-to-sum
identities and using

    int_0^h cos(c + g t) dt = h cos(c + g h / 2) sinc(g h / 2)

(and the same with sin), the position after the step is closed-form; ``sinc``
is the NaN-safe ``sin(x)/x`` of :mod:`jneedle.numerics`. It is exact for any
``h`` (negative too), so accuracy does not depend on ``dt``.

**Invariant.** ``d/dt sin(theta) = kappa v cos(theta) = kappa x'``, so
``sin(theta) - kappa x`` is constant on every trajectory (docs/equations.md, sec. 2):
the exact step preserves it to round-off.

Reference: "Feedback-Linearization-based 3D Needle Steering in a Frenet-Serret
Frame Using a Reduced Order Bicycle Model", eq. (1), (2), (6).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from jneedle import _validate
from jneedle.numerics import compensated_add, sinc

__all__ = [
    "STATE_SIZE",
    "compensated_step",
    "dynamics",
    "rollout_open_loop",
    "rotation_matrix",
    "step",
    "tip_direction",
]

#: Length of the state vector ``q = (x, y, z, phi, theta)``.
STATE_SIZE = 5


def _check_state(q: ArrayLike, owner: str, name: str = "q") -> jnp.ndarray:
    if jnp.shape(q) != (STATE_SIZE,):
        raise ValueError(
            f"{owner}: `{name}` must have shape (5,) = (x, y, z, phi, theta), got shape {jnp.shape(q)}; "
            "for a batch of needles use jax.vmap."
        )
    _validate.check_finite(name, q, owner)
    q = jnp.asarray(q)
    # An integer state (a literal like [0, 0, 0, 0, 1]) counts as the default float.
    q = q if jnp.issubdtype(q.dtype, jnp.floating) else q.astype(jnp.result_type(float))
    _validate.check_precision(name, q.dtype, owner)
    return q


def _check_scalars(owner: str, dtype: Any = None, **values: ArrayLike) -> None:
    for name, value in values.items():
        if jnp.ndim(value) != 0:
            raise ValueError(
                f"{owner}: `{name}` must be a scalar, got shape {jnp.shape(value)}; for a batch use jax.vmap."
            )
        if dtype is not None:
            _validate.check_fits(name, value, dtype, owner)


def rotation_matrix(phi: ArrayLike, theta: ArrayLike) -> jnp.ndarray:
    """Tip orientation ``R_N = Rx(phi) Rz(theta)`` (paper eq. 2).

    Args:
        phi: axial rotation of the needle (rad).
        theta: bending angle (rad).

    Returns:
        ``(..., 3, 3)`` rotation matrix; its first column is the tip direction.
    """
    # The product Rx(phi) Rz(theta) written out: the same values as the matrix
    # product (its other terms are exact zeros), without a 3x3 matmul per step.
    phi, theta = jnp.asarray(phi), jnp.asarray(theta)
    cos_phi, sin_phi, cos_theta, sin_theta = jnp.cos(phi), jnp.sin(phi), jnp.cos(theta), jnp.sin(theta)
    zero = jnp.zeros(jnp.broadcast_shapes(phi.shape, theta.shape), jnp.result_type(cos_phi, cos_theta))
    rows = [[cos_theta, -sin_theta, zero],
            [cos_phi * sin_theta, cos_phi * cos_theta, -sin_phi],
            [sin_phi * sin_theta, sin_phi * cos_theta, cos_phi]]
    return jnp.stack([jnp.stack(jnp.broadcast_arrays(*row), axis=-1) for row in rows], axis=-2)


def tip_direction(q: ArrayLike) -> jnp.ndarray:
    """Unit tip direction ``e = R_N e1 = (cos th, sin th cos ph, sin th sin ph)``.

    Args:
        q: state ``(5,)``.

    Returns:
        ``(3,)`` unit vector.
    """
    q = _check_state(q, "tip_direction")
    phi, theta = q[3], q[4]
    return jnp.stack([jnp.cos(theta), jnp.sin(theta) * jnp.cos(phi), jnp.sin(theta) * jnp.sin(phi)])


def dynamics(q: ArrayLike, v: ArrayLike, omega: ArrayLike, kappa: ArrayLike) -> jnp.ndarray:
    """Right-hand side of the reduced model, ``q' = g1(q) v + g2 omega`` (eq. 6).

    Args:
        q: state ``(5,)`` = (x, y, z [mm], phi, theta [rad]).
        v: insertion speed (mm/s), scalar.
        omega: rotation speed (rad/s), scalar.
        kappa: needle curvature (1/mm), scalar.

    Returns:
        ``(5,)`` time derivative of the state.

    Example:
        >>> import jax.numpy as jnp
        >>> from jneedle import model
        >>> model.dynamics(jnp.array([0., 0., 0., 0., 0.1]), 1.0, 0.0, 0.002).shape
        (5,)
    """
    q = _check_state(q, "dynamics")
    _check_scalars("dynamics", q.dtype, v=v, omega=omega, kappa=kappa)
    velocity = jnp.asarray(v) * tip_direction(q)
    return jnp.concatenate([velocity, jnp.stack([jnp.asarray(omega, velocity.dtype), kappa * v])])


def _increment(q: jax.Array, v: ArrayLike, omega: ArrayLike, kappa: ArrayLike, dt: ArrayLike) -> jax.Array:
    """``step(q, ...) - q`` computed directly (no cancellation): the exact change over one step."""
    phi, theta = q[3], q[4]
    theta_rate = kappa * v
    half = 0.5 * dt
    # theta +- phi are linear in time with rates a +- w: integrate sin/cos of
    # them exactly, evaluated at the midpoint of the step times a sinc.
    plus_rate, minus_rate = theta_rate + omega, theta_rate - omega
    # The three angles and the three half-angle rates as one vector each, so
    # that sin/cos/sinc run over one array (vectorized across a batch) rather
    # than inside the concatenation of the result.
    angles = jnp.stack([theta + theta_rate * half, theta + phi + plus_rate * half, theta - phi + minus_rate * half])
    sines, cosines = jnp.sin(angles), jnp.cos(angles)
    sincs = sinc(jnp.stack([theta_rate, plus_rate, minus_rate]) * half)
    distance = v * dt
    return jnp.stack([
        distance * cosines[0] * sincs[0],
        0.5 * distance * (sines[1] * sincs[1] + sines[2] * sincs[2]),
        0.5 * distance * (cosines[2] * sincs[2] - cosines[1] * sincs[1]),
        omega * dt,
        theta_rate * dt,
    ])


def step(q: ArrayLike, v: ArrayLike, omega: ArrayLike, kappa: ArrayLike, dt: ArrayLike) -> jnp.ndarray:
    """Exact state after ``dt`` with ``v`` and ``omega`` held constant (zero-order hold).

    Not a Runge-Kutta step: the closed form of the module docstring, exact for
    any ``dt`` (a negative ``dt`` steps backward in time).

    Args:
        q: state ``(5,)`` = (x, y, z [mm], phi, theta [rad]).
        v: insertion speed (mm/s), scalar.
        omega: rotation speed (rad/s), scalar.
        kappa: needle curvature (1/mm), scalar.
        dt: step length (s), scalar.

    Returns:
        ``(5,)`` state at time ``t + dt``.

    Raises:
        ValueError: wrong shapes, or a concrete non-finite or complex input.
    """
    q = _check_state(q, "step")
    _check_scalars("step", q.dtype, v=v, omega=omega, kappa=kappa, dt=dt)
    return q + _increment(q, v, omega, kappa, dt)


def compensated_step(q: jax.Array, compensation: jax.Array, v: ArrayLike, omega: ArrayLike, kappa: ArrayLike,
                     dt: ArrayLike) -> tuple[jax.Array, jax.Array]:
    """:func:`step` with Kahan-compensated accumulation (:func:`jneedle.numerics.compensated_add`).

    What the rollouts use: over 1e6 steps a plain float32 sum of the position
    drifts by tens of mm, the compensated one stays at the rounding of a single
    step (``benchmarks/float32_drift.py``). Unchecked (called inside ``scan``).

    Args:
        q: state ``(5,)``.
        compensation: ``(5,)`` carried rounding error (zeros at the start).
        v, omega, kappa, dt: as in :func:`step`.

    Returns:
        ``(q_next, compensation_next)``.
    """
    return compensated_add(q, compensation, _increment(q, v, omega, kappa, dt))


def rollout_open_loop(
    q0: ArrayLike, v: ArrayLike, omegas: ArrayLike, kappa: ArrayLike, dt: ArrayLike
) -> jnp.ndarray:
    """Applies a sequence of zero-order-hold inputs with one ``lax.scan``.

    Args:
        q0: initial state ``(5,)``.
        v: insertion speed (mm/s): a scalar, or ``(T,)`` one per step.
        omegas: rotation speeds (rad/s), ``(T,)``, one per step.
        kappa: needle curvature (1/mm), scalar.
        dt: step length (s), scalar.

    Returns:
        ``(T + 1, 5)`` states; row 0 is ``q0`` and row ``k`` the state at time ``k dt``.

    Raises:
        ValueError: if the shapes do not match, or a concrete ``dt`` is not > 0.
    """
    q0 = _check_state(q0, "rollout_open_loop")  # an integer state becomes the default float
    # Everything in the scan carries q0's precision, so float32 stays float32.
    dtype = q0.dtype
    for name, value in (("omegas", omegas), ("v", v)):
        _validate.check_fits(name, value, dtype, "rollout_open_loop")
    omegas = jnp.asarray(omegas, dtype)
    if omegas.ndim != 1:
        raise ValueError(f"rollout_open_loop: `omegas` must have shape (T,), got shape {omegas.shape}.")
    speeds = jnp.asarray(v, dtype)
    if speeds.ndim == 0:
        speeds = jnp.broadcast_to(speeds, omegas.shape)
    if speeds.shape != omegas.shape:
        raise ValueError(
            f"rollout_open_loop: `v` must be a scalar or have the shape of `omegas` {omegas.shape}, "
            f"got shape {speeds.shape}."
        )
    _check_scalars("rollout_open_loop", dtype, kappa=kappa, dt=dt)
    _validate.check_positive("dt", dt, "rollout_open_loop", "s")
    return _scan_open_loop(q0, speeds, omegas, jnp.asarray(kappa, dtype), jnp.asarray(dt, dtype))


@jax.jit
def _scan_open_loop(q0: jax.Array, speeds: jax.Array, omegas: jax.Array, kappa: jax.Array,
                    dt: jax.Array) -> jax.Array:
    """:func:`rollout_open_loop` after its checks: one compiled program per horizon and dtype (called eagerly,
    a scan over a closure compiled again for every new ``kappa``, ``v`` or ``dt``)."""

    def body(carry, inputs):
        q_next, compensation = compensated_step(*carry, inputs[0], inputs[1], kappa, dt)
        return (q_next, compensation), q_next

    _, states = jax.lax.scan(body, (q0, jnp.zeros_like(q0)), (speeds, omegas))
    return jnp.concatenate([q0[None], states], axis=0)
