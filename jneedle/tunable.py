r"""The controllers the tuner can tune: which parameters, how they are unconstrained, deployed and smoothed.

A :class:`Tunable` describes one controller family for :mod:`jneedle.tuning`:

* its **parameters** (:class:`Parameter`), each a positive or unit-interval
  physical value tuned through an unconstrained leaf, ``x = log(value)``
  (``value = exp(x) > 0``) or ``x = logit(value)`` (``value = sigmoid(x)`` in
  ``(0, 1)``): bounds by reparametrization, never by clipping, so the
  optimizer's step is a relative change whatever the parameter's scale;
* its **untuned values** (:meth:`Tunable.initial`): the scenario's gains for
  FL, the published or documented defaults of the other laws;
* the **deployed** controller the objective, the validation and the test
  measure (hard switching or saturation, the exact law), and the
  **surrogate** that the pathwise gradient differentiates (the same law made
  smooth: FL's smooth saturation and damped inversion, the smooth switches of
  sliding mode and duty cycling).

The three families (:data:`TUNABLES`):

=======  ===========================================  ==========================================
name     controller                                   tuned parameters (transform)
=======  ===========================================  ==========================================
``fl``   :class:`~jneedle.control.FLController`        ``k1`` (1/mm^2), ``k2`` (1/mm) (log)
``smc``  :class:`~jneedle.sliding_mode.SlidingMode`    ``lookahead`` (mm), ``tolerance`` (rad) (log)
``duty`` :class:`~jneedle.duty_cycling.DutyCycling`    ``gain`` (1/mm), ``lookahead`` (mm) (log),
                                                      ``heading_gain`` (logit)
=======  ===========================================  ==========================================

What is not tuned stays the controller's: ``kappa_hat`` and ``omega_max``
come from the scenario (a property of the needle and the robot, not a
choice), the smoothing widths are the surrogate's and the cycle length of
duty cycling is static (a shape).

A candidate is also judged on its deployed controller's own ``check`` (and
``check_period``): sliding mode's hold band ``tolerance`` must stay below
pi, and a tolerance below ``omega_max dt / 2`` chatters, which the objective
sees as spinning.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

import jax
import jax.numpy as jnp

from jneedle.control import FLController
from jneedle.duty_cycling import DutyCycling
from jneedle.sliding_mode import SlidingMode

__all__ = ["Parameter", "Tunable", "FLTunable", "SlidingModeTunable", "DutyCyclingTunable", "TUNABLES",
           "get_tunable", "physical_values"]

_TRANSFORMS = ("log", "logit")


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One tuned parameter: its name (the controller's field), unit and unconstraining transform.

    Attributes:
        name: the controller field, e.g. ``"k1"``.
        unit: for messages and outputs, e.g. ``"1/mm^2"``.
        transform: ``"log"`` (value > 0) or ``"logit"`` (value in (0, 1)).
    """

    name: str
    unit: str
    transform: str = "log"

    def __post_init__(self):
        if self.transform not in _TRANSFORMS:
            raise ValueError(f"Parameter {self.name!r}: `transform` must be one of {_TRANSFORMS}, "
                             f"got {self.transform!r}.")

    @property
    def leaf(self) -> str:
        """The name of the unconstrained leaf in the parameter pytree, e.g. ``"log_k1"``."""
        return f"{self.transform}_{self.name}"

    def unconstrain(self, value: Any, dtype: Any) -> jax.Array:
        """The leaf of a physical ``value`` (``log`` or ``logit``)."""
        value = jnp.asarray(value, dtype)
        return jnp.log(value) if self.transform == "log" else jnp.log(value) - jnp.log1p(-value)

    def constrain(self, leaf: jax.Array) -> jax.Array:
        """The physical value of a leaf (``exp`` or ``sigmoid``)."""
        return jnp.exp(leaf) if self.transform == "log" else jax.nn.sigmoid(leaf)

    def check_value(self, value: float, owner: str) -> None:
        """Refuses an untuned value the transform cannot represent (plain Python, before tracing)."""
        ok = value > 0 if self.transform == "log" else 0 < value < 1
        if not (math.isfinite(value) and ok):
            allowed = "> 0" if self.transform == "log" else "in (0, 1)"
            raise ValueError(f"{owner}: the untuned `{self.name}` must be finite and {allowed} to be tuned "
                             f"({self.transform} transform), got {value!r} {self.unit}.")


class Tunable:
    """A controller family as the tuner sees it (module docstring). Stateless; subclasses set the class vars.

    Attributes:
        name: the ``--controller`` choice, e.g. ``"fl"``.
        parameters: the tuned :class:`Parameter` s, in order.
        description: one line for outputs.
    """

    name: ClassVar[str]
    parameters: ClassVar[tuple[Parameter, ...]]
    description: ClassVar[str]

    def initial(self, scenario: Any) -> dict[str, float]:
        """The untuned physical values ``{name: value}`` for a scenario."""
        raise NotImplementedError

    def build(self, scenario: Any, values: dict[str, Any], *, surrogate: bool, damping: Any = 0.0) -> Any:
        """The controller of physical ``values``: deployed (``surrogate=False``) or smooth (``True``).

        Args:
            scenario: gives ``kappa_hat`` and ``omega_max``.
            values: ``{name: value}`` for every parameter (floats or traced scalars).
            surrogate: the smooth version the pathwise gradient differentiates.
            damping: FL's damped inversion in the surrogate (mm/rad); other families ignore it.
        """
        raise NotImplementedError

    # Shared by every family: the pytree leaves and their physical values.
    def leaves(self, values: dict[str, Any], dtype: Any) -> dict[str, jax.Array]:
        """The unconstrained ``params["gains"]`` dict of physical ``values``."""
        for parameter in self.parameters:
            parameter.check_value(float(values[parameter.name]), f"tuning ({self.name})")
        return {p.leaf: p.unconstrain(values[p.name], dtype) for p in self.parameters}

    def values(self, gains: dict[str, jax.Array]) -> dict[str, jax.Array]:
        """The physical values of a ``params["gains"]`` dict.

        Raises:
            ValueError: the dict's leaves are not this family's (a checkpoint of another controller).
        """
        expected = sorted(p.leaf for p in self.parameters)
        if sorted(gains) != expected:
            raise ValueError(f"tuning ({self.name}): the gains have leaves {sorted(gains)}, expected {expected} "
                             f"(parameters of another controller?).")
        return physical_values(gains)

    def units(self) -> dict[str, str]:
        """``{name: unit}`` of the parameters."""
        return {p.name: p.unit for p in self.parameters}

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class FLTunable(Tunable):
    """The paper's feedback-linearization law: gains ``k1``, ``k2`` (the scenario's untuned)."""

    name = "fl"
    parameters = (Parameter("k1", "1/mm^2"), Parameter("k2", "1/mm"))
    description = "feedback linearization (the paper), exact law with hard saturation"

    def initial(self, scenario):
        return {"k1": float(scenario.k1), "k2": float(scenario.k2)}

    def build(self, scenario, values, *, surrogate, damping=0.0):
        # The surrogate: smooth saturation, and the damped inversion (the exact law
        # jumps across a11 = 0, which makes the loop chaotic and its gradients explode).
        return FLController(k1=values["k1"], k2=values["k2"], kappa_hat=scenario.kappa_hat,
                            omega_max=scenario.omega_max, damping=damping if surrogate else 0.0,
                            saturation="smooth" if surrogate else "hard")


class SlidingModeTunable(Tunable):
    """Sliding mode (Rucker et al. 2013): the look-ahead and the hold band (the documented defaults untuned)."""

    name = "smc"
    parameters = (Parameter("lookahead", "mm"), Parameter("tolerance", "rad"))
    description = "sliding mode (Rucker et al. 2013), hard switching"

    def initial(self, scenario):
        defaults = SlidingMode(kappa_hat=scenario.kappa_hat)
        return {"lookahead": float(defaults.lookahead), "tolerance": float(defaults.tolerance)}

    def build(self, scenario, values, *, surrogate, damping=0.0):
        return SlidingMode(kappa_hat=scenario.kappa_hat, omega_max=scenario.omega_max,
                           lookahead=values["lookahead"], tolerance=values["tolerance"],
                           switching="smooth" if surrogate else "hard")


class DutyCyclingTunable(Tunable):
    """Duty cycling (Minhas et al. 2007): the lateral gain, the look-ahead and the heading correction."""

    name = "duty"
    parameters = (Parameter("gain", "1/mm"), Parameter("lookahead", "mm"), Parameter("heading_gain", "", "logit"))
    description = "duty-cycled spinning (Minhas et al. 2007), hard switching, 200-period cycles"

    def initial(self, scenario):
        defaults = DutyCycling(kappa_hat=scenario.kappa_hat)
        return {"gain": float(defaults.gain), "lookahead": float(defaults.lookahead),
                "heading_gain": float(defaults.heading_gain)}

    def build(self, scenario, values, *, surrogate, damping=0.0):
        return DutyCycling(kappa_hat=scenario.kappa_hat, omega_max=scenario.omega_max, gain=values["gain"],
                           lookahead=values["lookahead"], heading_gain=values["heading_gain"],
                           switching="smooth" if surrogate else "hard")


#: The ``--controller`` choices.
TUNABLES: dict[str, Tunable] = {t.name: t for t in (FLTunable(), SlidingModeTunable(), DutyCyclingTunable())}


def get_tunable(name: str) -> Tunable:
    """The :class:`Tunable` of a ``--controller`` name.

    Raises:
        ValueError: not one of :data:`TUNABLES`.
    """
    if not isinstance(name, str) or name not in TUNABLES:
        raise ValueError(f"tuning: `controller` must be one of {tuple(TUNABLES)}, got {name!r}.")
    return TUNABLES[name]


def physical_values(gains: dict[str, Any]) -> dict[str, Any]:
    """The physical values of a ``params["gains"]`` dict, read from its leaf names (``log_k1`` -> ``k1 = exp``).

    Needs no family: a leaf ``log_<name>`` is ``exp``'d, ``logit_<name>`` ``sigmoid``'d.

    Raises:
        ValueError: a leaf name with neither prefix.
    """
    values = {}
    for leaf, x in gains.items():
        transform, _, name = leaf.partition("_")
        if transform not in _TRANSFORMS or not name:
            raise ValueError(f"tuning: the gains leaf {leaf!r} is neither `log_<name>` nor `logit_<name>`.")
        values[name] = Parameter(name, "", transform).constrain(x)
    return values
