"""Gymnasium environment of the VSA brachiating robot: swing-up, then brachiation bar to bar.

A thin shell over :mod:`brachiation_env.dynamics` (physics), :mod:`brachiation_env.hybrid`
(phases and grasp transition) and :mod:`brachiation_env.costs` (the composite cost).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from numbers import Real
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import _kernels
from .constants import MAX_EPISODE_STEPS
from .costs import CostWeights
from .dynamics import N_X
from .hybrid import (
    DEFAULT_BARS,
    GRASP_TOLERANCE,
    PhaseSpec,
    bar_positions,
    grasp_posture_state,
    reseat,
    task_phases,
    transition,
)
from .integrators import INTEGRATORS, STABILITY_MARGIN, STEP_LIMIT, max_stable_substep
from .params import DAMPING_MODES, P_TE1, P_TE2, TABLE1_MASS_CHANGE, BrachiatorParams
from .plant import PLANT_BASES, Plant, resolve_plant
from .snapshots import check_keys, generator_from_state, snapshot_array, snapshot_float

if TYPE_CHECKING:
    from .render import Renderer

__all__ = [
    "BrachiationEnv",
    "GRASP_MODES",
    "OBS_NAMES",
    "ENV_DEFAULTS",
    "INFO_KEYS",
    "CONDITIONAL_INFO_KEYS",
    "STATE_BOUND",
    "DIVERGENCE_PENALTY",
]

GRASP_MODES = ("commanded", "auto")
#: Entries of the observation vector.
OBS_NAMES = (
    "q1",
    "q2",
    "dq1",
    "dq2",
    "qm1",
    "qm2",
    "dqm1",
    "dqm2",
    "bar_dx",  # next bar minus free gripper, x [m] (current bar's frame)
    "bar_dy",  # next bar minus free gripper, y [m]
    "phase_fraction",  # phase index / max(1, number of phases - 1)
)
#: Upper bound of ``substeps`` (one ``step`` must return in bounded time).
MAX_SUBSTEPS = 10_000
#: Keyword arguments of :class:`BrachiationEnv` and their defaults (documented in the class).
ENV_DEFAULTS: dict[str, Any] = {
    "plant": "true",
    "mass_change": None,
    "bars": DEFAULT_BARS,
    "dt": 0.01,
    "integrator": "rk4",
    "substeps": 2,
    "grasp": "commanded",
    "reseat": True,
    "damping": "per_link",
    "cost_weights": None,
    "grasp_tolerance": GRASP_TOLERANCE,
    "time_limit": None,
    "start_phase": 0,
    "render_mode": None,
}
#: Shortest control interval [s] (10 kHz; an episode's step count and ``render_fps`` stay
#: finite integers).
MIN_DT = 1e-4
#: Longest episode [s] (an hour of robot time: at most 3.6e7 steps at ``MIN_DT``).
MAX_TIME_LIMIT = 3600.0
#: Steps per episode when ``time_limit`` is not given; equals the registered ``max_episode_steps``.
DEFAULT_MAX_STEPS = MAX_EPISODE_STEPS
#: Bound on the Euclidean norm of the 8-dim state (rad, rad/s): a step whose new state has
#: ``‖x‖₂ > STATE_BOUND`` (or a non-finite entry) terminates with ``"state bound"``. Physically
#: reachable states stay below ~50 (60 s of random and resonant bang-bang commands, RK4 at
#: 2 ms: |dq| ≤ 31 rad/s, |dqm| ≤ 23 rad/s, |q|, |qm| ≤ 3.1 rad, Δm from −0.9 to +3 kg).
STATE_BOUND = 1e3
#: The reward of a step that leaves the state bound, exactly ``−DIVERGENCE_PENALTY``.
DIVERGENCE_PENALTY = 1e6
#: Keys of :meth:`BrachiationEnv.snapshot`.
_SNAPSHOT_KEYS = (
    "state", "phase", "time", "steps", "episode", "diverged", "walk", "pending", "pulses", "rng",
)  # fmt: skip
#: Keys of ``info`` after every ``reset`` and ``step`` (see the class docstring).
INFO_KEYS = (
    "phase",
    "subsystem",
    "time",
    "gripper_position",
    "gripper_world",
    "distance_to_bar",
    "grasp",
    "cost_terms",
    "terminal_cost",
    "is_success",
)
#: Keys that a ``step``'s ``info`` holds only in the situations the class docstring names.
CONDITIONAL_INFO_KEYS = (
    "grasp_distance",
    "pre_grasp_state",
    "termination",
    "truncation",
    "diverged_state",
    "applied_command",
)


def _real(name: str, value: Any) -> float:
    """``value`` as a float if it is a real number (``bool`` and strings are refused)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, Real):
        raise TypeError(f"{name} must be a real number, got {value!r} ({type(value).__name__})")
    return float(value)


def _distance(dx: float, dy: float) -> float:
    """``√(dx² + dy²)``, as the batched env's kernel computes it.

    ``math.hypot`` rounds differently from the compiled code; so both envs agree bit for bit.
    """
    return math.sqrt(dx * dx + dy * dy)


def _state_norm(x: np.ndarray) -> float:
    """``‖x‖₂`` of the 8-dim state, summed left to right like the batched env's kernel.

    Python floats: no numpy temporaries, no overflow warning; NaN and inf propagate.
    """
    a, b, c, d, e, f, g, h = x.tolist()
    return math.sqrt(a * a + b * b + c * c + d * d + e * e + f * f + g * g + h * h)


def _choice(name: str, value: Any, allowed: tuple[str, ...]) -> str:
    """``value`` if it is one of the strings ``allowed``."""
    if not isinstance(value, str):
        raise TypeError(
            f"{name} must be a str, one of {allowed}, got {value!r} ({type(value).__name__})"
        )
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
    return value


class BrachiationEnv(gym.Env):
    """Two-link underactuated brachiating robot with a MACCEPA variable stiffness actuator.

    ## Description
    The robot hangs from a bar by one gripper; its only actuator is a MACCEPA at the elbow
    with two position-controlled servos (equilibrium position ``qm1`` and spring pretension
    ``qm2``). The task (Radulescu et al., Sect. 4): swing up from the suspended posture and
    grasp the first bar ``bars[0]`` m ahead, then brachiate to the bars ``bars[1]``,
    ``bars[2]``, ... m further on. Each grasp swaps the holding link (subsystem 1 <-> 2)
    through the transition map Δ.

    ## Action Space
    ``Box(-1, 1, (3,))`` with ``grasp="commanded"``, ``Box(-1, 1, (2,))`` with ``"auto"``.

    | index | meaning | mapping |
    |---|---|---|
    | 0 | equilibrium command u1 | −1 ↦ −π/2 rad, +1 ↦ +π/2 rad |
    | 1 | pretension command u2 | −1 ↦ 0 rad, +1 ↦ π/2 rad |
    | 2 | grasp (commanded only) | > 0: close the free gripper at the end of the step |

    Entries outside [−1, 1] are clipped; a non-finite action raises ``ValueError`` and
    leaves the state unchanged.

    ## Observation Space
    ``Box(-inf, inf, (11,))``: the 8-dim state ``[q1, q2, dq1, dq2, qm1, qm2, dqm1, dqm2]``
    in the current subsystem's frame (``env.unwrapped.state``), then the next bar relative
    to the free gripper ``(bar_dx, bar_dy)`` [m] and ``phase_fraction`` (see ``OBS_NAMES``).

    ## Rewards
    Minus the composite cost of eq. (9), so an episode's return is ``−J``:
    ``−h(x, u)·dt`` every step (``h = uᵀR1u + R2F²``), ``−ψ_j`` at a successful
    intermediate grasp, ``−φ`` at the episode's end (last bar grasped, or the time limit)
    against the current target. Every term is in ``info["cost_terms"]``. A step that leaves
    the state bound instead earns exactly ``−1e6`` (``DIVERGENCE_PENALTY``; its only cost term
    is ``"divergence"``). Rewards and observations are always finite.

    ## Starting State
    ``reset(options={"phase": j, "state": x})``: phase ``j`` (default 0) at state ``x``
    (default: the suspended posture for the swing-up, the ideal grasp posture on the
    previous bar for a brachiation). ``x`` must be 8 finite floats with ``‖x‖₂ ≤ 1e3``
    (``STATE_BOUND``), else ``ValueError``.

    ## Episode End
    Terminated (``info["termination"]``) when

    * ``"last bar grasped"``: a grasp of the last bar succeeds (``−φ`` added);
    * ``"state bound"``: the state after a step has ``‖x‖₂ > 1e3`` (``STATE_BOUND``, rad and
      rad/s; physically reachable states stay below ~50) or a non-finite entry, i.e. the
      integration diverged. The reward is exactly ``−1e6``; the env keeps the last state
      within the bound (the pre-step state: observation and info are finite) and reports
      the offending state in ``info["diverged_state"]``. Stepping again without ``reset``
      raises ``RuntimeError``. With an accepted ``dt``/``substeps`` (see Arguments) this is
      a last-resort guard that normal episodes never reach.

    Truncated after 1000 steps (the registered ``max_episode_steps``; 10 s at the default
    ``dt``), which the env counts itself so that it can add ``−φ``
    (``info["truncation"] = "time limit"``). ``time_limit`` [s] changes the env's count; for
    more steps than the id registers pass the matching ``max_episode_steps`` to
    ``gymnasium.make`` too, since a ``TimeLimit`` wrapper that cuts earlier ends episodes
    without ``−φ`` (the env warns at the reset after such a cut). After ``"last bar
    grasped"`` or a truncation, further steps (Gymnasium leaves this undefined) keep
    integrating and keep returning finite values: a grasp of the last bar or a step past the
    time limit adds ``−φ`` again.

    Every step's ``info["is_success"]`` says whether it ended the episode with the last bar
    grasped (within ``grasp_tolerance``): at the episode's end it is the task's success, which
    SB3's and rl-zoo3's success-rate logging read. ``metadata["render_fps"]`` is ``1 / dt``,
    so recorded videos play in real time.

    ## Info
    ``reset`` and every ``step`` return the keys ``INFO_KEYS``:

    | key | meaning |
    |---|---|
    | phase, subsystem | current phase j and its subsystem (1 or 2) |
    | time | time since reset [s] |
    | gripper_position | free gripper (x, y) [m] in the held bar's frame |
    | gripper_world | free gripper (x, y) [m], start bar at x = 0 |
    | distance_to_bar | free gripper to the current target bar [m] |
    | grasp | "none", "missed" or "success" (this step; "none" after reset) |
    | cost_terms | this step's cost terms (``{}`` after reset); reward = −their sum |
    | terminal_cost | φ against the current target at the current state (what truncation now would add) |
    | is_success | this step ended the episode with the last bar grasped (``False`` after reset) |

    and, only when it applies (``CONDITIONAL_INFO_KEYS``): ``grasp_distance`` [m] (a grasp
    attempt), ``pre_grasp_state`` (an intermediate grasp: ``x(T_j⁻)`` in the old bar's
    frame), ``termination``, ``truncation``, ``diverged_state`` (a ``"state bound"`` end),
    ``applied_command`` (a plant with delay or command noise, any plant beyond its rigid body:
    the command [rad] that acted over the step).

    ## Grasping
    A grasp succeeds iff the free gripper is within ``grasp_tolerance`` (ε_T = 0.04 m) of the
    next bar. Then (``reseat=True``, the paper's footnote 6) the configuration is moved to
    the ideal grasp posture, Δ is applied and the phase advances. A missed grasp is
    reported in ``info["grasp"]`` and the robot keeps swinging.

    ## Arguments
    Every keyword is type-checked: a value of the wrong type raises ``TypeError`` (``bool``
    is not a number, ``"False"`` is not a bool), a value of the right type out of range
    ``ValueError``; both name the value and what is allowed.

    | name | type | default | meaning |
    |---|---|---|---|
    | plant | Plant, dict, str or path | "true" (``VSABrachiator-v0``), "nominal" (``...Nominal-v0``) | the plant (:mod:`brachiation_env.plant`): a ``Plant``, a spec dict of dotted keys, ``"true"``/``"nominal"``, inline JSON or a JSON file (a spec or a run's ``results.json``) |
    | mass_change | real or None | None | shorthand for the plant ``{"mass_change": Δm}``: Δm [kg] at the elbow end of link 1, > −0.95896 kg (``params.min_mass_change``); only with a named ``plant`` |
    | bars | list/tuple/1-D array of reals | (0.40, 0.42, 0.46) | bar intervals [m] in (0, l1 + l2): swing-up target, then each brachiation |
    | dt | real | 0.01 | control interval [s] (zero-order hold), in [1e-4, 0.1] |
    | integrator | str | "rk4" | plant integrator: "rk4" or "euler" |
    | substeps | int | 2 | integrator substeps per control interval, in [1, 10000] |
    | grasp | str | "commanded" | "commanded" (action[2] > 0) or "auto" (whenever within ε_T) |
    | reseat | bool | True | re-seat to the ideal posture at a successful grasp (footnote 6) |
    | damping | str | "per_link" | joint damping in the flipped model (SPEC §2.2): "per_link" or "per_joint" |
    | cost_weights | CostWeights, dict or None | CostWeights() | weights of the composite cost (SPEC §7) |
    | grasp_tolerance | real | 0.04 | ε_T [m], > 0 |
    | time_limit | real or None | None (1000 steps) | episode length [s], in [dt, 3600] |
    | start_phase | int | 0 | phase every ``reset`` starts in unless ``options["phase"]`` says otherwise (so autoreset keeps the task) |
    | render_mode | str or None | None | "human" (pyplot window) or "rgb_array" (matplotlib without pyplot) |

    ``dt`` and ``substeps`` must give a stable substep ``h = dt / substeps``:
    ``h · ω_max ≤ ½ · STEP_LIMIT`` with ``ω_max = 25`` rad/s (the servo bandwidth α2, the
    plant's stiffest mode; the joint modes are slower) and ``STEP_LIMIT`` = 2.785 for "rk4"
    (its real-axis stability boundary) and 1.0 for "euler" (where its servo pole ``1 − hα``
    turns negative and the measured rollouts start to diverge), i.e. ``h ≤ 0.0557`` s (RK4)
    and ``h ≤ 0.02`` s (Euler); otherwise ``ValueError`` naming ``h`` and the bound
    (derivation and measurements: :mod:`brachiation_env.integrators`).

    ## Plant effects
    Beyond the rigid-body model a plant may carry (docs/plant.md): Coulomb friction and
    load-dependent servos (in the physics); a command delay of ``delay_steps`` control periods
    (the command given at step k acts over step k + d; before that, the command that holds the
    start state's servo positions; pending commands keep their physical meaning across a grasp);
    Gaussian command noise (on the applied command, clipped to the box) and sensor noise (on the
    observed state ``obs[:8]`` and ``info["pre_grasp_state"]``), drawn from ``np_random``;
    external torque pulses drawn at each reset; parameter drift between episodes
    (``reset(options={"episode": e})`` sets the episode index, default: one more than the last).
    For such a plant every ``step``'s info also has ``applied_command``.

    ## Version History
    * v0: initial version.
    * v0, revised (same id; no result of an accepted configuration changes): unstable
      ``dt``/``substeps`` (e.g. Euler at ``dt = 0.1``, one substep) are refused at
      construction; the ``"state bound"`` termination (``‖x‖₂ > 1e3``, reward exactly
      ``−1e6``, ``RuntimeError`` on a further step) replaces ``"non-finite state"``
      (``−1e6`` minus the step's running cost), and ``reset`` refuses start states with
      ``‖x‖₂ > 1e3``; every keyword is type-checked (``TypeError``);
      ``mass_change`` must exceed −0.959 kg (was: an inconsistent −1.39 kg message);
      ``reset``'s info has ``terminal_cost``; ``rgb_array`` rendering no longer uses pyplot.
    * v0, revised (same id; Table 1's plants give the same numbers): the ``plant`` keyword (a
      value of :mod:`brachiation_env.plant`), its effects and ``reset``'s ``episode`` option.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(self, **kwargs: Any) -> None:  # noqa: C901 (one check per kwarg, read in order)
        unknown = sorted(set(kwargs) - set(ENV_DEFAULTS))
        if unknown:
            raise TypeError(
                f"unrecognized keyword(s) {unknown} for BrachiationEnv; allowed: {sorted(ENV_DEFAULTS)}"
            )
        cfg = {**ENV_DEFAULTS, **kwargs}
        plant, mass_change = cfg["plant"], cfg["mass_change"]
        if mass_change is not None:
            mass_change = _real("mass_change", mass_change)
            if not (isinstance(plant, str) and plant in PLANT_BASES):
                raise ValueError(
                    "mass_change is shorthand for the plant {'mass_change': dm}; with a plant "
                    "spec, put 'mass_change' inside the spec instead of passing both"
                )
            plant = Plant.true(mass_change)  # validates Δm
        elif isinstance(plant, str) and plant in PLANT_BASES:
            mass_change = TABLE1_MASS_CHANGE if plant == "true" else 0.0
        #: The plant this env runs (:class:`brachiation_env.plant.Plant`).
        self.plant: Plant = resolve_plant(plant)
        #: Δm [kg] when the plant was given as a mass change or a named base, else ``None``.
        self.mass_change: float | None = mass_change
        self.params: BrachiatorParams = self.plant.params  # subsystem 1 of the base plant
        bars = cfg["bars"]
        if isinstance(bars, (str, bytes)) or not isinstance(bars, (list, tuple, np.ndarray)):
            raise TypeError(
                f"bars must be a list, tuple or 1-D array of bar intervals in m, got {bars!r} "
                f"({type(bars).__name__})"
            )
        bars = tuple(_real(f"bars[{i}]", b) for i, b in enumerate(bars))
        reach = self.params.robot.link1.length + self.params.robot.link2.length
        if not bars or not all(math.isfinite(b) and 0.0 < b < reach for b in bars):
            raise ValueError(f"bars must be non-empty intervals in (0, {reach}) m, got {bars!r}")
        self.bars = bars
        start = cfg["start_phase"]
        if isinstance(start, (bool, np.bool_)) or not isinstance(start, (int, np.integer)):
            raise TypeError(f"start_phase must be an int, got {start!r} ({type(start).__name__})")
        if not 0 <= start < len(bars):
            raise ValueError(
                f"start_phase must be in [0, {len(bars) - 1}] for bars {bars}, got {start!r}"
            )
        self.start_phase = int(start)
        self.dt = _real("dt", cfg["dt"])
        if not (math.isfinite(self.dt) and MIN_DT <= self.dt <= 0.1):
            raise ValueError(f"dt must be in [{MIN_DT:g}, 0.1] s, got {cfg['dt']!r}")
        self.integrator = _choice("integrator", cfg["integrator"], INTEGRATORS)
        substeps = cfg["substeps"]
        if isinstance(substeps, (bool, np.bool_)) or not isinstance(substeps, (int, np.integer)):
            raise TypeError(
                f"substeps must be an int >= 1, got {substeps!r} ({type(substeps).__name__})"
            )
        if not 1 <= substeps <= MAX_SUBSTEPS:
            raise ValueError(
                f"substeps must be an integer in [1, {MAX_SUBSTEPS}] (one step must return), "
                f"got {substeps!r}"
            )
        self.substeps = int(substeps)
        self.grasp_mode = _choice("grasp", cfg["grasp"], GRASP_MODES)
        if not isinstance(cfg["reseat"], (bool, np.bool_)):
            raise TypeError(
                f"reseat must be a bool, got {cfg['reseat']!r} ({type(cfg['reseat']).__name__})"
            )
        self.reseat = bool(cfg["reseat"])
        self.damping = _choice("damping", cfg["damping"], DAMPING_MODES)
        weights = cfg["cost_weights"]
        if weights is None:
            weights = CostWeights()
        elif isinstance(weights, dict):
            allowed = [f.name for f in dataclasses.fields(CostWeights)]
            unknown = sorted(set(map(str, weights)) - set(allowed))
            if unknown:
                raise TypeError(f"cost_weights: unknown key(s) {unknown}; allowed: {allowed}")
            weights = CostWeights(**weights)
        elif not isinstance(weights, CostWeights):
            raise TypeError(
                f"cost_weights must be a CostWeights, a dict or None, got {type(weights).__name__}"
            )
        self.cost_weights = weights
        self.grasp_tolerance = _real("grasp_tolerance", cfg["grasp_tolerance"])
        if not (math.isfinite(self.grasp_tolerance) and self.grasp_tolerance > 0):
            raise ValueError(f"grasp_tolerance must be > 0 m, got {cfg['grasp_tolerance']!r}")
        if cfg["time_limit"] is None:
            self.max_steps = DEFAULT_MAX_STEPS
        else:
            limit = _real("time_limit", cfg["time_limit"])
            if not (math.isfinite(limit) and self.dt <= limit <= MAX_TIME_LIMIT):
                raise ValueError(
                    f"time_limit must be in [dt, {MAX_TIME_LIMIT:g}] s = [{self.dt}, "
                    f"{MAX_TIME_LIMIT:g}] s, got {cfg['time_limit']!r}"
                )
            self.max_steps = int(round(limit / self.dt))
        self.time_limit = self.max_steps * self.dt
        render_mode = cfg["render_mode"]
        if render_mode is not None:
            render_mode = _choice("render_mode", render_mode, tuple(self.metadata["render_modes"]))
        self.render_mode = render_mode
        # videos play in real time: one frame per control period
        self.metadata = {**type(self).metadata, "render_fps": int(round(1.0 / self.dt))}

        self.phases: tuple[PhaseSpec, ...] = task_phases(self.bars)
        self._sub_params = {i: self.params.subsystem(i, self.damping) for i in (1, 2)}
        self._check_stability()
        self._bar_world = bar_positions(self.bars)
        self._u_low = self.params.box.low
        self._u_span = self.params.box.high - self._u_low
        n_act = 3 if self.grasp_mode == "commanded" else 2
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n_act,), dtype=np.float32)
        self.observation_space = spaces.Box(
            -np.inf, np.inf, shape=(len(OBS_NAMES),), dtype=np.float64
        )

        self.state = np.zeros(N_X)
        self.phase = 0
        self.time = 0.0
        self.steps = 0
        self._diverged = False  # set by a "state bound" termination, cleared by reset
        self._ended = False  # the last step terminated or truncated the episode (the env's own end)
        self._cut_warned = False  # _warn_if_cut has warned once
        self._renderer: Renderer | None = None
        # effects outside the rigid-body model (docs/plant.md), drawn at each reset
        self.episode = -1  # index of the current episode (drift), -1 before the first reset
        self.episode_plant: Plant = self.plant
        self._walk: dict[str, float] = {d.key: 0.0 for d in self.plant.drift}
        self._pending: deque[np.ndarray] = deque()
        self._pulses = np.zeros((0, 4))  # rows: start [s], width [s], torque 1, torque 2 [N m]
        self._rigid = self.plant.is_rigid_body  # no effect to apply per step (Table 1's path)
        self._sensor_std = np.asarray(self.plant.sensor_noise, dtype=float)
        self._command_std = np.asarray(self.plant.command_noise, dtype=float)

    # --- helpers --------------------------------------------------------------------------

    def _check_stability(self) -> None:
        """Refuse a substep ``h = dt / substeps`` beyond :func:`integrators.max_stable_substep`."""
        h = self.dt / self.substeps
        h_max = min(max_stable_substep(p, self.integrator) for p in self._sub_params.values())
        if h_max == 0.0:
            raise ValueError(
                "the plant's dynamics are not finite at the suspended posture (a parameter "
                "beyond float64's range?); allowed: parameters whose linearisation is finite, "
                f"got the nominal plant with {self.plant.differences()}"
            )
        if h > h_max:
            bound = STABILITY_MARGIN * STEP_LIMIT[self.integrator]
            omega = bound / h_max
            need = math.ceil(self.dt / h_max)
            raise ValueError(
                f"dt/substeps = {self.dt!r}/{self.substeps} = {h:.4g} s per substep is unstable "
                f"with integrator={self.integrator!r}: h*omega_max = {h * omega:.3g} exceeds "
                f"{bound:.4g} (omega_max = {omega:.4g} rad/s, the plant's stiffest mode); "
                f"allowed: dt/substeps <= {h_max:.4g} s, e.g. substeps >= {need} at "
                f"dt={self.dt!r}"
            )

    @property
    def phase_spec(self) -> PhaseSpec:
        """The current phase."""
        return self.phases[self.phase]

    @property
    def subsystem_params(self) -> BrachiatorParams:
        """Parameters of the subsystem the current state is expressed in."""
        return self._sub_params[self.phase_spec.subsystem]

    @property
    def held_bar_x(self) -> float:
        """World x-position [m] of the bar currently held."""
        return float(self._bar_world[self.phase])

    def action_to_command(self, action: np.ndarray) -> np.ndarray:
        """Map the first two (clipped) action entries affinely onto the command box."""
        lo, span = self._u_low, self._u_span
        a0 = min(1.0, max(-1.0, float(action[0])))
        a1 = min(1.0, max(-1.0, float(action[1])))
        return np.array([lo[0] + 0.5 * (a0 + 1.0) * span[0], lo[1] + 0.5 * (a1 + 1.0) * span[1]])

    def command_to_action(self, u: np.ndarray, grasp: bool = False) -> np.ndarray:
        """Inverse of :meth:`action_to_command` (the command is clipped to the box)."""
        u = np.clip(np.asarray(u, dtype=np.float64), self._u_low, self._u_low + self._u_span)
        a = 2.0 * (u - self._u_low) / self._u_span - 1.0
        if self.grasp_mode == "commanded":
            a = np.append(a, 1.0 if grasp else -1.0)
        return a.astype(np.float32)

    def default_start_state(self, phase: int) -> np.ndarray:
        """Nominal start of ``phase``: suspended posture, or the ideal grasp on the previous bar."""
        if phase == 0:
            return np.zeros(N_X)
        prev = self.phases[phase - 1]
        return grasp_posture_state(prev.interval, self._sub_params[prev.subsystem].robot)

    def _gripper(self, x: np.ndarray) -> tuple[float, float]:
        """Free gripper position (scalar fast path of ``dynamics.gripper_position``)."""
        robot = self.subsystem_params.robot
        l1, l2 = robot.link1.length, robot.link2.length
        q1, q12 = x[0], x[0] + x[1]
        return l1 * math.sin(q1) + l2 * math.sin(q12), -l1 * math.cos(q1) - l2 * math.cos(q12)

    def _target_cost(self, x: np.ndarray, q_diag: tuple[float, ...]) -> dict[str, float]:
        """Target cost terms against the current phase's bar (fast path of ``target_cost_terms``)."""
        robot = self.subsystem_params.robot
        l1, l2 = robot.link1.length, robot.link2.length
        q1, q12, dq1, w = x[0], x[0] + x[1], x[2], x[2] + x[3]
        s1, c1, s12, c12 = math.sin(q1), math.cos(q1), math.sin(q12), math.cos(q12)
        ex = l1 * s1 + l2 * s12 - self.phase_spec.interval
        ey = -l1 * c1 - l2 * c12
        vx = l1 * c1 * dq1 + l2 * c12 * w
        vy = l1 * s1 * dq1 + l2 * s12 * w
        return {
            "position": q_diag[0] * ex * ex + q_diag[1] * ey * ey,
            "velocity": q_diag[2] * vx * vx + q_diag[3] * vy * vy,
        }

    def _obs(self) -> np.ndarray:
        rx, ry = self._gripper(self.state)
        obs = np.empty(len(OBS_NAMES))
        obs[:N_X] = self._observed(self.state)
        obs[N_X] = self.phase_spec.interval - rx
        obs[N_X + 1] = -ry
        obs[N_X + 2] = self.phase / max(1, len(self.phases) - 1)
        return obs

    def _info(self, rx: float, ry: float, dist: float) -> dict[str, Any]:
        """The keys of :data:`INFO_KEYS` except ``terminal_cost`` (the callers add it)."""
        return {
            "phase": self.phase,
            "subsystem": self.phase_spec.subsystem,
            "time": self.time,
            "gripper_position": np.array([rx, ry]),
            "gripper_world": np.array([self.held_bar_x + rx, ry]),
            "distance_to_bar": dist,
            "grasp": "none",
            "cost_terms": {},
            "is_success": False,
        }

    # --- Gymnasium API --------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``options`` may hold ``"phase"`` (int) and ``"state"`` (8 floats).

        Raises:
            ValueError: for unknown options, a phase outside ``[0, len(bars) − 1]`` or a state
                that is not 8 finite floats with ``‖x‖₂ <= STATE_BOUND``.
        """
        options = {} if options is None else options
        if not isinstance(options, dict):
            raise ValueError(f"options must be a dict or None, got {options!r}")
        unknown = sorted(set(options) - {"phase", "state", "episode"})
        if unknown:
            raise ValueError(
                f"unknown reset option(s) {unknown}; allowed: ['episode', 'phase', 'state']"
            )
        episode = options.get("episode", self.episode + 1)
        if isinstance(episode, bool) or not isinstance(episode, (int, np.integer)) or episode < 0:
            raise ValueError(f"options['episode'] must be an int >= 0, got {episode!r}")
        phase = options.get("phase", self.start_phase)
        if (
            isinstance(phase, bool)
            or not isinstance(phase, (int, np.integer))
            or not (0 <= phase < len(self.phases))
        ):
            raise ValueError(
                f"options['phase'] must be an int in [0, {len(self.phases) - 1}], got {phase!r}"
            )
        if options.get("state") is None:
            state = self.default_start_state(int(phase))
        else:
            if np.iscomplexobj(options["state"]):
                raise ValueError(f"options['state'] must be real, got {options['state']!r}")
            state = np.array(options["state"], dtype=np.float64)
            if state.shape != (N_X,) or not np.all(np.isfinite(state)):
                raise ValueError(
                    f"options['state'] must be 8 finite floats, got {options['state']!r}"
                )
            norm = math.hypot(*state.tolist())
            if norm > STATE_BOUND:
                raise ValueError(
                    f"options['state'] has norm {norm:.6g} beyond the state bound "
                    f"STATE_BOUND = {STATE_BOUND:g} (rad, rad/s), got {options['state']!r}"
                )
        self._warn_if_cut()
        super().reset(seed=seed)
        self._start_episode(int(episode))
        self.phase = int(phase)
        self.state = state
        self.time = 0.0
        self.steps = 0
        self._diverged = False
        self._ended = False
        self._start_effects(state)
        rx, ry = self._gripper(self.state)
        info = self._info(rx, ry, _distance(rx - self.phase_spec.interval, ry))
        info["terminal_cost"] = sum(
            self._target_cost(self.state, self.cost_weights.terminal).values()
        )
        if self.render_mode == "human":
            self.render()
        return self._obs(), info

    def _start_episode(self, episode: int) -> None:
        """Apply the drift schedules for ``episode`` (computed from the base plant).

        The random walk steps at every reset after the first, before its value is computed:
        the first reset has the base value (docs/plant.md).
        """
        if self.episode >= 0:
            for d in self.plant.drift:
                if d.schedule == "random_walk":
                    self._walk[d.key] += float(self.np_random.standard_normal())
        self.episode = episode
        if not self.plant.drift:
            return
        self.episode_plant = self.plant.at_episode(episode, self._walk)
        self._sub_params = {i: self.episode_plant.params.subsystem(i, self.damping) for i in (1, 2)}
        self._check_stability()

    def _start_effects(self, state: np.ndarray) -> None:
        """Fill the delay line and draw this episode's torque pulses (docs/plant.md)."""
        box = self.params.box
        hold = np.clip(state[4:6], box.low, box.high)  # the command that keeps the servos put
        self._pending = deque(hold.copy() for _ in range(self.plant.delay_steps))
        pert = self.plant.perturbation
        if pert.count == 0:
            return
        rng = self.np_random
        t0 = rng.uniform(0.0, max(self.time_limit - pert.width, 0.0), size=pert.count)
        amp = rng.uniform(pert.amplitude[0], pert.amplitude[1], size=(pert.count, 2))
        sign = np.where(rng.random((pert.count, 2)) < 0.5, -1.0, 1.0)
        self._pulses = np.column_stack([t0, np.full(pert.count, pert.width), amp * sign])

    def _pulse_torque(self) -> tuple[float, float]:
        """External torques averaged over the step starting now (the pulses' exact impulse)."""
        t, dt = self.time, self.dt
        start, width = self._pulses[:, 0], self._pulses[:, 1]
        overlap = np.clip(np.minimum(start + width, t + dt) - np.maximum(start, t), 0.0, None)
        frac = overlap / dt
        return float(frac @ self._pulses[:, 2]), float(frac @ self._pulses[:, 3])

    def _applied_command(self, u: np.ndarray) -> np.ndarray:
        """The command that acts over this step: delayed, then with command noise, clipped."""
        if self._pending:
            self._pending.append(u)
            u = self._pending.popleft()
        if self._command_std.any():
            u = u + self._command_std * self.np_random.standard_normal(2)
            u = np.clip(u, self._u_low, self._u_low + self._u_span)
        return u

    def _observed(self, x: np.ndarray) -> np.ndarray:
        """``x`` as the sensors report it (sensor noise from ``np_random``)."""
        if not self._sensor_std.any():
            return x
        return x + self._sensor_std * self.np_random.standard_normal(N_X)

    def _integrate(self, x: np.ndarray, u: np.ndarray, params: BrachiatorParams) -> np.ndarray:
        """One control interval of the plant from ``x`` under the applied command ``u``."""
        new = np.empty(N_X)
        packed = params.packed
        if self._pulses.shape[0]:
            te1, te2 = self._pulse_torque()
            if te1 != 0.0 or te2 != 0.0:
                packed = packed.copy()
                packed[P_TE1], packed[P_TE2] = te1, te2
        if self.integrator == "rk4":
            _kernels.rk4_step(x, u, packed, self.dt, self.substeps, new)
        else:
            _kernels.euler_step(x, u, packed, self.dt, self.substeps, new)
        return new

    def _checked_action(self, action: Any) -> np.ndarray:
        """``action`` as float64 of the action space's shape, real and finite (else ValueError)."""
        if np.iscomplexobj(action):
            raise ValueError(f"action must be real, got a complex array {action!r}")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {action!r}")
        return a

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Advance one control interval; see the class docstring for rewards and grasping.

        Raises:
            ValueError: for an action of the wrong shape or with a non-finite entry (the state
                is left unchanged).
            RuntimeError: after a ``"state bound"`` termination, until :meth:`reset`.
        """
        if self._diverged:
            raise RuntimeError(
                "step() called after the episode terminated with 'state bound' (the "
                "integration diverged); call reset() first"
            )
        a = self._checked_action(action)
        u = self.action_to_command(a)
        params = self.subsystem_params
        x = self.state
        rigid = self._rigid
        u_act = u if rigid else self._applied_command(u)
        new = self._integrate(x, u_act, params)
        self.time += self.dt
        self.steps += 1
        if not _state_norm(new) <= STATE_BOUND:  # false for NaN and inf too
            return self._diverge(new)

        w = self.cost_weights
        tension = _kernels.maccepa(x[1], x[4], x[5], params.packed)[2]
        effort = (w.effort[0] * u[0] * u[0] + w.effort[1] * u[1] * u[1]) * self.dt
        tension_cost = w.tension * tension * tension * self.dt
        cost = {"effort": float(effort), "tension": float(tension_cost)}
        self.state = new
        terminated = truncated = False
        rx, ry = self._gripper(new)
        dist = _distance(rx - self.phase_spec.interval, ry)
        info = self._info(rx, ry, dist)
        if not rigid:
            info["applied_command"] = u_act
        attempt = a[2] > 0.0 if self.grasp_mode == "commanded" else dist <= self.grasp_tolerance
        if attempt:
            if dist <= self.grasp_tolerance:
                info["grasp"] = "success"
                info["grasp_distance"] = dist
                last = self.phase == len(self.phases) - 1
                if last:
                    for k, v in self._target_cost(new, w.terminal).items():
                        cost[f"terminal_{k}"] = v
                    terminated = True
                    info["termination"] = "last bar grasped"
                else:
                    for k, v in self._target_cost(new, w.via_weights).items():
                        cost[f"via{self.phase + 1}_{k}"] = v
                    spec = self.phase_spec
                    info["pre_grasp_state"] = self._observed(new.copy())  # old bar's frame
                    x_pre = reseat(new, spec.interval, params.robot) if self.reseat else new
                    self.state = transition(x_pre)
                    for pending in self._pending:  # the same physical commands, new frame
                        pending[0] = -pending[0]
                    self.phase += 1
                    rx, ry = self._gripper(self.state)
                    info.update(
                        phase=self.phase,
                        subsystem=self.phase_spec.subsystem,
                        gripper_position=np.array([rx, ry]),
                        gripper_world=np.array([self.held_bar_x + rx, ry]),
                        distance_to_bar=_distance(rx - self.phase_spec.interval, ry),
                    )
            else:
                info["grasp"] = "missed"
                info["grasp_distance"] = dist
        terminal = self._target_cost(self.state, w.terminal)
        info["terminal_cost"] = sum(terminal.values())
        if not terminated and self.steps >= self.max_steps:
            truncated = True
            info["truncation"] = "time limit"
            for k, v in terminal.items():
                cost[f"terminal_{k}"] = v
        info["cost_terms"] = cost
        # SB3's and the zoo's success-rate logging read it at the episode's end
        info["is_success"] = bool(terminated)  # the last bar grasped (within grasp_tolerance)
        reward = -sum(cost.values())
        if self.render_mode == "human":
            self.render()
        self._ended = terminated or truncated
        return self._obs(), float(reward), terminated, truncated, info

    def _warn_if_cut(self) -> None:
        """Warn (once) if the episode being left was cut by the registered ``TimeLimit``.

        ``gymnasium.make`` wraps the env in a ``TimeLimit`` of the id's registered
        ``max_episode_steps`` after building it, so the env cannot see it at construction.
        An episode reset at exactly that many steps, before the env's own (longer)
        ``time_limit`` ended it, was cut there, without the terminal cost.
        """
        if self._cut_warned or self._ended or self._diverged or self.spec is None:
            return
        registered = gym.envs.registry.get(self.spec.id)
        limit = None if registered is None else registered.max_episode_steps
        if limit is not None and self.steps == limit < self.max_steps:
            self._cut_warned = True
            gym.logger.warn(
                f"the episode ended at step {limit}, the registered max_episode_steps of "
                f"{self.spec.id}, before its time_limit of {self.max_steps} steps "
                f"({self.time_limit:g} s) and without the terminal cost; pass "
                f"max_episode_steps={self.max_steps} to gymnasium.make as well"
            )

    def _diverge(self, new: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """End the episode on a step that left the state bound (see ## Episode End).

        The env keeps the last state within the bound (the pre-step state), so the observation
        and every info entry are finite; the offending state goes to ``info["diverged_state"]``.
        """
        self._diverged = True
        rx, ry = self._gripper(self.state)
        info = self._info(rx, ry, _distance(rx - self.phase_spec.interval, ry))
        info["terminal_cost"] = sum(
            self._target_cost(self.state, self.cost_weights.terminal).values()
        )
        info["termination"] = "state bound"
        info["diverged_state"] = new
        info["cost_terms"] = {"divergence": DIVERGENCE_PENALTY}
        info["is_success"] = False
        return self._obs(), -DIVERGENCE_PENALTY, True, False, info

    def render(self) -> np.ndarray | None:
        """Draw the robot, bars, MACCEPA spring and target bar (matplotlib)."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        from .render import Renderer  # lazy: matplotlib only when rendering

        if self._renderer is None:
            self._renderer = Renderer(self.bars, human=self.render_mode == "human")
        frame = self._renderer.draw(
            self.state,
            self.subsystem_params,
            self.held_bar_x,
            self.phase,
            self.phase_spec.subsystem,
            self.time,
        )
        return frame if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        """Release the figure, if any."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None  # figures do not pickle
        return state

    # --- snapshots (exact resume of a training run) ---------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """Everything a later ``step``/``reset`` depends on beyond the constructor's arguments.

        Plain data (lists, floats, ints, bools, the RNG's ``bit_generator.state``): an env
        built with the same arguments and given it by :meth:`restore` continues bit for bit.
        """
        return {
            "state": self.state.tolist(),
            "phase": int(self.phase),
            "time": float(self.time),
            "steps": int(self.steps),
            "episode": int(self.episode),
            "diverged": bool(self._diverged),
            "walk": {k: float(v) for k, v in self._walk.items()},
            "pending": [p.tolist() for p in self._pending],
            "pulses": self._pulses.tolist(),
            "rng": None if self._np_random is None else self._np_random.bit_generator.state,
        }

    def restore(self, snap: dict[str, Any]) -> None:
        """Continue from :meth:`snapshot` (taken from an env with the same arguments).

        Raises:
            ValueError: a snapshot whose keys, shapes or values do not fit this env.
        """
        check_keys(snap, _SNAPSHOT_KEYS, "an env snapshot")
        state = snapshot_array(snap, "state", (N_X,))
        if not math.hypot(*state.tolist()) <= STATE_BOUND:
            raise ValueError(f"snapshot['state'] must have a norm <= {STATE_BOUND:g}")
        # before the first reset the delay line and the pulses are empty
        n_pend = self.plant.delay_steps if snap["pending"] else 0
        pending = snapshot_array(snap, "pending", (n_pend, 2))
        n_pulses = self.plant.perturbation.count if snap["pulses"] else 0
        pulses = snapshot_array(snap, "pulses", (n_pulses, 4))
        if not isinstance(snap["walk"], dict) or set(snap["walk"]) != set(self._walk):
            raise ValueError(f"snapshot['walk'] must have the keys {sorted(self._walk)}")
        walk = {k: snapshot_float(snap["walk"], k) for k in self._walk}
        phase, steps, episode = (snap[k] for k in ("phase", "steps", "episode"))
        for k, v, lo, hi in (
            ("phase", phase, 0, len(self.phases) - 1),
            ("steps", steps, 0, None),  # past max_steps too: stepping on is allowed
            ("episode", episode, -1, None),
        ):
            if (
                isinstance(v, bool)
                or not isinstance(v, int)
                or v < lo
                or (hi is not None and v > hi)
            ):
                raise ValueError(f"snapshot[{k!r}] must be an int in [{lo}, {hi}], got {v!r}")
        if not isinstance(snap["diverged"], bool):
            raise ValueError(f"snapshot['diverged'] must be a bool, got {snap['diverged']!r}")
        time = snapshot_float(snap, "time")
        if time < 0.0:
            raise ValueError(f"snapshot['time'] must be a finite number >= 0, got {time!r}")
        rng = None if snap["rng"] is None else generator_from_state(snap["rng"])
        episode_plant, sub = self.episode_plant, self._sub_params
        if self.plant.drift and episode >= 0:  # the episode's drifted plant, checked as at reset
            episode_plant = self.plant.at_episode(episode, walk)
            sub = {i: episode_plant.params.subsystem(i, self.damping) for i in (1, 2)}
            before, self._sub_params = self._sub_params, sub
            try:
                self._check_stability()
            finally:
                self._sub_params = before
        self._np_random = rng
        self.state, self.phase, self.steps = state, phase, steps
        self.time = time
        self._diverged = snap["diverged"]
        self._ended = False
        self._walk = walk
        self.episode = episode
        self.episode_plant, self._sub_params = episode_plant, sub
        self._pending = deque(row.copy() for row in pending)
        self._pulses = pulses
