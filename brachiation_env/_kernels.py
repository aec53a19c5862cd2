"""Compiled per-state kernels of the brachiator dynamics (numba).

One implementation serves both the environment (one state per call, RK4) and the planner
(hundreds of states per call, f, f_x, f_u): the batched entry points loop over the leading
axis and call the per-state kernels. Equations: paper eqs. (3)-(7), (21)-(22); closed forms
and derivatives from SPEC §2-§4. Parameters arrive as the packed vector of
:meth:`brachiation_env.params.BrachiatorParams.packed`.

numba is used because the env takes one small step at a time (per-call overhead dominates
numpy there) and the planner needs f + f_x + f_u for ~500 states in well under 1 ms.

numba's on-disk cache does not notice changes to the kernels called from other modules: the
planner's kernels in ``agents/brachiation/_kernels.py`` compile these into their own code.
After editing this module, delete the ``*.nbi`` and ``*.nbc`` files in
``agents/brachiation/__pycache__/`` (or run with a fresh ``NUMBA_CACHE_DIR``), or the planner
keeps the old formulas (a mutation of ``maccepa_of`` here went unseen by the planner's costs
until then).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .params import (
    N_PACKED,
    P_A1,
    P_A2,
    P_B,
    P_C,
    P_CF1,
    P_CF2,
    P_D1,
    P_D2,
    P_G,
    P_I1,
    P_I2,
    P_KAPPA,
    P_L1,
    P_LC1,
    P_LC2,
    P_LS1,
    P_LS2,
    P_M1,
    P_M2,
    P_RD,
    P_TE1,
    P_TE2,
    P_VC,
)

_JIT = {"cache": True, "nogil": True, "fastmath": False}


@njit(**_JIT)
def maccepa(q2, qm1, qm2, p):  # pragma: no cover - compiled
    """MACCEPA torque, stiffness, tension and partials (SPEC §3), from the packed parameters.

    Returns (tau, K, F, dtau_dqm2, dF_dphi, d2F_dphi2), with phi = qm1 - q2.
    """
    return maccepa_of(q2, qm1, qm2, p[P_KAPPA], p[P_B], p[P_C], p[P_RD])


@njit(**_JIT, inline="always")
def maccepa_of(q2, qm1, qm2, kappa, b, c, rd):  # pragma: no cover - compiled
    """:func:`maccepa` from κ, B, C and r_d (e.g. the planner's cost kernels)."""
    phi = qm1 - q2
    sp, cp = math.sin(phi), math.cos(phi)
    bc = b * c
    a = math.sqrt(b * b + c * c - 2.0 * bc * cp)
    beta = rd * qm2 - (c - b)
    tau = kappa * bc * sp * (1.0 + beta / a)  # eq. (5): tau = A^T F
    k = kappa * bc * cp * (1.0 + beta / a) - kappa * (bc * sp) ** 2 * beta / (a * a * a)
    tension = kappa * (a + beta)
    dtau_dqm2 = kappa * rd * bc * sp / a
    df_dphi = kappa * bc * sp / a
    d2f_dphi2 = kappa * (bc * cp / a - (bc * sp) ** 2 / (a * a * a))
    return tau, k, tension, dtau_dqm2, df_dphi, d2f_dphi2


@njit(**_JIT)
def eval_state(x, u, p, fout, fx, fu, jac):  # pragma: no cover - compiled
    """f(x, u) into ``fout`` and, if ``jac``, f_x into ``fx`` and f_u into ``fu``.

    ``fx`` and ``fu`` must be zero outside the entries written here (the caller allocates
    them with zeros); only structurally non-zero entries are set. Beyond eq. (21)-(22): Coulomb
    friction ``−c_i tanh(q̇_i / v_c)`` on each joint, load-dependent servo bandwidths
    ``α_i / (1 + γ_i ℓ_i²)`` (ℓ_1 = τ, ℓ_2 = r_d F) and external joint torques; each term is
    skipped when its parameter is zero, so Table 1's model is computed as before (docs/plant.md).
    """
    q1, q2, dq1, dq2 = x[0], x[1], x[2], x[3]
    qm1, qm2, dqm1, dqm2 = x[4], x[5], x[6], x[7]
    m1, m2, i1, i2 = p[P_M1], p[P_M2], p[P_I1], p[P_I2]
    l1, lc1, lc2 = p[P_L1], p[P_LC1], p[P_LC2]
    d1, d2, g = p[P_D1], p[P_D2], p[P_G]
    a1, a2 = p[P_A1], p[P_A2]

    s1, c1 = math.sin(q1), math.cos(q1)
    s2, c2 = math.sin(q2), math.cos(q2)
    s12 = s1 * c2 + c1 * s2  # sin(q1 + q2) by angle addition (two trig calls fewer)
    c12 = c1 * c2 - s1 * s2

    # Inertia matrix (SPEC §2, eq. 21)
    k0 = m2 * l1 * lc2
    m22 = i2 + m2 * lc2 * lc2
    m12 = m22 + k0 * c2
    m11 = i1 + i2 + m1 * lc1 * lc1 + m2 * (l1 * l1 + lc2 * lc2) + 2.0 * k0 * c2
    det = m11 * m22 - m12 * m12
    inv11, inv12, inv22 = m22 / det, -m12 / det, m11 / det

    # Coriolis/centrifugal vector c = C dq, gravity, damping, MACCEPA torque
    h = k0 * s2
    cc1 = -h * (2.0 * dq1 * dq2 + dq2 * dq2)
    cc2 = h * dq1 * dq1
    g2 = m2 * g * lc2 * s12
    g1 = m1 * g * lc1 * s1 + m2 * g * l1 * s1 + g2
    tau, stiff, tension, dtau_dqm2, df_dphi, _ = maccepa(q2, qm1, qm2, p)
    b1 = -cc1 - g1 - d1 * dq1
    b2 = -cc2 - g2 - d2 * dq2 + tau
    # Coulomb friction -c tanh(dq / v_c) (SPEC-style formula in docs/plant.md) and its slope
    cf1, cf2 = p[P_CF1], p[P_CF2]
    dfr1 = dfr2 = 0.0
    if cf1 != 0.0:
        t = math.tanh(dq1 / p[P_VC])
        b1 -= cf1 * t
        dfr1 = cf1 * (1.0 - t * t) / p[P_VC]
    if cf2 != 0.0:
        t = math.tanh(dq2 / p[P_VC])
        b2 -= cf2 * t
        dfr2 = cf2 * (1.0 - t * t) / p[P_VC]
    te1, te2 = p[P_TE1], p[P_TE2]  # external torque pulses (env only)
    if te1 != 0.0:
        b1 += te1
    if te2 != 0.0:
        b2 += te2
    ddq1 = inv11 * b1 + inv12 * b2
    ddq2 = inv12 * b1 + inv22 * b2

    # load-dependent servo bandwidth alpha_i / (1 + gamma_i l_i^2), l1 = tau, l2 = r_d F
    ls1, ls2 = p[P_LS1], p[P_LS2]
    da1 = da2 = 0.0  # d alpha_i / d l_i
    load2 = p[P_RD] * tension
    if ls1 != 0.0:
        den = 1.0 + ls1 * tau * tau
        da1 = -a1 * 2.0 * ls1 * tau / (den * den)
        a1 = a1 / den
    if ls2 != 0.0:
        den = 1.0 + ls2 * load2 * load2
        da2 = -a2 * 2.0 * ls2 * load2 / (den * den)
        a2 = a2 / den

    fout[0] = dq1
    fout[1] = dq2
    fout[2] = ddq1
    fout[3] = ddq2
    fout[4] = dqm1
    fout[5] = dqm2
    # Servo dynamics, eq. (4)/(22): ddqm = -alpha^2 (qm - u) - 2 alpha dqm
    fout[6] = -a1 * a1 * (qm1 - u[0]) - 2.0 * a1 * dqm1
    fout[7] = -a2 * a2 * (qm2 - u[1]) - 2.0 * a2 * dqm2
    if not jac:
        return

    fx[0, 2] = 1.0
    fx[1, 3] = 1.0
    fx[4, 6] = 1.0
    fx[5, 7] = 1.0
    fx[6, 4] = -a1 * a1
    fx[6, 6] = -2.0 * a1
    fx[7, 5] = -a2 * a2
    fx[7, 7] = -2.0 * a2
    fu[6, 0] = a1 * a1
    fu[7, 1] = a2 * a2
    if da1 != 0.0:
        # d f6 / d alpha1 * d alpha1 / d tau * d tau / d(q2, qm1, qm2) = (-K, K, dtau/dqm2)
        ga = (-2.0 * a1 * (qm1 - u[0]) - 2.0 * dqm1) * da1
        fx[6, 1] += -ga * stiff
        fx[6, 4] += ga * stiff
        fx[6, 5] += ga * dtau_dqm2
    if da2 != 0.0:
        # l2 = r_d F, dF / d(q2, qm1, qm2) = (-dF/dphi, dF/dphi, kappa r_d)
        ga = (-2.0 * a2 * (qm2 - u[1]) - 2.0 * dqm2) * da2 * p[P_RD]
        fx[7, 1] += -ga * df_dphi
        fx[7, 4] += ga * df_dphi
        fx[7, 5] += ga * p[P_KAPPA] * p[P_RD]

    # d(ddq)/dx = M^-1 (db/dx - dM/dx ddq)  (SPEC §4); only q2 enters M.
    gc12 = m2 * g * lc2 * c12
    dg1_dq1 = m1 * g * lc1 * c1 + m2 * g * l1 * c1 + gc12
    hc = k0 * c2
    # db/dq1
    db1 = -dg1_dq1
    db2 = -gc12
    fx[2, 0] = inv11 * db1 + inv12 * db2
    fx[3, 0] = inv12 * db1 + inv22 * db2
    # db/dq2 - dM/dq2 ddq
    dm11 = -2.0 * h
    dm12 = -h
    db1 = hc * (2.0 * dq1 * dq2 + dq2 * dq2) - gc12 - (dm11 * ddq1 + dm12 * ddq2)
    db2 = -hc * dq1 * dq1 - gc12 - stiff - dm12 * ddq1
    fx[2, 1] = inv11 * db1 + inv12 * db2
    fx[3, 1] = inv12 * db1 + inv22 * db2
    # db/ddq1
    db1 = 2.0 * h * dq2 - d1 - dfr1
    db2 = -2.0 * h * dq1
    fx[2, 2] = inv11 * db1 + inv12 * db2
    fx[3, 2] = inv12 * db1 + inv22 * db2
    # db/ddq2
    db1 = 2.0 * h * (dq1 + dq2)
    db2 = -d2 - dfr2
    fx[2, 3] = inv11 * db1 + inv12 * db2
    fx[3, 3] = inv12 * db1 + inv22 * db2
    # db/dqm1 = [0, K], db/dqm2 = [0, dtau/dqm2]
    fx[2, 4] = inv12 * stiff
    fx[3, 4] = inv22 * stiff
    fx[2, 5] = inv12 * dtau_dqm2
    fx[3, 5] = inv22 * dtau_dqm2


@njit(**_JIT)
def f_batch(x, u, p, out):  # pragma: no cover - compiled
    """f for every row of ``x`` (N, 8) and ``u`` (N, 2) into ``out`` (N, 8)."""
    dummy_x = np.empty((0, 0))
    for n in range(x.shape[0]):
        eval_state(x[n], u[n], p, out[n], dummy_x, dummy_x, False)


@njit(**_JIT)
def linearize_batch(x, u, p, out, fx, fu):  # pragma: no cover - compiled
    """f, f_x, f_u for every row; ``fx`` (N, 8, 8) and ``fu`` (N, 8, 2) must be zeroed."""
    for n in range(x.shape[0]):
        eval_state(x[n], u[n], p, out[n], fx[n], fu[n], True)


@njit(**_JIT)
def step_into(x, u, p, dt, substeps, rk4, out, scratch, dummy):  # pragma: no cover - compiled
    """One RK4 (``rk4``) or explicit-Euler step of one state into ``out``, zero-order-hold u.

    ``scratch`` is a caller-provided (5, 8) work array, so nothing is allocated per step.
    With one substep, ``scratch[0]`` holds f(x, u) afterwards, as :func:`eval_state` computes it
    (the first stage; the learned model's fused rollout reads its features from there).
    """
    h = dt / substeps
    n = x.shape[0]
    k1, k2, k3, k4, tmp = scratch[0], scratch[1], scratch[2], scratch[3], scratch[4]
    for i in range(n):
        out[i] = x[i]
    for _ in range(substeps):
        eval_state(out, u, p, k1, dummy, dummy, False)
        if not rk4:  # eq. (12)
            for i in range(n):
                out[i] += h * k1[i]
            continue
        for i in range(n):
            tmp[i] = out[i] + 0.5 * h * k1[i]
        eval_state(tmp, u, p, k2, dummy, dummy, False)
        for i in range(n):
            tmp[i] = out[i] + 0.5 * h * k2[i]
        eval_state(tmp, u, p, k3, dummy, dummy, False)
        for i in range(n):
            tmp[i] = out[i] + h * k3[i]
        eval_state(tmp, u, p, k4, dummy, dummy, False)
        for i in range(n):
            out[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@njit(**_JIT)
def rk4_step(x, u, p, dt, substeps, out):  # pragma: no cover - compiled
    """Classical RK4 over ``dt`` with ``substeps`` equal substeps, zero-order-hold u."""
    step_into(x, u, p, dt, substeps, True, out, np.empty((5, x.shape[0])), np.empty((0, 0)))


@njit(**_JIT)
def euler_step(x, u, p, dt, substeps, out):  # pragma: no cover - compiled
    """Explicit Euler (eq. 12) over ``dt`` with ``substeps`` equal substeps."""
    step_into(x, u, p, dt, substeps, False, out, np.empty((5, x.shape[0])), np.empty((0, 0)))


@njit(**_JIT)
def step_batch(x, u, p, dt, substeps, rk4, out):  # pragma: no cover - compiled
    """One RK4 (``rk4``) or Euler step for every row of ``x``/``u`` into ``out``."""
    scratch = np.empty((5, x.shape[1]))
    dummy = np.empty((0, 0))
    for n in range(x.shape[0]):
        step_into(x[n], u[n], p, dt, substeps, rk4, out[n], scratch, dummy)


#: Entry after the packed parameters of the history kernels below: the delay d (as a float)
#: of the command that drives the step, 0 for the current command (the history only carried).
P_HIST_DELAY = N_PACKED


@njit(**_JIT, inline="always")
def _applied(x, u, p, a):  # pragma: no cover - compiled
    """The command ``a`` that drives a history state's step: ``u`` or ``u_{k-d}``."""
    d = int(p[P_HIST_DELAY])
    if d == 0:
        a[0], a[1] = u[0], u[1]
    else:
        i = x.shape[0] - 2 * d
        a[0], a[1] = x[i], x[i + 1]


@njit(**_JIT)
def step_hist_into(x, u, p, dt, substeps, rk4, out, scratch, dummy):  # pragma: no cover - compiled
    """:func:`step_into` on ``x = (state (8), u_{k-h}, ..., u_{k-1})``; the history shifts in u.

    The compiled :class:`agents.control.history.CommandHistory` (delay ``p[P_HIST_DELAY]``).
    ``scratch`` is (5, len(x)); the step of the 8 states uses its first 8 columns, so the applied
    command sits in row 4's next two (no allocation per call).
    """
    a = scratch[4, 8:10]
    _applied(x, u, p, a)
    step_into(x[:8], a, p, dt, substeps, rk4, out[:8], scratch, dummy)
    n = x.shape[0]
    for i in range(8, n - 2):
        out[i] = x[i + 2]
    out[n - 2], out[n - 1] = u[0], u[1]


@njit(**_JIT)
def eval_state_hist(x, u, p, fout, fx, fu, jac):  # pragma: no cover - compiled
    """:func:`eval_state` on a history state: zero rate of the history rows.

    The applied command is held in ``fout[8:10]`` (not written by the 8-state evaluation, zeroed
    after it), so nothing is allocated per call.
    """
    a = fout[8:10]
    _applied(x, u, p, a)
    eval_state(x[:8], a, p, fout[:8], fx[:8, :8], fu[:8, :], jac)
    n = x.shape[0]
    for i in range(8, n):
        fout[i] = 0.0
    d = int(p[P_HIST_DELAY])
    if jac and d != 0:
        j = n - 2 * d
        for i in range(8):
            fx[i, j], fx[i, j + 1] = fu[i, 0], fu[i, 1]
            fu[i, 0] = fu[i, 1] = 0.0
