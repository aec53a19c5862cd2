"""SB3 ``VecEnv`` over the batched brachiator: the baselines' task envs in one compiled step.

:class:`BatchedTaskVecEnv` is what :func:`agents.baselines.evaluate.make_vec_env` builds for
``vec_env="batched"``: ``DummyVecEnv`` over :func:`agents.baselines.tasks.make_task_env`
(registered env → :class:`~agents.baselines.tasks.TaskEpisode` → SB3 ``Monitor`` → the helper
wrappers of :mod:`agents.baselines.wrappers`), computed row-wise on a
:class:`brachiation_env.vector.BrachiationVectorEnv` instead of one Python env per row. Its
observations, rewards (float32, as ``DummyVecEnv``'s), dones and the infos SB3 reads
(``terminal_observation``, ``TimeLimit.truncated``, ``episode``, the task's episode keys) are
bitwise equal to that ``DummyVecEnv`` (``tests/test_vector_env.py``); the Monitor CSVs have
the same rows. Speed: ``benchmarks/bench_sb3.py``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from brachiation_env.snapshots import check_keys, finite_float, snapshot_array
from brachiation_env.vector import BrachiationVectorEnv

from .tasks import EPISODE_KEYS, TaskSpec
from .wrappers import _entries, check_max_steps, check_shaping

__all__ = ["BatchedTaskVecEnv"]


class BatchedTaskVecEnv(VecEnv):
    """``num_envs`` task envs with the helpers, as one SB3 ``VecEnv``.

    Args:
        task: The task (bars, first phase, horizon).
        num_envs: Rows.
        env_kwargs: Keywords of the env beyond the task's (``plant``, ``mass_change``).
        wrappers: Helper wrappers, as :func:`agents.baselines.wrappers.apply_wrappers` takes
            them (``potential_shaping`` with the learner's ``gamma``).
        monitor_dir: Folder of the Monitor CSVs ``env{i}.monitor.csv`` (``None``: none).
    """

    def __init__(
        self,
        task: TaskSpec,
        num_envs: int,
        env_kwargs: dict[str, Any] | None = None,
        wrappers: list[Any] | None = None,
        monitor_dir: str | Path | None = None,
    ) -> None:
        self.task = task
        self.venv = BrachiationVectorEnv(
            num_envs, autoreset_mode="Disabled", **task.env_kwargs(), **(env_kwargs or {})
        )
        n = self.venv.num_envs
        self.helpers = _entries(list(wrappers or []))
        obs_space = self.venv.single_observation_space
        self._time_obs: int | None = None
        self._shaping: tuple[float, float] | None = None
        self._horizon = False
        for name, kwargs in self.helpers:
            kwargs = dict(kwargs)
            if name == "time_observation":
                steps = kwargs.pop("max_steps", None)
                self._time_obs = check_max_steps(task.max_steps if steps is None else steps)
                assert isinstance(obs_space, spaces.Box)
                obs_space = spaces.Box(
                    np.append(obs_space.low, 0.0),
                    np.append(obs_space.high, 1.0),
                    dtype=obs_space.dtype,
                )
            elif name == "potential_shaping":
                self._shaping = check_shaping(
                    kwargs.pop("gamma", None), kwargs.pop("scale", 1000.0)
                )
            else:
                self._horizon = True
            if kwargs:
                raise TypeError(f"unexpected keyword(s) {sorted(kwargs)} for helper {name!r}")
        super().__init__(n, obs_space, self.venv.single_action_space)
        b = task.bars
        self._rest = np.array(
            [sum(b[k - 1] + b[k] for k in range(j + 1, len(b))) for j in range(len(b))]
        )
        self._writers: list[Any] | None = None
        if monitor_dir is not None:
            from stable_baselines3.common.monitor import ResultsWriter

            self._writers = [
                ResultsWriter(str(Path(monitor_dir) / f"env{i}"), header={"t_start": time.time()},
                              extra_keys=EPISODE_KEYS)
                for i in range(n)
            ]  # fmt: skip
        self._t_start = time.time()
        self._actions: np.ndarray | None = None
        self._phi = np.zeros(n)
        self._steps = np.zeros(n, dtype=np.int64)
        self._rewards: list[list[float]] = [[] for _ in range(n)]
        self._grasps: list[list[float]] = [[] for _ in range(n)]
        self._last = np.zeros(n)
        self._min = np.zeros(n)
        self._tolerance = self.venv.envs[0].grasp_tolerance

    # --- the helpers, row-wise ------------------------------------------------------------

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        if self._time_obs is None:
            return obs
        frac = np.minimum(1.0, self._steps / self._time_obs)
        return np.column_stack([obs, frac]).astype(obs.dtype)

    def _potential(self, info: dict[str, Any]) -> np.ndarray:
        _, scale = self._shaping  # type: ignore[misc]
        return -scale * (info["distance_to_bar"] + self._rest[info["phase"]])

    def _start(self, rows: np.ndarray, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Rows just reset: clear their episode statistics (TaskEpisode, Monitor, helpers)."""
        for i in np.flatnonzero(rows):
            self._rewards[i] = []
            self._grasps[i] = []
        self._steps[rows] = 0
        self._last[rows] = info["distance_to_bar"][rows]
        self._min[rows] = self._last[rows]
        if self._shaping is not None:
            self._phi[rows] = self._potential(info)[rows]

    # --- SB3 VecEnv -----------------------------------------------------------------------

    def _reset_rows(self, rows: np.ndarray, seeds: Sequence[int | None]) -> np.ndarray:
        """Reset ``rows`` with their seeds and options (the task's first phase first)."""
        groups: dict[str, np.ndarray] = {}
        for i in np.flatnonzero(rows):
            opts = {"phase": self.task.first_phase, **(self._options[i] or {})}
            groups.setdefault(repr(sorted(opts.items())), np.zeros(self.num_envs, np.bool_))[i] = (
                True
            )
        obs = None
        for mask in groups.values():
            i0 = int(np.flatnonzero(mask)[0])
            opts = {"phase": self.task.first_phase, **(self._options[i0] or {}), "reset_mask": mask}
            obs, info = self.venv.reset(seed=list(seeds), options=opts)
            self._start(mask, obs, info)
        assert obs is not None
        return obs

    def reset(self) -> np.ndarray:
        """Reset every row (seeds and options of :meth:`seed`/:meth:`set_options`, used once)."""
        obs = self._reset_rows(np.ones(self.num_envs, np.bool_), self._seeds)
        self.reset_infos = [{} for _ in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return self._observe(obs)

    def step_async(self, actions: np.ndarray) -> None:
        """Remember the actions for :meth:`step_wait`."""
        self._actions = actions

    def step_wait(self):
        """Step every row; ended rows report their episode and start the next one (SB3 API)."""
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        own_limit = truncated & (self.venv.episode_steps >= self.venv.max_steps) & ~terminated
        self._steps += 1
        # TaskEpisode: grasp distances and the closest approach
        tried = info.get("_grasp_distance", np.zeros(self.num_envs, np.bool_))
        grasped = tried & (info.get("grasp_distance", 0.0) <= self._tolerance)
        d = info["distance_to_bar"]
        for i in np.flatnonzero(grasped):
            self._grasps[i].append(float(info["grasp_distance"][i]))
        self._last = np.where(grasped, d, np.where(np.isfinite(d), d, self._last))
        self._min = np.where(
            grasped, d, np.where(np.isfinite(d), np.minimum(self._min, d), self._min)
        )
        r = reward
        for row, rewards in enumerate(self._rewards):
            rewards.append(float(r[row]))
        done = terminated | truncated
        if self._shaping is not None:
            gamma = self._shaping[0]
            phi = np.where(done, 0.0, self._potential(info))
            r = r + gamma * phi - self._phi
            self._phi = phi
        if self._horizon:
            terminated, truncated = terminated | own_limit, truncated & ~own_limit
        obs = self._observe(obs)
        infos: list[dict[str, Any]] = [
            {"TimeLimit.truncated": bool(truncated[i] and not terminated[i])}
            for i in range(self.num_envs)
        ]
        if done.any():
            for i in np.flatnonzero(done):
                infos[i].update(self._episode_info(int(i)))
                infos[i]["terminal_observation"] = obs[i].copy()
            reset_obs = self._observe(self._reset_rows(done, [None] * self.num_envs))
            obs[done] = reset_obs[done]
        return obs, r.astype(np.float32), done, infos

    def _episode_info(self, i: int) -> dict[str, Any]:
        """TaskEpisode's keys and Monitor's ``episode`` of row ``i``'s ending episode."""
        grasps = self._grasps[i]
        success = len(grasps) == self.task.n_phases
        out = {
            "is_success": success,
            "final_distance_m": grasps[-1] if success else float(self._last[i]),
            "min_distance_m": grasps[-1] if success else float(self._min[i]),
            "phases_grasped": len(grasps),
            "grasp_distances_m": list(grasps),
        }
        rewards = self._rewards[i]
        ep: dict[str, Any] = {
            "r": round(sum(rewards), 6),
            "l": len(rewards),
            "t": round(time.time() - self._t_start, 6),
        }
        ep.update({k: out[k] for k in EPISODE_KEYS})
        if self._writers is not None:
            self._writers[i].write_row(ep)
        out["episode"] = ep
        return out

    def snapshot(self) -> dict[str, Any]:
        """The rows' episodes in progress: the vector env's snapshot and the helpers' state.

        Plain data; :meth:`restore` on a ``BatchedTaskVecEnv`` of the same arguments continues
        bit for bit (exact resume: :mod:`agents.baselines.resume`).
        """
        return {
            "venv": self.venv.snapshot(),
            "phi": self._phi.tolist(),
            "steps": self._steps.tolist(),
            "last": self._last.tolist(),
            "min": self._min.tolist(),
            "rewards": [list(r) for r in self._rewards],
            "grasps": [list(g) for g in self._grasps],
            "seeds": list(self._seeds),
            "options": list(self._options),
        }

    def restore(self, snap: dict[str, Any]) -> None:
        """Continue from :meth:`snapshot`.

        Raises:
            ValueError: a snapshot that does not fit this vector env.
        """
        keys = ("venv", "phi", "steps", "last", "min", "rewards", "grasps", "seeds", "options")
        check_keys(snap, keys, "a BatchedTaskVecEnv snapshot")
        n = self.num_envs
        arrays = {k: snapshot_array(snap, k, (n,)) for k in ("phi", "last", "min")}
        steps = snapshot_array(snap, "steps", (n,))
        if not (steps >= 0).all() or not np.array_equal(steps, np.round(steps)):
            raise ValueError(f"snapshot['steps'] must be ints >= 0, got {steps.tolist()}")
        lists = {}
        for k in ("rewards", "grasps", "seeds", "options"):
            if not isinstance(snap[k], list) or len(snap[k]) != n:
                raise ValueError(f"snapshot[{k!r}] must be a list of {n} entries")
        for k in ("rewards", "grasps"):
            rows = snap[k]
            if not all(isinstance(r, list) for r in rows):
                raise ValueError(f"snapshot[{k!r}] must be {n} lists of numbers")
            lists[k] = [[finite_float(v, f"snapshot[{k!r}]") for v in r] for r in rows]
        for s in snap["seeds"]:
            if s is not None and (isinstance(s, bool) or not isinstance(s, int)):
                raise ValueError(f"snapshot['seeds'] must hold ints or None, got {s!r}")
        if not all(o is None or isinstance(o, dict) for o in snap["options"]):
            raise ValueError("snapshot['options'] must hold dicts or None")
        self.venv.restore(snap["venv"])
        self._phi, self._last, self._min = arrays["phi"], arrays["last"], arrays["min"]
        self._steps = steps.astype(np.int64)
        self._rewards, self._grasps = lists["rewards"], lists["grasps"]
        self._seeds = list(snap["seeds"])
        self._options = [{} if o is None else dict(o) for o in snap["options"]]

    def close(self) -> None:
        """Close the vector env and the Monitor files."""
        self.venv.close()
        if self._writers is not None:
            for w in self._writers:
                w.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        """An attribute of each sub-env."""
        return [getattr(self.venv.envs[i], attr_name) for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        """Set an attribute of each sub-env."""
        for i in self._get_indices(indices):
            setattr(self.venv.envs[i], attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call a method of each sub-env."""
        return [
            getattr(self.venv.envs[i], method_name)(*method_args, **method_kwargs)
            for i in self._get_indices(indices)
        ]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        """No sub-env is wrapped (the helpers are computed row-wise)."""
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """Each sub-env's frame (``render_mode='rgb_array'``)."""
        frames = self.venv.render()
        return list(frames) if frames is not None else [None] * self.num_envs
