"""The robustness benchmark's grid for the brachiator: criteria as lists of plant specs, and its job.

Every plant is a spec on the nominal model (:mod:`brachiation_env.plant`); a controller built
on the nominal model meets one discrepancy at a time. The criteria and their ranges (the
default grid; ``quick``: the reduced one of :func:`criteria`), after double_pendulum's
benchmark (docs/robustness.md):

1. ``model``: each parameter on its own — mass, inertia, COM of both links, viscous damping of
   both joints, κ, B, C, r_d, each servo's bandwidth — at 0.75, 0.875, 1, 1.125, 1.25 × nominal;
   Coulomb friction of each joint at 0, 0.0125, ..., 0.05 N m (quick: the ends and nominal);
2. ``sensor noise``: std 1e-3, 3e-3, 1e-2, 3e-2, 1e-1 (rad, rad/s) on every state entry, 10
   seeded repetitions per level (quick: 3e-3 and 1e-1);
3. ``command noise``: std 0.02, 0.04, 0.08, 0.16, 0.32 rad on both commands, 10 repetitions
   per level (quick: 0.04 and 0.32);
4. ``delay``: 0 … 4 control periods (quick: 0, 2, 4);
5. ``servo response``: both bandwidths at 1, 0.875, 0.75, 0.625, 0.5 × nominal (quick: 1,
   0.75, 0.5);
6. ``perturbations``: 2 torque pulses per episode of 0.05 s, |τ| in [0.2, 1.0] N m on each
   joint, 20 seeded episodes (quick: 5);
7. ``drift``: joint Coulomb friction rising 5 % per episode from 0.02 N m; scored on three
   episodes after the learner's last (learning controllers only; not in ``quick``).

A job (:class:`RobustnessJob`, run by :func:`run_job`) is one controller prepared on one plant
and scored on its episodes; jobs that are the same plant (the nominal point of every
parameter) are run once.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.brachiation.controllers import TASKS, Controller
from brachiation_env.plant import Plant

__all__ = [
    "CRITERIA",
    "REPEATED",
    "MODEL_PARAMETERS",
    "ScoredPlant",
    "criteria",
    "episode_seed",
    "RobustnessJob",
    "run_job",
    "STRICT_M",
]

CRITERIA = (
    "model", "sensor noise", "command noise", "delay", "servo response", "perturbations", "drift",
)  # fmt: skip
#: Criteria scored by the > 50 % rule per level (agents.benchmark).
REPEATED = ("sensor noise", "command noise")
#: The stricter tolerance reported beside ε_T [m].
STRICT_M = 0.005

_NOMINAL = Plant.from_spec({"base": "nominal"}).spec()
#: Scaled parameters of the model criterion: (label, key, entry of a vector key or None).
MODEL_PARAMETERS: tuple[tuple[str, str, int | None], ...] = tuple(
    (f"{link}.{p}", f"{link}.{p}", None)
    for link in ("link1", "link2")
    for p in ("mass", "inertia", "com", "damping")
) + (
    ("maccepa.spring_constant", "maccepa.spring_constant", None),
    ("maccepa.lever_length", "maccepa.lever_length", None),
    ("maccepa.pin_displacement", "maccepa.pin_displacement", None),
    ("maccepa.drum_radius", "maccepa.drum_radius", None),
    ("servo1.bandwidth", "servo.bandwidth", 0),
    ("servo2.bandwidth", "servo.bandwidth", 1),
)
_COULOMB = ("link1.coulomb", "link2.coulomb")
REPETITIONS = 10
#: Joint friction rising 5 % per episode from 0.02 N m (1.95x after 19 episodes).
DRIFT_SPEC: dict[str, Any] = {
    "link1.coulomb": 0.02,
    "link2.coulomb": 0.02,
    "drift": [
        {"key": "link1.coulomb", "schedule": "linear", "rate": 0.05},
        {"key": "link2.coulomb", "schedule": "linear", "rate": 0.05},
    ],
}
#: The drift criterion's scored episodes (the learner's 20 ran on drift episodes 0-19).
DRIFT_SCORED = (21, 22, 23)


@dataclass(frozen=True)
class ScoredPlant:
    """One plant of a criterion and the episodes it is scored on.

    Attributes:
        criterion: One of :data:`CRITERIA`.
        parameter: The swept key (``model``), else the criterion.
        level: The swept value (factor, absolute friction, std, periods).
        spec: The plant spec (on the nominal model).
        episodes: ``(repetition, drift episode index)`` of each scored episode.
    """

    criterion: str
    parameter: str
    level: float
    spec: dict[str, Any]
    episodes: tuple[tuple[int, int], ...] = ((0, 0),)


def _factors(quick: bool) -> tuple[float, ...]:
    return (0.75, 1.0, 1.25) if quick else (0.75, 0.875, 1.0, 1.125, 1.25)


def criteria(quick: bool = False, learners: bool = True) -> list[ScoredPlant]:
    """Every scored plant of the grid (module docstring); ``learners``: include ``drift``."""
    out: list[ScoredPlant] = []
    for label, key, entry in MODEL_PARAMETERS:
        for f in _factors(quick):
            spec: dict[str, Any]
            if entry is None:
                spec = {key: float(_NOMINAL[key]) * f}
            else:
                v = list(_NOMINAL[key])
                v[entry] = float(v[entry]) * f
                spec = {key: v}
            out.append(ScoredPlant("model", label, f, spec))
    for key in _COULOMB:
        for c in (0.0, 0.025, 0.05) if quick else (0.0, 0.0125, 0.025, 0.0375, 0.05):
            out.append(ScoredPlant("model", key, c, {key: c}))
    reps = tuple((r, 0) for r in range(REPETITIONS))
    for s in (3e-3, 1e-1) if quick else (1e-3, 3e-3, 1e-2, 3e-2, 1e-1):
        out.append(ScoredPlant("sensor noise", "sensor_noise", s, {"sensor_noise": [s] * 8}, reps))
    for s in (0.04, 0.32) if quick else (0.02, 0.04, 0.08, 0.16, 0.32):
        out.append(
            ScoredPlant("command noise", "command_noise", s, {"command_noise": [s, s]}, reps)
        )
    for d in (0, 2, 4) if quick else (0, 1, 2, 3, 4):
        out.append(ScoredPlant("delay", "delay_steps", d, {"delay_steps": d}))
    for f in (1.0, 0.75, 0.5) if quick else (1.0, 0.875, 0.75, 0.625, 0.5):
        out.append(
            ScoredPlant("servo response", "servo.bandwidth", f, {"scale": {"servo.bandwidth": f}})
        )
    pulses = {"perturbation.count": 2, "perturbation.width": 0.05,
              "perturbation.amplitude": [0.2, 1.0]}  # fmt: skip
    n_pulse = 5 if quick else 20
    out.append(
        ScoredPlant(
            "perturbations", "perturbation", 2, pulses, tuple((r, 0) for r in range(n_pulse))
        )
    )
    if learners and not quick:
        out.append(
            ScoredPlant("drift", "coulomb drift", 0.05, DRIFT_SPEC,
                        tuple((r, e) for r, e in enumerate(DRIFT_SCORED)))
        )  # fmt: skip
    return out


def episode_seed(seed: int, repetition: int) -> int:
    """The reset seed of a scored episode: a function of the run's seed and the repetition only.

    The same for every plant, so a deterministic plant's score does not depend on where in
    the grid it sits (and equal plants are one job).
    """
    return int(np.random.SeedSequence([int(seed), 1, int(repetition)]).generate_state(1)[0])


@dataclass(frozen=True)
class RobustnessJob:
    """One controller prepared on one plant and scored on its episodes (picklable).

    Attributes:
        controller: The controller (its class importable by worker processes).
        task: A key of :data:`agents.brachiation.controllers.TASKS`.
        spec: The plant spec as sorted JSON (a job's identity).
        episodes: ``(reset seed, drift episode index)`` of each scored episode.
        seed: The controller's seed (learning and planning).
    """

    controller: Controller
    task: str
    spec: str
    episodes: tuple[tuple[int, int], ...]
    seed: int

    @property
    def key(self) -> str:
        """A stable name of the job (controller, task, plant, episodes, seed)."""
        c = self.controller  # a dataclass controller: its settings are part of its identity
        ident = repr(c) if dataclasses.is_dataclass(c) else getattr(c, "name", type(c).__name__)
        text = json.dumps([ident, self.task, self.spec, self.episodes, self.seed])
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def run_job(job: RobustnessJob) -> dict[str, Any]:
    """Prepare the controller on the plant, then run the scored episodes (fresh env).

    Returns:
        ``{"episodes": [{grasp_distances_m, grasped, J, env_steps, seed, episode}],
        "train_env_steps", "info", "plant_spec" (resolved), "wall_time_s"}``.
    """
    t0 = time.perf_counter()
    task = TASKS[job.task]
    plant = Plant.from_spec(json.loads(job.spec))
    prepared = job.controller.prepare(task, plant, job.seed)
    env = task.make_env(plant)
    episodes = []
    for seed, e in job.episodes:
        out = prepared.policy.run_episode(env, seed, task.reset_options(e))
        episodes.append(
            {
                "seed": int(seed), "episode": int(e),
                "grasp_distances_m": [float(d) for d in out.grasp_distances_m],
                "grasped": bool(out.grasped), "J": float(out.J), "env_steps": int(out.env_steps),
            }
        )  # fmt: skip
    env.close()
    return {
        "episodes": episodes,
        "train_env_steps": int(prepared.train_env_steps),
        "info": prepared.info,
        "plant_spec": plant.spec(),
        "wall_time_s": time.perf_counter() - t0,
    }
