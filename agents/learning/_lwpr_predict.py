"""LWPR's prediction, its confidence and Jacobian, compiled (numba, ``@njit(cache=True)``).

Private module: :class:`agents.learning.lwpr.LWPR` calls :func:`predict_batch` over the RF
arrays (``predict_conf``) and, for ``predict`` / ``predict_J``, :func:`build_tables` once per
model change and then :func:`predict_tab_batch` over the contiguous prediction tables; the
planner's fused kernels (:mod:`agents.learning._composite_kernels`) call
:func:`predict_tab_point` per point. Kept apart from the update
(:mod:`agents.learning._lwpr_update`): nothing here changes a statistic, only the cached local
slopes are refreshed (§3.6, §3.7). The array layout and the activation both use are in
:mod:`agents.learning._lwpr_common`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._lwpr_common import (
    BETA,
    BETA0,
    FULL,
    MEAN_X,
    N_DATA,
    NREG,
    SLOPE,
    SLOPE_OK,
    SS_S2,
    SSP,
    SUM_ECV2,
    SUM_W,
    TRUST,
    C,
    D,
    P,
    U,
    _kernel,
    _n_used,
    _quad,
    _quad_limited,
    q_limit,
)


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
#   tab_same (n_out,) int               1 if output d has output d − 1's RFs (the same centres,
#                                       metrics and trust: every table above but tab_lin
#                                       equal), so d reuses d − 1's activations
#   tab_lt   (n_out, 2 n + 1, T)        tab_lin transposed (t contiguous): the local models of
#                                       all RFs at once, vectorised, where most are active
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
    tab_same = _same_tables(tab_n, tab_c, tab_d, tab_D, tab_full)
    tab_lt = np.zeros((n_out, 2 * n + 1, T))
    for d in range(n_out):
        for t in range(tab_n[d]):
            for i in range(2 * n + 1):
                tab_lt[d, i, t] = tab_lin[d, t, i]
    return tab_n, tab_c, tab_d, tab_lin, tab_D, tab_full, tab_order, tab_key, tab_same, tab_lt


@njit(cache=True)
def _same_tables(tab_n, tab_c, tab_d, tab_D, tab_full):
    """``tab_same`` (see the layout above): 1 where output d's RFs are output d − 1's.

    Compares the centres and metrics element by element; the window tables are a function of
    these per output (:func:`_window_tables`), so they are then equal too.
    """
    n_out = tab_n.shape[0]
    same = np.zeros(n_out, np.int64)
    for d in range(1, n_out):
        if (
            tab_n[d] == tab_n[d - 1]
            and np.array_equal(tab_c[d], tab_c[d - 1])
            and np.array_equal(tab_d[d], tab_d[d - 1])
            and np.array_equal(tab_D[d], tab_D[d - 1])
            and np.array_equal(tab_full[d], tab_full[d - 1])
        ):
            same[d] = 1
    return same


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
def _local_model(d, t, x, tab_lin):
    """beta0 + slope · (x − mean_x) of RF t of output d (tab_lin), summed over j in order."""
    n = x.shape[0]
    yk = tab_lin[d, t, TAB_BETA0]
    for j in range(n):
        yk += tab_lin[d, t, TAB_SLOPE + j] * (x[j] - tab_lin[d, t, TAB_SLOPE + n + j])
    return yk


@njit(cache=True, inline="always")
def _local_models(d, x, tab_lt, T, ys):
    """``ys[t]`` = beta0 + slope · (x − mean_x) of every RF t < T of output d (tab_lt)."""
    n = x.shape[0]
    for t in range(T):
        ys[t] = tab_lt[d, TAB_BETA0, t]
    for j in range(n):
        xj = x[j]
        for t in range(T):
            ys[t] += tab_lt[d, TAB_SLOPE + j, t] * (xj - tab_lt[d, TAB_SLOPE + n + j, t])


@njit(cache=True, inline="always")
def predict_tab_point(
    x, norm_in, norm_out, tab_n, tab_c, tab_d, tab_lin, tab_D, tab_full, tab_order, tab_key,
    tab_same, tab_lt, kernel, cutoff, qmax, jac, out_y, out_J, qs, act_t, act_w, act_dw, act_y,
    xt, g,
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
    inside it, with the same q per RF and the same sums in RF order. An output with the
    previous output's RFs (``tab_same``, e.g. every output of a model whose metrics are not
    learned) reuses that output's activations and only evaluates its own local models. Where
    at least half the RFs are candidates, their local models are evaluated for all RFs at
    once (:func:`_local_models`: a vectorised loop over t instead of one dot product per RF,
    whose additions wait on each other; the same additions per RF, in the same order).
    """
    n = x.shape[0]
    cnt = 0
    for d in range(tab_n.shape[0]):
        if tab_same[d]:
            # output d − 1's RFs: its activations act_*[:cnt] hold for d, only the local
            # models differ; the sums run over the same RFs in the same order
            W = 0.0
            S = 0.0
            every = 2 * cnt >= tab_n[d]
            if every:
                _local_models(d, x, tab_lt, tab_n[d], act_y)
            for a in range(cnt):
                t = act_t[a]
                # t >= a: compacting in place reads ahead of the writes
                yk = act_y[t] if every else _local_model(d, t, x, tab_lin)
                act_y[a] = yk
                W += act_w[a]
                S += act_w[a] * yk
            _predict_tail(
                d, x, norm_in, norm_out, tab_c, tab_d, tab_lin, tab_D, tab_full, jac, out_y,
                out_J, act_t, act_w, act_dw, act_y, xt, g, cnt, W, S,
            )  # fmt: skip
            continue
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
                    yk = _local_model(d, t, x, tab_lin)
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
        every = 2 * nc >= T
        if every:
            _local_models(d, x, tab_lt, T, act_y)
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
                # t >= cnt: compacting in place reads ahead of the writes
                yk = act_y[t] if every else _local_model(d, t, x, tab_lin)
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
    tab_same, tab_lt, kernel, cutoff, jac, out_y, out_J,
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
            tab_key, tab_same, tab_lt, kernel, cutoff, qmax, jac, out_y[i],
            out_J[i] if jac else dummy, qs, act_t,
            act_w, act_dw, act_y, xt, g,
        )  # fmt: skip
