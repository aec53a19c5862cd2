"""The composite cost of the brachiation task (paper eq. 9, SPEC §7) as named terms.

``J = φ(x(T_f)) + Σ_j ψ_j(x(T_j⁻)) + ∫ h(x, u) dt`` with

* running cost density ``h = uᵀ R1 u + R2 F²`` (terms ``"effort"`` and ``"tension"``),
  F the MACCEPA spring tension;
* target costs ``(y − y*)ᵀ Q (y − y*)`` on the free gripper's Cartesian position and
  velocity ``y = [r(q); J(q) dq]`` against ``y* = [d, 0, 0, 0]`` (terms ``"position"`` and
  ``"velocity"``): ``φ`` at the end against the last target (weights ``terminal``), ``ψ_j``
  at each grasp against the bar being grasped (weights ``via``, by default = ``terminal``).

The environment's reward and the planner's cost both come from these functions, so an
episode's return is exactly ``−J``. Pure numpy; batched over a leading axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .dynamics import (
    N_U,
    N_X,
    _as_batch,
    gripper_state,
    gripper_state_jacobian,
    spring_tension,
    spring_tension_derivatives,
)
from .params import MaccepaParams, RobotParams

__all__ = [
    "CostWeights",
    "RUNNING_TERMS",
    "TARGET_TERMS",
    "running_cost_terms",
    "running_cost_derivatives",
    "target_vector",
    "target_cost_terms",
    "target_cost_derivatives",
]

Array = NDArray[np.float64]

RUNNING_TERMS = ("effort", "tension")
TARGET_TERMS = ("position", "velocity")


def _positive_tuple(value: tuple[float, ...], n: int, name: str) -> tuple[float, ...]:
    t = tuple(float(v) for v in value)
    if len(t) != n or not all(math.isfinite(v) and v >= 0.0 for v in t):
        raise ValueError(f"CostWeights.{name} must be {n} finite numbers >= 0, got {value!r}")
    return t


@dataclass(frozen=True)
class CostWeights:
    """Weights of the composite cost (SPEC §7: no source gives them; the position weight raised).

    The first guess, QT = diag(1e4, 1e4, 10, 10), left the exact-model multi-phase plan's
    grasps 6 / 5 / 2 mm from the bars; the paper reports 2 mm. The shipped position weight
    1e5 gives 0.4 / 0.6 / 0.2 mm at J 25.84 (README, "Results"; SPEC §7).

    Attributes:
        effort: diag(R1) on (u1, u2) [1/(rad² s)]; u is a position command, so a regulariser.
        tension: R2 on the squared spring tension F² [1/(N² s)].
        terminal: diag(QT) on (r_x, r_y, v_x, v_y) of the free gripper [1/m², 1/m², s²/m², s²/m²].
        via: diag(Q_j) at each intermediate grasp; ``None`` means equal to ``terminal``.
    """

    effort: tuple[float, float] = (1e-4, 1e-4)
    tension: float = 0.01
    terminal: tuple[float, float, float, float] = (1e5, 1e5, 10.0, 10.0)
    via: tuple[float, float, float, float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "effort", _positive_tuple(self.effort, 2, "effort"))
        object.__setattr__(self, "terminal", _positive_tuple(self.terminal, 4, "terminal"))
        if self.via is not None:
            object.__setattr__(self, "via", _positive_tuple(self.via, 4, "via"))
        if not (math.isfinite(self.tension) and self.tension >= 0.0):
            raise ValueError(f"CostWeights.tension must be finite and >= 0, got {self.tension!r}")

    @property
    def via_weights(self) -> tuple[float, float, float, float]:
        """Q_j actually used at intermediate grasps."""
        return self.terminal if self.via is None else self.via


def running_cost_terms(
    x: ArrayLike, u: ArrayLike, weights: CostWeights, maccepa: MaccepaParams
) -> dict[str, Array]:
    """Named terms of ``h(x, u)``: ``{"effort": uᵀR1u, "tension": R2 F²}``, each ``(N,)``."""
    xb, single = _as_batch(x, N_X, "x")
    ub, _ = _as_batch(u, N_U, "u")
    tension = spring_tension(xb, maccepa)
    terms = {
        "effort": ub**2 @ np.asarray(weights.effort),
        "tension": weights.tension * tension**2,
    }
    return {k: v[0] for k, v in terms.items()} if single else terms


def running_cost_derivatives(
    x: ArrayLike,
    u: ArrayLike,
    weights: CostWeights,
    maccepa: MaccepaParams,
    gauss_newton: bool = False,
) -> tuple[Array, Array, Array, Array, Array]:
    """``(h_x, h_u, h_xx, h_ux, h_uu)`` of ``h`` for a batch (SPEC §7).

    ``h_x = 2 R2 F F_x``, ``h_xx = 2 R2 (F_x F_xᵀ + F F_xx)`` (the second term dropped when
    ``gauss_newton``), ``h_u = 2 R1 u``, ``h_uu = 2 R1``, ``h_ux = 0``.
    """
    xb, _ = _as_batch(x, N_X, "x")
    ub, _ = _as_batch(u, N_U, "u")
    n = xb.shape[0]
    tension, grad, hess = spring_tension_derivatives(xb, maccepa)
    r2 = weights.tension
    h_x = 2 * r2 * tension[:, None] * grad
    h_xx = 2 * r2 * grad[:, :, None] * grad[:, None, :]
    if not gauss_newton:
        h_xx += 2 * r2 * tension[:, None, None] * hess
    r1 = np.asarray(weights.effort)
    h_u = 2 * r1 * ub
    h_uu = np.broadcast_to(np.diag(2 * r1), (n, N_U, N_U)).copy()
    h_ux = np.zeros((n, N_U, N_X))
    return h_x, h_u, h_xx, h_ux, h_uu


def target_vector(interval: float, height: float = 0.0) -> Array:
    """``y* = [d, h, 0, 0]``: grasp the bar at (d, h) with zero gripper velocity (SPEC §6)."""
    return np.array([interval, height, 0.0, 0.0])


def target_cost_terms(
    x: ArrayLike, y_target: ArrayLike, q_diag: tuple[float, ...], robot: RobotParams
) -> dict[str, Array]:
    """Named terms of ``(y − y*)ᵀ Q (y − y*)``: ``{"position": ..., "velocity": ...}``."""
    xb, single = _as_batch(x, N_X, "x")
    e = gripper_state(xb, robot) - np.asarray(y_target, dtype=np.float64)
    wq = np.asarray(q_diag, dtype=np.float64)
    terms = {"position": e[:, :2] ** 2 @ wq[:2], "velocity": e[:, 2:] ** 2 @ wq[2:]}
    return {k: v[0] for k, v in terms.items()} if single else terms


def target_cost_derivatives(
    x: ArrayLike, y_target: ArrayLike, q_diag: tuple[float, ...], robot: RobotParams
) -> tuple[Array, Array]:
    """Gradient and Gauss-Newton Hessian ``2 Yᵀ Q (y − y*)``, ``2 Yᵀ Q Y`` (Y = ∂y/∂x)."""
    xb, single = _as_batch(x, N_X, "x")
    e = gripper_state(xb, robot) - np.asarray(y_target, dtype=np.float64)
    jac = gripper_state_jacobian(xb, robot)
    wq = np.asarray(q_diag, dtype=np.float64)
    grad = 2 * np.einsum("nki,k,nk->ni", jac, wq, e)
    hess = 2 * np.einsum("nki,k,nkj->nij", jac, wq, jac)
    if single:
        return grad[0], hess[0]
    return grad, hess
