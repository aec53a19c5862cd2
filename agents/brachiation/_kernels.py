"""Compiled fast paths of the brachiator in the planner (private).

* :func:`closed_loop_rollout` composes the one feedback law
  (:func:`agents.control._kernels.feedback_law`) with the one compiled brachiator step
  (:func:`brachiation_env._kernels.step_into`), so a whole phase of the line search's batched
  closed-loop rollout runs in one call.
* :func:`rk4_step_jacobians` composes the compiled ``f, f_x, f_u``
  (:func:`brachiation_env._kernels.eval_state`) at the four RK4 stages with the one chain rule
  (:func:`agents.control._kernels.rk4_chain`), knot by knot without temporaries.
* :func:`running_cost_values` and :func:`target_cost_values`: the values of ``h`` and of the
  gripper-target cost φ/ψ for a batch in one call (the line search evaluates them on every
  trial rollout); the same formulas, in the same order, as
  :func:`brachiation_env.costs.running_cost_terms` and
  :func:`brachiation_env.costs.target_cost_terms` (tested against them).
* :func:`eval_state_loads`, :func:`eval_state_hist_loads` and :func:`loads_batch`: the
  feature model (f̃; τ; r_d F) of :mod:`agents.brachiation.features` for the fused kernels.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from agents.control._kernels import feedback_law, rk4_chain
from brachiation_env._kernels import eval_state, eval_state_hist, maccepa, maccepa_of, step_into
from brachiation_env.params import P_KAPPA, P_RD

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


@njit(**_JIT)
def running_cost_values(x, u, effort, w_tension, mp, out):  # pragma: no cover - compiled
    """``h = uᵀR1u + R2 F²`` per row (SPEC §7); ``mp`` = (κ, B, C, r_d) of the MACCEPA.

    F is the spring tension of :func:`brachiation_env._kernels.maccepa_of` (SPEC §3).
    """
    for i in range(x.shape[0]):
        tension = maccepa_of(x[i, 1], x[i, 4], x[i, 5], mp[0], mp[1], mp[2], mp[3])[2]
        out[i] = (u[i, 0] ** 2 * effort[0] + u[i, 1] ** 2 * effort[1]) + w_tension * tension**2


@njit(**_JIT, inline="always")
def _gripper_error(x, y_target, l1, l2, e):  # pragma: no cover - compiled
    """``e = y − y*`` of one state, ``y = [r(q); J(q) dq]`` the free gripper (SPEC §1).

    Returns ``(s1, c1, s12, c12, j00, j01, j10, j11)``: the sines and cosines of q1 and q1 + q2
    and the gripper Jacobian J(q), for the derivatives.
    """
    q1, q12 = x[0], x[0] + x[1]
    s1, c1, s12, c12 = np.sin(q1), np.cos(q1), np.sin(q12), np.cos(q12)
    j01 = l2 * c12
    j00 = l1 * c1 + j01
    j11 = l2 * s12
    j10 = l1 * s1 + j11
    e[0] = l1 * s1 + l2 * s12 - y_target[0]
    e[1] = -l1 * c1 - l2 * c12 - y_target[1]
    e[2] = j00 * x[2] + j01 * x[3] - y_target[2]
    e[3] = j10 * x[2] + j11 * x[3] - y_target[3]
    return s1, c1, s12, c12, j00, j01, j10, j11


@njit(**_JIT)
def target_cost_values(x, y_target, q, l1, l2, out):  # pragma: no cover - compiled
    """``(y − y*)ᵀ Q (y − y*)`` per row, ``y = [r(q); J(q) dq]`` the free gripper (SPEC §1, §7)."""
    e = np.empty(4)
    for i in range(x.shape[0]):
        _gripper_error(x[i], y_target, l1, l2, e)
        out[i] = (e[0] ** 2 * q[0] + e[1] ** 2 * q[1]) + (e[2] ** 2 * q[2] + e[3] ** 2 * q[3])


@njit(**_JIT)
def running_cost_derivatives_into(
    x, u, effort, w_tension, mp, gauss_newton, hx, hu, hxx, hux, huu
):  # pragma: no cover - compiled
    """``(h_x, h_u, h_xx, h_ux, h_uu)`` of ``h`` per row, written into the outputs.

    As :func:`brachiation_env.costs.running_cost_derivatives`: F depends on x only through
    φ = qm1 − q2 (rows 1, 4) and qm2 (row 5); ``h_xx = 2 R2 (F_x F_xᵀ + F F_xx)``, the second
    term dropped when ``gauss_newton``.
    """
    r2 = 2 * w_tension
    idx = (1, 4, 5)
    hx[:] = 0.0
    hxx[:] = 0.0
    hux[:] = 0.0
    huu[:] = 0.0
    g = np.zeros(3)
    for i in range(x.shape[0]):
        _, _, tension, _, dphi, d2phi = maccepa_of(
            x[i, 1], x[i, 4], x[i, 5], mp[0], mp[1], mp[2], mp[3]
        )
        g[0], g[1], g[2] = -dphi, dphi, mp[0] * mp[3]  # ∂F/∂(q2, qm1, qm2)
        for p in range(3):
            hx[i, idx[p]] = r2 * tension * g[p]
            for q in range(3):
                hxx[i, idx[p], idx[q]] = r2 * g[p] * g[q]
        if not gauss_newton:
            d2 = r2 * tension * d2phi
            hxx[i, 1, 1] += d2
            hxx[i, 4, 4] += d2
            hxx[i, 1, 4] -= d2
            hxx[i, 4, 1] -= d2
        for j in range(2):
            hu[i, j] = 2 * effort[j] * u[i, j]
            huu[i, j, j] = 2 * effort[j]


@njit(**_JIT)
def target_cost_derivatives_into(x, y_target, q, l1, l2, grad, hess):  # pragma: no cover
    """Gradient ``2 Yᵀ Q (y − y*)`` and Gauss-Newton Hessian ``2 Yᵀ Q Y`` per row (Y = ∂y/∂x).

    As :func:`brachiation_env.costs.target_cost_derivatives`; Y has nonzeros in the columns of
    (q1, q2, dq1, dq2) only (:func:`brachiation_env.dynamics.gripper_state_jacobian`).
    """
    grad[:] = 0.0
    hess[:] = 0.0
    e = np.empty(4)
    jy = np.zeros((4, 4))
    for i in range(x.shape[0]):
        s1, c1, s12, c12, j00, j01, j10, j11 = _gripper_error(x[i], y_target, l1, l2, e)
        dq1, w = x[i, 2], x[i, 2] + x[i, 3]
        jy[0, 0], jy[0, 1], jy[1, 0], jy[1, 1] = j00, j01, j10, j11
        jy[2, 2], jy[2, 3], jy[3, 2], jy[3, 3] = j00, j01, j10, j11
        jy[2, 0] = -l1 * s1 * dq1 - l2 * s12 * w
        jy[2, 1] = -l2 * s12 * w
        jy[3, 0] = l1 * c1 * dq1 + l2 * c12 * w
        jy[3, 1] = l2 * c12 * w
        for a in range(4):
            acc = 0.0
            for k in range(4):
                acc += jy[k, a] * q[k] * e[k]
            grad[i, a] = 2 * acc
            for b in range(4):
                acc = 0.0
                for k in range(4):
                    acc += jy[k, a] * q[k] * jy[k, b]
                hess[i, a, b] = 2 * acc


@njit(**_JIT, inline="always")
def _append_loads(x, p, fout, fx, jac, n):  # pragma: no cover - compiled
    """``fout[n] = τ``, ``fout[n + 1] = r_d F`` at x and, if ``jac``, their rows of ``fx``.

    ``∂τ/∂(q2, qm1, qm2) = (−K, K, ∂τ/∂qm2)``, ``∂F/∂(q2, qm1, qm2) = (−∂F/∂φ, ∂F/∂φ, κ r_d)``
    (SPEC §3; φ = qm1 − q2); no command enters, so ``fu``'s rows stay zero.
    """
    tau, stiff, tension, dtau_dqm2, df_dphi, _ = maccepa(x[1], x[4], x[5], p)
    rd = p[P_RD]
    fout[n] = tau
    fout[n + 1] = rd * tension
    if jac:
        fx[n, 1] = -stiff
        fx[n, 4] = stiff
        fx[n, 5] = dtau_dqm2
        fx[n + 1, 1] = -rd * df_dphi
        fx[n + 1, 4] = rd * df_dphi
        fx[n + 1, 5] = rd * p[P_KAPPA] * rd


@njit(**_JIT)
def eval_state_loads(x, u, p, fout, fx, fu, jac):  # pragma: no cover - compiled
    """:func:`brachiation_env._kernels.eval_state`, then the loads in ``fout[8:10]`` (and ``fx``)."""
    eval_state(x, u, p, fout[:8], fx[:8], fu[:8], jac)
    _append_loads(x, p, fout, fx, jac, 8)


@njit(**_JIT)
def eval_state_hist_loads(x, u, p, fout, fx, fu, jac):  # pragma: no cover - compiled
    """:func:`brachiation_env._kernels.eval_state_hist` (n = len(x)), then the loads at n, n + 1."""
    n = x.shape[0]
    eval_state_hist(x, u, p, fout[:n], fx[:n], fu[:n], jac)
    _append_loads(x, p, fout, fx, jac, n)


@njit(**_JIT)
def loads_batch(x, p, out, dout, jac):  # pragma: no cover - compiled
    """:func:`_append_loads` for a batch: ``out`` (N, 2), ``dout`` (N, 2, n) zero-initialised."""
    for i in range(x.shape[0]):
        _append_loads(x[i], p, out[i], dout[i], jac, 0)
