"""Compiled fast paths of the brachiator in the planner (private).

* :func:`closed_loop_rollout` composes the one feedback law
  (:func:`agents.control._kernels.feedback_law`) with the one compiled brachiator step
  (:func:`brachiation_env._kernels.step_into`), so a whole phase of the line search's batched
  closed-loop rollout runs in one call.
* :func:`rk4_step_jacobians` composes the compiled ``f, f_x, f_u``
  (:func:`brachiation_env._kernels.eval_state`) at the four RK4 stages with the one chain rule
  (:func:`agents.control._kernels.rk4_chain`), knot by knot without temporaries.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from agents.control._kernels import feedback_law, rk4_chain
from brachiation_env._kernels import eval_state, step_into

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


@njit(**_JIT)
def rk4_step_jacobians(x, u, p, h, d_dt, A, B):  # pragma: no cover - compiled
    """``(∂x_{k+1}/∂Δt, A, B)`` of one RK4 step for every knot (``x`` (N, n), ``u`` (N, m)).

    Equal to :func:`agents.control.discretisation.discrete_jacobians` on the brachiator
    (the same stage evaluations and chain rule; tested bit for bit).
    """
    N, n = x.shape
    m = u.shape[1]
    k = np.empty((4, n))
    a = np.empty((4, n, n))
    b = np.empty((4, n, m))
    xs = np.empty(n)
    work = np.empty((4, max(n, 2), n + m))
    for q in range(N):
        a[:] = 0.0
        b[:] = 0.0
        eval_state(x[q], u[q], p, k[0], a[0], b[0], True)
        for i in range(n):
            xs[i] = x[q, i] + 0.5 * h * k[0, i]
        eval_state(xs, u[q], p, k[1], a[1], b[1], True)
        for i in range(n):
            xs[i] = x[q, i] + 0.5 * h * k[1, i]
        eval_state(xs, u[q], p, k[2], a[2], b[2], True)
        for i in range(n):
            xs[i] = x[q, i] + h * k[2, i]
        eval_state(xs, u[q], p, k[3], a[3], b[3], True)
        rk4_chain(
            h, k[0], a[0], b[0], k[1], a[1], b[1], k[2], a[2], b[2], k[3], a[3], b[3],
            d_dt[q], A[q], B[q], work,
        )  # fmt: skip
