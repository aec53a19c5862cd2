"""Builds the brachiation optimal-control problems (the only agents module that knows the robot).

Turns the physics of :mod:`brachiation_env` into the generic :class:`agents.control.ocp.HybridProblem`
that :mod:`agents.control.ilqr` solves: swing-up to the first bar, one brachiation to the next bar,
and the multi-phase movement (swing-up + brachiations, subsystem sequence 1, 2, 1, SPEC §5.1)
with the composite cost of SPEC §7 (eq. 9).

Shipped defaults (see :class:`TaskSettings` and the README for how they were chosen):
Δt⁰ = 0.01 s with RK4 per step; swing-up N = 400 knots (4.0 s); each brachiation N = 70
knots (0.7 s); weights of :class:`brachiation_env.costs.CostWeights`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal, cast, get_args

import numpy as np
from numpy.typing import ArrayLike

from agents.control.discretisation import Integrator, euler_jacobians
from agents.control.ocp import HybridProblem, Phase, Switch
from agents.control.types import Array, RunningCostDerivatives
from brachiation_env import _kernels
from brachiation_env import dynamics as dyn
from brachiation_env.costs import (
    RUNNING_TERMS,
    CostWeights,
    running_cost_derivatives,
    running_cost_terms,
    target_cost_derivatives,
    target_cost_terms,
    target_vector,
)
from brachiation_env.hybrid import (
    DEFAULT_BARS,
    GAMMA,
    PhaseSpec,
    grasp_posture_state,
    target_posture,
    task_phases,
    transition,
)
from brachiation_env.params import BrachiatorParams, MaccepaParams, RobotParams

from . import _kernels as _rollout_kernels

__all__ = [
    "BrachiatorDynamics",
    "BrachiationRunningCost",
    "GripperTargetCost",
    "GraspTransition",
    "TaskSettings",
    "Task",
    "TASKS",
    "phase_problem",
    "multi_phase_problem",
    "initial_controls",
    "swing_up_controls",
    "phase_kinds",
    "COMMAND_AT_GRASP",
    "hold_command",
]

#: A command in the next subsystem's coordinates after a grasp: u1 changes sign with qm1,
#: u2 is kept (SPEC §5.2; the env maps its pending commands the same way).
COMMAND_AT_GRASP = np.diag([-1.0, 1.0])


def hold_command(x0: ArrayLike, u_min: ArrayLike | None, u_max: ArrayLike | None) -> Array:
    """The command that holds a state's servos where they are, ``clip((qm1, qm2), box)``.

    What a delayed plant applies before the first command arrives (docs/plant.md), and the
    "previous command" of a phase's first knot for models that keep one.
    """
    x = np.asarray(x0, dtype=float)
    lo = -np.inf if u_min is None else np.asarray(u_min, dtype=float)
    hi = np.inf if u_max is None else np.asarray(u_max, dtype=float)
    return np.clip(x[4:6], lo, hi)


#: What a plan covers: the swing-up, one brachiation or the whole movement (the CLI's ``--task``).
Task = Literal["swing-up", "brachiation", "multi"]
TASKS: tuple[str, ...] = get_args(Task)


class BrachiatorDynamics:
    """The analytic brachiator dynamics of one subsystem as a :class:`agents.control.types.Dynamics`.

    Args:
        params: Parameters of the subsystem (e.g. ``nominal_params().subsystem(2)``).
    """

    n_x = dyn.N_X
    n_u = dyn.N_U

    def __init__(self, params: BrachiatorParams) -> None:
        self.params = params
        self._packed = params.packed

    def f(self, x: Array, u: Array) -> Array:
        """``dx/dt``, eq. (7).

        Batches of C-contiguous float64 ``(N, 8)``/``(N, 2)`` arrays (what the solver passes
        in its rollouts) go straight to the compiled kernel; anything else through the
        validating :func:`brachiation_env.dynamics.f`.
        """
        if (
            isinstance(x, np.ndarray)
            and isinstance(u, np.ndarray)
            and x.ndim == 2
            and u.ndim == 2
            and x.dtype == np.float64
            and u.dtype == np.float64
            and x.flags.c_contiguous
            and u.flags.c_contiguous
            and x.shape[1] == dyn.N_X
            and u.shape == (x.shape[0], dyn.N_U)
        ):
            out = np.empty_like(x)
            _kernels.f_batch(x, u, self._packed, out)
            return out
        return dyn.f(x, u, self.params)

    def step(self, x: Array, u: Array, dt: float, integrator: str = "euler") -> Array:
        """Optional fast path of the solver: one compiled ``integrator`` step for a batch.

        Equals :func:`agents.control.discretisation.discrete_step` on this dynamics (tested); one kernel call
        per knot instead of four ``f`` calls and the array arithmetic between them.
        """
        x = np.ascontiguousarray(x, dtype=np.float64)
        u = np.ascontiguousarray(u, dtype=np.float64)
        out = np.empty_like(x)
        _kernels.step_batch(x, u, self._packed, float(dt), 1, integrator == "rk4", out)
        return out

    def rollout_feedback(
        self,
        x0: Array,
        uff: Array,
        xbar: Array,
        gains: Array,
        u_min: Array,
        u_max: Array,
        dt: float,
        integrator: str,
    ) -> tuple[Array, Array]:
        """Optional fast path of the solver: a whole phase of batched closed-loop rollout.

        ``u_k = clip(uff_k + L_k (x_k − x̄_k))`` then one ``integrator`` step, for every batch
        member, in one compiled call (equal to the solver's generic loop; tested).

        Args:
            x0: Start states ``(na, 8)``.
            uff: Feed-forward commands ``(N, na, 2)``.
            xbar: Nominal states ``(N + 1, 8)``.
            gains: Feedback gains ``(N, 2, 8)``.
            u_min: Lower command bound ``(2,)``.
            u_max: Upper command bound ``(2,)``.
            dt: Step [s].
            integrator: ``"rk4"`` or ``"euler"``.

        Returns:
            States ``(N + 1, na, 8)`` and applied commands ``(N, na, 2)``.
        """
        n, na = uff.shape[0], uff.shape[1]
        X = np.empty((n + 1, na, dyn.N_X))
        U = np.empty((n, na, dyn.N_U))
        c = np.ascontiguousarray
        _rollout_kernels.closed_loop_rollout(
            c(x0, dtype=np.float64),
            c(uff, dtype=np.float64),
            c(xbar, dtype=np.float64),
            c(gains, dtype=np.float64),
            c(u_min, dtype=np.float64),
            c(u_max, dtype=np.float64),
            self._packed,
            float(dt),
            integrator == "rk4",
            X,
            U,
        )
        return X, U

    def discrete_jacobians(
        self, x: Array, u: Array, dt: float, integrator: str
    ) -> tuple[Array, Array, Array]:
        """Optional fast path of the linearisation: ``(∂x_{k+1}/∂Δt, A, B)`` for a batch.

        RK4 in one compiled pass (the four stage linearisations and the chain rule, equal to
        the generic :func:`agents.control.discretisation.discrete_jacobians`; tested); Euler
        (eq. 12) from one :meth:`linearize`.
        """
        x = np.ascontiguousarray(x, dtype=np.float64)
        u = np.ascontiguousarray(u, dtype=np.float64)
        if integrator != "rk4":
            return euler_jacobians(*self.linearize(x, u), dt)
        n = x.shape[0]
        d_dt, A, B = (
            np.empty((n, dyn.N_X)),
            np.empty((n, dyn.N_X, dyn.N_X)),
            np.empty((n, dyn.N_X, dyn.N_U)),
        )
        _rollout_kernels.rk4_step_jacobians(x, u, self._packed, float(dt), d_dt, A, B)
        return d_dt, A, B

    def f_x(self, x: Array, u: Array) -> Array:
        """``∂f/∂x``."""
        return dyn.f_x(x, u, self.params)

    def f_u(self, x: Array, u: Array) -> Array:
        """``∂f/∂u``."""
        return dyn.f_u(x, u, self.params)

    def linearize(self, x: Array, u: Array) -> tuple[Array, Array, Array]:
        """``(f, f_x, f_u)`` in one compiled pass."""
        return dyn.linearize(x, u, self.params)

    def __repr__(self) -> str:
        return f"BrachiatorDynamics(link1_mass={self.params.robot.link1.mass})"


def _batch_of(x: Array, u: Array | None = None) -> bool:
    """A batch of states ``(N, 8)`` (with commands ``(N, 2)``): the compiled costs' input."""
    if x.ndim != 2 or x.shape[1] != dyn.N_X:
        return False
    return u is None or u.shape == (x.shape[0], dyn.N_U)


class BrachiationRunningCost:
    """``h = uᵀR1u + R2F²`` (SPEC §7) as a :class:`agents.control.types.RunningCost`.

    Args:
        weights: Cost weights.
        maccepa: MACCEPA parameters (F is the spring tension).
        gauss_newton: Drop the ``F F_xx`` term of ``h_xx`` so it stays PSD (default True).
    """

    def __init__(
        self, weights: CostWeights, maccepa: MaccepaParams, gauss_newton: bool = True
    ) -> None:
        self.weights = weights
        self.maccepa = maccepa
        self.gauss_newton = gauss_newton
        self._effort = np.array(weights.effort, dtype=float)
        m = maccepa
        self._mp = np.array([m.spring_constant, m.lever_length, m.pin_displacement, m.drum_radius])

    def h_terms(self, x: Array, u: Array) -> dict[str, Array]:
        """``{"effort": ..., "tension": ...}``."""
        return running_cost_terms(x, u, self.weights, self.maccepa)

    def h(self, x: Array, u: Array) -> Array:
        """Cost density (a batch in one compiled call; the sum of :meth:`h_terms`)."""
        xb, ub = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
        if not _batch_of(xb, ub):  # not a clean batch: the validating reference
            terms = self.h_terms(x, u)
            return cast(Array, sum(terms[k] for k in RUNNING_TERMS))
        out = np.empty(xb.shape[0])
        _rollout_kernels.running_cost_values(
            np.ascontiguousarray(xb), np.ascontiguousarray(ub), self._effort,
            float(self.weights.tension), self._mp, out,
        )  # fmt: skip
        return out

    def h_derivatives(self, x: Array, u: Array) -> RunningCostDerivatives:
        """All derivatives (batched; a batch in one compiled call)."""
        xb, ub = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
        if not _batch_of(xb, ub):  # not a clean batch: the validating reference
            return RunningCostDerivatives(
                *running_cost_derivatives(x, u, self.weights, self.maccepa, self.gauss_newton)
            )
        n, nx, nu = xb.shape[0], xb.shape[1], ub.shape[1]
        out = RunningCostDerivatives(
            np.empty((n, nx)), np.empty((n, nu)), np.empty((n, nx, nx)),
            np.empty((n, nu, nx)), np.empty((n, nu, nu)),
        )  # fmt: skip
        _rollout_kernels.running_cost_derivatives_into(
            np.ascontiguousarray(xb), np.ascontiguousarray(ub), self._effort,
            float(self.weights.tension), self._mp, bool(self.gauss_newton), *out,
        )  # fmt: skip
        return out


class GripperTargetCost:
    """``(y − y*)ᵀ Q (y − y*)`` on the free gripper's position and velocity (φ or ψ_j, SPEC §7).

    Args:
        interval: The target bar's distance ahead of the held bar [m].
        q_diag: diag(Q) on (r_x, r_y, v_x, v_y).
        robot: Kinematics of the subsystem the state is expressed in.
    """

    def __init__(self, interval: float, q_diag: Sequence[float], robot: RobotParams) -> None:
        self.interval = float(interval)
        self.y_target = target_vector(self.interval)
        self.q_diag = tuple(float(q) for q in q_diag)
        self.robot = robot
        self._q = np.array(self.q_diag, dtype=float)
        self._l1, self._l2 = float(robot.link1.length), float(robot.link2.length)

    def phi_terms(self, x: Array) -> dict[str, Array]:
        """``{"position": ..., "velocity": ...}``."""
        return target_cost_terms(x, self.y_target, self.q_diag, self.robot)

    def phi(self, x: Array) -> Array:
        """Cost value (float for one state, ``(N,)`` for a batch in one compiled call)."""
        xb = np.asarray(x, dtype=float)
        if not _batch_of(xb):  # one state or a bad shape: the reference
            t = self.phi_terms(x)
            return t["position"] + t["velocity"]
        out = np.empty(xb.shape[0])
        _rollout_kernels.target_cost_values(
            np.ascontiguousarray(xb), self.y_target, self._q, self._l1, self._l2, out
        )
        return out

    def phi_x(self, x: Array) -> Array:
        """Gradient."""
        return target_cost_derivatives(x, self.y_target, self.q_diag, self.robot)[0]

    def phi_xx(self, x: Array) -> Array:
        """Gauss-Newton Hessian ``2 Yᵀ Q Y``."""
        return target_cost_derivatives(x, self.y_target, self.q_diag, self.robot)[1]

    def phi_derivatives(self, x: Array) -> tuple[Array, Array]:
        """``(phi_x, phi_xx)`` from one compiled evaluation (the solver's optional hook, types.py)."""
        xb = np.asarray(x, dtype=float)
        single = xb.ndim == 1
        if single:
            xb = xb[None, :]
        if not _batch_of(xb):  # a bad shape: the reference's error
            return target_cost_derivatives(x, self.y_target, self.q_diag, self.robot)
        n = xb.shape[0]
        grad, hess = np.empty((n, dyn.N_X)), np.empty((n, dyn.N_X, dyn.N_X))
        _rollout_kernels.target_cost_derivatives_into(
            np.ascontiguousarray(xb), self.y_target, self._q, self._l1, self._l2, grad, hess
        )
        return (grad[0], hess[0]) if single else (grad, hess)


class GraspTransition:
    """The grasp map of SPEC §5.2 (eqs. 2, 13), optionally with the gripper's re-seating.

    Without ``posture``: Δ, the re-labelling of the state in the new bar's frame, and its
    constant Jacobian Γ. With ``posture`` (the ideal grasp angles (q1*, q2*) for the bar):
    the configuration is first set to that posture — the env's ``reseat`` (the paper's
    footnote 6: the grabber pulls the gripper onto the bar) — keeping velocities and motor
    states, so ``x⁺ = Δ(S x⁻ + s)`` and ``Γ = Γ_Δ S`` with ``S = diag(0, 0, 1, …, 1)``. The
    planner then predicts exactly what the env does at a successful grasp.
    """

    def __init__(self, posture: ArrayLike | None = None) -> None:
        self.posture = None if posture is None else np.asarray(posture, dtype=np.float64).reshape(2)
        self._gamma = GAMMA.copy()
        if self.posture is not None:
            self._gamma[:, :2] = 0.0

    def Delta(self, x: Array) -> Array:  # noqa: N802
        """Post-grasp state in the new bar's frame."""
        if self.posture is None:
            return transition(x)
        x = np.array(x, dtype=np.float64, copy=True)
        x[..., :2] = self.posture
        return transition(x)

    def Gamma(self, x: Array) -> Array:  # noqa: N802
        """∂Δ/∂x (constant)."""
        x = np.asarray(x)
        return (
            self._gamma.copy()
            if x.ndim == 1
            else np.broadcast_to(self._gamma, (x.shape[0], 8, 8)).copy()
        )


@dataclass(frozen=True)
class TaskSettings:
    """Horizons and weights of the brachiation problems.

    Attributes:
        dt: Nominal step Δt⁰ of every phase [s] (SPEC §9).
        swing_up_steps: Knots N_0 of the swing-up (4.0 s at Δt⁰ = 0.01 s; the 3.0 s first
            guessed lands in poor local minima with RK4 physics, SPEC §9; at 4.0 s the lone
            swing-up grasps within 0.4 mm at J 16.01, README "Results").
        brachiation_steps: Knots N_j of each brachiation *within the multi-phase movement*
            (0.7 s: the swing carries the momentum of the previous phase).
        single_brachiation_steps: Knots of a brachiation planned *on its own*, from rest at
            the ideal grasp posture (2.2 s). From rest one forward swing is too weak: a scan
            over 0.60-0.90 s gets no closer than 0.023 m (best at 0.70 s; SPEC §9's 0.8 s ends
            0.10 m short); with a back-swing first, 2.2 s reaches the bar within 0.2 mm.
        weights: Composite-cost weights (SPEC §7).
        damping: Damping rule of the flipped model (SPEC §2.2).
        reseat: Model the env's re-seating at a grasp in the transition (see
            :class:`GraspTransition`); must match the env's ``reseat`` (default True in both).
        integrator: Discretisation of each phase, ``"rk4"`` (default) or ``"euler"`` (eq. 12).
            Euler at Δt = 0.01 s inflates the pendulum's swing amplitude by about
            (1 + (ωΔt)²)^(N/2) ≈ 1.45 over the 3-s swing-up (ω ≈ 5 rad/s): a plan that uses
            that spurious energy misses the bar by 0.8 m on the RK4 plant, so RK4 is the
            default; ``"euler"`` reproduces the paper's eq. (12).
    """

    dt: float = 0.01
    swing_up_steps: int = 400
    brachiation_steps: int = 70
    single_brachiation_steps: int = 220
    weights: CostWeights = field(default_factory=CostWeights)
    damping: str = "per_link"
    reseat: bool = True
    integrator: Integrator = "rk4"

    def steps(self, spec: PhaseSpec, single: bool = False) -> int:
        """Knots of a phase (``single``: planned on its own rather than in the movement)."""
        if spec.kind == "swing-up":
            return self.swing_up_steps
        return self.single_brachiation_steps if single else self.brachiation_steps


def _start_state(
    phases: tuple[PhaseSpec, ...], j: int, params: BrachiatorParams, damping: str
) -> Array:
    if j == 0:
        return np.zeros(dyn.N_X)
    prev = phases[j - 1]
    return grasp_posture_state(prev.interval, params.subsystem(prev.subsystem, damping).robot)


def _phase(
    spec: PhaseSpec, params: BrachiatorParams, settings: TaskSettings, single: bool = False
) -> Phase:
    sub = params.subsystem(spec.subsystem, settings.damping)
    return Phase(
        dynamics=BrachiatorDynamics(sub),
        running_cost=BrachiationRunningCost(settings.weights, sub.maccepa),
        n_steps=settings.steps(spec, single),
        dt=settings.dt,
        integrator=settings.integrator,
        name=f"{spec.kind}{spec.index}" if spec.kind == "brachiation" else "swing-up",
    )


def phase_problem(
    params: BrachiatorParams,
    phase: int,
    bars: Sequence[float] = DEFAULT_BARS,
    settings: TaskSettings | None = None,
    x0: Array | None = None,
    target_offset: Sequence[float] = (0.0, 0.0),
    n_steps: int | None = None,
) -> HybridProblem:
    """A single-phase problem: phase ``phase`` of the task on its own (paper Sect. 4.1, Fig. 5).

    Args:
        params: Subsystem-1 parameters of the model to plan with (nominal or true).
        phase: 0 = swing-up, j ≥ 1 = brachiation to bar ``j``.
        bars: Bar intervals [m].
        settings: Horizons and weights.
        x0: Start state (default: the phase's nominal start).
        target_offset: (dx, dy) added to the target bar position [m] (artificial targets
            of Algorithm 2).
        n_steps: Knots (default :meth:`TaskSettings.steps` for a phase planned on its own).
    """
    settings = settings or TaskSettings()
    phases = task_phases(tuple(bars))
    if not (isinstance(phase, (int, np.integer)) and 0 <= phase < len(phases)):
        raise ValueError(f"phase must be an int in [0, {len(phases) - 1}], got {phase!r}")
    spec = phases[phase]
    sub = params.subsystem(spec.subsystem, settings.damping)
    terminal = GripperTargetCost(spec.interval, settings.weights.terminal, sub.robot)
    if any(target_offset):
        terminal.y_target = terminal.y_target + np.array([*target_offset, 0.0, 0.0])
    x0 = (
        _start_state(phases, phase, params, settings.damping)
        if x0 is None
        else np.asarray(x0, float)
    )
    ph = _phase(spec, params, settings, single=True)
    if n_steps is not None:
        ph = replace(ph, n_steps=n_steps)
    return HybridProblem(
        phases=(ph,),
        switches=(),
        terminal_cost=terminal,
        x0=x0,
        u_min=params.box.low,
        u_max=params.box.high,
    )


def multi_phase_problem(
    params: BrachiatorParams,
    bars: Sequence[float] = DEFAULT_BARS,
    settings: TaskSettings | None = None,
) -> HybridProblem:
    """Swing-up + brachiations as one hybrid problem (eq. 9): ψ_j at each grasp, φ at the end."""
    settings = settings or TaskSettings()
    phases = task_phases(tuple(bars))
    switches = []
    for spec in phases[:-1]:
        sub = params.subsystem(spec.subsystem, settings.damping)
        via = GripperTargetCost(spec.interval, settings.weights.via_weights, sub.robot)
        posture = target_posture(spec.interval, sub.robot) if settings.reseat else None
        switches.append(
            Switch(transition=GraspTransition(posture), via_cost=via, name=f"grasp{spec.index + 1}")
        )
    last = phases[-1]
    terminal = GripperTargetCost(
        last.interval,
        settings.weights.terminal,
        params.subsystem(last.subsystem, settings.damping).robot,
    )
    return HybridProblem(
        phases=tuple(_phase(s, params, settings) for s in phases),
        switches=tuple(switches),
        terminal_cost=terminal,
        x0=np.zeros(dyn.N_X),
        u_min=params.box.low,
        u_max=params.box.high,
    )


def _square_wave(n: int, dt: float, freq: float, amp: float) -> Array:
    t = np.arange(n) * dt
    return amp * np.sign(np.sin(2 * math.pi * freq * t) + 1e-12)


def swing_up_controls(phase: Phase, freq: float = 0.6, u2: float = math.pi / 4) -> Array:
    """Pumping guess for the swing-up (SPEC §9).

    A square wave ±π/2 in u1 at ``freq`` Hz (the hanging pendulum's frequency is ≈ 0.67 Hz)
    with constant pretension ``u2``.
    """
    u = np.empty((phase.n_steps, 2))
    u[:, 0] = _square_wave(phase.n_steps, phase.dt, freq, math.pi / 2)
    u[:, 1] = u2
    return u


def initial_controls(problem: HybridProblem, kinds: Sequence[str]) -> list[Array]:
    """Initial commands per phase (SPEC §9).

    The swing-up pumping guess of :func:`swing_up_controls`; a brachiation u = (+π/2, 0)
    (toward the swing).
    """
    out = []
    for ph, kind in zip(problem.phases, kinds, strict=True):
        if kind == "swing-up":
            u = swing_up_controls(ph)
        else:
            u = np.zeros((ph.n_steps, 2))
            u[:, 0] = math.pi / 2
        out.append(problem.clip(u))
    return out


def phase_kinds(task: str, bars: Sequence[float] = DEFAULT_BARS) -> list[str]:
    """Kinds of the phases of ``task`` (for :func:`initial_controls`)."""
    if task == "multi":
        return [p.kind for p in task_phases(tuple(bars))]
    return ["swing-up" if task == "swing-up" else "brachiation"]
