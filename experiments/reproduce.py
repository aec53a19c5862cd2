"""``brachiation reproduce``: the iLQG-LD experiments of the paper's §4, one after another.

Each experiment is a ``brachiation learn`` run (:func:`experiments.learn.run_learn`) in its own
sub-folder of ``OUT``, written all-or-nothing (a temporary sibling renamed into place when it
finished), so an interrupted run resumes where it stopped: finished experiment folders are
kept and skipped. ``OUT/report.md`` puts each paper number beside ours with the command that
produced it.

Experiments (``--quick``: a reduced budget — 1 artificial target × 2 noisy runs, ≤ 2 iLQG-LD
episodes, no true-optimum evaluation — on the first brachiation only):

* ``brachiation-1``: the first brachiation with Δm = −0.15 kg (Figs. 4–5);
* ``swing-up``: the swing-up with Δm = −0.15 kg (Figs. 4–5);
* ``dm-0.20`` / ``dm+0.30``: the first brachiation with Δm = −0.20 / +0.30 kg (Fig. 7).

Not implemented (reported as such in the report): Fig. 6 (multi-phase on the learned models,
J multi vs Σ singles), the Δm range sweep and the stick-figure GIF.

Command-module contract of :mod:`experiments.cli`: ``HELP``, :func:`add_arguments`,
:func:`from_args`, :func:`run`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.brachiation.learning import LearningSettings

from .learn import LearnConfig, run_learn
from .records import read_json

__all__ = ["HELP", "ReproduceConfig", "EXPERIMENTS", "add_arguments", "from_args", "run"]

HELP = "every iLQG-LD experiment of the paper's §4 with a report (paper vs ours)"

#: name → (task, Δm [kg]); the order they run in.
EXPERIMENTS: dict[str, tuple[str, float]] = {
    "brachiation-1": ("brachiation-1", -0.15),
    "swing-up": ("swing-up", -0.15),
    "dm-0.20": ("brachiation-1", -0.20),
    "dm+0.30": ("brachiation-1", 0.30),
}
QUICK = ("brachiation-1",)


@dataclass(frozen=True)
class ReproduceConfig:
    """A ``brachiation reproduce`` run."""

    quick: bool = False
    seed: int = 0
    progress: bool = True
    partial: Path | None = None  # where finished experiments survive an interruption

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {self.seed!r}")

    @property
    def experiments(self) -> tuple[str, ...]:
        """Names of the experiments run."""
        return QUICK if self.quick else tuple(EXPERIMENTS)

    def learn_config(self, name: str) -> LearnConfig:
        """The ``learn`` run of experiment ``name``."""
        task, dm = EXPERIMENTS[name]
        s = LearningSettings()
        if self.quick:
            s = dataclasses.replace(
                s, loop=dataclasses.replace(s.loop, n_pretrain=1, n_noisy=2, max_episodes=2),
                pretrain_passes=3, episode_passes=2,
            )  # fmt: skip
        return LearnConfig(
            task=task, mass_change=dm, seed=self.seed, settings=s, evaluate=not self.quick,
            progress=self.progress,
        )  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``brachiation reproduce``."""
    parser.add_argument("--quick", action="store_true", help="reduced version (≤ 2 minutes)")


def from_args(args: argparse.Namespace) -> ReproduceConfig:
    """The config of the parsed arguments."""
    out = Path(getattr(args, "out", None) or "runs/reproduce")
    return ReproduceConfig(
        quick=bool(args.quick), seed=args.seed, partial=out.with_name(out.name + ".partial")
    )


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
    partial.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, Any]] = {}
    for name in config.experiments:
        done = partial / name
        if not (done / "results.json").exists():
            tmp = partial / f".{name}.tmp-{os.getpid()}"
            if tmp.exists():
                shutil.rmtree(tmp)
            try:
                run_learn(config.learn_config(name), tmp)
                os.replace(tmp, done)
            finally:
                if tmp.exists():
                    shutil.rmtree(tmp)
        if partial != out:
            shutil.copytree(done, out / name, dirs_exist_ok=True)
        results[name] = read_json(out / name / "results.json")
    (out / "report.md").write_text(report(config, results))
    if partial != out:
        shutil.rmtree(partial, ignore_errors=True)
    return results


def _mm(v: Any) -> str:
    return "—" if v is None else f"{1e3 * float(v):.2f} mm"


def report(config: ReproduceConfig, results: dict[str, dict[str, Any]]) -> str:
    """The markdown report: paper number, ours, the command."""
    q = " --quick" if config.quick else ""
    cmd = f"`brachiation reproduce --seed {config.seed}{q}`"
    rows = [
        "| quantity | paper | goal | ours | experiment / command |",
        "|---|---|---|---|---|",
    ]

    def learn_cmd(name: str) -> str:
        task, dm = EXPERIMENTS[name]
        return f"`brachiation learn --task {task} --mass-change {dm:g} --seed {config.seed}`"

    spec = [
        ("brachiation-1", "brachiation error after learning (Δm −0.15)", "0.004 m", "≤ 0.002 m"),
        ("swing-up", "swing-up error after learning (Δm −0.15)", "0.033 m", "≤ 0.005 m"),
        ("dm-0.20", "first brachiation, Δm −0.20: error", "< ε_T", "≤ 0.002 m"),
        ("dm+0.30", "first brachiation, Δm +0.30: error", "< ε_T", "≤ 0.002 m"),
    ]
    for name, what, paper, goal in spec:
        r = results.get(name)
        if r is None:
            rows.append(
                f"| {what} | {paper} | {goal} | not run{' (--quick)' if config.quick else ''} | {learn_cmd(name)} |"
            )
            continue
        ph = r["phases"][0]
        nm = next(iter(r["final_nmse"].values()), None)
        eps = ph["ilqgld_episodes"]
        rows.append(
            f"| {what} | {paper} | {goal} | {_mm(r['final_distance_m'])} "
            f"({eps} iLQG-LD episodes, {r['env_steps']} env steps"
            + (f", nMSE {nm:.1e}" if nm is not None else "")
            + f") | {name}/ — {learn_cmd(name)} |"
        )
    for name in ("brachiation-1", "swing-up"):
        r = results.get(name)
        nm = None if r is None else next(iter(r["final_nmse"].values()), None)
        rows.append(
            f"| final nMSE on the true optimum, {name} | ~1e-4 | ≤ 1e-4 | "
            f"{'—' if nm is None else f'{nm:.1e}'} | {name}/ |"
        )
    eps = [
        f"{n}: {results[n]['phases'][0]['ilqgld_episodes']}"
        for n in ("brachiation-1", "dm-0.20", "dm+0.30")
        if n in results
    ]
    rows.append(
        f"| iLQG-LD episodes, Δm −0.15 / −0.20 / +0.30 | < 10 | ≤ 5 | {', '.join(eps) or '—'} | |"
    )
    rows.append(
        "| widest Δm range recovered (sweep −0.40…+0.60) | [−0.20, +0.30] kg | [−0.30, +0.45] kg | not implemented | |"
    )
    rows.append(
        "| Fig. 6: J multi vs Σ singles on the learned models | 39.17 vs 58.23 | | not implemented | |"
    )
    rows.append(
        "| stick-figure GIF of the learned multi-phase movement | — | | not implemented | |"
    )
    head = (
        "# iLQG-LD reproduction report\n\n"
        f"Produced by {cmd}. Each row's run folder holds results.json, trajectory.npz, the LWPR\n"
        "models, the saved agent and learning.png (Fig. 4-style error/nMSE per episode).\n\n"
    )
    return head + "\n".join(rows) + "\n"
