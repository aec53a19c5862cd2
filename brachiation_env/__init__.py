"""VSA brachiating robot: physics, hybrid phases and Gymnasium environments.

Importing the package registers two environments by string entry point (cheap: the env
module is imported only by ``gymnasium.make``):

* ``brachiation_env/VSABrachiator-v0``: the *true* plant (link 1 lighter by 0.15 kg,
  Table 1's right column; ``plant=`` a :class:`brachiation_env.plant.Plant` or its spec, or
  ``mass_change``, overrides it);
* ``brachiation_env/VSABrachiatorNominal-v0``: the *nominal* model (Table 1, left columns);

and one id per task on the true plant (:data:`TASK_ENV_IDS`: ``...SwingUp-v0``,
``...Brachiation1-v0``, ``...Brachiation2-v0``, ``...Multi-v0``), whose bars, start phase and
horizon make ``gymnasium.make(id)`` alone the task for every episode (``reset`` without
options, autoreset of the vector envs, rl-zoo3). Every id has a vector entry point:
``gymnasium.make_vec(id, num_envs=N)`` returns the batched
:class:`brachiation_env.vector.BrachiationVectorEnv` (one compiled step for all N).
"""

from __future__ import annotations

import gymnasium as gym

from .constants import (
    DEFAULT_MASS_CHANGE,
    ENV_ID,
    ENV_IDS,
    MAX_EPISODE_STEPS,
    MODEL_NAMES,
    NOMINAL_ENV_ID,
    TASK_ENV_IDS,
)
from .params import (
    BrachiatorParams,
    CommandBox,
    LinkParams,
    MaccepaParams,
    RobotParams,
    ServoParams,
    nominal_params,
    true_params,
)
from .plant import Plant, resolve_plant

__all__ = [
    "DEFAULT_MASS_CHANGE",
    "ENV_ID",
    "ENV_IDS",
    "MAX_EPISODE_STEPS",
    "MODEL_NAMES",
    "NOMINAL_ENV_ID",
    "TASK_ENV_IDS",
    "BrachiatorParams",
    "Plant",
    "resolve_plant",
    "CommandBox",
    "LinkParams",
    "MaccepaParams",
    "RobotParams",
    "ServoParams",
    "nominal_params",
    "true_params",
]

#: The natively batched env (:mod:`brachiation_env.vector`) behind ``gymnasium.make_vec``.
VECTOR_ENTRY_POINT = "brachiation_env.vector:BrachiationVectorEnv"

if ENV_ID not in gym.registry:
    gym.register(
        id=ENV_ID,
        entry_point="brachiation_env.env:BrachiationEnv",
        vector_entry_point=VECTOR_ENTRY_POINT,
        max_episode_steps=MAX_EPISODE_STEPS,
        kwargs={"plant": "true"},
    )
if NOMINAL_ENV_ID not in gym.registry:
    gym.register(
        id=NOMINAL_ENV_ID,
        entry_point="brachiation_env.env:BrachiationEnv",
        vector_entry_point=VECTOR_ENTRY_POINT,
        max_episode_steps=MAX_EPISODE_STEPS,
        kwargs={"plant": "nominal"},
    )
for _id, _task in TASK_ENV_IDS.items():
    if _id not in gym.registry:
        gym.register(
            id=_id,
            entry_point="brachiation_env.env:BrachiationEnv",
            vector_entry_point=VECTOR_ENTRY_POINT,
            max_episode_steps=int(round(_task["time_limit"] / 0.01)),  # at the default dt
            kwargs={"plant": "true", **_task},
        )
