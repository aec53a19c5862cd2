"""Compiled kernels of the step-residual composite model (private; the planner's fast path).

The composite step of :class:`agents.learning.composite.StepResidualDynamics` is

    x_{k+1} = F̃(x_k, u_k) + Δt · P ŷ(z_k),     z_k = (x_k; u_k)[inputs]

with F̃ the nominal model's discrete step and ŷ an LWPR prediction. These kernels fuse the
feedback law (:func:`agents.control._kernels.feedback_law`), the caller's compiled nominal step
and LWPR's per-point prediction (:func:`agents.learning._lwpr_kernels._predict_point`) into one
call per phase of the line search, so no Python runs per knot. The nominal step arrives as a
compiled function argument (numba first-class dispatcher) with the contract

    step_fn(x (n,), u (m,), p (packed params), dt, substeps, rk4, out (n,), scratch (5, n),
            dummy (0, 0))

(e.g. :func:`brachiation_env._kernels.step_into`), so this module knows no robot.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from agents.control._kernels import feedback_law

from . import _lwpr_kernels as _lk

_JIT = {"cache": True, "nogil": True}


@njit(**_JIT)
def _scratch(n_in, n_out, num_rfs):  # pragma: no cover - compiled
    kmax = _lk._kmax(num_rfs)
    return (
        np.empty(kmax, np.int64),
        np.empty(kmax),
        np.empty(kmax),
        np.empty(kmax),
        np.empty(n_in),
        np.empty(n_in),
        np.empty(n_in),
        np.empty(n_in),
    )


@njit(**_JIT)
def rollout_feedback(
    step_fn, p, substeps, x0, uff, xbar, gains, umin, umax, dt, rk4,
    inputs, rows, coupled, coupling,
    norm_in, norm_out, rf_mat, rf_vec, rf_scal, rf_int, num_rfs, kernel, cutoff,
    X, U,
):  # fmt: skip  # pragma: no cover - compiled
    """Closed-loop rollout of a batch of feedback laws through the composite step.

    ``u_k = clip(uff_k + L_k (x_k − x̄_k))``, then ``x_{k+1} = F̃(x_k, u_k) + Δt P ŷ(z_k)``:
    output o of ŷ is added (× Δt) to state row ``rows[o]`` and, if ``coupled[o] >= 0``,
    (× coupling Δt²) to row ``coupled[o]``.

    Shapes: ``x0`` (na, n), ``uff`` (N, na, m), ``xbar`` (N + 1, n), ``gains`` (N, m, n);
    ``inputs`` (n_in,) indexes z = (x; u); writes ``X`` (N + 1, na, n) and ``U`` (N, na, m).
    """
    n_steps, na, m = uff.shape
    n = x0.shape[1]
    n_in = inputs.shape[0]
    n_out = rows.shape[0]
    scratch = np.empty((5, n))
    dummy = np.empty((0, 0))
    zq = np.empty((1, n_in))
    y = np.empty((1, n_out))
    conf = np.empty((0, n_out))
    jac = np.empty((0, n_out, n_in))
    zfull = np.empty(n + m)
    act_k, act_w, act_dw, act_y, xs, xt, zz, g = _scratch(n_in, n_out, num_rfs)
    qmax = _lk.q_limit(cutoff, kernel)
    for a in range(na):
        for j in range(n):
            X[0, a, j] = x0[a, j]
    for k in range(n_steps):
        for a in range(na):
            feedback_law(uff[k, a], gains[k], X[k, a], xbar[k], umin, umax, U[k, a])
            for j in range(n):
                zfull[j] = X[k, a, j]
            for j in range(m):
                zfull[n + j] = U[k, a, j]
            for j in range(n_in):
                zq[0, j] = zfull[inputs[j]]
            step_fn(X[k, a], U[k, a], p, dt, substeps, rk4, X[k + 1, a], scratch, dummy)
            _lk._predict_point(
                0, zq, norm_in, norm_out, rf_mat, rf_vec, rf_scal, rf_int, num_rfs, kernel,
                cutoff, 0, y, conf, jac, act_k, act_w, act_dw, act_y, xs, xt, zz, g, qmax,
            )  # fmt: skip
            for o in range(n_out):
                X[k + 1, a, rows[o]] += dt * y[0, o]
                if coupled[o] >= 0:
                    X[k + 1, a, coupled[o]] += coupling * dt * dt * y[0, o]
