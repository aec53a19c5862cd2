"""Train PPO, SAC, TD3 or TQC (stable-baselines3 / sb3-contrib as published) on a brachiation task.

The run's configuration: :mod:`agents.baselines.config`; its hyperparameters, from the
zoo-format files: :mod:`agents.baselines.hyperparams`; its callbacks (curve, checkpoints,
exact resume): :mod:`agents.baselines.callbacks`; what it measured:
:mod:`agents.baselines.records`. This module re-exports their public names.

:func:`train` writes into a run folder: ``agent/`` (``model.zip``, ``vecnormalize.pkl``,
``agent.json``), ``monitor/`` (SB3 ``Monitor`` CSVs of the training episodes), ``logs/``
(SB3's ``progress.csv``), ``curve.csv`` (the learning curve) and ``evaluations.npz``
(``EvalCallback``'s record); the caller writes ``results.json`` from the returned
:class:`BaselineResult`.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

from agents.artifacts import ArtifactError

from .callbacks import checkpoint_callback, curve_callback, exact_resume_callback, progress_callback
from .config import BaselineConfig, method_label, run_identity
from .evaluate import (
    AgentSpec,
    Evaluation,
    algo_class,
    evaluate_agent,
    load_agent,
    load_normalization,
    make_vec_env,
    rebuild_model,
    save_normalization,
)
from .hyperparams import (
    _jsonable_hp,
    _normalize_kwargs,
    algo_kwargs,
    check_hyperparams,
    config_path,
    count,
    load_hyperparams,
)
from .records import BaselineResult, CurvePoint, checkpoint_record, package_versions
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

#: The evaluation env's seed is the run's plus this (its draws, e.g. a noisy plant's, repeat;
#: apart from the training envs', which are seeded from the run's seed up).
EVAL_SEED_OFFSET = 1_000_000


@contextmanager
def _same_task_envs() -> Iterator[None]:
    """Silence SB3's "Training and eval env are not of the same type" for our runs.

    A run without helpers trains on the batched env (``BatchedTaskVecEnv``) and evaluates on
    a ``DummyVecEnv`` of the same task, deterministically, on purpose; ``EvalCallback``
    compares the two classes only, and warned on every such run.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Training and eval env are not of the same type")
        yield


def _learn(model: Any, steps: int, callbacks: list[Any], fresh: bool) -> dict[str, Any] | None:
    """``model.learn`` with ``callbacks``; ``None``, or the divergence that ended it.

    A learner whose weights became non-finite (SAC's log-std turned NaN on one seed of the
    first brachiation: docs/baselines.md) raises inside SB3; that is a result of the run, not
    a fault: ``{"at_step": env steps, "error": the message's first line}``. Any other error
    propagates. A progress bar is closed on an interrupt too, before the CLI's one line.
    """
    from stable_baselines3.common.callbacks import CallbackList

    try:
        with _same_task_envs():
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
    timesteps = config.timesteps or count(hp, "n_timesteps", 0)
    n_envs = count(hp, "n_envs", 1)
    # eval_freq is not a zoo key: --eval-freq, an override, or 20 evaluations per run
    eval_freq = config.eval_freq or count(hp, "eval_freq", max(1, timesteps // 20))

    # every env and the log are closed on the way out, also when the setup refuses (a
    # checkpoint that does not fit) or training is interrupted: the Monitor CSVs, SB3's log
    with ExitStack() as stack:
        venv = make_vec_env(spec, n_envs, monitor_dir=out / "monitor", vec_env=config.vec_env)
        stack.callback(venv.close)
        eval_env = make_vec_env(spec, 1)
        stack.callback(eval_env.close)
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
        stack.callback(logger.close)  # SB3 leaves progress.csv open otherwise
        model.set_logger(logger)
        t0 = time.perf_counter()
        cb = curve_callback(
            eval_env, max(1, eval_freq // n_envs), config.n_eval_episodes, out / "curve.csv", t0
        )
        with _same_task_envs():
            cb.init_callback(model)
        if resume is None:
            cb.add_point(_evaluate_now(model, venv, eval_env, config.n_eval_episodes))  # step 0
        else:
            _restore_curve(cb, resume["callback"], exact is not None, ckpt)
        bar = [progress_callback(timesteps, int(model.num_timesteps))] if config.progress else []
        # the resume state first: it must be back before any other callback sees the rollout
        first = [] if exact is None else [exact_resume_callback(exact, eval_env)]
        callbacks = [*first, cb, *bar]
        if ckpt is not None:
            freq = config.checkpoint_freq or max(1, timesteps // 10)
            callbacks.append(checkpoint_callback(ckpt, freq, identity, cb, out, eval_env))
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
    (:func:`exact_resume_callback`), after SB3's draws there.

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
