"""LWPR's incremental update, compiled (numba, ``@njit(cache=True)``).

Private module: :meth:`agents.learning.lwpr.LWPR.update` validates the samples and calls
:func:`update_batch`, which trains on them one after another. Per sample and output it
activates the RFs, updates each one active enough (forgotten weighted means, incremental PLS,
the distance metric's gradient step, a new projection, the forgetting schedule; §3.2-§3.5),
then adds an RF or prunes one (§3.3). Kept apart from the prediction
(:mod:`agents.learning._lwpr_predict`), which only reads what is written here; the array layout
and the activation both use are in :mod:`agents.learning._lwpr_common`, which also says where
the equation references point.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._lwpr_common import (
    ALPHA,
    BETA,
    BETA0,
    FULL,
    H_MEM,
    HM,
    LAMBDA,
    MEAN_X,
    N_DATA,
    NREG,
    R_MEM,
    SLOPE_OK,
    SS_S2,
    SS_YRES,
    SSP,
    SUM_E2,
    SUM_ECV2,
    SUM_W,
    SXX,
    SXY,
    TRUST,
    VAR_X,
    B,
    C,
    D,
    M,
    P,
    U,
    _kernel,
    _n_used,
    _quad_limited,
    q_limit,
)

# --- hyperparameter vector (built by LWPR._hp_vector) -----------------------------------------
HP_W_GEN = 0
HP_W_PRUNE = 1
HP_PENALTY = 2
HP_META = 3
HP_META_RATE = 4
HP_DIAG_ONLY = 5
HP_UPDATE_D = 6
HP_INIT_LAMBDA = 7
HP_FINAL_LAMBDA = 8
HP_TAU_LAMBDA = 9
HP_INIT_S2 = 10
HP_ADD_THRESHOLD = 11
HP_KERNEL = 12  # 0 Gaussian, 1 BiSquare
HP_INIT_FULL = 13  # 1 if init_M has off-diagonal entries
N_HP = 14

# Hard-coded constants of the reference library (the reference library's lwpr_init_model, docs/lwpr.md).
W_UPDATE_MIN = 0.001  # RFs are updated only if w > this
TEMPLATE_FRACTION = 0.1  # template RF needs w > this * w_gen
MIN_NORM2 = 1e-24  # u_r renormalised only if ||SXresYres_r||^2 > this
B_CLIP = 10.0  # |log alpha| <= this
B_STEP_CLIP = 0.1  # |meta step on log alpha| <= this
M_STEP_FRACTION = 0.1  # M-steps > this * max|M| are rejected
INIT_SUM = 1e-10  # initial sum_w and n_data of a new RF
MSE_EPS = 1e-10


@njit(cache=True)
def _add_rf(mat, vec, scal, ints, k, template, x, y, hp, init_M, init_D, init_alpha):
    """Create RF k centred at x, copying D, M, alpha, beta0 and nReg from template if >= 0."""
    n = x.shape[0]
    mat[k] = 0.0
    vec[k] = 0.0
    scal[k] = 0.0
    ints[k] = 0
    if template >= 0:
        mat[k, M] = mat[template, M]
        mat[k, D] = mat[template, D]
        mat[k, ALPHA] = mat[template, ALPHA]
        scal[k, BETA0] = scal[template, BETA0]
        ints[k, NREG] = ints[template, NREG]
        ints[k, FULL] = ints[template, FULL]
    else:
        mat[k, M] = init_M
        mat[k, D] = init_D
        mat[k, ALPHA] = init_alpha
        scal[k, BETA0] = y
        ints[k, NREG] = 2 if n > 1 else 1
        ints[k, FULL] = int(hp[HP_INIT_FULL])
    for i in range(n):
        for j in range(n):
            mat[k, B, i, j] = math.log(mat[k, ALPHA, i, j] + 1e-10)
    for j in range(n):
        vec[k, C, j] = x[j]
        vec[k, MEAN_X, j] = x[j]
    for r in range(ints[k, NREG]):
        _init_projection(mat[k], vec[k], r, hp)


@njit(cache=True, inline="always")
def _init_projection(mat, vec, r, hp):
    """Fresh projection r: u = p = e_r, empty statistics (§3.3, §3.4)."""
    n = mat.shape[1]
    for j in range(n):
        mat[U, r, j] = 0.0
        mat[P, r, j] = 0.0
        mat[SXY, r, j] = 0.0
        mat[SXX, r, j] = 0.0
    mat[U, r, r] = 1.0
    mat[P, r, r] = 1.0
    vec[BETA, r] = 0.0
    vec[SS_S2, r] = hp[HP_INIT_S2]
    vec[SS_YRES, r] = 0.0
    vec[SUM_W, r] = INIT_SUM
    vec[SUM_ECV2, r] = 0.0
    vec[N_DATA, r] = INIT_SUM
    vec[LAMBDA, r] = hp[HP_INIT_LAMBDA]
    vec[H_MEM, r] = 0.0
    vec[R_MEM, r] = 0.0


@njit(cache=True)
def _update_metric(mat, vec, scal, ints, w, dwdq, d2wdq2, xt, e, ecv, s, hp, dJ, d2J, Mx):
    """Stochastic leave-one-out gradient step on M, optionally with IDBD meta learning (§3.5)."""
    n = xt.shape[0]
    R = ints[NREG]
    lam = vec[LAMBDA]
    nd = vec[N_DATA]
    ss2 = vec[SS_S2]
    Hm = vec[H_MEM]
    Rm = vec[R_MEM]
    # projections taking part: n_data_r (1 - lambda_1) > 0.1 (a prefix, as n_data decreases in r)
    Rd = 0
    while Rd < R and nd[Rd] * (1.0 - lam[0]) > 0.1:
        Rd += 1
    if Rd == 0:
        return
    W = vec[SUM_W, 0]
    E = vec[SUM_ECV2, Rd - 1]
    e_cv = ecv[Rd - 1]
    h = 0.0
    for r in range(Rd):
        h += s[r] * s[r] / ss2[r]
    h *= w
    ratio = scal[SUM_E2] / (E + 1e-10)
    ratio2 = ratio * ratio
    tau = min(1.0, ratio2 * ratio2)  # transient multiplier

    dJ1dw = -E / W + e_cv * e_cv
    for r in range(Rd):
        Pr = s[r] / ss2[r]
        dJ1dw -= 2.0 * e * Pr * Hm[r] + 2.0 * Pr * Pr * Rm[r]
    dJ1dw /= W

    meta = hp[HP_META] != 0.0
    d2J1dw2 = 0.0
    if meta:
        inner = 0.0
        for r in range(Rd):
            inner += s[r] * e * (s[r] / ss2[r])
        d2J1dw2 = 2.0 * (e * e * h / w - e_cv * e_cv / W) + E / (W * W)
        for r in range(Rd):
            Pr = s[r] / ss2[r]
            d2J1dw2 += 4.0 * (e * Pr / W + Pr * inner) * Hm[r]
        d2J1dw2 /= W

    Mk = mat[M]
    Dk = mat[D]
    diag_only = hp[HP_DIAG_ONLY] != 0.0
    gamma = hp[HP_PENALTY] / n
    wW = w / W
    full = ints[FULL]  # else M and D are diagonal: O(n) paths with the same arithmetic
    maxM = 0.0
    for i in range(n):
        for j in range(i, n if full else i + 1):
            a = abs(Mk[i, j])
            if a > maxM:
                maxM = a
    for i in range(n):
        acc = 0.0
        for j in range(i, n if full else i + 1):
            acc += Mk[i, j] * xt[j]
        Mx[i] = acc

    # gradient (and curvature) of J = J1 + J2 with respect to the free elements of M
    for i in range(n):
        j0 = i
        j1 = i + 1 if diag_only else n
        for j in range(j0, j1):
            dqdM = 2.0 * Mx[i] * xt[j]
            dwdM = dwdq * dqdM
            if full:
                MD = 0.0
                for ll in range(n):
                    MD += Mk[i, ll] * Dk[ll, j]
            else:
                MD = Mk[i, i] * Dk[i, j]  # D diagonal: (M D)_ij = M_ii D_ij (0 off the diagonal)
            dJ[i, j] = wW * 4.0 * gamma * MD + dwdM * dJ1dw
            if meta:
                sq = 0.0
                for ll in range(i, n if full else i + 1):
                    sq += Mk[i, ll] * Mk[i, ll]
                d2J2 = 4.0 * gamma * (Dk[j, j] + Mk[i, j] * Mk[i, j] + sq)
                d2wdM2 = d2wdq2 * dqdM * dqdM + 2.0 * dwdq * xt[j] * xt[j]
                d2J[i, j] = wW * d2J2 + d2wdM2 * dJ1dw + dwdM * dwdM * d2J1dw2

    alpha = mat[ALPHA]
    if meta:
        b = mat[B]
        hM = mat[HM]
        rate = hp[HP_META_RATE]
        for i in range(n):
            j1 = i + 1 if diag_only else n
            for j in range(i, j1):
                step = rate * tau * dJ[i, j] * hM[i, j]
                step = min(B_STEP_CLIP, max(-B_STEP_CLIP, step))
                b[i, j] = min(B_CLIP, max(-B_CLIP, b[i, j] - step))
                alpha[i, j] = math.exp(b[i, j])
                aux = 1.0 - alpha[i, j] * tau * d2J[i, j]
                if aux < 0.0:
                    aux = 0.0
                hM[i, j] = hM[i, j] * aux - alpha[i, j] * tau * dJ[i, j]

    limit = M_STEP_FRACTION * maxM
    for i in range(n):
        j1 = i + 1 if diag_only else n
        for j in range(i, j1):
            dM = alpha[i, j] * tau * dJ[i, j]
            if dM > limit:  # would widen the RF too fast: skip, halve the rate
                alpha[i, j] *= 0.5
            else:
                Mk[i, j] -= dM
    if not diag_only:
        ints[FULL] = 1
    if ints[FULL]:
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for ll in range(min(i, j) + 1):
                    acc += Mk[ll, i] * Mk[ll, j]
                Dk[i, j] = acc
    else:
        for i in range(n):
            Dk[i, i] = Mk[i, i] * Mk[i, i]

    # memory terms of the projections taking part
    inv = 1.0 / (1.0 - h)
    for r in range(Rd):
        Hm[r] = lam[r] * Hm[r] + w * inv * s[r] * e_cv * tau
        Rm[r] = lam[r] * Rm[r] + w * w * e_cv * e_cv * inv * s[r] * s[r] * tau


@njit(cache=True)
def _update_rf(mat, vec, scal, ints, x, y, w, dwdq, d2wdq2, xt, hp, zres, s, ecv, dJ, d2J, Mx):
    """Update one RF with sample (x, y) of activation w > 0.001; returns its prediction (§3.2)."""
    n = x.shape[0]
    R = ints[NREG]
    lam = vec[LAMBDA]
    nd = vec[N_DATA]
    sw = vec[SUM_W]
    mx = vec[MEAN_X]
    vx = vec[VAR_X]
    beta = vec[BETA]
    ss2 = vec[SS_S2]
    ssy = vec[SS_YRES]
    secv2 = vec[SUM_ECV2]
    Uk = mat[U]
    Pk = mat[P]

    # 1. forgotten weighted means
    a = sw[0] * lam[0]
    for j in range(n):
        mx[j] = (a * mx[j] + w * x[j]) / (a + w)
    for j in range(n):
        dx = x[j] - mx[j]
        vx[j] = (a * vx[j] + w * dx * dx) / (a + w)
    beta0 = (a * scal[BETA0] + w * y) / (a + w)
    scal[BETA0] = beta0
    t = y - beta0

    # 2. incremental PLS: project with the current directions, cumulative (CV) residuals
    for j in range(n):
        zres[0, j] = x[j] - mx[j]
    yres = t
    for r in range(R):
        sr = 0.0
        for j in range(n):
            sr += Uk[r, j] * zres[r, j]
        s[r] = sr
        for j in range(n):
            zres[r + 1, j] = zres[r, j] - sr * Pk[r, j]
        yres -= beta[r] * sr
        ecv[r] = yres
    sum_ratio = 0.0
    for r in range(R):
        lr = lam[r]
        sw[r] = lr * sw[r] + w
        target = t if r == 0 else ecv[r - 1]
        lslow = 0.9 + 0.1 * lr
        nrm2 = 0.0
        for j in range(n):
            v = lslow * mat[SXY, r, j] + w * target * zres[r, j]
            mat[SXY, r, j] = v
            nrm2 += v * v
        if nrm2 > MIN_NORM2:
            nrm = math.sqrt(nrm2)
            for j in range(n):
                Uk[r, j] = mat[SXY, r, j] / nrm
        sr = s[r]
        ss2[r] = lr * ss2[r] + w * sr * sr
        ssy[r] = lr * ssy[r] + w * target * sr
        for j in range(n):
            mat[SXX, r, j] = lr * mat[SXX, r, j] + w * sr * zres[r, j]
        beta[r] = ssy[r] / ss2[r]
        for j in range(n):
            Pk[r, j] = mat[SXX, r, j] / ss2[r]
        sum_ratio += sr * sr / ss2[r]
    scal[SSP] = lam[R - 1] * scal[SSP] + w * w * sum_ratio

    # 3. re-project with the new directions; prediction and residual of this RF
    for j in range(n):
        zres[0, j] = x[j] - mx[j]
    for r in range(R):
        sr = 0.0
        for j in range(n):
            sr += Uk[r, j] * zres[r, j]
        s[r] = sr
        for j in range(n):
            zres[r + 1, j] = zres[r, j] - sr * Pk[r, j]
    R_used = _n_used(nd, R, n)
    yp = beta0
    for r in range(R_used):
        yp += beta[r] * s[r]
    e = y - yp
    if nd[0] * (1.0 - lam[0]) > 0.1:
        scal[SUM_E2] = lam[R - 1] * scal[SUM_E2] + w * e * e
        for r in range(R):
            secv2[r] = lam[r] * secv2[r] + w * ecv[r] * ecv[r]
    if nd[0] > 2.0 * n:
        ints[TRUST] = 1
    ints[SLOPE_OK] = 0

    # 5. distance metric
    if hp[HP_UPDATE_D] != 0.0 and nd[0] * (1.0 - lam[0]) > 0.1:
        _update_metric(mat, vec, scal, ints, w, dwdq, d2wdq2, xt, e, ecv, s, hp, dJ, d2J, Mx)

    # 6. add a projection?
    if R < n:
        mse_new = secv2[R - 1] / sw[R - 1] + MSE_EPS
        mse_old = secv2[R - 2] / sw[R - 2] + MSE_EPS
        if (
            mse_new < hp[HP_ADD_THRESHOLD] * mse_old
            and nd[R - 1] > 0.99 * nd[0]
            and nd[R - 1] * (1.0 - lam[R - 1]) > 0.5
        ):
            _init_projection(mat, vec, R, hp)
            vec[N_DATA, R] = 0.0
            scal[SSP] = 0.0
            ints[NREG] = R + 1

    # 7. forgetting schedules of the projections that took part in this update
    tau = hp[HP_TAU_LAMBDA]
    final = hp[HP_FINAL_LAMBDA]
    for r in range(R):
        nd[r] = lam[r] * nd[r] + 1.0
        lam[r] = tau * lam[r] + final * (1.0 - tau)
    return yp


@njit(cache=True)
def _remove_rf(mat, vec, scal, ints, k, last):
    """Delete RF k by moving the last RF into its slot."""
    if k != last:
        mat[k] = mat[last]
        vec[k] = vec[last]
        scal[k] = scal[last]
        ints[k] = ints[last]


@njit(cache=True)
def update_batch(
    X, Y, start, norm_in, norm_out, rf_mat, rf_vec, rf_scal, rf_int, num_rfs, n_pruned,
    stats, count, hp, init_M, init_D, init_alpha, yp_out,
):  # fmt: skip
    """Train on samples X[start:], Y[start:] (raw units) one after another.

    Stops before a sample when some output has no free RF slot and returns that sample's index
    (the caller grows the arrays and calls again); returns len(X) when done. stats[0], stats[1]
    are the model-wide raw input mean and variance over count[0] samples. yp_out[i] receives
    the prediction of the already updated local models (raw units).
    """
    N, n = X.shape
    n_out = Y.shape[1]
    cap = rf_mat.shape[1]
    kernel = int(hp[HP_KERNEL])
    w_gen = hp[HP_W_GEN]
    w_prune = hp[HP_W_PRUNE]
    qmax = q_limit(min(W_UPDATE_MIN, TEMPLATE_FRACTION * w_gen, w_prune), kernel)
    x = np.empty(n)
    xt = np.empty(n)
    zres = np.empty((n + 1, n))
    s = np.empty(n)
    ecv = np.empty(n)
    dJ = np.zeros((n, n))
    d2J = np.zeros((n, n))
    Mx = np.empty(n)
    for i in range(start, N):
        for d in range(n_out):
            if num_rfs[d] >= cap:
                return i
        # model-wide statistics of the raw input (statistics only)
        nd = count[0]
        for j in range(n):
            stats[0, j] = (stats[0, j] * nd + X[i, j]) / (nd + 1.0)
            dx = X[i, j] - stats[0, j]
            stats[1, j] = (stats[1, j] * nd + dx * dx) / (nd + 1.0)
        count[0] += 1
        for j in range(n):
            x[j] = X[i, j] / norm_in[j]
        for d in range(n_out):
            y = Y[i, d] / norm_out[d]
            mat = rf_mat[d]
            vec = rf_vec[d]
            scal = rf_scal[d]
            ints = rf_int[d]
            K = num_rfs[d]
            w_max = 0.0
            i_max = -1
            w_sec = 0.0
            i_sec = -1
            yp = 0.0
            sum_w = 0.0
            for k in range(K):
                q = _quad_limited(mat[k, D], x, vec[k, C], xt, ints[k, FULL], qmax)
                if q > qmax:  # w below every threshold that matters: not updated, not tracked
                    continue
                w, dwdq, d2wdq2 = _kernel(q, kernel)
                if w > w_max:
                    w_sec = w_max
                    i_sec = i_max
                    w_max = w
                    i_max = k
                elif w > w_sec:
                    w_sec = w
                    i_sec = k
                if w > W_UPDATE_MIN:
                    ypk = _update_rf(
                        mat[k], vec[k], scal[k], ints[k], x, y, w, dwdq, d2wdq2, xt, hp,
                        zres, s, ecv, dJ, d2J, Mx,
                    )  # fmt: skip
                    if ints[k, TRUST]:
                        yp += w * ypk
                        sum_w += w
            if sum_w > 0.0:
                yp /= sum_w
            yp_out[i, d] = yp * norm_out[d]
            # §3.3 add or prune
            if w_max <= w_gen:
                template = -1
                if i_max >= 0 and w_max > TEMPLATE_FRACTION * w_gen and ints[i_max, TRUST]:
                    template = i_max
                _add_rf(mat, vec, scal, ints, K, template, x, y, hp, init_M, init_D, init_alpha)
                num_rfs[d] = K + 1
            elif w_sec > w_prune:
                # documented rule (paper, MATLAB, docs): remove the narrower RF (larger trace D)
                tr_max = 0.0
                tr_sec = 0.0
                for j in range(n):
                    tr_max += mat[i_max, D, j, j]
                    tr_sec += mat[i_sec, D, j, j]
                victim = i_max if tr_max > tr_sec else i_sec
                _remove_rf(mat, vec, scal, ints, victim, K - 1)
                num_rfs[d] = K - 1
                n_pruned[d] += 1
    return N
