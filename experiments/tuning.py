r"""Export an rl-baselines3-zoo Optuna study as a tuned zoo-format config and its record.

The search itself is the zoo's (``python -m rl_zoo3.train ... -optimize --storage sqlite:///DB``:
its samplers, pruner and objective, the mean evaluation return of the task id under the
shipped config's wrappers). This tool reads the finished study from its storage and writes,
all-or-nothing, into ``--out``:

- ``<algo>.yml``: the task id's entry of the shipped ``configs/<algo>.yml`` with the best
  trial's hyperparameters, converted by the zoo's own sampler (``rl_zoo3.hyperparams_opt``,
  replayed on an ``optuna.trial.FixedTrial``), in the YAML form ``brachiation baseline`` and
  the zoo both read (activation functions by name, action noise as ``noise_type``/``noise_std``).
  The potential shaping's gamma is set to the tuned learner gamma.
- ``study.json``: the search's record (study, direction, trial counts by state, the best
  trial, the budget per trial, the search command, package versions).
- ``trials.csv``: every trial (number, state, value, duration, parameters).
- ``history.png``: the objective of every finished trial and the best so far.

    python -m experiments.tuning --storage sqlite:///study.db --study NAME --algo ppo \
        --task brachiation-1 --trial-timesteps 500000 --out DIR [--command "..."]

Importing ``rl_zoo3`` patches Gymnasium's ``TimeLimit`` for the whole process, so this tool
is its own process (and the tests run it in a subprocess). Study, budget and results:
``docs/baselines.md`` ("Tuning").
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

__all__ = ["UsageError", "zoo_hyperparams", "yaml_entry", "export", "main"]

PROG = "python -m experiments.tuning"
ALGOS = ("ppo", "sac", "td3", "tqc")
TASKS = ("brachiation-1", "brachiation-2", "swing-up", "multi")


class UsageError(Exception):
    """A user mistake: one line on stderr, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise UsageError(message)


def zoo_hyperparams(algo: str, params: dict[str, Any], n_actions: int, n_envs: int) -> dict:
    """The hyperparameters the zoo trains with for a trial's sampled ``params``.

    The zoo's sampler of ``algo`` replayed on a :class:`optuna.trial.FixedTrial`, so the
    conversion (powers of two, ``1 - gamma``, net sizes, action noise) is the zoo's own.
    """
    import optuna
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_SAMPLER

    extra: dict[str, Any] = {"using_her_replay_buffer": False, "her_kwargs": {}}
    if algo == "tqc":
        extra["sample_tqc"] = True
    trial: Any = optuna.trial.FixedTrial(params)  # the samplers' annotation says Trial
    return HYPERPARAMS_SAMPLER[algo](trial, n_actions, n_envs, extra)


def _plain(value: Any) -> Any:
    """A YAML-safe value: numpy scalars and tuples made plain (floats keep every digit)."""
    import numpy as np

    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def yaml_entry(base: dict[str, Any], hp: dict[str, Any]) -> dict[str, Any]:
    """``base`` (a zoo entry) updated with the zoo's hyperparameters ``hp``, YAML-safe.

    Activation classes become their names, action noise objects ``noise_type``/``noise_std``,
    and a ``PotentialShaping`` wrapper takes the tuned ``gamma`` (its policy invariance needs
    the learner's). A sampled ``train_freq`` that the zoo pairs with as many gradient steps
    is kept as the zoo trains it.

    Raises:
        ValueError: A hyperparameter this tool cannot write as YAML.
    """
    import torch.nn as nn
    from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

    acts = {nn.Tanh: "tanh", nn.ReLU: "relu", nn.ELU: "elu", nn.LeakyReLU: "leaky_relu"}
    entry = {k: v for k, v in base.items() if k not in ("noise_type", "noise_std")}
    hp = dict(hp)
    noise = hp.pop("action_noise", None)
    if noise is not None:
        if isinstance(noise, OrnsteinUhlenbeckActionNoise):
            entry["noise_type"] = "ornstein-uhlenbeck"
            sigma = noise._sigma
        elif isinstance(noise, NormalActionNoise):
            entry["noise_type"] = "normal"
            sigma = noise._sigma
        else:
            raise ValueError(f"action_noise {noise!r} has no YAML form")
        entry["noise_std"] = float(sigma.flat[0])
    pk = dict(hp.pop("policy_kwargs", {}) or {})
    if "activation_fn" in pk:
        fn = pk["activation_fn"]
        if fn not in acts:
            raise ValueError(
                f"activation_fn {fn!r} has no YAML name; known: {sorted(acts.values())}"
            )
        pk["activation_fn"] = acts[fn]
    if pk:
        entry["policy_kwargs"] = {**(entry.get("policy_kwargs") or {}), **pk}
    entry.update(hp)
    gamma = entry.get("gamma")
    wrappers = []
    for w in entry.get("env_wrapper") or []:
        if isinstance(w, dict) and any(k.endswith(".PotentialShaping") for k in w) and gamma:
            ((name, kw),) = w.items()
            w = {name: {**(kw or {}), "gamma": gamma}}
        wrappers.append(w)
    if wrappers:
        entry["env_wrapper"] = wrappers
    return _plain(entry)


def _trials(study: Any) -> list[dict[str, Any]]:
    rows = []
    for t in study.get_trials(deepcopy=False):
        dur = t.duration.total_seconds() if t.duration is not None else None
        rows.append(
            {
                "number": t.number,
                "state": t.state.name,
                "value": t.value,
                "duration_s": dur,
                "last_step": t.last_step,
                **{f"params_{k}": v for k, v in sorted(t.params.items())},
                **{f"user_{k}": v for k, v in sorted(t.user_attrs.items())},
            }
        )
    return rows


def _plot(rows: list[dict[str, Any]], maximize: bool, title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    best, xs, ys, values = None, [], [], []
    for r in rows:
        v = r["value"]
        if v is None or not math.isfinite(v):
            continue
        values.append(abs(v))
        marker = "o" if r["state"] == "COMPLETE" else "x"
        ax.plot(r["number"], v, marker, color="C0" if marker == "o" else "C1", ms=4)
        if r["state"] == "COMPLETE":
            best = v if best is None else (max(best, v) if maximize else min(best, v))
            xs.append(r["number"])
            ys.append(best)
    ax.step(xs, ys, where="post", color="k", lw=1.2, label="best so far")
    ax.plot([], [], "o", color="C0", ms=4, label="complete")
    ax.plot([], [], "x", color="C1", ms=4, label="pruned (last report)")
    if values and max(values) > 10.0 * max(min(values), 1.0):
        ax.set_yscale("symlog")  # objectives over decades (PPO's: −86 … −56,000)
    # within one decade symlog would show no tick at all: linear
    ax.set(xlabel="trial", ylabel="objective (mean evaluation return)", title=title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def export(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    """Read the study, write the four files into ``tmp``; returns the record."""
    import gymnasium as gym
    import numpy as np
    import optuna
    import yaml

    import brachiation_env  # noqa: F401  (registers the ids)
    from agents.baselines.hyperparams import count, load_hyperparams
    from agents.baselines.records import package_versions
    from agents.baselines.tasks import task_env_id, task_spec

    name, phase = args.task, 1
    if args.task.startswith("brachiation-"):
        name, phase = "brachiation", int(args.task.removeprefix("brachiation-"))
    spec = task_spec(name, phase)
    env_id = task_env_id(spec)
    base = load_hyperparams(args.algo, spec, args.config)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        study = optuna.load_study(study_name=args.study, storage=args.storage)
    except Exception as e:  # an untrusted storage: no study, not a database, a URL of a
        # driver not installed, a malformed URL (optuna, sqlalchemy, the driver all raise)
        first = (str(e).strip().splitlines() or [""])[0][:200]
        raise UsageError(
            f"cannot load study {args.study!r} from {args.storage!r}: {type(e).__name__}: {first}"
        ) from None
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not done:
        raise UsageError(f"study {args.study!r} has no complete trial")
    best = study.best_trial
    env = gym.make(env_id)
    n_actions = int(np.prod(env.action_space.shape or (1,)))
    env.close()
    hp = zoo_hyperparams(args.algo, best.params, n_actions, count(base, "n_envs", 1))
    entry = yaml_entry(base, hp)
    rows = _trials(study)
    states: dict[str, int] = {}
    for r in rows:
        states[r["state"]] = states.get(r["state"], 0) + 1
    record = {
        "study": args.study,
        "algo": args.algo,
        "env_id": env_id,
        "direction": study.direction.name,
        "trials": states,
        "trial_timesteps": args.trial_timesteps,
        "budget_env_steps_at_most": args.trial_timesteps * len(rows),
        "best": {
            "number": best.number,
            "value": best.value,
            "params": best.params,
            "user_attrs": best.user_attrs,
        },
        "search_command": args.command,
        "versions": package_versions(("rl_zoo3", "optuna", "sb3-contrib")),
    }
    header = (
        f"# {args.algo.upper()} on {env_id}, tuned with rl-baselines3-zoo's Optuna search\n"
        f"# (study {args.study!r}: {len(rows)} trials x {args.trial_timesteps:,} env steps, "
        f"{', '.join(f'{n} {k.lower()}' for k, n in sorted(states.items()))}; best trial "
        f"{best.number}, mean evaluation return {best.value:.6g}).\n"
        "# Written by `python -m experiments.tuning`; the search's record: study.json and\n"
        '# trials.csv beside the export (docs/baselines.md, "Tuning").\n'
    )
    text = header + yaml.safe_dump({env_id: entry}, sort_keys=False)
    (tmp / f"{args.algo}.yml").write_text(text)
    from experiments.records import write_json

    write_json(tmp / "study.json", record)
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(tmp / "trials.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    _plot(rows, study.direction.name == "MAXIMIZE",
          f"{args.algo.upper()} on {env_id.split('/')[-1]}: {len(rows)} trials", tmp / "history.png")  # fmt: skip
    return record


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument(
        "--storage", required=True, help="the study's Optuna storage, e.g. sqlite:///study.db"
    )
    p.add_argument("--study", required=True, help="the study's name (the zoo's --study-name)")
    p.add_argument("--algo", required=True, choices=ALGOS, help="the algorithm searched")
    p.add_argument("--task", required=True, choices=TASKS, help="the task searched")
    p.add_argument("--trial-timesteps", type=int, required=True,
                   help="env steps per trial (the zoo's -n)")  # fmt: skip
    p.add_argument("--config", default=None, help="the zoo-format file searched (default: shipped)")
    p.add_argument("--command", default=None, help="the search command, for the record")
    p.add_argument("--out", required=True, help="output folder (must not exist)")
    return p


def parse(argv: Sequence[str] | None) -> argparse.Namespace:
    """Parse and check every argument; nothing is read or written (``UsageError``)."""
    from experiments.records import OutputFolderError, check_new_out

    args = build_parser().parse_args(argv)
    if args.trial_timesteps < 1:
        raise UsageError(f"--trial-timesteps must be >= 1, got {args.trial_timesteps}")
    if args.storage.startswith("sqlite:///"):
        db = Path(args.storage[len("sqlite:///") :])
        if not db.is_file():  # optuna would create an empty database
            raise UsageError(f"--storage {args.storage!r}: no file {str(db)!r}")
    try:
        check_new_out(args.out)
    except OutputFolderError as e:
        raise UsageError(str(e)) from None
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Export the study; 0 ok, 2 on a usage error."""
    from experiments.records import OutputFolderError, run_folder

    try:
        args = parse(argv)
        with run_folder(args.out) as tmp:
            rec = export(args, tmp)
    except (UsageError, OutputFolderError, ValueError) as e:
        print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    b = rec["best"]
    print(f"best trial {b['number']} (value {b['value']:.6g}) of {sum(rec['trials'].values())}; "
          f"wrote {args.out}: {args.algo}.yml, study.json, trials.csv, history.png")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
