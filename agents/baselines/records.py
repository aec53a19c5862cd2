"""What a baseline run measured: its learning curve and its ``results.json`` record.

Also the record of a run in progress, read from its checkpoint (:func:`checkpoint_record`).
"""

from __future__ import annotations

import platform
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from importlib import metadata
from typing import Any

from .config import BaselineConfig, method_label
from .evaluate import AgentSpec, Evaluation
from .hyperparams import LinearSchedule


def package_versions(extra: Sequence[str] = ()) -> dict[str, str]:
    """Versions of Python and the packages a run depends on (and of ``extra`` packages)."""
    out = {"python": platform.python_version()}
    for pkg in ("brachiation-ilqgld", "stable-baselines3", "torch", "gymnasium", "numpy", *extra):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


@dataclass(frozen=True)
class CurvePoint:
    """One evaluation of the learning curve.

    Attributes:
        env_steps: Training env steps so far (on the plant trained on).
        episodes: Training episodes finished so far.
        train_successes: Training episodes so far that ended in success.
        success_rate: Evaluation success rate (within ε_T at every grasp).
        final_distance_m: Evaluation gripper-to-bar distance [m] at the last grasp (or end).
        min_distance_m: Evaluation closest approach [m].
        J: Evaluation cost (−return of the env).
        wall_time_s: Seconds since training started.
    """

    env_steps: int
    episodes: int
    train_successes: int
    success_rate: float
    final_distance_m: float
    min_distance_m: float
    J: float
    wall_time_s: float


def checkpoint_record(state: dict[str, Any], path: str) -> dict[str, Any]:
    """A run in progress as a ``results.json``-like record, from its checkpoint's ``state.json``.

    What ``brachiation compare`` reads of a finished run, up to the checkpoint: the curve, the
    training episodes and successes, the last evaluation as the final one, and
    ``in_progress`` (env steps so far and the budget). The env steps so far stand for the
    budget (``config.timesteps``), so a threshold it has not reached reads "> steps so far".

    Raises:
        ValueError: a state whose config or callback entries do not fit (naming ``path``).
    """
    try:
        return _checkpoint_record(state)
    except (TypeError, KeyError, ValueError, OverflowError, AttributeError, IndexError) as e:
        msg = " ".join(str(e).split())[:300]
        raise ValueError(
            f"checkpoint {path!r}: its state does not fit a baseline run: {msg}"
        ) from None


def _checked_count(v: Any, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ValueError(f"{what} must be an int >= 0, got {v!r}")
    return v


def _checked_curve(points: Any) -> list[dict[str, Any]]:
    """A state's curve points, each with :class:`CurvePoint`'s fields of the right kinds."""
    from brachiation_env.snapshots import is_finite_number

    if not isinstance(points, list) or not points:
        raise ValueError("the curve must list at least one evaluation")
    out = []
    for p in points:
        point = asdict(CurvePoint(**p))
        for k in ("env_steps", "episodes", "train_successes"):
            _checked_count(point[k], f"a curve point's {k}")
        for k in ("success_rate", "final_distance_m", "min_distance_m", "J", "wall_time_s"):
            if not is_finite_number(point[k]):
                raise ValueError(f"a curve point's {k} must be a finite number, got {point[k]!r}")
        out.append(point)
    return out


def _checkpoint_record(state: dict[str, Any]) -> dict[str, Any]:
    from brachiation_env.snapshots import is_finite_number

    ident, cb = state["identity"], state["callback"]
    config = BaselineConfig(**ident["config"])
    curve = _checked_curve(cb["curve"])
    steps = _checked_count(cb["num_timesteps"], "num_timesteps")
    episodes = _checked_count(cb["episodes"], "episodes")
    resumed = [_checked_count(v, "resumed_at") for v in cb.get("resumed_at", [])]
    elapsed, best = cb["elapsed_s"], cb["best_distance"]
    if not is_finite_number(elapsed) or not (best is None or is_finite_number(best)):
        raise ValueError("elapsed_s and best_distance must be finite numbers")
    first = cb["first_success"]
    if first is not None:
        _checked_count(first["env_steps"], "first_success's env_steps")
        _checked_count(first["episodes"], "first_success's episodes")
    from .hyperparams import count

    budget = config.timesteps or count(ident["hyperparams"], "n_timesteps", 0)
    last = curve[-1]
    return {
        "kind": "baseline",
        "label": config.label,
        "method": method_label(config),
        "algo": config.algo,
        "task": config.task_spec.label,
        "config": {**asdict(config), "timesteps": steps},
        "hyperparams": ident["hyperparams"],
        "agent": {"model": config.model},
        "timesteps": steps,
        "true_plant_steps": steps if config.model == "true" else 0,
        "train_episodes": episodes,
        "first_success": first,
        "best_train_distance_m": best,
        "final": {k: last[k] for k in ("success_rate", "final_distance_m", "min_distance_m", "J")},
        "curve": curve,
        "wall_time_s": float(elapsed),
        "pretraining": None,
        "resumed_at": resumed,
        "diverged": None,
        "in_progress": {"env_steps": steps, "budget": int(budget)},
    }


@dataclass
class BaselineResult:
    """Everything a run measured (``results.json``)."""

    config: BaselineConfig
    hyperparams: dict[str, Any]
    agent: AgentSpec
    timesteps: int
    curve: list[CurvePoint]
    final: Evaluation
    train_episodes: int
    first_success: dict[str, Any] | None
    best_train_distance_m: float | None
    eval_env_steps: int
    wall_time_s: float
    pretraining: dict[str, Any] | None
    versions: dict[str, str]
    resumed_at: list[int] = field(default_factory=list)  # env steps of each resumed sitting
    #: Per resumed sitting: whether it resumed exactly (the checkpoint had the episodes in
    #: progress and the RNGs, :mod:`agents.baselines.resume`) or as a continued run.
    resumed_exactly: list[bool] = field(default_factory=list)
    #: ``None``, or where the learner's weights became non-finite (``at_step``, ``error``,
    #: ``last_evaluation_at_step``): training ended there, ``final`` is the last evaluation.
    diverged: dict[str, Any] | None = None

    @property
    def method(self) -> str:
        """Method label: ``"SAC"``, ``"SAC (env as is)"``, ``"SAC (nominal → true)"``, ..."""
        return method_label(self.config)

    def to_dict(self) -> dict[str, Any]:
        """The ``results.json`` record."""
        hp = {
            k: (repr(v) if isinstance(v, LinearSchedule) else v)
            for k, v in self.hyperparams.items()
        }
        return {
            "kind": "baseline",
            "label": self.config.label,
            "method": self.method,
            "algo": self.config.algo,
            "task": self.agent.task.label,
            "config": asdict(self.config),
            "hyperparams": hp,
            "agent": self.agent.to_dict(),
            "timesteps": self.timesteps,
            "true_plant_steps": self.timesteps if self.agent.model == "true" else 0,
            "train_episodes": self.train_episodes,
            "first_success": self.first_success,
            "best_train_distance_m": self.best_train_distance_m,
            "final": self.final.to_dict(),
            "curve": [asdict(p) for p in self.curve],
            "eval_env_steps": self.eval_env_steps,
            "wall_time_s": self.wall_time_s,
            "train_steps_per_s": self.timesteps / self.wall_time_s if self.wall_time_s > 0 else 0.0,
            "pretraining": self.pretraining,
            "versions": self.versions,
            "resumed_at": list(self.resumed_at),
            "resumed_exactly": list(self.resumed_exactly),
            "diverged": self.diverged,
        }
