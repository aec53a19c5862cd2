"""Time the hybrid iLQR on the real brachiation problem (issue 3's benchmark).

1. One iLQR iteration of the 3-phase multi-phase problem, with a breakdown (linearisation,
   backward pass, line search), for the issue's ~460-knot configuration (300 + 80 + 80
   knots) with the paper's Euler step (eq. 12) and with RK4, and for the shipped 400 + 70 +
   70 RK4 problem. Timed on the iterations of a real solve (mean over iterations 5-60).
2. The full spatio-temporal multi-phase solve as the planner runs it: iLQR from the
   concatenated single-phase optima, temporal optimisation, regridding and the final
   polish (the singles themselves are timed separately).

Run::

    . .venv/bin/activate && python benchmarks/bench_plan.py [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
import warnings

import numpy as np

from agents.brachiation.planning import PlannerSettings, _optimise, plan_phase
from agents.brachiation.problem import (
    TaskSettings,
    initial_controls,
    multi_phase_problem,
    phase_kinds,
    phase_problem,
)
from agents.control.ilqr import ILQRSettings, solve
from brachiation_env.params import true_params


def time_iterations(problem, n_iter: int) -> dict[str, float]:
    """Mean per-iteration times [ms] over iterations 5..n_iter of a solve (an iteration whose
    backward pass fails re-linearises nothing, so the mean, not the median, is what a solve pays)."""
    u0 = initial_controls(problem, phase_kinds("multi"))
    res = solve(problem, u0, ILQRSettings(max_iter=n_iter, lambda_init=1e-3, warn=False))
    hist = res.history[5:] or res.history
    med = {
        k: 1e3 * float(np.mean([getattr(r, k) for r in hist]))
        for k in ("t_linearize", "t_backward", "t_line_search")
    }
    med["total"] = 1e3 * float(np.mean([r.t_total for r in hist]))
    return med


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer iterations, no full solve")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    params = true_params()
    # warm up the compiled kernels
    solve(
        multi_phase_problem(params, settings=TaskSettings(swing_up_steps=10, brachiation_steps=5)),
        None,
        ILQRSettings(max_iter=2, warn=False),
    )

    n_iter = 20 if args.quick else 60
    configs = [
        (
            "300+80+80 euler (eq. 12)",
            TaskSettings(swing_up_steps=300, brachiation_steps=80, integrator="euler"),
        ),
        ("300+80+80 rk4", TaskSettings(swing_up_steps=300, brachiation_steps=80, integrator="rk4")),
        ("400+70+70 rk4 (shipped)", TaskSettings()),
    ]
    print(
        f"one iLQR iteration of the 3-phase multi-phase problem [ms] (mean over iterations 5-{n_iter})"
    )
    print(
        f"{'problem':<28} {'knots':>6} {'linearize':>10} {'backward':>9} {'line search':>12} {'total':>7} {'goal':>6}"
    )
    for name, task in configs:
        pr = multi_phase_problem(params, settings=task)
        t = time_iterations(pr, n_iter)
        print(
            f"{name:<28} {sum(pr.n_steps):>6} {t['t_linearize']:>10.2f} {t['t_backward']:>9.2f} "
            f"{t['t_line_search']:>12.2f} {t['total']:>7.2f} {'<= 10':>6}"
        )
    if args.quick:
        return

    settings = PlannerSettings()
    fixed = dataclasses.replace(settings, optimise_time=False)
    task = TaskSettings()
    problem = multi_phase_problem(params, settings=task)
    t0 = time.perf_counter()
    inits = []
    for j in range(3):
        single = phase_problem(params, j, settings=task, n_steps=problem.phases[j].n_steps)
        inits.append(plan_phase(params, j, settings=fixed, problem=single).result.u[0])
    t_init = time.perf_counter() - t0
    t0 = time.perf_counter()
    plan = _optimise(problem, inits, settings, None)
    t_full = time.perf_counter() - t0
    tr = plan.temporal
    print()
    print("full spatio-temporal multi-phase solve (shipped problem, 540 knots):")
    print(f"  initial guesses (single phases, swing-up multi-start): {t_init:6.1f} s")
    print(
        f"  iLQR + temporal optimisation + regrid + polish:        {t_full:6.1f} s   (goal <= 30 s)"
    )
    print(
        f"    temporal: {tr.n_outer} outer steps, {tr.n_inner_solves} inner solves, {tr.wall_time:.1f} s; "
        f"J {tr.initial_result.cost:.3f} -> {tr.result.cost:.3f} -> regridded {plan.result.cost:.3f}"
    )
    print(
        f"    durations {np.round(tr.durations_initial, 3).tolist()} -> {np.round(tr.durations_final, 3).tolist()} s"
    )
    print(
        f"    planned distances to the bars [mm]: {np.round(1e3 * np.array(plan.distances), 2).tolist()}"
    )


if __name__ == "__main__":
    main()
