"""The zoo-format hyperparameter files: reading, checking and turning them into SB3 arguments.

``agents/baselines/configs/<algo>.yml`` (and ``configs/tuned/<algo>.yml``) are files in
rl-baselines3-zoo's own format that the zoo runs as they are: one entry per registered task id
(``n_timesteps``, ``policy``, ``n_envs``, ``normalize``, ``env_wrapper`` as importable paths,
TD3's ``noise_type``/``noise_std``, ``lin_<x>`` schedules, then the algorithm's own keyword
arguments). Their origins: docs/baselines.md.
"""

from __future__ import annotations

import copy
import math
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from agents.artifacts import probe, shown

from .evaluate import ALGO_NAMES, algo_class
from .tasks import TaskSpec, task_env_id, task_spec
from .wrappers import wrapper_names

#: Largest training budget, evaluation interval or checkpoint interval [env steps] a config
#: accepts (PPO's 1e9 steps take about three days on one core here: docs/baselines.md).
MAX_TIMESTEPS = 10**9
_ZOO_KEYS = ("n_timesteps", "policy", "n_envs", "normalize", "env_wrapper", "eval_freq")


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


def count(hp: dict[str, Any], key: str, default: int) -> int:
    """A whole-number zoo key (``n_timesteps``, ``n_envs``, ``eval_freq``) as an int.

    Also from the numeric text :func:`check_hyperparams` accepts for these keys: YAML reads
    ``1e4`` (no dot) as the string "1e4", which ``int()`` refuses.
    """
    return int(float(hp.get(key, default)))


class LinearSchedule:
    """Zoo's ``lin_<x>``: the value falls linearly from ``x`` to 0 over training."""

    def __init__(self, initial: float) -> None:
        self.initial = float(initial)

    def __call__(self, progress_remaining: float) -> float:
        """The value at SB3's ``progress_remaining`` (1 at the start, 0 at the end)."""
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


def _jsonable_hp(hp: dict[str, Any]) -> dict[str, Any]:
    """The zoo entry as JSON (schedules and tuples as the YAML spells them)."""
    out: dict[str, Any] = {}
    for k, v in hp.items():
        out[k] = (
            repr(v) if isinstance(v, LinearSchedule) else (list(v) if isinstance(v, tuple) else v)
        )
    return out
