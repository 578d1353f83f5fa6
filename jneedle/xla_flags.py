"""XLA's CPU option that runs the closed loop's time loop as one compiled kernel, opted into by the caller.

On CPU, XLA compiles a ``while`` loop (``lax.scan``) whose loop state is
larger than ``xla_cpu_small_while_loop_byte_threshold`` bytes as a loop of
separately dispatched kernels (45 per step of :func:`jneedle.simulate` on the
helix, measured in issue 16); a loop under the threshold is compiled as one
kernel. Raising the threshold makes a single trajectory several times faster
(``benchmarks/kernels.py`` measures it).

It is not free of consequences: the one-kernel loop rounds differently (last
bits of float64, from the first step on). Where the closed loop is smooth the
two agree to round-off (tested: to 1e-8 mm over 3,000 steps at soft gains); at the paper's
saturated gains the loop is chaotic and the two runs of one needle part after
a few hundred steps, as any two implementations do. So it is opt-in:

* the library never sets it (it would change a user's numbers behind their back);
* a user calls :func:`use_fast_cpu_loops` first thing in a script, before the
  first computation (the option is read once, when JAX starts its CPU backend);
* jneedle's scripts take ``--fast-cpu-loops``.

It never overrides a value the user set in ``XLA_FLAGS``, and it says what it did.
"""

from __future__ import annotations

import os
import re
from typing import MutableMapping

__all__ = ["FAST_CPU_LOOPS_OPTION", "FAST_CPU_LOOPS_VALUE", "use_fast_cpu_loops"]

#: The XLA CPU backend option (inside ``--xla_backend_extra_options``).
FAST_CPU_LOOPS_OPTION = "xla_cpu_small_while_loop_byte_threshold"
#: Its value: every loop of the rollouts counts as small (1 GB of loop state).
FAST_CPU_LOOPS_VALUE = "1000000000"

_EXTRA = re.compile(r"(--xla_backend_extra_options=)(\S*)")


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - a JAX without the private module: assume not started
        return False
    started = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(started()) if callable(started) else False


def use_fast_cpu_loops(environ: MutableMapping[str, str] | None = None, strict: bool = True) -> str:
    """Adds ``xla_cpu_small_while_loop_byte_threshold`` to ``XLA_FLAGS`` unless the user set it.

    Call it before JAX computes anything (after ``import jax`` is fine). The
    user's own ``--xla_backend_extra_options`` are kept: the option is added to
    them, never replaces one of theirs.

    Args:
        environ: the environment to edit (default ``os.environ``).
        strict: raise when it is too late (JAX's backend has started); False
            returns ``"too late"`` instead and changes nothing (a script's
            ``main`` called from a running session).

    Returns:
        ``"added"``; ``"user's"`` when ``XLA_FLAGS`` already sets the option
        (left as it is).

    Raises:
        RuntimeError: JAX's backend has started, so the flag would silently do
            nothing (``strict``); call this before the first computation.
    """
    environ = os.environ if environ is None else environ
    flags = environ.get("XLA_FLAGS", "")
    if FAST_CPU_LOOPS_OPTION in flags:
        return "user's"
    if environ is os.environ and _backend_started():
        if not strict:
            return "too late"
        raise RuntimeError(
            "use_fast_cpu_loops: JAX's backend has already started, so XLA_FLAGS is no longer read; call it before "
            "the first computation (or set XLA_FLAGS=--xla_backend_extra_options="
            f"{FAST_CPU_LOOPS_OPTION}={FAST_CPU_LOOPS_VALUE} before starting Python).")
    option = f"{FAST_CPU_LOOPS_OPTION}={FAST_CPU_LOOPS_VALUE}"
    match = _EXTRA.search(flags)
    if match:
        joined = f"{match.group(2)},{option}" if match.group(2) else option
        flags = flags[:match.start()] + match.group(1) + joined + flags[match.end():]
    else:
        flags = f"{flags} --xla_backend_extra_options={option}".strip()
    environ["XLA_FLAGS"] = flags
    return "added"
