"""The brachiator's learning recipe: every knob of iLQG-LD on the robot, and its model.

:class:`LearningSettings` holds each setting with its default and the measurement behind it
(docs/learning.md); :func:`lean_settings` and :func:`quick_settings` are the named variants;
:func:`make_composite` builds the planning model a phase learns: the nominal Table-1
dynamics of its subsystem plus the LWPR residual in the layout the settings give (rows of
the 8-state, inputs of z = (x; u; ã), the kept commands). The loop, planner and agent that
use them are in :mod:`agents.brachiation.learning`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.brachiation import features as _features
from agents.brachiation.planning import SWING_UP_STARTS, PlannerSettings
from agents.brachiation.problem import BrachiatorDynamics, TaskSettings
from agents.control.history import CommandHistory
from agents.control.ilqr import ILQRSettings
from agents.control.multistart import MultiStartSettings
from agents.learning.composite import CompiledStep, StepResidualDynamics
from agents.learning.ilqgld import ILQGLDSettings
from agents.learning.lwpr import LWPR
from agents.learning.stack import ResidualStack
from brachiation_env import _kernels
from brachiation_env.hybrid import DEFAULT_BARS, PHASE_KINDS, task_phases
from brachiation_env.params import BrachiatorParams, nominal_params

__all__ = [
    "LearningSettings",
    "RECIPES",
    "lean_settings",
    "quick_settings",
    "servo_loads_settings",
    "servo_loads_ridge_settings",
    "make_composite",
    "SERVO_ROWS",
    "COMMAND_HISTORY",
]

#: Input scales of z = (x; u) for LWPR's norm_in (SPEC §10's per-input ranges).
NORM_IN = (1.0, 5.0, 8.0, 12.0, math.pi, math.pi / 2, 30.0, 30.0, math.pi, math.pi / 2)

#: Scales of the feature inputs, the nominal joint accelerations ã = f̃(x, u)[2:4] [rad/s²]
#: (their ranges in the learning runs' data: 69-78 and 197-199).
NORM_FEATURES = (80.0, 200.0)

#: The recipe for any plant (docs/plant.md): the residual covers every row a discrepancy of
#: the rigid body or the servos reaches (joint and servo accelerations), their angle rows
#: coupled by Δt²/2; its inputs are all of z = (x; u; ã), so nothing presupposes the
#: discrepancy: narrow fields along q (the coefficients of ã are trigonometric in q), q̇
#: (Coriolis, friction), wide along the servo states, the commands and ã, in which the mass
#: and the servo errors are linear.
#: The recipe for any plant (docs/plant.md): the residual covers every row a discrepancy of
#: the rigid body or the servos reaches, the joint and the servo accelerations (their angle
#: rows coupled by Δt²/2), with one LWPR model per group of rows, each on the inputs those
#: rows depend on (:class:`agents.learning.stack.ResidualStack`): the joint accelerations on
#: (q, q̇, ã), as for the paper's mass error; the servo accelerations on (q2, qm, q̇m, the
#: last ``COMMAND_HISTORY`` commands, u), in which servo-speed, servo-load and delay errors
#: live. The state keeps the last commands, so a plant that applies a command up to that many
#: steps late is a function of the servo model's inputs.
RESIDUAL_ROWS = (2, 3, 6, 7)
COUPLED_ROWS = (0, 1, 4, 5)
SERVO_ROWS = (6, 7)
COMMAND_HISTORY = 4
#: Servo model inputs, indices into z = (x; u; ã) (the kept commands are added after qm̈'s
#: inputs), and their initial metric: narrow along (q2, qm), of which the spring's torque and
#: tension (the servos' load) are functions, wide along the servo velocities and the
#: commands, in which the servo errors are linear. 20 along (q2, qm) rather than 5: fields
#: that wide did not resolve a load-dependent servo speed (docs/plant.md, "The servo model's
#: metric").
SERVO_INPUTS = (1, 4, 5, 6, 7, 8, 9)
SERVO_INIT_D = (20.0, 20.0, 20.0, 1.0, 1.0, 1.0, 1.0)
#: init_D along each kept command.
HISTORY_D = 1.0
#: The servo loads (τ, r_d F) as servo-model inputs (``LearningSettings.servo_loads``): their
#: scales [N m] (about 3 std of the first brachiation's data: τ in ±1.2, r_d F in 0-0.55)
#: and their initial metric, with (q2, qm) then wide (:data:`LOADS_SERVO_INIT_D`); an offline
#: fit on a load-dependent servo's data: docs/plant.md ("The servo loads as inputs").
NORM_LOADS = (2.0, 0.4)
SERVO_LOAD_D = 100.0
LOADS_SERVO_INIT_D = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)


def _default_ilqgld() -> ILQGLDSettings:
    return ILQGLDSettings(
        n_pretrain=5, n_noisy=10, command_noise=(0.1, 0.05), eps_T=0.04, eps_M=0.05,
        max_episodes=8, patience=2, goal=0.002, n_explore=0, pretrain_warm=True,
        trust_weight=1.0, trust_shrink=0.5, trust_grow=4.0, trust_bounds=(1.0, 1e3),
        fallback=True,
    )  # fmt: skip


def _default_solver() -> ILQRSettings:
    return ILQRSettings(max_iter=200, lambda_init=1e-3, warn=False)


def _default_optimum_planner() -> PlannerSettings:
    # in-process: the loop may itself run in a worker process (``brachiation reproduce``)
    return PlannerSettings(optimise_time=False, multistart=MultiStartSettings(workers=1))


def _real(v: Any) -> bool:
    """A finite real number (an int or a float, not a bool)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class LearningSettings:
    """Knobs of the brachiation recipe (defaults and why).

    Attributes:
        loop: Algorithm 2's knobs (:class:`agents.learning.ilqgld.ILQGLDSettings`): 5
            artificial targets × (1 clean + 10 noisy) runs, noise σ = (0.1, 0.05) rad
            (SPEC §10), ε_T = 0.04 m, ε_M = 0.05 (one-step nMSE of the new episode before
            training on it: it stays 1e-2 – 1e-1 on the brachiation while the nMSE on the
            true optimum is ~1e-3, so SPEC's 1e-3 would never hold), ≤ 8 iLQG-LD episodes, stop
            after 2 without a new best, or at the issue's goal of 2 mm. ``n_explore`` (noisy
            runs of each episode's law, learned from) is off: measured over two full
            ``brachiation reproduce --seed 0`` runs, 3 against 0: swing-up Δm −0.15 1.27 vs
            3.74 mm, first brachiation 1.39 vs 0.14 mm, Δm −0.20 4.07 vs 2.65 mm, +0.30 15.0
            vs 21.6 mm, sweep 55 vs 57 of 63 recovered (range [−0.25, +0.15] vs
            [−0.35, +0.25] kg), with ~30 % more env steps. ``min_episodes``: per phase kind,
            :attr:`min_episodes_by_kind`.
            ``pretrain_warm``: the artificial targets are planned from the nominal optimum
            (:attr:`optimum_planner`), not from the cold guesses, so the pre-training data
            covers the basin the loop plans in (first brachiation, seed 0: nMSE on the true
            optimum 2.2e-4 instead of 3.3e-3 after the first episode; Δm +0.30: 0.89 mm in 3
            episodes instead of 0.43 mm in 7; swing-up 1.19 mm in 5 instead of 0.84 mm in 4).
            **Trust region** on (``trust_weight`` ρ0 = 1, ×0.5 after a new best, ×4 otherwise,
            never below ρ0: ``trust_bounds`` (1, 1e3)): every re-plan after the first is
            anchored to the best episode's executed states in :attr:`trust_scales`. Without
            it a swing-up re-plan often left the data and the next episode missed by
            0.5-0.8 m, and the following re-plans started from there; with it such jumps
            still occur (Δm +0.30: 0.48 m at episode 4), but the next re-plan restarts from
            the best episode with a narrower region. ρ0 = 1 makes the proximal term ~0.3-1 on the first anchored re-plan,
            the order of the terminal-error terms it trades against (J ≈ 16-21, mostly
            tension); keeping ρ ≥ ρ0 (rather than shrinking it to 1e-3) because re-plans at
            ρ 0.25-0.5 jumped to 0.4-0.7-m misses (Δm −0.25 then failed, 52 mm after 8
            episodes; recovered at episode 6 with the floor). Measured on the swing-up (seed
            0, before → after): Δm −0.15 5.61 mm → 1.13 mm (4 episodes both,
            ``brachiation learn --task swing-up --mass-change -0.15 --seed 0``); sweep runs as
            ``reproduce``'s (stop at ε_T), first episode within ε_T: Δm −0.30 none (75 mm) →
            6, −0.25 5 → 6, +0.10 2 → 4, +0.25 none (47 mm) → 4, +0.30 7 → 7, +0.35 none
            (60 mm) → 8, +0.40 none (72 mm) → 5, +0.45 6 → 7, +0.50 none (129 mm) → 5; the
            first episode is unchanged (no anchor yet), so the points recovered there are.
            **Fallback** on: a phase whose loop ends above the 2-mm goal runs the nominal
            real-target plan once more and keeps it if it did better (one episode more; a
            phase that met the goal is unchanged). Why: under sensor noise of std ≥ 1e-2 the
            learned laws missed by more than the nominal law (docs/robustness.md).
        target_box: Artificial targets: bar position perturbed uniformly by ±(dx, dy) [m].
        rows: State rows the residual corrects: the joint and the servo accelerations (2, 3,
            6, 7; the paper: the 2 joint accelerations). Why, measured: docs/plant.md.
        coupled_rows: Per row, the angle row coupled by Δt²/2 (see StepResidualDynamics).
        features: Rows of the nominal model's f̃(x, u) appended to z as extra inputs
            (:class:`agents.learning.composite.ResidualDynamics`): default ``(2, 3)``, the
            nominal joint accelerations ã, so z = (x; u; ã) has 12 entries. ``()``: the
            paper's z = (x; u).
        inputs: Indices into z = (x; u; ã) of the joint-acceleration model's inputs. Default
            ``(0, 1, 2, 3, 10, 11)`` = (q, q̇, ã).
            A mass error gives the exact residual ``(M_t⁻¹M̃ − I) ã + c(q, q̇)`` (linear in ã
            with coefficients of q; c quadratic in q̇; tested in
            ``tests/test_composite.py::test_mass_error_is_linear_in_the_nominal_acceleration``),
            so the servo states and commands enter only through ã and LWPR's local linear
            models are exact along it. Measured, seed 0, Δm −0.15, nMSE on the true optimum
            at the loop's end, against the previous (q, q̇, qm) with its metric (60, 6000, 200,
            200, 600, 20): swing-up 1.2e-4 with 430 fields (0.43 mm) instead of 2.3e-3 with
            812 (1.17 mm); second brachiation 5.6e-6 with 203 instead of 1.2e-4 with 256 (10
            passes per episode both). Offline, on the previous run's data (20 passes, scored on
            the true optimum): swing-up (q, q̇, qm) 2.4e-3 / 810 fields, (q, ã) 1.1e-3 / 916,
            (q, q̇, ã) 6.7e-5 / 453; second brachiation 1.1e-4 / 253 vs 1.4e-5 / 202. Before
            that, (q, q̇, qm) had replaced all 10 entries of (x; u) (the paper's eq. 14,
            ``tuple(range(10))`` with ``features=()``): on the first brachiation it learned with
            4x fewer fields and reached 5 mm where (x; u) swung between 15 and 75 mm.
        init_D: LWPR's initial distance metric on normalised inputs, per input of
            (q1, q2, q̇1, q̇2, ã1, ã2), from an offline grid on the swing-up's and second
            brachiation's data (the values of the best per-input widths, ×(range/std)² from the
            data-std units of the grid): narrow along q (the coefficients of ã are
            trigonometric in q2, the gravity change in q1), wide along ã (the residual is
            linear in it). In the loop (swing-up, seed 0): q̇ twice as narrow, (100, 20), sent the
            first episode 62 mm off and the loop ended at 21.5 mm with nMSE 2.6e-2 (another
            pumping pattern than the true optimum's); q twice as narrow, (2000, 10000): 0.42
            mm, 1.1e-4 with 735 fields. (The metric of the (q, q̇, qm) inputs came from their
            curvature: RMS second derivative per normalised input ≈ 90 for q2, 2-7 for q̇ and
            qm1; doubled, it had halved the brachiations' nMSE.)
        w_gen, init_alpha, penalty, diag_only: LWPR settings (SPEC §10).
        init_lambda, final_lambda, add_threshold, update_D: LWPR's forgetting schedule, its
            test for adding a PLS projection and whether the metric adapts. With the
            reference defaults (λ 0.999 → 0.99999, add_threshold 0.5) the fields keep 2-3 of
            the 6 projections and fit with a bias (nMSE 1e-3 even on noise-free data);
            λ = 0.99 with add_threshold 1.5 gives all 6, and an adapting metric widened the
            fields along q2 and raised the nMSE 20x, so it is fixed. Offline on the loop's
            schedule: nMSE on the true optimum 3.5e-5 instead of 5e-3 (first brachiation,
            ~200 fields). In the loop (seed 0, Δm −0.15 unless said, against the previous
            isotropic 30 / reference λ / 10+5 passes): first brachiation 1.5 mm in 2
            episodes (nMSE 1.3e-3) vs 0.14 mm in 5 (4.6e-3); Δm +0.30 1.97 mm vs 21.6 mm;
            swing-up 5.6 mm vs 3.7 mm.
        norm_in: LWPR input scales (per entry of z = (x; u; f̃[features]) before ``inputs``
            selection): SPEC §10's ranges of (x; u), then :data:`NORM_FEATURES`.
        pretrain_passes: Training passes over the pre-training data.
        episode_passes: Passes over each iLQG-LD episode's data (each with ``replay`` old
            transitions). 20: the swing-up's nMSE on the true optimum after 4 episodes 5.6e-5
            instead of 1.2e-4 with 10 (same env steps); with 10 passes and 8 episodes
            (``min_episodes`` 8) it reached 5.3e-5 after 6.
        replay: Old transitions replayed with each iLQG-LD pass (against forgetting).
        cutoff: LWPR activation cutoff in predictions.
        optimise_time: Temporal optimisation in each plan (not implemented in the loop: fixed
            horizons, so a warm start keeps its knots).
        ilqr: Solver settings of every plan (λ0 = 1e-3 as the planning recipe, the solver's
            stopping rule, at most 200 iterations).
        swing_up_starts: (frequency [Hz], u2 [rad]) of the swing-up's pumping guesses.
        cold_restarts: Also re-plan every iLQG-LD episode from the cold guesses, keep the
            cheaper plan (off: only as ``cold_restart_distance`` says).
        cold_restart_distance: Re-plan an iLQG-LD episode from the cold guesses too (the
            cheaper plan kept) when the warm-started re-plan and the plan it started from both
            miss the bar by more than this on their own models [m] (default ε_T, 0.04;
            ``None``: never): that basin is stuck. Swing-up, servo bandwidth −30 %: warm
            re-plans planned 85-89 mm in every episode, executed 88.8-89.1 mm (seeds 0-2);
            docs/plant.md.
        warm_from_nominal: Warm-start the first composite-model plan from the nominal
            model's real-target plan (whose neighbourhood the pre-training data covers);
            ``False``: from the cold guesses. Measured (seed 0, Δm −0.15, ≤ 8 episodes, each
            phase on its own, nMSE evaluation on): swing-up first
            iLQG-LD episode 19.7 mm instead of 772 mm, best 3.74 mm instead of 9.7 mm, 55 s
            instead of 178 s; first brachiation 0.14 mm in 5 episodes instead of 1.89 mm in 4.
            (Also tried: ``ILQGLDSettings.warm_from_best``: swing-up best 3.72 mm, first
            brachiation 0.32 mm — no gain, left off.)
        optimum_planner: Planner of the real-target nominal plan (the warm start above, and of
            the pre-training's artificial targets when ``loop.pretrain_warm``) and of the
            true-model optimum the nMSE is evaluated on: the multi-start recipe of
            :func:`agents.brachiation.planning.plan_phase` at the loop's horizon, without
            temporal optimisation, in-process (``None``: the cold guesses and the loop's
            200-iteration solver, as ``plan(None, None, None)``). The cold solve stops in
            worse local optima (swing-up J 26.3 and 4.1 mm instead of 16.01 and 0.39 mm on the
            true model at Δm −0.15; first brachiation the 24.5-optimum instead of 20.79), so
            the nMSE "on the true optimum" was measured on a trajectory no good plan follows.
        trust_scales: State scales ``S`` [rad, rad/s] of the trust region's proximal cost
            ``ρ Σ_k ‖(x_k − x^e_k)/S‖² Δt`` (:class:`ProximalRunningCost`; ρ and its adaptation
            are ``loop.trust_*``): LWPR's input scales of the state, so the anchor measures
            the distance from the data in the units the model's receptive fields see it.
        min_episodes_by_kind: ``(kind, n)`` pairs: phases of that kind run at least ``n``
            iLQG-LD episodes (the loop's ``min_episodes``; a kind not listed keeps
            ``loop.min_episodes``, 0; ``loop.max_episodes``, 8, still caps the loop, e.g.
            ``brachiation learn --max-episodes``; ``()``: stop at the first goal, as
            ``reproduce``'s sweep). "Then keep going while it still improves": the model
            goes on improving along the optimum after the 2-mm goal. Default: the swing-up
            8, the brachiations 4. First brachiation, Δm −0.15: nMSE on the true optimum 2e-4
            after the first episode, which already met the goal, 6e-5 after the fourth; the
            brachiations' nMSE after 4 is 4.5-6.5e-6 with the current inputs (second
            brachiation, seeds 0-2; first brachiation, seed 0: 4.4e-6). The swing-up's 4-s
            pumping movement covers far more states; its nMSE after episodes 4 / 8, seeds 1
            and 2 (``--seed``): 1.4e-4 / 5.7e-5 and 1.3e-4 / 2.1e-5 (below 1e-4 from episode
            7 and 5); grasp errors 0.49 → 0.39 and 0.42 → 0.39 mm; +1,600 env steps (+7 %).
        command_history: Commands kept in the planner's state (0-8; default 4,
            :data:`COMMAND_HISTORY`): a plant that applies a command up to that many control
            periods late is a function of the servo model's inputs (docs/plant.md).
        servo_rows: The rows learned by the second LWPR model (the servo accelerations; ``()``:
            one model for every row, on ``inputs``).
        servo_inputs: Its inputs, indices into z = (x; u; ã), before the kept commands are
            added after the first five (default (q2, qm1, qm2, q̇m1, q̇m2; u1, u2)).
        servo_init_D: Its initial metric per entry of ``servo_inputs`` (the kept commands get
            :data:`HISTORY_D`).
        servo_loads: The nominal servo loads (τ, r_d F) as two more servo-model inputs
            (:class:`agents.brachiation.features.ServoLoads`), after its others, scaled by
            :data:`NORM_LOADS`, metric ``servo_load_D``. Off in the shipped recipe; the
            candidate recipe ``"servo-loads"`` (:data:`RECIPES`) turns it on with (q2, qm)
            wide. Why and what it measured: docs/plant.md ("The servo loads as inputs").
        servo_load_D: init_D along each load (with ``servo_loads``).
        servo_init_S2: The servo model's LWPR ``init_S2``, each projection's initial Σ w s²:
            a ridge prior on its regressions (1e-10, LWPR's default: none). The candidate
            ``"servo-loads-ridge"`` sets 1 (docs/plant.md, "A ridge prior").
        trust_phases: Phase kinds (``"swing-up"``, ``"brachiation"``) whose loop uses the
            trust region (``loop.trust_*``); the others plan as the paper (``trust_weight``
            0). Default: both kinds. With the doubled LWPR metric and ``min_episodes`` the
            brachiations' re-plans after a miss wandered off too (first brachiation, Δm
            +0.30, seed 0: 17.5, 34.9, 74.3, 36.4 mm without, 17.5, 22.4, 9.0, 44.0, 0.85 mm
            with; Δm −0.15 0.20 vs 0.19 mm, nMSE 4.5e-5 vs 8.4e-5; −0.20 0.21 vs 0.48 mm,
            7.0e-5 vs 8.0e-5; second brachiation 0.12 vs 0.13 mm; the movement run failed
            its grasps without (4.6 mm) and held them with (0.88 mm)). Before those changes
            the brachiations planned without it (their errors moved both ways with it).
    """

    loop: ILQGLDSettings = field(default_factory=_default_ilqgld)
    target_box: tuple[float, float] = (0.03, 0.02)
    rows: tuple[int, ...] = RESIDUAL_ROWS
    coupled_rows: tuple[int, ...] | None = COUPLED_ROWS
    features: tuple[int, ...] = (2, 3)
    inputs: tuple[int, ...] = (0, 1, 2, 3, 10, 11)
    init_D: float | tuple[float, ...] = (1000.0, 5000.0, 50.0, 10.0, 3.0, 1.5)
    w_gen: float = 0.2
    init_alpha: float = 50.0
    penalty: float = 1e-6
    diag_only: bool = True
    init_lambda: float = 0.99
    final_lambda: float = 0.99
    add_threshold: float = 1.5
    update_D: bool = False
    norm_in: tuple[float, ...] = NORM_IN + NORM_FEATURES
    pretrain_passes: int = 20
    episode_passes: int = 20
    replay: int = 2000
    cutoff: float = 0.001
    optimise_time: bool = False
    ilqr: ILQRSettings = field(default_factory=_default_solver)
    swing_up_starts: tuple[tuple[float, float], ...] = SWING_UP_STARTS
    cold_restarts: bool = False
    cold_restart_distance: float | None = 0.04
    warm_from_nominal: bool = True
    optimum_planner: PlannerSettings | None = field(default_factory=_default_optimum_planner)
    trust_scales: tuple[float, ...] = NORM_IN[:8]
    trust_phases: tuple[str, ...] = ("swing-up", "brachiation")
    min_episodes_by_kind: tuple[tuple[str, int], ...] = (("swing-up", 8), ("brachiation", 4))
    command_history: int = COMMAND_HISTORY
    servo_rows: tuple[int, ...] = SERVO_ROWS
    servo_inputs: tuple[int, ...] = SERVO_INPUTS
    servo_init_D: tuple[float, ...] = SERVO_INIT_D
    servo_loads: bool = False
    servo_load_D: float = SERVO_LOAD_D
    servo_init_S2: float = 1e-10

    def __post_init__(self) -> None:
        bad = [k for k in self.trust_phases if k not in PHASE_KINDS]
        if bad:
            raise ValueError(f"trust_phases must be kinds of {PHASE_KINDS}, got {bad}")
        pairs = tuple(tuple(p) for p in self.min_episodes_by_kind)
        if not all(
            len(p) == 2 and p[0] in PHASE_KINDS and isinstance(p[1], int)
            and not isinstance(p[1], bool) and p[1] >= 0
            for p in pairs
        ):  # fmt: skip
            raise ValueError(
                f"min_episodes_by_kind must be (kind, int >= 0) pairs with kinds of "
                f"{PHASE_KINDS}, got {self.min_episodes_by_kind!r}"
            )
        object.__setattr__(self, "min_episodes_by_kind", pairs)
        h = self.command_history
        if isinstance(h, bool) or not isinstance(h, int) or not 0 <= h <= 8:
            raise ValueError(f"command_history must be an int in [0, 8], got {h!r}")
        d = self.cold_restart_distance
        if d is not None and not (_real(d) and d >= 0):
            raise ValueError(
                f"cold_restart_distance must be None or a finite float >= 0 [m], got {d!r}"
            )
        dl = self.servo_load_D
        if not (_real(dl) and dl > 0):
            raise ValueError(f"servo_load_D must be a finite metric > 0, got {dl!r}")
        s2 = self.servo_init_S2
        if not (_real(s2) and s2 >= 0):
            raise ValueError(f"servo_init_S2 must be a finite float >= 0, got {s2!r}")
        if self.servo_loads and not self.servo_rows:
            raise ValueError("servo_loads needs a servo model (servo_rows), got servo_rows=()")
        sc = np.asarray(self.trust_scales, dtype=float)
        if sc.shape != (8,) or not np.all(np.isfinite(sc) & (sc > 0)):
            raise ValueError(f"trust_scales must be 8 finite scales > 0, got {self.trust_scales!r}")
        self._check_layout()

    def _check_layout(self) -> None:
        """The residual's layout: rows of the 8-state, inputs of z = (x; u; ã), their scales.

        What :func:`make_composite` indexes with (compiled kernels do not bounds-check).
        """
        n_f = _index_tuple("features", self.features, 8)
        n_z = 10 + len(n_f)
        rows = _index_tuple("rows", self.rows, 8, empty=False)
        _index_tuple("servo_rows", self.servo_rows, 8)
        if self.coupled_rows is not None:
            coupled = _index_tuple("coupled_rows", self.coupled_rows, 8, distinct=False)
            if len(coupled) != len(rows):
                raise ValueError(
                    f"coupled_rows must pair with rows {rows}, got {self.coupled_rows!r}"
                )
        inputs = _index_tuple("inputs", self.inputs, n_z, empty=False)
        servo = _index_tuple("servo_inputs", self.servo_inputs, n_z)
        norm = np.asarray(self.norm_in, dtype=float)
        if norm.shape != (n_z,) or not np.all(np.isfinite(norm) & (norm > 0)):
            raise ValueError(
                f"norm_in must be {n_z} finite scales > 0 (z = (x; u; ã)), got {self.norm_in!r}"
            )
        for name, d, n in (
            ("init_D", self.init_D, len(inputs)),
            ("servo_init_D", self.servo_init_D, len(servo)),
        ):
            a = np.asarray(d, dtype=float)
            if a.shape not in ((), (n,)) or not np.all(np.isfinite(a) & (a > 0)):
                raise ValueError(f"{name} must be one or {n} finite metrics > 0, got {d!r}")


def _index_tuple(
    name: str, value: Any, n: int, empty: bool = True, distinct: bool = True
) -> tuple[int, ...]:
    """``value`` as a tuple of ints in ``[0, n)`` (distinct; non-empty unless ``empty``)."""
    try:
        ix = tuple(value)
    except TypeError:
        ix = None
    if (
        ix is None
        or (not empty and not ix)
        or not all(isinstance(i, (int, np.integer)) and not isinstance(i, bool) for i in ix)
        or not all(0 <= i < n for i in ix)
        or (distinct and len(set(ix)) != len(ix))
    ):
        what = "distinct " if distinct else ""
        raise ValueError(f"{name} must be {what}ints in [0, {n - 1}], got {value!r}")
    return tuple(int(i) for i in ix)


def lean_settings(settings: LearningSettings | None = None) -> LearningSettings:
    """The recipe without Algorithm 2's pre-training (``brachiation learn --recipe lean``).

    The first episode runs the nominal plan on the plant, and learning starts from its data.
    Measured on every phase, seeds 0-2 (``python -m experiments.pretraining``, docs/learning.md):
    the 2-mm goal after 440 / 660 / 1,200 true-plant steps (first brachiation, second, swing-up)
    against the paper recipe's 12,320 / 12,320 / 22,800, final misses 0.21 / 0.19 / 0.30 mm
    against 0.19 / 0.12 / 0.36 mm. The paper's recipe stays the reproduction default.
    """
    s = settings or LearningSettings()
    return dataclasses.replace(s, loop=dataclasses.replace(s.loop, n_pretrain=0))


def servo_loads_settings(settings: LearningSettings | None = None) -> LearningSettings:
    """The candidate recipe with the servo loads among the servo model's inputs.

    ``servo_loads`` on, the servo model's metric wide along (q2, qm) (the loads carry what it
    resolved there) and :data:`SERVO_LOAD_D` along the loads; everything else the shipped
    recipe's. Not the default: it meets the goal on four of the first brachiation's five
    load-dependent-servo rows (one with the shipped recipe) but loses the swing-up at seeds 1
    and 2, where its servo model extrapolates absurdly (docs/plant.md, "The servo loads as
    inputs").
    """
    s = settings or LearningSettings()
    return dataclasses.replace(s, servo_loads=True, servo_init_D=LOADS_SERVO_INIT_D)


def servo_loads_ridge_settings(settings: LearningSettings | None = None) -> LearningSettings:
    """:func:`servo_loads_settings` with a ridge prior (``servo_init_S2`` 1) on its servo model.

    Not the default: it removes the servo model's outliers and recovers the first
    brachiation's largest load-dependent servo, but misses three swing-up rows, one of which
    the shipped recipe meets (docs/plant.md, "A ridge prior on the servo model's
    regressions").
    """
    return dataclasses.replace(servo_loads_settings(settings), servo_init_S2=1.0)


#: Named recipes of ``brachiation learn --recipe``: name → a function making its settings.
RECIPES: dict[str, Callable[[], LearningSettings]] = {
    "paper": LearningSettings,
    "lean": lean_settings,
    "servo-loads": servo_loads_settings,
    "servo-loads-ridge": servo_loads_ridge_settings,
}


def quick_settings(settings: LearningSettings | None = None) -> LearningSettings:
    """The reduced budget of the quick runs (``reproduce --quick``, ``robustness --quick``).

    One artificial target × 2 noisy runs of pre-training (3 passes over its data), at most 2
    iLQG-LD episodes (2 passes each), no minimum number of episodes per kind: minutes become
    seconds, at the price of the error reached (a smoke test of the recipe, not its result).
    """
    s = settings or LearningSettings()
    loop = dataclasses.replace(s.loop, n_pretrain=1, n_noisy=2, max_episodes=2)
    return dataclasses.replace(
        s, loop=loop, pretrain_passes=3, episode_passes=2, min_episodes_by_kind=()
    )


def _sub_params(
    params: BrachiatorParams, phase: int, bars: Sequence[float], task: TaskSettings
) -> BrachiatorParams:
    """The parameters of ``phase``'s subsystem."""
    return params.subsystem(task_phases(tuple(bars))[phase].subsystem, task.damping)


def make_composite(
    phase: int,
    bars: Sequence[float] = DEFAULT_BARS,
    task: TaskSettings | None = None,
    settings: LearningSettings | None = None,
    lwpr: LWPR | ResidualStack | list[LWPR] | None = None,
) -> StepResidualDynamics:
    """Nominal dynamics of ``phase``'s subsystem + a (new or given) LWPR residual, fused rollout.

    The residual: one LWPR on ``settings.inputs`` for ``settings.rows``, or (rows in
    ``settings.servo_rows``) a :class:`ResidualStack` of the joint and the servo model (module
    constants); a given residual keeps its models and gets this layout's inputs.
    """
    task = task or TaskSettings()
    s = settings or LearningSettings()
    sub = _sub_params(nominal_params(), phase, bars, task)
    nom: Any = BrachiatorDynamics(sub)
    step_fn, packed = _kernels.step_into, sub.packed
    if s.command_history:  # the state keeps the last commands (agents.control.history)
        nom = CommandHistory(nom, s.command_history, 0)
        step_fn = _kernels.step_hist_into
        packed = np.append(packed, 0.0)  # P_HIST_DELAY: the current command drives the step
    # the compiled f of the features' model, by (kept commands, servo loads)
    f_fn = {
        (False, False): _kernels.eval_state,
        (True, False): _kernels.eval_state_hist,
        (False, True): _features.eval_state_loads,
        (True, True): _features.eval_state_hist_loads,
    }[(bool(s.command_history), s.servo_loads)]
    h = s.command_history
    n_xa = 8 + 2 * h
    features, feature_model = s.features, None
    if s.servo_loads:  # the loads: rows n_xa, n_xa + 1 of the feature model (f̃; τ; r_d F)
        features = s.features + (n_xa, n_xa + 1)
        feature_model = _features.ServoLoads(nom, sub.packed)

    def z_index(i: int) -> int:  # an index of z = (x; u; ã) in z = (x; kept commands; u; ã)
        return i if i < 8 else i + 2 * h

    joint_rows = tuple(r for r in s.rows if r not in s.servo_rows)
    servo_rows = tuple(r for r in s.rows if r in s.servo_rows)
    residual: Any = lwpr
    if residual is None:
        norm = np.asarray(s.norm_in, dtype=float)
        joint = _lwpr(s, s.init_D, norm[list(s.inputs)], len(joint_rows))
        if not servo_rows:
            residual = joint
        else:  # the servo model: its state inputs, the kept commands, then its other inputs
            n_state = sum(1 for i in s.servo_inputs if i < 8)
            norm_s = norm[list(s.servo_inputs)]
            servo_norm = np.concatenate(
                [norm_s[:n_state], np.tile(norm[8:10], h), norm_s[n_state:]]
            )
            servo_D = (
                tuple(s.servo_init_D[:n_state]) + (HISTORY_D,) * (2 * h)
                + tuple(s.servo_init_D[n_state:])
            )  # fmt: skip
            if s.servo_loads:
                servo_norm = np.concatenate([servo_norm, NORM_LOADS])
                servo_D = servo_D + (float(s.servo_load_D),) * 2
            servo = _lwpr(s, servo_D, servo_norm, len(servo_rows), s.servo_init_S2)
            residual = [joint, servo]
    n_z = n_xa + 2 + len(features)
    if isinstance(residual, (list, ResidualStack)):  # the blocks' inputs in this layout
        servo_ix = [z_index(i) for i in s.servo_inputs if i < 8] + list(range(8, n_xa))
        servo_ix += [z_index(i) for i in s.servo_inputs if i >= 8]
        if s.servo_loads:  # the last two entries of z
            servo_ix += [n_z - 2, n_z - 1]
        models = residual.models if isinstance(residual, ResidualStack) else residual
        residual = ResidualStack(models, [[z_index(i) for i in s.inputs], servo_ix])
        inputs: tuple[int, ...] = tuple(range(n_z))
        rows = joint_rows + servo_rows
    else:
        inputs, rows = tuple(z_index(i) for i in s.inputs), tuple(s.rows)
    coupled = None if s.coupled_rows is None else tuple(
        dict(zip(s.rows, s.coupled_rows, strict=True))[r] for r in rows
    )  # fmt: skip
    return StepResidualDynamics(
        nom, residual, rows=rows, coupled_rows=coupled, inputs=inputs, cutoff=s.cutoff,
        compiled_step=CompiledStep(step_fn, packed, f_fn=f_fn, f_in_scratch=True),
        features=features, feature_model=feature_model,
    )  # fmt: skip


def _lwpr(
    s: LearningSettings, init_D: Any, norm_in: Any, n_out: int, init_S2: float = 1e-10
) -> LWPR:
    """A fresh LWPR model with the recipe's settings (``init_S2``: LWPR's default, no prior)."""
    d = np.asarray(init_D, dtype=float)
    n_in = len(norm_in)
    D = np.diag(np.broadcast_to(d, (n_in,)).copy()) if d.ndim else float(d)
    return LWPR(
        n_in, n_out, init_D=D, w_gen=s.w_gen, init_alpha=s.init_alpha, penalty=s.penalty,
        diag_only=s.diag_only, init_lambda=s.init_lambda, final_lambda=s.final_lambda,
        add_threshold=s.add_threshold, update_D=s.update_D, norm_in=np.asarray(norm_in, float),
        init_S2=float(init_S2),
    )  # fmt: skip
