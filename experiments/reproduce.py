"""``brachiation reproduce``: the iLQG-LD experiments of the paper's §4, one report.

Each experiment is a ``brachiation learn`` run (:func:`experiments.learn.run_learn`) in its own
sub-folder of ``OUT``, written all-or-nothing (a temporary sibling renamed into place when it
finished), so an interrupted run resumes where it stopped: finished experiment folders are
kept and skipped. Independent experiments are jobs of the one job runner (:mod:`agents.jobs`):
``--workers`` local processes (default: one per core) or a Ray cluster (``--backend ray``);
each is seeded on its own, so the results depend on neither the backend nor the worker count.
``OUT/report.md`` puts each paper number beside ours with the command that produced it.

Experiments (Δm = −0.15 kg unless named):

* ``swing-up``, ``brachiation-1``, ``brachiation-2``: each phase on its own (Figs. 4-5);
* ``multi``: the multi-phase movement — each phase learned at the movement's horizons, the
  movement planned on the learned models with temporal optimisation, iLQG-LD continued on it
  (Fig. 6, J multi vs Σ singles, the stick-figure GIF ``movement.gif``);
* ``dm-0.20`` / ``dm+0.30``: the first brachiation with Δm = −0.20 / +0.30 kg (Fig. 7);
* ``sweep/<phase><Δm>``: Δm from −0.40 to +0.60 kg in 0.05-kg steps on every phase, each
  run stopping as soon as its grasp is within ε_T (recovered) or after the episode cap; the
  widest Δm interval recovered in all phases (``sweep.png``);
* ``beyond/<kind>``: beyond the paper, the first brachiation on a plant of every other kind of
  discrepancy at the paper's scale (:data:`experiments.discrepancies.KINDS`), same recipe.

``--quick`` (a few minutes, a test runs it): a reduced budget — 1 artificial target × 2 noisy
runs, ≤ 2 iLQG-LD episodes, no true-optimum evaluation — on the first brachiation, a
two-point sweep on it and one plant per kind beyond the paper.

Command-module contract of :mod:`experiments.cli`: ``HELP``, :func:`add_arguments`,
:func:`from_args`, :func:`run`.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.brachiation.learning import LearningSettings, quick_settings
from agents.jobs import JobOutcome, check_backend, raise_os_error, run_jobs
from brachiation_env.constants import DEFAULT_MASS_CHANGE
from brachiation_env.hybrid import GRASP_TOLERANCE

from .learn import LearnConfig, run_learn
from .options import add_backend_arguments, check_cluster, check_workers
from .records import read_json, write_json

__all__ = [
    "HELP",
    "Experiment",
    "ReproduceConfig",
    "SWEEP_MASS_CHANGES",
    "add_arguments",
    "from_args",
    "run",
    "report",
    "sweep_summary",
]

HELP = "every iLQG-LD experiment of the paper's §4 with a report (paper vs ours)"

#: Δm of the range sweep [kg]: −0.40 … +0.60 in 0.05-kg steps.
SWEEP_MASS_CHANGES: tuple[float, ...] = tuple(round(-0.40 + 0.05 * i, 2) for i in range(21))
SWEEP_TASKS = ("swing-up", "brachiation-1", "brachiation-2")
#: ε_T [m]: a grasp within it recovers a run (the env's grasp tolerance, the loop's ``eps_T``).
EPS_T = GRASP_TOLERANCE
#: The error goal after learning [m] (the recipe loop's ``goal``).
GOAL_M = LearningSettings().loop.goal


@dataclass(frozen=True)
class Experiment:
    """One ``learn`` run of the report: its folder name, task, Δm and budget."""

    name: str
    task: str
    mass_change: float | None
    budget: str = "full"  # "full" | "sweep" | "quick" | "quick-sweep"
    plant: str | None = None  # a plant spec as JSON (beyond the paper), else Δm's plant


def _main_experiments() -> tuple[Experiment, ...]:
    dm = DEFAULT_MASS_CHANGE
    return (
        Experiment("multi", "multi", dm),
        Experiment("swing-up", "swing-up", dm),
        Experiment("brachiation-1", "brachiation-1", dm),
        Experiment("brachiation-2", "brachiation-2", dm),
        Experiment("dm-0.20", "brachiation-1", -0.20),
        Experiment("dm+0.30", "brachiation-1", 0.30),
    )


def _beyond(budget: str) -> tuple[Experiment, ...]:
    """The first brachiation on each kind of discrepancy at the paper's scale."""
    import json

    from .discrepancies import KINDS

    return tuple(
        Experiment(f"beyond/{kind.replace(' ', '-')}", "brachiation-1", None, budget,
                   json.dumps(specs[1], sort_keys=True))
        for kind, specs in KINDS.items()
    )  # fmt: skip


def _sweep(tasks: tuple[str, ...], dms: tuple[float, ...], budget: str) -> tuple[Experiment, ...]:
    return tuple(Experiment(f"sweep/{t}{dm:+.2f}", t, dm, budget) for t in tasks for dm in dms)


@dataclass(frozen=True)
class ReproduceConfig:
    """A ``brachiation reproduce`` run.

    Attributes:
        quick: The reduced version (module docstring).
        seed: Seed of every experiment.
        workers: Processes running experiments side by side (``None``: one per core).
        progress: Show a progress bar.
        partial: Where finished experiments survive an interruption (default: the output).
        backend: Job runner backend (:mod:`agents.jobs`): ``"local"`` or ``"ray"``.
        ray_address: Ray cluster to join (``None``: a local Ray instance).
        fresh: Discard a partial folder of another run instead of refusing it (``--overwrite``).
    """

    quick: bool = False
    seed: int = 0
    workers: int | None = None
    progress: bool = True
    partial: Path | None = None
    backend: str = "local"
    ray_address: str | None = None
    fresh: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {self.seed!r}")
        check_backend(self.backend, self.ray_address)
        check_workers(self.workers, self.backend)

    def identity(self) -> dict[str, Any]:
        """What a resumed partial folder must match: seed, quick/full, package version."""
        from importlib.metadata import PackageNotFoundError, version

        try:
            v = version("brachiation-ilqgld")
        except PackageNotFoundError:  # a source tree without an install
            v = "unknown"
        return {"seed": self.seed, "quick": self.quick, "version": v}

    def check_partial(self) -> None:
        """Refuse a partial folder left by another run (seed, quick, version) unless ``fresh``.

        Raises:
            ValueError: The partial folder is a file, or holds another run's experiments.
        """
        p = self.partial
        if p is None or not (p.exists() or p.is_symlink()):
            return
        if not p.is_dir():
            raise ValueError(f"{str(p)!r} (the resume folder of --out) exists and is not a folder")
        if self.fresh:
            return
        meta = p / "reproduce.json"
        try:
            old = read_json(meta)
        except (OSError, ValueError):
            old = None
        if old != self.identity():
            have = "no record of its run" if old is None else f"{old}"
            raise ValueError(
                f"{str(p)!r} holds experiments of another run ({have}; this run: "
                f"{self.identity()}); pass --overwrite to start afresh"
            )

    @property
    def experiments(self) -> tuple[Experiment, ...]:
        """The experiments run, longest first (so the workers stay busy)."""
        if self.quick:
            return (
                (Experiment("brachiation-1", "brachiation-1", DEFAULT_MASS_CHANGE, "quick"),)
                + _sweep(("brachiation-1",), (-0.40, 0.60), "quick-sweep")
                + _beyond("quick")
            )
        return (
            _main_experiments() + _beyond("full") + _sweep(SWEEP_TASKS, SWEEP_MASS_CHANGES, "sweep")
        )

    def learn_config(self, exp: Experiment) -> LearnConfig:
        """The ``learn`` run of an experiment."""
        s = LearningSettings()
        if exp.budget in ("quick", "quick-sweep"):
            s = quick_settings(s)
        if exp.budget in ("sweep", "quick-sweep"):
            # recovered = within ε_T: stop at the first such episode
            s = dataclasses.replace(
                s, loop=dataclasses.replace(s.loop, goal=s.loop.eps_T), min_episodes_by_kind=()
            )
        import json

        return LearnConfig(
            task=exp.task, mass_change=exp.mass_change, seed=self.seed, settings=s,
            evaluate=exp.budget == "full", progress=False, figures=exp.budget != "sweep",
            plant="true" if exp.plant is None else json.loads(exp.plant),
        )  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``brachiation reproduce``."""
    parser.add_argument("--quick", action="store_true", help="reduced version (≤ 2 minutes)")
    parser.add_argument(
        "--workers", type=int, default=None, help="experiments run side by side (default: cores)"
    )
    add_backend_arguments(parser)


def from_args(args: argparse.Namespace) -> ReproduceConfig:
    """The config of the parsed arguments."""
    out = Path(getattr(args, "out", None) or "runs/reproduce")
    workers = getattr(args, "workers", None)
    config = ReproduceConfig(
        quick=bool(args.quick), seed=args.seed, workers=workers,
        partial=out.with_name(out.name + ".partial"), backend=args.backend,
        ray_address=args.ray_address, fresh=bool(getattr(args, "overwrite", False)),
    )  # fmt: skip
    config.check_partial()
    check_cluster(config.backend, config.ray_address)
    return config


def _run_one(job: tuple[ReproduceConfig, Experiment, Path]) -> str:
    """Worker: one experiment into ``partial/<name>`` via a temporary sibling."""
    cfg, exp, partial = job
    done = partial / exp.name
    tmp = done.with_name(f".{done.name}.tmp-{os.getpid()}")
    tmp.parent.mkdir(parents=True, exist_ok=True)
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            run_learn(cfg.learn_config(exp), tmp)
        os.replace(tmp, done)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return exp.name


def _run_all(cfg: ReproduceConfig, jobs: list[Experiment], partial: Path) -> None:
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc="reproduce", unit=" experiment", disable=not cfg.progress)

    def done(_i: int, _outcome: JobOutcome) -> None:
        bar.update(1)

    try:  # closed before the CLI's one line on an interrupt, not when the process ends
        outcomes = run_jobs(
            _run_one, [(cfg, e, partial) for e in jobs], cfg.backend,
            None if cfg.workers is None else min(cfg.workers, max(1, len(jobs))),
            cfg.ray_address, done,
        )  # fmt: skip
    finally:
        bar.close()
    failed = [o for o in outcomes if not o.ok]
    raise_os_error(failed)  # e.g. a full disk: one line from the CLI
    if failed:
        msg = "\n".join(f"{o.job[1].name}:\n{o.error}" for o in failed)
        raise RuntimeError(f"{len(failed)} of {len(outcomes)} experiments failed:\n{msg}")


def run(config: ReproduceConfig, out: Path) -> dict[str, Any]:
    """Run every experiment into ``out/<name>/`` and write ``out/report.md``.

    Each experiment is written into ``<partial>/.<name>.tmp-<pid>`` and renamed to
    ``<partial>/<name>`` when it finished (``partial`` defaults to ``out`` itself), then copied
    into ``out``; a later run with the same ``partial`` folder (the CLI uses
    ``<--out>.partial``, which survives the CLI's all-or-nothing ``--out``) reuses every
    finished experiment instead of re-running it. The partial folder is removed once the
    report is written.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    partial = out if config.partial is None else Path(config.partial)
    config.check_partial()
    if config.fresh and partial != out and partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True, exist_ok=True)
    if partial != out:
        write_json(partial / "reproduce.json", config.identity())
    exps = config.experiments
    pending = [e for e in exps if not _finished(partial / e.name)]
    for e in exps:
        if e not in pending or not (partial / e.name).exists():
            continue
        print(f"reproduce: {e.name} in {str(partial)!r} is incomplete or corrupt; redoing it")
        shutil.rmtree(partial / e.name)
    _run_all(config, pending, partial)
    results: dict[str, dict[str, Any]] = {}
    for e in exps:
        if partial != out:
            shutil.copytree(partial / e.name, out / e.name, dirs_exist_ok=True)
        results[e.name] = read_json(out / e.name / "results.json")
    sweep = sweep_summary(config, results)
    if sweep["rows"]:
        _sweep_figure(sweep, out / "sweep.png")
    if (out / "multi" / "movement.gif").exists():
        shutil.copy2(out / "multi" / "movement.gif", out / "movement.gif")
    (out / "report.md").write_text(report(config, results, sweep))
    if partial != out:
        shutil.rmtree(partial, ignore_errors=True)
    return results


def _finished(folder: Path) -> bool:
    """An experiment folder whose ``results.json`` reads back as a record."""
    try:
        return isinstance(read_json(folder / "results.json"), dict)
    except (OSError, ValueError):
        return False


# ---- the range sweep --------------------------------------------------------------------


def _first_success(r: dict[str, Any], eps: float = EPS_T) -> int | None:
    """1-based index of the first iLQG-LD episode within ε_T (``None``: never)."""
    n = 0
    for e in r["episodes"]:
        if e["kind"] != "ilqg-ld" or e.get("noisy"):
            continue
        n += 1
        d = next(iter(e["final_distance_m"].values()))
        if d is not None and d <= eps:
            return n
    return None


def sweep_summary(config: ReproduceConfig, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The range sweep's table and its widest interval.

    Per sweep run: recovered (a grasp within ε_T), episodes needed, final error; and the
    widest interval of Δm around 0 recovered in every phase.
    """
    rows = []
    for e in config.experiments:
        if not e.name.startswith("sweep/"):
            continue
        r = results[e.name]
        first = _first_success(r)
        ph = r["phases"][0]
        rows.append(
            {
                "task": e.task, "mass_change": e.mass_change, "recovered": first is not None,
                "episodes_needed": first, "ilqgld_episodes": ph["ilqgld_episodes"],
                "final_distance_m": r["final_distance_m"], "env_steps": r["env_steps"],
            }
        )  # fmt: skip
    tasks = sorted({r["task"] for r in rows})
    dms = sorted({r["mass_change"] for r in rows})
    ok = {dm: all(r["recovered"] for r in rows if r["mass_change"] == dm) for dm in dms}
    lo = hi = None
    if dms:
        centre = min(dms, key=abs)
        if ok[centre]:
            i = j = dms.index(centre)
            while i > 0 and ok[dms[i - 1]]:
                i -= 1
            while j < len(dms) - 1 and ok[dms[j + 1]]:
                j += 1
            lo, hi = dms[i], dms[j]
    return {"rows": rows, "tasks": tasks, "mass_changes": dms, "widest": (lo, hi)}


def _sweep_figure(sweep: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.8))
    for k, task in enumerate(sweep["tasks"]):
        rs = sorted((r for r in sweep["rows"] if r["task"] == task), key=lambda r: r["mass_change"])
        dm = np.array([r["mass_change"] for r in rs])
        d = np.array(
            [np.inf if r["final_distance_m"] is None else r["final_distance_m"] for r in rs]
        )
        rec = np.array([r["recovered"] for r in rs])
        c = f"C{k}"
        ax.semilogy(dm, np.minimum(d, 1.0) * 1e3, "-", color=c, lw=0.8, label=task)
        ax.semilogy(dm[rec], np.minimum(d[rec], 1.0) * 1e3, "o", color=c)
        ax.semilogy(dm[~rec], np.minimum(d[~rec], 1.0) * 1e3, "x", color=c, ms=8)
    ax.axhline(EPS_T * 1e3, color="grey", ls="--", lw=0.8, label="ε_T")
    lo, hi = sweep["widest"]
    if lo is not None:
        ax.axvspan(
            lo, hi, color="green", alpha=0.08, label=f"recovered in all: [{lo:+.2f}, {hi:+.2f}] kg"
        )
    ax.set(xlabel="Δm on link 1 [kg]", ylabel="final grasp error [mm] (o recovered, x not)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ---- the report -------------------------------------------------------------------------


def _mm(v: Any) -> str:
    return "—" if v is None else f"{1e3 * float(v):.2f} mm"


def _beyond_section(
    config: ReproduceConfig, results: dict[str, dict[str, Any]], learn_cmd: Any
) -> str:
    """The report's "Beyond the paper" table (empty when none of its experiments ran)."""
    body = ""
    beyond = [e for e in config.experiments if e.name.startswith("beyond/") and e.name in results]
    if beyond:
        body += (
            "\n## Beyond the paper: other discrepancies (first brachiation, the paper's scale)\n\n"
            "The same recipe on a plant of each kind (nominal model + that discrepancy; the noise "
            "kinds on the paper's true plant). Oracle: the plan on the plant's own model "
            "(planned miss). Goal: iLQG-LD ≤ 2 mm where the oracle is within 2 mm, else ≤ 1.5 × "
            "the oracle + 1 mm; ≤ 5 episodes to ε_T.\n\n"
            "| kind | plant spec | nominal plan [mm] | oracle [mm] | iLQG-LD [mm] | episodes "
            "(first within ε_T / 2 mm) | env steps | nMSE joint / servo rows | command |\n"
            "|---|---|---|---|---|---|---|---|---|\n"
        )
        for e in beyond:
            r = results[e.name]
            ph = r["phases"][0]
            servo = r.get("final_nmse_servo_rows", {}).get("1")
            joint = r.get("final_nmse", {}).get("1")
            nm = (
                "—"
                if joint is None
                else f"{joint:.1e} / {'—' if servo is None else f'{servo:.1e}'}"
            )
            body += (
                f"| {e.name[7:]} | `{e.plant}` | {_mm(ph.get('nominal_plan_distance_m'))} | "
                f"{_mm(ph.get('true_optimum_distance_m'))} | {_mm(r['final_distance_m'])} | "
                f"{ph['ilqgld_episodes']} ({_first_success(r) or '—'} / "
                f"{_first_success(r, GOAL_M) or '—'}) | "
                f"{r['env_steps']} | {nm} | {learn_cmd(e.name)} |\n"
            )
    return body


def report(
    config: ReproduceConfig, results: dict[str, dict[str, Any]], sweep: dict[str, Any] | None = None
) -> str:
    """The markdown report: paper number, ours, the command."""
    sweep = sweep or sweep_summary(config, results)
    q = " --quick" if config.quick else ""
    cmd = f"`brachiation reproduce --seed {config.seed}{q}`"
    by_name = {e.name: e for e in config.experiments}
    not_run = f"not run{' (--quick)' if config.quick else ''}"

    def learn_cmd(name: str) -> str:
        e = by_name.get(name) or next(x for x in _main_experiments() if x.name == name)
        if e.plant is not None:
            return f"`brachiation learn --task {e.task} --plant '{e.plant}' --seed {config.seed}`"
        return f"`brachiation learn --task {e.task} --mass-change {e.mass_change:g} --seed {config.seed}`"

    rows = [
        "| quantity | paper | goal | ours | experiment / command |",
        "|---|---|---|---|---|",
    ]
    spec = [
        ("swing-up", "swing-up error after learning (Δm −0.15)", "0.033 m", "≤ 0.005 m"),
        ("brachiation-1", "brachiation error after learning, first (Δm −0.15)", "0.004 m", "≤ 0.002 m"),
        ("brachiation-2", "brachiation error after learning, second (Δm −0.15)", "0.004 m", "≤ 0.002 m"),
        ("dm-0.20", "first brachiation, Δm −0.20: error", "< ε_T", "≤ 0.002 m"),
        ("dm+0.30", "first brachiation, Δm +0.30: error", "< ε_T", "≤ 0.002 m"),
    ]  # fmt: skip
    for name, what, paper, goal in spec:
        r = results.get(name)
        if r is None:
            rows.append(f"| {what} | {paper} | {goal} | {not_run} | {learn_cmd(name)} |")
            continue
        ph = r["phases"][0]
        rows.append(
            f"| {what} | {paper} | {goal} | {_mm(r['final_distance_m'])} (nominal plan on the "
            f"true plant {_mm(ph.get('nominal_plan_distance_m'))}; {ph['ilqgld_episodes']} "
            f"iLQG-LD episodes, {r['env_steps']} env steps) | {name}/ — {learn_cmd(name)} |"
        )
    for name in ("swing-up", "brachiation-1", "brachiation-2"):
        r = results.get(name)
        nm = None if r is None else next(iter(r["final_nmse"].values()), None)
        rows.append(
            f"| final nMSE on the true optimum, {name} | ~1e-4 | ≤ 1e-4 | "
            f"{not_run if r is None else ('—' if nm is None else f'{nm:.1e}')} | {name}/ |"
        )
    eps = [
        f"{n}: {results[n]['phases'][0]['ilqgld_episodes']} (first within ε_T: "
        f"{_first_success(results[n])}, within 2 mm: {_first_success(results[n], GOAL_M)})"
        for n in ("brachiation-1", "dm-0.20", "dm+0.30")
        if n in results
    ]
    rows.append(
        f"| iLQG-LD episodes, Δm −0.15 / −0.20 / +0.30 | < 10 | ≤ 5 | {'; '.join(eps) or '—'} | |"
    )
    lo, hi = sweep["widest"]
    if sweep["rows"]:
        n_rec = sum(r["recovered"] for r in sweep["rows"])
        widest = "none" if lo is None else f"[{lo:+.2f}, {hi:+.2f}] kg"
        ours = f"{widest} ({n_rec}/{len(sweep['rows'])} runs recovered; sweep.png, table below)"
    else:
        ours = not_run
    rows.append(
        f"| widest Δm range recovered, all phases (sweep −0.40…+0.60) | [−0.20, +0.30] kg | "
        f"[−0.30, +0.45] kg | {ours} | sweep/ |"
    )
    m = results.get("multi", {}).get("movement")
    if m:
        grasps = ", ".join(_mm(d) for d in m["grasp_distances_m"])
        rows.append(
            f"| Fig. 6: multi-phase movement on the learned models, grasp errors on the true "
            f"plant | < ε_T | ≤ 0.002 m | {grasps} ({m['episodes']} multi-phase episodes, "
            f"{m['env_steps']} env steps; durations "
            f"{' / '.join(f'{d:.2f}' for d in m['durations_s'])} s) | multi/ — {learn_cmd('multi')} |"
        )
        lone = [results.get(n) for n in ("swing-up", "brachiation-1", "brachiation-2")]
        if all(r is not None for r in lone):
            j_s = sum(r["phases"][0]["cost_J"] for r in lone)  # type: ignore[index]
            j_e = sum(r["phases"][0]["executed_cost_J"] for r in lone)  # type: ignore[index]
            ours = (
                f"{m['J_multi']:.2f} vs {j_s:.2f} (ratio {m['J_multi'] / j_s:.2f}); executed on "
                f"the true plant {m['J_multi_env']:.2f} vs {j_e:.2f} ({m['J_multi_env'] / j_e:.2f})"
            )
        else:
            ours = f"{m['J_multi']:.2f} vs {not_run}"
        rows.append(
            "| Fig. 6: J multi (learned models, temporal opt.) vs Σ J of the phases learned and "
            f"planned on their own (fixed horizons) | 39.17 vs 58.23 (0.67) | | {ours} | "
            "multi/, swing-up/, brachiation-1/, brachiation-2/ |"
        )
        rows.append(
            "| stick-figure GIF of the learned multi-phase movement | — | | movement.gif | multi/ |"
        )
    else:
        rows.append(
            f"| Fig. 6: J multi vs Σ singles on the learned models | 39.17 vs 58.23 | | {not_run} | {learn_cmd('multi')} |"
        )
        rows.append(f"| stick-figure GIF of the learned multi-phase movement | — | | {not_run} | |")
    steps = [
        f"{n}: {results[n]['env_steps']}" for n in ("swing-up", "brachiation-1", "brachiation-2", "multi")
        if n in results
    ]  # fmt: skip
    rows.append(f"| true-plant env steps, per phase | — | report | {'; '.join(steps) or '—'} | |")
    head = (
        "# iLQG-LD reproduction report\n\n"
        f"Produced by {cmd}. Each row's run folder holds results.json, trajectory.npz, the LWPR\n"
        "models, the saved agent, learning.png (Fig. 4: error and nMSE per episode) and\n"
        "phase<j>.png (Figs. 5/7: the nominal plan on the true plant, the intermediate and final\n"
        "iLQG-LD episodes); multi/ also movement.png (Fig. 6) and movement.gif.\n\n"
    )
    body = head + "\n".join(rows) + "\n"
    body += _beyond_section(config, results, learn_cmd)
    if sweep["rows"]:
        body += "\n## Range sweep (recovered: a grasp within ε_T = 40 mm)\n\n"
        body += "| Δm [kg] | " + " | ".join(sweep["tasks"]) + " |\n"
        body += "|---|" + "---|" * len(sweep["tasks"]) + "\n"
        for dm in sweep["mass_changes"]:
            cells = []
            for t in sweep["tasks"]:
                r = next(
                    (x for x in sweep["rows"] if x["task"] == t and x["mass_change"] == dm), None
                )
                if r is None:
                    cells.append("—")
                elif r["recovered"]:
                    cells.append(f"✓ ep {r['episodes_needed']}, {_mm(r['final_distance_m'])}")
                else:
                    cells.append(f"✗ {_mm(r['final_distance_m'])}")
            body += f"| {dm:+.2f} | " + " | ".join(cells) + " |\n"
    return body
