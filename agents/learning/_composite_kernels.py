"""Compiled kernels of the step-residual composite model (private; the planner's fast path).

The composite step of :class:`agents.learning.composite.StepResidualDynamics` is

    x_{k+1} = F̃(x_k, u_k) + Δt · P ŷ(z_k),     z_k = (x_k; u_k)[inputs]

with F̃ the nominal model's discrete step and ŷ an LWPR prediction. These kernels fuse the
feedback law (:func:`agents.control._kernels.feedback_law`), the caller's compiled nominal step
and LWPR's per-point prediction from its prediction tables
(:func:`agents.learning._lwpr_predict.predict_tab_point`) into one call per phase of the line
search, so no Python runs per knot. The nominal step arrives as a first-class function
(:data:`STEP_FN`, a numba dispatcher converted to a function pointer) with the contract

    step_fn(x (n,), u (m,), p (packed params), dt, substeps, rk4, out (n,), scratch (5, n),
            dummy (0, 0))

(e.g. :func:`brachiation_env._kernels.step_into`), so this module knows no robot. The kernels
have explicit signatures: every array argument is C-contiguous, writeable float64 (int64 for
index arrays), as :class:`agents.learning.composite.StepResidualDynamics` passes them.

numba's on-disk cache does not notice changes to the kernels called from other modules: after
editing :mod:`agents.learning._lwpr_predict` or :mod:`agents.learning._lwpr_common`, delete
``agents/learning/__pycache__/_composite_kernels.*`` so the fused kernel is rebuilt.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types

from agents.control._kernels import feedback_law

from . import _lwpr_common as _lc
from . import _lwpr_predict as _lp

_f8, _i8, _b1 = types.float64, types.int64, types.boolean
_F1, _F2, _F3, _F4 = (types.Array(_f8, d, "C") for d in (1, 2, 3, 4))
_I1, _I2 = (types.Array(_i8, d, "C") for d in (1, 2))

#: The nominal step's type: ``step_fn(x, u, p, dt, substeps, rk4, out, scratch, dummy)``. The
#: kernels take it as a first-class function of this type (a function pointer), not as a
#: dispatcher: a dispatcher argument makes numba's on-disk cache key unpicklable across
#: processes (every process recompiled, and the cache index could fail to save).
STEP_FN = types.FunctionType(types.void(_F1, _F1, _F1, _f8, _i8, _b1, _F1, _F2, _F2))

#: The nominal continuous model's type: ``f_fn(x, u, p, fout, fx, fu, jac)`` writes f̃(x, u)
#: into ``fout`` and, if ``jac``, its nonzero Jacobian entries into the zero-initialised ``fx``
#: (n, n) and ``fu`` (n, m) (e.g. :func:`brachiation_env._kernels.eval_state`). Used for the
#: residual's feature inputs f̃(x, u)[features]; :func:`no_f` when there are none.
F_FN = types.FunctionType(types.void(_F1, _F1, _F1, _F1, _F2, _F2, _b1))


@njit(types.void(_F1, _F1, _F1, _F1, _F2, _F2, _b1), cache=True, nogil=True)
def no_f(x, u, p, fout, fx, fu, jac):  # pragma: no cover - compiled
    """The :data:`F_FN` of a composite model without feature inputs (never called)."""


@njit(inline="always")
def _fill_z(x, u, f_fn, p, features, zfull, fbuf, fx, fu, jac):  # pragma: no cover - compiled
    """``zfull = (x; u; f̃(x, u)[features])``; f̃ (and its Jacobian if ``jac``) into the buffers."""
    n, m = x.shape[0], u.shape[0]
    for j in range(n):
        zfull[j] = x[j]
    for j in range(m):
        zfull[n + j] = u[j]
    if features.shape[0]:
        f_fn(x, u, p, fbuf, fx, fu, jac)
        for j in range(features.shape[0]):
            zfull[n + m + j] = fbuf[features[j]]


#: The argument types of one LWPR model's prediction tables (``LWPR.kernel_state()``), then
#: the indices into z of its inputs, the state rows of its outputs and their coupled rows.
_MODEL = (_F1, _F1, _I1, _F3, _F3, _F3, _F4, _I2, _I2, _F3, _i8, _I1, _I1, _I1)


@njit(inline="always")
def _predict(zfull, model, jacobian, y, J, zq, ws):  # pragma: no cover - compiled
    """One model's prediction (and Jacobian) at ``zfull[inputs]`` into ``y`` (and ``J``)."""
    norm_in, norm_out, tab_n, tab_c, tab_d, tab_lin, tab_D, tab_full, tab_order, tab_key = model[
        :10
    ]
    kernel, inputs, r = model[10], model[11], model[12].shape[0]
    cutoff, qmax, qs, act_t, act_w, act_dw, act_y, xt, g = ws
    ni = inputs.shape[0]
    for j in range(ni):
        zq[j] = zfull[inputs[j]] / norm_in[j]
    _lp.predict_tab_point(
        zq[:ni], norm_in, norm_out, tab_n, tab_c, tab_d, tab_lin, tab_D, tab_full, tab_order,
        tab_key, kernel, cutoff, qmax, jacobian, y[:r], J[: r if jacobian else 0, :ni], qs,
        act_t, act_w, act_dw, act_y, xt[:ni], g[:ni],
    )  # fmt: skip


@njit(inline="always")
def _workspace(model_a, model_b, cutoff):  # pragma: no cover - compiled
    """Buffers of :func:`_predict` large enough for both models."""
    kmax = max(_lp._kmax(model_a[2]), _lp._kmax(model_b[2]), 1)
    n_in = max(model_a[11].shape[0], model_b[11].shape[0], 1)
    kernel = model_a[10]
    return (
        cutoff, _lc.q_limit(cutoff, kernel), np.empty(kmax), np.empty(kmax, np.int64),
        np.empty(kmax), np.empty(kmax), np.empty(kmax), np.empty(n_in), np.empty(n_in),
    )  # fmt: skip


@njit(
    types.void(
        STEP_FN, _F1, _i8, _F2, _F3, _F2, _F3, _F1, _F1, _f8, _b1,
        F_FN, _I1, _f8,
        types.Tuple(_MODEL), types.Tuple(_MODEL), _f8,
        _F3, _F3,
    ),
    cache=True,
    nogil=True,
)  # fmt: skip
def rollout_feedback(
    step_fn, p, substeps, x0, uff, xbar, gains, umin, umax, dt, rk4,
    f_fn, features, coupling,
    model_a, model_b, cutoff,
    X, U,
):  # fmt: skip  # pragma: no cover - compiled
    """Closed-loop rollout of a batch of feedback laws through the composite step.

    ``u_k = clip(uff_k + L_k (x_k − x̄_k))``, then ``x_{k+1} = F̃(x_k, u_k) + Δt P ŷ(z_k)``:
    output o of each model's ŷ is added (× Δt) to its state row ``rows[o]`` and, if
    ``coupled[o] >= 0``, (× coupling Δt²) to row ``coupled[o]``. Two models (``model_b`` with
    no outputs when there is one): each is ``LWPR.kernel_state()`` followed by its ``inputs``
    (into z = (x; u; f̃(x, u)[features]), ``f_fn`` is f̃ with the parameters ``p``, see
    :data:`F_FN`), ``rows`` and ``coupled``.

    Shapes: ``x0`` (na, n), ``uff`` (N, na, m), ``xbar`` (N + 1, n), ``gains`` (N, m, n);
    writes ``X`` (N + 1, na, n) and ``U`` (N, na, m).
    """
    n_steps, na, m = uff.shape
    n = x0.shape[1]
    scratch = np.empty((5, n))
    dummy = np.empty((0, 0))
    zfull = np.empty(n + m + features.shape[0])
    fbuf = np.empty(n)
    ws = _workspace(model_a, model_b, cutoff)
    zq = np.empty(ws[7].shape[0])
    y = np.empty(max(model_a[12].shape[0], model_b[12].shape[0], 1))
    jac = np.empty((0, zq.shape[0]))
    for a in range(na):
        for j in range(n):
            X[0, a, j] = x0[a, j]
    for k in range(n_steps):
        for a in range(na):
            feedback_law(uff[k, a], gains[k], X[k, a], xbar[k], umin, umax, U[k, a])
            _fill_z(X[k, a], U[k, a], f_fn, p, features, zfull, fbuf, dummy, dummy, False)
            step_fn(X[k, a], U[k, a], p, dt, substeps, rk4, X[k + 1, a], scratch, dummy)
            for model in (model_a, model_b):
                rows, coupled = model[12], model[13]
                if rows.shape[0] == 0:
                    continue
                _predict(zfull, model, False, y, jac, zq, ws)
                for o in range(rows.shape[0]):
                    X[k + 1, a, rows[o]] += dt * y[o]
                    if coupled[o] >= 0:
                        X[k + 1, a, coupled[o]] += coupling * dt * dt * y[o]


@njit(
    types.void(
        _F2, _F2, _F2, _F2,
        F_FN, _F1, _I1,
        types.Tuple(_MODEL), types.Tuple(_MODEL), _f8,
        _F2, _F3, _F3, _F2, _F3, _F3,
    ),
    cache=True,
    nogil=True,
)  # fmt: skip
def residual_jacobians(
    x, u, Pm, Q,
    f_fn, p, features,
    model_a, model_b, cutoff,
    d_dt, A, B, d_dt_out, A_out, B_out,
):  # fmt: skip  # pragma: no cover - compiled
    """The residual's part of the composite step's Jacobians (eqs. 12, 14-15), every knot.

    With each model's prediction ŷ and Jacobian J = ∂ŷ/∂z at z[inputs] (scattered into the
    columns jz of (x; u), a feature input f̃_i through the chain rule ``J ∂f̃_i/∂(x; u)`` with
    ``f_fn``, ``p``, ``features``; models as :func:`rollout_feedback`, their outputs stacked
    in order, a then b): ``A_out = A + Pm jz[:, :n]``, ``B_out = B + Pm jz[:, n:]``,
    ``d_dt_out = d_dt + Q ŷ`` (``Pm`` = P(Δt), ``Q`` = P1 + 2Δt P2, both (n, r) over the
    stacked outputs), each entry summed over the outputs in order from 0.0, as the einsum /
    matmul it replaces.

    Shapes: ``x`` (N, n), ``u`` (N, m), ``A``/``A_out`` (N, n, n), ``B``/``B_out`` (N, n, m),
    ``d_dt``/``d_dt_out`` (N, n).
    """
    N, n = x.shape
    m = u.shape[1]
    n_out = Pm.shape[1]
    ws = _workspace(model_a, model_b, cutoff)
    zq = np.empty(ws[7].shape[0])
    zfull = np.empty(n + m + features.shape[0])
    fbuf = np.empty(n)
    fx = np.zeros((n, n))  # f_fn writes the same (structurally nonzero) entries every call
    fu = np.zeros((n, m))
    r_max = max(model_a[12].shape[0], model_b[12].shape[0], 1)
    yb = np.empty(r_max)
    Jb = np.empty((r_max, zq.shape[0]))
    y = np.empty(n_out)
    jz = np.zeros((n_out, n + m))
    for i in range(N):
        _fill_z(x[i], u[i], f_fn, p, features, zfull, fbuf, fx, fu, True)
        o0 = 0
        for model in (model_a, model_b):
            inputs, r = model[11], model[12].shape[0]
            if r == 0:
                continue
            _predict(zfull, model, True, yb, Jb, zq, ws)
            for o in range(r):
                y[o0 + o] = yb[o]
                for j in range(n + m):
                    jz[o0 + o, j] = 0.0
                for j in range(inputs.shape[0]):
                    c = inputs[j]
                    if c < n + m:
                        jz[o0 + o, c] += Jb[o, j]
                    else:  # a feature f̃_r: d f̃_r / d(x; u)
                        fr = features[c - n - m]
                        for jj in range(n):
                            jz[o0 + o, jj] += Jb[o, j] * fx[fr, jj]
                        for jj in range(m):
                            jz[o0 + o, n + jj] += Jb[o, j] * fu[fr, jj]
            o0 += r
        for r in range(n):
            s = 0.0
            for o in range(n_out):
                s += y[o] * Q[r, o]
            d_dt_out[i, r] = d_dt[i, r] + s
            for j in range(n + m):
                s = 0.0
                for o in range(n_out):
                    s += Pm[r, o] * jz[o, j]
                if j < n:
                    A_out[i, r, j] = A[i, r, j] + s
                else:
                    B_out[i, r, j - n] = B[i, r, j - n] + s
