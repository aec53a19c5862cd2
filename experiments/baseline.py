"""``brachiation baseline``: train PPO / SAC / TD3 (stable-baselines3) or TQC (sb3-contrib), evaluate, save.

One algorithm × task × seed writes ``OUT/results.json`` (learning curve: env steps and episodes
vs success rate, final gripper distance and J; first training success; wall time; config with
seed, hyperparameters and package versions), the saved agent ``OUT/agent/`` (``model.zip``,
``vecnormalize.pkl``, ``agent.json``), SB3's CSV logs (``monitor/``, ``logs/progress.csv``) and
``curve.csv``. Several algorithms, tasks or seeds make a sweep: one such folder per run under
``OUT/<task>-<algo>-s<seed>/`` and ``OUT/sweep.json``, run in parallel worker processes
(``--workers``; ``--backend ray`` hands them to Ray).

Each run writes a checkpoint every ``--checkpoint-freq`` env steps (default: a tenth of its
budget) into ``OUT.partial/<label>/`` (:mod:`agents.baselines.checkpoint`); the same command
after an interruption resumes every run from its last checkpoint (a checkpoint of other
settings is refused; ``--overwrite`` discards it). ``OUT.partial`` is removed when all runs
finished. With ``--backend ray`` on several machines the folder must be on a shared file system.

Command-module contract: :func:`add_arguments`, :func:`from_args`, :func:`run`.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from agents.baselines.config import BaselineConfig
from agents.baselines.evaluate import ALGO_NAMES, VEC_ENVS
from agents.baselines.hyperparams import check_hyperparams, load_hyperparams
from agents.baselines.tasks import TASK_NAMES
from agents.jobs import BACKENDS, check_backend, run_jobs
from brachiation_env.constants import MODEL_NAMES

from .options import (
    BRACHIATION_TASKS,
    add_backend_arguments,
    check_choice,
    check_cluster,
    check_seed,
    check_workers,
    plant_arg,
    seed_arg,
    split_task,
    warn_deprecated_task,
)
from .records import to_jsonable, write_json

__all__ = ["HELP", "BaselineRun", "add_arguments", "from_args", "run", "run_job"]

HELP = (
    "train PPO / SAC / TD3 (stable-baselines3) or TQC (sb3-contrib) on a task; evaluate, save "
    "(sweeps in parallel)"
)


@dataclass(frozen=True)
class BaselineRun:
    """A ``brachiation baseline`` invocation: one or more training runs and how to run them.

    Attributes:
        runs: The training runs (one per task × algorithm × seed).
        workers: Parallel runs of a sweep (``None``: the CPU count).
        backend: ``"local"`` (spawned processes) or ``"ray"``.
        ray_address: Ray cluster to connect to (``None``: start a local instance).
        partial: Checkpoint folder of the invocation (``OUT.partial``), if it checkpoints.
        fresh: Start afresh (``--overwrite``): the checkpoints in ``partial`` are discarded.
        progress: A sweep's bar over its finished runs (a single run's bar over its env
            steps is its config's ``progress``).
    """

    runs: tuple[BaselineConfig, ...]
    workers: int | None = None
    backend: str = "local"
    ray_address: str | None = None
    partial: str | None = None
    fresh: bool = False
    progress: bool = False

    def __post_init__(self) -> None:
        if not self.runs:
            raise ValueError("a baseline invocation needs at least one run")
        labels = [r.label for r in self.runs]
        if len(set(labels)) != len(labels):
            raise ValueError(f"runs must differ in task, algorithm or seed, got {labels}")
        check_choice("backend", self.backend, BACKENDS)
        check_backend(self.backend, self.ray_address)
        check_workers(self.workers, self.backend)
        for r in self.runs:
            check_seed(r.seed)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``brachiation baseline`` (``--seed``/``--out``/``--overwrite`` from the CLI)."""
    parser.add_argument(
        "--algo", nargs="+", choices=ALGO_NAMES, default=["sac"], help="algorithm(s) (default sac)"
    )
    parser.add_argument(
        "--task",
        nargs="+",
        choices=(*TASK_NAMES, *BRACHIATION_TASKS),
        default=["brachiation-1"],
        help="task(s); brachiation-N: the lone brachiation of phase N",
    )
    parser.add_argument(
        "--phase", type=int, default=None, help="deprecated: use --task brachiation-N"
    )
    parser.add_argument(
        "--timesteps",
        type=int,
        default=None,
        help="training env steps (default: the YAML's n_timesteps)",
    )
    parser.add_argument(
        "--seeds",
        nargs="+",
        type=seed_arg,
        default=None,
        metavar="N",
        help="several seeds (a sweep); replaces --seed",
    )
    parser.add_argument(
        "--plant",
        type=_plant_or_model,
        default="true",
        metavar="SPEC",
        help="env to train on: 'true' (default), 'nominal' (the model, for --from-nominal), a "
        "JSON plant spec file, a run's results.json or inline JSON",
    )
    parser.add_argument(
        "--from-nominal",
        metavar="MODEL",
        default=None,
        help="fine-tune on the true plant an agent trained with --plant nominal (its run folder, "
        "or a sweep folder holding <task>-<algo>-nominal-s<seed>); only true-plant steps count",
    )
    parser.add_argument("--mass-change", type=float, default=None, help="Δm of the true plant [kg]")
    parser.add_argument(
        "--no-helpers",
        action="store_true",
        help="train on the env as is (drop the YAML's env_wrapper and normalize)",
    )
    parser.add_argument(
        "--hyperparams",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="override YAML entries (VALUE is YAML, e.g. n_steps=64 policy_kwargs={net_arch:[8]})",
    )
    parser.add_argument("--eval-freq", type=int, default=None, help="env steps between evaluations")
    parser.add_argument("--n-eval-episodes", type=int, default=1, help="episodes per evaluation")
    parser.add_argument(
        "--vec-env", choices=VEC_ENVS, default="batched",
        help="training VecEnv (batched: one compiled step for all envs, the same numbers as dummy)",
    )  # fmt: skip
    parser.add_argument(
        "--config", default=None,
        help="YAML hyperparameter file (zoo format), or 'tuned' for the shipped tuned one",
    )  # fmt: skip
    parser.add_argument(
        "--workers", type=int, default=None, help="parallel runs of a sweep (default: CPU count)"
    )
    parser.add_argument(
        "--checkpoint-freq", type=int, default=None, metavar="STEPS",
        help="env steps between checkpoints in OUT.partial/ (default: a tenth of the budget; "
        "0: none); the same command resumes an interrupted run",
    )  # fmt: skip
    add_backend_arguments(parser)
    parser.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="progress bar: a single run's env steps, a sweep's finished runs (default: on)",
    )


def _plant_or_model(text: str) -> Any:
    """``--plant``: a model name (``true``/``nominal``) as is, else a resolved plant."""
    return text if text in MODEL_NAMES else plant_arg(text)


def _overrides(items: list[str]) -> dict[str, Any]:
    import yaml

    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--hyperparams entries must be KEY=VALUE, got {item!r}")
        try:
            out[key] = yaml.safe_load(value)  # the safe loader: no tags, no objects
        except yaml.YAMLError as e:
            msg = " ".join(str(e).split())
            raise ValueError(f"--hyperparams {item!r}: VALUE is not plain YAML ({msg})") from None
    return out


def from_args(args: argparse.Namespace) -> BaselineRun:
    """The config of the parsed arguments (``ValueError`` if invalid)."""
    seeds = list(args.seeds) if args.seeds else [args.seed]
    single = len(args.task) * len(args.algo) * len(seeds) == 1  # a sweep's bar counts runs
    overrides = _overrides(args.hyperparams)
    runs = []
    for name in args.task:
        task, phase = split_task(name, args.phase)
        if task != "brachiation" and phase is not None:
            raise ValueError(f"--phase {phase} applies to a brachiation task, not to {name!r}")
        for algo in args.algo:  # the hyperparameters as the run will see them, checked now
            hp = load_hyperparams(algo, task, args.config)
            check_hyperparams(algo, {**hp, **overrides})
        for algo in args.algo:
            for seed in seeds:
                cfg = BaselineConfig(
                    algo=algo,
                    task=task,
                    phase=1 if phase is None else phase,
                    seed=seed,
                    timesteps=args.timesteps,
                    model=args.plant if isinstance(args.plant, str) else "true",
                    plant=None if isinstance(args.plant, str) else args.plant.spec(),
                    mass_change=args.mass_change,
                    helpers=not args.no_helpers,
                    eval_freq=args.eval_freq,
                    n_eval_episodes=args.n_eval_episodes,
                    vec_env=args.vec_env,
                    config_file=args.config,
                    overrides=overrides,
                    progress=args.progress and single,
                )
                if args.from_nominal is not None:
                    src = _nominal_source(Path(args.from_nominal), cfg)
                    cfg = replace(cfg, from_nominal=str(src))
                runs.append(cfg)
    partial, fresh = None, bool(getattr(args, "overwrite", False))
    freq = args.checkpoint_freq
    if freq is not None and (isinstance(freq, bool) or freq < 0):
        raise ValueError(f"--checkpoint-freq must be an int >= 0 (0: no checkpoints), got {freq!r}")
    if getattr(args, "out", None) is not None and freq != 0:
        out = Path(args.out).absolute()
        partial = out.with_name(out.name + ".partial")
        if (partial.exists() or partial.is_symlink()) and not partial.is_dir():
            raise ValueError(f"{str(partial)!r} (the checkpoint folder of --out) is not a folder")
        runs = [
            replace(c, checkpoint_dir=str(partial / c.label), checkpoint_freq=freq) for c in runs
        ]
        if not fresh:
            for c in runs:
                _check_checkpoint(c, overrides)
    run = BaselineRun(
        tuple(runs), args.workers, args.backend, args.ray_address,
        None if partial is None else str(partial), fresh, args.progress and not single,
    )  # fmt: skip
    check_cluster(run.backend, run.ray_address)
    warn_deprecated_task(list(args.task), "baseline")
    return run


def _check_checkpoint(cfg: BaselineConfig, overrides: dict[str, Any]) -> None:
    """Refuse a checkpoint of another run in ``cfg``'s checkpoint folder (before any work).

    Its resume state must be valid JSON here; whether it fits the run is checked when the
    run has built its model (:func:`agents.baselines.resume.apply`).
    """
    from agents.baselines.checkpoint import read_resume, read_state
    from agents.baselines.config import run_identity
    from agents.baselines.records import checkpoint_record

    assert cfg.checkpoint_dir is not None
    state = read_state(Path(cfg.checkpoint_dir))
    if state is None:
        return
    checkpoint_record(state, cfg.checkpoint_dir)  # its callback state is checked here too
    read_resume(Path(cfg.checkpoint_dir))
    hp = {**load_hyperparams(cfg.algo, cfg.task_spec, cfg.config_file), **overrides}
    if state["identity"] != run_identity(cfg, hp):
        raise ValueError(
            f"{cfg.checkpoint_dir!r} holds a checkpoint of another run (other settings); pass "
            "--overwrite to start afresh"
        )


def _nominal_source(path: Path, cfg: BaselineConfig) -> Path:
    """The nominal-model run folder for ``cfg`` inside ``path`` (a run or a sweep folder).

    Checked before any work: a saved SB3 agent (``agent/agent.json`` and ``agent/model.zip``)
    of ``cfg``'s algorithm, trained on the nominal model.
    """
    from agents.artifacts import probe, read_json_file

    def saved(folder: Path) -> bool:
        return (
            probe(folder / "agent" / "agent.json")
            == probe(folder / "agent" / "model.zip")
            == "file"
        )

    nominal = replace(cfg, model="nominal", from_nominal=None)
    source = path if saved(path) else path / nominal.label
    if not saved(source):
        raise ValueError(
            f"--from-nominal {path}: neither a run folder of `brachiation baseline` "
            f"(agent/agent.json and agent/model.zip) nor a sweep folder holding {nominal.label}/"
        )
    meta = read_json_file(source / "agent" / "agent.json", "agent file")
    if meta.get("algo") != cfg.algo or meta.get("model") != "nominal":
        raise ValueError(
            f"--from-nominal {source}: an agent of algo {meta.get('algo')!r} trained on the "
            f"{meta.get('model')!r} plant; fine-tuning {cfg.algo!r} needs one of {cfg.algo!r} "
            "trained with --plant nominal"
        )
    return source


def run_job(cfg: BaselineConfig) -> dict[str, Any]:
    """Train one run in a scratch folder; return its record and files (so any worker can run it).

    Returns:
        ``{"results": <results.json dict>, "files": {relative path: bytes}}``.
    """
    from agents.baselines.train import train

    with tempfile.TemporaryDirectory(prefix="baseline-") as tmp:
        result = train(cfg, tmp)
        files = {
            str(p.relative_to(tmp)): p.read_bytes() for p in Path(tmp).rglob("*") if p.is_file()
        }
    return {"results": result.to_dict(), "files": files}


def _write_job(out: Path, record: dict[str, Any]) -> dict[str, Any]:
    for rel, data in record["files"].items():
        path = out / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    write_json(out / "results.json", record["results"])
    return to_jsonable(record["results"])  # what results.json now holds


def run(config: BaselineRun, out: Path) -> list[dict[str, Any]]:
    """Train every run of ``config`` and write the records into ``out`` (see the module docstring).

    Raises:
        RuntimeError: Some run failed (the others' records are not written either).
    """
    out = Path(out)
    if config.partial is not None and config.fresh:
        shutil.rmtree(config.partial, ignore_errors=True)
    _announce_resumes(config)
    single = len(config.runs) == 1
    if single:
        outcomes = [run_jobs(run_job, config.runs, workers=1)[0]]
    else:
        from tqdm import tqdm

        def done(i: int, outcome: Any) -> None:
            bar.update(1)

        bar = tqdm(
            total=len(config.runs), desc="baseline sweep", unit=" run", disable=not config.progress
        )
        try:
            outcomes = run_jobs(
                run_job, config.runs, config.backend, config.workers, config.ray_address,
                on_done=done,
            )  # fmt: skip
        finally:
            bar.close()
    failed = [o for o in outcomes if not o.ok]
    if failed:
        msg = "\n".join(f"{o.job.label}:\n{o.error}" for o in failed)
        raise RuntimeError(f"{len(failed)} of {len(outcomes)} baseline runs failed:\n{msg}")
    results = []
    for o in outcomes:
        folder = out if single else out / o.job.label
        results.append(_write_job(folder, o.result))
    if not single:
        write_json(
            out / "sweep.json",
            {
                "kind": "baseline-sweep",
                "backend": config.backend,
                "workers": config.workers,
                "runs": [r["label"] for r in results],
                "configs": [asdict(c) for c in config.runs],
            },
        )
    if config.partial is not None:
        shutil.rmtree(config.partial, ignore_errors=True)  # every run finished
    print_table(results)
    return results


def _announce_resumes(config: BaselineRun) -> None:
    """One line per run that resumes from a checkpoint: where, and whether exactly."""
    from agents.baselines.checkpoint import read_state

    for c in config.runs:
        folder = None if c.checkpoint_dir is None else Path(c.checkpoint_dir)
        state = None if folder is None else read_state(folder)
        if folder is None or state is None:
            continue
        steps = int(state["callback"]["num_timesteps"])
        how = (
            "exactly (episodes in progress and generators restored)"
            if (folder / "resume.json").is_file()
            else "as a continued run (the checkpoint has no resume state)"
        )
        print(f"{c.label}: resumes from its checkpoint at {steps:,} env steps, {how}")


def print_table(results: list[dict[str, Any]]) -> None:
    """One line per run: success, distance, J, first training success, wall time."""
    print(
        f"{'run':<32} {'steps':>8} {'success':>7} {'dist [m]':>9} {'min [m]':>8} {'J':>10} "
        f"{'1st success (steps/ep.)':>24} {'wall [s]':>8}"
    )
    for r in results:
        f, fs = r["final"], r["first_success"]
        first = "none" if fs is None else f"{fs['env_steps']} / {fs['episodes']}"
        print(
            f"{r['label']:<32} {r['timesteps']:>8} {f['success_rate']:>7.2f} "
            f"{f['final_distance_m']:>9.4f} {f['min_distance_m']:>8.4f} {f['J']:>10.2f} "
            f"{first:>24} {r['wall_time_s']:>8.1f}"
        )


def _main(argv: list[str] | None = None) -> int:
    """``python -m experiments.baseline``: ``brachiation baseline`` (:func:`experiments.cli.main`)."""
    import sys

    from .cli import main

    return main(["baseline", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(_main())
