"""Compiled kernels of :mod:`agents.learning.lwpr` (numba, ``@njit(cache=True)``).

Private module: the public class :class:`agents.learning.lwpr.LWPR` owns the arrays and validates every
input before calling in here. Nothing here allocates model state; kernels work in place on a
"structure of arrays" layout (one slot per receptive field, RF):

=============  ==============================================  =================================
array          shape                                           fields (index constants below)
=============  ==============================================  =================================
``rf_mat``     ``(n_out, cap, N_MAT, n_in, n_in)``             U, P (row r = projection r), SXY,
                                                               SXX (rows per projection), M, D,
                                                               ALPHA, B (log alpha), HM (meta)
``rf_vec``     ``(n_out, cap, N_VEC, n_in)``                   C, MEAN_X, VAR_X, SLOPE, and the
                                                               per-projection scalars (entry r)
``rf_scal``    ``(n_out, cap, N_SCAL)``                        BETA0, SUM_E2, SSP
``rf_int``     ``(n_out, cap, N_INT)``                         NREG, TRUST, FULL, SLOPE_OK
=============  ==============================================  =================================

All RF quantities live in *normalised* coordinates (x / norm_in, y / norm_out). Equation
references ("§3.x") are to ``LWPR_NOTES.md`` (the reference library's update step); the paper
is Vijayakumar, D'Souza & Schaal (2005), Neural Computation 17.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# --- rf_mat fields: (n_in, n_in) per RF -------------------------------------------------------
U = 0  # projection directions u_r (rows)
P = 1  # input-regression vectors p_r (rows)
SXY = 2  # SXresYres_r (rows): forgotten sum of w * target_r * z_r
SXX = 3  # SSXres_r (rows): forgotten sum of w * s_r * z_r
M = 4  # upper-triangular factor of the distance metric, D = M^T M
D = 5  # distance metric
ALPHA = 6  # learning rates of M
B = 7  # log learning rates (meta learning)
HM = 8  # IDBD memory h of M (meta learning)
N_MAT = 9

# --- rf_vec fields: (n_in,) per RF; per-projection scalars use entry r ------------------------
C = 0  # centre
MEAN_X = 1  # weighted, forgotten input mean
VAR_X = 2  # weighted, forgotten input variance
SLOPE = 3  # cached slope b of the local linear model (valid iff rf_int[..., SLOPE_OK])
BETA = 4  # regression coefficient per projection
SS_S2 = 5  # sum w s^2
SS_YRES = 6  # sum w target s
SUM_W = 7  # forgotten sum of weights
SUM_ECV2 = 8  # forgotten sum of w e_cv^2
N_DATA = 9  # forgotten update count
LAMBDA = 10  # forgetting factor
H_MEM = 11  # memory term H_r of the metric gradient
R_MEM = 12  # memory term r_r of the metric gradient
N_VEC = 13

# --- rf_scal fields ---------------------------------------------------------------------------
BETA0 = 0  # offset (weighted mean of y)
SUM_E2 = 1  # forgotten sum of w e^2 (non-CV residual)
SSP = 2  # confidence statistic
N_SCAL = 3

# --- rf_int fields ----------------------------------------------------------------------------
NREG = 0  # number of PLS projections in use
TRUST = 1  # 1 once the RF has seen enough data to be used in predictions
FULL = 2  # 1 if M (hence D) may have off-diagonal entries
SLOPE_OK = 3  # 1 if rf_vec[..., SLOPE, :] is up to date
N_INT = 4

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

# Hard-coded constants of the reference library (LWPR_NOTES.md §2).
W_UPDATE_MIN = 0.001  # RFs are updated only if w > this
TEMPLATE_FRACTION = 0.1  # template RF needs w > this * w_gen
MIN_NORM2 = 1e-24  # u_r renormalised only if ||SXresYres_r||^2 > this
B_CLIP = 10.0  # |log alpha| <= this
B_STEP_CLIP = 0.1  # |meta step on log alpha| <= this
M_STEP_FRACTION = 0.1  # M-steps > this * max|M| are rejected
INIT_SUM = 1e-10  # initial sum_w and n_data of a new RF
MSE_EPS = 1e-10


@njit(cache=True, inline="always")
def _kernel(q: float, kernel: int) -> tuple[float, float, float]:
    """Activation w(q) and its first two derivatives with respect to q."""
    if kernel == 0:  # Gaussian: w = exp(-q/2)
        w = math.exp(-0.5 * q)
        return w, -0.5 * w, 0.25 * w
    if q < 4.0:  # BiSquare: w = (1 - q/4)^2
        t = 1.0 - 0.25 * q
        return t * t, -0.5 * t, 0.125
    return 0.0, 0.0, 0.0


@njit(cache=True, inline="always")
def _quad(Dk: np.ndarray, xt: np.ndarray, full: int) -> float:
    """q = xt^T D xt; the diagonal path gives bit-identical results when D is diagonal."""
    n = xt.shape[0]
    q = 0.0
    if full:
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += Dk[i, j] * xt[j]
            q += xt[i] * acc
    else:
        for i in range(n):
            q += xt[i] * (Dk[i, i] * xt[i])
    return q


@njit(cache=True)
def q_limit(threshold: float, kernel: int) -> float:
    """A q beyond which w(q) <= threshold for sure (slightly generous: callers still test w).

    Lets loops over RFs skip the kernel, and stop summing q early for diagonal metrics (whose
    partial sums only grow), without changing any result.
    """
    if kernel == 0:
        if threshold <= 0.0:
            return 1500.0  # exp(-750) underflows to 0
        return -2.0 * math.log(threshold) * (1.0 + 1e-9) + 1e-9
    return 4.0 * (1.0 - math.sqrt(max(threshold, 0.0))) * (1.0 + 1e-9) + 1e-9


@njit(cache=True, inline="always")
def _quad_limited(Dk, x, c, xt, full, qmax):
    """xt = x - c and q = xt^T D xt as _quad; for diagonal D stops once q > qmax."""
    n = x.shape[0]
    if full:
        for j in range(n):
            xt[j] = x[j] - c[j]
        return _quad(Dk, xt, full)
    q = 0.0
    for j in range(n):
        t = x[j] - c[j]
        xt[j] = t
        q += t * (Dk[j, j] * t)
        if q > qmax:
            break
    return q


@njit(cache=True)
def _n_used(nd: np.ndarray, R: int, n: int) -> int:
    """Projections used for prediction: the last one is left out while immature (§3.2.3)."""
    if nd[R - 1] > 2.0 * n:
        return R
    return R - 1


@njit(cache=True)
def _compute_slope(mat, vec, R_used: int, out: np.ndarray) -> None:
    """Slope b = sum_r beta_r g_r of the PLS chain, by reverse accumulation (§3.7).

    With a_{R+1} = 0 and a_r = a_{r+1} + (beta_r - p_r . a_{r+1}) u_r, b = a_1.
    """
    n = out.shape[0]
    for j in range(n):
        out[j] = 0.0
    for r in range(R_used - 1, -1, -1):
        pa = 0.0
        for j in range(n):
            pa += mat[P, r, j] * out[j]
        coef = vec[BETA, r] - pa
        for j in range(n):
            out[j] += coef * mat[U, r, j]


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
                MD = Mk[i, i] * Dk[i, i]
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


@njit(cache=True)
def refresh_slopes(rf_mat, rf_vec, rf_int, num_rfs):
    """Recompute the cached slope of every trustworthy RF whose cache is stale."""
    n = rf_mat.shape[3]
    for d in range(rf_mat.shape[0]):
        for k in range(num_rfs[d]):
            if rf_int[d, k, TRUST] and not rf_int[d, k, SLOPE_OK]:
                vec = rf_vec[d, k]
                R_used = _n_used(vec[N_DATA], rf_int[d, k, NREG], n)
                _compute_slope(rf_mat[d, k], vec, R_used, vec[SLOPE])
                rf_int[d, k, SLOPE_OK] = 1


@njit(cache=True)
def _predict_point(
    i, X, norm_in, norm_out, rf_mat, rf_vec, rf_scal, rf_int, num_rfs, kernel, cutoff, mode,
    out_y, out_conf, out_J, act_k, act_w, act_dw, act_y, x, xt, z, g, qmax,
):  # fmt: skip
    """Prediction for row i of X; the act_* and vector arguments are scratch space.

    Reads the RF arrays themselves. ``LWPR.predict_conf`` uses it (mode 1); modes 0 and 2 are
    the independent reference that the prediction tables' path (:func:`predict_tab_point`,
    which ``predict`` / ``predict_J`` and the fused planner kernels use) is tested against bit
    for bit (``tests/test_lwpr.py``), which is why its Jacobian loop is kept beside
    :func:`_predict_tail`'s over the tables.
    """
    n = X.shape[1]
    n_out = rf_mat.shape[0]
    for j in range(n):
        x[j] = X[i, j] / norm_in[j]
    for d in range(n_out):
        mat = rf_mat[d]
        vec = rf_vec[d]
        scal = rf_scal[d]
        ints = rf_int[d]
        cnt = 0
        W = 0.0
        S = 0.0
        for k in range(num_rfs[d]):
            if not ints[k, TRUST]:
                continue
            q = _quad_limited(mat[k, D], x, vec[k, C], xt, ints[k, FULL], qmax)
            if q > qmax:
                continue
            w, dwdq, _ = _kernel(q, kernel)
            if w > cutoff:
                yk = scal[k, BETA0]
                for j in range(n):
                    yk += vec[k, SLOPE, j] * (x[j] - vec[k, MEAN_X, j])
                act_k[cnt] = k
                act_w[cnt] = w
                act_dw[cnt] = dwdq
                act_y[cnt] = yk
                cnt += 1
                W += w
                S += w * yk
        if cnt == 0:
            out_y[i, d] = 0.0
            if mode == 1:
                out_conf[i, d] = 1e20
            if mode == 2:
                for j in range(n):
                    out_J[i, d, j] = 0.0
            continue
        yhat = S / W
        out_y[i, d] = yhat * norm_out[d]
        if mode == 1:
            # sigma_k^2 = sum_e_cv2 / (sum_w - SSp) * (1 + w sum_r s_r^2 / SSs2_r)
            A = 0.0
            Y2 = 0.0
            for a in range(cnt):
                k = act_k[a]
                R_used = _n_used(vec[k, N_DATA], ints[k, NREG], n)
                for j in range(n):
                    z[j] = x[j] - vec[k, MEAN_X, j]
                ratio = 0.0
                for r in range(R_used):
                    sr = 0.0
                    for j in range(n):
                        sr += mat[k, U, r, j] * z[j]
                    for j in range(n):
                        z[j] -= sr * mat[k, P, r, j]
                    ratio += sr * sr / vec[k, SS_S2, r]
                rl = max(R_used - 1, 0)
                sigma2 = (
                    vec[k, SUM_ECV2, rl]
                    / (vec[k, SUM_W, rl] - scal[k, SSP])
                    * (1.0 + act_w[a] * ratio)
                )
                A += act_w[a] * sigma2
                Y2 += act_w[a] * act_y[a] * act_y[a]
            out_conf[i, d] = math.sqrt(abs(A + Y2 - S * S / W)) / W * norm_out[d]
        elif mode == 2:
            # grad y = sum_k (w_k b_k + (y_k - y) grad w_k) / W, grad w_k = 2 w'(q) D_k xt
            for j in range(n):
                g[j] = 0.0
            for a in range(cnt):
                k = act_k[a]
                w = act_w[a]
                c2 = 2.0 * act_dw[a] * (act_y[a] - yhat)
                for j in range(n):
                    xt[j] = x[j] - vec[k, C, j]
                if ints[k, FULL]:
                    for j in range(n):
                        acc = 0.0
                        for ll in range(n):
                            acc += mat[k, D, j, ll] * xt[ll]
                        g[j] += w * vec[k, SLOPE, j] + c2 * acc
                else:
                    for j in range(n):
                        g[j] += w * vec[k, SLOPE, j] + c2 * (mat[k, D, j, j] * xt[j])
            for j in range(n):
                out_J[i, d, j] = g[j] / W * norm_out[d] / norm_in[j]


@njit(cache=True)
def _kmax(num_rfs):
    kmax = 1
    for d in range(num_rfs.shape[0]):
        kmax = max(kmax, num_rfs[d])
    return kmax


@njit(cache=True)
def predict_batch(
    X, norm_in, norm_out, rf_mat, rf_vec, rf_scal, rf_int, num_rfs, kernel, cutoff, mode,
    out_y, out_conf, out_J,
):  # fmt: skip
    """Predict for every row of X (raw units), one thread.

    mode 0: out_y only; mode 1: also the confidence bound out_conf; mode 2: also the Jacobian
    out_J[i, d, j] = d y_d / d x_j (raw units). Averages the trustworthy RFs with w > cutoff
    (§3.6, §3.7); an output with no such RF predicts 0 with confidence 1e20 and zero Jacobian.
    Refreshes stale slope caches first.
    """
    refresh_slopes(rf_mat, rf_vec, rf_int, num_rfs)
    n = X.shape[1]
    kmax = _kmax(num_rfs)
    qmax = q_limit(cutoff, kernel)
    act_k = np.empty(kmax, np.int64)
    act_w = np.empty(kmax)
    act_dw = np.empty(kmax)
    act_y = np.empty(kmax)
    x = np.empty(n)
    xt = np.empty(n)
    z = np.empty(n)
    g = np.empty(n)
    for i in range(X.shape[0]):
        _predict_point(
            i, X, norm_in, norm_out, rf_mat, rf_vec, rf_scal, rf_int, num_rfs, kernel, cutoff,
            mode, out_y, out_conf, out_J, act_k, act_w, act_dw, act_y, x, xt, z, g, qmax,
        )  # fmt: skip


# --- prediction tables ------------------------------------------------------------------------
# Predictions read only the trustworthy RFs, and of those only c, D, beta0, slope and mean_x.
# build_tables copies them, in RF order (so every sum runs in the same order as over the RF
# arrays, bit for bit), into small contiguous arrays per output:
#   tab_n    (n_out,)                   number of trustworthy RFs t = 0..tab_n[d]-1
#   tab_c    (n_out, n, T)              centres, one row per input (t contiguous: the
#                                       activation scan runs over all RFs at once, vectorised)
#   tab_d    (n_out, n, T)              diagonals of D, the same layout
#   tab_lin  (n_out, T, 2 n + 1)        beta0, slope (n), mean_x (n): the local linear model
#   tab_D    (n_out, F, n, n)           D of the RFs with a full metric (F >= 1 slots)
#   tab_full (n_out, T)                 slot of the RF in tab_D if its metric is full, else -1
#   tab_order (n_out, T + 1) int        [d, 0]: the key input j* (-1: no window, scan every
#                                       RF); then the RF indices t sorted by their centre on j*
#   tab_key  (n_out, T + 1, 2 n)        [d, 0, 0]: min over RFs of D_{j*j*}; then, in that
#                                       sorted order, each RF's centre (n) and diagonal of D
#                                       (n), contiguous, so the window is read sequentially
# The window: q >= D_{j*j*} (x_{j*} − c_{j*})² for a diagonal metric, so only RFs with
# |x_{j*} − c_{j*}| <= sqrt(qmax / min D_{j*j*}) can be active; a binary search in tab_key
# finds them (j* is the input where the centres spread most in units of that half-width: on
# the brachiator's swing-up models ~12 % of the RFs, e.g. 54 of 443 per query along its
# trajectory, of which 5.5 are active). The active RFs are
# then summed in RF order, so the prediction is bit for bit the scan's. Below WINDOW_MIN_RFS
# trustworthy RFs the vectorised scan of all of them is as fast (brachiator, predict_J per
# point: 134 RFs 1.0 µs scan vs 1.4 µs window; 888 RFs 10.7 µs vs 2.7 µs).
WINDOW_MIN_RFS = 256
TAB_BETA0 = 0
TAB_SLOPE = 1  # slope_j at TAB_SLOPE + j, mean_x_j at TAB_SLOPE + n + j


@njit(cache=True)
def build_tables(rf_mat, rf_vec, rf_scal, rf_int, num_rfs):
    """Refresh stale slopes and copy the trustworthy RFs into the prediction tables."""
    refresh_slopes(rf_mat, rf_vec, rf_int, num_rfs)
    n_out = rf_mat.shape[0]
    n = rf_mat.shape[3]
    tab_n = np.zeros(n_out, np.int64)
    n_full = np.zeros(n_out, np.int64)
    for d in range(n_out):
        for k in range(num_rfs[d]):
            if rf_int[d, k, TRUST]:
                tab_n[d] += 1
                if rf_int[d, k, FULL]:
                    n_full[d] += 1
    T = _kmax(tab_n)
    tab_c = np.zeros((n_out, n, T))
    tab_d = np.zeros((n_out, n, T))
    tab_lin = np.zeros((n_out, T, 2 * n + 1))
    tab_D = np.zeros((n_out, _kmax(n_full), n, n))
    tab_full = np.full((n_out, T), -1, np.int64)
    for d in range(n_out):
        t = 0
        f = 0
        for k in range(num_rfs[d]):
            if not rf_int[d, k, TRUST]:
                continue
            for j in range(n):
                tab_c[d, j, t] = rf_vec[d, k, C, j]
                tab_d[d, j, t] = rf_mat[d, k, D, j, j]
                tab_lin[d, t, TAB_SLOPE + j] = rf_vec[d, k, SLOPE, j]
                tab_lin[d, t, TAB_SLOPE + n + j] = rf_vec[d, k, MEAN_X, j]
            tab_lin[d, t, TAB_BETA0] = rf_scal[d, k, BETA0]
            if rf_int[d, k, FULL]:
                tab_full[d, t] = f
                for j in range(n):
                    for ll in range(n):
                        tab_D[d, f, j, ll] = rf_mat[d, k, D, j, ll]
                f += 1
            t += 1
    tab_order, tab_key = _window_tables(tab_n, tab_c, tab_d, n_full)
    return tab_n, tab_c, tab_d, tab_lin, tab_D, tab_full, tab_order, tab_key


@njit(cache=True)
def _window_tables(tab_n, tab_c, tab_d, n_full):
    """``tab_order`` and ``tab_key`` of the activation window (see the layout above)."""
    n_out, n, T = tab_c.shape
    tab_order = np.zeros((n_out, T + 1), np.int64)
    tab_key = np.zeros((n_out, T + 1, 2 * n))
    for d in range(n_out):
        Td = tab_n[d]
        tab_order[d, 0] = -1
        if Td < WINDOW_MIN_RFS or n_full[d] > 0:
            continue
        best = 0.0
        for j in range(n):
            dmin = tab_d[d, j, 0]
            mean = 0.0
            for t in range(Td):
                dmin = min(dmin, tab_d[d, j, t])
                mean += tab_c[d, j, t]
            mean /= Td
            var = 0.0
            for t in range(Td):
                var += (tab_c[d, j, t] - mean) ** 2
            score = math.sqrt(var / Td * dmin) if dmin > 0.0 else 0.0
            if score > best:
                best = score
                tab_order[d, 0] = j
                tab_key[d, 0, 0] = dmin
        j = tab_order[d, 0]
        if j < 0:
            continue
        order = np.argsort(tab_c[d, j, :Td], kind="mergesort")
        for a in range(Td):
            t = order[a]
            tab_order[d, 1 + a] = t
            for i in range(n):
                tab_key[d, 1 + a, i] = tab_c[d, i, t]
                tab_key[d, 1 + a, n + i] = tab_d[d, i, t]
    return tab_order, tab_key


@njit(cache=True, inline="always")
def _bisect(keys, d, j, lo, hi, v, right):
    """First a in [lo, hi) with ``keys[d, a, j]`` (sorted in a) > v (``right``) or >= v."""
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[d, mid, j] < v or (right and keys[d, mid, j] == v):
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, inline="always")
def _predict_tail(
    d, x, norm_in, norm_out, tab_c, tab_d, tab_lin, tab_D, tab_full, jac, out_y, out_J,
    act_t, act_w, act_dw, act_y, xt, g, cnt, W, S,
):  # fmt: skip
    """Output d of :func:`predict_tab_point` from its active RFs.

    ``act_*[:cnt]`` in RF order, with their sums W = Σ w and S = Σ w y.
    """
    n = x.shape[0]
    if cnt == 0:
        out_y[d] = 0.0
        if jac:
            for j in range(n):
                out_J[d, j] = 0.0
        return
    yhat = S / W
    out_y[d] = yhat * norm_out[d]
    if jac:
        # grad y = sum_k (w_k b_k + (y_k - y) grad w_k) / W, grad w_k = 2 w'(q) D_k xt
        for j in range(n):
            g[j] = 0.0
        for a in range(cnt):
            t = act_t[a]
            w = act_w[a]
            c2 = 2.0 * act_dw[a] * (act_y[a] - yhat)
            for j in range(n):
                xt[j] = x[j] - tab_c[d, j, t]
            f = tab_full[d, t]
            if f >= 0:
                for j in range(n):
                    acc = 0.0
                    for ll in range(n):
                        acc += tab_D[d, f, j, ll] * xt[ll]
                    g[j] += w * tab_lin[d, t, TAB_SLOPE + j] + c2 * acc
            else:
                for j in range(n):
                    g[j] += w * tab_lin[d, t, TAB_SLOPE + j] + c2 * (tab_d[d, j, t] * xt[j])
        for j in range(n):
            out_J[d, j] = g[j] / W * norm_out[d] / norm_in[j]


@njit(cache=True, inline="always")
def predict_tab_point(
    x, norm_in, norm_out, tab_n, tab_c, tab_d, tab_lin, tab_D, tab_full, tab_order, tab_key,
    kernel, cutoff, qmax, jac, out_y, out_J, qs, act_t, act_w, act_dw, act_y, xt, g,
):  # fmt: skip
    """Prediction (and Jacobian if ``jac``) at one normalised point x from the tables.

    The same numbers as :func:`_predict_point` (modes 0 and 2) at ``x · norm_in``: ``out_y``
    (n_out,) and ``out_J`` (n_out, n) in raw units; qs, act_*, xt, g are scratch space (qs
    and act_* of length >= max(tab_n)).

    The activations' q = (x - c)ᵀ D (x - c) of the diagonal metrics are summed over the
    inputs in order for all RFs at once (a vectorised loop over t; the same additions in the
    same order as :func:`_quad_limited`, so the same q wherever that one does not stop early,
    and where it stops, q > qmax here too because the terms are >= 0); full metrics take
    :func:`_quad`. The tables are indexed element by element: an array view costs a
    reference-count increment and decrement, which once dominated the scan. An output with an
    activation window (``tab_order[d, 0] >= 0``, see the table layout) scans only the RFs
    inside it, with the same q per RF and the same sums in RF order.
    """
    n = x.shape[0]
    for d in range(tab_n.shape[0]):
        T = tab_n[d]
        j0 = tab_order[d, 0]
        hw = math.sqrt(qmax / tab_key[d, 0, 0]) if j0 >= 0 else math.inf
        if hw < math.inf:
            # the window (layout above), widened by a relative 1e-9 against rounding; the
            # exact test q <= qmax follows
            hw = hw * (1.0 + 1e-9) + 1e-300
            lo = _bisect(tab_key, d, j0, 1, T + 1, x[j0] - hw, False)
            hi = _bisect(tab_key, d, j0, lo, T + 1, x[j0] + hw, True)
            cnt = 0
            for a in range(lo, hi):
                # q summed in input order, as the scan; the terms are >= 0, so a partial sum
                # above qmax already rejects the RF (most candidates, on the first inputs)
                q = 0.0
                for j in range(n):
                    r = x[j] - tab_key[d, a, j]
                    q += r * (tab_key[d, a, n + j] * r)
                    if q > qmax:
                        break
                if q > qmax:
                    continue
                t = tab_order[d, a]
                w, dwdq, _ = _kernel(q, kernel)
                if w > cutoff:
                    yk = tab_lin[d, t, TAB_BETA0]
                    for j in range(n):
                        yk += tab_lin[d, t, TAB_SLOPE + j] * (
                            x[j] - tab_lin[d, t, TAB_SLOPE + n + j]
                        )
                    # insert in RF order (few are active), so the sums run as the scan's
                    i = cnt
                    while i > 0 and act_t[i - 1] > t:
                        act_t[i] = act_t[i - 1]
                        act_w[i] = act_w[i - 1]
                        act_dw[i] = act_dw[i - 1]
                        act_y[i] = act_y[i - 1]
                        i -= 1
                    act_t[i] = t
                    act_w[i] = w
                    act_dw[i] = dwdq
                    act_y[i] = yk
                    cnt += 1
            W = 0.0
            S = 0.0
            for a in range(cnt):
                W += act_w[a]
                S += act_w[a] * act_y[a]
            _predict_tail(
                d, x, norm_in, norm_out, tab_c, tab_d, tab_lin, tab_D, tab_full, jac, out_y,
                out_J, act_t, act_w, act_dw, act_y, xt, g, cnt, W, S,
            )  # fmt: skip
            continue
        for t in range(T):
            qs[t] = 0.0
        for j in range(n):
            xj = x[j]
            for t in range(T):
                r = xj - tab_c[d, j, t]
                qs[t] += r * (tab_d[d, j, t] * r)
        # candidates: q <= qmax, and every full metric (branch-free: a branch here, with the
        # sums below in its loop, serialised the loop on them)
        nc = 0
        for t in range(T):
            act_t[nc] = t
            nc += (qs[t] <= qmax) | (tab_full[d, t] >= 0)
        cnt = 0
        W = 0.0
        S = 0.0
        for a in range(nc):
            t = act_t[a]  # act_t[:cnt] is overwritten below, cnt <= a
            f = tab_full[d, t]
            if f >= 0:
                for j in range(n):
                    xt[j] = x[j] - tab_c[d, j, t]
                q = _quad(tab_D[d, f], xt, 1)
                if q > qmax:
                    continue
            else:
                q = qs[t]
            w, dwdq, _ = _kernel(q, kernel)
            if w > cutoff:
                yk = tab_lin[d, t, TAB_BETA0]
                for j in range(n):
                    yk += tab_lin[d, t, TAB_SLOPE + j] * (x[j] - tab_lin[d, t, TAB_SLOPE + n + j])
                act_t[cnt] = t
                act_w[cnt] = w
                act_dw[cnt] = dwdq
                act_y[cnt] = yk
                cnt += 1
                W += w
                S += w * yk
        _predict_tail(
            d, x, norm_in, norm_out, tab_c, tab_d, tab_lin, tab_D, tab_full, jac, out_y, out_J,
            act_t, act_w, act_dw, act_y, xt, g, cnt, W, S,
        )  # fmt: skip


@njit(cache=True)
def predict_tab_batch(
    X, norm_in, norm_out, tab_n, tab_c, tab_d, tab_lin, tab_D, tab_full, tab_order, tab_key,
    kernel, cutoff, jac, out_y, out_J,
):  # fmt: skip
    """:func:`predict_batch` modes 0 (``jac`` False) and 2 (True) from the prediction tables."""
    N, n = X.shape
    kmax = _kmax(tab_n)
    qmax = q_limit(cutoff, kernel)
    qs = np.empty(kmax)
    act_t = np.empty(kmax, np.int64)
    act_w = np.empty(kmax)
    act_dw = np.empty(kmax)
    act_y = np.empty(kmax)
    x = np.empty(n)
    xt = np.empty(n)
    g = np.empty(n)
    dummy = np.empty((0, n))
    for i in range(N):
        for j in range(n):
            x[j] = X[i, j] / norm_in[j]
        predict_tab_point(
            x, norm_in, norm_out, tab_n, tab_c, tab_d, tab_lin, tab_D, tab_full, tab_order,
            tab_key, kernel, cutoff, qmax, jac, out_y[i], out_J[i] if jac else dummy, qs, act_t,
            act_w, act_dw, act_y, xt, g,
        )  # fmt: skip
