"""``brachiation robustness``: what each controller withstands, scored as double_pendulum scores it.

Every controller (:mod:`agents.brachiation.controllers`) is prepared on every plant of the
grid (:mod:`agents.brachiation.robustness`: one discrepancy at a time on the nominal model)
and scored on seeded episodes; success = every grasp of the task within ε_T = 0.04 m (the
paper's criterion), also reported at 5 mm. Scores per criterion and overall as
:mod:`agents.benchmark` computes them. docs/robustness.md has every range and the scoring.

Every (controller, plant) is a job of the one job runner (:mod:`agents.jobs`): local processes
(``--workers``) or Ray (``--backend ray [--ray-address ADDR]``). A job's result depends on its
arguments only, so the output depends on neither the backend nor the worker count. Each
finished job is kept in ``<out>.partial/jobs/`` as it finishes; an interrupted run started
again with the same arguments redoes only the jobs that did not finish (a partial folder of
other arguments is discarded, said once). ``--out`` itself is complete or absent.

Writes ``report.md`` (controllers × criteria and the overall score, at ε_T and at 5 mm; where
each controller fails), ``results.json`` (``config``, ``runs``: one record per scored episode,
``scores``, ``scores_5mm``, ``wall_time_s``), ``scores.png`` and ``sweeps.png``.

Command-module contract of :mod:`experiments.cli`: ``HELP``, :func:`add_arguments`,
:func:`from_args`, :func:`run`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from agents.benchmark import CriterionScore, failing_levels, score_records
from agents.brachiation.controllers import (
    TASKS,
    Controller,
    ILQGLDController,
    OracleController,
    SB3Controller,
    make_controller,
)
from agents.brachiation.learning import quick_settings
from agents.brachiation.robustness import (
    CRITERIA,
    REPEATED,
    STRICT_M,
    RobustnessJob,
    ScoredPlant,
    criteria,
    episode_seed,
    run_job,
)
from agents.jobs import JobOutcome, check_backend, raise_os_error, run_jobs
from brachiation_env.hybrid import GRASP_TOLERANCE
from brachiation_env.plant import Plant

from .options import (
    add_backend_arguments,
    check_cluster,
    check_inputs_apart,
    check_seed,
    check_workers,
)
from .records import read_json, write_json

__all__ = ["HELP", "RobustnessConfig", "add_arguments", "from_args", "run", "report"]

HELP = "robustness benchmark: controllers × one-at-a-time plant discrepancies, scored"

DEFAULT_CONTROLLERS = ("nominal", "oracle", "ilqgld")


@dataclass(frozen=True)
class RobustnessConfig:
    """A ``brachiation robustness`` run.

    Attributes:
        task: A key of :data:`agents.brachiation.controllers.TASKS`.
        controllers: Controller names (``nominal``, ``oracle``, ``ilqgld``, ``sb3:PATH``, or a
            registered one).
        quick: The reduced grid.
        seed: Seed of every controller and of the scored episodes.
        workers: Jobs side by side (``None``: one per core).
        backend: ``"local"`` or ``"ray"``.
        ray_address: Ray cluster to join (``None``: a local Ray instance).
        progress: Show a progress bar.
        partial: Where finished jobs survive an interruption (``None``: not kept).
    """

    task: str = "brachiation-1"
    controllers: tuple[str, ...] = DEFAULT_CONTROLLERS
    quick: bool = False
    seed: int = 0
    workers: int | None = None
    backend: str = "local"
    ray_address: str | None = None
    progress: bool = True
    partial: Path | None = None

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {tuple(TASKS)}, got {self.task!r}")
        if not self.controllers:
            raise ValueError("--controllers needs at least one controller")
        if len(set(self.controllers)) != len(self.controllers):
            raise ValueError(f"--controllers lists one twice: {list(self.controllers)}")
        for c in self.controllers:
            ctrl = make_controller(c)  # ValueError naming an unknown one
            if isinstance(ctrl, SB3Controller):
                ctrl.check_task(self.task)  # a saved agent of another task: refused up front
        check_seed(self.seed)
        check_backend(self.backend, self.ray_address)
        check_workers(self.workers, self.backend)

    def controller_objects(self) -> list[Controller]:
        """The controllers, built.

        ``quick``: iLQG-LD on :func:`quick_settings`' budget, the oracle warm-started from the
        nominal optimum (one solve per plant instead of a multi-start).
        """
        out = [make_controller(c) for c in self.controllers]
        if not self.quick:
            return out
        quick: list[Controller] = []
        for c in out:
            if isinstance(c, ILQGLDController):
                c = dataclasses.replace(c, settings=quick_settings())
            elif isinstance(c, OracleController):
                c = dataclasses.replace(c, warm=True)
            quick.append(c)
        return quick

    def grid(self, controller: Controller) -> list[ScoredPlant]:
        """The scored plants of ``controller`` (drift: learners on a lone phase only)."""
        lone = len(TASKS[self.task].phases) == 1
        return criteria(self.quick, learners=controller.learns and lone)

    def to_dict(self) -> dict[str, Any]:
        """What the record keeps (and what a resumed run must match)."""
        d = asdict(self)
        for k in ("workers", "backend", "ray_address", "progress", "partial"):
            d.pop(k)
        d["controllers"] = list(self.controllers)
        return d


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``brachiation robustness``."""
    parser.add_argument("--task", default="brachiation-1", help=f"one of {', '.join(TASKS)}")
    parser.add_argument(
        "--controllers", default=",".join(DEFAULT_CONTROLLERS),
        help="comma-separated: nominal, oracle, ilqgld, sb3:PATH, or a registered one",
    )  # fmt: skip
    parser.add_argument("--quick", action="store_true", help="reduced grid (a few minutes)")
    parser.add_argument(
        "--workers", type=int, default=None, help="jobs side by side (default: cores)"
    )
    add_backend_arguments(parser)


def from_args(args: argparse.Namespace) -> RobustnessConfig:
    """The config of the parsed arguments."""
    out = Path(getattr(args, "out", None) or "runs/robustness")
    text = str(args.controllers)
    controllers = tuple(c.strip() for c in text.split(","))
    if text.strip() and not all(controllers):
        raise ValueError(f"--controllers has an empty entry: {text!r} (names separated by commas)")
    controllers = tuple(c for c in controllers if c)
    # the config validates the controllers before their folders are compared with --out
    config = RobustnessConfig(
        task=args.task, controllers=controllers, quick=bool(args.quick), seed=args.seed,
        workers=args.workers, backend=args.backend, ray_address=args.ray_address,
        partial=out.with_name(out.name + ".partial"),
    )  # fmt: skip
    sb3 = [c.partition(":")[2] for c in controllers if c.startswith("sb3:")]
    check_inputs_apart(str(out), {"--controllers sb3:": sb3})
    check_cluster(config.backend, config.ray_address)
    return config


# ---- jobs ---------------------------------------------------------------------------------


def _spec_json(spec: dict[str, Any]) -> str:
    """The resolved spec on the nominal model (equal plants, equal text: one job)."""
    return json.dumps(Plant.from_spec({"base": "nominal", **spec}).spec(), sort_keys=True)


def plan_jobs(
    config: RobustnessConfig,
) -> tuple[dict[str, RobustnessJob], list[tuple[str, ScoredPlant, str]]]:
    """The unique jobs by key, and per (controller, scored plant) the key of its job."""
    jobs: dict[str, RobustnessJob] = {}
    rows: list[tuple[str, ScoredPlant, str]] = []
    for name, ctrl in zip(config.controllers, config.controller_objects(), strict=True):
        for sp in config.grid(ctrl):
            eps = tuple((episode_seed(config.seed, r), e) for r, e in sp.episodes)
            job = RobustnessJob(ctrl, config.task, _spec_json(sp.spec), eps, config.seed)
            jobs.setdefault(job.key, job)
            rows.append((name, sp, job.key))
    return jobs, rows


def _load_partial(partial: Path, config: RobustnessConfig) -> dict[str, dict[str, Any]]:
    """Finished jobs of an earlier run with the same config (else a fresh partial folder)."""
    meta = partial / "config.json"
    if partial.exists():
        same = meta.exists() and _read(meta) == json.loads(json.dumps(config.to_dict()))
        if not same:
            print(f"robustness: {str(partial)!r} holds another run's jobs; starting afresh")
            shutil.rmtree(partial) if partial.is_dir() else partial.unlink()
    (partial / "jobs").mkdir(parents=True, exist_ok=True)
    write_json(meta, config.to_dict())
    done = {}
    for f in (partial / "jobs").glob("*.json"):
        rec = _read(f)
        if rec is None or "episodes" not in rec:
            print(f"robustness: {f.name} is unreadable; that job is redone")
            continue
        done[f.stem] = rec
    return done


def _read(path: Path) -> Any:
    try:
        return read_json(path)
    except (OSError, ValueError):
        return None


def _records(
    config: RobustnessConfig, rows: list[tuple[str, ScoredPlant, str]], results: dict[str, Any]
) -> list[dict[str, Any]]:
    n_phases = len(TASKS[config.task].phases)
    runs = []
    for name, sp, key in rows:
        res = results[key]
        for ep in res["episodes"]:
            d = ep["grasp_distances_m"]
            ok = bool(ep["grasped"]) and len(d) == n_phases
            runs.append(
                {
                    "controller": name, "criterion": sp.criterion, "parameter": sp.parameter,
                    "level": sp.level, "plant_spec": res["plant_spec"], "seed": ep["seed"],
                    "episode": ep["episode"], "grasp_distances_m": d, "success": ok,
                    "success_5mm": ok and max(d) <= STRICT_M, "J": ep["J"],
                    "env_steps": ep["env_steps"], "train_env_steps": res["train_env_steps"],
                    "controller_info": res.get("info", {}),
                }
            )  # fmt: skip
    return runs


def _scores_json(scores: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for ctrl, crits in scores.items():
        out[ctrl] = {}
        for c, s in crits.items():
            out[ctrl][c] = asdict(s) if isinstance(s, CriterionScore) else s
    return out


def run(config: RobustnessConfig, out: Path) -> dict[str, Any]:
    """Run every job (resuming from ``config.partial``), then write the report into ``out``."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    out = Path(out)
    jobs, rows = plan_jobs(config)
    done: dict[str, dict[str, Any]] = {}
    partial = config.partial
    if partial is not None:
        done = _load_partial(Path(partial), config)
    pending = [k for k in jobs if k not in done]
    bar = tqdm(
        total=len(jobs), initial=len(jobs) - len(pending), desc=f"robustness {config.task}",
        unit=" job", disable=not config.progress,
    )  # fmt: skip
    failed: list[JobOutcome] = []

    def finished(i: int, o: JobOutcome) -> None:
        key = pending[i]
        if o.ok:
            done[key] = o.result
            if partial is not None:
                write_json(Path(partial) / "jobs" / f"{key}.json", o.result)
        else:
            failed.append(o)
        bar.update(1)

    workers = None if config.workers is None else min(config.workers, max(1, len(pending)))
    try:  # closed before the CLI's one line on an interrupt, not when the process ends
        run_jobs(
            run_job, [jobs[k] for k in pending], config.backend, workers, config.ray_address,
            finished,
        )  # fmt: skip
    finally:
        bar.close()
    raise_os_error(failed)  # e.g. a full disk in a worker: one line from the CLI
    if failed:
        msg = "\n".join(f"{o.job.controller.name} on {o.job.spec}:\n{o.error}" for o in failed)
        raise RuntimeError(f"{len(failed)} robustness jobs failed:\n{msg}")
    runs = _records(config, rows, done)
    scores = score_records(runs, REPEATED)
    strict = score_records(runs, REPEATED, success_key="success_5mm")
    result = {
        "config": config.to_dict(),
        "eps_T_m": GRASP_TOLERANCE,
        "strict_m": STRICT_M,
        "runs": runs,
        "scores": _scores_json(scores),
        "scores_5mm": _scores_json(strict),
        "jobs": len(jobs),
        "job_wall_time_s": float(sum(r["wall_time_s"] for r in done.values())),
        "wall_time_s": time.perf_counter() - t0,
    }
    write_json(out / "results.json", result)
    (out / "report.md").write_text(report(result))
    _figures(result, out)
    if partial is not None:
        shutil.rmtree(partial, ignore_errors=True)
    return result


# ---- report and figures -------------------------------------------------------------------


def _cell(s: dict[str, Any] | None) -> str:
    return "—" if s is None else f"{s['score']:.2f} ({s['runs']})"


def _score_table(scores: dict[str, dict[str, Any]], controllers: list[str]) -> list[str]:
    crits = [c for c in CRITERIA if any(c in scores[k] for k in controllers)]
    lines = [
        "| controller | " + " | ".join(crits) + " | overall |",
        "|---|" + "---|" * (len(crits) + 1),
    ]
    for k in controllers:
        s = scores[k]
        lines.append(
            f"| {k} | "
            + " | ".join(_cell(s.get(c)) for c in crits)
            + f" | **{s['overall']:.3f}** |"
        )
    return lines


def _level(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def report(result: dict[str, Any]) -> str:
    """``report.md``: the score tables (ε_T and 5 mm) and where each controller fails."""
    cfg = result["config"]
    ctrls = list(cfg["controllers"])
    quick = " --quick" if cfg["quick"] else ""
    lines = [
        f"# Robustness: {cfg['task']}",
        "",
        f"`brachiation robustness --task {cfg['task']} --controllers {','.join(ctrls)}"
        f"{quick} --seed {cfg['seed']}` — {result['jobs']} jobs, {len(result['runs'])} scored "
        f"episodes, {result['wall_time_s']:.0f} s wall ({result['job_wall_time_s']:.0f} s in jobs).",
        "",
        "Score per criterion = fraction of successful episodes (sensor and command noise: "
        "fraction of levels at which more than half of the 10 repetitions succeed); overall = "
        "their mean; in brackets the episodes behind each score. Ranges: docs/robustness.md.",
        "",
        f"## Success: every grasp within ε_T = {1e3 * result['eps_T_m']:.0f} mm",
        "",
        *_score_table(result["scores"], ctrls),
        "",
        f"## Success: every grasp within {1e3 * result['strict_m']:.0f} mm",
        "",
        *_score_table(result["scores_5mm"], ctrls),
        "",
        "## Where each controller fails (at ε_T)",
        "",
    ]
    for k in ctrls:
        fails = []
        for c in CRITERIA:
            lv = failing_levels(result["runs"], k, c, c in REPEATED)
            if lv:
                shown = ", ".join(
                    (f"{p} {_level(v)}" if c == "model" else _level(v)) for p, v in lv
                )
                fails.append(f"{c}: {shown}")
        lines.append(f"- **{k}**: " + ("; ".join(fails) if fails else "no failure"))
    return "\n".join(lines) + "\n"


def _label(controller: str) -> str:
    """A controller's name in a figure: ``sb3:PATH`` shortened to the run folder's last two parts."""
    if not controller.startswith("sb3:"):
        return controller
    return "sb3:" + "/".join(Path(controller[4:]).parts[-2:])


def _figures(result: dict[str, Any], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    ctrls = list(result["config"]["controllers"])
    crits = [c for c in CRITERIA if any(c in result["scores"][k] for k in ctrls)]
    fig, ax = plt.subplots(figsize=(9, 3.6))
    w = 0.8 / len(ctrls)
    for i, k in enumerate(ctrls):
        vals = [result["scores"][k].get(c, {"score": np.nan})["score"] for c in crits]
        ax.bar(np.arange(len(crits) + 1) + i * w, vals + [result["scores"][k]["overall"]], w,
               label=_label(k))  # fmt: skip
    ax.set_xticks(np.arange(len(crits) + 1) + 0.4 - w / 2, crits + ["overall"], rotation=20)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("score at ε_T")
    ax.legend(fontsize=8, loc="lower left", framealpha=0.9)
    ax.set_title(f"Robustness scores, {result['config']['task']}")
    fig.tight_layout()
    fig.savefig(out / "scores.png", dpi=120)
    plt.close(fig)

    swept = [r for r in result["runs"] if r["criterion"] in ("model", "delay", "servo response")]
    params = list(dict.fromkeys(r["parameter"] for r in swept))
    if not params:
        return
    cols = 4
    nrow = math.ceil(len(params) / cols)
    fig, axes = plt.subplots(nrow, cols, figsize=(3.2 * cols, 2.4 * nrow), squeeze=False)
    for ax, p in zip(axes.ravel(), params, strict=False):
        for k in ctrls:
            rs = sorted((r for r in swept if r["parameter"] == p and r["controller"] == k),
                        key=lambda r: r["level"])  # fmt: skip
            lv = [r["level"] for r in rs]
            miss = [1e3 * max(r["grasp_distances_m"] or [math.inf]) for r in rs]
            miss = [min(m, 1e3) for m in miss]
            ax.semilogy(lv, miss, "o-", ms=3, label=_label(k))
        ax.axhline(1e3 * result["eps_T_m"], color="k", lw=0.8, ls="--")
        ax.axhline(1e3 * result["strict_m"], color="grey", lw=0.8, ls=":")
        ax.set_title(p, fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(params) :]:
        ax.axis("off")
    axes[0, 0].set_ylabel("worst grasp miss [mm]")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "sweeps.png", dpi=110)
    plt.close(fig)
