"""Discretisation of ``dx/dt = f(x, u)`` with zero-order-hold controls, and its Jacobians.

The one Python home of the integrators (trajax keeps them apart from the optimiser too):

* :func:`euler` and :func:`rk4` turn any (batched) ``f(x, u)`` into a step ``x_next = step(x, u)``;
* :func:`discrete_step` is one step of a :class:`agents.control.types.Dynamics` by name, and
  :func:`step_rate` its mean slope ``F`` with ``x_{k+1} = x_k + Δt F`` (what the rollout uses);
* :func:`discrete_jacobians` gives ``(∂x_{k+1}/∂Δt, A, B)`` of that step (eq. 12 for Euler; the
  chain rule through the four stages for RK4).

Compiled, robot-specific steps (the env's plant) may be faster, and are tested against these.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, get_args

import numpy as np

from . import _kernels as _k
from .types import Array, Dynamics

__all__ = [
    "Integrator",
    "INTEGRATORS",
    "check_integrator",
    "euler",
    "rk4",
    "step_rate",
    "discrete_step",
    "discrete_jacobians",
    "euler_jacobians",
]

#: Names of the discretisations: ``"euler"`` is the paper's eq. (12), ``"rk4"`` the classical
#: fourth-order Runge-Kutta step.
Integrator = Literal["euler", "rk4"]
INTEGRATORS: tuple[str, ...] = get_args(Integrator)

Field = Callable[[Array, Array], Array]


def check_integrator(name: object) -> str:
    """Return ``name`` if it is one of :data:`INTEGRATORS`, else raise a ``ValueError``."""
    if not isinstance(name, str) or name not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {name!r}")
    return name


def _check(dt: float, substeps: int) -> None:
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite positive number, got {dt!r}")
    if isinstance(substeps, bool) or not (
        isinstance(substeps, (int, np.integer)) and substeps >= 1
    ):
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")


def _rk4_rate(f: Field, x: Array, u: Array, h: float) -> Array:
    """Mean RK4 slope: the classical step is ``x + h · rate``."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * h * k1, u)
    k3 = f(x + 0.5 * h * k2, u)
    k4 = f(x + h * k3, u)
    return (k1 + 2.0 * (k2 + k3) + k4) / 6.0


def euler(f: Field, dt: float, substeps: int = 1) -> Field:
    """Explicit Euler step ``x + h f(x, u)`` (eq. 12), ``substeps`` times with ``h = dt/substeps``."""
    _check(dt, substeps)
    h = dt / substeps

    def step_fn(x: Array, u: Array) -> Array:
        for _ in range(substeps):
            x = x + h * f(x, u)
        return x

    return step_fn


def rk4(f: Field, dt: float, substeps: int = 1) -> Field:
    """Classical fourth-order Runge-Kutta step, ``substeps`` substeps of ``dt/substeps``."""
    _check(dt, substeps)
    h = dt / substeps

    def step_fn(x: Array, u: Array) -> Array:
        for _ in range(substeps):
            x = x + h * _rk4_rate(f, x, u, h)
        return x

    return step_fn


def step_rate(dynamics: Dynamics, dt: float, integrator: str) -> Callable[[Array, Array], Array]:
    """The mean slope ``F(x, u)`` of one step, ``x_{k+1} = x_k + Δt F``, for batches ``(N, n_x)``.

    Resolved once per phase (the rollout calls the returned function at every knot): the
    dynamics' optional compiled ``step(x, u, dt, integrator)`` when it has one
    (:class:`agents.control.types.Dynamics`), else ``f`` through the RK4 or Euler slope.
    """
    stepper = getattr(dynamics, "step", None)
    if stepper is not None:
        return lambda x, u: (stepper(x, u, dt, integrator) - x) / dt
    if check_integrator(integrator) == "rk4":
        return lambda x, u: _rk4_rate(dynamics.f, x, u, dt)
    return dynamics.f


def discrete_step(
    dynamics: Dynamics, x: Array, u: Array, dt: float, integrator: str = "euler"
) -> Array:
    """One step of a phase's discretisation for a batch: ``x_{k+1}`` ``(N, n_x)``.

    The reference for every compiled step (evaluates ``dynamics.f`` only).
    """
    make = rk4 if check_integrator(integrator) == "rk4" else euler
    return make(dynamics.f, dt)(x, u)


def euler_jacobians(f: Array, f_x: Array, f_u: Array, dt: float) -> tuple[Array, Array, Array]:
    """``(∂x_{k+1}/∂Δt, A, B) = (f, I + Δt f_x, Δt f_u)`` of the explicit-Euler step (eq. 12)."""
    return f, np.eye(f_x.shape[-1]) + dt * f_x, dt * f_u


def discrete_jacobians(
    dynamics: Dynamics, x: Array, u: Array, dt: float, integrator: str = "euler"
) -> tuple[Array, Array, Array]:
    """``(∂x_{k+1}/∂Δt, A, B)`` of :func:`discrete_step` for a batch of knots.

    Euler (eq. 12): ``∂x_{k+1}/∂Δt = f``, ``A = I + Δt f_x``, ``B = Δt f_u``. RK4: the chain rule
    through the stages ``k_i`` with stage Jacobians ``A_i = f_x(x_i)``, ``B_i = f_u(x_i)``:
    ``∂k_2/∂x = A_2 (I + Δt/2 ∂k_1/∂x)`` etc., and ``∂k_2/∂Δt = A_2 k_1/2``,
    ``∂k_3/∂Δt = A_3 (k_2/2 + Δt/2 ∂k_2/∂Δt)``, ``∂k_4/∂Δt = A_4 (k_3 + Δt ∂k_3/∂Δt)``.
    The Δt-derivative feeds the temporal gradient (SPEC §9) for either integrator.

    Returns:
        Shapes ``(N, n_x)``, ``(N, n_x, n_x)``, ``(N, n_x, n_u)``.
    """
    check_integrator(integrator)
    hook = getattr(dynamics, "discrete_jacobians", None)  # optional (types.py): a discrete model
    if hook is not None:
        return hook(x, u, dt, integrator)
    n_x = x.shape[-1]
    k1, a1, b1 = dynamics.linearize(x, u)
    if integrator == "euler":
        return euler_jacobians(k1, a1, b1, dt)
    h = float(dt)
    k2, a2, b2 = dynamics.linearize(x + 0.5 * h * k1, u)
    k3, a3, b3 = dynamics.linearize(x + 0.5 * h * k2, u)
    k4, a4, b4 = dynamics.linearize(x + h * k3, u)
    c = np.ascontiguousarray
    n_knots, n_u = x.shape[0], b1.shape[-1]
    d_dt, A, B = (
        np.empty((n_knots, n_x)),
        np.empty((n_knots, n_x, n_x)),
        np.empty((n_knots, n_x, n_u)),
    )
    stages = [c(a, dtype=np.float64) for a in (k1, a1, b1, k2, a2, b2, k3, a3, b3, k4, a4, b4)]
    _k.rk4_jacobians(h, *stages, d_dt, A, B)  # the chain rule above, compiled
    return d_dt, A, B
