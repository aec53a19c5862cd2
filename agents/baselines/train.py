"""Train PPO, SAC or TD3 (stable-baselines3 as published) on a brachiation task.

Hyperparameters come from ``agents/baselines/configs/<algo>.yml``, files in rl-baselines3-zoo's
own format that the zoo runs as they are: one entry per registered task id (``n_timesteps``,
``policy``, ``n_envs``, ``normalize``, ``env_wrapper`` as importable paths, TD3's
``noise_type``/``noise_std``, ``lin_<x>`` schedules, then the algorithm's own keyword
arguments). Their origins: docs/baselines.md.

:func:`train` writes into a run folder: ``agent/`` (``model.zip``, ``vecnormalize.pkl``,
``agent.json``), ``monitor/`` (SB3 ``Monitor`` CSVs of the training episodes), ``logs/``
(SB3's ``progress.csv``), ``curve.csv`` (the learning curve) and ``evaluations.npz``
(``EvalCallback``'s record); the caller writes ``results.json`` from the returned
:class:`BaselineResult`.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import platform
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from importlib import metadata, resources
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from agents.artifacts import ArtifactError, probe, shown
from brachiation_env.constants import MODEL_NAMES

from .evaluate import (
    ALGO_NAMES,
    VEC_ENVS,
    AgentSpec,
    Evaluation,
    _episode_record,
    algo_class,
    evaluate_agent,
    load_agent,
    load_normalization,
    make_vec_env,
    rebuild_model,
    save_normalization,
    summarise_episodes,
)
from .tasks import TASK_NAMES, TaskSpec, task_env_id, task_spec
from .wrappers import _entries, wrapper_names

__all__ = [
    "BaselineConfig",
    "BaselineResult",
    "checkpoint_record",
    "method_label",
    "CurvePoint",
    "load_hyperparams",
    "check_hyperparams",
    "config_path",
    "train",
    "package_versions",
]

#: Largest training budget, evaluation interval or checkpoint interval [env steps] a config
#: accepts (PPO's 1e9 steps take about three days on one core here: docs/baselines.md).
MAX_TIMESTEPS = 10**9
#: Largest number of evaluation episodes per evaluation (each is a full episode).
MAX_EVAL_EPISODES = 1000
#: The evaluation env's seed is the run's plus this (its draws, e.g. a noisy plant's, repeat;
#: apart from the training envs', which are seeded from the run's seed up).
EVAL_SEED_OFFSET = 1_000_000
_ZOO_KEYS = ("n_timesteps", "policy", "n_envs", "normalize", "env_wrapper", "eval_freq")


@dataclass(frozen=True)
class BaselineConfig:
    """One training run (``brachiation baseline``).

    Attributes:
        algo: One of :data:`agents.baselines.evaluate.ALGO_NAMES` (``"tqc"``: sb3-contrib).
        task: ``"swing-up"``, ``"brachiation"`` or ``"multi"``.
        phase: Which brachiation (1 or 2) for ``task="brachiation"``.
        seed: Seed of the policy, SB3's RNGs and the envs.
        timesteps: Training env steps; ``None`` takes the YAML's ``n_timesteps``.
        model: Plant to train on, ``"true"`` or ``"nominal"``.
        mass_change: Δm [kg] of the true plant; ``None`` for the registered −0.15 kg.
        plant: A resolved plant spec (:meth:`brachiation_env.plant.Plant.spec`) to train on
            instead (``model`` "true", no ``mass_change``).
        helpers: Use the YAML's ``env_wrapper`` and ``normalize`` (``False``: the env as is).
        from_nominal: Run folder of an agent trained on the nominal model to fine-tune on the
            true plant (only true-plant steps are counted).
        eval_freq: Env steps between evaluations; ``None``: an ``eval_freq`` override, else
            ``timesteps // 20`` (not a zoo key: the zoo's files do not carry it).
        n_eval_episodes: Episodes per evaluation (deterministic env and policy: 1 suffices).
        vec_env: The training envs: ``"batched"`` (one compiled step for all rows, the
            same numbers as ``"dummy"``; 1.4x PPO's training rate at 8 envs,
            ``benchmarks/bench_sb3.py``), ``"dummy"`` or ``"subproc"``.
        config_file: YAML file to read instead of the shipped one for the task, or
            :data:`TUNED` for the shipped tuned one (the method is then tagged "tuned").
        overrides: Hyperparameters replacing the YAML's (zoo keys or the algorithm's).
        torch_threads: ``torch.set_num_threads`` for this run.
        progress: Show a progress bar.
        checkpoint_dir: Folder of this run's checkpoint (:mod:`agents.baselines.checkpoint`):
            written every ``checkpoint_freq`` env steps, and resumed from when it holds one of
            this run (``None``: no checkpoints).
        checkpoint_freq: Env steps between checkpoints; ``None``: a tenth of the budget.
    """

    algo: str = "sac"
    task: str = "brachiation"
    phase: int = 1
    seed: int = 0
    timesteps: int | None = None
    model: str = "true"
    mass_change: float | None = None
    plant: dict[str, Any] | None = None
    helpers: bool = True
    from_nominal: str | None = None
    eval_freq: int | None = None
    n_eval_episodes: int = 1
    vec_env: str = "batched"
    config_file: str | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    torch_threads: int = 1
    progress: bool = False
    checkpoint_dir: str | None = None
    checkpoint_freq: int | None = None

    def __post_init__(self) -> None:
        if self.algo not in ALGO_NAMES:
            raise ValueError(f"algo must be one of {ALGO_NAMES}, got {self.algo!r}")
        if self.task not in TASK_NAMES:
            raise ValueError(f"task must be one of {TASK_NAMES}, got {self.task!r}")
        if self.model not in MODEL_NAMES:
            raise ValueError(f"model must be 'true' or 'nominal', got {self.model!r}")
        for name in ("timesteps", "eval_freq", "checkpoint_freq"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ValueError(f"{name} must be None or an int >= 1, got {v!r}")
            if v is not None and v > MAX_TIMESTEPS:
                raise ValueError(
                    f"{name} must be at most {MAX_TIMESTEPS:.0e} env steps (days of training "
                    f"on one core even for PPO), got {v!r}"
                )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {self.seed!r}")
        if self.plant is not None and (self.model != "true" or self.mass_change is not None):
            raise ValueError("a plant spec is the true plant: use model='true', no mass_change")
        if self.mass_change is not None:
            if self.model != "true":
                raise ValueError(
                    f"mass_change {self.mass_change!r} changes the true plant; with model "
                    f"{self.model!r} it would be ignored"
                )
            from brachiation_env.params import true_params

            true_params(self.mass_change)  # ValueError/TypeError naming the allowed range
        n = self.n_eval_episodes
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_EVAL_EPISODES:
            raise ValueError(
                f"n_eval_episodes must be an int in [1, {MAX_EVAL_EPISODES}], got {n!r}"
            )
        if self.task != "brachiation" and self.phase != 1:
            raise ValueError(
                f"phase {self.phase!r} applies to a brachiation task, not to {self.task!r}"
            )
        if self.from_nominal is not None and self.model != "true":
            raise ValueError("from_nominal fine-tunes on the true plant; use model='true'")
        if self.vec_env not in VEC_ENVS:
            raise ValueError(f"vec_env must be one of {VEC_ENVS}, got {self.vec_env!r}")

    @property
    def task_spec(self) -> TaskSpec:
        """The task."""
        return task_spec(self.task, self.phase)

    @property
    def label(self) -> str:
        """Run label, e.g. ``"brachiation1-sac-s0"``."""
        tag = "" if self.helpers else "-plain"
        tag += "-ft" if self.from_nominal else ("-nominal" if self.model == "nominal" else "")
        return f"{self.task_spec.label}-{self.algo}{tag}-s{self.seed}"


#: Fields of a config that do not change a run's numbers (left out of its identity).
_VOLATILE = ("progress", "torch_threads", "vec_env", "checkpoint_dir", "checkpoint_freq")


def run_identity(config: BaselineConfig, hp: dict[str, Any]) -> dict[str, Any]:
    """What a checkpoint must match to be resumed: the config and the resolved hyperparameters."""
    cfg = {k: v for k, v in asdict(config).items() if k not in _VOLATILE}
    return json.loads(json.dumps({"config": cfg, "hyperparams": _jsonable_hp(hp)}, default=str))


#: ``config_file`` naming the shipped tuned hyperparameters (``configs/tuned/<algo>.yml``).
TUNED = "tuned"


def config_path(algo: str, tuned: bool = False) -> Path:
    """The shipped zoo-format file of ``algo``, keyed by task id.

    ``configs/<algo>.yml`` (the zoo-derived defaults), or with ``tuned`` the entries an Optuna
    search on the task chose (``configs/tuned/<algo>.yml``; docs/baselines.md, "Tuning").
    """
    if algo not in ALGO_NAMES:
        raise ValueError(f"algo must be one of {ALGO_NAMES}, got {algo!r}")
    sub = f"configs/tuned/{algo}.yml" if tuned else f"configs/{algo}.yml"
    return Path(str(resources.files("agents.baselines").joinpath(sub)))


def load_hyperparams(
    algo: str, task: TaskSpec | str, path: str | Path | None = None
) -> dict[str, Any]:
    """The hyperparameters of ``algo`` on ``task`` from a zoo-format file, as a fresh dict.

    The entry of the task's id in the shipped ``configs/<algo>.yml`` (or ``path``; ``"tuned"``
    for the shipped ``configs/tuned/<algo>.yml``).
    Read with YAML's safe loader (no tags, no objects); ``<<`` merge keys resolved. A task
    given by name is its first brachiation for ``"brachiation"``.

    Raises:
        ValueError: A missing, unreadable or malformed file, or no entry for the task's id.
    """
    import yaml

    spec = task if isinstance(task, TaskSpec) else task_spec(task, 1)
    key = task_env_id(spec)
    if path == TUNED:
        file = config_path(algo, tuned=True)
        if not file.is_file():
            raise ValueError(f"--config tuned: no tuned hyperparameters ship for {algo}")
    else:
        file = Path(path) if path is not None else config_path(algo)
    if probe(file) != "file":
        raise ValueError(f"--config {shown(file)} is not a file")
    try:
        data = yaml.safe_load(file.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        msg = " ".join(str(e).split())
        raise ValueError(f"--config {str(file)!r} is not readable YAML: {msg}") from None
    if not isinstance(data, dict) or key not in data:
        entries = sorted(map(str, data)) if isinstance(data, dict) else []
        raise ValueError(
            f"{file} has no entry for the task id {key!r} (a zoo-format file for {algo}, keyed "
            f"by env id; entries: {entries})"
        )
    if not isinstance(data[key], dict):
        raise ValueError(f"{file}: the entry {key!r} must be a mapping, got {data[key]!r}")
    return copy.deepcopy(data[key])


class _Range(NamedTuple):
    """What a numeric hyperparameter accepts.

    A number (an int if ``integer``) in ``[low, high]`` (``(low, high]`` if ``low_open``), or
    one of ``words`` (also ``<word>_<x>``). ``text``: ``"lin"`` also takes the zoo's
    ``lin_<x>`` schedule (checked on ``x``), ``"number"`` numeric text (the zoo keys this
    module parses with ``float``).
    """

    integer: bool
    low: float
    high: float = math.inf
    low_open: bool = False
    words: tuple[str, ...] = ()
    text: str = ""


#: Ranges of the numeric zoo keys and SB3 arguments whose wrong values would run wrongly or
#: fail only in training.
_RANGES: dict[str, _Range] = {
    "n_timesteps": _Range(False, 1, MAX_TIMESTEPS, text="number"),
    "n_envs": _Range(True, 1, MAX_TIMESTEPS, text="number"),
    "eval_freq": _Range(True, 1, MAX_TIMESTEPS, text="number"),
    "noise_std": _Range(False, 0.0),
    "learning_rate": _Range(False, 0.0, low_open=True, text="lin"),
    "clip_range": _Range(False, 0.0, low_open=True, text="lin"),
    "batch_size": _Range(True, 1),
    "n_steps": _Range(True, 1),
    "n_epochs": _Range(True, 1),
    "gamma": _Range(False, 0.0, 1.0),
    "gae_lambda": _Range(False, 0.0, 1.0),
    "tau": _Range(False, 0.0, 1.0, low_open=True),
    "buffer_size": _Range(True, 1),
    "learning_starts": _Range(True, 0),
    "gradient_steps": _Range(True, -1),  # -1: as many as env steps (0 refused below)
    "policy_delay": _Range(True, 1),
    "target_policy_noise": _Range(False, 0.0),
    "target_noise_clip": _Range(False, 0.0),
    "ent_coef": _Range(False, 0.0, words=("auto",)),  # also "auto_<x>"
    "vf_coef": _Range(False, 0.0),
    "max_grad_norm": _Range(False, 0.0, low_open=True),
    "target_update_interval": _Range(True, 1),
    "top_quantiles_to_drop_per_net": _Range(True, 0),
}


def _check_range(key: str, v: Any, r: _Range) -> None:
    """``ValueError`` unless ``v`` is what ``r`` accepts for the hyperparameter ``key``."""
    raw = v
    if isinstance(v, str):
        if any(v == w or v.startswith(f"{w}_") for w in r.words):
            return
        text = (
            v[4:] if r.text == "lin" and v.startswith("lin_") else v if r.text == "number" else None
        )
        try:
            v = float(text) if text is not None else v
        except ValueError:
            pass
    number = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
    ok = (
        number
        and (v > r.low if r.low_open else v >= r.low)
        and v <= r.high
        and (not r.integer or v == int(v))
        and not (key == "gradient_steps" and v == 0)
    )
    if not ok:
        kind = "an int" if r.integer else "a number"
        if key == "gradient_steps":
            span = ">= 1, or -1"
        elif r.high < math.inf:
            span = f"in {'(' if r.low_open else '['}{r.low:g}, {r.high:g}]"
        else:
            span = f"{'>' if r.low_open else '>='} {r.low:g}"
        options = [repr(w) for w in r.words] + (["lin_<number>"] if r.text == "lin" else [])
        extra = f" (or {', '.join(options)})" if options else ""
        raise ValueError(f"hyperparameter {key} must be {kind} {span}{extra}, got {raw!r}")


def check_hyperparams(algo: str, hp: dict[str, Any]) -> None:
    """Refuse a zoo entry SB3 would reject only after the work started.

    The numeric zoo keys and SB3 arguments against their ranges (:data:`_RANGES`, schedules
    included), ``normalize`` a bool or mapping, ``env_wrapper`` known wrappers, TD3's noise
    type, and every other key against the algorithm's signature.

    Raises:
        ValueError: Naming the key, its value and what is allowed.
    """
    import inspect

    from .evaluate import algo_class

    _normalize_kwargs(hp.get("normalize"))
    wrapper_names(hp.get("env_wrapper") or [])
    if hp.get("noise_type") not in (None, "normal", "ornstein-uhlenbeck"):
        raise ValueError(
            f"noise_type must be 'normal' or 'ornstein-uhlenbeck', got {hp['noise_type']!r}"
        )
    for key, r in _RANGES.items():
        if key in hp:
            _check_range(key, hp[key], r)
    allowed = set(inspect.signature(algo_class(algo).__init__).parameters) - {"self", "env"}
    unknown = sorted(set(hp) - set(_ZOO_KEYS) - {"noise_type", "noise_std"} - allowed)
    if unknown:
        raise ValueError(
            f"unknown {algo} hyperparameter(s) {unknown}; allowed: the zoo keys {list(_ZOO_KEYS)}"
            f" and {algo.upper()}'s arguments {sorted(allowed)}"
        )


class LinearSchedule:
    """Zoo's ``lin_<x>``: the value falls linearly from ``x`` to 0 over training."""

    def __init__(self, initial: float) -> None:
        self.initial = float(initial)

    def __call__(self, progress_remaining: float) -> float:
        return progress_remaining * self.initial

    def __repr__(self) -> str:
        return f"lin_{self.initial}"


def _schedule(value: Any) -> Any:
    if isinstance(value, str) and value.startswith("lin_"):
        return LinearSchedule(float(value[4:]))
    return value


def _policy_kwargs(pk: dict[str, Any] | None) -> dict[str, Any] | None:
    if pk is None:
        return None
    import torch.nn as nn

    pk = dict(pk)
    acts = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU}
    if "activation_fn" in pk:
        name = pk["activation_fn"]
        if name not in acts:
            raise ValueError(f"activation_fn must be one of {sorted(acts)}, got {name!r}")
        pk["activation_fn"] = acts[name]
    return pk


def algo_kwargs(algo: str, hp: dict[str, Any], n_actions: int) -> dict[str, Any]:
    """The algorithm's keyword arguments from a zoo entry (zoo-only keys removed)."""
    kw = {k: v for k, v in hp.items() if k not in _ZOO_KEYS}
    for key in ("learning_rate", "clip_range"):
        if key in kw:
            kw[key] = _schedule(kw[key])
    if "train_freq" in kw and isinstance(kw["train_freq"], list):
        kw["train_freq"] = tuple(kw["train_freq"])
    if "policy_kwargs" in kw:
        kw["policy_kwargs"] = _policy_kwargs(kw["policy_kwargs"])
    noise_type = kw.pop("noise_type", None)
    noise_std = float(kw.pop("noise_std", 0.1))
    if noise_type is not None:
        from stable_baselines3.common.noise import (
            NormalActionNoise,
            OrnsteinUhlenbeckActionNoise,
        )

        mean, sigma = np.zeros(n_actions), noise_std * np.ones(n_actions)
        if noise_type == "normal":
            kw["action_noise"] = NormalActionNoise(mean, sigma)
        elif noise_type == "ornstein-uhlenbeck":
            kw["action_noise"] = OrnsteinUhlenbeckActionNoise(mean, sigma)
        else:
            raise ValueError(
                f"noise_type must be 'normal' or 'ornstein-uhlenbeck', got {noise_type!r}"
            )
    return kw


def _normalize_kwargs(value: Any) -> dict[str, Any] | None:
    if value is None or value is False:
        return None
    if value is True:
        return {"norm_obs": True, "norm_reward": True}
    if isinstance(value, dict):
        return dict(value)
    raise ValueError(f"normalize must be a bool or a mapping, got {value!r}")


def package_versions(extra: Sequence[str] = ()) -> dict[str, str]:
    """Versions of Python and the packages a run depends on (and of ``extra`` packages)."""
    out = {"python": platform.python_version()}
    for pkg in ("brachiation-ilqgld", "stable-baselines3", "torch", "gymnasium", "numpy", *extra):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


@dataclass(frozen=True)
class CurvePoint:
    """One evaluation of the learning curve.

    Attributes:
        env_steps: Training env steps so far (on the plant trained on).
        episodes: Training episodes finished so far.
        train_successes: Training episodes so far that ended in success.
        success_rate: Evaluation success rate (within ε_T at every grasp).
        final_distance_m: Evaluation gripper-to-bar distance [m] at the last grasp (or end).
        min_distance_m: Evaluation closest approach [m].
        J: Evaluation cost (−return of the env).
        wall_time_s: Seconds since training started.
    """

    env_steps: int
    episodes: int
    train_successes: int
    success_rate: float
    final_distance_m: float
    min_distance_m: float
    J: float
    wall_time_s: float


def method_label(config: BaselineConfig) -> str:
    """A run's method label: ``"SAC"``, ``"SAC (env as is)"``, ``"SAC (nominal → true)"``, ..."""
    tags = [] if config.helpers else ["env as is"]
    if config.config_file == TUNED:
        tags.append("tuned")
    elif config.config_file is not None:
        tags.append(f"config {Path(config.config_file).name}")
    if config.from_nominal is not None:
        tags.append("nominal → true")
    elif config.model == "nominal":
        tags.append("nominal model")
    return config.algo.upper() + (f" ({', '.join(tags)})" if tags else "")


def checkpoint_record(state: dict[str, Any], path: str) -> dict[str, Any]:
    """A run in progress as a ``results.json``-like record, from its checkpoint's ``state.json``.

    What ``brachiation compare`` reads of a finished run, up to the checkpoint: the curve, the
    training episodes and successes, the last evaluation as the final one, and
    ``in_progress`` (env steps so far and the budget). The env steps so far stand for the
    budget (``config.timesteps``), so a threshold it has not reached reads "> steps so far".

    Raises:
        ValueError: a state whose config or callback entries do not fit (naming ``path``).
    """
    try:
        return _checkpoint_record(state)
    except (TypeError, KeyError, ValueError, OverflowError, AttributeError, IndexError) as e:
        msg = " ".join(str(e).split())[:300]
        raise ValueError(
            f"checkpoint {path!r}: its state does not fit a baseline run: {msg}"
        ) from None


def _checked_count(v: Any, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ValueError(f"{what} must be an int >= 0, got {v!r}")
    return v


def _checked_curve(points: Any) -> list[dict[str, Any]]:
    """A state's curve points, each with :class:`CurvePoint`'s fields of the right kinds."""
    from brachiation_env.snapshots import is_finite_number

    if not isinstance(points, list) or not points:
        raise ValueError("the curve must list at least one evaluation")
    out = []
    for p in points:
        point = asdict(CurvePoint(**p))
        for k in ("env_steps", "episodes", "train_successes"):
            _checked_count(point[k], f"a curve point's {k}")
        for k in ("success_rate", "final_distance_m", "min_distance_m", "J", "wall_time_s"):
            if not is_finite_number(point[k]):
                raise ValueError(f"a curve point's {k} must be a finite number, got {point[k]!r}")
        out.append(point)
    return out


def _checkpoint_record(state: dict[str, Any]) -> dict[str, Any]:
    from brachiation_env.snapshots import is_finite_number

    ident, cb = state["identity"], state["callback"]
    config = BaselineConfig(**ident["config"])
    curve = _checked_curve(cb["curve"])
    steps = _checked_count(cb["num_timesteps"], "num_timesteps")
    episodes = _checked_count(cb["episodes"], "episodes")
    resumed = [_checked_count(v, "resumed_at") for v in cb.get("resumed_at", [])]
    elapsed, best = cb["elapsed_s"], cb["best_distance"]
    if not is_finite_number(elapsed) or not (best is None or is_finite_number(best)):
        raise ValueError("elapsed_s and best_distance must be finite numbers")
    first = cb["first_success"]
    if first is not None:
        _checked_count(first["env_steps"], "first_success's env_steps")
        _checked_count(first["episodes"], "first_success's episodes")
    budget = config.timesteps or int(float(ident["hyperparams"]["n_timesteps"]))
    last = curve[-1]
    return {
        "kind": "baseline",
        "label": config.label,
        "method": method_label(config),
        "algo": config.algo,
        "task": config.task_spec.label,
        "config": {**asdict(config), "timesteps": steps},
        "hyperparams": ident["hyperparams"],
        "agent": {"model": config.model},
        "timesteps": steps,
        "true_plant_steps": steps if config.model == "true" else 0,
        "train_episodes": episodes,
        "first_success": first,
        "best_train_distance_m": best,
        "final": {k: last[k] for k in ("success_rate", "final_distance_m", "min_distance_m", "J")},
        "curve": curve,
        "wall_time_s": float(elapsed),
        "pretraining": None,
        "resumed_at": resumed,
        "diverged": None,
        "in_progress": {"env_steps": steps, "budget": int(budget)},
    }


@dataclass
class BaselineResult:
    """Everything a run measured (``results.json``)."""

    config: BaselineConfig
    hyperparams: dict[str, Any]
    agent: AgentSpec
    timesteps: int
    curve: list[CurvePoint]
    final: Evaluation
    train_episodes: int
    first_success: dict[str, Any] | None
    best_train_distance_m: float | None
    eval_env_steps: int
    wall_time_s: float
    pretraining: dict[str, Any] | None
    versions: dict[str, str]
    resumed_at: list[int] = field(default_factory=list)  # env steps of each resumed sitting
    #: Per resumed sitting: whether it resumed exactly (the checkpoint had the episodes in
    #: progress and the RNGs, :mod:`agents.baselines.resume`) or as a continued run.
    resumed_exactly: list[bool] = field(default_factory=list)
    #: ``None``, or where the learner's weights became non-finite (``at_step``, ``error``,
    #: ``last_evaluation_at_step``): training ended there, ``final`` is the last evaluation.
    diverged: dict[str, Any] | None = None

    @property
    def method(self) -> str:
        """Method label: ``"SAC"``, ``"SAC (env as is)"``, ``"SAC (nominal → true)"``, ..."""
        return method_label(self.config)

    def to_dict(self) -> dict[str, Any]:
        """The ``results.json`` record."""
        hp = {
            k: (repr(v) if isinstance(v, LinearSchedule) else v)
            for k, v in self.hyperparams.items()
        }
        return {
            "kind": "baseline",
            "label": self.config.label,
            "method": self.method,
            "algo": self.config.algo,
            "task": self.agent.task.label,
            "config": asdict(self.config),
            "hyperparams": hp,
            "agent": self.agent.to_dict(),
            "timesteps": self.timesteps,
            "true_plant_steps": self.timesteps if self.agent.model == "true" else 0,
            "train_episodes": self.train_episodes,
            "first_success": self.first_success,
            "best_train_distance_m": self.best_train_distance_m,
            "final": self.final.to_dict(),
            "curve": [asdict(p) for p in self.curve],
            "eval_env_steps": self.eval_env_steps,
            "wall_time_s": self.wall_time_s,
            "train_steps_per_s": self.timesteps / self.wall_time_s if self.wall_time_s > 0 else 0.0,
            "pretraining": self.pretraining,
            "versions": self.versions,
            "resumed_at": list(self.resumed_at),
            "resumed_exactly": list(self.resumed_exactly),
            "diverged": self.diverged,
        }


def _curve_callback(eval_env: Any, eval_freq: int, n_eval: int, curve_file: Path, t0: float):
    """An SB3 ``EvalCallback`` that also records the task statistics and training successes."""
    from stable_baselines3.common.callbacks import EvalCallback

    class CurveCallback(EvalCallback):
        def __init__(self) -> None:
            super().__init__(
                eval_env,
                n_eval_episodes=n_eval,
                eval_freq=eval_freq,
                log_path=str(curve_file.parent),
                deterministic=True,
                verbose=0,
                warn=False,
            )
            self.curve: list[CurvePoint] = []
            self.episodes = 0
            self.successes = 0
            self.first_success: dict[str, Any] | None = None
            self.best_distance = math.inf
            self.eval_steps = 0
            self.resumed_at: list[int] = []
            self.resumed_exactly: list[bool] = []
            self._stats: list[dict[str, Any]] = []
            self._t0 = t0

        def _log_success_callback(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
            super()._log_success_callback(locals_, globals_)
            if locals_["done"] and "episode" in locals_["info"]:
                self._stats.append(_episode_record(locals_["info"]))

        def state(self) -> dict[str, Any]:
            """What a checkpoint keeps of this callback (JSON)."""
            return {
                "curve": [asdict(p) for p in self.curve],
                "episodes": self.episodes,
                "successes": self.successes,
                "first_success": self.first_success,
                "best_distance": None if math.isinf(self.best_distance) else self.best_distance,
                "eval_steps": self.eval_steps,
                "elapsed_s": time.perf_counter() - self._t0,
                "n_calls": self.n_calls,
                "num_timesteps": int(self.model.num_timesteps),
                "resumed_at": list(self.resumed_at),
                "resumed_exactly": list(self.resumed_exactly),
                # SB3's own record of the evaluations (evaluations.npz is rewritten from it)
                "evaluations": {
                    "timesteps": [int(t) for t in self.evaluations_timesteps],
                    "results": [[float(r) for r in rs] for rs in self.evaluations_results],
                    "ep_lengths": [[int(n) for n in ns] for ns in self.evaluations_length],
                    "successes": [[bool(b) for b in bs] for bs in self.evaluations_successes],
                    "best_mean_reward": _finite_or_none(self.best_mean_reward),
                    "last_mean_reward": _finite_or_none(self.last_mean_reward),
                },
            }

        def restore(self, st: dict[str, Any], exact: bool) -> None:
            """Continue from a checkpoint's :meth:`state` (``exact``: with its resume state)."""
            self.curve = [CurvePoint(**p) for p in st["curve"]]
            self.episodes, self.successes = int(st["episodes"]), int(st["successes"])
            self.first_success = st["first_success"]
            bd = st["best_distance"]
            self.best_distance = math.inf if bd is None else float(bd)
            self.eval_steps = int(st["eval_steps"])
            self._t0 = time.perf_counter() - float(st["elapsed_s"])
            self.n_calls = int(st["n_calls"])
            self.resumed_at = [*st.get("resumed_at", []), int(self.model.num_timesteps)]
            earlier = st.get("resumed_exactly", [False] * (len(self.resumed_at) - 1))
            self.resumed_exactly = [*map(bool, earlier), exact]
            if st.get("evaluations") is not None:  # absent in earlier releases' checkpoints
                _restore_evaluations(self, st["evaluations"])

        def add_point(self, ev: Evaluation) -> None:
            self.eval_steps += ev.env_steps
            p = CurvePoint(
                int(self.num_timesteps),
                self.episodes,
                self.successes,
                ev.success_rate,
                ev.final_distance_m,
                ev.min_distance_m,
                ev.J,
                time.perf_counter() - self._t0,
            )
            self.curve.append(p)
            new = not curve_file.exists()
            with curve_file.open("a", newline="") as fh:
                w = csv.writer(fh)
                if new:
                    w.writerow(list(asdict(p)))
                w.writerow(list(asdict(p).values()))

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    self.episodes += 1
                    self.best_distance = min(self.best_distance, float(info["final_distance_m"]))
                    if info["is_success"]:
                        self.successes += 1
                        if self.first_success is None:
                            self.first_success = {
                                "env_steps": int(self.num_timesteps),
                                "episodes": self.episodes,
                                "final_distance_m": float(info["final_distance_m"]),
                                "J": -float(info["episode"]["r"]),
                            }
            # the last step's evaluation is the final one, taken after the last update
            due = (
                self.eval_freq > 0
                and self.n_calls % self.eval_freq == 0
                and self.num_timesteps < self.model._total_timesteps
            )
            if not due:
                return True
            self._stats = []
            keep = super()._on_step()
            self.add_point(
                summarise_episodes(self._stats, int(np.sum(self.evaluations_length[-1])))
            )
            return keep

    return CurveCallback()


def _restore_evaluations(cb: Any, ev: dict[str, Any]) -> None:
    """Give an ``EvalCallback`` the evaluations a checkpoint kept (``evaluations.npz``'s)."""
    cb.evaluations_timesteps = [int(t) for t in ev["timesteps"]]
    cb.evaluations_results = [[float(r) for r in rs] for rs in ev["results"]]
    cb.evaluations_length = [[int(n) for n in ns] for ns in ev["ep_lengths"]]
    cb.evaluations_successes = [[bool(b) for b in bs] for bs in ev["successes"]]
    for name in ("best_mean_reward", "last_mean_reward"):
        v = ev[name]
        setattr(cb, name, -math.inf if v is None else float(v))


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _checkpoint_callback(
    folder: Path, freq: int, identity: dict[str, Any], curve: Any, run_dir: Path, eval_env: Any
):
    """Write a checkpoint at the start of the first rollout after every ``freq`` env steps.

    With the resume state (:func:`agents.baselines.resume.capture`) where the run's parts
    allow it, so that resuming from it continues the uninterrupted run bit for bit.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    from . import resume
    from .checkpoint import save_checkpoint

    class Checkpoints(BaseCallback):
        def _on_training_start(self) -> None:
            self.next_at = (self.num_timesteps // freq + 1) * freq

        def _on_rollout_start(self) -> None:
            # after the last update, before collecting: nothing of a rollout is lost
            if self.num_timesteps >= self.next_at:
                venv = self.model.get_vec_normalize_env() or self.training_env
                try:
                    exact: dict[str, Any] | None = resume.capture(self.model, eval_env)
                except resume.NotResumableError:
                    exact = None
                save_checkpoint(folder, self.model, venv, identity, curve.state(), run_dir, exact)
                self.next_at = (self.num_timesteps // freq + 1) * freq

        def _on_step(self) -> bool:
            return True

    return Checkpoints()


def _exact_resume_callback(state: dict[str, Any], eval_env: Any):
    """Apply a checkpoint's resume state at the resumed run's first rollout start.

    There SB3 has just drawn the rollout's gSDE matrices, as it had before the checkpoint was
    written; :func:`agents.baselines.resume.apply` puts back the checkpoint's (and the rest).
    """
    from stable_baselines3.common.callbacks import BaseCallback

    from .resume import apply

    class ExactResume(BaseCallback):
        def _on_training_start(self) -> None:
            self.pending = True

        def _on_rollout_start(self) -> None:
            if self.pending:
                apply(self.model, eval_env, state)
                self.pending = False

        def _on_step(self) -> bool:
            return True

    return ExactResume()


def _progress_callback(total: int, initial: int = 0):
    """A tqdm bar over the run's env steps, from ``initial`` (a resumed run's step)."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    class Progress(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, initial=initial, unit=" steps", mininterval=1.0)

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    return Progress()


def _learn(model: Any, steps: int, callbacks: list[Any], fresh: bool) -> dict[str, Any] | None:
    """``model.learn`` with ``callbacks``; ``None``, or the divergence that ended it.

    A learner whose weights became non-finite (SAC's log-std turned NaN on one seed of the
    first brachiation: docs/baselines.md) raises inside SB3; that is a result of the run, not
    a fault: ``{"at_step": env steps, "error": the message's first line}``. Any other error
    propagates. A progress bar is closed on an interrupt too, before the CLI's one line.
    """
    from stable_baselines3.common.callbacks import CallbackList

    try:
        model.learn(
            total_timesteps=steps, callback=CallbackList(callbacks), reset_num_timesteps=fresh
        )
    except (ValueError, RuntimeError) as e:
        if _weights_finite(model):
            raise
        return {"at_step": int(model.num_timesteps), "error": str(e).splitlines()[0][:300]}
    finally:
        for c in callbacks:
            if getattr(c, "bar", None) is not None:
                c.bar.close()
    return None


def _weights_finite(model: Any) -> bool:
    """Whether every parameter of the model's policy (and SAC's entropy coefficient) is finite."""
    import torch

    tensors = list(model.policy.parameters())
    log_ent = getattr(model, "log_ent_coef", None)
    if isinstance(log_ent, torch.Tensor):
        tensors.append(log_ent)
    return all(bool(torch.isfinite(t).all()) for t in tensors)


def train(config: BaselineConfig, out: str | Path) -> BaselineResult:
    """Train, evaluate and save one agent into the folder ``out`` (see the module docstring).

    Args:
        config: The run.
        out: Folder to write into (created; its files are overwritten).

    Returns:
        The run's measurements; ``result.to_dict()`` is the ``results.json`` record.
    """
    import torch
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import VecNormalize

    from .checkpoint import read_state, restore_files

    torch.set_num_threads(config.torch_threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "curve.csv").unlink(missing_ok=True)
    task = config.task_spec
    pretraining = None
    hp = load_hyperparams(config.algo, config.task_spec, config.config_file)
    hp.update(config.overrides)
    identity = run_identity(config, hp)
    ckpt = None if config.checkpoint_dir is None else Path(config.checkpoint_dir)
    resume = None if ckpt is None else read_state(ckpt)
    if resume is not None and resume["identity"] != identity:
        raise ValueError(
            f"checkpoint {str(ckpt)!r} belongs to another run (config or hyperparameters differ); "
            "remove it to start this one afresh"
        )
    if resume is not None:
        assert ckpt is not None
        restore_files(ckpt, out, int(resume["callback"]["num_timesteps"]))
    if config.from_nominal is not None:
        src = load_agent(config.from_nominal)
        if src.spec.model != "nominal" or src.spec.task != task or src.spec.algo != config.algo:
            raise ValueError(
                f"--from-nominal {config.from_nominal}: need a {config.algo} agent trained on the "
                f"nominal model on {task.label}, got {src.spec.algo} on {src.spec.model} / "
                f"{src.spec.task.label}"
            )
        spec = replace(src.spec, model="true", mass_change=config.mass_change, plant=config.plant)
        pretraining = _pretraining_record(Path(config.from_nominal))
        src.env.close()
    else:
        wrappers = hp.get("env_wrapper") or []
        wrapper_names(wrappers)  # validate
        if not config.helpers:
            wrappers, hp["normalize"] = [], False
        wrappers = _with_gamma(wrappers, float(hp.get("gamma", 0.99)))
        spec = AgentSpec(
            config.algo,
            task,
            config.model,
            config.mass_change if config.model == "true" else None,
            wrappers,
            _normalize_kwargs(hp.get("normalize")),
            config.plant,
        )
    timesteps = int(config.timesteps or float(hp["n_timesteps"]))
    n_envs = int(hp.get("n_envs", 1))
    # eval_freq is not a zoo key: --eval-freq, an override, or 20 evaluations per run
    eval_freq = int(config.eval_freq or hp.get("eval_freq", max(1, timesteps // 20)))

    venv = make_vec_env(spec, n_envs, monitor_dir=out / "monitor", vec_env=config.vec_env)
    eval_env = make_vec_env(spec, 1)
    eval_env.seed(config.seed + EVAL_SEED_OFFSET)  # a noisy plant's evaluations repeat too
    if spec.normalize is not None:
        if resume is not None and ckpt is not None and (ckpt / "vecnormalize.npz").exists():
            venv = load_normalization(ckpt / "vecnormalize.npz", venv, training=True)
        elif config.from_nominal is not None:
            venv = load_normalization(Path(src.path) / "vecnormalize.npz", venv, training=True)
        else:
            venv = VecNormalize(venv, gamma=float(hp.get("gamma", 0.99)), **spec.normalize)
        eval_env = VecNormalize(
            eval_env, training=False, **{**spec.normalize, "norm_reward": False}
        )
    cls = algo_class(config.algo)
    n_actions = int(venv.action_space.shape[0])
    if config.from_nominal is not None:  # rebuilt from JSON and tensors (no unpickling)
        model = rebuild_model(
            Path(src.path), config.algo, src.hyperparams, venv, training=True, seed=config.seed
        )
        if hasattr(model, "learning_starts"):
            model.learning_starts = 0  # the replay buffer starts empty: act with the policy
    else:
        kw = algo_kwargs(config.algo, hp, n_actions)
        model = cls(hp.get("policy", "MlpPolicy"), venv, seed=config.seed, device="cpu", **kw)
    exact = None
    if resume is not None and ckpt is not None:
        exact = _load_checkpoint(ckpt, model, eval_env)
    logger = configure(str(out / "logs"), ["csv"])
    model.set_logger(logger)
    try:
        t0 = time.perf_counter()
        cb = _curve_callback(
            eval_env, max(1, eval_freq // n_envs), config.n_eval_episodes, out / "curve.csv", t0
        )
        cb.init_callback(model)
        if resume is None:
            cb.add_point(_evaluate_now(model, venv, eval_env, config.n_eval_episodes))  # step 0
        else:
            _restore_curve(cb, resume["callback"], exact is not None, ckpt)
        bar = [_progress_callback(timesteps, int(model.num_timesteps))] if config.progress else []
        # the resume state first: it must be back before any other callback sees the rollout
        first = [] if exact is None else [_exact_resume_callback(exact, eval_env)]
        callbacks = [*first, cb, *bar]
        if ckpt is not None:
            freq = config.checkpoint_freq or max(1, timesteps // 10)
            callbacks.append(_checkpoint_callback(ckpt, freq, identity, cb, out, eval_env))
        diverged = _learn(
            model, max(0, timesteps - int(model.num_timesteps)), callbacks, resume is None
        )
        wall = time.perf_counter() - cb._t0
        if diverged is None:
            final = _evaluate_now(model, venv, eval_env, config.n_eval_episodes)
            cb.add_point(final)
            _save_agent(out / "agent", model, venv, spec, hp)
        else:  # the last evaluation stands; no agent to save
            final = _last_evaluation(cb.curve[-1], config.n_eval_episodes)
            diverged["last_evaluation_at_step"] = int(cb.curve[-1].env_steps)
    finally:  # also when training is interrupted: the Monitor CSVs and SB3's log get closed
        venv.close()
        eval_env.close()
        logger.close()  # SB3 leaves progress.csv open otherwise
    return BaselineResult(
        config=config,
        hyperparams=dict(hp),
        agent=spec,
        timesteps=int(model.num_timesteps),
        curve=cb.curve,
        final=final,
        train_episodes=cb.episodes,
        first_success=cb.first_success,
        best_train_distance_m=cb.best_distance if math.isfinite(cb.best_distance) else None,
        eval_env_steps=cb.eval_steps,
        wall_time_s=wall,
        pretraining=pretraining,
        versions=package_versions(),
        resumed_at=cb.resumed_at,
        resumed_exactly=cb.resumed_exactly,
        diverged=diverged,
    )


def _restore_curve(cb: Any, state: dict[str, Any], exact: bool, ckpt: Path | None) -> None:
    """The curve callback continued from a checkpoint's state (``ArtifactError`` if unfit)."""
    try:
        cb.restore(state, exact)
    except (KeyError, TypeError, ValueError, OverflowError, AttributeError) as e:
        msg = " ".join(repr(e).split())[:300]
        raise ArtifactError(
            f"checkpoint {str(ckpt)!r}: its state.json does not fit the run: {msg}"
        ) from None


def _load_checkpoint(ckpt: Path, model: Any, eval_env: Any) -> dict[str, Any] | None:
    """Restore ``model`` from the checkpoint ``ckpt``; its resume state, if it has one.

    The resume state is applied here already, before any training: a state that does not fit
    is refused before any work, and ``learn`` starts from the episodes in progress (the
    model has the last observation). It is applied once more at the first rollout start
    (:func:`_exact_resume_callback`), after SB3's draws there.

    Raises:
        ArtifactError: a checkpoint or resume state that does not fit the run.
    """
    from .checkpoint import load_checkpoint, read_resume
    from .resume import apply, fits

    load_checkpoint(ckpt, model)
    exact = read_resume(ckpt)
    if exact is not None and not fits(model, exact):
        warnings.warn(
            f"checkpoint {str(ckpt)!r} was written with other training envs (--vec-env); "
            "the run resumes from it as a continued run, not exactly",
            stacklevel=2,
        )
        return None
    if exact is not None:
        apply(model, eval_env, exact)
    return exact


def _save_agent(
    agent_dir: Path, model: Any, venv: Any, spec: AgentSpec, hp: dict[str, Any]
) -> None:
    """Write the agent folder that :func:`load_agent` rebuilds the agent from.

    SB3's ``model.zip``, the normalisation (the ``.npz`` read back, SB3's ``.pkl`` for SB3
    users) and ``agent.json``.
    """
    agent_dir.mkdir(exist_ok=True)
    model.save(str(agent_dir / "model.zip"))
    if spec.normalize is not None:
        venv.save(str(agent_dir / "vecnormalize.pkl"))  # SB3's pickle, for SB3 users
        save_normalization(venv, agent_dir / "vecnormalize.npz")  # what load_agent reads
    meta = {**spec.to_dict(), "hyperparams": _jsonable_hp(hp)}
    (agent_dir / "agent.json").write_text(json.dumps(meta, indent=2))


def _last_evaluation(point: CurvePoint, episodes: int) -> Evaluation:
    """The curve's last evaluation as the final one of a run whose learner diverged.

    ``per_episode`` is empty: the episodes are not run again.
    """
    return Evaluation(
        episodes=episodes, success_rate=point.success_rate,
        final_distance_m=point.final_distance_m, min_distance_m=point.min_distance_m,
        J=point.J, env_steps=0, per_episode=[],
    )  # fmt: skip


def _jsonable_hp(hp: dict[str, Any]) -> dict[str, Any]:
    """The zoo entry as JSON (schedules and tuples as the YAML spells them)."""
    out: dict[str, Any] = {}
    for k, v in hp.items():
        out[k] = (
            repr(v) if isinstance(v, LinearSchedule) else (list(v) if isinstance(v, tuple) else v)
        )
    return out


def _with_gamma(wrappers: list[Any], gamma: float) -> list[Any]:
    """The helpers as ``{flag name: kwargs}``, the shaping's γ the learner's (policy invariance)."""
    out: list[Any] = []
    for name, kwargs in _entries(wrappers):
        if name == "potential_shaping":
            kwargs = {**kwargs, "gamma": gamma}
        out.append({name: kwargs} if kwargs else name)
    return out


def _evaluate_now(model: Any, venv: Any, eval_env: Any, n: int) -> Evaluation:
    from stable_baselines3.common.vec_env import sync_envs_normalization

    if model.get_vec_normalize_env() is not None:
        sync_envs_normalization(venv, eval_env)
    return evaluate_agent(model, eval_env, n)


def _pretraining_record(src: Path) -> dict[str, Any]:
    import json

    rec: dict[str, Any] = {"from": str(src)}
    res = src / "results.json"
    if res.exists():
        d = json.loads(res.read_text())
        rec.update(
            nominal_steps=d.get("timesteps"),
            nominal_episodes=d.get("train_episodes"),
            nominal_wall_time_s=d.get("wall_time_s"),
            nominal_final=d.get("final"),
        )
    return rec
