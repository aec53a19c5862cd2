"""Time the hybrid iLQR: one iteration (with a breakdown) and a full solve.

Synthetic problem of the size of the brachiation task: 3 phases of 300 + 80 + 80 knots
(460 in all), n_x = 8, n_u = 2, Δt = 0.01 s. The plant is a chain of four pendulums with
spring couplings whose stiffness is the second (lower-bounded) control — a variable-stiffness
actuator like the brachiator's MACCEPA — and a torque on the second pendulum as the first
control. Each switch reverses the chain (a linear, non-trivial Γ), like the brachiator's
re-labelling at a grasp. Dynamics are numba-batched so that, as for the real robot, the
batched ``linearize`` of 500 states costs well under 1 ms.

Run::

    . .venv/bin/activate && python benchmarks/bench_ilqr.py [--repeat 20] [--temporal]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from numba import njit

from agents.control.costs import QuadraticPointCost, QuadraticRunningCost
from agents.control.ilqr import ILQRSettings, backward_pass, line_search, linearize, rollout, solve
from agents.control.ocp import HybridProblem, LinearTransition, Phase, Switch

N_PEND = 4
G_L = 9.81  # g / l [1/s²]
DAMP = 0.3  # [1/s]
K0 = 2.0  # base coupling stiffness [1/s²]


@njit(cache=True)
def _chain_f(x, u):  # pragma: no cover - compiled
    n = x.shape[0]
    out = np.empty((n, 2 * N_PEND))
    for i in range(n):
        k = K0 + u[i, 1]
        for p in range(N_PEND):
            c = 0.0
            if p > 0:
                c += x[i, p - 1] - x[i, p]
            if p < N_PEND - 1:
                c += x[i, p + 1] - x[i, p]
            acc = -G_L * math.sin(x[i, p]) - DAMP * x[i, N_PEND + p] + k * c
            if p == 1:
                acc += u[i, 0]
            out[i, p] = x[i, N_PEND + p]
            out[i, N_PEND + p] = acc
    return out


@njit(cache=True)
def _chain_linearize(x, u):  # pragma: no cover - compiled
    n = x.shape[0]
    nx = 2 * N_PEND
    f = _chain_f(x, u)
    fx = np.zeros((n, nx, nx))
    fu = np.zeros((n, nx, 2))
    for i in range(n):
        k = K0 + u[i, 1]
        for p in range(N_PEND):
            r = N_PEND + p
            fx[i, p, r] = 1.0
            c = 0.0
            if p > 0:
                c += x[i, p - 1] - x[i, p]
                fx[i, r, p - 1] += k
                fx[i, r, p] -= k
            if p < N_PEND - 1:
                c += x[i, p + 1] - x[i, p]
                fx[i, r, p + 1] += k
                fx[i, r, p] -= k
            fx[i, r, p] += -G_L * math.cos(x[i, p])
            fx[i, r, r] = -DAMP
            fu[i, r, 1] = c
        fu[i, N_PEND + 1, 0] = 1.0
    return f, fx, fu


class ChainDynamics:
    """Chain of four pendulums with a torque and a coupling-stiffness command."""

    n_x = 2 * N_PEND
    n_u = 2

    def f(self, x, u):
        """State derivative, batched: ``x`` (N, 8), ``u`` (N, 2) -> (N, 8)."""
        return _chain_f(x, u)

    def linearize(self, x, u):
        """``(f, f_x, f_u)`` at every row of ``x`` (N, 8) and ``u`` (N, 2)."""
        return _chain_linearize(x, u)

    def f_x(self, x, u):
        """State Jacobian ``∂f/∂x``, (N, 8, 8)."""
        return _chain_linearize(x, u)[1]

    def f_u(self, x, u):
        """Control Jacobian ``∂f/∂u``, (N, 8, 2)."""
        return _chain_linearize(x, u)[2]


def chain_problem(n_steps=(300, 80, 80), dt=0.01) -> HybridProblem:
    """The synthetic 3-phase benchmark problem."""
    dyn = ChainDynamics()
    nx = dyn.n_x
    # reversal of the chain with a sign flip (a permutation-like, non-trivial Γ)
    perm = np.zeros((nx, nx))
    for p in range(N_PEND):
        perm[p, N_PEND - 1 - p] = -1.0
        perm[N_PEND + p, 2 * N_PEND - 1 - p] = -1.0
    trans = LinearTransition(perm)
    R = np.diag([1e-2, 1e-2])
    run = QuadraticRunningCost(np.diag([1e-2] * N_PEND + [1e-3] * N_PEND), R, name="effort")
    targets = [
        np.array([0.0, 0.9, 0.9, 0.0, 0.0, 0.0, 0.0, 0.0]),
        np.array([0.0, -0.6, 0.6, 0.0, 0.0, 0.0, 0.0, 0.0]),
        np.array([0.5, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]),
    ]
    W = np.diag([100.0] * N_PEND + [1.0] * N_PEND)
    phases = [Phase(dyn, run, n, dt, name=f"phase{j}") for j, n in enumerate(n_steps)]
    switches = [Switch(trans, QuadraticPointCost(W, targets[j], name="target")) for j in range(2)]
    return HybridProblem(
        phases,
        switches,
        QuadraticPointCost(W, targets[2], name="target"),
        np.zeros(nx),
        u_min=np.array([-3.0, 0.0]),
        u_max=np.array([3.0, 4.0]),
    )


def _ms(v: float) -> str:
    return f"{1e3 * v:7.3f} ms"


def main() -> None:
    """Run the benchmark and print the timings."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=20, help="repeats of the single-step timings")
    ap.add_argument("--max-iter", type=int, default=200, help="iterations of the full solve")
    ap.add_argument("--temporal", action="store_true", help="also time optimise_durations")
    args = ap.parse_args()

    problem = chain_problem()
    settings = ILQRSettings(max_iter=args.max_iter, warn=False)
    M = sum(problem.n_steps)
    print(
        f"problem: {problem.n_phases} phases, knots {problem.n_steps} (M = {M}), "
        f"n_x = {problem.n_x}, n_u = {problem.n_u}, {len(settings.alphas)} line-search steps"
    )

    # warm up the JIT caches
    u0 = np.zeros((M, 2))
    u0[:, 1] = 1.0
    solve(problem, u0, ILQRSettings(max_iter=2, warn=False))

    # --- single steps, repeated, at an intermediate nominal ----------------------------
    mid = solve(problem, u0, ILQRSettings(max_iter=10, warn=False))
    traj = rollout(problem, mid.u_stacked).trajectory(0)
    f = problem.phases[0].dynamics
    xs = np.concatenate([x[:-1] for x in traj.x])
    t_dyn = _best(lambda: f.linearize(xs, traj.u_stacked), args.repeat)
    t_lin = _best(lambda: linearize(problem, traj), args.repeat)
    lin = linearize(problem, traj)
    t_bw = _best(
        lambda: backward_pass(lin, traj.u_stacked, problem.u_min, problem.u_max, 1e-3, settings),
        args.repeat,
    )
    bp = backward_pass(lin, traj.u_stacked, problem.u_min, problem.u_max, 1e-3, settings)
    t_ls = _best(lambda: line_search(problem, traj, bp, settings), args.repeat)
    t_roll1 = _best(lambda: rollout(problem, traj.u_stacked), args.repeat)
    print(f"\none iteration (best of {args.repeat}):")
    print(f"  dynamics.linearize of {M} states  {_ms(t_dyn)}")
    print(f"  linearize (dynamics + costs)     {_ms(t_lin)}")
    print(f"  backward pass (numba, box QP)    {_ms(t_bw)}")
    print(f"  line search ({len(settings.alphas)} α, one batch)   {_ms(t_ls)}")
    print(f"  (open-loop rollout, 1 member     {_ms(t_roll1)})")
    print(f"  total                            {_ms(t_lin + t_bw + t_ls)}")

    # --- full solve ---------------------------------------------------------------------
    t0 = time.perf_counter()
    res = solve(problem, u0, settings)
    wall = time.perf_counter() - t0
    h = res.history
    tl = np.array([r.t_linearize for r in h])
    tb = np.array([r.t_backward for r in h])
    ts = np.array([r.t_line_search for r in h])
    print(f"\nfull solve: {res.message}; nit = {res.nit}, J = {res.cost:.6g}, wall {wall:.3f} s")
    print(
        f"  per iteration (mean): linearize {_ms(tl.mean())}, backward {_ms(tb.mean())}, "
        f"line search {_ms(ts.mean())}, total {_ms((tl + tb + ts).mean())}"
    )
    print(f"  per iteration (wall / nit): {_ms(wall / max(res.nit, 1))}")
    n_sat = sum(
        int(np.sum((u <= problem.u_min + 1e-9) | (u >= problem.u_max - 1e-9))) for u in res.u
    )
    print(f"  saturated control entries: {n_sat} of {2 * M}")

    if args.temporal:
        from agents.control.temporal import TemporalSettings, optimise_durations

        t0 = time.perf_counter()
        tr = optimise_durations(problem, u0, settings, TemporalSettings())
        wall = time.perf_counter() - t0
        print(
            f"\ntemporal optimisation: {tr.message}; outer {tr.n_outer}, inner solves "
            f"{tr.n_inner_solves}, wall {wall:.3f} s"
        )
        print(
            f"  J {tr.cost_history[0]:.6g} -> {tr.cost_history[-1]:.6g}; "
            f"durations {np.round(tr.durations_initial, 3)} -> {np.round(tr.durations_final, 3)}"
        )


def _best(fn, repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


if __name__ == "__main__":
    main()
