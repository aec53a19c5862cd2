"""Named, optional RL helpers (Gymnasium wrappers). None of them changes the scored cost.

Every comparison scores the env's own return (``−J``), which SB3's ``Monitor`` records *inside*
these wrappers (:func:`agents.baselines.tasks.make_task_env`). The helpers only change what
the learner sees, each against one difficulty measured in docs/baselines.md:

| name | flag in ``env_wrapper`` | what the learner sees |
|---|---|---|
| :class:`TimeObservation` | ``time_observation`` | the observation plus the elapsed fraction of the episode, t / T ∈ [0, 1] (the terminal cost is charged at T, which the env's observation does not show) |
| :class:`PotentialShaping` | ``potential_shaping`` | ``r + γΦ(s′) − Φ(s)`` with Φ = −scale · (distance to the current bar + the distances of the phases still to come); Φ = 0 at the episode's end, so every policy's return changes by the same constant −Φ(s₀) (Ng et al., 1999) |
| :class:`HorizonTermination` | ``horizon_termination`` | the env's time-limit end reported as ``terminated`` (the task's horizon is part of the problem, not a cut of an endless one), so SB3 does not bootstrap a value past it |

Reward and observation scaling use SB3's own ``VecNormalize`` (``normalize`` in the YAML).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from brachiation_env.snapshots import check_keys, snapshot_float

from .tasks import TaskSpec

__all__ = [
    "TimeObservation",
    "PotentialShaping",
    "HorizonTermination",
    "WRAPPERS",
    "WRAPPER_PATHS",
    "apply_wrappers",
    "check_max_steps",
    "check_shaping",
    "wrapper_names",
]


def check_max_steps(max_steps: Any) -> int:
    """``TimeObservation``'s ``max_steps``: an int >= 1 (0 would give 0 / 0; no float, no bool).

    Shared with the batched SB3 adapter (:mod:`agents.baselines.vec_env`), which applies the
    same helper without the wrapper.
    """
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
    return max_steps


def check_shaping(gamma: Any, scale: Any) -> tuple[float, float]:
    """``PotentialShaping``'s ``(gamma, scale)``: γ in (0, 1] (required), scale > 0.

    Shared with the batched SB3 adapter, as :func:`check_max_steps`.
    """
    if gamma is None:
        raise ValueError("PotentialShaping needs gamma, the learner's discount factor")
    if not (0.0 < gamma <= 1.0):
        raise ValueError(f"gamma must be in (0, 1], got {gamma!r}")
    if not (np.isfinite(scale) and scale > 0.0):
        raise ValueError(f"scale must be > 0, got {scale!r}")
    return float(gamma), float(scale)


class TimeObservation(gym.Wrapper):
    """Append the elapsed fraction of the episode t / T to the observation (one more entry).

    Args:
        env: The env.
        max_steps: Steps T / dt of the task's episode; ``None``: the env's own
            (``env.unwrapped.max_steps``, i.e. ``time_limit`` / ``dt``).
    """

    def __init__(self, env: gym.Env, max_steps: int | None = None) -> None:
        super().__init__(env)
        if max_steps is None:
            max_steps = int(env.unwrapped.max_steps)  # type: ignore[attr-defined]
        self.max_steps = check_max_steps(max_steps)
        box = env.observation_space
        assert isinstance(box, spaces.Box)
        self.observation_space = spaces.Box(
            np.append(box.low, 0.0), np.append(box.high, 1.0), dtype=box.dtype
        )
        self._steps = 0

    def _obs(self, obs: np.ndarray) -> np.ndarray:
        return np.append(obs, min(1.0, self._steps / self.max_steps)).astype(obs.dtype)

    def reset(self, **kwargs: Any):
        """Reset; the time entry is 0."""
        obs, info = self.env.reset(**kwargs)
        self._steps = 0
        return self._obs(obs), info

    def step(self, action):
        """Step; the time entry is steps / ``max_steps`` (at most 1)."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        return self._obs(obs), reward, terminated, truncated, info

    def snapshot(self) -> dict[str, Any]:
        """The steps of the episode in progress (exact resume: ``agents.baselines.resume``)."""
        return {"steps": self._steps}

    def restore(self, snap: dict[str, Any]) -> None:
        """Continue from :meth:`snapshot`."""
        check_keys(snap, ("steps",), "a TimeObservation snapshot")
        steps = snap["steps"]
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise ValueError(f"snapshot['steps'] must be an int >= 0, got {steps!r}")
        self._steps = steps


class PotentialShaping(gym.Wrapper):
    """Potential-based shaping ``r' = r + γΦ(s′) − Φ(s)``, Φ(s_end) = 0 (policy-invariant).

    Φ(s) = −scale · (d + Σ_{k > j} (b_{k−1} + b_k)): ``d`` is the env's ``info["distance_to_bar"]``
    (free gripper to the current phase's bar, [m]), ``j`` the phase and ``b`` the bar intervals;
    each later brachiation starts (after re-seating) ``b_{k−1} + b_k`` from its bar, so Φ does
    not jump at a successful grasp. With Φ(s_end) = 0 the shaped discounted return is the env's
    minus Φ(s₀), the same for every policy, so the optimal policy is unchanged.

    Args:
        env: The env.
        task: The task (its bars); ``None``: the env's own bars (``env.unwrapped.bars``).
        gamma: The learner's discount factor γ (required).
        scale: Potential per metre [cost units / m].
    """

    def __init__(
        self,
        env: gym.Env,
        task: TaskSpec | None = None,
        gamma: float | None = None,
        scale: float = 1000.0,
    ) -> None:
        super().__init__(env)
        self.gamma, self.scale = check_shaping(gamma, scale)
        b = tuple(env.unwrapped.bars) if task is None else task.bars  # type: ignore[attr-defined]
        # distance still to cover after phase j's bar, [m]
        self._rest = [sum(b[k - 1] + b[k] for k in range(j + 1, len(b))) for j in range(len(b))]
        self._phi = 0.0

    def _potential(self, info: dict[str, Any]) -> float:
        d = float(info["distance_to_bar"])
        if not np.isfinite(d):
            return self._phi  # non-finite state: the episode ends on this step anyway
        return -self.scale * (d + self._rest[int(info["phase"])])

    def reset(self, **kwargs: Any):
        """Reset and remember Φ(s₀)."""
        obs, info = self.env.reset(**kwargs)
        self._phi = self._potential(info)
        return obs, info

    def step(self, action):
        """Step with the shaped reward; ``info["shaping"]`` holds γΦ(s′) − Φ(s)."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        phi = 0.0 if (terminated or truncated) else self._potential(info)
        shaped = float(reward) + self.gamma * phi - self._phi
        self._phi = phi
        info["shaping"] = shaped - float(reward)
        return obs, shaped, terminated, truncated, info

    def snapshot(self) -> dict[str, Any]:
        """Φ of the current state (exact resume: ``agents.baselines.resume``)."""
        return {"phi": self._phi}

    def restore(self, snap: dict[str, Any]) -> None:
        """Continue from :meth:`snapshot`."""
        check_keys(snap, ("phi",), "a PotentialShaping snapshot")
        self._phi = snapshot_float(snap, "phi")


class HorizonTermination(gym.Wrapper):
    """Report the env's own time-limit end (``info["truncation"] == "time limit"``) as terminated."""

    def step(self, action):
        """Step; a time-limit truncation becomes a termination."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        if truncated and info.get("truncation") == "time limit":
            terminated, truncated = True, False
        return obs, reward, terminated, truncated, info

    def snapshot(self) -> dict[str, Any]:
        """Nothing: the wrapper keeps no state."""
        return {}

    def restore(self, snap: dict[str, Any]) -> None:
        """Continue from :meth:`snapshot`."""
        check_keys(snap, (), "a HorizonTermination snapshot")


#: Flag name → wrapper class.
WRAPPERS: dict[str, type[gym.Wrapper]] = {
    "time_observation": TimeObservation,
    "potential_shaping": PotentialShaping,
    "horizon_termination": HorizonTermination,
}


#: Importable path (what rl-baselines3-zoo's ``env_wrapper`` names) → flag name.
WRAPPER_PATHS: dict[str, str] = {
    f"{__name__}.{cls.__name__}": name for name, cls in WRAPPERS.items()
}


def _entries(spec: list[Any]) -> list[tuple[str, dict[str, Any]]]:
    """``(flag name, kwargs)`` of each entry: a flag name or importable path, or ``{it: kwargs}``."""
    out = []
    for item in spec:
        kwargs: dict[str, Any]
        if isinstance(item, str):
            name, kwargs = item, {}
        elif isinstance(item, dict) and len(item) == 1:
            name, kwargs = next(iter(item.items()))
            kwargs = dict(kwargs or {})
        else:
            raise ValueError(
                f"env_wrapper entries must be a name or {{name: kwargs}}, got {item!r}"
            )
        name = WRAPPER_PATHS.get(name, name)
        if name not in WRAPPERS:
            raise ValueError(
                f"unknown wrapper {name!r}; known: {sorted(WRAPPERS)} or their paths "
                f"{sorted(WRAPPER_PATHS)}"
            )
        out.append((name, kwargs))
    return out


def wrapper_names(spec: list[Any]) -> list[str]:
    """The flag names in a zoo-style ``env_wrapper`` list (validated)."""
    return [name for name, _ in _entries(spec)]


def apply_wrappers(env: gym.Env, spec: list[Any], task: TaskSpec) -> gym.Env:
    """Wrap ``env`` in the helpers of a zoo-style ``env_wrapper`` list, in order.

    Args:
        env: The (Monitor-wrapped) task env.
        spec: Entries ``"name"`` or ``{"name": {kwarg: value}}`` with names from :data:`WRAPPERS`;
            ``potential_shaping`` needs ``gamma`` (the trainer passes the learner's).
        task: The task (horizon for the time observation, bars for the potential).
    """
    for name, kwargs in _entries(spec):
        if name == "time_observation":
            env = TimeObservation(env, kwargs.pop("max_steps", task.max_steps), **kwargs)
        elif name == "potential_shaping":
            env = PotentialShaping(env, task, **kwargs)
        else:
            env = HorizonTermination(env, **kwargs)
    return env
