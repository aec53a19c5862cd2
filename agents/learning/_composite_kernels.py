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

(e.g. :func:`brachiation_env._kernels.step_into`), so this module knows no robot. A step
that leaves f̃(x, u) in ``scratch[0]`` (RK4's and Euler's first stage of one substep, as
``f_fn`` computes it) can say so (``f_in_scratch``): the rollout then takes the residual's
feature inputs from there instead of evaluating ``f_fn`` once more per knot. The kernels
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
#: residual's feature inputs f̃(x, u)[features]; :func:`no_f` when there are none. A feature
#: model longer than f̃ (features beyond row n − 1) writes its n_f rows: the kernels size
#: ``fout``, ``fx`` and ``fu`` by the largest feature index.
F_FN = types.FunctionType(types.void(_F1, _F1, _F1, _F1, _F2, _F2, _b1))


class FunctionAddress(types.WrapperAddressProtocol):
    """A compiled function passed to the kernels by its address, looked up once.

    numba accepts a dispatcher for a :data:`STEP_FN` / :data:`F_FN` argument, but looks up its
    compiled entry point on every call (~40 µs per call of a kernel here, three calls per
    rollout of the brachiator's three phases). This object implements numba's wrapper-address
    protocol with the address found once (numba's own lookup,
    ``numba.experimental.function_type._get_wrapper_address``); the dispatcher stays
    referenced, so its compiled code stays loaded. Pickling keeps only the dispatcher: an
    address means nothing in another process.

    Args:
        fn: The numba dispatcher.
        fn_type: Its type, :data:`STEP_FN` or :data:`F_FN`.
    """

    def __init__(self, fn: object, fn_type: types.FunctionType) -> None:
        self.fn, self.fn_type = fn, fn_type
        self._addr: int | None = None

    def __wrapper_address__(self) -> int:
        """The address of the compiled function's wrapper (numba's protocol)."""
        if self._addr is None:
            from numba.experimental.function_type import _get_wrapper_address

            self._addr = int(_get_wrapper_address(self.fn, self.fn_type.signature))
        return self._addr

    def signature(self) -> object:
        """The function's numba signature (numba's protocol)."""
        return self.fn_type.signature

    def __getstate__(self) -> dict[str, object]:
        return {"fn": self.fn, "fn_type": self.fn_type, "_addr": None}


@njit(types.void(_F1, _F1, _F1, _F1, _F2, _F2, _b1), cache=True, nogil=True)
def no_f(x, u, p, fout, fx, fu, jac):  # pragma: no cover - compiled
    """The :data:`F_FN` of a composite model without feature inputs (never called)."""


@njit(inline="always")
def _fill_z_from(x, u, f, features, zfull):  # pragma: no cover - compiled
    """``zfull = (x; u; f[features])`` with f̃(x, u) already in ``f``."""
    n, m = x.shape[0], u.shape[0]
    for j in range(n):
        zfull[j] = x[j]
    for j in range(m):
        zfull[n + j] = u[j]
    for j in range(features.shape[0]):
        zfull[n + m + j] = f[features[j]]


@njit(inline="always")
def _n_f(n, features):  # pragma: no cover - compiled
    """Rows of ``f_fn``'s output: n, or more when the features index a longer feature model."""
    nf = n
    for j in range(features.shape[0]):
        nf = max(nf, features[j] + 1)
    return nf


@njit(inline="always")
def _fill_z(x, u, f_fn, p, features, zfull, fbuf, fx, fu, jac):  # pragma: no cover - compiled
    """``zfull = (x; u; f̃(x, u)[features])``; f̃ (and its Jacobian if ``jac``) into the buffers."""
    if features.shape[0]:
        f_fn(x, u, p, fbuf, fx, fu, jac)
    _fill_z_from(x, u, fbuf, features, zfull)


#: The argument types of one LWPR model's prediction tables (``LWPR.kernel_state()``), then
#: the indices into z of its inputs, the state rows of its outputs and their coupled rows.
_MODEL = (_F1, _F1, _I1, _F3, _F3, _F3, _F4, _I2, _I2, _F3, _I1, _F3, _i8, _I1, _I1, _I1)


@njit(inline="always")
def _predict(
    zfull, norm_in, norm_out, tab_n, tab_c, tab_d, tab_lin, tab_D, tab_full, tab_order,
    tab_key, tab_same, tab_lt, kernel, inputs, cutoff, qmax, jacobian, y, J, zq, qs, act_t,
    act_w, act_dw, act_y, xt, g,
):  # fmt: skip  # pragma: no cover - compiled
    """One model's prediction (and Jacobian) at ``zfull[inputs]`` into ``y`` (and ``J``).

    The model arrives unpacked and every buffer at its size (``zq``, ``xt``, ``g``: the
    model's inputs; ``y``: its outputs; ``J``: (outputs, inputs), or (0, inputs) without the
    Jacobian): a tuple built, or an array sliced, per knot costs a reference-count increment
    and decrement per array, which once took a third of a rollout (docs/plant.md, "Costs").
    """
    for j in range(inputs.shape[0]):
        zq[j] = zfull[inputs[j]] / norm_in[j]
    _lp.predict_tab_point(
        zq, norm_in, norm_out, tab_n, tab_c, tab_d, tab_lin, tab_D, tab_full, tab_order,
        tab_key, tab_same, tab_lt, kernel, cutoff, qmax, jacobian, y, J, qs, act_t, act_w, act_dw,
        act_y, xt, g,
    )  # fmt: skip


@njit(inline="always")
def _correct(xn, y, rows, coupled, dt, cdt):  # pragma: no cover - compiled
    """One model's correction of the next state: ``Δt ŷ`` on its rows, ``cdt ŷ`` on the coupled.

    (Apart from :func:`_predict`: a call of more than 30 arguments compiles to one with
    ``*args``, which numba cannot inline.)
    """
    for o in range(rows.shape[0]):
        xn[rows[o]] += dt * y[o]
        if coupled[o] >= 0:
            xn[coupled[o]] += cdt * y[o]


@njit(inline="always")
def _buffers(inputs, rows, jacobian):  # pragma: no cover - compiled
    """One model's buffers of :func:`_predict`, each at the model's size.

    ``zq``, ``xt``, ``g``: its inputs; ``y``: its outputs; ``J``: (outputs, inputs), or
    (0, inputs) without the Jacobian.
    """
    ni, r = inputs.shape[0], rows.shape[0]
    J = np.empty((r if jacobian else 0, ni))
    return np.empty(ni), np.empty(ni), np.empty(ni), np.empty(r), J


@njit(inline="always")
def _workspace(model_a, model_b, cutoff):  # pragma: no cover - compiled
    """The activation buffers of :func:`_predict`, large enough for both models, and q_max.

    One q_max per model, of its own kernel (the models of a stack may use different kernels).
    """
    kmax = max(_lp._kmax(model_a[2]), _lp._kmax(model_b[2]), 1)
    return (
        _lc.q_limit(cutoff, model_a[12]), _lc.q_limit(cutoff, model_b[12]), np.empty(kmax),
        np.empty(kmax, np.int64), np.empty(kmax), np.empty(kmax), np.empty(kmax),
    )  # fmt: skip


@njit(
    types.void(
        STEP_FN, _F1, _i8, _F2, _F3, _F2, _F3, _F1, _F1, _f8, _b1,
        F_FN, _b1, _I1, _f8,
        types.Tuple(_MODEL), types.Tuple(_MODEL), _f8,
        _F3, _F3,
    ),
    cache=True,
    nogil=True,
)  # fmt: skip
def rollout_feedback(
    step_fn, p, substeps, x0, uff, xbar, gains, umin, umax, dt, rk4,
    f_fn, f_in_scratch, features, coupling,
    model_a, model_b, cutoff,
    X, U,
):  # fmt: skip  # pragma: no cover - compiled
    """Closed-loop rollout of a batch of feedback laws through the composite step.

    ``u_k = clip(uff_k + L_k (x_k − x̄_k))``, then ``x_{k+1} = F̃(x_k, u_k) + Δt P ŷ(z_k)``:
    output o of each model's ŷ is added (× Δt) to its state row ``rows[o]`` and, if
    ``coupled[o] >= 0``, (× coupling Δt²) to row ``coupled[o]``. Two models (``model_b`` with
    no outputs when there is one): each is ``LWPR.kernel_state()`` followed by its ``inputs``
    (into z = (x; u; f̃(x, u)[features]), ``f_fn`` is f̃ with the parameters ``p``, see
    :data:`F_FN`; with ``f_in_scratch`` the step's ``scratch[0]`` instead, module doc), ``rows``
    and ``coupled``.

    Shapes: ``x0`` (na, n), ``uff`` (N, na, m), ``xbar`` (N + 1, n), ``gains`` (N, m, n);
    writes ``X`` (N + 1, na, n) and ``U`` (N, na, m).
    """
    n_steps, na, m = uff.shape
    n = x0.shape[1]
    scratch = np.empty((5, n))
    dummy = np.empty((0, 0))
    zfull = np.empty(n + m + features.shape[0])
    fbuf = np.empty(_n_f(n, features))
    qmax_a, qmax_b, qs, act_t, act_w, act_dw, act_y = _workspace(model_a, model_b, cutoff)
    # the models unpacked once (module doc of _predict: no tuple or view per knot)
    (
        a_ni, a_no, a_tn, a_tc, a_td, a_tl, a_tD, a_tf, a_to,
        a_tk, a_ts, a_tt, a_k, a_in, a_rows, a_cp,
    ) = model_a  # fmt: skip
    (
        b_ni, b_no, b_tn, b_tc, b_td, b_tl, b_tD, b_tf, b_to,
        b_tk, b_ts, b_tt, b_k, b_in, b_rows, b_cp,
    ) = model_b  # fmt: skip
    ra, rb = a_rows.shape[0], b_rows.shape[0]
    zqa, xta, ga, ya, Ja = _buffers(a_in, a_rows, False)
    zqb, xtb, gb, yb, Jb = _buffers(b_in, b_rows, False)
    cdt = coupling * dt * dt
    for a in range(na):
        for j in range(n):
            X[0, a, j] = x0[a, j]
    for k in range(n_steps):
        for a in range(na):
            xk, uk, xn = X[k, a], U[k, a], X[k + 1, a]
            feedback_law(uff[k, a], gains[k], xk, xbar[k], umin, umax, uk)
            if f_in_scratch:  # the step's first stage is f̃(x, u): the features from there
                step_fn(xk, uk, p, dt, substeps, rk4, xn, scratch, dummy)
                _fill_z_from(xk, uk, scratch[0], features, zfull)
            else:
                _fill_z(xk, uk, f_fn, p, features, zfull, fbuf, dummy, dummy, False)
                step_fn(xk, uk, p, dt, substeps, rk4, xn, scratch, dummy)
            if ra:
                _predict(
                    zfull, a_ni, a_no, a_tn, a_tc, a_td, a_tl, a_tD, a_tf, a_to, a_tk,
                    a_ts, a_tt, a_k, a_in, cutoff, qmax_a, False, ya, Ja, zqa, qs, act_t, act_w,
                    act_dw, act_y, xta, ga,
                )  # fmt: skip
                _correct(xn, ya, a_rows, a_cp, dt, cdt)
            if rb:
                _predict(
                    zfull, b_ni, b_no, b_tn, b_tc, b_td, b_tl, b_tD, b_tf, b_to, b_tk,
                    b_ts, b_tt, b_k, b_in, cutoff, qmax_b, False, yb, Jb, zqb, qs, act_t, act_w,
                    act_dw, act_y, xtb, gb,
                )  # fmt: skip
                _correct(xn, yb, b_rows, b_cp, dt, cdt)


@njit(inline="always")
def _scatter(o0, ym, Jm, inputs, features, fx, fu, n, m, y, jz):  # pragma: no cover - compiled
    """A model's outputs into ``y[o0:]`` and its Jacobian into the columns of (x; u) of ``jz``.

    A feature input f̃_r enters through the chain rule ``J ∂f̃_r/∂(x; u)`` (``fx``, ``fu``).
    """
    for o in range(ym.shape[0]):
        y[o0 + o] = ym[o]
        for j in range(n + m):
            jz[o0 + o, j] = 0.0
        for j in range(inputs.shape[0]):
            c = inputs[j]
            if c < n + m:
                jz[o0 + o, c] += Jm[o, j]
            else:  # a feature f̃_r: d f̃_r / d(x; u)
                fr = features[c - n - m]
                for jj in range(n):
                    jz[o0 + o, jj] += Jm[o, j] * fx[fr, jj]
                for jj in range(m):
                    jz[o0 + o, n + jj] += Jm[o, j] * fu[fr, jj]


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
    qmax_a, qmax_b, qs, act_t, act_w, act_dw, act_y = _workspace(model_a, model_b, cutoff)
    zfull = np.empty(n + m + features.shape[0])
    nf = _n_f(n, features)
    fbuf = np.empty(nf)
    fx = np.zeros((nf, n))  # f_fn writes the same (structurally nonzero) entries every call
    fu = np.zeros((nf, m))
    # the models unpacked once, each with buffers of its size (see _predict)
    (
        a_ni, a_no, a_tn, a_tc, a_td, a_tl, a_tD, a_tf, a_to,
        a_tk, a_ts, a_tt, a_k, a_in, a_rows, _,
    ) = model_a  # fmt: skip
    (
        b_ni, b_no, b_tn, b_tc, b_td, b_tl, b_tD, b_tf, b_to,
        b_tk, b_ts, b_tt, b_k, b_in, b_rows, _,
    ) = model_b  # fmt: skip
    ra, rb = a_rows.shape[0], b_rows.shape[0]
    zqa, xta, ga, ya, Ja = _buffers(a_in, a_rows, True)
    zqb, xtb, gb, yb, Jb = _buffers(b_in, b_rows, True)
    y = np.empty(n_out)
    jz = np.zeros((n_out, n + m))
    # per state row r, the outputs o with Pm[r, o] or Q[r, o] nonzero (each output moves two
    # rows, its velocity and its coupled angle): the sums below skip the others, which adds
    # nothing to a sum from 0.0 of finite terms, so the numbers are the dense sums' bit for bit
    nzo = np.empty((n, n_out), np.int64)
    cnt = np.zeros(n, np.int64)
    for r in range(n):
        for o in range(n_out):
            if Pm[r, o] != 0.0 or Q[r, o] != 0.0:
                nzo[r, cnt[r]] = o
                cnt[r] += 1
    for i in range(N):
        _fill_z(x[i], u[i], f_fn, p, features, zfull, fbuf, fx, fu, True)
        if ra:
            _predict(
                zfull, a_ni, a_no, a_tn, a_tc, a_td, a_tl, a_tD, a_tf, a_to, a_tk, a_ts, a_tt, a_k, a_in,
                cutoff, qmax_a, True, ya, Ja, zqa, qs, act_t, act_w, act_dw, act_y, xta, ga,
            )  # fmt: skip
            _scatter(0, ya, Ja, a_in, features, fx, fu, n, m, y, jz)
        if rb:
            _predict(
                zfull, b_ni, b_no, b_tn, b_tc, b_td, b_tl, b_tD, b_tf, b_to, b_tk, b_ts, b_tt, b_k, b_in,
                cutoff, qmax_b, True, yb, Jb, zqb, qs, act_t, act_w, act_dw, act_y, xtb, gb,
            )  # fmt: skip
            _scatter(ra, yb, Jb, b_in, features, fx, fu, n, m, y, jz)
        for r in range(n):
            s = 0.0
            for a in range(cnt[r]):
                o = nzo[r, a]
                s += y[o] * Q[r, o]
            d_dt_out[i, r] = d_dt[i, r] + s
            for j in range(n + m):
                s = 0.0
                for a in range(cnt[r]):
                    o = nzo[r, a]
                    s += Pm[r, o] * jz[o, j]
                if j < n:
                    A_out[i, r, j] = A[i, r, j] + s
                else:
                    B_out[i, r, j - n] = B[i, r, j - n] + s
