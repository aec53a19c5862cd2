"""Tasks of the SB3 baselines: the registered env, a start phase, bars, a horizon, episode statistics.

A task is the registered env (``gymnasium.make(ENV_ID or NOMINAL_ENV_ID, ...)``) with the keyword
arguments that make it one of the paper's movements, and a wrapper that starts every episode in
the task's first phase and reports what the comparison scores at the episode's end:

| task | phases | bars [m] | horizon | planner's horizon (README) |
|---|---|---|---|---|
| ``swing-up`` | 0 | (0.40,) | 4.5 s | 4.0 s (4.03 s with temporal optimisation) |
| ``brachiation`` (``phase=1``) | 1 | (0.40, 0.42) | 2.5 s | 2.2 s (2.44 s) |
| ``brachiation`` (``phase=2``) | 2 | (0.40, 0.42, 0.46) | 2.5 s | 2.2 s (2.45 s) |
| ``multi`` | 0, 1, 2 | (0.40, 0.42, 0.46) | 6.0 s | 5.38 s |

A lone brachiation needs the bars cut after its own bar: with the env's three default bars,
grasping the 0.42-m bar is an intermediate grasp, the env moves on to the next phase and charges
the terminal cost against the 0.46-m bar (docs/baselines.md). The horizons give the
agent a little more time than the planner's (the agent decides when to grasp).

Grasps are actions (``grasp="commanded"``, the env's default): ``action[2] > 0`` closes the free
gripper; a grasp within ε_T = 0.04 m succeeds. The scored cost is the env's own: an episode's
return is ``−J``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, get_args

import gymnasium as gym

import brachiation_env.constants as C
from brachiation_env.snapshots import check_keys, finite_float, snapshot_float

__all__ = [
    "TaskName",
    "TASK_NAMES",
    "PAPER_BARS",
    "GRASP_TOLERANCE_M",
    "EPISODE_KEYS",
    "TaskSpec",
    "task_spec",
    "env_id",
    "make_task_env",
    "TaskEpisode",
]

TaskName = Literal["swing-up", "brachiation", "multi"]
TASK_NAMES: tuple[str, ...] = get_args(TaskName)
#: The env's default ``bars`` (``BrachiationEnv`` docstring, Arguments table; paper §4).
PAPER_BARS: tuple[float, ...] = (0.40, 0.42, 0.46)
#: ε_T [m], the env's default ``grasp_tolerance`` (paper §4.1).
GRASP_TOLERANCE_M = 0.04
#: Scalar episode statistics :class:`TaskEpisode` puts into the last step's ``info`` (and
#: SB3's ``Monitor`` writes to its CSV).
EPISODE_KEYS = ("is_success", "final_distance_m", "min_distance_m", "phases_grasped")

_HORIZON_S = {"swing-up": 4.5, "brachiation": 2.5, "multi": 6.0}


@dataclass(frozen=True)
class TaskSpec:
    """One movement of the paper as an episodic RL task.

    Attributes:
        name: ``"swing-up"``, ``"brachiation"`` or ``"multi"``.
        first_phase: Phase index every episode starts in (``reset(options={"phase": ...})``).
        bars: Bar intervals [m] passed to the env; the last one ends the task.
        time_limit: Episode length [s] (the env's ``time_limit``; it charges φ at the end).
        dt: Control interval [s] (the env's ``dt``).
    """

    name: str
    first_phase: int
    bars: tuple[float, ...]
    time_limit: float
    dt: float = 0.01

    def __post_init__(self) -> None:
        if self.name not in TASK_NAMES:
            raise ValueError(f"task must be one of {TASK_NAMES}, got {self.name!r}")
        if not (0 <= self.first_phase < len(self.bars)):
            raise ValueError(
                f"first_phase must be in [0, {len(self.bars) - 1}] for bars {self.bars}, "
                f"got {self.first_phase!r}"
            )
        if not (math.isfinite(self.time_limit) and self.time_limit >= self.dt):
            raise ValueError(f"time_limit must be >= dt = {self.dt} s, got {self.time_limit!r}")

    @property
    def max_steps(self) -> int:
        """Steps per episode (``time_limit / dt``)."""
        return int(round(self.time_limit / self.dt))

    @property
    def n_phases(self) -> int:
        """Phases in the task (grasps needed for success)."""
        return len(self.bars) - self.first_phase

    @property
    def label(self) -> str:
        """Short name, e.g. ``"brachiation1"``."""
        return f"brachiation{self.first_phase}" if self.name == "brachiation" else self.name

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``gymnasium.make``."""
        return {
            "bars": self.bars,
            "time_limit": self.time_limit,
            "dt": self.dt,
            "grasp": "commanded",
        }


def task_spec(name: str, phase: int = 1, time_limit: float | None = None) -> TaskSpec:
    """The task called ``name``; ``phase`` picks the brachiation (1 or 2) for ``"brachiation"``.

    Args:
        name: One of :data:`TASK_NAMES`.
        phase: Brachiation phase index (only for ``name="brachiation"``).
        time_limit: Episode length [s]; default from the table in the module docstring.

    Raises:
        ValueError: Unknown task or a phase outside ``[1, 2]``.
    """
    if name not in TASK_NAMES:
        raise ValueError(f"task must be one of {TASK_NAMES}, got {name!r}")
    limit = _HORIZON_S[name] if time_limit is None else float(time_limit)
    if name == "swing-up":
        return TaskSpec(name, 0, PAPER_BARS[:1], limit)
    if name == "multi":
        return TaskSpec(name, 0, PAPER_BARS, limit)
    if isinstance(phase, bool) or not isinstance(phase, int) or not 1 <= phase < len(PAPER_BARS):
        raise ValueError(
            f"phase must be an int in [1, {len(PAPER_BARS) - 1}] for a brachiation, got {phase!r}"
        )
    return TaskSpec(name, phase, PAPER_BARS[: phase + 1], limit)


def task_env_id(task: TaskSpec) -> str:
    """The registered task id of ``task``'s movement (``brachiation_env.TASK_ENV_IDS``).

    It keys the task's entry in the zoo-format configs, whatever the task's horizon.
    """
    suffix = {"swing-up": "SwingUp", "multi": "Multi"}.get(
        task.name, f"Brachiation{task.first_phase}"
    )
    return f"brachiation_env/VSABrachiator{suffix}-v0"


def env_id(model: str) -> str:
    """Registered id of the ``"true"`` plant or the ``"nominal"`` model."""
    if model not in C.MODEL_NAMES:
        raise ValueError(f"model must be one of {C.MODEL_NAMES}, got {model!r}")
    return C.ENV_ID if model == "true" else C.NOMINAL_ENV_ID


class TaskEpisode(gym.Wrapper):
    """Start each episode in the task's first phase; report the episode's outcome in ``info``.

    At the last step of an episode ``info`` gains (see :data:`EPISODE_KEYS`):

    * ``is_success``: every phase of the task ended in a successful grasp (within ε_T);
    * ``final_distance_m``: gripper-to-bar distance [m] at the task's last successful grasp,
      otherwise at the episode's end against the current target;
    * ``min_distance_m``: closest approach [m] to the bar of the phase the episode ended in;
    * ``phases_grasped``: successful grasps in the episode;
    * ``grasp_distances_m``: distance [m] of each successful grasp (a list).

    Reward, termination and observation are the env's own.
    """

    def __init__(self, env: gym.Env, task: TaskSpec) -> None:
        super().__init__(env)
        self.task = task
        self._min = math.inf
        self._last = math.inf
        self._grasps: list[float] = []

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset into the task's first phase (``options`` may add the env's own reset options)."""
        opts = {"phase": self.task.first_phase, **(options or {})}
        obs, info = self.env.reset(seed=seed, options=opts)
        self._grasps = []
        self._last = float(info["distance_to_bar"])
        self._min = self._last
        return obs, info

    def step(self, action):
        """The env's step; the episode's statistics are added to the last step's ``info``."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        if info.get("grasp") == "success":
            self._grasps.append(float(info["grasp_distance"]))
            self._min = self._last = float(info["distance_to_bar"])  # next phase's bar
        else:
            d = float(info["distance_to_bar"])
            if math.isfinite(d):  # a non-finite state keeps the last finite distance
                self._last = d
                self._min = min(self._min, d)
        if terminated or truncated:
            success = len(self._grasps) == self.task.n_phases
            info["is_success"] = success
            info["final_distance_m"] = self._grasps[-1] if success else self._last
            info["min_distance_m"] = self._grasps[-1] if success else self._min
            info["phases_grasped"] = len(self._grasps)
            info["grasp_distances_m"] = list(self._grasps)
        return obs, reward, terminated, truncated, info

    def snapshot(self) -> dict[str, Any]:
        """The episode's statistics so far (exact resume: ``agents.baselines.resume``)."""
        return {"min": self._min, "last": self._last, "grasps": list(self._grasps)}

    def restore(self, snap: dict[str, Any]) -> None:
        """Continue from :meth:`snapshot`."""
        check_keys(snap, ("min", "last", "grasps"), "a TaskEpisode snapshot")
        grasps = snap["grasps"]
        if not isinstance(grasps, list):
            raise ValueError(f"snapshot['grasps'] must be a list of numbers, got {grasps!r}")
        new = [finite_float(g, "snapshot['grasps']") for g in grasps]
        lo, last = snapshot_float(snap, "min"), snapshot_float(snap, "last")
        self._grasps, self._min, self._last = new, lo, last


def make_task_env(
    task: TaskSpec,
    model: str = "true",
    mass_change: float | None = None,
    monitor_file: str | None = None,
    wrappers: list[Any] | None = None,
    plant: dict[str, Any] | None = None,
) -> gym.Env:
    """The task's env: registered id → :class:`TaskEpisode` → SB3 ``Monitor`` → helper wrappers.

    ``Monitor`` sits *inside* the helpers, so its episode return is the env's own (``−J``)
    whatever the helpers do to the reward.

    Args:
        task: The task.
        model: ``"true"`` (``ENV_ID``) or ``"nominal"`` (``NOMINAL_ENV_ID``).
        mass_change: Δm [kg] of the true plant (default: the registered one).
        monitor_file: Path prefix of the Monitor CSV (``None``: no file).
        wrappers: Helper wrappers as accepted by :func:`agents.baselines.wrappers.apply_wrappers`.
        plant: A plant spec (:mod:`brachiation_env.plant`) for the true env instead of Δm.
    """
    from stable_baselines3.common.monitor import Monitor

    from .wrappers import apply_wrappers

    kwargs = task.env_kwargs()
    if mass_change is not None:
        if model != "true":
            raise ValueError("mass_change applies to the true plant only (model='true')")
        kwargs["mass_change"] = float(mass_change)
    if plant is not None:
        if model != "true" or mass_change is not None:
            raise ValueError("a plant spec replaces model='true' and its mass_change; give one")
        kwargs["plant"] = dict(plant)
    env: gym.Env = TaskEpisode(gym.make(env_id(model), **kwargs), task)
    env = Monitor(env, monitor_file, info_keywords=EPISODE_KEYS)
    return apply_wrappers(env, wrappers or [], task)
