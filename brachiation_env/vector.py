"""A natively batched Gymnasium vector env of the brachiator: N robots, one compiled step.

``gymnasium.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")`` (and
``make_vec(id, N)``: every registered id has this vector entry point) returns a
:class:`BrachiationVectorEnv`. Its ``step`` advances every sub-env in one call of
:func:`brachiation_env._vector_kernels.vector_step`, the single env's step on the same
physics kernel with the same arithmetic, so its observations, rewards and flags (and, with
``info="full"``, its infos) are bitwise equal to ``SyncVectorEnv`` over ``gymnasium.make(id)``
(``tests/test_vector_env.py``: resets, grasps, terminations, truncations, plant effects).
Speed: ``benchmarks/bench_env.py``, ``docs/vector_env.md``.

Each sub-env keeps a :class:`~brachiation_env.env.BrachiationEnv` for what is not per step:
its keyword checks, ``reset`` (options, seeding, drift) and the random draws of a plant's
effects (delay line, command and sensor noise, torque pulses), each from its own
``np_random`` in the single env's order. Plants without such effects (Table 1's, mass
changes, scaled parameters, Coulomb friction, load-dependent servos) never leave the
compiled path.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _vector_kernels as vk
from .dynamics import N_X
from .env import DIVERGENCE_PENALTY, OBS_NAMES, STATE_BOUND, BrachiationEnv
from .hybrid import target_posture
from .params import N_PACKED
from .snapshots import check_keys, snapshot_array

__all__ = ["BrachiationVectorEnv", "VECTOR_INFO_MODES", "LEAN_INFO_KEYS", "AUTORESET_MODES"]

#: ``info="lean"`` (default): :data:`LEAN_INFO_KEYS` as Gymnasium's vector infos (an array
#: per key and its ``_key`` mask); ``info="full"``: every key of the single env's info,
#: merged exactly as ``SyncVectorEnv`` merges them (slower: one dict per sub-env and step).
VECTOR_INFO_MODES = ("lean", "full")
#: The lean info: phase, distance to the target bar [m], φ at the current state, the
#: episode's success, and the grasp distance [m] (masked to the rows that tried to grasp).
LEAN_INFO_KEYS = ("phase", "distance_to_bar", "terminal_cost", "is_success", "grasp_distance")
#: Gymnasium 1.x autoreset modes, by their values.
AUTORESET_MODES = tuple(m.value for m in AutoresetMode)
#: Most sub-envs of one vector env: each builds a full env (measured: 10,000 in 3 s and
#: ~100 MB), so 10**9 would never finish; the batched step pays off from a few dozen
#: (docs/vector_env.md).
MAX_NUM_ENVS = 100_000
_GRASP_WORDS = ("none", "missed", "success", "success")
#: Per-row arrays a snapshot keeps (``_<name>``); the others are rewritten by every step.
_ROW_ARRAYS = ("state", "phase", "steps", "time", "obs", "terminations", "truncations", "autoreset")


class BrachiationVectorEnv(VectorEnv):
    """``num_envs`` brachiators stepped together (Gymnasium's vector API, 1.x semantics).

    Args:
        num_envs: Number of sub-envs, >= 1.
        info: ``"lean"`` or ``"full"`` (see :data:`VECTOR_INFO_MODES`).
        autoreset_mode: ``"NextStep"`` (Gymnasium's default: the step after an episode's
            end resets that sub-env and returns its first observation, reward 0),
            ``"SameStep"`` (reset within the ending step; the final observation and info go
            to ``info["final_obs"]``/``info["final_info"]``) or ``"Disabled"`` (reset with
            ``reset(options={"reset_mask": mask})``), or an ``AutoresetMode``.
        max_episode_steps: The registered ``TimeLimit`` (``make_vec`` passes it): episodes
            are also truncated after this many steps, as ``gymnasium.make``'s wrapper does.
        **env_kwargs: The keywords of :class:`~brachiation_env.env.BrachiationEnv`, every
            one of them (the plant spec included); checked by that class.

    Observations are ``(num_envs, 11)`` float64, rewards float64, flags bool. Seeding as
    ``SyncVectorEnv``: ``reset(seed=s)`` seeds sub-env ``i`` with ``s + i``, a list gives one
    seed per sub-env. ``render()`` returns the sub-envs' frames (``render_mode="rgb_array"``).
    """

    def __init__(
        self,
        num_envs: int = 1,
        *,
        info: str = "lean",
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        max_episode_steps: int | None = None,
        **env_kwargs: Any,
    ) -> None:
        if isinstance(num_envs, (bool, np.bool_)) or not isinstance(num_envs, (int, np.integer)):
            raise TypeError(f"num_envs must be an int >= 1, got {num_envs!r}")
        if not 1 <= num_envs <= MAX_NUM_ENVS:
            raise ValueError(f"num_envs must be in [1, {MAX_NUM_ENVS}], got {num_envs!r}")
        if info not in VECTOR_INFO_MODES:
            raise ValueError(f"info must be one of {VECTOR_INFO_MODES}, got {info!r}")
        if isinstance(autoreset_mode, str):
            if autoreset_mode not in AUTORESET_MODES:
                raise ValueError(
                    f"autoreset_mode must be one of {AUTORESET_MODES}, got {autoreset_mode!r}"
                )
            autoreset_mode = AutoresetMode(autoreset_mode)
        elif not isinstance(autoreset_mode, AutoresetMode):
            raise TypeError(
                f"autoreset_mode must be a str or AutoresetMode, got {autoreset_mode!r}"
            )
        if max_episode_steps is not None and (
            isinstance(max_episode_steps, (bool, np.bool_))
            or not isinstance(max_episode_steps, (int, np.integer))
            or max_episode_steps < 1
        ):
            raise ValueError(
                f"max_episode_steps must be an int >= 1 or None, got {max_episode_steps!r}"
            )
        self.envs = [BrachiationEnv(**env_kwargs) for _ in range(int(num_envs))]
        env = self.envs[0]
        self.num_envs = int(num_envs)
        self.info_mode = info
        self.autoreset_mode = autoreset_mode
        self.metadata = {**env.metadata, "autoreset_mode": autoreset_mode}
        self.render_mode = env.render_mode
        self.spec = None
        self.single_observation_space = env.observation_space
        self.single_action_space = env.action_space
        self.observation_space = batch_space(env.observation_space, self.num_envs)
        self.action_space = batch_space(env.action_space, self.num_envs)
        #: Steps after which the TimeLimit truncates (without φ), or the env's own count.
        self.time_limit_steps = (
            env.max_steps if max_episode_steps is None else int(max_episode_steps)
        )
        self._effects = not env.plant.is_rigid_body
        n, k = self.num_envs, len(env.phases)
        self._intervals = np.array([p.interval for p in env.phases])
        self._subsystem = np.array([p.subsystem - 1 for p in env.phases], dtype=np.int64)
        self._bar_world = env._bar_world
        self._config = np.array(
            [
                env.dt,
                env.substeps,
                float(env.integrator == "rk4"),
                float(env.grasp_mode == "commanded"),
                env.grasp_tolerance,
                float(env.reseat),
                env.max_steps,
                STATE_BOUND,
                k,
            ]
        )
        w = env.cost_weights
        self._weights = np.array([*w.effort, w.tension, *w.terminal, *w.via_weights])
        self._u_low, self._u_span = env._u_low, env._u_span
        # the per-row state the kernel owns (the sub-envs hold it only after reset)
        self._state = np.zeros((n, N_X))
        self._phase = np.zeros(n, dtype=np.int64)
        self._steps = np.zeros(n, dtype=np.int64)
        self._time = np.zeros(n)
        self._packed = np.zeros((n, 2, N_PACKED))
        self._reseat_q = np.zeros((n, k, 2))
        self._obs = np.zeros((n, len(OBS_NAMES)))
        self._pre = np.zeros((n, N_X))
        self._code = np.zeros(n, dtype=np.int64)
        self._grasp_dist = np.zeros(n)
        self._post = np.zeros((n, 3))
        self._costs = np.zeros((n, 6))
        self._terminal_cost = np.zeros(n)
        self._rewards = np.zeros(n)
        self._terminations = np.zeros(n, dtype=np.bool_)
        self._truncations = np.zeros(n, dtype=np.bool_)
        self._autoreset = np.zeros(n, dtype=np.bool_)
        self._torque = np.zeros((n, 2))
        self._was_reset = False
        for i in range(n):
            self._load_params(i)

    @property
    def episode_steps(self) -> np.ndarray:
        """Steps of each row since its reset (a copy)."""
        return self._steps.copy()

    @property
    def max_steps(self) -> int:
        """The env's own episode length in steps (its truncation adds φ)."""
        return self.envs[0].max_steps

    # --- rows <-> sub-envs ----------------------------------------------------------------

    def _load_params(self, i: int) -> None:
        """Row ``i``'s parameters from its sub-env (they change at a reset under drift)."""
        env = self.envs[i]
        subs = env._sub_params
        self._packed[i, 0] = subs[1].packed
        self._packed[i, 1] = subs[2].packed
        for j, p in enumerate(env.phases):
            self._reseat_q[i, j] = target_posture(p.interval, subs[p.subsystem].robot)

    def _reset_row(self, i: int, seed: int | None, options: dict[str, Any] | None):
        """Reset sub-env ``i`` and take its state into row ``i``; returns its obs and info."""
        env = self.envs[i]
        obs, info = env.reset(seed=seed, options=options)
        self._state[i] = env.state
        self._phase[i] = env.phase
        self._steps[i] = 0
        self._time[i] = 0.0
        self._terminations[i] = self._truncations[i] = self._autoreset[i] = False
        if env.plant.drift:
            self._load_params(i)
        return obs, info

    def _sync(self, i: int) -> BrachiationEnv:
        """Sub-env ``i`` with row ``i``'s state (for rendering and inspection)."""
        env = self.envs[i]
        env.state = self._state[i].copy()
        env.phase = int(self._phase[i])
        env.steps = int(self._steps[i])
        env.time = float(self._time[i])
        return env

    # --- Gymnasium vector API -------------------------------------------------------------

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every sub-env (or those of ``options["reset_mask"]``); seeding as documented."""
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        elif isinstance(seed, (list, tuple)) and len(seed) == self.num_envs:
            seeds = list(seed)
        else:
            raise ValueError(
                f"seed must be None, an int or a list of {self.num_envs} seeds, got {seed!r}"
            )
        options = {} if options is None else dict(options)
        mask = options.pop("reset_mask", None)
        if mask is None:
            mask = np.ones(self.num_envs, dtype=np.bool_)
        elif not (
            isinstance(mask, np.ndarray)
            and mask.dtype == np.bool_
            and mask.shape == (self.num_envs,)
        ):
            raise ValueError(
                f"options['reset_mask'] must be a bool numpy array of shape ({self.num_envs},), "
                f"got {mask!r}"
            )
        elif not mask.any():
            raise ValueError("options['reset_mask'] must have at least one True entry")
        infos: dict[str, Any] = {}
        for i in np.flatnonzero(mask):
            obs, info = self._reset_row(int(i), seeds[i], options or None)
            self._obs[i] = obs
            infos = self._add_info(infos, self._row_info(info), int(i))
        self._was_reset = True
        return self._obs.copy(), infos

    def _row_info(self, info: dict[str, Any]) -> dict[str, Any]:
        """A sub-env's own info as this env reports it (all of it, or the lean keys)."""
        if self.info_mode == "full":
            return info
        return {k: info[k] for k in LEAN_INFO_KEYS if k in info}

    def _checked_actions(self, actions: Any, rows: np.ndarray) -> np.ndarray:
        """``actions`` as float64 ``(num_envs, n_act)``, real and finite in ``rows``."""
        if np.iscomplexobj(actions):
            raise ValueError("actions must be real, got a complex array")
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(f"actions must have shape {self.action_space.shape}, got {a.shape}")
        bad = rows & ~np.isfinite(a).all(axis=1)
        if bad.any():
            raise ValueError(
                f"actions must be finite; rows {np.flatnonzero(bad).tolist()} are not: "
                f"{a[bad].tolist()}"
            )
        return a

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Advance every sub-env one control interval (autoreset per :attr:`autoreset_mode`).

        Raises:
            ValueError: for actions of the wrong shape or with a non-finite entry in a row
                that steps (nothing is changed).
            RuntimeError: before the first :meth:`reset`, or (``"Disabled"``) when a row
                whose episode ended is stepped without a reset.
        """
        if not self._was_reset:
            raise RuntimeError("call reset() before step()")
        next_step = self.autoreset_mode == AutoresetMode.NEXT_STEP
        resetting = self._autoreset.copy() if next_step else np.zeros(self.num_envs, np.bool_)
        if self.autoreset_mode == AutoresetMode.DISABLED and self._autoreset.any():
            raise RuntimeError(
                f"rows {np.flatnonzero(self._autoreset).tolist()} ended their episode; with "
                "autoreset_mode='Disabled' reset them (options={'reset_mask': ...}) first"
            )
        active = ~resetting
        a = self._checked_actions(actions, active)
        # action_to_command of the single env, row-wise (the same IEEE operations)
        u = self._u_low + 0.5 * (np.clip(a[:, :2], -1.0, 1.0) + 1.0) * self._u_span
        u_act = u
        applied: dict[int, np.ndarray] = {}
        if self._effects:
            u_act = u.copy()
            self._torque[:] = 0.0
            for i in map(int, np.flatnonzero(active)):
                env = self.envs[i]
                applied[i] = env._applied_command(u[i].copy())
                u_act[i] = applied[i]
                if env._pulses.shape[0]:
                    env.time = float(self._time[i])
                    self._torque[i] = env._pulse_torque()
        vk.vector_step(
            self._state, a, u, u_act, self._packed, self._torque, self._phase, self._steps,
            self._time, active, self._intervals, self._subsystem, self._reseat_q,
            self._config, self._weights, self._obs, self._pre, self._code, self._grasp_dist,
            self._post, self._costs, self._terminal_cost, self._rewards, self._terminations,
            self._truncations,
        )  # fmt: skip
        self._truncations |= active & (self._steps >= self.time_limit_steps)
        pre_grasp: dict[int, np.ndarray] = {}
        if self._effects:
            for i in map(int, np.flatnonzero(active)):
                env = self.envs[i]
                if self._code[i] == vk.GRASPED:
                    pre_grasp[i] = env._observed(self._pre[i].copy())  # old bar's frame
                    for pending in env._pending:  # the same physical commands, new frame
                        pending[0] = -pending[0]
                self._obs[i, :N_X] = env._observed(self._state[i])
        for i in map(int, np.flatnonzero(active & (self._code == vk.DIVERGED))):
            self.envs[i]._diverged = True  # (cleared by its reset)
        infos = self._step_infos(active, applied, pre_grasp)
        ended = active & (self._terminations | self._truncations)
        obs = self._obs.copy()
        terminated, truncated = self._terminations & active, self._truncations & active
        if next_step:
            for i in map(int, np.flatnonzero(resetting)):
                o, info = self._reset_row(int(i), None, None)
                obs[i] = self._obs[i] = o
                self._rewards[i] = 0.0
                infos = self._add_info(infos, self._row_info(info), int(i))
            self._autoreset = ended
        elif self.autoreset_mode == AutoresetMode.SAME_STEP:
            for i in map(int, np.flatnonzero(ended)):
                final_info = self._final_info(infos, int(i))
                infos = self._add_info(
                    infos, {"final_obs": obs[i].copy(), "final_info": final_info}, int(i)
                )
                o, info = self._reset_row(int(i), None, None)
                obs[i] = self._obs[i] = o
                infos = self._overwrite_info(infos, self._row_info(info), int(i))
        else:
            self._autoreset = ended
        return obs, self._rewards.copy(), terminated, truncated, infos

    # --- infos ----------------------------------------------------------------------------

    def _step_infos(self, active, applied, pre_grasp) -> dict[str, Any]:
        """The vector info of the rows that stepped (lean arrays, or the full per-row dicts)."""
        if self.info_mode == "full":
            infos: dict[str, Any] = {}
            for i in np.flatnonzero(active):
                infos = self._add_info(
                    infos, self._full_row_info(int(i), applied, pre_grasp), int(i)
                )
            return infos
        attempted = active & (self._code != vk.NO_GRASP) & (self._code != vk.DIVERGED)
        success = active & (self._code == vk.LAST_GRASPED)
        return {
            "phase": self._phase.copy(),
            "_phase": active.copy(),
            "distance_to_bar": self._post[:, 2].copy(),
            "_distance_to_bar": active.copy(),
            "terminal_cost": self._terminal_cost.copy(),
            "_terminal_cost": active.copy(),
            "is_success": success,
            "_is_success": active.copy(),
            **(
                {
                    "grasp_distance": np.where(attempted, self._grasp_dist, 0.0),
                    "_grasp_distance": attempted,
                }
                if attempted.any()
                else {}
            ),
        }

    def _full_row_info(self, i, applied, pre_grasp) -> dict[str, Any]:
        """Row ``i``'s info exactly as :meth:`BrachiationEnv.step` builds it."""
        env = self.envs[i]
        code = int(self._code[i])
        phase = int(self._phase[i])
        rx, ry, dist = (float(v) for v in self._post[i])
        info: dict[str, Any] = {
            "phase": phase,
            "subsystem": env.phases[phase].subsystem,
            "time": float(self._time[i]),
            "gripper_position": np.array([rx, ry]),
            "gripper_world": np.array([float(self._bar_world[phase]) + rx, ry]),
            "distance_to_bar": dist,
            "grasp": _GRASP_WORDS[code] if code != vk.DIVERGED else "none",
            "cost_terms": {},
            "is_success": code == vk.LAST_GRASPED,
        }
        if code == vk.DIVERGED:
            info["terminal_cost"] = float(self._terminal_cost[i])
            info["termination"] = "state bound"
            info["diverged_state"] = self._pre[i].copy()
            info["cost_terms"] = {"divergence": DIVERGENCE_PENALTY}
            return info
        if self._effects:
            info["applied_command"] = applied[i]
        c = self._costs[i]
        cost = {"effort": float(c[0]), "tension": float(c[1])}
        if code in (vk.MISSED, vk.GRASPED, vk.LAST_GRASPED):
            info["grasp_distance"] = float(self._grasp_dist[i])
        if code == vk.LAST_GRASPED:
            cost["terminal_position"], cost["terminal_velocity"] = float(c[2]), float(c[3])
            info["termination"] = "last bar grasped"
        elif code == vk.GRASPED:
            cost[f"via{phase}_position"], cost[f"via{phase}_velocity"] = float(c[2]), float(c[3])
            info["pre_grasp_state"] = pre_grasp.get(i, self._pre[i].copy())
        info["terminal_cost"] = float(self._terminal_cost[i])
        if self._steps[i] >= env.max_steps and code != vk.LAST_GRASPED:
            info["truncation"] = "time limit"
            cost["terminal_position"], cost["terminal_velocity"] = float(c[4]), float(c[5])
        info["cost_terms"] = cost
        return info

    def _final_info(self, infos: dict[str, Any], i: int) -> dict[str, Any]:
        """Row ``i``'s entries of the vector info ``infos`` (its info as one vector info)."""
        out: dict[str, Any] = {}
        for key, value in infos.items():
            if key.startswith("_") or key in ("final_obs", "final_info"):
                continue
            mask = infos.get(f"_{key}")
            if isinstance(value, dict):
                out[key] = self._final_info(value, i)
            elif mask is not None and mask[i]:
                v = value[i]  # a bool as the single env's (a numpy bool makes an object array)
                out[key] = bool(v) if isinstance(v, np.bool_) else v
        return out

    def _overwrite_info(
        self, infos: dict[str, Any], info: dict[str, Any], i: int
    ) -> dict[str, Any]:
        """``infos`` with row ``i``'s entries replaced by ``info`` (a reset's, SameStep)."""
        self._clear_row(infos, i)
        return self._add_info(infos, info, i)

    def _clear_row(self, infos: dict[str, Any], i: int) -> None:
        """Unset row ``i`` in every entry of ``infos`` (as if it had not reported).

        An entry that no other row reports is removed, key and mask, as ``SyncVectorEnv``
        never adds it.
        """
        for key, value in list(infos.items()):
            if key.startswith("_") or key in ("final_obs", "final_info"):
                continue
            infos[f"_{key}"][i] = False
            if isinstance(value, dict):
                self._clear_row(value, i)
            else:
                value[i] = None if value.dtype == object else 0
            if not infos[f"_{key}"].any():
                del infos[key], infos[f"_{key}"]

    # --- snapshots ------------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """The rows' state and each sub-env's :meth:`~BrachiationEnv.snapshot` (plain data).

        A vector env built with the same arguments and given it by :meth:`restore` continues
        bit for bit (``tests/test_resume.py``).
        """
        return {
            "envs": [env.snapshot() for env in self.envs],
            "rows": {name: getattr(self, f"_{name}").tolist() for name in _ROW_ARRAYS},
            "was_reset": bool(self._was_reset),
        }

    def restore(self, snap: dict[str, Any]) -> None:
        """Continue from :meth:`snapshot` (taken from a vector env with the same arguments).

        Raises:
            ValueError: a snapshot that does not fit (keys, number of rows, shapes, values).
        """
        check_keys(snap, ("envs", "rows", "was_reset"), "a vector env snapshot")
        envs, rows = snap["envs"], snap["rows"]
        if not isinstance(envs, list) or len(envs) != self.num_envs:
            raise ValueError(f"snapshot['envs'] must list {self.num_envs} env snapshots")
        check_keys(rows, _ROW_ARRAYS, "snapshot['rows']")
        if not isinstance(snap["was_reset"], bool):
            raise ValueError(f"snapshot['was_reset'] must be a bool, got {snap['was_reset']!r}")
        arrays = {}
        for name in _ROW_ARRAYS:
            old = getattr(self, f"_{name}")
            a = snapshot_array(rows, name, old.shape)
            if old.dtype != np.float64 and not np.array_equal(a.astype(old.dtype), a):
                raise ValueError(f"snapshot['rows'][{name!r}] must hold {old.dtype} values")
            arrays[name] = a.astype(old.dtype)
        # the compiled step indexes with the phase and trusts the bounds (docs: untrusted input)
        for name, lo, hi in (("phase", 0, len(self._intervals) - 1),
                             ("steps", 0, self.time_limit_steps), ("time", 0.0, np.inf)):  # fmt: skip
            a = arrays[name]
            if not ((a >= lo) & (a <= hi)).all():
                raise ValueError(
                    f"snapshot['rows'][{name!r}] must be in [{lo}, {hi}], got {a.tolist()}"
                )
        norms = np.sqrt((arrays["state"] ** 2).sum(axis=1))
        if not (norms <= STATE_BOUND).all():
            raise ValueError(f"snapshot['rows']['state'] must have norms <= {STATE_BOUND:g}")
        backup = [env.snapshot() for env in self.envs]
        try:
            for env, s in zip(self.envs, envs, strict=True):
                env.restore(s)
        except ValueError:
            for env, s in zip(self.envs, backup, strict=True):  # a bad snapshot changes nothing
                env.restore(s)
            raise
        for name, a in arrays.items():
            getattr(self, f"_{name}")[...] = a
        self._was_reset = snap["was_reset"]
        for i in range(self.num_envs):
            self._load_params(i)

    # --- rendering and cleanup ------------------------------------------------------------

    def render(self) -> tuple[Any, ...] | None:
        """Each sub-env's frame (``render_mode="rgb_array"``), drawn from its row's state."""
        if self.render_mode is None:
            return None
        return tuple(self._sync(i).render() for i in range(self.num_envs))

    def close_extras(self, **kwargs: Any) -> None:
        """Close the sub-envs (their figures, if any)."""
        for env in self.envs:
            env.close()
