"""Compiled closed-loop rollout of the brachiator (private; the planner's fast path).

Composes the one feedback law (:func:`agents.control._kernels.feedback_law`) with the one
compiled brachiator step (:func:`brachiation_env._kernels.step_into`), so a whole phase of the
line search's batched closed-loop rollout runs in one call.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from agents.control._kernels import feedback_law
from brachiation_env._kernels import step_into

_JIT = {"cache": True, "nogil": True}


@njit(**_JIT)
def closed_loop_rollout(
    x0, uff, xbar, gains, umin, umax, p, dt, rk4, X, U
):  # pragma: no cover - compiled
    """Roll a batch of feedback laws ``u_k = clip(uff_k + L_k (x_k − x̄_k))`` through the plant.

    Shapes: ``x0`` (na, n), ``uff`` (N, na, m), ``xbar`` (N + 1, n), ``gains`` (N, m, n);
    writes ``X`` (N + 1, na, n) and ``U`` (N, na, m). One RK4 (or Euler) step per knot.
    """
    n_steps, na, _ = uff.shape
    n = x0.shape[1]
    scratch = np.empty((5, n))
    dummy = np.empty((0, 0))
    for a in range(na):
        for j in range(n):
            X[0, a, j] = x0[a, j]
    for k in range(n_steps):
        for a in range(na):
            feedback_law(uff[k, a], gains[k], X[k, a], xbar[k], umin, umax, U[k, a])
            step_into(X[k, a], U[k, a], p, dt, 1, rk4, X[k + 1, a], scratch, dummy)
