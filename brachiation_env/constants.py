"""The package's named constants, one home each (imported by the env, agents and the CLI).

Importing this module is cheap (no Gymnasium, no numba).
"""

from __future__ import annotations

from typing import Any, Literal, get_args

from .params import TABLE1_MASS_CHANGE

__all__ = [
    "ENV_ID",
    "NOMINAL_ENV_ID",
    "ENV_IDS",
    "TASK_ENV_IDS",
    "MAX_EPISODE_STEPS",
    "DEFAULT_MASS_CHANGE",
    "ModelName",
    "MODEL_NAMES",
]

#: The true plant (Table 1's right column: link 1 lighter by 0.15 kg).
ENV_ID = "brachiation_env/VSABrachiator-v0"
#: The nominal model (Table 1's left column).
NOMINAL_ENV_ID = "brachiation_env/VSABrachiatorNominal-v0"
#: Every registered id of the two plants.
ENV_IDS: tuple[str, ...] = (ENV_ID, NOMINAL_ENV_ID)
#: One id per task of the paper on the true plant: ``gymnasium.make(id)`` alone defines the
#: task for every episode (autoreset included): its bars (a lone phase ends at its own grasp),
#: the phase each episode starts in and its horizon (the planner's plus a margin).
TASK_ENV_IDS: dict[str, dict[str, Any]] = {
    "brachiation_env/VSABrachiatorSwingUp-v0": {"bars": (0.40,), "start_phase": 0, "time_limit": 4.5},
    "brachiation_env/VSABrachiatorBrachiation1-v0": {
        "bars": (0.40, 0.42), "start_phase": 1, "time_limit": 2.5,
    },
    "brachiation_env/VSABrachiatorBrachiation2-v0": {
        "bars": (0.40, 0.42, 0.46), "start_phase": 2, "time_limit": 2.5,
    },
    "brachiation_env/VSABrachiatorMulti-v0": {
        "bars": (0.40, 0.42, 0.46), "start_phase": 0, "time_limit": 6.0,
    },
}  # fmt: skip
#: Registered episode length in steps (``max_episode_steps``; 10 s at the default dt 0.01 s).
MAX_EPISODE_STEPS = 1000
#: Default Δm [kg] of the true plant (Table 1's right column).
DEFAULT_MASS_CHANGE = TABLE1_MASS_CHANGE

#: Which model a planner plans on or a plant runs: Table 1's true or nominal column.
ModelName = Literal["true", "nominal"]
MODEL_NAMES: tuple[str, ...] = get_args(ModelName)
