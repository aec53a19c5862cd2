"""Stable-Baselines3 baselines (PPO, SAC, TD3) on the registered brachiation envs and their cost.

Reaches the env only through its registered ids (:mod:`brachiation_env.constants`); the scored
cost is always the env's own (an episode's return is −J). Modules: :mod:`.tasks` (the tasks as
wrappers around ``gymnasium.make``), :mod:`.wrappers` (named optional RL helpers),
:mod:`.train`, :mod:`.evaluate`, :mod:`.sweep` (parallel runs: local processes or Ray) and the
zoo-style YAML hyperparameters in ``configs/``. Importing this package does not import SB3.
"""

from __future__ import annotations

from .tasks import GRASP_TOLERANCE_M, PAPER_BARS, TASK_NAMES, TaskSpec, make_task_env, task_spec

__all__ = [
    "GRASP_TOLERANCE_M",
    "PAPER_BARS",
    "TASK_NAMES",
    "TaskSpec",
    "make_task_env",
    "task_spec",
]
