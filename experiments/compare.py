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
falling or rising (:func:`experiments.compare_report.budget_table`). The rows:
:mod:`experiments.compare_rows`; the tables and the figure: :mod:`experiments.compare_report`.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.artifacts import probe, read_json_file, shown

from .compare_report import budget_table, efficiency_table, markdown_table, plot_curves
from .compare_rows import (
    EPS_T,
    GOAL_M,
    _learn_episodes,
    baseline_rows,
    efficiency,
    learn_row,
    missing_row,
    plan_row,
    sample_efficiency,
)
from .options import check_inputs_apart, check_seed
from .records import write_json

__all__ = ["HELP", "CompareConfig", "add_arguments", "from_args", "run", "collect_rows"]

HELP = "table and plots of the RL baselines beside nominal-model iLQR and iLQG-LD"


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


def _files_named(folder: Path, name: str) -> list[Path]:
    """Every file called ``name`` below ``folder``, sorted.

    ``os.walk`` skips folders it cannot list or that vanish while it walks (``rglob`` raised
    ``FileNotFoundError`` for one removed mid-walk, e.g. another run's temporary folder under
    ``--runs /``).
    """
    found = [Path(root) / name for root, _, files in os.walk(folder) if name in files]
    return sorted(found)


def _records(folders: tuple[str, ...] | list[Path], kind: str | None = None) -> list[dict]:
    """Every ``results.json`` below the folders (``kind``: only records of that kind).

    Raises:
        ValueError: A malformed ``results.json`` (naming it).
    """
    out = []
    for d in folders:
        for path in _files_named(Path(d), "results.json"):
            if not path.is_file():
                continue  # removed since the walk listed it (a folder others write into)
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
    for path in _files_named(folder, "state.json"):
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
