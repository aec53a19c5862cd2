"""Compiled kernels of the iLQR solver (private): box-QP, backward pass, feedback law, steps.

Plain-array numba functions, called only through the public wrappers in
:mod:`agents.control.boxqp`, :mod:`agents.control.ilqr` and :mod:`agents.control.feedback`.
:func:`feedback_law` is the one implementation of the paper's feedback law
``u = clip(ū + L (x − x̄))`` (Algorithm 1, output; eq. 18 with ``l`` folded into ``ū``);
every rollout, the executor and robot-specific compiled rollouts call it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_JIT = {"cache": True, "nogil": True}


@njit(**_JIT)
def _chol_into(H, idx, nf, C):  # pragma: no cover - compiled
    """Lower Cholesky factor of H[idx[:nf]][:, idx[:nf]] into ``C[:nf, :nf]``.

    Writes the lower triangle only (the upper one is not touched); False if the block is not
    positive definite.
    """
    for j in range(nf):
        s = H[idx[j], idx[j]]
        for k in range(j):
            s -= C[j, k] * C[j, k]
        if not (s > 0.0) or not np.isfinite(s):
            return False
        d = math.sqrt(s)
        C[j, j] = d
        for i in range(j + 1, nf):
            t = H[idx[i], idx[j]]
            for k in range(j):
                t -= C[i, k] * C[j, k]
            C[i, j] = t / d
    return True


@njit(**_JIT)
def _chol_solve_into(C, b, y, n):  # pragma: no cover - compiled
    """Solve (C Cᵀ) y = b on the first ``n`` entries of ``b`` and ``y`` (no allocation)."""
    for i in range(n):
        t = b[i]
        for k in range(i):
            t -= C[i, k] * y[k]
        y[i] = t / C[i, i]
    for i in range(n - 1, -1, -1):
        t = y[i]
        for k in range(i + 1, n):
            t -= C[k, i] * y[k]
        y[i] = t / C[i, i]


@njit(**_JIT)
def _qp_value(H, g, x):  # pragma: no cover - compiled
    n = g.shape[0]
    v = 0.0
    for i in range(n):
        t = 0.0
        for j in range(n):
            t += H[i, j] * x[j]
        v += x[i] * (g[i] + 0.5 * t)
    return v


@njit(**_JIT)
def box_qp_kernel(
    H, g, lower, upper, x0, max_iter, min_grad, min_rel_improve, step_dec, min_step, armijo
):  # pragma: no cover - compiled
    """Projected-Newton box QP, min ½xᵀHx + gᵀx s.t. lower ≤ x ≤ upper (Tassa's boxQP.m).

    Returns (x, result, free, C, idx, nf, n_iter); C is the Cholesky factor of the free block
    H[idx[:nf], idx[:nf]] of the last factorisation.
    """
    n = g.shape[0]
    x, free, clamped, idx, C, work = _qp_workspace(n)
    result, nf, n_iter = box_qp_into(
        H, g, lower, upper, x0, max_iter, min_grad, min_rel_improve, step_dec, min_step,
        armijo, x, free, clamped, idx, C, work,
    )  # fmt: skip
    factor = np.zeros((nf, nf))
    for i in range(nf):
        for j in range(i + 1):
            factor[i, j] = C[i, j]
    return x, result, free, factor, idx, nf, n_iter


@njit(**_JIT)
def _qp_workspace(n):  # pragma: no cover - compiled
    """Buffers of :func:`box_qp_into` for an n-dimensional QP: x, free, clamped, idx, C, work."""
    return (
        np.empty(n), np.empty(n, dtype=np.bool_), np.empty(n, dtype=np.bool_),
        np.empty(n, dtype=np.int64), np.empty((n, n)), np.empty((5, n)),
    )  # fmt: skip


@njit(**_JIT)
def box_qp_into(
    H,
    g,
    lower,
    upper,
    x0,
    max_iter,
    min_grad,
    min_rel_improve,
    step_dec,
    min_step,
    armijo,
    x,
    free,
    clamped,
    idx,
    C,
    work,
):  # pragma: no cover - compiled
    """:func:`box_qp_kernel` into caller buffers (no allocation); returns (result, nf, n_iter).

    Writes x, the free and clamped sets, ``idx[:nf]`` and the Cholesky factor of the free
    block in ``C[:nf, :nf]`` (lower triangle); ``work`` is a (5, n) scratch array.
    """
    n = g.shape[0]
    grad, search, xc, b, y = work[0], work[1], work[2], work[3], work[4]
    for i in range(n):
        xi = min(max(x0[i], lower[i]), upper[i])
        if not np.isfinite(xi):
            xi = min(max(0.0, lower[i]), upper[i])
        x[i] = xi
    for i in range(n):
        free[i] = True
        clamped[i] = False
        idx[i] = i
    nf = n
    # no finite bound: plain Newton step
    unbounded = True
    for i in range(n):
        if np.isfinite(lower[i]) or np.isfinite(upper[i]):
            unbounded = False
    if unbounded:
        if not _chol_into(H, idx, n, C):
            return -1, nf, 0
        _chol_solve_into(C, g, y, n)
        for i in range(n):
            x[i] = -y[i]
        return 3, nf, 0

    result = 0
    value = _qp_value(H, g, x)
    oldvalue = 0.0
    n_iter = 0
    finished = False
    for it in range(1, max_iter + 1):
        n_iter = it
        if result != 0:
            finished = True
            break
        # relative improvement
        if it > 1 and (oldvalue - value) < min_rel_improve * abs(oldvalue):
            result = 4
            finished = True
            break
        oldvalue = value
        for i in range(n):
            t = g[i]
            for j in range(n):
                t += H[i, j] * x[j]
            grad[i] = t
        # clamped dimensions: at a bound with the gradient pointing outwards
        changed = False
        n_clamped = 0
        for i in range(n):
            c = (x[i] == lower[i] and grad[i] > 0.0) or (x[i] == upper[i] and grad[i] < 0.0)
            if c != clamped[i]:
                changed = True
            clamped[i] = c
            free[i] = not c
            if c:
                n_clamped += 1
        if n_clamped == n:
            result = 6
            finished = True
            break
        if it == 1 or changed:
            nf = 0
            for i in range(n):
                if free[i]:
                    idx[nf] = i
                    nf += 1
            ok = _chol_into(H, idx, nf, C)
            if not ok:
                result = -1
                finished = True
                break
        gn = 0.0
        for i in range(n):
            if free[i]:
                gn += grad[i] * grad[i]
        if math.sqrt(gn) < min_grad:
            result = 5
            finished = True
            break
        # Newton step on the free dimensions, clamped ones fixed
        for a in range(nf):
            i = idx[a]
            t = g[i]
            for j in range(n):
                if clamped[j]:
                    t += H[i, j] * x[j]
            b[a] = t
        _chol_solve_into(C, b, y, nf)
        for i in range(n):
            search[i] = 0.0
        for a in range(nf):
            i = idx[a]
            search[i] = -y[a] - x[i]
        sdotg = 0.0
        for i in range(n):
            sdotg += search[i] * grad[i]
        if sdotg >= 0.0:  # should not happen
            finished = True
            break
        # Armijo line search on the projected path
        step = 1.0
        for i in range(n):
            xc[i] = min(max(x[i] + step * search[i], lower[i]), upper[i])
        vc = _qp_value(H, g, xc)
        while (vc - oldvalue) / (step * sdotg) < armijo:
            step *= step_dec
            for i in range(n):
                xc[i] = min(max(x[i] + step * search[i], lower[i]), upper[i])
            vc = _qp_value(H, g, xc)
            if step < min_step:
                result = 2
                break
        for i in range(n):
            x[i] = xc[i]
        value = vc
    if not finished and result == 0:
        result = 1
    return result, nf, n_iter


@njit(inline="always")
def _row_times(V, a, A, out):  # pragma: no cover - compiled
    """``out[a, b] = Σ_c V[a, c] A[c, b]`` for every column b.

    Four columns at a time in four independent sums (each still over c in order from 0.0, as
    one dot product per entry): one sum per entry waits on its own previous addition.
    """
    n, nb = A.shape
    b = 0
    while b + 4 <= nb:
        t0 = t1 = t2 = t3 = 0.0
        for c in range(n):
            v = V[a, c]
            t0 += v * A[c, b]
            t1 += v * A[c, b + 1]
            t2 += v * A[c, b + 2]
            t3 += v * A[c, b + 3]
        out[a, b], out[a, b + 1], out[a, b + 2], out[a, b + 3] = t0, t1, t2, t3
        b += 4
    while b < nb:
        t = 0.0
        for c in range(n):
            t += V[a, c] * A[c, b]
        out[a, b] = t
        b += 1


@njit(inline="always")
def _col_times(A, a, VA, h, k, out, b0, mirror):  # pragma: no cover - compiled
    """``out[a, b] = h[k, a, b] + Σ_c A[c, a] VA[c, b]`` for b >= b0 (and ``out[b, a]`` if mirror).

    Four columns at a time, each sum over c in order from h (see :func:`_row_times`).
    """
    n, nb = VA.shape
    b = b0
    while b + 4 <= nb:
        t0, t1, t2, t3 = h[k, a, b], h[k, a, b + 1], h[k, a, b + 2], h[k, a, b + 3]
        for c in range(n):
            v = A[c, a]
            t0 += v * VA[c, b]
            t1 += v * VA[c, b + 1]
            t2 += v * VA[c, b + 2]
            t3 += v * VA[c, b + 3]
        out[a, b], out[a, b + 1], out[a, b + 2], out[a, b + 3] = t0, t1, t2, t3
        if mirror:
            out[b, a], out[b + 1, a], out[b + 2, a], out[b + 3, a] = t0, t1, t2, t3
        b += 4
    while b < nb:
        t = h[k, a, b]
        for c in range(n):
            t += A[c, a] * VA[c, b]
        out[a, b] = t
        if mirror:
            out[b, a] = t
        b += 1


@njit(**_JIT)
def backward_kernel(
    A,
    B,
    hx,
    hu,
    hxx,
    hux,
    huu,
    starts,
    G,
    psix,
    psixx,
    phix,
    phixx,
    u,
    umin,
    umax,
    lam,
    reg_type,
    l_warm,
    qp_max_iter,
    qp_min_grad,
    qp_min_rel,
    qp_step_dec,
    qp_min_step,
    qp_armijo,
):  # pragma: no cover - compiled
    """Backward pass over all phases; returns (l, L, dV, diverged_at, Vx0, Vxx0)."""
    M, n, m = B.shape
    P = starts.shape[0] - 1
    l = np.zeros((M, m))  # noqa: E741 (paper's l)
    L = np.zeros((M, m, n))
    dV = np.zeros(2)
    Vx = phix.copy()  # terminal cost: s_N = φ_x, S_N = φ_xx
    Vxx = phixx.copy()
    Vx2 = np.empty(n)
    Vxx2 = np.empty((n, n))
    Qx = np.empty(n)
    Qu = np.empty(m)
    Qxx = np.empty((n, n))
    Quu = np.empty((m, m))
    QuuF = np.empty((m, m))
    Qux = np.empty((m, n))
    Quxr = np.empty((m, n))
    VA = np.empty((n, n))
    VB = np.empty((n, m))
    VG = np.empty((n, n))
    lo = np.empty(m)
    hi = np.empty(m)
    K = np.empty((m, n))
    rhs = np.empty(m)
    ysol = np.empty(m)
    lk, free, clamped, idx, C, qp_work = _qp_workspace(m)
    for j in range(P - 1, -1, -1):
        if j < P - 1:
            # switch j+1 between phase j and j+1:
            # S⁻ = ΓᵀS⁺Γ + ψ_xx, s⁻ = Γᵀs⁺ + ψ_x (from eqs. 11, 16, 17)
            Gj = G[j]
            for a in range(n):
                t = psix[j, a]
                for b in range(n):
                    t += Gj[b, a] * Vx[b]
                Vx2[a] = t
            for a in range(n):
                for b in range(n):
                    t = 0.0
                    for c in range(n):
                        t += Vxx[a, c] * Gj[c, b]
                    VG[a, b] = t
            for a in range(n):
                for b in range(n):
                    t = psixx[j, a, b]
                    for c in range(n):
                        t += Gj[c, a] * VG[c, b]
                    Vxx2[a, b] = t
            for a in range(n):
                Vx[a] = Vx2[a]
                for b in range(n):
                    Vxx[a, b] = 0.5 * (Vxx2[a, b] + Vxx2[b, a])
        for k in range(starts[j + 1] - 1, starts[j] - 1, -1):
            Ak = A[k]
            Bk = B[k]
            # Q-function (eqs. 16, 19): Q_x = h_x Δt + Aᵀs', Q_u = h_u Δt + Bᵀs', ...
            for a in range(n):
                t = hx[k, a]
                for b in range(n):
                    t += Ak[b, a] * Vx[b]
                Qx[a] = t
            for a in range(m):
                t = hu[k, a]
                for b in range(n):
                    t += Bk[b, a] * Vx[b]
                Qu[a] = t
            # V_xx A, V_xx B; Q_xx = h_xx + Aᵀ(V_xx A), Q_uu, Q_ux = h_ux + Bᵀ(V_xx A)
            for a in range(n):
                _row_times(Vxx, a, Ak, VA)
                for b in range(m):
                    t = 0.0
                    for c in range(n):
                        t += Vxx[a, c] * Bk[c, b]
                    VB[a, b] = t
            for a in range(n):
                _col_times(Ak, a, VA, hxx, k, Qxx, a, True)
            for a in range(m):
                for b in range(m):
                    t = huu[k, a, b]
                    for c in range(n):
                        t += Bk[c, a] * VB[c, b]
                    Quu[a, b] = t
                _col_times(Bk, a, VA, hux, k, Qux, 0, False)
            # Levenberg–Marquardt regularisation
            for a in range(m):
                for b in range(m):
                    QuuF[a, b] = 0.5 * (Quu[a, b] + Quu[b, a])
                for b in range(n):
                    Quxr[a, b] = Qux[a, b]
            if reg_type == 1:
                for a in range(m):
                    QuuF[a, a] += lam
            else:
                for a in range(m):
                    for b in range(m):
                        t = 0.0
                        for c in range(n):
                            t += Bk[c, a] * Bk[c, b]
                        QuuF[a, b] += lam * t
                    for b in range(n):
                        t = 0.0
                        for c in range(n):
                            t += Bk[c, a] * Ak[c, b]
                        Quxr[a, b] += lam * t
            # box QP on δu: u_min − ū ≤ δu ≤ u_max − ū
            for a in range(m):
                lo[a] = umin[a] - u[k, a]
                hi[a] = umax[a] - u[k, a]
            res, nf, _ = box_qp_into(
                QuuF, Qu, lo, hi, l_warm[k], qp_max_iter, qp_min_grad, qp_min_rel,
                qp_step_dec, qp_min_step, qp_armijo, lk, free, clamped, idx, C, qp_work,
            )  # fmt: skip
            if res < 1:
                return l, L, dV, k, Vx, Vxx
            # feedback gains on the free dimensions only (eq. 18)
            for a in range(m):
                l[k, a] = lk[a]
                for b in range(n):
                    K[a, b] = 0.0
            if res != 6 and nf > 0:
                for b in range(n):
                    for a in range(nf):
                        rhs[a] = -Quxr[idx[a], b]
                    _chol_solve_into(C, rhs, ysol, nf)
                    for a in range(nf):
                        K[idx[a], b] = ysol[a]
            for a in range(m):
                for b in range(n):
                    L[k, a, b] = K[a, b]
            # expected improvement terms and value update (Tassa's iLQG)
            for a in range(m):
                dV[0] += lk[a] * Qu[a]
                t = 0.0
                for b in range(m):
                    t += Quu[a, b] * lk[b]
                dV[1] += 0.5 * lk[a] * t
            # s = Q_x + Kᵀ Q_uu l + Kᵀ Q_u + Q_uxᵀ l
            for a in range(n):
                t = Qx[a]
                for b in range(m):
                    w = Qu[b]
                    for c in range(m):
                        w += Quu[b, c] * lk[c]
                    t += K[b, a] * w + Qux[b, a] * lk[b]
                Vx[a] = t
            # S = Q_xx + Kᵀ Q_uu K + Kᵀ Q_ux + Q_uxᵀ K
            for a in range(n):
                for b in range(a, n):
                    t = Qxx[a, b]
                    for c in range(m):
                        w = Qux[c, b]
                        for d in range(m):
                            w += Quu[c, d] * K[d, b]
                        t += K[c, a] * w + Qux[c, a] * K[c, b]
                    Vxx2[a, b] = t  # every term is symmetric: fill from the upper triangle
            for a in range(n):
                for b in range(a, n):
                    Vxx[a, b] = Vxx2[a, b]
                    Vxx[b, a] = Vxx2[a, b]
    return l, L, dV, -1, Vx, Vxx


@njit(**_JIT)
def feedback_law(u_ff, gains, x, x_bar, u_min, u_max, out):  # pragma: no cover - compiled
    """``out = clip(u_ff + gains (x − x_bar), u_min, u_max)`` for one state.

    Shapes: ``u_ff`` (m,), ``gains`` (m, n), ``x`` and ``x_bar`` (n,), ``out`` (m,).
    """
    m, n = gains.shape
    for i in range(m):
        v = u_ff[i]
        for j in range(n):
            v += gains[i, j] * (x[j] - x_bar[j])
        out[i] = min(max(v, u_min[i]), u_max[i])


@njit(**_JIT)
def feedback_row(X, k, Uff, xbar, L, umin, umax, U):  # pragma: no cover - compiled
    """``U[k, a] = feedback_law(Uff[k, a], L[k], X[k, a], x̄[k])`` for every batch member a."""
    for a in range(X.shape[1]):
        feedback_law(Uff[k, a], L[k], X[k, a], xbar[k], umin, umax, U[k, a])


@njit(**_JIT)
def advance(X, k, F, dt):  # pragma: no cover - compiled
    """``X[k+1] = X[k] + Δt F`` for every batch member (F is the step's mean slope)."""
    na, n = X.shape[1], X.shape[2]
    for a in range(na):
        for j in range(n):
            X[k + 1, a, j] = X[k, a, j] + dt * F[a, j]


@njit(**_JIT)
def adjoint_gradient(A, B, hx, hu, starts, G, psix, phix, out):  # pragma: no cover - compiled
    """∂J/∂u_k of the discrete hybrid problem by the adjoint recursion (eqs. 11, 16).

    ``λ_N = φ_x``; within a phase ``g_k = h_u,k + B_kᵀ λ_{k+1}``, ``λ_k = h_x,k + A_kᵀ λ_{k+1}``;
    at the switch ending phase j, ``λ(x_{N_j}) = Γ_jᵀ λ(x⁺) + ψ_x`` (``A, B, h`` as in
    :class:`agents.control.ilqr.Linearization`, cost derivatives already times Δt).
    Writes ``out`` (M, m).
    """
    n = A.shape[1]
    m = B.shape[2]
    P = starts.shape[0] - 1
    lam = phix.copy()
    tmp = np.empty(n)
    for j in range(P - 1, -1, -1):
        if j < P - 1:  # from the start of phase j+1 back across switch j
            for a in range(n):
                v = psix[j, a]
                for b in range(n):
                    v += G[j, b, a] * lam[b]
                tmp[a] = v
            for a in range(n):
                lam[a] = tmp[a]
        for k in range(starts[j + 1] - 1, starts[j] - 1, -1):
            for i in range(m):
                v = hu[k, i]
                for a in range(n):
                    v += B[k, a, i] * lam[a]
                out[k, i] = v
            for a in range(n):
                v = hx[k, a]
                for b in range(n):
                    v += A[k, b, a] * lam[b]
                tmp[a] = v
            for a in range(n):
                lam[a] = tmp[a]


@njit(**_JIT)
def rk4_jacobians(
    h, k1, a1, b1, k2, a2, b2, k3, a3, b3, k4, a4, b4, d_dt, A, B
):  # pragma: no cover
    """Chain rule of one RK4 step through its stages, for every knot.

    See :func:`agents.control.discretisation.discrete_jacobians`: writes ``d_dt`` (N, n),
    ``A`` (N, n, n) and ``B`` (N, n, m) from the stage slopes ``k_i`` and Jacobians ``a_i, b_i``.
    """
    n = k1.shape[1]
    m = b1.shape[2]
    work = np.empty((4, max(n, 2), n + m))
    for q in range(k1.shape[0]):
        rk4_chain(
            h, k1[q], a1[q], b1[q], k2[q], a2[q], b2[q], k3[q], a3[q], b3[q], k4[q], a4[q],
            b4[q], d_dt[q], A[q], B[q], work,
        )  # fmt: skip


@njit(**_JIT)
def rk4_chain(
    h, k1, a1, b1, k2, a2, b2, k3, a3, b3, k4, a4, b4, d_dt, A, B, work
):  # pragma: no cover
    """:func:`rk4_jacobians` at one knot.

    Stage slopes ``k_i`` (n,), Jacobians ``a_i`` (n, n), ``b_i`` (n, m) into ``d_dt`` (n,),
    ``A`` (n, n), ``B`` (n, m); scratch ``work`` (4, max(n, 2), n + m).
    """
    n = k1.shape[0]
    m = b1.shape[1]
    d2x, d2u = work[0, :n, :n], work[0, :n, n:]
    d3x, d3u = work[1, :n, :n], work[1, :n, n:]
    d4x, d4u = work[2, :n, :n], work[2, :n, n:]
    d2h, d3h = work[3, 0, :n], work[3, 1, :n]
    for i in range(n):
        v = 0.0
        for j in range(n):
            v += a2[i, j] * k1[j]
        d2h[i] = 0.5 * v
    for i in range(n):
        v = 0.0
        for j in range(n):
            v += a3[i, j] * (0.5 * k2[j] + 0.5 * h * d2h[j])
        d3h[i] = v
    for i in range(n):
        v = 0.0
        for j in range(n):
            v += a4[i, j] * (k3[j] + h * d3h[j])
        rate = (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]) / 6.0
        d_dt[i] = rate + h / 6.0 * (2.0 * (d2h[i] + d3h[i]) + v)
    # ∂k2/∂x = a2 (I + h/2 a1), ∂k3/∂x = a3 (I + h/2 ∂k2/∂x), ∂k4/∂x = a4 (I + h ∂k3/∂x)
    _stage_product(0.5 * h, a2, a1, b1, b2, d2x, d2u)
    _stage_product(0.5 * h, a3, d2x, d2u, b3, d3x, d3u)
    _stage_product(h, a4, d3x, d3u, b4, d4x, d4u)
    for i in range(n):
        for j in range(n):
            A[i, j] = h / 6.0 * (a1[i, j] + 2.0 * (d2x[i, j] + d3x[i, j]) + d4x[i, j])
        A[i, i] += 1.0
        for j in range(m):
            B[i, j] = h / 6.0 * (b1[i, j] + 2.0 * (d2u[i, j] + d3u[i, j]) + d4u[i, j])


@njit(**_JIT)
def _stage_product(c, a, rx, ru, b, out_x, out_u):  # pragma: no cover - compiled
    """``out_x = a + c a rx``, ``out_u = b + c a ru`` for one RK4 stage (n × n, n × m).

    Row by row, skipping the structural zeros of the left factor ``a`` (a stage Jacobian f_x
    is sparse for mechanical systems: the q̇ rows are unit rows); each element still sums its
    terms in increasing r, so the result equals the dense product.
    """
    n = a.shape[0]
    m = b.shape[1]
    for i in range(n):
        for j in range(n):
            out_x[i, j] = a[i, j]
        for j in range(m):
            out_u[i, j] = b[i, j]
        for r in range(n):
            w = c * a[i, r]
            if w != 0.0:
                for j in range(n):
                    out_x[i, j] += w * rx[r, j]
                for j in range(m):
                    out_u[i, j] += w * ru[r, j]
