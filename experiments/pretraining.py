"""Ablation of Algorithm 2's pre-training: how much of it does iLQG-LD need ("at its leanest")?

Each run is ``brachiation learn``'s recipe (:class:`LearningSettings`, one phase learned on its
own, true plant Δm = -0.15 kg, nMSE recorded on the true optimum) with only the pre-training
changed (:data:`SETTINGS`: the paper's 5 targets x (1 clean + 10 noisy) runs down to none).
Every (setting, phase, seed) is one job of :func:`agents.jobs.run_jobs`. Writes into ``--out``
(atomically, via a temporary sibling folder; an existing ``--out`` is refused):
``results.json`` (one record per run), ``report.md`` (medians over seeds) and
``pretraining.png`` (miss per episode against cumulative true-plant steps).

    python -m experiments.pretraining --out DIR [--phases 0 1 2] [--seeds 0 1 2]
        [--settings paper two one-noisy one-clean none] [--workers 1] [--quick]
        [--time-budget MINUTES]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import platform
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

from . import curves
from .options import check_workers

__all__ = [
    "SETTINGS",
    "Job",
    "make_settings",
    "summarise_episodes",
    "censored_median",
    "aggregate",
    "run_job",
    "main",
]

PROG = "python -m experiments.pretraining"

#: Pre-training of each setting: (n_pretrain artificial targets, n_noisy runs each, clean run).
SETTINGS: dict[str, tuple[int, int, bool]] = {
    "paper": (5, 10, True),
    "two": (2, 10, True),
    "one-noisy": (1, 10, True),
    "one-clean": (1, 0, True),
    "none": (0, 0, True),
}

EPS_T = 0.04  # m, the paper's ε_T (LearningSettings().loop.eps_T)
GOAL = 0.002  # m, the 2-mm goal (LearningSettings().loop.goal)
N_PHASES = 3  # phases of the default bars: 0 swing-up, 1 and 2 brachiations


@dataclass(frozen=True)
class Job:
    """One run: ``setting`` on ``phase`` with ``seed`` (the agent's; the loop uses seed + phase)."""

    setting: str
    phase: int
    seed: int
    quick: bool = False
    deadline: float | None = None  # epoch time after which the job is skipped, not started


def make_settings(setting: str, quick: bool = False) -> Any:
    """The recipe's :class:`LearningSettings` with ``setting``'s pre-training.

    ``quick``: :func:`agents.brachiation.learning.quick_settings`'s budget (≤ 2 iLQG-LD
    episodes, 3 / 2 passes, no minimum episodes), pre-training capped at 1 target x 2 noisy
    runs (the setting's clean run and its zero counts are kept).
    """
    from agents.brachiation.learning import LearningSettings, quick_settings

    n_pre, n_noisy, clean = SETTINGS[setting]
    s = LearningSettings()
    if quick:
        s = quick_settings(s)
        n_pre, n_noisy = min(n_pre, 1), min(n_noisy, 2)
    loop = dataclasses.replace(s.loop, n_pretrain=n_pre, n_noisy=n_noisy, include_clean=clean)
    return dataclasses.replace(s, loop=loop)


def summarise_episodes(
    episodes: Sequence[dict[str, Any]], eps_T: float = EPS_T, goal: float = GOAL
) -> dict[str, Any]:
    """Step counts of one run from its episode records (``kind``, ``env_steps``, ``final_distance_m``).

    Steps are cumulative true-plant ``env.step`` calls, pre-training included, through the end
    of the first **iLQG-LD** episode (the real-target attempts; pre-training runs aim at
    artificial targets) whose miss is ≤ the threshold (``None`` if none is).
    """
    cum = pre = 0
    out: dict[str, Any] = {
        "steps_to_eps_T": None, "episodes_to_eps_T": None,
        "steps_to_goal": None, "episodes_to_goal": None,
    }  # fmt: skip
    misses: list[float] = []
    n_pre = 0
    for e in episodes:
        cum += int(e["env_steps"])
        if e["kind"] == "pre-training":
            pre += int(e["env_steps"])
            n_pre += 1
            continue
        d = float(e["final_distance_m"])
        misses.append(d)
        for key, thr in (("eps_T", eps_T), ("goal", goal)):
            if out[f"steps_to_{key}"] is None and d <= thr:
                out[f"steps_to_{key}"] = cum
                out[f"episodes_to_{key}"] = len(misses)
    finite = [m for m in misses if math.isfinite(m)]
    out.update(
        pretrain_steps=pre, pretrain_episodes=n_pre, env_steps=cum, ilqgld_episodes=len(misses),
        best_miss_m=min(finite) if finite else None, last_miss_m=misses[-1] if misses else None,
        first_miss_m=misses[0] if misses else None,
    )  # fmt: skip
    return out


def censored_median(values: Sequence[float | None], budget: float) -> tuple[float | None, float]:
    """Median over runs where ``None`` means "not reached within ``budget``" (value > budget).

    Returns ``(median, bound)``: ``median`` (:func:`experiments.curves.censored_median`) is
    ``None`` when the median run did not reach it, and then the median is known only to exceed
    ``bound``: ``budget`` (odd count, or both middle runs censored), ``(v + budget) / 2`` (even
    count, lower middle ``v`` reached).
    """
    if not values:
        return None, math.nan
    med = curves.censored_median(values)
    key = sorted((math.inf if v is None else float(v)) for v in values)
    n = len(key)
    if med is None and n % 2 == 0 and not math.isinf(key[n // 2 - 1]):
        return None, (key[n // 2 - 1] + float(budget)) / 2
    return med, float(budget)


def _median(values: Sequence[float | None]) -> float | None:
    v = [float(x) for x in values if x is not None and math.isfinite(x)]
    return statistics.median(v) if v else None


def aggregate(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (setting, phase) of the finished runs (``status == "ok"``), in input order.

    Per row: ``n`` runs, ``pretrain_steps``, ``budget_steps`` (the largest of the runs'),
    for each threshold the runs that reached it (``reached_eps_T``, ``reached_goal``) and
    :func:`censored_median` of the steps (``steps_to_*`` or ``None`` with ``steps_to_*_bound``);
    medians of the best miss, the final nMSE on the true optimum, the iLQG-LD episodes and the
    wall time over the runs that have them (``*_n``: how many).
    """
    groups: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for r in records:
        if r.get("status") == "ok":
            groups.setdefault((r["setting"], int(r["phase"])), []).append(r)
    rows = []
    for (setting, phase), rs in groups.items():
        budget = max(int(r["budget_steps"]) for r in rs)
        row: dict[str, Any] = {
            "setting": setting, "phase": phase, "n": len(rs), "budget_steps": budget,
            "pretrain_steps": _median([r["pretrain_steps"] for r in rs]),
            "seeds": sorted(int(r["seed"]) for r in rs),
        }  # fmt: skip
        for key in ("eps_T", "goal"):
            vals = [r[f"steps_to_{key}"] for r in rs]
            med, bound = censored_median(vals, budget)
            row[f"reached_{key}"] = sum(v is not None for v in vals)
            row[f"steps_to_{key}"] = med
            row[f"steps_to_{key}_bound"] = bound
        for key in ("best_miss_m", "final_nmse", "ilqgld_episodes", "env_steps", "wall_time_s"):
            vals = [r.get(key) for r in rs]
            row[key] = _median(vals)
            row[f"{key}_n"] = sum(v is not None and math.isfinite(v) for v in vals)
        rows.append(row)
    return rows


def _budget(settings: Any, n_steps: int) -> int:
    """Most env steps a run may take: every pre-training run and every iLQG-LD episode."""
    loop = settings.loop
    pre = loop.n_pretrain * (int(loop.include_clean) + loop.n_noisy)
    return int((pre + loop.max_episodes * (1 + loop.n_explore)) * n_steps)


def run_job(job: Job) -> dict[str, Any]:
    """One ``brachiation learn``-style run of ``job.phase`` with ``job.setting``'s pre-training."""
    base = {"setting": job.setting, "phase": job.phase, "seed": job.seed, "quick": job.quick}
    if job.deadline is not None and time.time() > job.deadline:
        return {**base, "status": "skipped", "reason": "time budget used up before the job"}
    import gymnasium as gym

    import brachiation_env  # noqa: F401 (registers the ids)
    from agents.brachiation.learning import (
        SERVO_ROWS,
        ILQGLDAgent,
        true_optimum,
        true_optimum_nmse,
    )
    from brachiation_env.constants import DEFAULT_MASS_CHANGE, ENV_ID
    from brachiation_env.hybrid import DEFAULT_BARS, task_phases
    from brachiation_env.plant import Plant

    t0 = time.perf_counter()
    s = make_settings(job.setting, job.quick)
    plant = DEFAULT_MASS_CHANGE
    pl_true = Plant.true(plant)
    env = gym.make(ENV_ID, plant=pl_true, bars=DEFAULT_BARS)
    try:
        agent = ILQGLDAgent(env, (job.phase,), s, seed=job.seed)
        n_steps = agent.horizon(job.phase)
        t1 = time.perf_counter()
        opt = true_optimum(job.phase, pl_true, DEFAULT_BARS, settings=s, n_steps=n_steps)
        t_opt = time.perf_counter() - t1
        agent.learn(evaluate={job.phase: opt})
    finally:
        env.close()
    pl = agent.results[job.phase]
    res = pl.result
    eps: list[dict[str, Any]] = [
        {
            "kind": e.kind,
            "env_steps": int(e.env_steps),
            "final_distance_m": float(e.final_distance_m),
            "noisy": bool(e.noisy),
            "one_step_nmse": float(e.model_nmse),
            "true_optimum_nmse": float(e.eval_nmse),
            "wall_time_s": float(e.wall_time_s),
        }  # fmt: skip
        for e in res.episodes
    ]
    summary = summarise_episodes(eps, s.loop.eps_T, s.loop.goal)
    pre_misses = [e["final_distance_m"] for e in eps if e["kind"] == "pre-training"]
    last_ilqgld = [e for e in eps if e["kind"] == "ilqg-ld"]
    return {
        **base,
        "status": "ok",
        "kind": task_phases(DEFAULT_BARS)[job.phase].kind,
        "mass_change_kg": plant,
        "loop_seed": job.seed + job.phase,
        "n_steps_per_episode": n_steps,
        "budget_steps": _budget(s, n_steps),
        "eps_T_m": s.loop.eps_T,
        "goal_m": s.loop.goal,
        **summary,
        "final_miss_m": summary["best_miss_m"],  # the kept law's miss (the best episode's)
        "pretrain_best_miss_m": min(pre_misses) if pre_misses else None,
        "final_nmse": float(true_optimum_nmse(pl.composite, opt)),
        "final_nmse_servo_rows": float(true_optimum_nmse(pl.composite, opt, SERVO_ROWS)),
        "last_one_step_nmse": last_ilqgld[-1]["one_step_nmse"] if last_ilqgld else None,
        "true_optimum_distance_m": float(opt.distance_m),
        "converged": bool(res.converged),
        "stop_reason": res.reason,
        "receptive_fields": [int(k) for k in pl.composite.residual.num_rfs],
        "wall_time_s": float(pl.wall_time_s),  # the learning run (Algorithm 2) alone
        "optimum_wall_time_s": t_opt,  # the true optimum (evaluation only)
        "job_wall_time_s": time.perf_counter() - t0,
        "settings": {
            "n_pretrain": s.loop.n_pretrain,
            "n_noisy": s.loop.n_noisy,
            "include_clean": s.loop.include_clean,
            "max_episodes": s.loop.max_episodes,
            "min_episodes_by_kind": [list(p) for p in s.min_episodes_by_kind],
            "pretrain_passes": s.pretrain_passes,
            "episode_passes": s.episode_passes,
            "command_noise": list(s.loop.command_noise or ()),
            "patience": s.loop.patience,
        },  # fmt: skip
        "episodes": eps,
    }


# ---- the report -------------------------------------------------------------------------------


def _steps_cell(row: dict[str, Any], key: str) -> str:
    med = row[f"steps_to_{key}"]
    k, n = row[f"reached_{key}"], row["n"]
    text = f"> {row[f'steps_to_{key}_bound']:,.0f}" if med is None else f"{med:,.0f}"
    return f"{text} ({k}/{n})"


def _num(v: float | None, fmt: str, n: int | None = None, total: int | None = None) -> str:
    text = "–" if v is None else format(v, fmt)
    return text if n is None or n == total else f"{text} ({n}/{total})"


def _mm(v: float | None) -> str:
    return "–" if v is None else f"{v * 1e3:.2f}"


def report_markdown(result: dict[str, Any]) -> str:
    """``report.md``: the medians per (setting, phase), every run, and what did not run."""
    records = result["runs"]
    rows = aggregate(records)
    cfg = result["config"]
    phase_names = {0: "0 swing-up", 1: "1 first brachiation", 2: "2 second brachiation"}
    lines = [
        "# Pre-training ablation of iLQG-LD (Algorithm 2)",
        "",
        f"True plant Δm = {cfg['mass_change_kg']:+.2f} kg; each phase learned on its own with "
        f"the recipe's LearningSettings, only the pre-training changed; seeds {cfg['seeds']}"
        + (" (**--quick budget**)" if cfg["quick"] else "")
        + ".",
        "Steps: cumulative true-plant env steps, pre-training included, through the first "
        f"iLQG-LD episode whose grasp miss is ≤ ε_T = {EPS_T} m / ≤ {GOAL * 1e3:.0f} mm. "
        '"> B": the median run did not reach it within the budget B (pre-training + '
        "max iLQG-LD episodes; a run may stop earlier by the loop's own rule). (k/n): runs "
        "that reached it / runs. Miss: the best iLQG-LD episode's (the law the agent keeps). "
        "nMSE: on the true optimum (joint-acceleration rows) after the last episode.",
        "",
        "| setting | pre-training (targets × runs) | phase | pre-training steps | steps to ε_T "
        "(k/n) | steps to 2 mm (k/n) | final miss [mm] | nMSE | iLQG-LD episodes | "
        "total steps | wall [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        n_pre, n_noisy, clean = SETTINGS[r["setting"]]
        runs = "none" if n_pre == 0 else f"{n_pre} × ({int(clean)} + {n_noisy})"
        lines.append(
            f"| {r['setting']} | {runs} | {phase_names.get(r['phase'], r['phase'])} | "
            f"{r['pretrain_steps']:,.0f} | {_steps_cell(r, 'eps_T')} | "
            f"{_steps_cell(r, 'goal')} | "
            f"{_num(None if r['best_miss_m'] is None else r['best_miss_m'] * 1e3, '.2f', r['best_miss_m_n'], r['n'])} | "
            f"{_num(r['final_nmse'], '.1e', r['final_nmse_n'], r['n'])} | "
            f"{_num(r['ilqgld_episodes'], '.0f')} | {_num(r['env_steps'], ',.0f')} | "
            f"{_num(r['wall_time_s'], '.0f')} |"
        )  # fmt: skip
    lines += ["", "Medians over the n seeds; budget per row:", ""]
    lines += [
        f"* {r['setting']}, phase {r['phase']}: budget {r['budget_steps']:,} steps, seeds {r['seeds']}"
        for r in rows
    ]
    lines += [
        "",
        "## Every run",
        "",
        "| setting | phase | seed | pre-training steps | steps to ε_T (episode) | steps to 2 mm "
        "(episode) | first / best / last miss [mm] | nMSE | episodes | stop | wall [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        if r.get("status") != "ok":
            continue

        def cell(key: str, r: dict[str, Any] = r) -> str:
            v = r[f"steps_to_{key}"]
            return f"> {r['budget_steps']:,}" if v is None else f"{v:,} ({r[f'episodes_to_{key}']})"

        lines.append(
            f"| {r['setting']} | {r['phase']} | {r['seed']} | {r['pretrain_steps']:,} | "
            f"{cell('eps_T')} | {cell('goal')} | {_mm(r['first_miss_m'])} / "
            f"{_mm(r['best_miss_m'])} / {_mm(r['last_miss_m'])} | {_num(r['final_nmse'], '.1e')} | "
            f"{r['ilqgld_episodes']} | {r['stop_reason']} | {r['wall_time_s']:.0f} |"
        )  # fmt: skip
    other = [r for r in records if r.get("status") != "ok"]
    if other:
        lines += ["", "## Not run or failed", ""]
        for r in other:
            why = r.get("reason") or (r.get("error") or "").strip().splitlines()[-1:]
            why = why if isinstance(why, str) else " ".join(why)
            lines.append(
                f"* {r['setting']}, phase {r['phase']}, seed {r['seed']}: {r['status']} ({why})"
            )
    lines += [
        "",
        f"Command: `{result['command']}`; {result['jobs_ok']} of {result['jobs']} runs "
        f"finished; job time {result['job_wall_time_s']:.0f} s, wall {result['wall_time_s']:.0f} s.",
        "",
    ]
    return "\n".join(lines)


def plot(records: Sequence[dict[str, Any]], path: Path) -> None:
    """Miss per iLQG-LD episode against cumulative true-plant steps, one panel per phase."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in records if r.get("status") == "ok"]
    phases = sorted({int(r["phase"]) for r in ok}) or [1]
    names = list(SETTINGS)
    colours = {s: plt.get_cmap("tab10")(i) for i, s in enumerate(names)}
    fig, axes = plt.subplots(1, len(phases), figsize=(5.2 * len(phases), 4.4), squeeze=False)
    titles = {
        0: "phase 0: swing-up",
        1: "phase 1: first brachiation",
        2: "phase 2: second brachiation",
    }
    for ax, phase in zip(axes[0], phases, strict=True):
        seen: set[str] = set()
        for r in ok:
            if int(r["phase"]) != phase:
                continue
            cum, xs, ys = 0, [], []
            for e in r["episodes"]:
                cum += e["env_steps"]
                if e["kind"] == "ilqg-ld" and e["final_distance_m"] > 0:
                    xs.append(cum)
                    ys.append(e["final_distance_m"])
            c = colours[r["setting"]]
            label = None if r["setting"] in seen else r["setting"]
            seen.add(r["setting"])
            ax.plot(xs, ys, "-o", color=c, ms=3, lw=1, alpha=0.8, label=label)
            if r["pretrain_steps"] > 0:
                ax.axvline(r["pretrain_steps"], color=c, ls=":", lw=1, alpha=0.6)
        ax.axhline(EPS_T, color="k", ls="--", lw=0.8)
        ax.axhline(GOAL, color="k", ls="-.", lw=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        for y, text in ((EPS_T, r"$\varepsilon_T$ = 0.04 m"), (GOAL, "2 mm")):
            ax.text(0.01, y, text, va="bottom", fontsize=7, transform=ax.get_yaxis_transform())
        ax.set_title(titles.get(phase, f"phase {phase}"))
        ax.set_xlabel("cumulative true-plant env steps (pre-training included)")
        ax.set_ylabel("grasp miss of the iLQG-LD episode [m]")
        ax.grid(True, which="both", alpha=0.2)
        if seen:  # no finished job on this panel: nothing to name (and no matplotlib warning)
            ax.legend(fontsize=7, title="setting (dotted: end of pre-training)", title_fontsize=7)
        else:
            ax.text(0.5, 0.5, "no finished job", ha="center", transform=ax.transAxes)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---- command line -------------------------------------------------------------------------------


class UsageError(Exception):
    """A user mistake: one line on stderr, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output folder (must not exist)")
    p.add_argument(
        "--phases", type=int, nargs="+", default=[0, 1, 2], help="phases, run in this order"
    )
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="agent seeds")
    p.add_argument("--settings", nargs="+", default=list(SETTINGS), help=f"of {list(SETTINGS)}")
    p.add_argument("--workers", type=int, default=1, help="parallel jobs (1: in this process)")
    p.add_argument("--quick", action="store_true", help="tiny budget (tests)")
    p.add_argument(
        "--time-budget", type=float, default=None, metavar="MINUTES",
        help="start no job after this many minutes (the rest are recorded as skipped)",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def parse(argv: Sequence[str] | None) -> argparse.Namespace:
    """Parse and check every argument; nothing is computed or written (``UsageError``)."""
    from experiments.records import OutputFolderError, check_new_out

    args = build_parser().parse_args(argv)
    bad = [s for s in args.settings if s not in SETTINGS]
    if bad:
        raise UsageError(f"unknown setting(s) {bad}; choose from {list(SETTINGS)}")
    for name in ("settings", "phases", "seeds"):
        vals = getattr(args, name)
        if len(set(vals)) != len(vals):
            raise UsageError(f"--{name} has duplicates: {vals}")
    if any(not 0 <= j < N_PHASES for j in args.phases):
        raise UsageError(f"--phases must be in 0..{N_PHASES - 1}, got {args.phases}")
    if any(not 0 <= s < 2**32 - N_PHASES for s in args.seeds):
        raise UsageError(f"--seeds must be ints in [0, 2**32 - {N_PHASES}), got {args.seeds}")
    try:
        check_workers(args.workers, name="--workers", ray_hint=False)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if args.time_budget is not None and not (
        math.isfinite(args.time_budget) and args.time_budget > 0
    ):
        raise UsageError(f"--time-budget must be a number of minutes > 0, got {args.time_budget}")
    try:
        check_new_out(args.out)
    except OutputFolderError as e:
        raise UsageError(str(e)) from None
    return args


def _versions() -> dict[str, Any]:
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, Any] = {"python": platform.python_version()}
    for pkg in ("brachiation-ilqgld", "numpy", "scipy", "numba", "gymnasium", "matplotlib", "tqdm"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    root = Path(__file__).resolve().parents[1]
    try:  # read-only queries
        out["git_commit"] = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
            ).stdout.strip()
            or None
        )
        diff = subprocess.run(
            ["git", "diff", "--quiet", "HEAD", "--", "agents", "brachiation_env", "experiments"],
            cwd=root, capture_output=True, timeout=10,
        )  # fmt: skip
        out["git_tracked_changes"] = diff.returncode == 1
    except (OSError, subprocess.SubprocessError):
        out["git_commit"] = None
    return out


def _run(args: argparse.Namespace, tmp: Path, argv: Sequence[str]) -> dict[str, Any]:
    from tqdm import tqdm

    from agents.jobs import JobOutcome, run_jobs
    from brachiation_env.constants import DEFAULT_MASS_CHANGE
    from experiments.records import write_json

    t0 = time.perf_counter()
    versions = (
        _versions()
    )  # at the start: the code this process imports, not an edit made meanwhile
    deadline = None if args.time_budget is None else time.time() + 60.0 * args.time_budget
    jobs = [
        Job(s, j, seed, args.quick, deadline)
        for j in args.phases for s in args.settings for seed in args.seeds
    ]  # fmt: skip
    records: list[dict[str, Any] | None] = [None] * len(jobs)
    bar = tqdm(total=len(jobs), desc="pre-training ablation", unit=" run", disable=args.no_progress)
    (tmp / "runs").mkdir()

    def done(i: int, o: JobOutcome) -> None:
        job = jobs[i]
        base: dict[str, Any] = {
            "setting": job.setting, "phase": job.phase, "seed": job.seed, "quick": job.quick
        }  # fmt: skip
        rec = o.result if o.ok else {**base, "status": "failed", "error": o.error}
        records[i] = rec
        name = f"{job.setting}_phase{job.phase}_seed{job.seed}.json"
        write_json(tmp / "runs" / name, rec)
        bar.update(1)
        if rec["status"] == "ok":
            g = rec["steps_to_goal"]
            msg = (
                f"{job.setting} phase {job.phase} seed {job.seed}: best {_mm(rec['best_miss_m'])} mm, "
                f"to eps_T {rec['steps_to_eps_T']}, to 2 mm {g}, pre {rec['pretrain_steps']}, "
                f"{rec['ilqgld_episodes']} episodes, nMSE {rec['final_nmse']:.1e}, "
                f"{rec['wall_time_s']:.0f} s"
            )
        else:
            msg = f"{job.setting} phase {job.phase} seed {job.seed}: {rec['status']}"
            if rec["status"] == "failed":
                msg += "\n" + str(rec["error"])
        tqdm.write(msg)
        sys.stdout.flush()

    run_jobs(run_job, jobs, "local", min(args.workers, len(jobs)), on_done=done)
    bar.close()
    runs = [r for r in records if r is not None]
    ok = [r for r in runs if r["status"] == "ok"]
    result = {
        "config": {
            "phases": args.phases,
            "seeds": args.seeds,
            "settings": args.settings,
            "workers": args.workers,
            "quick": args.quick,
            "time_budget_min": args.time_budget,
            "mass_change_kg": DEFAULT_MASS_CHANGE,
            "eps_T_m": EPS_T,
            "goal_m": GOAL,
            "pretraining": {
                s: dict(zip(("n_pretrain", "n_noisy", "include_clean"), SETTINGS[s], strict=True))
                for s in args.settings
            },
        },  # fmt: skip
        "command": " ".join([PROG, *argv]),
        "versions": versions,
        "jobs": len(jobs),
        "jobs_ok": len(ok),
        "job_wall_time_s": float(sum(r.get("job_wall_time_s", 0.0) for r in ok)),
        "wall_time_s": time.perf_counter() - t0,
        "summary": aggregate(runs),
        "runs": runs,
    }
    write_json(tmp / "results.json", result)
    (tmp / "report.md").write_text(report_markdown(result), encoding="utf-8")
    plot(runs, tmp / "pretraining.png")
    return result


class _TerminatedError(Exception):
    pass


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ablation; 0 ok, 1 if a job failed, 2 on a usage error, 130/143 interrupted."""
    from experiments.records import OutputFolderError, run_folder

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parse(argv)
    except UsageError as e:
        print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2

    def on_term(signum: int, frame: object) -> None:
        raise _TerminatedError

    try:
        old = signal.signal(signal.SIGTERM, on_term)
    except ValueError:  # not the main thread
        old = None
    try:
        with run_folder(args.out) as tmp:
            result = _run(args, tmp, argv)
    except OutputFolderError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except _TerminatedError:
        return 143
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)
    print(f"wrote {args.out}: results.json, report.md, pretraining.png")
    return 0 if all(r["status"] != "failed" for r in result["runs"]) else 1


if __name__ == "__main__":
    sys.exit(main())
