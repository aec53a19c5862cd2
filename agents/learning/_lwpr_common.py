"""What LWPR's compiled update and prediction share: the RF array layout and the activation.

Private module of :mod:`agents.learning.lwpr`, whose class :class:`~agents.learning.lwpr.LWPR`
owns the arrays and validates every input before calling the kernels of
:mod:`agents.learning._lwpr_update` (training) and :mod:`agents.learning._lwpr_predict`
(prediction). Both work in place on one "structure of arrays" layout (one slot per receptive
field, RF), so its field indices live here, with the activation w(q), q = xtᵀ D xt, that both
evaluate the same way (bit for bit):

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
references ("§3.x") follow the reference library's update step (docs/lwpr.md); the paper
is Vijayakumar, D'Souza & Schaal (2005), Neural Computation 17.

numba's on-disk cache does not notice changes to the kernels called from other modules: after
editing this module, delete the ``*.nbi`` and ``*.nbc`` files in ``agents/learning/__pycache__/``
so the kernels that inline these helpers are rebuilt.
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
