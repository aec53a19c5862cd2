"""Shared interfaces of the solvers: dynamics, costs and transitions as Protocols.

Notation follows the paper (Radulescu, Nakanishi, Vijayakumar, "Optimal Control of
Multi-phase Movements with Learned Dynamics"):

* ``f(x, u)``: continuous-time dynamics ``dx/dt`` of one subsystem (eq. 1, 6).
* ``f_x``, ``f_u``: its Jacobians (eq. 12 discretises them with explicit Euler).
* ``h(x, u)``: running cost density (integrated with the phase's step, eq. 16).
* ``psi(x)`` / ``phi(x)``: via-point cost at a switch / terminal cost (eq. 9).
* ``Delta(x)``, ``Gamma(x)``: discrete state transition at a switch and its Jacobian
  (eqs. 2, 11, 13).

Batching convention (every array method): a leading batch axis of size ``N``.

=============  ===================
argument       shape
=============  ===================
``x``          ``(N, n_x)``
``u``          ``(N, n_u)``
``f``          ``(N, n_x)``
``f_x``        ``(N, n_x, n_x)``
``f_u``        ``(N, n_x, n_u)``
``h``          ``(N,)``
``h_x``        ``(N, n_x)``
``h_u``        ``(N, n_u)``
``h_xx``       ``(N, n_x, n_x)``
``h_ux``       ``(N, n_u, n_x)``
``h_uu``       ``(N, n_u, n_u)``
=============  ===================

Point costs (``phi``, ``psi``) and transitions take a single state ``x`` of shape
``(n_x,)`` or a batch ``(N, n_x)`` (the line search rolls out several step sizes at once):
``phi(x) -> float | (N,)``, ``phi_x(x) -> (n_x,) | (N, n_x)``, ``phi_xx(x) -> (n_x, n_x) |
(N, n_x, n_x)``, ``Delta(x) -> (n_x,) | (N, n_x)``, ``Gamma(x) -> (n_x, n_x) | (N, n_x, n_x)``,
``phi_terms(x) -> dict[str, float | (N,)]``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
State = Array  # (n_x,) or (N, n_x)
Control = Array  # (n_u,) or (N, n_u)

__all__ = [
    "Array",
    "State",
    "Control",
    "Dynamics",
    "RunningCost",
    "PointCost",
    "Transition",
    "RunningCostDerivatives",
]


@runtime_checkable
class Dynamics(Protocol):
    """Continuous-time dynamics ``dx/dt = f(x, u)`` with analytic (or other) Jacobians."""

    n_x: int
    n_u: int

    def f(self, x: Array, u: Array) -> Array:
        """State derivative, ``(N, n_x)``."""
        ...

    def f_x(self, x: Array, u: Array) -> Array:
        """``∂f/∂x``, ``(N, n_x, n_x)``."""
        ...

    def f_u(self, x: Array, u: Array) -> Array:
        """``∂f/∂u``, ``(N, n_x, n_u)``."""
        ...

    def linearize(self, x: Array, u: Array) -> tuple[Array, Array, Array]:
        """``(f, f_x, f_u)`` in one call (implementations share work between the three)."""
        ...

    # Optional hooks (not part of the Protocol check) that the solver's rollouts use if present:
    # ``step(x, u, dt, integrator) -> x_next`` for a batch, a compiled version of
    # ``agents.control.discretisation.discrete_step``; ``rollout_feedback(x0, uff, xbar, L, u_min, u_max, dt,
    # integrator) -> (X, U)``, a whole phase of the batched closed-loop line-search rollout;
    # ``discrete_jacobians(x, u, dt, integrator) -> (dx_next/ddt, A, B)`` for a model defined by its
    # discrete step (e.g. a learned residual of the step, agents.learning.composite).


class RunningCostDerivatives(NamedTuple):
    """First and second derivatives of the running cost density ``h`` (batched)."""

    h_x: Array  # (N, n_x)
    h_u: Array  # (N, n_u)
    h_xx: Array  # (N, n_x, n_x)
    h_ux: Array  # (N, n_u, n_x)
    h_uu: Array  # (N, n_u, n_u)


@runtime_checkable
class RunningCost(Protocol):
    """Running cost density ``h(x, u)``; the solver multiplies it by the phase step Δt_j."""

    def h(self, x: Array, u: Array) -> Array:
        """Cost density, ``(N,)``."""
        ...

    def h_derivatives(self, x: Array, u: Array) -> RunningCostDerivatives:
        """All derivatives of ``h`` at once."""
        ...

    def h_terms(self, x: Array, u: Array) -> dict[str, Array]:
        """The named terms whose sum is ``h``, each ``(N,)``."""
        ...


@runtime_checkable
class PointCost(Protocol):
    """A cost on a single state: terminal cost φ or via-point cost ψ_j (eq. 9)."""

    def phi(self, x: Array) -> float | Array:
        """Cost value: a float for one state ``(n_x,)``, ``(N,)`` for a batch ``(N, n_x)``."""
        ...

    def phi_x(self, x: Array) -> Array:
        """Gradient, ``(n_x,)``."""
        ...

    def phi_xx(self, x: Array) -> Array:
        """Hessian (or a PSD Gauss-Newton approximation), ``(n_x, n_x)``."""
        ...

    def phi_terms(self, x: Array) -> Mapping[str, float | Array]:
        """The named terms whose sum is ``phi``."""
        ...

    # Optional hook (not part of the Protocol check) that the linearisation uses if present:
    # ``phi_derivatives(x) -> (phi_x, phi_xx)`` for one state, both from one evaluation (the
    # solver needs both at every switch and at the end, once per iteration).


@runtime_checkable
class Transition(Protocol):
    """Discrete state transition at a switch, ``x⁺ = Δ(x⁻)`` (eq. 2) and ``Γ = ∂Δ/∂x`` (eq. 13)."""

    def Delta(self, x: Array) -> Array:  # noqa: N802 (paper's symbol)
        """Post-transition state, ``(n_x,)``."""
        ...

    def Gamma(self, x: Array) -> Array:  # noqa: N802 (paper's symbol)
        """Jacobian of ``Delta``, ``(n_x, n_x)``."""
        ...
