"""Run a multi-phase feedback plan on the brachiation env through ``reset``/``step`` only.

The plan is the paper's optimal feedback law (Algorithm 1, output), a
:class:`agents.control.feedback.FeedbackPlan`. Each grasp is commanded at the step that ends
nearest to the planned switching instant, and the plan clock restarts at the actual grasp.

Env contract used (documented in :class:`brachiation_env.env.BrachiationEnv`): the
observation starts with the ``n_x`` state entries; the env's ``command_to_action(u, grasp)``
maps a command onto an action (the one action mapping); ``info`` carries ``"grasp"``,
``"grasp_distance"`` and, at a successful grasp that switches phase, ``"pre_grasp_state"``.

Samples of an :class:`Execution` (also the schema of ``trajectory.npz``): sample ``i`` is the
state ``x[i]`` at time ``t[i]`` in the frame of the bar held by phase ``phase[i]``. At every
grasp the state at the grasp instant, before the transition, is a sample labelled with the
grasping phase; after a successful grasp that starts a new phase, the post-transition state
follows at the same time, labelled with the new phase. ``u[i]`` is the command applied from
sample ``i`` on (``nan`` on the pre-grasp sample and the final sample, which start no step).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.brachiation.problem import COMMAND_AT_GRASP, hold_command
from agents.control.feedback import FeedbackPlan
from agents.control.types import Array
from brachiation_env.dynamics import N_X

__all__ = ["GraspEvent", "Execution", "execute_plan"]


@dataclass(frozen=True)
class GraspEvent:
    """A commanded grasp at the end of a phase."""

    phase: int  # the grasping phase
    time: float  # [s] env time at the end of the grasping step
    distance: float  # [m] gripper-to-bar distance at the grasp
    success: bool
    sample: int  # index of the pre-transition sample in Execution.t / .x


@dataclass(frozen=True)
class Execution:
    """What happened when a plan ran on an env.

    Attributes:
        t: Time of each sample [s], ``(T,)`` (see the module docstring for the schema).
        x: States ``(T, n_x)``, each in the frame of its ``phase`` label.
        u: Command applied from each sample on ``(T, n_u)`` (``nan`` where no step starts).
        phase: Phase, hence frame, of each sample ``(T,)``.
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


def execute_plan(
    env: Any,
    plan: FeedbackPlan,
    *,
    seed: int | None = None,
    options: dict[str, Any] | None = None,
    feedback: bool = True,
    command_noise: Sequence[float] | None = None,
    rng: np.random.Generator | int | None = None,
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

    Returns:
        The executed rollout. A missed grasp ends the run (``completed=False``).

    A law whose state is longer than the robot's 8 entries keeps the last commands given
    (oldest first, :mod:`agents.control.history`): the executor appends them to the observed
    state (at the start, the command that holds the start state's servos; across a grasp,
    mapped into the new subsystem's coordinates as the env maps its pending commands), and
    ``Execution.x`` holds those states.
    """
    gen = np.random.default_rng(rng)
    noise = None if command_noise is None else np.asarray(command_noise, dtype=np.float64)
    if noise is not None and (noise.shape != (plan.n_u,) or not np.all(np.isfinite(noise))):
        raise ValueError(f"command_noise must be {plan.n_u} finite floats, got {command_noise!r}")
    base = env.unwrapped
    n_x = N_X
    n_hist = (plan.n_x - N_X) // plan.n_u
    obs, info = env.reset(seed=seed, options=options)
    box = base.params.box
    past = np.tile(hold_command(base.state, box.low, box.high), (n_hist, 1))

    def state(y: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(y[:n_x], dtype=np.float64), past.ravel()])

    dt_env = float(base.dt)
    steps_per_phase = [max(1, int(round(d / dt_env))) for d in plan.durations]
    nan_u = np.full(plan.n_u, np.nan)
    ts, xs, us, phases = [0.0], [state(obs)], [], [0]
    rewards: list[float] = []
    grasps: list[GraspEvent] = []
    terms: dict[str, float] = {}
    j, k_phase, t = 0, 0, 0.0
    completed = False
    while True:
        x = state(obs)
        u = plan.command(j, k_phase * dt_env, x, feedback)
        if noise is not None:
            u = np.clip(u + noise * gen.standard_normal(u.shape), plan.u_min, plan.u_max)
        grasp_now = k_phase + 1 >= steps_per_phase[j]
        action = base.command_to_action(u, grasp_now)
        obs, reward, terminated, truncated, info = env.step(action)
        if n_hist:  # the command the env applies (after the action's float32 rounding)
            past = np.vstack([past[1:], base.action_to_command(action)[None]])
        t += dt_env
        k_phase += 1
        us.append(u)
        rewards.append(float(reward))
        for name, v in info.get("cost_terms", {}).items():
            terms[name] = terms.get(name, 0.0) + float(v)
        event = info.get("grasp", "none")
        x_new = state(obs)
        if grasp_now or event == "success":
            dist = float(info.get("grasp_distance", info.get("distance_to_bar", math.nan)))
            success = event == "success"
            switched = success and "pre_grasp_state" in info
            x_pre = state(info["pre_grasp_state"]) if switched else x_new
            if switched and n_hist:  # the kept commands in the new subsystem's coordinates
                past = past @ COMMAND_AT_GRASP.T
                x_new = state(obs)
            ts.append(t)
            xs.append(x_pre)
            phases.append(j)
            us.append(nan_u)
            grasps.append(GraspEvent(j, t, dist, success, sample=len(ts) - 1))
            if not success:
                break
            j += 1
            k_phase = 0
            if j == plan.n_phases:
                completed = True
                break
            if switched:
                ts.append(t)
                xs.append(x_new)
                phases.append(j)
        else:
            ts.append(t)
            xs.append(x_new)
            phases.append(j)
        if terminated or truncated:
            break
    if len(us) < len(ts):
        us.append(nan_u)  # the final sample starts no step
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
