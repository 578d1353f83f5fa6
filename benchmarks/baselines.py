"""What a researcher would write without jneedle: the same closed loop in NumPy and with solve_ivp.

Both baselines follow the helix scenario of the paper (scenario 3): the
closed-form helix geometry, the warm-started safeguarded Newton projection,
the closed-form a11/a12 of docs/equations.md sec. 5, the guarded FL law with hard
saturation and the exact zero-order-hold step: the discretization of
:func:`jneedle.simulate` with ``lie_derivatives="closed_form"``, written
independently (no jneedle code is called), so that it also checks the library.

* :func:`numpy_rollout`: a batch in arrays ``(B,)``, one Python loop over time;
  stores the tip positions only (what a lean research script keeps).
* :func:`solve_ivp_rollout`: one ``scipy.integrate.solve_ivp`` call per
  trajectory with a Python right-hand side, the controller evaluated inside
  it (continuous-time feedback, no zero-order hold): the usual research-code
  way, a timing baseline rather than the same numbers.
"""

from __future__ import annotations

import math

import numpy as np

MAX_STEP_FRACTION = 0.25  # of the domain, per Newton step
MIN_CURVATURE_FACTOR = 1e-3
MIN_ALIGNMENT = 1e-3
MIN_TUBE = 1e-3
DEAD_ZONE = 1e-9


class HelixGeometry:
    """Closed-form point, tangent, curvature vector and its arc-length derivative of a circular helix."""

    def __init__(self, start, tangent, normal, curvature, torsion, length):
        t0 = np.asarray(tangent, float) / np.linalg.norm(tangent)
        n0 = np.asarray(normal, float) - np.dot(normal, t0) * t0
        n0 /= np.linalg.norm(n0)
        b0 = np.cross(t0, n0)
        self.start, self.t0, self.n0, self.b0 = np.asarray(start, float), t0, n0, b0
        self.c, self.tau, self.length = float(curvature), float(torsion), float(length)
        self.w = math.hypot(self.c, self.tau)
        w2 = self.w**2
        self.axial = (self.tau / w2) * (self.tau * t0 + self.c * b0)  # per unit s
        self.turn = (self.c * t0 - self.tau * b0)

    def derivatives(self, s):
        """``P, P', P'', P'''`` at arc lengths ``s (B,)``, each ``(B, 3)``."""
        c, w = self.c, self.w
        sin, cos = np.sin(w * s)[:, None], np.cos(w * s)[:, None]
        half = np.sin(0.5 * w * s)[:, None]
        point = (self.start + s[:, None] * self.axial + (c / w**3) * sin * self.turn
                 + (2 * c / w**2) * half**2 * self.n0)
        d1 = self.axial + (c / w**2) * cos * self.turn + (c / w) * sin * self.n0
        d2 = -(c / w) * sin * self.turn + c * cos * self.n0
        d3 = -c * cos * self.turn - c * w * sin * self.n0
        return point, d1, d2, d3


def _dot(a, b):
    return np.einsum("bi,bi->b", a, b)


def _sinc(x):
    small = np.abs(x) < 1e-3
    safe = np.where(small, 1.0, x)
    x2 = x * x
    return np.where(small, 1 - x2 / 6 * (1 - x2 / 20 * (1 - x2 / 42)), np.sin(safe) / safe)


def _project(helix, p, u, newton_steps):
    max_step = MAX_STEP_FRACTION * helix.length
    for _ in range(newton_steps):
        point, d1, d2, _ = helix.derivatives(u)
        offset = point - p
        speed2 = _dot(d1, d1)
        slope = _dot(offset, d1)
        curvature_term = speed2 + _dot(offset, d2)
        curvature_term = np.where(curvature_term > MIN_CURVATURE_FACTOR * speed2, curvature_term, speed2)
        u = np.clip(u - np.clip(slope / curvature_term, -max_step, max_step), 0.0, helix.length)
    return u


def _fl_command(helix, q_hat, u, k1, k2, kappa_hat, v, omega_max):
    """The FL command at estimated states ``q_hat (B, 5)`` and closest parameters ``u (B,)``."""
    point, d1, d2, d3 = helix.derivatives(u)
    # Unit-speed helix: tangent P', curvature vector P'', dK/ds P''' (to round-off).
    speed = np.sqrt(_dot(d1, d1))
    t = d1 / speed[:, None]
    k_vec = d2 / speed[:, None] ** 2
    k_s = d3 / speed[:, None] ** 3
    phi, theta = q_hat[:, 3], q_hat[:, 4]
    st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    e = np.stack([ct, st * cp, st * sp], axis=1)
    e_theta = np.stack([-st, ct * cp, ct * sp], axis=1)
    e_phi = st[:, None] * np.stack([np.zeros_like(sp), -sp, cp], axis=1)
    d = q_hat[:, :3] - point
    a = _dot(d, e)
    b_raw = 1 - _dot(d, k_vec)
    c_raw = _dot(e, t)
    b, c = np.maximum(b_raw, MIN_TUBE), np.maximum(c_raw, MIN_ALIGNMENT)
    s2 = np.sum(np.cross(e, t) ** 2, axis=1)
    d_k, e_k = _dot(d, k_vec), _dot(e, k_vec)
    inv_c2 = 1 / (c * c)
    a11 = b * (_dot(d, e_phi) * c - a * _dot(e_phi, t)) * inv_c2
    a12 = v * inv_c2 * (((s2 - d_k) / b + kappa_hat * _dot(d, e_theta)) * b * c
                        - a * c * (e_k + _dot(d, k_s) * c / b)
                        - a * b * (kappa_hat * _dot(e_theta, t) + e_k * c / b))
    z2, z3, u1 = 0.5 * _dot(d, d), a * b / c, v * c / b
    u2 = -u1 * k1 * z2 - np.abs(u1) * k2 * z3
    numerator = u2 - a12
    beyond = np.abs(numerator) >= omega_max * np.abs(a11)
    inside = np.clip(np.where(beyond, 0.0, numerator / np.where(beyond, 1.0, a11)), -omega_max, omega_max)
    a11_sign = np.where(a11 < 0, -1.0, np.where((a11 > 0) | (st != 0), 1.0, 0.0))
    omega = np.where(beyond, omega_max * np.sign(numerator) * a11_sign, inside)
    distance = np.sqrt(2 * z2)
    omega = np.where(distance <= DEAD_ZONE, 0.0, omega)
    along = _dot(d, t)
    return omega, along, b_raw, c_raw


def _step(q, v, omega, kappa, dt):
    x, y, z, phi, theta = q.T
    rate = kappa * v
    half = 0.5 * dt
    plus_rate, minus_rate = rate + omega, rate - omega
    plus_mid = theta + phi + plus_rate * half
    minus_mid = theta - phi + minus_rate * half
    plus_sinc, minus_sinc = _sinc(plus_rate * half), _sinc(minus_rate * half)
    distance = v * dt
    return np.stack([
        x + distance * np.cos(theta + rate * half) * _sinc(rate * half),
        y + 0.5 * distance * (np.sin(plus_mid) * plus_sinc + np.sin(minus_mid) * minus_sinc),
        z + 0.5 * distance * (np.cos(minus_mid) * minus_sinc - np.cos(plus_mid) * plus_sinc),
        phi + omega * dt,
        theta + rate * dt,
    ], axis=1)


def numpy_rollout(helix, q0, *, k1, k2, kappa_hat, kappa, v, dt, omega_max, num_steps, target_depth,
                  newton_steps=3, u0=None):
    """The closed loop for a batch ``q0 (B, 5)``; returns tip positions ``(num_steps + 1, B, 3)``.

    A member stops (freezes) at the path end or the target depth, or when
    the transform fails (tube, alignment, non-finite), like the library.
    """
    q = np.array(q0, dtype=float)
    batch = q.shape[0]
    kappa = np.broadcast_to(np.asarray(kappa, float), (batch,))
    u = np.zeros(batch) if u0 is None else np.array(u0, float)
    done = np.zeros(batch, bool)
    theta0_hat = q[:, 4].copy()
    positions = np.empty((num_steps + 1, batch, 3))
    for k in range(num_steps + 1):
        positions[k] = q[:, :3]
        q_hat = np.concatenate([q[:, :4], (theta0_hat + kappa_hat * v * k * dt)[:, None]], axis=1)
        u_new = _project(helix, q_hat[:, :3], u, newton_steps)
        omega, along, tube, alignment = _fl_command(helix, q_hat, u_new, k1, k2, kappa_hat, v, omega_max)
        reached = ((u_new >= helix.length) & (along > 0)) | (q[:, 0] >= target_depth)
        failed = ~np.isfinite(omega) | (tube <= MIN_TUBE) | (alignment <= MIN_ALIGNMENT)
        stop = done | reached | failed | (k >= num_steps)
        omega = np.where(stop | ~np.isfinite(omega), 0.0, omega)
        q_next = _step(q, v, omega, kappa, dt)
        frozen = stop | ~np.all(np.isfinite(q_next), axis=1)
        q = np.where(frozen[:, None], q, q_next)
        u = np.where(frozen, u, u_new)
        done |= frozen
    return positions


def solve_ivp_rollout(helix, q0, *, k1, k2, kappa_hat, kappa, v, omega_max, duration, rtol=1e-6, atol=1e-9,
                      method="RK45"):
    """One trajectory by ``scipy.integrate.solve_ivp`` with the FL law inside a Python right-hand side.

    The controller's ``theta`` estimate is integrated as a sixth state; the
    projection is warm-started from the last evaluation. Returns the solution object.
    """
    from scipy.integrate import solve_ivp

    memory = {"u": np.zeros(1)}

    def rhs(_, y):
        q = y[None, :5]
        q_hat = np.concatenate([q[:, :4], y[None, 5:6]], axis=1)
        u = _project(helix, q_hat[:, :3], memory["u"], 3)
        memory["u"] = u
        omega, *_ = _fl_command(helix, q_hat, u, k1, k2, kappa_hat, v, omega_max)
        theta, phi = y[4], y[3]
        return [v * math.cos(theta), v * math.sin(theta) * math.cos(phi), v * math.sin(theta) * math.sin(phi),
                float(omega[0]), kappa * v, kappa_hat * v]

    y0 = np.concatenate([np.asarray(q0, float), [q0[4]]])
    return solve_ivp(rhs, (0.0, duration), y0, method=method, rtol=rtol, atol=atol)
