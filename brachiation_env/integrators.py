"""Discretisations of ``dx/dt = f(x, u)`` with zero-order-hold commands.

Two families:

* Function transformers :func:`euler` and :func:`rk4` turn *any* ``f(x, u)`` into a step
  ``x_next = step(x, u)`` (reference implementations, batched if ``f`` is).
* :func:`step`, the compiled brachiator step used by the environment: explicit Euler
  (the planner's discretisation, eq. 12) or classical RK4 (the plant's), with substeps.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from . import _kernels
from .params import BrachiatorParams

__all__ = ["INTEGRATORS", "euler", "rk4", "step"]

Array = NDArray[np.float64]
Field = Callable[[Array, Array], Array]

#: Names accepted by :func:`step` (and the env's ``integrator`` argument).
INTEGRATORS = ("rk4", "euler")


def _check(dt: float, substeps: int) -> None:
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite positive number, got {dt!r}")
    if not (isinstance(substeps, (int, np.integer)) and substeps >= 1):
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")


def euler(f: Field, dt: float, substeps: int = 1) -> Callable[[Array, Array], Array]:
    """Explicit Euler step ``x + h f(x, u)`` repeated ``substeps`` times, ``h = dt/substeps``."""
    _check(dt, substeps)
    h = dt / substeps

    def step_fn(x: Array, u: Array) -> Array:
        for _ in range(substeps):
            x = x + h * f(x, u)
        return x

    return step_fn


def rk4(f: Field, dt: float, substeps: int = 1) -> Callable[[Array, Array], Array]:
    """Classical fourth-order Runge-Kutta step, ``substeps`` substeps of ``dt/substeps``."""
    _check(dt, substeps)
    h = dt / substeps

    def step_fn(x: Array, u: Array) -> Array:
        for _ in range(substeps):
            k1 = f(x, u)
            k2 = f(x + 0.5 * h * k1, u)
            k3 = f(x + 0.5 * h * k2, u)
            k4 = f(x + h * k3, u)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    return step_fn


def step(
    x: Array,
    u: Array,
    params: BrachiatorParams,
    dt: float,
    integrator: str = "rk4",
    substeps: int = 1,
) -> Array:
    """One compiled step of the brachiator dynamics for a single state ``(8,)``.

    Args:
        x: State ``(8,)`` (float64, contiguous).
        u: Command ``(2,)`` held constant over the step.
        params: Parameters of the current subsystem.
        dt: Step length [s].
        integrator: ``"rk4"`` or ``"euler"``.
        substeps: Number of equal substeps.
    """
    out = np.empty(8)
    if integrator == "rk4":
        _kernels.rk4_step(x, u, params.packed, dt, substeps, out)
    elif integrator == "euler":
        _kernels.euler_step(x, u, params.packed, dt, substeps, out)
    else:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    return out
