"""The planner's optima against an independent solver: Crocoddyl's BoxFDDP on the same problem.

A :class:`agents.control.ocp.HybridProblem` (a phase planned on its own, or the multi-phase
movement, at fixed horizons) is handed to `Crocoddyl <https://github.com/loco-3d/crocoddyl>`_
as a shooting problem of Python action models that call *our* discrete step (the phase's
integrator), its Jacobians and the running cost Δt h(x, u); between phases a model without
commands applies the grasp Δ with its Jacobian Γ and the via cost ψ (eqs. 2, 9, 13); the
terminal model is φ (eq. 16). BoxFDDP (feasibility-driven DDP with a projected,
box-constrained Newton step) then solves it from the same starts as our iLQR (the SPEC push,
mid-box and seeded random commands; :mod:`agents.control.multistart`), and both solutions are
scored by the same rollout (:func:`agents.control.ilqr.rollout`), so a difference in J is a
difference of the solvers, not of the models. Crocoddyl is an optional dependency (the
``crosscheck`` extra); only this module imports it. Results and what they show:
docs/crosscheck.md.

    python -m experiments.crosscheck --task brachiation-1 --out runs/crosscheck-b1 [--starts 6]

writes ``results.json`` and ``table.md``: per start, our J and BoxFDDP's, their iterations and
the executed gripper distance at the end of each phase; and the best J of each.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from types import SimpleNamespace
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

__all__ = ["action_models", "crocoddyl_solve", "study", "table", "main"]

#: Tasks: a phase planned on its own at its fixed horizon, or the whole movement at its fixed
#: durations (4.0 / 0.7 / 0.7 s; the planner's starting point before temporal optimisation).
TASKS = ("swing-up", "brachiation-1", "brachiation-2", "multi")


def _import_crocoddyl() -> Any:
    try:
        import crocoddyl
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError(
            "the cross-check needs crocoddyl: pip install -e '.[crosscheck]'"
        ) from err
    return crocoddyl


def action_models(problem: Any) -> tuple[list[Any], Any]:
    """Crocoddyl models of a hybrid problem, in time order, and its terminal model.

    Per phase, one running model per knot: ``calc`` is one step of the phase's dynamics with
    its integrator and the cost Δt h(x, u); ``calcDiff`` fills F_x, F_u (our discrete
    Jacobians) and the cost's derivatives times Δt. Between phases, a switch model without
    commands (nu = 0): x⁺ = Δ(x⁻) with F_x = Γ and the via cost ψ(x⁻) (eqs. 2, 9, 13). The
    terminal model is φ with its gradient and Hessian.
    """
    croc = _import_crocoddyl()
    from agents.control.discretisation import discrete_jacobians
    from agents.control.ilqr import _point_derivatives

    n_x, n_u = problem.n_x, problem.n_u
    u_lb = np.asarray(problem.u_min, dtype=float)
    u_ub = np.asarray(problem.u_max, dtype=float)

    class Running(croc.ActionModelAbstract):  # type: ignore[name-defined]
        def __init__(self, phase: Any) -> None:
            croc.ActionModelAbstract.__init__(self, croc.StateVector(n_x), n_u, 1)
            self.u_lb, self.u_ub = u_lb, u_ub
            self.phase = phase

        def calc(self, data: Any, x: Any, u: Any = None) -> None:
            ph = self.phase
            u = np.zeros(n_u) if u is None else u  # crocoddyl's call without a command
            xb, ub = np.asarray(x, float)[None], np.asarray(u, float)[None]
            data.xnext = ph.dynamics.step(xb, ub, ph.dt, ph.integrator)[0]
            data.cost = float(ph.dt * ph.running_cost.h(xb, ub)[0])

        def calcDiff(self, data: Any, x: Any, u: Any = None) -> None:  # noqa: N802
            ph = self.phase
            u = np.zeros(n_u) if u is None else u
            xb, ub = np.asarray(x, float)[None], np.asarray(u, float)[None]
            _, A, B = discrete_jacobians(ph.dynamics, xb, ub, ph.dt, ph.integrator)
            d = ph.running_cost.h_derivatives(xb, ub)
            data.Fx, data.Fu = A[0], B[0]
            data.Lx, data.Lu = ph.dt * d.h_x[0], ph.dt * d.h_u[0]
            data.Lxx, data.Luu = ph.dt * d.h_xx[0], ph.dt * d.h_uu[0]
            data.Lxu = ph.dt * d.h_ux[0].T

    class Point(croc.ActionModelAbstract):  # type: ignore[name-defined]
        """A switch (Δ, Γ and ψ) or, without a transition, the terminal cost φ."""

        def __init__(self, cost: Any, transition: Any = None) -> None:
            croc.ActionModelAbstract.__init__(self, croc.StateVector(n_x), 0, 1)
            self.cost, self.transition = cost, transition

        def calc(self, data: Any, x: Any, u: Any = None) -> None:
            x = np.asarray(x, float)
            data.xnext = x.copy() if self.transition is None else self.transition.Delta(x)
            data.cost = 0.0 if self.cost is None else float(self.cost.phi(x))

        def calcDiff(self, data: Any, x: Any, u: Any = None) -> None:  # noqa: N802
            x = np.asarray(x, float)
            if self.transition is not None:
                data.Fx = self.transition.Gamma(x)
            if self.cost is not None:
                data.Lx, data.Lxx = _point_derivatives(self.cost, x)

    models: list[Any] = []
    for j, ph in enumerate(problem.phases):
        run = Running(ph)
        models += [run] * ph.n_steps  # one model per phase; crocoddyl keeps a data per knot
        if j < problem.n_phases - 1:
            sw = problem.switches[j]
            models.append(Point(sw.via_cost, sw.transition))
    return models, Point(problem.terminal_cost)


def _per_phase(problem: Any, us: Sequence[Any]) -> list[Array]:
    """Crocoddyl's commands (with the switches' empty ones) as our commands per phase."""
    out, k = [], 0
    for n in problem.n_steps:
        out.append(np.array(us[k : k + n], dtype=float).reshape(n, problem.n_u))
        k += n + 1  # the switch model after the phase has no command
    return out


def crocoddyl_solve(
    problem: Any, u0: Sequence[Any], max_iter: int = 3000, again: bool = True
) -> dict[str, Any]:
    """BoxFDDP on ``problem`` from the commands ``u0`` (per phase, ``[N_j, n_u]`` each).

    The start is rolled out first (``is_feasible``), as our iLQR starts. A solve that stops at
    ``max_iter`` without converging is run once more from where it stopped (``again``), as
    our planner re-solves a capped movement (``plan_multi``). Returns its commands per phase,
    iterations (both solves), wall time and whether it reported convergence.
    """
    croc = _import_crocoddyl()
    from agents.control.ilqr import rollout

    models, terminal = action_models(problem)
    shooting = croc.ShootingProblem(np.asarray(problem.x0, float), models, terminal)
    solver = croc.SolverBoxFDDP(shooting)
    solver.th_stop = 1e-12  # run to a stationary point; the iteration cap bounds the time
    u0 = [problem.clip(np.asarray(u, float)) for u in u0]
    r = rollout(problem, u0)
    xs: list[Array] = []
    us: list[Array] = []
    for j in range(problem.n_phases):
        xs += list(r.x[j][0])  # N_j + 1 states, the last one before the switch
        us += list(u0[j])
        if j < problem.n_phases - 1:
            us.append(np.zeros(0))
    # Σ (N_j + 1) states: each switch model maps a phase's last state to the next one's first
    t0 = time.perf_counter()
    ok = solver.solve(xs, us, int(max_iter), True, 1e-9)
    iterations, solves = int(solver.iter), 1
    if not ok and again:  # as our planner does after a cap: once more, warm
        ok = solver.solve(list(solver.xs), list(solver.us), int(max_iter), True, 1e-9)
        iterations, solves = iterations + int(solver.iter), 2
    return {
        "u": _per_phase(problem, solver.us),
        "iterations": iterations,
        "solves": solves,
        "converged": bool(ok),
        "wall_time_s": time.perf_counter() - t0,
    }


def _score(problem: Any, u: Sequence[Any]) -> tuple[float, list[float]]:
    """(J, gripper distance at the end of each phase [m]) of commands ``u`` by our rollout."""
    from agents.brachiation.planning import final_distances
    from agents.control.ilqr import rollout

    r = rollout(problem, [np.asarray(v, float) for v in u])
    executed = SimpleNamespace(x=[x[0] for x in r.x])  # final_distances reads the states only
    return float(r.cost[0]), final_distances(problem, executed)  # type: ignore[arg-type]


def _problem(task: str) -> tuple[Any, list[str]]:
    from agents.brachiation.problem import multi_phase_problem, phase_kinds, phase_problem
    from brachiation_env.params import true_params

    kinds = phase_kinds("multi")
    if task == "multi":
        return multi_phase_problem(true_params()), kinds
    phase = TASKS.index(task)
    return phase_problem(true_params(), phase), [kinds[phase]]


def _planner_start(problem: Any, seed: int) -> list[Array]:
    """The planner's start of the movement (Sect. 4.2; ``plan_multi``'s step 1).

    Each phase's multi-start optimum at the movement's horizon, concatenated.
    """
    from agents.brachiation.planning import PlannerSettings, phase_starts
    from agents.brachiation.problem import phase_kinds, phase_problem
    from agents.control.multistart import solve_multistart
    from brachiation_env.params import true_params

    s = PlannerSettings(seed=seed)
    out = []
    for j, kind in enumerate(phase_kinds("multi")):
        inside = phase_problem(true_params(), j, n_steps=problem.phases[j].n_steps)
        ms = solve_multistart(inside, phase_starts(inside, kind, s, key=j), s.ilqr, s.multistart)
        out.append(ms.best.u[0])
    return out


def _row(
    name: str,
    ours: Any,
    solves: int,
    nit: int,
    t_ours: float,
    croc: dict[str, Any],
    problem: Any,
) -> dict[str, Any]:
    j_ours, d_ours = _score(problem, ours.u)
    j_croc, d_croc = _score(problem, croc["u"])
    return {
        "start": name,
        "ilqr": {"J": j_ours, "distance_m": d_ours, "iterations": int(nit),
                 "solves": solves, "converged": bool(ours.success), "wall_time_s": t_ours},
        "boxfddp": {"J": j_croc, "distance_m": d_croc, "iterations": croc["iterations"],
                    "solves": croc["solves"], "converged": croc["converged"],
                    "wall_time_s": croc["wall_time_s"]},
    }  # fmt: skip


def study(task: str, n_starts: int, seed: int, max_iter: int = 3000) -> dict[str, Any]:
    """Solve the task (true model, fixed horizons) from every start with both solvers.

    Our solver runs with the planner's settings (``PlannerSettings().ilqr``) and the same
    iteration cap as BoxFDDP. The movement gets one more start, the planner's own
    (:func:`_planner_start`). Last, BoxFDDP starts from our best solution: if it finds no
    lower J there, our optimum is a stationary point by another solver's measure too.
    """
    from dataclasses import replace

    from tqdm import tqdm

    from agents.brachiation.planning import PlannerSettings
    from agents.brachiation.problem import initial_controls
    from agents.control.ilqr import solve
    from agents.control.multistart import mid_box_controls, random_controls

    problem, kinds = _problem(task)
    starts = [
        ("SPEC push", initial_controls(problem, kinds)),
        ("mid-box", mid_box_controls(problem)),
    ]
    for i, ss in enumerate(np.random.SeedSequence(seed).spawn(max(n_starts - 2, 0))):
        starts.append((f"random {i}", random_controls(problem, np.random.default_rng(ss))))
    starts = starts[:n_starts]
    if task == "multi":
        starts.append(
            ("planner's (each phase's multi-start optimum)", _planner_start(problem, seed))
        )
    settings = replace(PlannerSettings().ilqr, max_iter=max_iter, warn=False)
    rows: list[dict[str, Any]] = []
    solutions = []
    for name, u0 in tqdm(starts, desc=f"{task}: starts", unit="start"):
        t0 = time.perf_counter()
        ours = solve(problem, u0, settings)
        solves, nit = 1, ours.nit
        if not ours.success:  # as the planner: once more, warm (plan_multi)
            ours = solve(problem, ours, settings)
            solves, nit = 2, nit + ours.nit
        t_ours = time.perf_counter() - t0
        rows.append(
            _row(name, ours, solves, nit, t_ours, crocoddyl_solve(problem, u0, max_iter), problem)
        )
        solutions.append(ours.u)
    best = {
        k: min((r[k]["J"] for r in rows if math.isfinite(r[k]["J"])), default=math.inf)
        for k in ("ilqr", "boxfddp")
    }
    i_best = int(np.argmin([r["ilqr"]["J"] for r in rows]))
    polish = crocoddyl_solve(problem, solutions[i_best], max_iter)
    j_polish, d_polish = _score(problem, polish["u"])
    return {
        "task": task,
        "model": "true (Δm -0.15 kg), fixed horizons",
        "knots": [int(n) for n in problem.n_steps],
        "seed": seed,
        "max_iter": max_iter,
        "rows": rows,
        "best": best,
        "boxfddp_from_ilqr_best": {
            "start": rows[i_best]["start"],
            "J_before": rows[i_best]["ilqr"]["J"],
            "J": j_polish,
            "distance_m": d_polish,
            "iterations": polish["iterations"],
            "solves": polish["solves"],
            "converged": polish["converged"],
        },
    }


def table(result: dict[str, Any]) -> str:
    """Markdown table of :func:`study`'s rows and the best J of each solver."""
    lines = [
        f"{result['task']} ({' + '.join(map(str, result['knots']))} knots, {result['model']}; "
        f"seed {result['seed']})",
        "",
        "| start | iLQR J | iLQR mm | iLQR iterations | BoxFDDP J | BoxFDDP mm | BoxFDDP iterations "
        "| (J_BoxFDDP − J_iLQR) / J_iLQR |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def rel(a: float, b: float) -> str:
        return f"{(b - a) / abs(a):+.1e}" if math.isfinite(a) and math.isfinite(b) and a else "—"

    def mm(r: dict[str, Any]) -> str:
        return " / ".join(f"{1e3 * d:.2f}" for d in r["distance_m"])

    def its(r: dict[str, Any]) -> str:
        notes = (["2 solves"] if r.get("solves", 1) == 2 else []) + (
            [] if r["converged"] else ["cap"]
        )
        return f"{r['iterations']}" + (f" ({', '.join(notes)})" if notes else "")

    for r in result["rows"]:
        a, b = r["ilqr"], r["boxfddp"]
        lines.append(
            f"| {r['start']} | {a['J']:.6f} | {mm(a)} | {its(a)} "
            f"| {b['J']:.6f} | {mm(b)} | {its(b)} | {rel(a['J'], b['J'])} |"
        )
    best, pol = result["best"], result["boxfddp_from_ilqr_best"]
    lines += [
        "",
        f"best J: iLQR {best['ilqr']:.6f}, BoxFDDP {best['boxfddp']:.6f}",
        "",
        f"BoxFDDP from iLQR's best ({pol['start']}): J {pol['J_before']:.6f} -> {pol['J']:.6f} "
        f"({rel(pol['J_before'], pol['J'])}), iterations {its(pol)}, {mm(pol)} mm",
    ]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the cross-check and write the folder ``--out``."""
    from .options import draw_seed, seed_arg
    from .records import check_out, run_folder, write_json

    parser = argparse.ArgumentParser(prog="python -m experiments.crosscheck")
    parser.add_argument("--task", choices=TASKS, default="brachiation-1")
    parser.add_argument("--starts", type=int, default=6, help="starts per solver (>= 1)")
    parser.add_argument("--max-iter", type=int, default=3000, help="iteration cap per solve")
    parser.add_argument(
        "--seed", type=seed_arg, default=None, help="seed of the random starts (drawn if omitted)"
    )
    parser.add_argument("--out", required=True)
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    try:
        seed = draw_seed() if args.seed is None else args.seed
        if not 1 <= args.starts <= 64:
            raise ValueError(f"--starts must be in [1, 64], got {args.starts}")
        if not 1 <= args.max_iter <= 100_000:
            raise ValueError(f"--max-iter must be in [1, 100000], got {args.max_iter}")
        check_out(args.out, args.overwrite)
        _import_crocoddyl()
    except (ValueError, ImportError) as err:
        parser.error(str(err))
    print(f"seed: {seed}")
    with run_folder(args.out, args.overwrite) as tmp:
        result = study(args.task, args.starts, seed, args.max_iter)
        write_json(tmp / "results.json", result)
        (tmp / "table.md").write_text(table(result))
    print(table(result))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
