"""Shared test helpers: the one central-difference Jacobian, random inputs, a test pendulum.

Every Jacobian/gradient test compares against :func:`central_diff`; every random state or
command comes from a seeded :class:`numpy.random.Generator` (the ``rng`` fixture of
``conftest.py`` or an explicit ``np.random.default_rng(seed)``). Test modules import from
here, never from each other.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np

__all__ = [
    "central_diff",
    "random_states",
    "random_commands",
    "swing_samples",
    "NORM_IN",
    "mass_error_residual",
    "true_swing_rollouts",
    "swing_residual_lwpr",
    "Pendulum",
    "GraspAtController",
    "session_processes",
    "phase1_agent",
]

#: Input scales of z = (x; u) of the brachiator for LWPR's ``norm_in`` (SPEC §10's per-input
#: ranges): (q1, q2, dq1, dq2, qm1, qm2, dqm1, dqm2, u1, u2).
NORM_IN = np.array([1.0, 5.0, 8.0, 12.0, np.pi, np.pi / 2, 30.0, 30.0, np.pi, np.pi / 2])


def central_diff(fun: Callable[[np.ndarray], object], x: object, eps: float = 1e-6) -> np.ndarray:
    """Central finite-difference Jacobian of ``fun`` at ``x``.

    ``(fun(x + eps e_i) − fun(x − eps e_i)) / (2 eps)`` for every coordinate ``i``: truncation
    error ``O(eps²)`` (≈ 1e-12 relative for smooth functions at the default 1e-6), round-off
    ``≈ 1e-16 |fun| / eps`` (≈ 1e-10 |fun|). Tolerances in the tests are set from these two.

    Args:
        fun: Maps an array shaped like ``x`` (``(n,)``) to a scalar or an array of shape ``S``.
        x: Point, ``(n,)``.
        eps: Absolute step.

    Returns:
        ``S + (n,)``: the last axis indexes the coordinate of ``x`` (a gradient ``(n,)`` for a
        scalar ``fun``).
    """
    x = np.asarray(x, dtype=np.float64)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = eps
        cols.append((np.asarray(fun(x + e), dtype=np.float64) - np.asarray(fun(x - e))) / (2 * eps))
    return np.stack(cols, axis=-1)


def random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """Brachiator states ``(n, 8)`` spread over the task's range (SPEC §10 input ranges).

    Uniform in ±(1.5, 2.5, 6, 10, 1.6, ·, 20, 20) with the pretension motor ``qm2`` in
    [0, 0.8] rad (the lever cannot wind backwards).
    """
    scale = np.array([1.5, 2.5, 6.0, 10.0, 1.6, 0.8, 20.0, 20.0])
    x = rng.uniform(-1, 1, size=(n, 8)) * scale
    x[:, 5] = np.abs(x[:, 5])
    return x


def random_commands(rng: np.random.Generator, n: int) -> np.ndarray:
    """Commands ``(n, 2)`` inside the box ``[−π/2, π/2] × [0, π/2]``."""
    return np.column_stack([rng.uniform(-np.pi / 2, np.pi / 2, n), rng.uniform(0, np.pi / 2, n)])


def swing_samples(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """States ``(n, 8)`` and commands ``(n, 2)`` around a brachiation swing (the region a
    brachiation plan visits): q1 ∈ ±0.6, q2 ∈ ±2.3, dq ∈ ±(3, 15), qm1 ∈ ±1.5, qm2 ∈ [0, 1.5],
    dqm ∈ ±10, commands in the box."""
    x = np.column_stack(
        [
            rng.uniform(-0.6, 0.6, n),
            rng.uniform(-2.3, 2.3, n),
            rng.uniform(-3, 3, n),
            rng.uniform(-15, 15, n),
            rng.uniform(-1.5, 1.5, n),
            rng.uniform(0, 1.5, n),
            rng.uniform(-10, 10, n),
            rng.uniform(-10, 10, n),
        ]
    )
    return x, random_commands(rng, n)


def mass_error_residual(x: np.ndarray, u: np.ndarray, subsystem: int = 2) -> np.ndarray:
    """True minus nominal joint accelerations ``(N, 2)`` (rows 2-3 of f; the mass error of
    SPEC §10) in ``subsystem``."""
    from agents.brachiation.problem import BrachiatorDynamics
    from brachiation_env.params import nominal_params, true_params

    nom = BrachiatorDynamics(nominal_params().subsystem(subsystem))
    true = BrachiatorDynamics(true_params().subsystem(subsystem))
    return (true.f(x, u) - nom.f(x, u))[:, 2:4]


def true_swing_rollouts(
    rng: np.random.Generator, n_rollouts: int, n_steps: int = 150
) -> tuple[np.ndarray, np.ndarray]:
    """States and commands along brachiation swings of the true plant (subsystem 2, from the
    rear-bar posture of a 0.40-m grasp) under randomly switched noisy commands (RK4, 0.01 s):
    the kind of data iLQG-LD sees. Returns ``(n_rollouts · n_steps, 8)`` and ``(…, 2)``."""
    from agents.brachiation.problem import BrachiatorDynamics
    from brachiation_env.hybrid import grasp_posture_state
    from brachiation_env.params import true_params

    plant = BrachiatorDynamics(true_params().subsystem(2))
    lo, hi = np.array([-np.pi / 2, 0.0]), np.array([np.pi / 2, np.pi / 2])
    xs, us = [], []
    for _ in range(n_rollouts):
        x = grasp_posture_state(0.40, true_params().robot)[None]
        base = np.clip(np.array([np.pi / 2, 0.0]) + rng.normal(0, [0.3, 0.3]), lo, hi)
        for k in range(n_steps):
            u = np.clip(base + rng.normal(0, [0.3, 0.2]), lo, hi)[None]
            if k % 40 == 39:
                base = np.clip(base + rng.normal(0, [1.0, 0.4]), lo, hi)
            xs.append(x[0].copy())
            us.append(u[0])
            x = plant.step(x, u, 0.01, "rk4")
    return np.array(xs), np.array(us)


@functools.lru_cache(maxsize=1)
def swing_residual_lwpr():
    """An LWPR of the mass-error residual on z = (x; u) (10 inputs, 2 outputs, SPEC §10
    settings init_D 10, init_alpha 50, w_gen 0.2) trained on 40 true-plant swings (6000
    samples, seed 7). Cached: treat it as read-only."""
    from agents.learning.lwpr import LWPR

    x, u = true_swing_rollouts(np.random.default_rng(7), 40)
    y = mass_error_residual(x, u)
    model = LWPR(10, 2, norm_in=NORM_IN, init_D=10.0, init_alpha=50.0, w_gen=0.2)
    model.norm_out = y.std(axis=0)
    model.update(np.column_stack([x, u]), y)
    return model


class Pendulum:
    """θ̈ = −(g/l) sin θ − b θ̇ + u (unit inertia); a batched :class:`agents.control.types.Dynamics`.

    The small test dynamics of the solver tests (iLQR, temporal optimisation, iLQG-LD).

    Args:
        g: g/l [1/s²].
        b: Viscous damping [1/s].
    """

    n_x, n_u = 2, 1

    def __init__(self, g: float = 9.81, b: float = 0.1) -> None:
        self.g, self.b = g, b

    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``(N, 2)``."""
        return np.stack([x[:, 1], -self.g * np.sin(x[:, 0]) - self.b * x[:, 1] + u[:, 0]], axis=1)

    def linearize(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(f, f_x, f_u)``: ``(N, 2)``, ``(N, 2, 2)``, ``(N, 2, 1)``."""
        n = x.shape[0]
        fx = np.zeros((n, 2, 2))
        fx[:, 0, 1] = 1.0
        fx[:, 1, 0] = -self.g * np.cos(x[:, 0])
        fx[:, 1, 1] = -self.b
        fu = np.zeros((n, 2, 1))
        fu[:, 1, 0] = 1.0
        return self.f(x, u), fx, fu

    def f_x(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``(N, 2, 2)``."""
        return self.linearize(x, u)[1]

    def f_u(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``(N, 2, 1)``."""
        return self.linearize(x, u)[2]


class GraspAtController:
    """A user-registered robustness controller (module level: worker processes import it).

    Holds the command that keeps the start's servos where they are and commands the grasp
    after ``steps`` steps: it never reaches the bar, so every episode fails, cheaply and
    deterministically (what the benchmark's plumbing tests need).
    """

    name = "grasp_at"
    learns = False

    def __init__(self, steps: int = 20) -> None:
        self.steps = int(steps)

    def prepare(self, task, plant, seed):
        from agents.brachiation.controllers import Prepared

        return Prepared(_GraspAtPolicy(self.steps), 0, {"steps": self.steps})


class _GraspAtPolicy:
    def __init__(self, steps: int) -> None:
        self.steps = steps

    def run_episode(self, env, seed, options):
        from agents.brachiation.controllers import EpisodeOutcome
        from agents.brachiation.problem import hold_command

        base = env.unwrapped
        obs, info = env.reset(seed=seed, options=options)
        box = base.params.box
        u = hold_command(obs[:8], box.low, box.high)
        J, grasps = 0.0, []
        for k in range(self.steps):
            obs, r, term, trunc, info = env.step(base.command_to_action(u, k == self.steps - 1))
            J -= float(r)
            if "grasp_distance" in info:
                grasps.append(float(info["grasp_distance"]))
            if term or trunc:
                break
        return EpisodeOutcome(grasps, False, J, k + 1)


def session_processes(sid: int) -> list[tuple[int, str]]:
    """``(pid, command line)`` of every process of session ``sid`` still running (no zombies).

    For the fault tests: a run started with ``start_new_session=True`` owns session ``sid`` =
    its pid, and its workers inherit it (an unreaped zombie may linger; it does not run).
    """
    import subprocess

    out = subprocess.run(
        ["ps", "-ww", "-o", "pid=,stat=,args=", "-g", str(sid)], capture_output=True, text=True
    ).stdout
    rows = []
    for line in out.splitlines():
        parts = line.split(None, 2)
        if len(parts) >= 2 and "Z" not in parts[1]:
            rows.append((int(parts[0]), parts[2] if len(parts) > 2 else ""))
    return rows


def phase1_agent(n_knots: int = 5, model=None):
    """An :class:`~agents.brachiation.learning.ILQGLDAgent` of the first brachiation on the
    true env: a constant feedback law of ``n_knots`` (16-dim state, zero gains), optionally
    with ``model`` as its LWPR residual (what the file tests save and corrupt)."""
    import gymnasium as gym

    import brachiation_env  # noqa: F401  (registers the ids)
    from agents.brachiation.learning import ILQGLDAgent
    from agents.control.feedback import FeedbackPlan
    from brachiation_env.constants import ENV_ID

    env = gym.make(ENV_ID)
    agent = ILQGLDAgent(env, (1,))
    if model is not None:
        agent.models[1] = model
    box = env.unwrapped.params.box
    n = n_knots
    agent.laws[1] = FeedbackPlan(
        [np.zeros((n + 1, 16))], [np.zeros((n, 2)) + box.high / 2], [np.zeros((n, 2, 16))],
        [0.01], box.low, box.high,
    )  # fmt: skip
    return agent


class NoKernels:
    """A residual model behind its public ``predict``/``predict_J`` only.

    The composite model then takes its NumPy / knot-by-knot paths, the reference of the fused
    compiled ones.
    """

    def __init__(self, model):
        self.model = model

    def predict(self, z, cutoff=0.0):
        return self.model.predict(z, cutoff)

    def predict_J(self, z, cutoff=0.0):
        return self.model.predict_J(z, cutoff)


def near_target_state(phase: int, short: float = 0.001, bars=(0.40, 0.42, 0.46)) -> np.ndarray:
    """A state of ``phase`` at rest whose free gripper is ``short`` m short of its target bar
    (the true plant's subsystem of the phase; the registered bars)."""
    from brachiation_env.hybrid import target_posture
    from brachiation_env.params import true_params

    sub = true_params().subsystem(1 if phase % 2 == 0 else 2)
    x = np.zeros(8)
    x[:2] = target_posture(bars[phase] - short, sub.robot)
    return x
