"""Controllers behind one interface, for benchmarks that run any of them on any plant.

A :class:`Controller` turns ``(task, plant, seed)`` into a :class:`Prepared` policy: it may plan
(on the nominal model or on the plant's own model) or learn on the plant first (through the
env API only). The policy then runs scored episodes with :meth:`Policy.run_episode`, which
returns the task's grasp distances, J and the env steps. As double_pendulum's controllers
share one abstract controller and its benchmark runs any of them, the robustness benchmark
(:mod:`experiments.robustness`) only sees this interface; a user adds a controller with
:func:`register_controller` without touching it.

Built in (:data:`CONTROLLERS`):

* ``nominal``: the multi-start iLQR optimum of the nominal model and its feedback law (the
  paper's starting point); planned once per task and process.
* ``oracle``: the same planner on the plant's own rigid-body model (with its delay line, if
  any): the ceiling of a model-based controller. Noise, pulses and drift are in no model.
  ``OracleController(warm=True)`` (``robustness --quick``) re-solves the nominal optimum on the
  plant's model instead (one iLQR solve, no multi-start).
* ``ilqgld``: :class:`agents.brachiation.learning.ILQGLDAgent` learns on the plant within the
  recipe's episode budget, then its best feedback law runs the scored episodes (the nominal
  law when the recipe's fallback episode beat every learned one; on a drifting plant: it
  learns through episode ``drift_episodes`` and the law planned last runs).
* ``sb3:PATH``: a saved Stable-Baselines3 agent (``brachiation baseline --out PATH``) on its own
  task env with the plant; its ``VecNormalize`` statistics frozen. Its grasp is an action it
  may give at every step, and by the env's rules a missed grasp does not end its episode: it
  is scored on the env's own success (every phase grasped within ε_T) and the grasps that held.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from agents.artifacts import probe, shown
from agents.baselines.evaluate import agent_folder
from agents.brachiation.executor import execute_plan
from agents.control.feedback import FeedbackPlan
from brachiation_env.plant import Plant

__all__ = [
    "BenchmarkTask",
    "TASKS",
    "EpisodeOutcome",
    "Policy",
    "LawPolicy",
    "Prepared",
    "Controller",
    "NominalController",
    "OracleController",
    "ILQGLDController",
    "SB3Controller",
    "CONTROLLERS",
    "register_controller",
    "make_controller",
]


@dataclass(frozen=True)
class BenchmarkTask:
    """A task of the benchmark: the phases it runs, from the start of its first one.

    Attributes:
        name: ``swing-up``, ``brachiation-1``, ``brachiation-2`` or ``multi``.
        phases: Task phases in order (0 = swing-up).
        bars: The env's bars [m] (the paper's three; a lone phase ends at its own grasp).
    """

    name: str
    phases: tuple[int, ...]
    bars: tuple[float, ...] = (0.40, 0.42, 0.46)

    @property
    def start_phase(self) -> int:
        """The phase every episode starts in."""
        return self.phases[0]

    def make_env(self, plant: Plant) -> Any:
        """The true-plant env of the task (``gym.make`` of the registered id with ``plant``)."""
        import gymnasium as gym

        import brachiation_env  # noqa: F401 (registers the ids in a fresh process)
        from brachiation_env.constants import ENV_ID

        return gym.make(ENV_ID, plant=plant, bars=self.bars)

    def reset_options(self, episode: int = 0) -> dict[str, Any]:
        """``reset`` options of a scored episode: the start phase and the drift index."""
        return {"phase": self.start_phase, "episode": int(episode)}


#: The benchmark's tasks by name.
TASKS: dict[str, BenchmarkTask] = {
    "swing-up": BenchmarkTask("swing-up", (0,)),
    "brachiation-1": BenchmarkTask("brachiation-1", (1,)),
    "brachiation-2": BenchmarkTask("brachiation-2", (2,)),
    "multi": BenchmarkTask("multi", (0, 1, 2)),
}


@dataclass(frozen=True)
class EpisodeOutcome:
    """One scored episode.

    Attributes:
        grasp_distances_m: Gripper-to-bar distance at every commanded grasp, in order (a
            missed grasp ends the episode).
        grasped: Whether every phase of the task ended in a successful grasp (within ε_T).
        J: The env's cost over the episode (minus its return).
        env_steps: ``env.step`` calls.
    """

    grasp_distances_m: list[float]
    grasped: bool
    J: float
    env_steps: int


class Policy(Protocol):
    """What a prepared controller runs: one scored episode from ``env.reset(seed, options)``."""

    def run_episode(self, env: Any, seed: int, options: dict[str, Any]) -> EpisodeOutcome:
        """Run one episode on ``env`` (a true-plant env of the task) and score it."""
        ...


@dataclass(frozen=True)
class LawPolicy:
    """A time-indexed feedback law (iLQR's ``ū + L (x − x̄)``) run by the plan executor."""

    law: FeedbackPlan

    def run_episode(self, env: Any, seed: int, options: dict[str, Any]) -> EpisodeOutcome:
        """The law on ``env`` through ``reset``/``step`` (:func:`execute_plan`)."""
        ex = execute_plan(env, self.law, seed=seed, options=options)
        return EpisodeOutcome(
            [float(d) for d in ex.final_distances()], bool(ex.completed),
            _finite(ex.cost), int(ex.rewards.size),
        )  # fmt: skip


@dataclass(frozen=True)
class Prepared:
    """A controller ready for scored episodes.

    Attributes:
        policy: Runs the episodes.
        train_env_steps: True-plant env steps spent before scoring (learning controllers).
        info: Anything worth recording (planned J, learning episodes, ...).
    """

    policy: Policy
    train_env_steps: int = 0
    info: dict[str, Any] = field(default_factory=dict)


class Controller(ABC):
    """A controller of the benchmark: :meth:`prepare` it for a task on a plant, then score it.

    Subclasses set :attr:`learns` when :meth:`prepare` runs episodes on the plant (the drift
    criterion is scored for those only). ``prepare`` must depend on its arguments alone (the
    seed included), so that the benchmark does not depend on the backend or worker count.
    """

    name: str = "controller"
    learns: bool = False

    @abstractmethod
    def prepare(self, task: BenchmarkTask, plant: Plant, seed: int) -> Prepared:
        """Plan or learn for ``task`` on ``plant``."""


def _finite(v: float) -> float:
    return float(v) if math.isfinite(v) else float(np.finfo(float).max)


def _rigid(plant: Plant) -> Plant:
    """The plant's rigid-body part at episode 0 (what a model can hold)."""
    return dataclasses.replace(plant.at_episode(0), drift=())


def _model_optimum(task: BenchmarkTask, plant: Plant) -> Any:
    """The multi-start iLQR optimum on ``plant``'s model (with its delay line)."""
    from agents.brachiation.learning import oracle_plan
    from agents.brachiation.planning import PlannerSettings, plan_multi, with_delay

    if len(task.phases) == 1:
        return oracle_plan(task.start_phase, plant, task.bars)
    plan = plan_multi(plant.params, task.bars, settings=PlannerSettings(), compare_singles=False)
    if plant.delay_steps:
        plan = with_delay(plan, plant.delay_steps)
    return plan.result


@functools.lru_cache(maxsize=8)
def _nominal_optimum(task: BenchmarkTask) -> Any:
    return _model_optimum(task, Plant.from_spec({"base": "nominal"}))


def _warm_optimum(task: BenchmarkTask, plant: Plant) -> Any:
    """The nominal optimum re-solved on ``plant``'s model (one iLQR solve, not a multi-start)."""
    from agents.brachiation.learning import LearningSettings
    from agents.brachiation.planning import Plan, with_delay
    from agents.brachiation.problem import TaskSettings, phase_problem
    from agents.control.ilqr import solve

    if len(task.phases) > 1:
        return _model_optimum(task, plant)
    ilqr = LearningSettings().ilqr
    prob = phase_problem(plant.params, task.start_phase, task.bars, TaskSettings())
    res = solve(prob, _nominal_optimum(task), ilqr)
    if plant.delay_steps:
        res = with_delay(Plan(prob, res), plant.delay_steps, ilqr).result
    return res


def _prepared(res: Any) -> Prepared:
    """The feedback law of an iLQR result, its planned J recorded."""
    return Prepared(LawPolicy(FeedbackPlan.from_result(res)), 0, {"planned_J": float(res.cost)})


class NominalController(Controller):
    """The nominal model's iLQR optimum and feedback law, whatever the plant."""

    name = "nominal"

    def prepare(self, task: BenchmarkTask, plant: Plant, seed: int) -> Prepared:
        """The nominal plan (the plant is not looked at)."""
        return _prepared(_nominal_optimum(task))


@dataclass
class OracleController(Controller):
    """iLQR on the plant's own rigid-body model (and delay line): the ceiling.

    Attributes:
        warm: Re-solve the nominal optimum on the plant's model (one solve; ``--quick``)
            instead of the multi-start on it.
    """

    warm: bool = False
    name: str = "oracle"

    def prepare(self, task: BenchmarkTask, plant: Plant, seed: int) -> Prepared:
        """The plan on ``plant``'s model (a drifting plant: its episode-0 value)."""
        return _prepared((_warm_optimum if self.warm else _model_optimum)(task, _rigid(plant)))


@dataclass
class ILQGLDController(Controller):
    """iLQG-LD (Algorithm 2) learning on the plant, then its best law scored.

    Attributes:
        settings: The recipe (default :class:`LearningSettings`, the one recipe for every plant).
        drift_episodes: On a drifting plant, iLQG-LD episodes run whatever their errors (the
            loop keeps learning as the plant changes; each runs on its episode's plant).
    """

    settings: Any = None
    drift_episodes: int = 20
    name: str = "ilqgld"
    learns: bool = True

    def prepare(self, task: BenchmarkTask, plant: Plant, seed: int) -> Prepared:
        """Learn on ``task.make_env(plant)``; the law of the best episode (drift: the last plan)."""
        from agents.brachiation.learning import ILQGLDAgent, LearningSettings
        from agents.brachiation.movement import MovementSettings

        s = self.settings or LearningSettings()
        env = task.make_env(plant)
        env.reset(seed=seed)  # the plant's noise from here on
        if plant.drift:
            return self._drifting(task, env, s, seed)
        multi = len(task.phases) > 1
        agent = ILQGLDAgent(
            env, task.phases, s, seed=seed, movement=MovementSettings() if multi else None
        )
        agent.learn()
        if multi:
            assert agent.movement_result is not None
            law = FeedbackPlan.from_result(agent.movement_result.best.result)
            info: dict[str, Any] = {"movement_episodes": len(agent.movement_result.episodes)}
        else:
            j = task.start_phase
            law = agent.laws[j]
            r = agent.results[j].result
            info = {
                "ilqgld_episodes": r.n_ilqgld, "best_error_m": _finite(r.best_error),
                "fell_back": bool(r.fell_back),
            }  # fmt: skip
        return Prepared(LawPolicy(law), int(agent.num_timesteps), info)

    def _drifting(self, task: BenchmarkTask, env: Any, s: Any, seed: int) -> Prepared:
        from agents.brachiation.learning import learn_drifting

        if len(task.phases) > 1:
            raise ValueError("the drift criterion runs on a lone phase, not on 'multi'")
        pl = learn_drifting(env, task.start_phase, task.bars, s, seed, self.drift_episodes)
        last = pl.result.last if pl.result.last is not None else pl.result.best
        assert last is not None
        return Prepared(
            LawPolicy(last.law), int(pl.result.env_steps), {"ilqgld_episodes": pl.result.n_ilqgld}
        )


class _SB3Policy:
    """A saved SB3 agent on its own task env (helpers and frozen ``VecNormalize``).

    The agent is loaded at the first episode and its env built once per plant.
    """

    def __init__(self, path: str) -> None:
        self.path = path
        self._loaded: Any = None
        self._venv: Any = None
        self._plant: Any = None

    def _env_for(self, plant: Plant) -> Any:
        from agents.baselines.evaluate import load_agent, make_vec_env

        if self._loaded is None:
            self._loaded = load_agent(self.path)
        if self._venv is None or self._plant != plant:
            if self._venv is not None:
                self._venv.close()
            spec = dataclasses.replace(self._loaded.spec, model="true", plant=plant.spec())
            self._venv, self._plant = make_vec_env(spec, 1), plant
        return self._venv

    def run_episode(self, env: Any, seed: int, options: dict[str, Any]) -> EpisodeOutcome:
        """One deterministic episode; ``env`` gives the plant (the agent's wrappers go around)."""
        from stable_baselines3.common.vec_env import VecNormalize

        venv = self._env_for(env.unwrapped.plant)
        norm = self._loaded.env if isinstance(self._loaded.env, VecNormalize) else None
        venv.seed(seed)
        venv.set_options({k: v for k, v in options.items() if k != "phase"})
        obs = venv.reset()
        grasps: list[float] = []
        J, steps, ok = 0.0, 0, False
        while True:
            o = norm.normalize_obs(obs) if norm is not None else obs
            action, _ = self._loaded.model.predict(o, deterministic=True)
            obs, reward, done, infos = venv.step(action)
            info = infos[0]
            steps += 1
            J -= float(reward[0])  # the helpers' reward; the Monitor's return replaces it below
            if done[0]:
                # the env's rules: a missed grasp does not end the episode (a policy may command
                # one at every step); scored on the grasps that held (TaskEpisode's record)
                ok = bool(info.get("is_success", False))
                grasps = [float(d) for d in info.get("grasp_distances_m", [])]
                if "episode" in info:
                    J = -float(info["episode"]["r"])
                break
        return EpisodeOutcome(grasps, ok, _finite(J), steps)


@dataclass
class SB3Controller(Controller):
    """A saved Stable-Baselines3 agent (``brachiation baseline --out PATH``); it does not learn."""

    path: str = ""
    name: str = "sb3"

    def _meta(self) -> tuple[Path, dict[str, Any], str]:
        """The agent's folder, its ``agent.json`` and its task's name (a key of :data:`TASKS`)."""
        from agents.artifacts import read_json_file

        folder = agent_folder(self.path)
        meta = read_json_file(folder / "agent.json")
        try:
            t = meta["task"]
            label = t["name"] if t["name"] != "brachiation" else f"brachiation-{t['first_phase']}"
        except (KeyError, TypeError):
            raise ValueError(f"{folder / 'agent.json'} names no task of an SB3 agent") from None
        return folder, meta, str(label)

    def check_task(self, task: str) -> tuple[Path, dict[str, Any]]:
        """``ValueError`` unless the saved agent was trained for ``task`` (before any work).

        Returns its folder and ``agent.json``.
        """
        folder, meta, label = self._meta()
        if label != task:
            raise ValueError(f"the SB3 agent in {self.path!r} is for task {label!r}, not {task!r}")
        return folder, meta

    def prepare(self, task: BenchmarkTask, plant: Plant, seed: int) -> Prepared:
        """Check the agent is one of ``task``'s; its policy runs on the plant."""
        folder, meta = self.check_task(task.name)
        return Prepared(_SB3Policy(str(folder)), 0, {"algo": meta.get("algo")})


def _without_argument(name: str, make: Callable[[], Controller]) -> Callable[[str], Controller]:
    """The factory of a built-in controller that takes no ``:arg`` (one given is refused)."""

    def factory(arg: str) -> Controller:
        if arg:
            raise ValueError(f"controller {name!r} takes no argument, got {name + ':' + arg!r}")
        return make()

    return factory


#: Controller name → factory of one argument (the text after ``name:``, ``""`` if none).
CONTROLLERS: dict[str, Callable[[str], Controller]] = {
    "nominal": _without_argument("nominal", NominalController),
    "oracle": _without_argument("oracle", OracleController),
    "ilqgld": _without_argument("ilqgld", ILQGLDController),
    "sb3": lambda arg: SB3Controller(path=arg, name=f"sb3:{arg}"),
}


def register_controller(name: str, factory: Callable[[str], Controller]) -> None:
    """Add a controller: ``factory(arg)`` builds it for ``--controllers name`` or ``name:arg``.

    The factory (and its controller) must be importable by worker processes: define them at
    module level of an importable module, and register them on its import.
    """
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"a controller name must be an identifier, got {name!r}")
    if not callable(factory):
        raise TypeError(f"factory must be callable, got {factory!r}")
    CONTROLLERS[name] = factory


def make_controller(text: str) -> Controller:
    """The controller of ``"name"`` or ``"name:arg"`` (e.g. ``sb3:runs/baseline``).

    Raises:
        ValueError: Unknown name (with the known ones), an argument to a built-in that takes
            none, or ``sb3`` without a folder holding a saved agent.
    """
    name, _, arg = str(text).partition(":")
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {text!r}; known: {sorted(CONTROLLERS)} (or sb3:PATH)")
    if name == "sb3":
        if not arg or probe(agent_folder(arg) / "agent.json") != "file":
            raise ValueError(
                f"sb3:PATH needs a folder of `brachiation baseline`, got {shown(text)}"
            )
    return CONTROLLERS[name](arg)
