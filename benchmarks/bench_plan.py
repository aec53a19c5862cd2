"""Time the hybrid iLQR on the real brachiation problem.

1. One iLQR iteration of the 3-phase multi-phase problem, with a breakdown (linearisation,
   backward pass, line search), for a ~460-knot configuration (300 + 80 + 80
   knots) with the paper's Euler step (eq. 12) and with RK4, and for the shipped 400 + 70 +
   70 RK4 problem. Timed on the iterations of a real solve (mean over iterations 5-60).
   Then the same iteration on the composite model (nominal + LWPR residual per phase;
   goal <= 3x the nominal one).
2. The planner: the fixed-horizon swing-up and lone brachiation by multi-start
   (J, starts, wall time), and the default multi-phase plan end to end (multi-start,
   duration search, temporal optimisation, the single-phase comparison).

Run::

    . .venv/bin/activate && python benchmarks/bench_plan.py [--quick]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from agents.brachiation.planning import PlannerSettings, plan_multi, plan_phase
from agents.brachiation.problem import (
    TaskSettings,
    initial_controls,
    multi_phase_problem,
    phase_kinds,
)
from agents.control.ilqr import ILQRSettings, solve
from agents.control.multistart import MultiStartSettings
from brachiation_env.params import true_params


class Counter:
    """Counts the planner's solves (its ``on_solve`` hook)."""

    def __init__(self) -> None:
        self.n = 0

    def update(self) -> None:
        """Count one solve."""
        self.n += 1


def time_iterations(problem, n_iter: int) -> dict[str, float]:
    """Mean per-iteration times [ms] over iterations 5..n_iter of a solve.

    An iteration whose backward pass fails re-linearises nothing, so the mean, not the
    median, is what a solve pays.
    """
    u0 = initial_controls(problem, phase_kinds("multi"))
    res = solve(problem, u0, ILQRSettings(max_iter=n_iter, lambda_init=1e-3, warn=False))
    hist = res.history[5:] or res.history
    med = {
        k: 1e3 * float(np.mean([getattr(r, k) for r in hist]))
        for k in ("t_linearize", "t_backward", "t_line_search")
    }
    med["total"] = 1e3 * float(np.mean([r.t_total for r in hist]))
    med["rollouts"] = float(np.mean([r.n_rollouts for r in hist]))
    return med


def paired_iterations(
    nominal, problem, n_iter: int, rounds: int = 5
) -> tuple[dict[str, float], dict[str, float], list[float]]:
    """:func:`time_iterations` of ``nominal`` and ``problem`` alternately, ``rounds`` times.

    Returns the median over rounds of each time of either problem and the ratio of the
    totals per round. Why: this VM's speed drifts by up to 1.5x within a minute, so a ratio
    of two timings taken one after the other measured the drift as much as the models (one
    sequential pair: 2.43x, the next 3.63x, with the same code).
    """
    t_nom: list[dict[str, float]] = []
    t_comp: list[dict[str, float]] = []
    for _ in range(rounds):
        t_nom.append(time_iterations(nominal, n_iter))
        t_comp.append(time_iterations(problem, n_iter))

    def median(ts: list[dict[str, float]]) -> dict[str, float]:
        return {k: float(np.median([t[k] for t in ts])) for k in ts[0]}

    ratios = [c["total"] / n["total"] for n, c in zip(t_nom, t_comp, strict=True)]
    return median(t_nom), median(t_comp), ratios


def composite_iteration(params, n_iter: int, n_fields: int = 150, passes: int = 3) -> None:
    """One iteration on the composite model beside the nominal one, shipped 540-knot problem.

    The composite model is nominal + LWPR residual per phase (iLQG-LD's planning model,
    fused compiled rollout).

    The LWPR models are trained on the exact step residual of the true plant along noisy
    closed-loop swings until each output has about ``n_fields`` receptive fields (what a full
    iLQG-LD run ends with); goal: <= 3x the nominal iteration. Only the RFs that have seen
    enough data are trustworthy (used in predictions): ~40 % of them after this one pass, all
    in a long iLQG-LD run, so the models are timed again after ``passes`` more passes over
    the same data (~90 % trustworthy). The solver takes other steps on other models, so the
    rollouts per iteration (the line search's batch members) differ between the rows; the
    line search per rollout (540 knots) compares the models' cost per step.
    """
    from agents.brachiation.learning import LearningSettings, make_composite
    from agents.brachiation.movement import movement_problem
    from agents.learning import _lwpr_common
    from brachiation_env.params import nominal_params

    task = TaskSettings()
    nominal = multi_phase_problem(nominal_params(), settings=task)
    rng = np.random.default_rng(0)
    comps = []
    data = []
    for j in range(nominal.n_phases):
        comp = make_composite(j, settings=LearningSettings(init_D=30.0))
        x = rng.normal(0, [0.6, 1.0, 2.0, 4.0, 0.8, 0.4, 5.0, 5.0], (6000, 8))
        u = np.column_stack([rng.uniform(-1.5, 1.5, 6000), rng.uniform(0, 1.5, 6000)])
        xn = _true_step(x, u, j)
        n_hist = (comp.n_x - 8) // 2  # the recipe's kept commands (random here)
        past = np.column_stack([rng.uniform(-1.5, 1.5, 6000) for _ in range(2 * n_hist)])
        xa, xna = np.hstack([x, past]), np.hstack([xn, past[:, 2:], u])
        y = comp.targets(xa, u, xna, task.dt, task.integrator)
        comp.residual.norm_out = y.std(axis=0)
        k = 0
        while comp.residual.num_rfs.min() < n_fields and k < 6000:
            comp.residual.update(comp.z(xa[k : k + 20], u[k : k + 20]), y[k : k + 20])
            k += 20
        data.append((comp.z(xa[:k], u[:k]), y[:k]))
        comps.append(comp)
    problem = movement_problem(comps, task=task)

    def fields() -> str:
        out = []
        for ph in problem.phases:
            res = ph.dynamics.residual
            for m in getattr(res, "models", [res]):
                trusted = [
                    int(m._rf_int[d, : m.num_rfs[d], _lwpr_common.TRUST].sum())
                    for d in range(int(m.n_out))
                ]
                out.append(f"{m.num_rfs.tolist()}/{trusted}")
        return ", ".join(out)

    rows = [("nominal model", time_iterations(nominal, n_iter))]
    print()
    print("composite model (nominal + LWPR residual per phase; receptive fields / trustworthy):")
    print(f"  one pass: {fields()}")
    rows.append(("composite model", time_iterations(problem, n_iter)))
    for (z, y), ph in zip(data, problem.phases, strict=True):
        for _ in range(passes):
            ph.dynamics.residual.update(z, y)
    print(f"  {passes} more passes: {fields()}")
    rows.append((f"composite, {passes} more passes", time_iterations(problem, n_iter)))
    print(
        f"{'model':<28} {'knots':>6} {'linearize':>10} {'backward':>9} {'line search':>12} "
        f"{'total':>7} {'ratio':>6} {'rollouts':>9} {'ms/rollout':>11}"
    )
    t_nom = rows[0][1]["total"]
    for name, t in rows:
        print(
            f"{name:<28} {sum(problem.n_steps):>6} {t['t_linearize']:>10.2f} "
            f"{t['t_backward']:>9.2f} {t['t_line_search']:>12.2f} {t['total']:>7.2f} "
            f"{t['total'] / t_nom:>6.2f} {t['rollouts']:>9.1f} "
            f"{t['t_line_search'] / max(t['rollouts'], 1.0):>11.2f}"
        )
    ratio = rows[1][1]["total"] / t_nom
    print(f"ratio composite / nominal: {ratio:.2f} (goal <= 3)")


def trained_composite_iteration(models: str, n_iter: int) -> None:
    """The same iteration on the LWPR models a real run trained, beside the nominal model.

    ``models`` holds ``lwpr_phase<j>.npz`` (e.g. the ``multi/`` folder of ``brachiation
    reproduce``).
    """
    from pathlib import Path

    from agents.brachiation.learning import make_composite
    from agents.brachiation.movement import movement_problem
    from agents.learning.lwpr import LWPR
    from brachiation_env.params import nominal_params

    nominal = multi_phase_problem(nominal_params(), settings=TaskSettings())
    comps = []
    for j in range(nominal.n_phases):
        f = Path(models) / f"lwpr_phase{j}.npz"
        parts = [LWPR.load(f)]
        while (g := f.with_name(f"{f.stem}.part{len(parts)}{f.suffix}")).exists():
            parts.append(LWPR.load(g))
        comps.append(make_composite(j, lwpr=parts if len(parts) > 1 else parts[0]))
    problem = movement_problem(comps, task=TaskSettings())
    fields = [ph.dynamics.residual.num_rfs.tolist() for ph in problem.phases]
    t_nom, t_comp, ratios = paired_iterations(nominal, problem, n_iter)
    print()
    print(f"composite model with the trained models of {models} (receptive fields {fields}):")
    print(f"  medians over {len(ratios)} alternating rounds:")
    for name, t in (("nominal model", t_nom), ("composite model", t_comp)):
        print(
            f"  {name:<18} linearize {t['t_linearize']:.2f} backward {t['t_backward']:.2f} "
            f"line search {t['t_line_search']:.2f} total {t['total']:.2f} ms, "
            f"{t['rollouts']:.1f} rollouts, {t['t_line_search'] / max(t['rollouts'], 1.0):.2f} ms/rollout"
        )
    print(
        f"  ratio composite / nominal: {float(np.median(ratios)):.2f} (median; per round "
        f"{', '.join(f'{r:.2f}' for r in ratios)}; goal <= 3)"
    )
    prediction_times(problem)


def prediction_times(problem, repeats: int = 50) -> None:
    """Each LWPR model's time per point along the initial guess's open-loop rollout.

    Its prediction (a trial rollout's) and its prediction with Jacobian (the linearisation's).

    The residual's share of the composite iteration: per knot, one prediction of each model
    per trial rollout and one with its Jacobian per linearisation. Timed through the public
    batch calls, one per phase and model, so a short phase's time per point includes its
    call's overhead, which the fused rollout kernel does not pay.
    """
    from agents.control.ilqr import rollout

    traj = rollout(problem, initial_controls(problem, phase_kinds("multi"))).trajectory(0)
    print(
        "  LWPR per point along the initial guess's rollout [us] (predict / predict_J, batch calls):"
    )
    for j, ph in enumerate(problem.phases):
        dyn = ph.dynamics
        Z = dyn.z(traj.x[j][:-1], traj.u[j])
        res = dyn.residual
        models, inputs = (res.models, res.inputs) if hasattr(res, "models") else ([res], [None])
        for m, ix in zip(models, inputs, strict=True):
            Zm = np.ascontiguousarray(Z if ix is None else Z[:, ix])
            per = []
            for fn in (m.predict, m.predict_J):
                fn(Zm, dyn.cutoff)
                ts = []
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    fn(Zm, dyn.cutoff)
                    ts.append(time.perf_counter() - t0)
                per.append(1e6 * float(np.median(ts)) / Zm.shape[0])
            print(
                f"    phase {j}: {Zm.shape[1]:>2} inputs, receptive fields "
                f"{m.num_rfs.tolist()}, {Zm.shape[0]} knots: {per[0]:.2f} / {per[1]:.2f}"
            )


def _true_step(x, u, phase):
    from brachiation_env import _kernels
    from brachiation_env.hybrid import task_phases

    sub = true_params().subsystem(task_phases((0.40, 0.42, 0.46))[phase].subsystem)
    out = np.empty_like(x)
    _kernels.step_batch(x, u, sub.packed, 0.01, 2, True, out)
    return out


def main() -> None:
    """Parse the options and run the selected benchmark sections."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer iterations, no full solve")
    ap.add_argument("--workers", type=int, default=2, help="multi-start worker processes")
    ap.add_argument(
        "--models", default=None,
        help="folder with lwpr_phase<j>.npz of a real run (e.g. reproduce's multi/): also time "
        "the composite iteration on those trained models",
    )  # fmt: skip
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
        f"{'problem':<28} {'knots':>6} {'linearize':>10} {'backward':>9} {'line search':>12} {'total':>7} {'goal':>6} {'rollouts':>9}"
    )
    for name, task in configs:
        pr = multi_phase_problem(params, settings=task)
        t = time_iterations(pr, n_iter)
        print(
            f"{name:<28} {sum(pr.n_steps):>6} {t['t_linearize']:>10.2f} {t['t_backward']:>9.2f} "
            f"{t['t_line_search']:>12.2f} {t['total']:>7.2f} {'<= 4':>6} {t['rollouts']:>9.1f}"
        )
    composite_iteration(params, n_iter)
    if args.models is not None:
        trained_composite_iteration(args.models, n_iter)
    if args.quick:
        return

    workers = args.workers
    print()
    print(f"planner, multi-start on {workers} worker processes:")
    fixed = PlannerSettings(optimise_time=False, multistart=MultiStartSettings(workers=workers))
    for phase, name, goal in (
        (0, "swing-up, fixed 4.0 s", 16.02),
        (1, "brachiation 1, fixed 2.2 s", 20.79),
    ):
        counter = Counter()
        t0 = time.perf_counter()
        plan = plan_phase(params, phase, settings=fixed, on_solve=counter.update)
        dt = time.perf_counter() - t0
        print(
            f"  {name:<28} J = {plan.result.cost:8.4f} (goal <= {goal}), {plan.starts_tried} starts, "
            f"{counter.n} solves, {dt:5.1f} s, grasp {1e3 * plan.distances[0]:.2f} mm, {plan.result.message[:30]}"
        )
    counter = Counter()
    t0 = time.perf_counter()
    plan = plan_multi(
        params,
        settings=PlannerSettings(multistart=MultiStartSettings(workers=workers)),
        on_solve=counter.update,
    )
    dt = time.perf_counter() - t0
    singles = sum(r.cost for r in plan.single_results)
    print(
        f"  default multi-phase plan (multi-start, duration search, temporal, singles): {dt:.1f} s "
        f"(goal <= 60 s), {counter.n} solves"
    )
    print(
        f"    J = {plan.result.cost:.3f}, durations {np.round(plan.problem.durations, 2).tolist()} s, "
        f"grasps {np.round(1e3 * np.array(plan.distances), 2).tolist()} mm; "
        f"sum of singles (temporal) {singles:.3f}, ratio {plan.result.cost / singles:.3f}"
    )


if __name__ == "__main__":
    main()
