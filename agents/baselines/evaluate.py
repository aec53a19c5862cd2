"""Evaluate and reload trained SB3 agents on their task, scored by the env's own cost J.

A saved agent is a folder with ``model.zip`` (SB3), ``vecnormalize.npz`` (the ``VecNormalize``
statistics, when the agent was trained with them; ``vecnormalize.pkl`` beside it is SB3's own
pickle, written for SB3 users and never read here) and ``agent.json`` (what the env around it
was: task, plant, helper wrappers, and the hyperparameters the algorithm is rebuilt from),
written by :func:`agents.baselines.train.train`. :func:`load_agent` never unpickles.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .tasks import TaskSpec, make_task_env

__all__ = [
    "AgentSpec",
    "Evaluation",
    "LoadedAgent",
    "make_vec_env",
    "evaluate_agent",
    "load_agent",
    "agent_folder",
    "rebuild_model",
    "save_normalization",
    "load_normalization",
    "ALGO_NAMES",
    "VEC_ENVS",
    "algo_class",
]

ALGO_NAMES: tuple[str, ...] = ("ppo", "sac", "td3", "tqc")
#: SB3 ``VecEnv`` kinds of :func:`make_vec_env`: ``DummyVecEnv``, ``SubprocVecEnv`` or the
#: batched :class:`agents.baselines.vec_env.BatchedTaskVecEnv` (the same numbers, one
#: compiled step for all rows).
VEC_ENVS: tuple[str, ...] = ("dummy", "subproc", "batched")


def algo_class(algo: str) -> Any:
    """The class of ``"ppo"``, ``"sac"``, ``"td3"`` (stable-baselines3) or ``"tqc"`` (sb3-contrib).

    Raises:
        ValueError: An unknown name, or ``"tqc"`` without sb3-contrib (the ``rl`` extra).
    """
    from stable_baselines3 import PPO, SAC, TD3

    if algo == "tqc":
        try:
            from sb3_contrib import TQC
        except ImportError:
            raise ValueError("algo 'tqc' needs sb3-contrib: pip install -e '.[rl]'") from None
        return TQC
    classes = {"ppo": PPO, "sac": SAC, "td3": TD3}
    if algo not in classes:
        raise ValueError(f"algo must be one of {ALGO_NAMES}, got {algo!r}")
    return classes[algo]


@dataclass(frozen=True)
class AgentSpec:
    """Everything needed to rebuild the env a saved agent acts in (``agent.json``).

    Attributes:
        algo: One of :data:`ALGO_NAMES`.
        task: The task.
        model: Plant the agent was (last) trained on, ``"true"`` or ``"nominal"``.
        mass_change: Δm [kg] of the true plant, ``None`` for the registered one.
        env_wrapper: Helper wrappers (zoo-style list, see :mod:`agents.baselines.wrappers`).
        normalize: ``VecNormalize`` keyword arguments, ``None`` if not used.
        plant: The resolved plant spec of the true env (``None``: ``model`` and Δm).
    """

    algo: str
    task: TaskSpec
    model: str = "true"
    mass_change: float | None = None
    env_wrapper: list[Any] = field(default_factory=list)
    normalize: dict[str, Any] | None = None
    plant: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AgentSpec:
        """Inverse of :meth:`to_dict`."""
        t = dict(d["task"])
        t["bars"] = tuple(t["bars"])
        return cls(
            algo=d["algo"],
            task=TaskSpec(**t),
            model=d["model"],
            mass_change=d.get("mass_change"),
            env_wrapper=list(d.get("env_wrapper", [])),
            normalize=d.get("normalize"),
            plant=d.get("plant"),
        )


def make_vec_env(
    spec: AgentSpec,
    n_envs: int = 1,
    model: str | None = None,
    monitor_dir: Path | None = None,
    vec_env: str = "dummy",
) -> Any:
    """A ``DummyVecEnv``/``SubprocVecEnv`` of ``n_envs`` task envs (Monitor inside the helpers).

    Args:
        spec: Task, plant and helpers.
        n_envs: Number of env copies.
        model: Plant override (``"true"``/``"nominal"``); default ``spec.model``.
        monitor_dir: Folder of the Monitor CSVs (``None``: not written).
        vec_env: ``"dummy"`` (one process), ``"subproc"`` (one process per env) or
            ``"batched"`` (one vector env, :mod:`agents.baselines.vec_env`).
    """
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if vec_env not in VEC_ENVS:
        raise ValueError(f"vec_env must be one of {VEC_ENVS}, got {vec_env!r}")
    plant = spec.model if model is None else model
    mass = spec.mass_change if plant == "true" else None
    spec_plant = spec.plant if plant == "true" else None
    if vec_env == "batched":
        from .tasks import env_id
        from .vec_env import BatchedTaskVecEnv

        kwargs: dict[str, Any] = {"plant": "nominal" if plant == "nominal" else "true"}
        if mass is not None:
            kwargs["mass_change"] = float(mass)
        if spec_plant is not None:
            kwargs = {"plant": dict(spec_plant)}
        env_id(plant)  # ValueError for an unknown model
        return BatchedTaskVecEnv(spec.task, n_envs, kwargs, spec.env_wrapper, monitor_dir)
    fns: list[Callable[[], Any]] = []
    for i in range(n_envs):
        path = None if monitor_dir is None else str(Path(monitor_dir) / f"env{i}")
        fns.append(_EnvFactory(spec.task, plant, mass, path, spec.env_wrapper, spec_plant))
    cls = DummyVecEnv if vec_env == "dummy" else SubprocVecEnv
    return cls(fns)


@dataclass(frozen=True)
class _EnvFactory:
    """Picklable env constructor (``SubprocVecEnv`` sends it to its workers)."""

    task: TaskSpec
    model: str
    mass_change: float | None
    monitor_file: str | None
    wrappers: list[Any]
    plant: dict[str, Any] | None = None

    def __call__(self) -> Any:
        import brachiation_env  # noqa: F401 (registers the ids in a fresh process)

        return make_task_env(
            self.task, self.model, self.mass_change, self.monitor_file, list(self.wrappers),
            self.plant,
        )  # fmt: skip


@dataclass(frozen=True)
class Evaluation:
    """Deterministic-policy episodes on a task, scored by the env's own cost.

    Attributes:
        episodes: Number of episodes.
        success_rate: Fraction of episodes in which every grasp was within ε_T = 0.04 m.
        final_distance_m: Mean gripper-to-bar distance [m] at the last grasp (or the end).
        min_distance_m: Mean closest approach [m] to the bar of the phase the episode ended in.
        J: Mean cost J = −(the env's episode return).
        env_steps: Env steps the evaluation took.
        per_episode: One dict per episode (``J``, ``is_success``, distances, ``length``).
    """

    episodes: int
    success_rate: float
    final_distance_m: float
    min_distance_m: float
    J: float
    env_steps: int
    per_episode: list[dict[str, Any]]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return asdict(self)


def evaluate_agent(
    model: Any, venv: Any, n_episodes: int = 1, deterministic: bool = True
) -> Evaluation:
    """Run ``n_episodes`` with SB3's ``evaluate_policy`` and collect the task's statistics.

    The episode return comes from the ``Monitor`` inside the helper wrappers, i.e. the env's
    own reward (``−J``), whatever shaping the agent was trained with.

    Args:
        model: A stable-baselines3 model.
        venv: Its evaluation ``VecEnv`` (``VecNormalize`` with ``training=False`` if used).
        n_episodes: Episodes (the env and a deterministic policy are deterministic, so one
            episode already is the evaluation; more only repeat it).
        deterministic: Use the policy's mean action.
    """
    from stable_baselines3.common.evaluation import evaluate_policy

    if isinstance(n_episodes, bool) or not isinstance(n_episodes, int) or n_episodes < 1:
        raise ValueError(f"n_episodes must be an int >= 1, got {n_episodes!r}")
    stats: list[dict[str, Any]] = []

    def collect(locals_: dict[str, Any], _globals: dict[str, Any]) -> None:
        if locals_["done"] and "episode" in locals_["info"]:
            info = locals_["info"]
            stats.append(_episode_record(info))

    returns, lengths = evaluate_policy(
        model,
        venv,
        n_eval_episodes=n_episodes,
        deterministic=deterministic,
        return_episode_rewards=True,
        callback=collect,
    )
    return summarise_episodes(stats, int(np.sum(lengths)))


def _episode_record(info: dict[str, Any]) -> dict[str, Any]:
    ep = info["episode"]
    return {
        "J": -float(ep["r"]),
        "length": int(ep["l"]),
        "is_success": bool(info["is_success"]),
        "final_distance_m": float(info["final_distance_m"]),
        "min_distance_m": float(info["min_distance_m"]),
        "phases_grasped": int(info["phases_grasped"]),
        "grasp_distances_m": [float(g) for g in info.get("grasp_distances_m", [])],
    }


def summarise_episodes(stats: list[dict[str, Any]], env_steps: int) -> Evaluation:
    """Means over episode records (see :class:`Evaluation`)."""
    if not stats:
        raise ValueError("no finished episode to summarise")

    def mean(key: str) -> float:
        v = float(np.mean([s[key] for s in stats]))
        return v if math.isfinite(v) else float(np.finfo(float).max)

    return Evaluation(
        episodes=len(stats),
        success_rate=mean("is_success"),
        final_distance_m=mean("final_distance_m"),
        min_distance_m=mean("min_distance_m"),
        J=mean("J"),
        env_steps=env_steps,
        per_episode=stats,
    )


@dataclass
class LoadedAgent:
    """A saved agent and its evaluation env (statistics frozen)."""

    model: Any
    env: Any
    spec: AgentSpec
    path: Path
    hyperparams: dict[str, Any] = field(default_factory=dict)

    def evaluate(self, n_episodes: int = 1) -> Evaluation:
        """Deterministic evaluation on the env the agent was saved with."""
        return evaluate_agent(self.model, self.env, n_episodes)


#: Members SB3's ``model.zip`` may hold; only the ``.pth`` tensors are read (weights only).
_ZIP_MEMBERS = ("data", "_stable_baselines3_version", "system_info.txt", "pytorch_variables.pth")


def agent_folder(path: str | Path) -> Path:
    """The folder holding a saved agent's ``agent.json``: ``path`` or its ``agent/``.

    ``path`` may be the agent folder or the run folder of ``brachiation baseline``. Looked at through :func:`agents.artifacts.probe` (a name that cannot be looked at is a
    ``ValueError``); the folder is returned whether or not it holds a saved agent.
    """
    from agents.artifacts import probe

    path = Path(path)
    if probe(path / "agent.json") != "file" and probe(path / "agent" / "agent.json") == "file":
        return path / "agent"
    return path


def load_agent(
    path: str | Path, model: str | None = None, training: bool = False, seed: int | None = None
) -> LoadedAgent:
    """Load a saved agent without unpickling anything, with a fresh env.

    SB3's own ``load`` unpickles the ``:serialized:`` entries of ``model.zip`` and
    ``VecNormalize.load`` a pickle: a crafted file runs code. Here the algorithm is rebuilt from
    the hyperparameters in ``agent.json`` (JSON) and the env, then only the network tensors are
    read from ``model.zip`` (``torch.load(weights_only=True)``, SB3's ``set_parameters``); the
    normalisation statistics come from ``vecnormalize.npz`` through the checked reader.

    Args:
        path: The run folder (``brachiation baseline --out``) or its ``agent`` subfolder.
        model: Plant to evaluate on (``"true"``/``"nominal"``); default the one it trained on.
        training: Keep the statistics updating and the reward normalised (fine-tuning).
        seed: Seed of the rebuilt algorithm (fine-tuning).

    Raises:
        FileNotFoundError: No ``agent.json``/``model.zip`` in the folder.
        ArtifactError: A malformed ``agent.json`` or statistics file, a zip with unexpected
            members, tensors that do not fit the rebuilt networks, or an agent saved without
            its hyperparameters (an older format: its pickles are not read).
    """
    from agents.artifacts import ArtifactError, probe, read_json_file

    from .hyperparams import check_hyperparams

    path = agent_folder(path)
    if probe(path / "agent.json") != "file" or probe(path / "model.zip") != "file":
        raise FileNotFoundError(f"{path} holds no saved agent (agent.json and model.zip)")
    meta = read_json_file(path / "agent.json", "agent file")
    where = f"agent file {str(path / 'agent.json')!r}"
    try:
        spec = AgentSpec.from_dict(meta)
        hp = dict(meta["hyperparams"])
        check_hyperparams(spec.algo, hp)
    except KeyError as e:
        raise ArtifactError(
            f"{where} lacks {e}; an agent saved without its hyperparameters (older format) is "
            "not loaded, since SB3's own loader would unpickle its files"
        ) from None
    except (TypeError, ValueError) as e:
        raise ArtifactError(f"{where} is not a valid agent: {e}") from None
    _check_zip(path / "model.zip")
    venv = make_vec_env(spec, 1, model=model)
    if spec.normalize is not None:
        venv = load_normalization(path / "vecnormalize.npz", venv, training)
    agent = rebuild_model(path, spec.algo, hp, venv, training, seed)
    return LoadedAgent(agent, venv, spec, path, hp)


def rebuild_model(
    path: Path, algo: str, hp: dict[str, Any], venv: Any, training: bool, seed: int | None
) -> Any:
    """The algorithm built from ``hp`` on ``venv``, its tensors read from ``path/model.zip``."""
    from agents.artifacts import ArtifactError

    from .hyperparams import algo_kwargs

    n_actions = int(venv.action_space.shape[0])
    cls = algo_class(algo)
    kw = algo_kwargs(algo, hp, n_actions)
    import inspect

    if not training and "buffer_size" in inspect.signature(cls.__init__).parameters:
        kw["buffer_size"] = 1  # evaluation only: no replay memory
    model = cls(hp.get("policy", "MlpPolicy"), venv, device="cpu", seed=seed, **kw)
    try:
        model.set_parameters(str(path / "model.zip"), exact_match=True, device="cpu")
    except (RuntimeError, ValueError, KeyError) as e:
        msg = " ".join(str(e).split())[:300]
        raise ArtifactError(
            f"{str(path / 'model.zip')!r} does not fit the {algo} networks of its agent.json: {msg}"
        ) from None
    return model


def _check_zip(path: Path) -> None:
    """``model.zip``: a zip whose members are SB3's (tensors are then read weights-only)."""
    import zipfile

    from agents.artifacts import MAX_BYTES, ArtifactError

    if not zipfile.is_zipfile(path):
        raise ArtifactError(f"{str(path)!r} is not an SB3 model (zip) file")
    with zipfile.ZipFile(path) as z:
        infos = z.infolist()
    bad = [
        i.filename for i in infos if not (i.filename in _ZIP_MEMBERS or i.filename.endswith(".pth"))
    ]
    if bad:
        raise ArtifactError(f"{str(path)!r} holds unexpected members {bad}")
    if sum(i.file_size for i in infos) > MAX_BYTES:
        raise ArtifactError(f"{str(path)!r} declares more than {MAX_BYTES} uncompressed bytes")


#: ``vecnormalize.npz``: the statistics of SB3's ``VecNormalize`` without its pickle.
_NORM_SCALARS = ("clip_obs", "clip_reward", "gamma", "epsilon")


def save_normalization(venv: Any, path: Path) -> None:
    """Write a ``VecNormalize``'s statistics and settings to ``path`` (``.npz``, no pickle)."""
    scalars: dict[str, Any] = {k: np.array(float(getattr(venv, k))) for k in _NORM_SCALARS}
    np.savez(
        path,
        format=np.array("agents.baselines.vecnormalize"), format_version=np.array(1),
        obs_mean=venv.obs_rms.mean, obs_var=venv.obs_rms.var, obs_count=np.array(venv.obs_rms.count),
        ret_mean=np.asarray(venv.ret_rms.mean, dtype=float).reshape(()),
        ret_var=np.asarray(venv.ret_rms.var, dtype=float).reshape(()),
        ret_count=np.array(venv.ret_rms.count),
        norm_obs=np.array(bool(venv.norm_obs)), norm_reward=np.array(bool(venv.norm_reward)),
        **scalars,
    )  # fmt: skip


def load_normalization(path: Path, venv: Any, training: bool = False) -> Any:
    """``venv`` wrapped in a ``VecNormalize`` with the statistics of ``path`` (checked)."""
    from stable_baselines3.common.vec_env import VecNormalize

    from agents.artifacts import ArtifactError, NpzReader

    n_obs = int(np.prod(venv.observation_space.shape))
    with NpzReader(path, "normalisation statistics") as f:
        if f.scalar("format", "U") != "agents.baselines.vecnormalize":
            raise ArtifactError(f"{str(path)!r} is not a normalisation statistics file")
        obs_mean = f.array("obs_mean", "f", (n_obs,))
        obs_var = f.array("obs_var", "f", (n_obs,))
        counts = [f.scalar(k, "f", 0.0) for k in ("obs_count", "ret_count")]
        ret = [f.array(k, "f", ()) for k in ("ret_mean", "ret_var")]
        flags = [bool(f.scalar(k, "b", 0, 1)) for k in ("norm_obs", "norm_reward")]
        scal = {k: f.scalar(k, "f", 0.0) for k in _NORM_SCALARS}
    if np.any(obs_var < 0) or ret[1] < 0 or not 0 < scal["gamma"] <= 1 or scal["epsilon"] <= 0:
        raise ArtifactError(f"{str(path)!r}: variances must be >= 0, gamma in (0, 1], epsilon > 0")
    vn = VecNormalize(venv, training=training, norm_obs=flags[0], norm_reward=flags[1], **scal)
    rms: Any = vn.obs_rms  # a RunningMeanStd for a Box observation space
    rms.mean, rms.var, rms.count = obs_mean, obs_var, counts[0]
    vn.ret_rms.mean, vn.ret_rms.var, vn.ret_rms.count = ret[0], ret[1], counts[1]
    if not training:
        vn.norm_reward = False
    return vn
