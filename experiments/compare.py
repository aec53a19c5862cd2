"""``brachiation compare``: RL baselines beside the nominal-model iLQR plan and iLQG-LD.

Reads run folders and writes ``table.md`` (the markdown table), ``results.json``
(the same rows as numbers) and ``learning_curves.png``:

* ``--runs DIR ...``: ``brachiation baseline`` folders (single runs or sweeps; every
  ``results.json`` with ``"kind": "baseline"`` below them, and every run in progress: the
  checkpoints in an ``OUT.partial`` folder, as far as they got). Seeds of one method and task
  are pooled: mean ± standard deviation over seeds.
* ``--plan DIR ...``: ``brachiation plan --plan-model nominal --task brachiation --phase 1``
  folders (``--run-plan`` computes that plan instead, with :mod:`experiments.plan`).
* ``--learn DIR ...``: ``brachiation learn`` folders (iLQG-LD; ``results.json`` with
  ``episodes``, each with ``env_steps`` and ``final_distance_m``). Without them the iLQG-LD
  rows say *missing*; nothing is invented.

Per method and task: success within ε_T = 0.04 m, final gripper distance, J (minus the env's
return), true-plant env steps and episodes until the first success, wall time; and the
sample-efficiency ratio (the best RL method's true-plant steps to first success ÷ iLQG-LD's),
a lower bound when no RL run succeeded within its budget. Per RL seed, the budget check: the
median final distance in each third of the budget and whether the last third is flat, still
falling or rising (:func:`budget_table`).
"""

from __future__ import annotations

import argparse
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.artifacts import probe, read_json_file, shown
from brachiation_env.hybrid import GRASP_TOLERANCE

from .curves import FLAT_FACTOR, band, censored_median, steps_to, thirds, trend
from .options import check_inputs_apart, check_seed
from .records import write_json

__all__ = ["HELP", "CompareConfig", "add_arguments", "from_args", "run", "collect_rows"]

HELP = "table and plots of the RL baselines beside nominal-model iLQR and iLQG-LD"

#: ε_T [m] (SEED §4.1): a grasp succeeds within it (the env's grasp tolerance).
EPS_T = GRASP_TOLERANCE
#: The goal of the precise grasp [m]: iLQG-LD's 2 mm (the paper's reported accuracy).
GOAL_M = 0.002
#: The thresholds of the sample-efficiency table.
THRESHOLDS: dict[str, float] = {"eps_T": EPS_T, "goal": GOAL_M}
#: Evaluations in a row within a threshold for a stable success.
STABLE_EVALS = 3


@dataclass(frozen=True)
class CompareConfig:
    """Configuration of one ``brachiation compare`` run.

    Attributes:
        runs: ``brachiation baseline`` folders.
        plan: ``brachiation plan`` folders (nominal-model iLQR).
        learn: ``brachiation learn`` folders (iLQG-LD).
        run_plan: Compute the nominal-model plan of the first brachiation if ``plan`` is empty.
        seed: Seed of a computed plan's ``env.reset`` (recorded).
    """

    runs: tuple[str, ...] = ()
    plan: tuple[str, ...] = ()
    learn: tuple[str, ...] = ()
    run_plan: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("runs", "plan", "learn"):
            for d in getattr(self, name):
                if probe(d) != "dir":
                    raise ValueError(f"--{name} {shown(d)} is not a folder")
        if not (self.runs or self.plan or self.learn or self.run_plan):
            raise ValueError("nothing to compare: give --runs, --plan, --learn or --run-plan")
        check_seed(self.seed)
        check_inputs_apart(None, self._inputs())
        for name, (what, ok) in _FOLDER_KINDS.items():
            for d in getattr(self, name):
                recs = _records((d,))
                if not any(ok(r) for r in recs):
                    found = sorted({_kind_of(r) for r in recs}) or ["no results.json"]
                    raise ValueError(
                        f"--{name} {d!r} holds no {what} record (found: {', '.join(found)})"
                    )

    def _inputs(self) -> dict[str, list[str]]:
        return {f"--{n}": list(getattr(self, n)) for n in ("runs", "plan", "learn")}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``brachiation compare`` (``--seed``/``--out``/``--overwrite`` from the CLI)."""
    parser.add_argument("--runs", nargs="+", default=[], metavar="DIR", help="baseline folders")
    parser.add_argument("--plan", nargs="+", default=[], metavar="DIR", help="plan folders")
    parser.add_argument("--learn", nargs="+", default=[], metavar="DIR", help="learn folders")
    parser.add_argument(
        "--run-plan",
        action="store_true",
        help="compute the nominal-model plan of the first brachiation (when no --plan is given)",
    )


def from_args(args: argparse.Namespace) -> CompareConfig:
    """The config of the parsed arguments (``ValueError`` if invalid, e.g. ``--out`` an input)."""
    config = CompareConfig(
        tuple(args.runs), tuple(args.plan), tuple(args.learn), args.run_plan, args.seed
    )
    check_inputs_apart(getattr(args, "out", None), config._inputs())
    return config


# --- reading records --------------------------------------------------------------------------


def _seeds(n: int) -> str:
    """``"1 seed"``, ``"3 seeds"``: a legend's count."""
    return f"{n} seed" if n == 1 else f"{n} seeds"


def _is_plan(r: dict[str, Any]) -> bool:
    return "phases" in r and isinstance(r.get("config"), dict) and "plan_model" in r["config"]


def _is_learn(r: dict[str, Any]) -> bool:
    return isinstance(r.get("episodes"), list) and bool(_learn_episodes(r))


#: Option → (what its folders must hold, the test of a record).
_FOLDER_KINDS: dict[str, tuple[str, Any]] = {
    "runs": ("`brachiation baseline`", lambda r: r.get("kind") == "baseline"),
    "plan": ("`brachiation plan`", _is_plan),
    "learn": ("`brachiation learn`", _is_learn),
}


def _kind_of(r: dict[str, Any]) -> str:
    if isinstance(r.get("kind"), str):
        return f"a {r['kind']!r} record"
    if _is_plan(r):
        return "a plan record"
    return "a learn record" if _is_learn(r) else "an unknown record"


def _records(folders: tuple[str, ...] | list[Path], kind: str | None = None) -> list[dict]:
    """Every ``results.json`` below the folders (``kind``: only records of that kind).

    Raises:
        ValueError: A malformed ``results.json`` (naming it).
    """
    out = []
    for d in folders:
        for path in sorted(Path(d).rglob("results.json")):
            rec = read_json_file(path, "results file")
            if kind is None or rec.get("kind") == kind:
                rec["_path"] = str(path.parent)
                out.append(rec)
        if kind in (None, "baseline"):
            out += _in_progress(Path(d))
    return out


def _in_progress(folder: Path) -> list[dict]:
    """The runs in progress below ``folder``, as records.

    A ``brachiation baseline`` run's checkpoints (``OUT.partial/<label>/state.json``) through
    :func:`agents.baselines.records.checkpoint_record`.

    Raises:
        ValueError: a malformed checkpoint state (naming it).
    """
    from agents.baselines.checkpoint import read_state
    from agents.baselines.records import checkpoint_record

    out = []
    for path in sorted(folder.rglob("state.json")):
        ckpt = path.parent
        if ckpt.name.endswith((".writing", ".old")) or not (ckpt / "model.zip").is_file():
            continue  # a checkpoint being replaced, or not a checkpoint's folder
        state = read_state(ckpt)
        if state is None:
            continue
        rec = checkpoint_record(state, str(ckpt))
        rec["_path"] = str(ckpt)
        out.append(rec)
    return out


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


def collect_rows(config: CompareConfig, plan_dirs: list[Path]) -> list[dict[str, Any]]:
    """Every row of the comparison, missing iLQR/iLQG-LD rows included."""
    rows = baseline_rows(_records(config.runs, "baseline"))
    plans = [r for r in _records(plan_dirs) if "phases" in r and "config" in r]
    rows += [plan_row(r) for r in plans]
    learns = [r for r in _records(config.learn) if _learn_episodes(r)]
    rows += [learn_row(r) for r in learns]
    tasks = sorted({r["task"] for r in rows}) or ["brachiation1"]
    for task in tasks:
        if not any(r["method"].startswith("iLQR") and r["task"] == task for r in rows):
            rows.append(
                missing_row(
                    "iLQR (nominal model)",
                    task,
                    f"no plan folder (brachiation plan --plan-model nominal --task ... ) for {task}",
                )
            )
        if not any(r["method"].startswith("iLQG-LD") and r["task"] == task for r in rows):
            rows.append(missing_row("iLQG-LD", task, f"no brachiation learn folder for {task}"))
    return rows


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


def _fmt_ms(ms: tuple[float, float] | None, scale: float = 1.0, digits: int = 1) -> str:
    if ms is None:
        return "—"
    m, s = ms[0] * scale, ms[1] * scale
    return f"{m:.{digits}f} ± {s:.{digits}f}" if s > 0 else f"{m:.{digits}f}"


def _fmt_steps(row: dict[str, Any]) -> tuple[str, str]:
    steps, eps = row["first_success_steps"], row["first_success_episodes"]
    n = len(steps)
    hit = [(s, e) for s, e in zip(steps, eps, strict=True) if s is not None]
    if row["kind"] == "plan":
        return ("0 (no learning)", "1") if hit else ("never (no learning)", "—")
    if not hit:
        return f"none in {max(row['true_plant_steps']):,}", "—"
    if n == 1:
        return f"{hit[0][0]:,}", f"{hit[0][1]:,}"
    med_s, med_e = censored_median(steps), censored_median(eps)
    each = ", ".join("—" if x is None else f"{x:,}" for x in steps)
    budget = max(row["true_plant_steps"])
    s_txt = f"> {budget:,}" if med_s is None else f"{med_s:,.0f}"
    e_txt = "—" if med_e is None else f"{med_e:,.0f}"
    return f"{s_txt} (median of {n} seeds: {each})", e_txt


def _fmt_eval(row: dict[str, Any]) -> str:
    if row["kind"] != "rl":
        return "—"  # the plan and every iLQG-LD episode already run the method's own policy
    steps = row["first_eval_success_steps"]
    if all(x is None for x in steps):
        return "none"
    med = censored_median(steps)
    each = ", ".join("—" if x is None else f"{x:,}" for x in steps)
    head = f"> {max(row['true_plant_steps']):,}" if med is None else f"{med:,.0f}"
    return f"{head} ({each})"


def markdown_table(rows: list[dict[str, Any]], eff: dict[str, Any]) -> str:
    """The README-ready markdown table and the efficiency lines."""
    head = (
        "| method | task | true-plant steps (budget) | success (ε_T = 0.04 m) | final distance [mm] "
        "| J | true-plant steps to first success | episodes to first success "
        "| steps to first successful evaluation | wall time [s] |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    order = {"iLQR": 0, "iLQG-LD": 1}
    for r in sorted(
        rows, key=lambda r: (r["task"], order.get(r["method"].split(" ")[0], 2), r["method"])
    ):
        if r["kind"] == "missing":
            lines.append(f"| {r['method']} | {r['task']} |" + " missing |" * 8)
            continue
        n, k = len(r["success"]), sum(r["success"])
        budget = "—" if r["kind"] == "plan" else f"{max(r['true_plant_steps']):,}"
        if r["kind"] == "rl" and any(r.get("nominal_steps") or []):
            budget += f" (+{max(r['nominal_steps']):,} nominal)"
        success = f"{k}/{n} seeds" if r["kind"] == "rl" else ("yes" if k else "no")
        J = _fmt_ms(r["J"], 1.0, 1) if r["J"] is not None else (r.get("J_note") or "—")
        s1, e1 = _fmt_steps(r)
        lines.append(
            f"| {r['method']} | {r['task']} | {budget} | {success} | "
            f"{_fmt_ms(r['final_distance_m'], 1e3, 1)} | {J} | {s1} | {e1} | {_fmt_eval(r)} | "
            f"{_fmt_ms(r['wall_time_s'], 1.0, 0)} |"
        )
    text = head + "\n".join(lines) + "\n"
    notes = [
        f"- {r['method']} ({r['task']}): seed {seed} diverged at {at:,} steps (non-finite "
        "weights; its run ends there, its last evaluation is its final one)"
        for r in rows
        if r["kind"] == "rl"
        for seed, at in zip(r["seeds"], r.get("diverged_at") or [], strict=False)
        if at is not None
    ]
    for task, e in eff.items():
        if e["ilqgld_steps"] is None:
            notes.append(
                f"- {task}: sample-efficiency ratio: missing (no iLQG-LD success recorded)"
            )
        elif e["bound"] == "lower":
            notes.append(
                f"- {task}: sample-efficiency ratio > {e['ratio']:.0f} (no RL method's median seed succeeded within "
                f"{e['rl_best']['no_success_within']:,} true-plant steps; {e['ilqgld_method']}: {e['ilqgld_steps']:,.0f})"
            )
        elif e["ratio"] is not None:
            notes.append(
                f"- {task}: sample-efficiency ratio {e['ratio']:.1f} ({e['rl_best']['method']} "
                f"{e['rl_best']['steps']:,.0f} (median over seeds; {e['rl_best']['seeds']} succeeded) "
                f"÷ {e['ilqgld_method']} {e['ilqgld_steps']:,.0f} true-plant steps to the "
                "first success)"
            )
    return text + ("\n" + "\n".join(notes) + "\n" if notes else "")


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


def _fmt_eff(e: dict[str, Any], k: str, budget: int) -> str:
    steps = e.get(k)
    head = f"> {budget:,}" if steps is None else f"{steps:,.0f}"
    ratio = e.get(f"ratio_{k}")
    if ratio is None:
        return head
    # three significant digits, as integers with separators from 1,000 on (2,270×, not 2.27e+03×)
    text = f"{float(f'{ratio:.3g}'):,.0f}" if ratio >= 1000 else f"{ratio:.3g}"
    return f"{head} ({'> ' if e.get(f'bound_{k}') == 'lower' else ''}{text}×)"


def efficiency_table(eff: dict[str, Any]) -> str:
    """The sample-efficiency table (markdown): steps to first / stable success, both thresholds."""
    head = (
        "| task | method | seeds | budget (true-plant steps) | first within ε_T | stable within ε_T "
        f"| first within {GOAL_M * 1e3:g} mm | stable within {GOAL_M * 1e3:g} mm |\n"
        "|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for task, methods in eff.items():
        for method, m in methods.items():
            cells = [
                _fmt_eff(m[name], k, m["budget"])
                for name in THRESHOLDS
                for k in ("first", "stable")
            ]
            lines.append(
                f"| {task} | {method} | {m['seeds']} | {m['budget']:,} | "
                + " | ".join(cells)
                + " |"
            )
    notes = (
        f"\nMedians over seeds of true-plant env steps (pre-training included); a seed that never got "
        f'there counts as +∞ ("> budget" when the median is +∞). In brackets: ÷ the median of the iLQG-LD recipe '
        "with the fewest steps at that threshold. "
        f"Stable: {STABLE_EVALS} evaluations in a row (RL), the learned law staying within to the end "
        "(iLQG-LD).\n"
    )
    return head + "\n".join(lines) + "\n" + notes


def budget_table(rows: list[dict[str, Any]]) -> str:
    """The budget check, one line per RL seed: is its curve flat over the last third?

    The median final gripper distance over the evaluations in each third of the budget
    (:func:`experiments.curves.thirds`) and the verdict of :func:`experiments.curves.trend`:
    flat (the last third within a factor 1.25 of the middle one), still falling (the budget
    was too short to say where it would end), or rising (it got worse). Empty without RL rows.
    """
    rl = [r for r in rows if r["kind"] == "rl"]
    if not rl:
        return ""
    lines = [
        "",
        "Budget check: median final distance [mm] over the evaluations in each third of the "
        f"budget; flat: the last third within ×{FLAT_FACTOR} of the middle one",
        "",
        "| task | method | seed | budget | 1st third | 2nd third | last third | last third is |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rl, key=lambda r: (r["task"], r["method"])):
        budget = r["budget"]
        for seed, m, v, at in zip(
            r["seeds"], r["thirds_m"], r["last_third"], r["diverged_at"], strict=True
        ):
            cells = " | ".join("—" if x is None else f"{1e3 * x:.1f}" for x in m)
            verdict = v or "—"
            if at is not None:
                verdict += f" (diverged at {at:,})"
            lines.append(
                f"| {r['task']} | {r['method']} | {seed} | {budget:,} | {cells} | {verdict} |"
            )
    return "\n".join(lines) + "\n"


def _rl_points(curve: list[dict[str, Any]], key: str) -> list[tuple[float, float]]:
    return [
        (max(1.0, float(p["env_steps"])), float(p[key]))
        for p in curve
        if p.get(key) is not None and math.isfinite(float(p[key]))
    ]


def _plot_ilqgld(ax_d: Any, ax_j: Any, learn: list[dict[str, Any]]) -> None:
    """iLQG-LD per recipe: median and IQR over seeds of each episode's miss and J.

    Pre-training rollouts as hollow markers, iLQG-LD episodes filled.
    """
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in learn:
        groups.setdefault(r["method"], []).append(r)
    styles = iter(("k", "tab:purple", "tab:brown", "tab:olive"))
    for method, rs in groups.items():
        color = next(styles, "k")
        curves = [[p for p in r["curves"][0] if p.get("final_distance_m") is not None] for r in rs]
        curves = [c for c in curves if c]
        if curves:
            b = band(
                [
                    [(max(1.0, float(p["env_steps"])), float(p["final_distance_m"])) for p in c]
                    for c in curves
                ]
            )
            ax_d.plot(
                b.steps,
                b.median,
                "-",
                color=color,
                lw=1.2,
                label=f"{method} ({_seeds(len(curves))})",
            )
            ax_d.fill_between(b.steps, b.q25, b.q75, color=color, alpha=0.15)
            pre = {
                max(1.0, float(p["env_steps"]))
                for c in curves
                for p in c
                if p.get("kind") == "pre-training"
            }
            hollow = np.isin(b.steps, sorted(pre))
            ax_d.plot(b.steps[hollow], b.median[hollow], "o", mfc="none", color=color, ms=3)
            ax_d.plot(b.steps[~hollow], b.median[~hollow], "o", color=color, ms=4)
        js = [r["J_curve"] for r in rs if r.get("J_curve")]
        if js:
            b = band([[(max(1.0, float(x)), float(y)) for x, y in c] for c in js])
            ax_j.plot(
                b.steps,
                b.median,
                "o-",
                color=color,
                ms=4,
                lw=1.2,
                label=f"{method} ({_seeds(len(js))})",
            )
            ax_j.fill_between(b.steps, b.q25, b.q75, color=color, alpha=0.15)


def plot_curves(rows: list[dict[str, Any]], path: Path) -> None:
    """Learning curves: final distance and J against true-plant env steps, log-log.

    Median and IQR over seeds per method (RL evaluations, iLQG-LD episodes with its pre-training
    rollouts hollow), the ε_T and 2-mm lines drawn.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in rows if r["kind"] != "missing"}) or ["brachiation1"]
    fig, axes = plt.subplots(2, len(tasks), figsize=(6.5 * len(tasks), 8), squeeze=False)
    for col, task in enumerate(tasks):
        ax_d, ax_j = axes[0][col], axes[1][col]
        for r in rows:
            if r["task"] != task:
                continue
            if r["kind"] == "rl":
                for ax, key in ((ax_d, "final_distance_m"), (ax_j, "J")):
                    curves = [c for c in (_rl_points(c, key) for c in r["curves"]) if c]
                    if not curves:
                        continue
                    b = band(curves)
                    (line,) = ax.plot(
                        b.steps, b.median, label=f"{r['method']} ({_seeds(len(curves))})"
                    )
                    ax.fill_between(b.steps, b.q25, b.q75, color=line.get_color(), alpha=0.2)
            elif r["kind"] == "plan" and r["final_distance_m"] is not None:
                ax_d.axhline(r["final_distance_m"][0], ls=":", color="k", label=r["method"])
        _plot_ilqgld(ax_d, ax_j, [r for r in rows if r["task"] == task and r["kind"] == "learn"])
        ax_d.axhline(EPS_T, ls="--", color="r", label="ε_T = 0.04 m")
        ax_d.axhline(GOAL_M, ls="--", color="g", label=f"goal {GOAL_M * 1e3:g} mm")
        ax_d.set(xscale="log", yscale="log", title=f"{task} (hollow markers: iLQG-LD pre-training)",
                 ylabel="final gripper-to-bar distance [m]")  # fmt: skip
        ax_j.set(
            xscale="log", yscale="log", xlabel="true-plant env steps", ylabel="J (minus the return)"
        )
        for ax in (ax_d, ax_j):
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(config: CompareConfig, out: Path) -> dict[str, Any]:
    """Collect the rows, write ``table.md``, ``results.json`` and ``learning_curves.png``."""
    out = Path(out)
    plan_dirs = [Path(p) for p in config.plan]
    if not plan_dirs and config.run_plan:
        from . import plan as plan_cmd

        cfg = plan_cmd.PlanConfig(
            task="brachiation", plan_model="nominal", plant="true", phase=1, seed=config.seed
        )
        target = out / "plan-nominal-brachiation1"
        target.mkdir(parents=True, exist_ok=True)
        plan_cmd.run(cfg, target)
        plan_dirs = [target]
    rows = collect_rows(config, plan_dirs)
    eff = efficiency(rows)
    sample = sample_efficiency(rows)
    table = markdown_table(rows, eff) + "\n" + efficiency_table(sample) + budget_table(rows)
    (out / "table.md").write_text(table)
    record = {
        "kind": "compare",
        "config": {**config.__dict__},
        "eps_T_m": EPS_T,
        "goal_m": GOAL_M,
        "rows": [{k: v for k, v in r.items() if k != "curves"} for r in rows],
        "efficiency": eff,
        "sample_efficiency": sample,
    }
    write_json(out / "results.json", record)
    plot_curves(rows, out / "learning_curves.png")
    print(table)
    return record
