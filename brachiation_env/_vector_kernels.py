"""The compiled step of the batched environment: N brachiators advanced in one call (numba).

:func:`vector_step` is :meth:`brachiation_env.env.BrachiationEnv.step` for every active row
at once, written with the same floating-point operations in the same order (the integrator
is the env's own :func:`brachiation_env._kernels.step_into`; ``math.sin``/``math.cos`` are
the C library's in both; distances are ``sqrt(dx² + dy²)`` in both), so a batched step is
bitwise equal to N single steps (``tests/test_vector_env.py``). What the kernel does not do
(resets, random draws of a plant's effects, info dictionaries) stays in
:mod:`brachiation_env.vector`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._kernels import maccepa, step_into
from .params import N_PACKED, P_L1, P_L2, P_TE1, P_TE2

#: Outcome codes of one row's step (``code``).
NO_GRASP, MISSED, GRASPED, LAST_GRASPED, DIVERGED = 0, 1, 2, 3, 4

_JIT = {"cache": True, "nogil": True, "fastmath": False}


@njit(**_JIT, inline="always")
def _gripper(x, l1, l2):  # pragma: no cover - compiled
    """Free gripper (x, y) [m] in the held bar's frame (the env's ``_gripper``)."""
    q1 = x[0]
    q12 = x[0] + x[1]
    return l1 * math.sin(q1) + l2 * math.sin(q12), -l1 * math.cos(q1) - l2 * math.cos(q12)


@njit(**_JIT, inline="always")
def _target(x, l1, l2, interval, q0, q1w, q2, q3):  # pragma: no cover - compiled
    """(position, velocity) target cost terms (the env's ``_target_cost``)."""
    q1, q12, dq1, w = x[0], x[0] + x[1], x[2], x[2] + x[3]
    s1, c1, s12, c12 = math.sin(q1), math.cos(q1), math.sin(q12), math.cos(q12)
    ex = l1 * s1 + l2 * s12 - interval
    ey = -l1 * c1 - l2 * c12
    vx = l1 * c1 * dq1 + l2 * c12 * w
    vy = l1 * s1 * dq1 + l2 * s12 * w
    return q0 * ex * ex + q1w * ey * ey, q2 * vx * vx + q3 * vy * vy


@njit(**_JIT)
def state_norm(x):  # pragma: no cover - compiled
    """‖x‖₂ of the 8-dim state as the env computes it (left-to-right sum of squares)."""
    s = 0.0
    for i in range(x.shape[0]):
        s += x[i] * x[i]
    return math.sqrt(s)


@njit(**_JIT)
def vector_step(  # pragma: no cover - compiled
    state, action, u, u_act, packed, torque, phase, steps, time, active,
    intervals, subsystem, reseat_q, config, weights,
    obs, pre, code, grasp_dist, post, costs, terminal_cost, reward, terminated, truncated,
):  # fmt: skip
    """One control interval of every active row (``active[n]``), in place.

    Args (per row ``n`` unless said otherwise):
        state: (N, 8) state, updated (unchanged on divergence). action: (N, n_act) float64,
            the clipped-or-not action (only entry 2 is read: the grasp command).
        u, u_act: (N, 2) commanded and applied commands [rad] (equal without plant effects).
        packed: (N, 2, N_PACKED) parameters of subsystem 1 and 2. torque: (N, 2) external
            torques averaged over this step (0 without pulses).
        phase, steps: (N,) int64, time: (N,) float64; updated.
        intervals: (K,) bar intervals; subsystem: (K,) 0/1 index of each phase's subsystem;
            reseat_q: (N, K, 2) the ideal grasp posture of each phase's target bar.
        config: (dt, substeps, rk4, commanded, tolerance, reseat, max_steps, bound, n_phases).
        weights: (effort0, effort1, tension, terminal q0..q3, via q0..q3).
    Outputs: obs (N, 11) without sensor noise; pre (N, 8) the integrated state before any
        transition; code (N,) one of the outcome codes; grasp_dist (N,) the distance of a
        grasp attempt; post (N, 3) gripper (x, y) and distance to the target after the step;
        costs (N, 6) effort, tension, grasp position/velocity, truncation position/velocity;
        terminal_cost, reward (N,); terminated, truncated (N,) bool (the env's own limit).
    """
    dt, substeps, rk4 = config[0], int(config[1]), config[2] != 0.0
    commanded, tol, do_reseat = config[3] != 0.0, config[4], config[5] != 0.0
    max_steps, bound, n_phases = int(config[6]), config[7], int(config[8])
    w0, w1, wt = weights[0], weights[1], weights[2]
    scratch = np.empty((5, 8))
    dummy = np.empty((0, 0))
    new = np.empty(8)
    p = np.empty(N_PACKED)
    frac_den = max(1, n_phases - 1)
    for n in range(state.shape[0]):
        if not active[n]:
            continue
        j = phase[n]
        pk = packed[n, subsystem[j]]
        if torque[n, 0] != 0.0 or torque[n, 1] != 0.0:
            p[:] = pk
            p[P_TE1] = torque[n, 0]
            p[P_TE2] = torque[n, 1]
            step_into(state[n], u_act[n], p, dt, substeps, rk4, new, scratch, dummy)
        else:
            step_into(state[n], u_act[n], pk, dt, substeps, rk4, new, scratch, dummy)
        time[n] += dt
        steps[n] += 1
        pre[n] = new
        x = state[n]
        l1, l2 = pk[P_L1], pk[P_L2]
        for k in range(6):
            costs[n, k] = 0.0
        terminated[n] = False
        truncated[n] = False
        grasp_dist[n] = 0.0
        if not state_norm(new) <= bound:  # "state bound": keep the pre-step state
            code[n] = DIVERGED
            rx, ry = _gripper(x, l1, l2)
            dx = rx - intervals[j]
            post[n, 0], post[n, 1], post[n, 2] = rx, ry, math.sqrt(dx * dx + ry * ry)
            tp, tv = _target(
                x, l1, l2, intervals[j], weights[3], weights[4], weights[5], weights[6]
            )
            terminal_cost[n] = tp + tv
            reward[n] = -1e6
            terminated[n] = True
        else:
            tension = maccepa(x[1], x[4], x[5], pk)[2]
            effort = (w0 * u[n, 0] * u[n, 0] + w1 * u[n, 1] * u[n, 1]) * dt
            tension_cost = wt * tension * tension * dt
            costs[n, 0], costs[n, 1] = effort, tension_cost
            total = effort + tension_cost
            rx, ry = _gripper(new, l1, l2)
            dx = rx - intervals[j]
            dist = math.sqrt(dx * dx + ry * ry)
            attempt = action[n, 2] > 0.0 if commanded else dist <= tol
            code[n] = NO_GRASP
            for i in range(8):
                state[n, i] = new[i]
            if attempt:
                grasp_dist[n] = dist
                if dist <= tol:
                    if j == n_phases - 1:
                        code[n] = LAST_GRASPED
                        gp, gv = _target(
                            new,
                            l1,
                            l2,
                            intervals[j],
                            weights[3],
                            weights[4],
                            weights[5],
                            weights[6],
                        )
                        terminated[n] = True
                    else:
                        code[n] = GRASPED
                        gp, gv = _target(
                            new,
                            l1,
                            l2,
                            intervals[j],
                            weights[7],
                            weights[8],
                            weights[9],
                            weights[10],
                        )
                        if do_reseat:
                            new[0], new[1] = reseat_q[n, j, 0], reseat_q[n, j, 1]
                        # the transition Δ (hybrid.transition): Γ x, then q1 − π
                        state[n, 0] = (new[0] + new[1]) - math.pi
                        state[n, 1] = -new[1]
                        state[n, 2] = new[2] + new[3]
                        state[n, 3] = -new[3]
                        state[n, 4] = -new[4]
                        state[n, 5] = new[5]
                        state[n, 6] = -new[6]
                        state[n, 7] = new[7]
                        j += 1
                        phase[n] = j
                        pk = packed[n, subsystem[j]]
                        l1, l2 = pk[P_L1], pk[P_L2]
                        rx, ry = _gripper(state[n], l1, l2)
                        dx = rx - intervals[j]
                        dist = math.sqrt(dx * dx + ry * ry)
                    costs[n, 2], costs[n, 3] = gp, gv
                    total = total + gp
                    total = total + gv
                else:
                    code[n] = MISSED
            post[n, 0], post[n, 1], post[n, 2] = rx, ry, dist
            tp, tv = _target(
                state[n], l1, l2, intervals[j], weights[3], weights[4], weights[5], weights[6]
            )
            terminal_cost[n] = tp + tv
            if not terminated[n] and steps[n] >= max_steps:
                truncated[n] = True
                costs[n, 4], costs[n, 5] = tp, tv
                total = total + tp
                total = total + tv
            reward[n] = -total
        rx, ry = post[n, 0], post[n, 1]
        for i in range(8):
            obs[n, i] = state[n, i]
        obs[n, 8] = intervals[j] - rx
        obs[n, 9] = -ry
        obs[n, 10] = j / frac_den
