"""The rows of ``brachiation compare``: one per method and task, from the runs' records.

A row pools the seeds of one method on one task (:func:`baseline_rows` for the RL baselines,
:func:`learn_row` for iLQG-LD, :func:`plan_row` for the nominal-model plan); the
sample-efficiency tables (:func:`efficiency`, :func:`sample_efficiency`) put every method's
true-plant steps to a threshold beside iLQG-LD's, at ε_T (:data:`EPS_T`) and at the 2-mm goal
(:data:`GOAL_M`), first and stable (:data:`STABLE_EVALS` evaluations in a row).
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

import numpy as np

from brachiation_env.hybrid import GRASP_TOLERANCE

from .curves import censored_median, steps_to, thirds, trend

#: ε_T [m] (SEED §4.1): a grasp succeeds within it (the env's grasp tolerance).
EPS_T = GRASP_TOLERANCE
#: The goal of the precise grasp [m]: iLQG-LD's 2 mm (the paper's reported accuracy).
GOAL_M = 0.002
#: The thresholds of the sample-efficiency table.
THRESHOLDS: dict[str, float] = {"eps_T": EPS_T, "goal": GOAL_M}
#: Evaluations in a row within a threshold for a stable success.
STABLE_EVALS = 3


def _seeds(n: int) -> str:
    """``"1 seed"``, ``"3 seeds"``: a legend's count."""
    return f"{n} seed" if n == 1 else f"{n} seeds"


def _task_label(task: str, phase: int | None) -> str:
    """One label per task: ``"brachiation1"`` for ``("brachiation", 1)`` or ``"brachiation-1"``."""
    if task.startswith("brachiation-") and task[len("brachiation-") :].isdigit():
        return "brachiation" + task[len("brachiation-") :]
    return f"brachiation{phase or 1}" if task == "brachiation" else task


def _mean_std(values: list[float]) -> tuple[float, float] | None:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return None
    return float(np.mean(v)), float(np.std(v))


def baseline_rows(records: list[dict]) -> list[dict[str, Any]]:
    """One row per (method, task, budget) pooling the seeds of ``brachiation baseline`` records.

    A method run at several budgets on one task is labelled ``"PPO @ 300,000 steps"`` per
    budget, so tables, ratios and curves keep them apart.

    Agents trained on the nominal model (``--plant nominal``, the pre-training of a fine-tuned
    run) are left out: they were evaluated on the nominal model, not on the true plant.
    """
    groups: dict[tuple[str, str, int], list[dict]] = {}
    for r in records:  # seeds of one method, task and budget form a row
        if r["agent"]["model"] != "true":
            continue
        method = r["method"]
        if r.get("in_progress"):  # a checkpoint: its steps so far stand for the budget
            ip = r["in_progress"]
            method = f"{method} (in progress: {ip['env_steps']:,} of {ip['budget']:,} steps)"
        groups.setdefault((method, r["task"], _budget(r)), []).append(r)
    budgets = Counter((method, task) for method, task, _ in groups)
    rows = []
    for (method, task, timesteps), rs in sorted(groups.items()):
        rs = sorted(rs, key=lambda r: r["config"]["seed"])
        if budgets[method, task] > 1:  # one method at several budgets: one label each
            method = f"{method} @ {timesteps:,} steps"
        thirds_m = [_distance_thirds(r["curve"], timesteps) for r in rs]
        firsts = [r["first_success"] for r in rs]
        first_steps = [None if f is None else f["env_steps"] for f in firsts]
        rows.append(
            {
                "method": method,
                "task": task,
                "kind": "rl",
                "seeds": [r["config"]["seed"] for r in rs],
                "true_plant_steps": [r["true_plant_steps"] for r in rs],
                "nominal_steps": [(r["pretraining"] or {}).get("nominal_steps") or 0 for r in rs],
                "success": [bool(r["final"]["success_rate"] >= 1.0) for r in rs],
                "final_distance_m": _mean_std([r["final"]["final_distance_m"] for r in rs]),
                "min_distance_m": _mean_std([r["final"]["min_distance_m"] for r in rs]),
                "J": _mean_std([r["final"]["J"] for r in rs]),
                "best_train_distance_m": min(
                    (
                        r["best_train_distance_m"]
                        for r in rs
                        if r["best_train_distance_m"] is not None
                    ),
                    default=None,
                ),
                "first_success_steps": first_steps,
                "first_success_episodes": [None if f is None else f["episodes"] for f in firsts],
                "first_eval_success_steps": [_first_eval_success(r["curve"]) for r in rs],
                "steps_to_first_success": censored_median(first_steps),
                "wall_time_s": _mean_std([r["wall_time_s"] for r in rs]),
                "curves": [r["curve"] for r in rs],
                # env steps where a seed's learner diverged (its run ended there), else None
                "diverged_at": [(r.get("diverged") or {}).get("at_step") for r in rs],
                "thresholds": {
                    name: _rl_threshold([r["curve"] for r in rs], thr)
                    for name, thr in THRESHOLDS.items()
                },
                # the budget check: median final distance per third of the budget, per seed
                "budget": timesteps,
                "thirds_m": thirds_m,
                "last_third": [trend(m) for m in thirds_m],
            }
        )
    return rows


def _distance_thirds(curve: list[dict[str, Any]], budget: int) -> tuple[float | None, ...]:
    """Median final gripper distance [m] of the evaluations in each third of the budget."""
    return thirds([(int(p["env_steps"]), p.get("final_distance_m")) for p in curve], budget)


def _budget(r: dict[str, Any]) -> int:
    """A baseline record's budget: the env steps it was given, not those it trained.

    ``--timesteps``, else the YAML's ``n_timesteps``, else the steps trained. Not the steps
    trained first: TD3 trains per episode and SB3 rounds up to whole rollouts, so
    seeds of one budget end a few steps apart (1,000,156 and 1,000,248), and a run whose
    learner diverged (``diverged``) ends early; each still pools with its budget's seeds.
    """
    given = (r.get("config") or {}).get("timesteps") or (r.get("hyperparams") or {}).get(
        "n_timesteps"
    )
    return int(float(given)) if given is not None else int(r["timesteps"])


def _grasp_miss(p: dict[str, Any]) -> float:
    """An evaluation's miss for the thresholds: its final distance if it grasped, else +∞."""
    d = p.get("final_distance_m")
    if d is None or not p.get("success_rate", 0.0) >= 1.0:
        return math.inf
    return float(d)


def _rl_threshold(curves: list[list[dict[str, Any]]], thr: float) -> dict[str, Any]:
    """Per seed: steps to the first evaluation within ``thr`` and to a stable success.

    Stable: the :data:`STABLE_EVALS`-th evaluation in a row within ``thr``. With the censored
    medians over the seeds.
    """
    pts = [[(int(p["env_steps"]), _grasp_miss(p)) for p in c] for c in curves]
    first = [steps_to(c, thr) for c in pts]
    stable = [steps_to(c, thr, STABLE_EVALS) for c in pts]
    return {
        "first": first,
        "stable": stable,
        "first_median": censored_median(first),
        "stable_median": censored_median(stable),
    }


def _first_eval_success(curve: list[dict[str, Any]]) -> int | None:
    """Training steps before the first evaluation in which the deterministic policy succeeded."""
    step = steps_to([(int(p["env_steps"]), _grasp_miss(p)) for p in curve], EPS_T)
    return None if step is None else int(step)


def plan_row(rec: dict[str, Any]) -> dict[str, Any]:
    """The nominal-model iLQR row of a ``brachiation plan`` record."""
    cfg = rec["config"]
    phases = rec["phases"]
    last = phases[-1]
    dist = last.get("executed_final_distance_m")
    success = all(bool(p.get("grasped")) for p in phases)
    wall = (rec.get("solver") or {}).get("plan_wall_time_s")
    return {
        "method": f"iLQR ({cfg.get('plan_model', '?')} model)",
        "task": _task_label(cfg["task"], cfg.get("phase")),
        "kind": "plan",
        "seeds": [cfg.get("seed")],
        "true_plant_steps": [0],
        "success": [success],
        "final_distance_m": None if dist is None else (float(dist), 0.0),
        "min_distance_m": None,
        "J": None
        if rec.get("J_executed_on_env") is None
        else (float(rec["J_executed_on_env"]), 0.0),
        "J_note": None if rec.get("J_executed_on_env") is not None else "grasp missed",
        "first_success_steps": [0 if success else None],
        "first_success_episodes": [1 if success else None],
        "steps_to_first_success": 0.0 if success else None,
        "wall_time_s": None if wall is None else (float(wall), 0.0),
        "curves": [],
    }


def _learn_episodes(rec: dict[str, Any]) -> list[dict[str, Any]]:
    eps = rec.get("episodes")
    return eps if isinstance(eps, list) else []


def _per_phase(v: Any, phase: int | None) -> dict[str, float]:
    """``final_distance_m`` of a learn episode as ``{phase: distance}`` (a dict or a number)."""
    if isinstance(v, dict):
        return {str(k): float(d) for k, d in v.items() if d is not None}
    if v is None:
        return {}
    return {str(phase): float(v)}


def learn_row(rec: dict[str, Any]) -> dict[str, Any]:
    """The iLQG-LD row of a ``brachiation learn`` record.

    True-plant steps are summed over the episodes in order (pre-training rollouts included);
    the first success is the first episode after which every phase of the task has had an
    episode within ε_T that aimed at the real bar: a pre-training rollout that lands near the
    bar on its way to an artificial target does not count. Final distance and J are those of the run's final rollout: the
    record's ``final_distance_m`` and the env cost ``J_env`` of the best iLQG-LD episode
    (whose law the final rollout repeats on the deterministic env).
    """
    cfg = rec.get("config", {}) or {}
    phases = [int(p["phase"]) for p in rec.get("phases", []) or [] if "phase" in p]
    episodes = _learn_episodes(rec)
    steps = 0
    hit: dict[str, int] = {}
    first = None
    curve = []
    for i, e in enumerate(episodes):
        steps += int(e.get("env_steps", 0))
        d = _per_phase(e.get("final_distance_m"), e.get("phase"))
        aimed = e.get("kind") != "pre-training"  # pre-training aims at artificial targets
        for k, v in d.items():
            if v <= EPS_T and aimed:
                hit.setdefault(k, i)
        worst = max(d.values()) if d else None
        curve.append(
            {
                "env_steps": steps,
                "episodes": i + 1,
                "final_distance_m": worst,
                "kind": e.get("kind"),
            }
        )
        needed = {str(j) for j in phases} or set(d)
        if first is None and needed and needed <= set(hit):
            first = (steps, i + 1)
    final = rec.get("final_distance_m")
    final = None if final is None or not math.isfinite(float(final)) else float(final)
    ilqg = [e for e in episodes if e.get("kind") == "ilqg-ld" and e.get("J_env") is not None]
    best = min(ilqg, key=lambda e: max(_per_phase(e["final_distance_m"], e.get("phase")).values()),
               default=None)  # fmt: skip
    J = None if best is None else float(best["J_env"])
    wall = rec.get("wall_time_s")
    task = cfg.get("task", "brachiation")
    pre = sum(int(e.get("env_steps", 0)) for e in episodes if e.get("kind") == "pre-training")
    loop = ((cfg.get("settings") or {}).get("loop") or {}) if isinstance(cfg, dict) else {}
    lean = loop.get("n_pretrain") == 0  # brachiation learn --recipe lean
    return {
        "method": "iLQG-LD (lean: no pre-training)" if lean else "iLQG-LD",
        "pretraining_steps": pre,
        "thresholds": {
            name: {"first": [t[0]], "stable": [t[1]], "first_median": t[0], "stable_median": t[1]}
            for name, thr in THRESHOLDS.items()
            for t in [_learn_threshold(episodes, phases, final, thr)]
        },
        "J_curve": [
            (c["env_steps"], float(e["J_env"]))
            for c, e in zip(curve, episodes, strict=True)
            if e.get("kind") != "pre-training" and e.get("J_env") is not None
        ],
        "task": _task_label(task, phases[0] if phases else None),
        "kind": "learn",
        "seeds": [cfg.get("seed")],
        "true_plant_steps": [steps],
        "success": [final is not None and final <= EPS_T],
        "final_distance_m": None if final is None else (final, 0.0),
        "min_distance_m": None,
        "J": None if J is None else (J, 0.0),
        "first_success_steps": [None if first is None else first[0]],
        "first_success_episodes": [None if first is None else first[1]],
        "steps_to_first_success": None if first is None else float(first[0]),
        "wall_time_s": None if wall is None else (float(wall), 0.0),
        "curves": [curve],
    }


def _learn_threshold(
    episodes: list[dict[str, Any]], phases: list[int], final: float | None, thr: float
) -> tuple[float | None, float | None]:
    """True-plant steps (pre-training included) to iLQG-LD's first and stable success.

    First: the end of the first episode after which every phase of the task has had an episode
    aimed at the real bar (not pre-training) within ``thr``. Stable: the end of the first
    episode after which every phase's latest aimed episode stays within ``thr`` through the
    last episode, and the final rollout (the law iLQG-LD ends with) is within ``thr``.
    """
    steps = 0
    latest: dict[str, float] = {}
    first = stable = None
    for e in episodes:
        steps += int(e.get("env_steps", 0))
        if e.get("kind") == "pre-training":
            continue
        d = _per_phase(e.get("final_distance_m"), e.get("phase"))
        latest.update(d)
        needed = {str(j) for j in phases} or set(latest)
        ok = bool(needed) and needed <= set(latest) and all(latest[k] <= thr for k in needed)
        if ok and first is None:
            first = float(steps)
        if ok and stable is None:
            stable = float(steps)
        elif not ok:
            stable = None
    if final is None or final > thr:
        stable = None
    return first, stable


def missing_row(method: str, task: str, why: str) -> dict[str, Any]:
    """A row that says the method was not run (nothing invented)."""
    return {"method": method, "task": task, "kind": "missing", "missing": why}


def efficiency(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Sample-efficiency ratio per task: best RL steps to first success ÷ iLQG-LD's.

    "Best RL" is the RL row (any algorithm, with or without helpers, fine-tuned or not) with
    the fewest true-plant steps to its first successful training episode, as the median over
    its seeds with a seed that never succeeded counted as +∞ (:func:`censored_median`); the
    iLQG-LD reference is likewise the recipe with the fewest (both at their best). If no RL
    row has a finite median, the ratio is a lower bound: the largest RL budget ÷ iLQG-LD's
    steps.
    """
    out: dict[str, Any] = {}
    for task in sorted({r["task"] for r in rows}):
        rl = [r for r in rows if r["task"] == task and r.get("kind") == "rl"]
        lr = [r for r in rows if r["task"] == task and r.get("kind") == "learn"]
        entry: dict[str, Any] = {
            "ilqgld_steps": None,
            "rl_best": None,
            "ratio": None,
            "bound": None,
        }
        succeeded = [r for r in rl if r["steps_to_first_success"] is not None]
        if succeeded:
            best = min(succeeded, key=lambda r: r["steps_to_first_success"])
            n_hit = sum(x is not None for x in best["first_success_steps"])
            entry["rl_best"] = {
                "method": best["method"],
                "steps": best["steps_to_first_success"],
                "seeds": f"{n_hit}/{len(best['first_success_steps'])}",
            }
        elif rl:
            budget = max(max(r["true_plant_steps"]) for r in rl)
            entry["rl_best"] = {"method": None, "steps": None, "no_success_within": budget}
        recipes: dict[str, list[Any]] = {}
        for r in lr:  # one row per seed: pooled per recipe, the recipe with the fewest steps
            recipes.setdefault(r["method"], []).append(r["steps_to_first_success"])
        medians = {m: censored_median(v) for m, v in recipes.items()}
        finite = {m: v for m, v in medians.items() if v is not None}
        if finite:
            entry["ilqgld_method"] = min(finite, key=finite.__getitem__)
            n = finite[entry["ilqgld_method"]]
            entry["ilqgld_steps"] = n
            if entry["rl_best"] and entry["rl_best"]["steps"] is not None:
                entry["ratio"] = entry["rl_best"]["steps"] / n
            elif entry["rl_best"]:
                entry["ratio"] = entry["rl_best"]["no_success_within"] / n
                entry["bound"] = "lower"  # RL had not succeeded at its whole budget
        out[task] = entry
    return out


# --- formatting -------------------------------------------------------------------------------


def sample_efficiency(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per task and method: steps to the first and to a stable success, ratios to iLQG-LD.

    Within ε_T and within the 2-mm goal, censored medians over seeds of true-plant steps.
    iLQG-LD's seeds (one row per ``--learn`` record) are pooled per task and recipe; the ratio's
    reference is the iLQG-LD recipe with the fewest steps at that threshold (both methods at
    their best measured settings; ``"reference"`` names it). A ratio is ``None`` when no
    iLQG-LD recipe has a finite median; a method whose median is "> budget" gets the lower
    bound budget ÷ iLQG-LD's steps (``"bound": "lower"``).
    """
    out: dict[str, Any] = {}
    for task in sorted({r["task"] for r in rows if r["kind"] != "missing"}):
        methods: dict[str, Any] = {}
        groups: dict[str, list[dict[str, Any]]] = {}
        for r in rows:
            if r["task"] == task and r["kind"] == "learn":
                groups.setdefault(r["method"], []).append(r)
        for method, learn in groups.items():
            entry: dict[str, Any] = {
                "seeds": len(learn),
                "budget": max(max(r["true_plant_steps"]) for r in learn),
            }
            for name in THRESHOLDS:
                entry[name] = {
                    k: censored_median([x for r in learn for x in r["thresholds"][name][k]])
                    for k in ("first", "stable")
                }
            methods[method] = entry
        ref = _best_ilqgld(methods)
        for r in rows:
            if r["task"] != task or r["kind"] != "rl":
                continue
            budget = max(r["true_plant_steps"])
            entry = {"seeds": len(r["seeds"]), "budget": budget}
            for name in THRESHOLDS:
                t = r["thresholds"][name]
                entry[name] = {"first": t["first_median"], "stable": t["stable_median"]}
            methods[r["method"]] = entry
        for m in methods.values():
            _add_ratios(m, ref)
        out[task] = methods
    return out


def _best_ilqgld(methods: dict[str, Any]) -> dict[str, dict[str, tuple[Any, Any]]]:
    """Per threshold and kind: (fewest steps, recipe) over the iLQG-LD recipes in ``methods``."""
    ref: dict[str, dict[str, tuple[Any, Any]]] = {}
    for name in THRESHOLDS:
        ref[name] = {}
        for k in ("first", "stable"):
            cands = [(m[name][k], meth) for meth, m in methods.items() if m[name][k] is not None]
            ref[name][k] = min(cands) if cands else (None, None)
    return ref


def _add_ratios(m: dict[str, Any], ref: dict[str, dict[str, tuple[Any, Any]]]) -> None:
    """A method's ratios to the reference (a lower bound when it never got there)."""
    for name in THRESHOLDS:
        e = m[name]
        for k in ("first", "stable"):
            il, which = ref[name][k]
            e[f"reference_{k}"] = which
            if il is None or il <= 0:
                e[f"ratio_{k}"], e[f"bound_{k}"] = None, None
            elif e[k] is None:
                e[f"ratio_{k}"], e[f"bound_{k}"] = m["budget"] / il, "lower"
            else:
                e[f"ratio_{k}"], e[f"bound_{k}"] = e[k] / il, None
