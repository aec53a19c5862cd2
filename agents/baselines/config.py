"""One baseline run's configuration (``brachiation baseline``), its identity and its label."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from brachiation_env.constants import MODEL_NAMES

from .evaluate import ALGO_NAMES, VEC_ENVS
from .hyperparams import MAX_TIMESTEPS, TUNED, _jsonable_hp
from .tasks import TASK_NAMES, TaskSpec, task_spec

#: Largest number of evaluation episodes per evaluation (each is a full episode).
MAX_EVAL_EPISODES = 1000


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
