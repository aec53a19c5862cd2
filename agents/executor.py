"""Run a time-indexed feedback plan on a Gymnasium environment through ``reset``/``step`` only.

The plan is the paper's optimal feedback law (Algorithm 1, output):
``u(x, t) = u_opt(t) + L_opt(t) (x − x_opt(t))``, clipped to the command box. Plans come
from the hybrid iLQR with per-phase steps Δt_j (after temporal optimisation they differ
from the env's control interval), so the controller resamples: at env time ``t`` within
phase ``j`` it uses the knot ``k = ⌊(t − T_j)/Δt_j⌋`` for ``u_opt`` and ``L_opt`` and
interpolates ``x_opt`` linearly. Each grasp is commanded at the step that ends nearest to the
planned switching instant, and the plan clock restarts at the actual grasp.

Env contract used (documented in :class:`brachiation_env.env.BrachiationEnv`): the
observation starts with the ``n_x`` state entries; the first two action entries map
affinely from [−1, 1] onto ``[u_min, u_max]``; a third entry > 0 commands a grasp;
``info`` carries ``"phase"``, ``"grasp"`` and ``"grasp_distance"``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .types import Array

__all__ = ["FeedbackPlan", "GraspEvent", "Execution", "execute_plan"]


@dataclass(frozen=True)
class FeedbackPlan:
    """A multi-phase time-varying feedback law (per-phase knots, steps and gains).

    Attributes:
        x: Nominal states per phase, ``(N_j + 1, n_x)``.
        u: Nominal commands per phase, ``(N_j, n_u)``.
        L: Feedback gains per phase, ``(N_j, n_u, n_x)``.
        dt: Step Δt_j of each phase [s].
        u_min: Lower command bounds ``(n_u,)``.
        u_max: Upper command bounds ``(n_u,)``.
    """

    x: Sequence[Array]
    u: Sequence[Array]
    L: Sequence[Array]
    dt: Array
    u_min: Array
    u_max: Array

    def __post_init__(self) -> None:
        n = len(self.u)
        if not (len(self.x) == len(self.L) == n == len(self.dt)) or n == 0:
            raise ValueError(
                f"x, u, L and dt need one entry per phase; got {len(self.x)}, {n}, {len(self.L)}, {len(self.dt)}"
            )
        for j in range(n):
            nj = self.u[j].shape[0]
            if self.x[j].shape[0] != nj + 1 or self.L[j].shape[0] != nj:
                raise ValueError(f"phase {j}: need N+1 states and N gains for N = {nj} commands")

    @classmethod
    def from_result(cls, result: Any, u_min: Array, u_max: Array) -> FeedbackPlan:
        """From an :class:`agents.ilqr.ILQRResult` (fields ``x``, ``u``, ``L``, ``dt``)."""
        return cls(
            x=[np.asarray(a) for a in result.x],
            u=[np.asarray(a) for a in result.u],
            L=[np.asarray(a) for a in result.L],
            dt=np.asarray(result.dt, dtype=np.float64),
            u_min=np.asarray(u_min, dtype=np.float64),
            u_max=np.asarray(u_max, dtype=np.float64),
        )

    @property
    def n_phases(self) -> int:
        """Number of phases."""
        return len(self.u)

    @property
    def durations(self) -> Array:
        """Phase durations N_j Δt_j [s]."""
        return np.array([u.shape[0] * dt for u, dt in zip(self.u, self.dt, strict=True)])

    def command(self, phase: int, tau: float, x: Array, feedback: bool = True) -> Array:
        """The feedback law at time ``tau`` since the start of ``phase`` and state ``x``."""
        dt = float(self.dt[phase])
        u_bar, x_bar, gains = self.u[phase], self.x[phase], self.L[phase]
        s = max(0.0, tau / dt)
        k = min(int(math.floor(s + 1e-9)), u_bar.shape[0] - 1)
        u = u_bar[k].copy()
        if feedback:
            frac = min(1.0, max(0.0, s - k))
            xk = x_bar[k] + frac * (x_bar[k + 1] - x_bar[k])
            u += gains[k] @ (np.asarray(x) - xk)
        return np.clip(u, self.u_min, self.u_max)


@dataclass(frozen=True)
class GraspEvent:
    """A commanded grasp at the end of a phase."""

    phase: int
    time: float  # [s] env time at the end of the grasping step
    distance: float  # [m] gripper-to-bar distance at the grasp
    success: bool


@dataclass(frozen=True)
class Execution:
    """What happened when a plan ran on an env.

    Attributes:
        t: Time of each sample [s], ``(T,)``; sample i is the state before command i.
        x: States ``(T, n_x)`` (each in its phase's frame; the last row is the final state).
        u: Commands applied ``(T − 1, n_u)`` (the last sample has none).
        phase: Plan phase of each sample ``(T,)``.
        grasps: The commanded grasps, in order.
        rewards: Reward of each step ``(T − 1,)``; their sum is ``−J`` on the env's cost.
        cost_terms: Each named cost term summed over the run.
        completed: Whether every phase ended with a successful grasp.
    """

    t: Array
    x: Array
    u: Array
    phase: Array
    grasps: list[GraspEvent]
    rewards: Array
    cost_terms: dict[str, float] = field(default_factory=dict)
    completed: bool = False

    @property
    def cost(self) -> float:
        """``J`` on the env = minus the return."""
        return -float(np.sum(self.rewards))

    def final_distances(self) -> list[float]:
        """Gripper-to-bar distance at each commanded grasp [m]."""
        return [g.distance for g in self.grasps]


def _to_action(u: Array, u_min: Array, u_max: Array, n_act: int, grasp: bool) -> np.ndarray:
    a = 2.0 * (u - u_min) / (u_max - u_min) - 1.0
    if n_act == 3:
        a = np.append(a, 1.0 if grasp else -1.0)
    return np.clip(a, -1.0, 1.0).astype(np.float32)


def execute_plan(
    env: Any,
    plan: FeedbackPlan,
    *,
    seed: int | None = None,
    options: dict[str, Any] | None = None,
    feedback: bool = True,
    command_noise: Sequence[float] | None = None,
    rng: np.random.Generator | int | None = None,
    n_x: int = 8,
) -> Execution:
    """Run ``plan`` on ``env`` from ``env.reset(seed=seed, options=options)``.

    Args:
        env: A Gymnasium env following the contract in the module docstring.
        plan: The feedback law.
        seed: Passed to ``reset``.
        options: Passed to ``reset`` (e.g. ``{"phase": 1}`` for a single brachiation).
        feedback: Apply ``L (x − x̄)``; ``False`` runs the nominal commands open loop.
        command_noise: Standard deviation per command entry of i.i.d. Gaussian noise added
            before clipping (Algorithm 2's noise-contaminated commands); ``None`` for none.
        rng: Source of the noise (a Generator or a seed).
        n_x: State entries at the start of the observation.

    Returns:
        The executed rollout. A missed grasp ends the run (``completed=False``).
    """
    gen = np.random.default_rng(rng)
    noise = None if command_noise is None else np.asarray(command_noise, dtype=np.float64)
    obs, info = env.reset(seed=seed, options=options)
    dt_env = float(env.unwrapped.dt)
    n_act = int(env.action_space.shape[0])
    steps_per_phase = [max(1, int(round(d / dt_env))) for d in plan.durations]
    ts, xs, us, phases, rewards = [0.0], [np.array(obs[:n_x])], [], [0], []
    grasps: list[GraspEvent] = []
    terms: dict[str, float] = {}
    j, k_phase, t = 0, 0, 0.0
    completed = False
    while True:
        x = np.asarray(obs[:n_x], dtype=np.float64)
        u = plan.command(j, k_phase * dt_env, x, feedback)
        if noise is not None:
            u = np.clip(u + noise * gen.standard_normal(u.shape), plan.u_min, plan.u_max)
        grasp_now = k_phase + 1 >= steps_per_phase[j]
        obs, reward, terminated, truncated, info = env.step(
            _to_action(u, plan.u_min, plan.u_max, n_act, grasp_now)
        )
        t += dt_env
        k_phase += 1
        us.append(u)
        rewards.append(float(reward))
        for name, v in info.get("cost_terms", {}).items():
            terms[name] = terms.get(name, 0.0) + float(v)
        event = info.get("grasp", "none")
        if grasp_now or event == "success":
            dist = float(info.get("grasp_distance", info.get("distance_to_bar", math.nan)))
            success = event == "success"
            grasps.append(GraspEvent(phase=j, time=t, distance=dist, success=success))
            if not success:
                ts.append(t)
                xs.append(np.array(obs[:n_x]))
                phases.append(j)
                break
            j += 1
            k_phase = 0
            if j == plan.n_phases:
                completed = True
        ts.append(t)
        xs.append(np.array(obs[:n_x]))
        phases.append(min(j, plan.n_phases - 1))
        if completed or terminated or truncated:
            break
    return Execution(
        t=np.array(ts),
        x=np.array(xs),
        u=np.array(us),
        phase=np.array(phases),
        grasps=grasps,
        rewards=np.array(rewards),
        cost_terms=terms,
        completed=completed,
    )
