"""The package's named constants, one home each (imported by the env, agents and the CLI).

Importing this module is cheap (no Gymnasium, no numba).
"""

from __future__ import annotations

from typing import Literal, get_args

from .params import TABLE1_MASS_CHANGE

__all__ = [
    "ENV_ID",
    "NOMINAL_ENV_ID",
    "ENV_IDS",
    "MAX_EPISODE_STEPS",
    "DEFAULT_MASS_CHANGE",
    "ModelName",
    "MODEL_NAMES",
]

#: The true plant (Table 1's right column: link 1 lighter by 0.15 kg).
ENV_ID = "brachiation_env/VSABrachiator-v0"
#: The nominal model (Table 1's left column).
NOMINAL_ENV_ID = "brachiation_env/VSABrachiatorNominal-v0"
#: Every registered id.
ENV_IDS: tuple[str, ...] = (ENV_ID, NOMINAL_ENV_ID)
#: Registered episode length in steps (``max_episode_steps``; 10 s at the default dt 0.01 s).
MAX_EPISODE_STEPS = 1000
#: Default Δm [kg] of the true plant (Table 1's right column).
DEFAULT_MASS_CHANGE = TABLE1_MASS_CHANGE

#: Which model a planner plans on or a plant runs: Table 1's true or nominal column.
ModelName = Literal["true", "nominal"]
MODEL_NAMES: tuple[str, ...] = get_args(ModelName)
