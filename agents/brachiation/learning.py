"""The brachiator's iLQG-LD recipe (paper §4, Algorithm 2; SPEC §10): one learned model per phase.

Puts the generic loop of :mod:`agents.learning.ilqgld` on the brachiation env:

* **plant**: the true env (``brachiation_env.constants.ENV_ID``), only ``reset``/``step``; a phase
  runs on its own from its nominal start (``reset(options={"phase": j})``) and ends with the
  commanded grasp; its error is the env's ``grasp_distance``;
* **model**: nominal Table-1 dynamics + an LWPR residual of the planner's RK4 step on the joint
  accelerations (:class:`agents.learning.composite.StepResidualDynamics`, 2 outputs as the
  paper, angle rows coupled by Δt²/2), with the fused compiled rollout;
* **planner**: the planning recipe of :mod:`agents.brachiation.planning` at a fixed horizon
  (temporal optimisation off by default), warm-started from the previous plan;
* **agent**: :class:`ILQGLDAgent`, shaped like a Stable-Baselines3 model (``learn``,
  ``predict``, ``save``, ``load``).

Every knob is in :class:`LearningSettings` with its default and the reason for it.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.brachiation.movement import (
    MovementEpisode,
    MovementLearning,
    MovementSettings,
    learn_movement,
)
from agents.brachiation.planning import (
    Plan,
    PlannerSettings,
    final_distances,
    plan_phase,
    with_delay,
)
from agents.brachiation.problem import (
    COMMAND_AT_GRASP,
    BrachiatorDynamics,
    TaskSettings,
    hold_command,
    initial_controls,
    phase_problem,
    swing_up_controls,
)
from agents.control.feedback import FeedbackPlan
from agents.control.history import CommandHistory, with_command_history
from agents.control.ilqr import ILQRResult, ILQRSettings, solve
from agents.control.multistart import MultiStartSettings
from agents.control.ocp import HybridProblem
from agents.learning.composite import CompiledStep, StepResidualDynamics, nmse
from agents.learning.ilqgld import (
    EpisodeRecord,
    ILQGLDResult,
    ILQGLDSettings,
    PlannedLaw,
    ProximalRunningCost,
    ResidualLearner,
    TrustRegion,
    run_ilqgld,
)
from agents.learning.lwpr import LWPR
from agents.learning.stack import ResidualStack
from brachiation_env import _kernels
from brachiation_env.hybrid import DEFAULT_BARS, PHASE_KINDS, task_phases
from brachiation_env.params import BrachiatorParams, nominal_params
from brachiation_env.plant import Plant

__all__ = [
    "LearningSettings",
    "BrachiationPlanner",
    "BrachiationInterface",
    "PhaseLearning",
    "learn_phase",
    "phase_loop",
    "make_composite",
    "true_optimum",
    "true_optimum_nmse",
    "oracle_plan",
    "PAPER_ROWS",
    "SERVO_ROWS",
    "TrueOptimum",
    "ILQGLDAgent",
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
#: inputs), and their initial metric: moderately narrow along (q2, qm) where the spring's
#: load acts, wide along the servo velocities and the commands, in which the servo errors
#: are linear.
SERVO_INPUTS = (1, 4, 5, 6, 7, 8, 9)
SERVO_INIT_D = (5.0, 5.0, 5.0, 1.0, 1.0, 1.0, 1.0)
#: init_D along each kept command.
HISTORY_D = 1.0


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
        cold_restarts: Also re-plan each iLQG-LD episode from the cold guesses, keep the
            cheaper plan (off: warm start only).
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
    swing_up_starts: tuple[tuple[float, float], ...] = (
        (0.60, math.pi / 4),
        (0.65, math.pi / 4),
        (0.70, 0.0),
        (0.60, 0.0),
    )
    cold_restarts: bool = False
    warm_from_nominal: bool = True
    optimum_planner: PlannerSettings | None = field(default_factory=_default_optimum_planner)
    trust_scales: tuple[float, ...] = NORM_IN[:8]
    trust_phases: tuple[str, ...] = ("swing-up", "brachiation")
    min_episodes_by_kind: tuple[tuple[str, int], ...] = (("swing-up", 8), ("brachiation", 4))
    command_history: int = COMMAND_HISTORY
    servo_rows: tuple[int, ...] = SERVO_ROWS
    servo_inputs: tuple[int, ...] = SERVO_INPUTS
    servo_init_D: tuple[float, ...] = SERVO_INIT_D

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


#: Named recipes of ``brachiation learn --recipe``: name → a function making its settings.
RECIPES: dict[str, Callable[[], LearningSettings]] = {
    "paper": LearningSettings,
    "lean": lean_settings,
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
    step_fn, f_fn, packed = _kernels.step_into, _kernels.eval_state, sub.packed
    if s.command_history:  # the state keeps the last commands (agents.control.history)
        nom = CommandHistory(nom, s.command_history, 0)
        step_fn, f_fn = _kernels.step_hist_into, _kernels.eval_state_hist
        packed = np.append(packed, 0.0)  # P_HIST_DELAY: the current command drives the step
    h = s.command_history
    n_xa = 8 + 2 * h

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
            residual = [joint, _lwpr(s, servo_D, servo_norm, len(servo_rows))]
    n_z = n_xa + 2 + len(s.features)
    if isinstance(residual, (list, ResidualStack)):  # the blocks' inputs in this layout
        servo_ix = [z_index(i) for i in s.servo_inputs if i < 8] + list(range(8, n_xa))
        servo_ix += [z_index(i) for i in s.servo_inputs if i >= 8]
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
        compiled_step=CompiledStep(step_fn, packed, f_fn=f_fn), features=s.features,
    )  # fmt: skip


def _lwpr(s: LearningSettings, init_D: Any, norm_in: Any, n_out: int) -> LWPR:
    """A fresh LWPR model with the recipe's settings."""
    d = np.asarray(init_D, dtype=float)
    n_in = len(norm_in)
    D = np.diag(np.broadcast_to(d, (n_in,)).copy()) if d.ndim else float(d)
    return LWPR(
        n_in, n_out, init_D=D, w_gen=s.w_gen, init_alpha=s.init_alpha, penalty=s.penalty,
        diag_only=s.diag_only, init_lambda=s.init_lambda, final_lambda=s.final_lambda,
        add_threshold=s.add_threshold, update_D=s.update_D, norm_in=np.asarray(norm_in, float),
    )  # fmt: skip


class BrachiationPlanner:
    """Plans one phase on the nominal or a composite model (the loop's :class:`Planner`).

    ``n_steps``: the phase's knots (default: the phase planned on its own,
    :meth:`TaskSettings.steps`; the multi-phase task learns each phase at the movement's
    horizons, as :func:`agents.brachiation.planning.plan_multi` initialises it).
    """

    def __init__(
        self,
        phase: int,
        bars: Sequence[float] = DEFAULT_BARS,
        task: TaskSettings | None = None,
        settings: LearningSettings | None = None,
        callback: Callable[[Any], Any] | None = None,
        n_steps: int | None = None,
    ) -> None:
        self.phase = int(phase)
        self.n_steps = None if n_steps is None else int(n_steps)
        self.bars = tuple(bars)
        self.task = task or TaskSettings()
        self.settings = settings or LearningSettings()
        self.callback = callback
        self.kind = task_phases(self.bars)[self.phase].kind

    def problem(self, model: Any | None, target: Any | None) -> HybridProblem:
        """The phase's problem, with ``model`` as its dynamics and the target offset by ``target``."""
        prob = phase_problem(
            nominal_params(), self.phase, self.bars, self.task,
            target_offset=(0.0, 0.0) if target is None else tuple(target), n_steps=self.n_steps,
        )  # fmt: skip
        if self.settings.command_history:
            hold = hold_command(prob.x0, prob.u_min, prob.u_max)
            past = np.tile(hold, (self.settings.command_history, 1))
            return with_command_history(prob, past, dynamics=None if model is None else [model])
        if model is None:
            return prob
        ph = dataclasses.replace(prob.phases[0], dynamics=model)
        return dataclasses.replace(prob, phases=(ph,))

    def _cold(self, prob: HybridProblem) -> ILQRResult:
        """Solve from the recipe's initial guesses (SPEC §9).

        The swing-up tries each pumping pattern of :attr:`LearningSettings.swing_up_starts`
        and keeps the best J.
        """
        ilqr = self.settings.ilqr
        if self.kind != "swing-up":
            return solve(prob, initial_controls(prob, [self.kind]), ilqr, self.callback)
        best: ILQRResult | None = None
        for freq, u2 in self.settings.swing_up_starts:
            cand = solve(prob, [swing_up_controls(prob.phases[0], freq, u2)], ilqr, self.callback)
            if best is None or cand.cost < best.cost:
                best = cand
        assert best is not None
        return best

    def nominal_plan(self) -> PlannedLaw:
        """The real-target plan on the nominal model by ``settings.optimum_planner``."""
        if self.settings.optimum_planner is None:
            return self.plan(None, None, None)
        res = _optimum(
            None, self.phase, self.bars, self.task, self.settings.optimum_planner, self.n_steps
        )
        if self.settings.command_history:  # the same optimum on the state with the history
            res = solve(self.problem(None, None), res, self.settings.ilqr, self.callback)
        return self._planned(res)

    def plan(
        self, model: Any | None, target: Any | None, warm: Any | None,
        trust: TrustRegion | None = None,
    ) -> PlannedLaw:  # fmt: skip
        """Plan cold from the initial guesses, or warm from a previous :class:`ILQRResult`.

        Warm: the previous result re-solved on the new model (also cold when
        ``settings.cold_restarts``; the cheaper J is kept). ``trust``: add the proximal term
        of :class:`ProximalRunningCost` to the cost (anchored at ``trust.x``'s knots, scales
        ``settings.trust_scales``); the reported J and terms exclude it (its value is in
        ``info["trust_cost"]``).
        """
        prob = self.problem(model, target)
        if trust is not None and trust.weight > 0:
            ph = prob.phases[0]
            ref = np.asarray(trust.x, dtype=float)[: ph.n_steps]
            scales = tuple(self.settings.trust_scales) + NORM_IN[8:10] * ((ref.shape[1] - 8) // 2)
            proximal = ProximalRunningCost(ph.running_cost, ref, trust.weight, scales, ph.n_steps)
            ph = dataclasses.replace(ph, running_cost=proximal)
            prob = dataclasses.replace(prob, phases=(ph,))
        if isinstance(warm, ILQRResult) and warm.u[0].shape[0] == prob.n_steps[0]:
            res = solve(prob, warm, self.settings.ilqr, self.callback)
            if self.settings.cold_restarts or not math.isfinite(res.cost):
                cold = self._cold(prob)
                if cold.cost < res.cost or not math.isfinite(res.cost):
                    res = cold
            if not math.isfinite(res.cost):
                # the model's rollout diverges from every start (far from its data): run the
                # previous plan again, whose episode teaches the model where it is wrong
                res = warm
        else:
            res = self._cold(prob)
        return self._planned(res)

    def _planned(self, res: ILQRResult) -> PlannedLaw:
        """The loop's view of a solve: its feedback law, J without the trust term, distance."""
        law = FeedbackPlan.from_result(res)
        info: dict[str, Any] = {
            "switching_times_s": [float(res.final_time)], "iterations": int(res.nit)
        }  # fmt: skip
        dist = final_distances(res.problem, res)[0]
        terms = dict(res.cost_terms)
        cost = float(res.cost)
        if "phase0.trust" in terms:
            info["trust_cost"] = terms.pop("phase0.trust")
            cost -= info["trust_cost"]
        return PlannedLaw(law, cost, terms, float(dist), res, info)

    def sample_target(self, rng: np.random.Generator) -> tuple[float, float]:
        """Bar position offset uniformly within ±target_box."""
        bx, by = self.settings.target_box
        return (float(rng.uniform(-bx, bx)), float(rng.uniform(-by, by)))


class BrachiationInterface:
    """The loop's :class:`PlantInterface` on the brachiation env.

    Env contract (see :mod:`agents.brachiation.executor`): the observation starts with the
    state; ``command_to_action`` maps commands; the last step commands the grasp; the error is
    the env's ``grasp_distance``; after a successful grasp the state is ``pre_grasp_state``.

    With ``history`` (``LearningSettings.command_history``) the state also holds the previous
    command the env was given (at the first step: :func:`hold_command` of the phase's start,
    what the planner's problem starts from too).
    """

    def __init__(self, env: Any, phase: int, history: int = COMMAND_HISTORY) -> None:
        self.base = env.unwrapped
        self.phase = int(phase)
        self.history = int(history)
        self._past = np.zeros((self.history, 2))  # the last commands given, oldest first

    def reset_options(self) -> dict[str, Any]:
        """Start the phase at its nominal start."""
        if self.history:
            box = self.base.params.box
            hold = hold_command(self.base.default_start_state(self.phase), box.low, box.high)
            self._past = np.tile(hold, (self.history, 1))
        return {"phase": self.phase}

    def state(self, obs: Any, info: dict[str, Any]) -> np.ndarray:
        """The 8-dim state in the phase's own frame (then the last commands, with history)."""
        if "pre_grasp_state" in info:
            x = np.asarray(info["pre_grasp_state"], dtype=float)
        else:
            x = np.asarray(obs[:8], dtype=float)
        return np.concatenate([x, self._past.ravel()]) if self.history else x

    def action(self, u: np.ndarray, last: bool) -> np.ndarray:
        """The env action; grasp on the last step."""
        a = self.base.command_to_action(u, last)
        if self.history:  # the command the env applies (after the action's float32 rounding)
            self._past = np.vstack([self._past[1:], self.base.action_to_command(a)[None]])
        return a

    def error(self, obs: Any, info: dict[str, Any]) -> float:
        """Gripper-to-bar distance at the commanded grasp [m]."""
        return float(info.get("grasp_distance", info.get("distance_to_bar", math.nan)))


def _true_step(x: np.ndarray, u: np.ndarray, sub: BrachiatorParams, dt: float, substeps: int):
    out = np.empty_like(x)
    c = np.ascontiguousarray
    _kernels.step_batch(c(x), c(u), sub.packed, float(dt), int(substeps), True, out)
    return out


def _plant_of(plant: Plant | float) -> Plant:
    """``plant``, or the plant of a mass change Δm [kg] (shorthand of ``{"mass_change": Δm}``)."""
    return plant if isinstance(plant, Plant) else Plant.true(plant)


@dataclass
class TrueOptimum:
    """The true-model optimum of a phase and the exact residual targets along it (evaluation)."""

    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    distance_m: float
    cost: float


@functools.lru_cache(maxsize=32)
def _optimum(
    params: BrachiatorParams | None,
    phase: int,
    bars: tuple[float, ...],
    task: TaskSettings,
    planner: PlannerSettings,
    n_steps: int | None,
) -> ILQRResult:
    """The multi-start optimum of ``phase`` at the real target, on a model.

    The model of ``params`` (a plant's rigid-body model), or the nominal one (``None``).
    Cached per process: every sweep run of a phase shares the nominal one; callers must not
    modify it.
    """
    params = nominal_params() if params is None else params
    prob = phase_problem(params, phase, bars, task, n_steps=n_steps)
    return plan_phase(params, phase, bars, task, planner, problem=prob).result


def oracle_plan(
    phase: int,
    plant: Plant | float,
    bars: Sequence[float] = DEFAULT_BARS,
    task: TaskSettings | None = None,
    settings: LearningSettings | None = None,
    n_steps: int | None = None,
) -> ILQRResult:
    """The plan on the plant's own model (the oracle): the ceiling a learner is measured against.

    The multi-start optimum on the plant's rigid-body model; for a plant with a command delay
    of d steps, that optimum re-solved on the model whose state keeps the d pending commands
    (:class:`agents.control.history.CommandHistory` with delay d; its law's state is
    ``(x, u_{k-d}, ..., u_{k-1})``, warm-started from the rigid optimum's commands given d
    steps earlier). Noise, pulses and drift are not in any model.
    """
    task = task or TaskSettings()
    s = settings or LearningSettings()
    pl = _plant_of(plant)
    prob = phase_problem(pl.params, phase, bars, task, n_steps=n_steps)
    if s.optimum_planner is None:
        res = BrachiationPlanner(phase, bars, task, s, n_steps=n_steps)._cold(prob)
    else:
        res = _optimum(pl.params, phase, tuple(bars), task, s.optimum_planner, n_steps)
    if pl.delay_steps:
        res = with_delay(Plan(prob, res), pl.delay_steps, s.ilqr).result
    return res


def true_optimum(
    phase: int,
    plant: Plant | float,
    bars: Sequence[float] = DEFAULT_BARS,
    task: TaskSettings | None = None,
    settings: LearningSettings | None = None,
    env_substeps: int = 2,
    n_steps: int | None = None,
) -> TrueOptimum:
    """The oracle's trajectory of ``phase`` and the exact residual targets along it.

    :func:`oracle_plan` (evaluation only, as the paper's nMSE on the true optimum; a float is
    a mass change Δm, the paper's plants), then the exact step-residual targets of the plant
    (RK4 with ``env_substeps``, the applied command delayed as the plant delays it) in the
    learner's layout: the state with the previous command when ``settings.command_history``.
    """
    task = task or TaskSettings()
    s = settings or LearningSettings()
    pl = _plant_of(plant)
    sub = _sub_params(pl.params, phase, bars, task)
    res = oracle_plan(phase, pl, bars, task, s, n_steps)
    comp = make_composite(phase, bars, task, s)
    xs, u = res.x[0][:-1], res.u[0]
    x = np.ascontiguousarray(xs[:, :8])
    applied = u if pl.delay_steps == 0 else np.ascontiguousarray(xs[:, 8:10])
    dt = float(res.dt[0])
    x_next = _true_step(x, applied, sub, dt, env_substeps)
    h = s.command_history
    if h:  # the learner's state: the last h commands given (the hold command before the start)
        prob = res.problem
        hold = hold_command(prob.x0, prob.u_min, prob.u_max)
        given = np.vstack([np.tile(hold, (h, 1)), u])  # given[i + h] = u_i
        past = np.hstack([given[i : i + len(u)] for i in range(h)])  # u_{k-h}..u_{k-1}
        x = np.hstack([x, past])
        x_next = np.hstack([x_next, past[:, 2:], u])
    y = comp.targets(x, u, x_next, dt, task.integrator)
    return TrueOptimum(x, u, y, final_distances(res.problem, res)[0], float(res.cost))


#: The state rows whose nMSE is the paper's (§4.1: the two joint accelerations the model
#: learns there); the servo rows' is recorded apart (``true_optimum_nmse(..., SERVO_ROWS)``).
PAPER_ROWS = (2, 3)


def true_optimum_nmse(
    composite: StepResidualDynamics, opt: TrueOptimum, rows: Sequence[int] = PAPER_ROWS
) -> float:
    """nMSE of the residual's prediction against the exact residual on the true optimum.

    Over the outputs of the state ``rows`` (default the joint accelerations, the paper's
    outputs, so the number compares with §4.1's and with models that learn only those).
    """
    pick = [o for o, r in enumerate(composite.rows) if r in tuple(rows)]
    if not pick:
        return math.nan
    y_hat = composite.residual.predict(composite.z(opt.x, opt.u), composite.cutoff)
    return nmse(opt.y[:, pick], y_hat[:, pick])


@dataclass
class PhaseLearning:
    """What :func:`learn_phase` produced for one phase."""

    phase: int
    composite: StepResidualDynamics
    result: ILQGLDResult
    wall_time_s: float
    learner: ResidualLearner | None = None
    nominal: PlannedLaw | None = None  # the nominal real-target plan (warm start), if made


def phase_loop(
    settings: LearningSettings, phase: int, bars: Sequence[float] = DEFAULT_BARS, seed: int = 0
) -> ILQGLDSettings:
    """The loop knobs of ``phase``.

    ``settings.loop`` with ``seed``, the trust region off unless the phase's kind is in
    ``settings.trust_phases``, and the kind's ``settings.min_episodes_by_kind``.
    """
    loop = dataclasses.replace(settings.loop, seed=seed)
    kind = task_phases(tuple(bars))[phase].kind
    if kind not in settings.trust_phases:
        loop = dataclasses.replace(loop, trust_weight=0.0)
    for k, n in settings.min_episodes_by_kind:
        if k == kind:
            loop = dataclasses.replace(loop, min_episodes=n)
    return loop


def learn_phase(
    env: Any,
    phase: int,
    bars: Sequence[float] = DEFAULT_BARS,
    task: TaskSettings | None = None,
    settings: LearningSettings | None = None,
    evaluate: TrueOptimum | None = None,
    callback: Callable[[EpisodeRecord], Any] | None = None,
    seed: int = 0,
    n_steps: int | None = None,
    interface: BrachiationInterface | None = None,
) -> PhaseLearning:
    """Algorithm 2 on one phase of the brachiator (env: the true plant; ``n_steps``: knots).

    ``interface``: how the loop meets the env (default :class:`BrachiationInterface` with the
    recipe's command history), e.g. one that sets reset options of its own.
    """
    t0 = time.perf_counter()
    task = task or TaskSettings()
    s = settings or LearningSettings()
    loop = phase_loop(s, phase, bars, seed)
    comp = make_composite(phase, bars, task, s)
    # LWPR's norm_out: the std of the pre-training targets, set once before training
    learner = ResidualLearner(
        comp, task.integrator, replay=s.replay, seed=seed, norm_out_from_data=True
    )
    bp = BrachiationPlanner(phase, bars, task, s, n_steps=n_steps)
    if interface is None:
        interface = BrachiationInterface(env, phase, s.command_history)
    evaluator = None if evaluate is None else (lambda: true_optimum_nmse(comp, evaluate))
    nominal = bp.nominal_plan() if s.warm_from_nominal else None
    warm = None if nominal is None else nominal.warm
    res = run_ilqgld(
        env, bp, learner, interface, loop, pretrain_passes=s.pretrain_passes,
        episode_passes=s.episode_passes, evaluator=evaluator, callback=callback, warm=warm,
        reference=nominal,
    )  # fmt: skip
    return PhaseLearning(phase, comp, res, time.perf_counter() - t0, learner, nominal)


def learn_drifting(
    env: Any,
    phase: int,
    bars: Sequence[float] = DEFAULT_BARS,
    settings: LearningSettings | None = None,
    seed: int = 0,
    episodes: int = 20,
) -> PhaseLearning:
    """Algorithm 2 on a plant that drifts between episodes, for ``episodes`` iLQG-LD episodes.

    Pre-training and the first iLQG-LD episode run on drift episode 0's plant, iLQG-LD
    episode k (1, 2, ...) on drift episode k − 1's (``reset(options={"episode": k - 1})``;
    the index advances after each iLQG-LD episode). The loop goes on whatever the errors
    (goal 0, patience and minimum ``episodes``; no fallback episode: the last plan is what
    follows the plant), so LWPR's forgetting follows the plant; the recipe is otherwise
    ``settings``.
    """
    s = settings or LearningSettings()
    loop = dataclasses.replace(
        s.loop, max_episodes=episodes, goal=0.0, patience=episodes, fallback=False
    )
    kinds = tuple((k, episodes) for k in ("brachiation", "swing-up"))
    s = dataclasses.replace(s, loop=loop, min_episodes_by_kind=kinds)
    counter = {"episode": 0}

    class DriftInterface(BrachiationInterface):
        def reset_options(self) -> dict[str, Any]:
            return {**super().reset_options(), "episode": counter["episode"]}

    def callback(rec: EpisodeRecord) -> None:
        if rec.kind == "ilqg-ld":
            counter["episode"] += 1

    iface = DriftInterface(env, phase, s.command_history)
    return learn_phase(
        env, phase, bars, settings=s, seed=seed + phase, callback=callback, interface=iface
    )


class ILQGLDAgent:
    """iLQG-LD as an SB3-shaped agent: ``learn`` / ``predict`` / ``save`` / ``load``.

    The agent learns each of its ``phases`` on its own (Algorithm 2) on the env it was given;
    :meth:`predict` then runs the best feedback law of the phase the observation belongs to,
    with the time index of the law in ``state``.

    With ``movement`` settings the agent learns the whole multi-phase movement (``phases``
    must be every phase of the task): each phase on its own at the movement's horizons, then
    the movement planned on the learned models and iLQG-LD continued on it
    (:func:`agents.brachiation.movement.learn_movement`); :meth:`predict` then runs the best
    movement law, phase by phase.

    Args:
        env: The true plant (a Gymnasium env of :mod:`brachiation_env`).
        phases: Task phases to learn (0 = swing-up, 1 = first brachiation, ...).
        settings: Recipe knobs.
        task: Horizons and weights.
        seed: Seed of noise and artificial targets.
        movement: Learn the multi-phase movement (``None``: the phases each on their own).
    """

    def __init__(
        self,
        env: Any,
        phases: Sequence[int] = (1,),
        settings: LearningSettings | None = None,
        task: TaskSettings | None = None,
        seed: int = 0,
        movement: MovementSettings | None = None,
    ) -> None:
        self.env = env
        self.phases = tuple(int(p) for p in phases)
        self.movement = movement
        self.settings = settings or LearningSettings()
        self.task = task or TaskSettings()
        self.seed = int(seed)
        self.bars = (
            tuple(getattr(env.unwrapped, "bars", DEFAULT_BARS)) if env is not None else DEFAULT_BARS
        )
        self.models: dict[int, LWPR | ResidualStack] = {}
        self.laws: dict[int, FeedbackPlan] = {}
        self.results: dict[int, PhaseLearning] = {}
        self.movement_result: MovementLearning | None = None
        self.num_timesteps = 0
        n_task = len(task_phases(self.bars))
        if movement is not None and self.phases != tuple(range(n_task)):
            raise ValueError(
                f"movement learning needs every phase {tuple(range(n_task))}, got {self.phases}"
            )

    def horizon(self, phase: int) -> int:
        """Knots of ``phase`` as learned: the movement's, or the phase's own."""
        spec = task_phases(self.bars)[phase]
        return self.task.steps(spec, single=self.movement is None)

    def learn(
        self,
        total_timesteps: int | None = None,
        callback: Callable[[EpisodeRecord], Any] | None = None,
        progress_bar: bool = False,
        evaluate: dict[int, TrueOptimum] | None = None,
        movement_callback: Callable[[MovementEpisode], Any] | None = None,
    ) -> ILQGLDAgent:
        """Run Algorithm 2 on every phase (then on the movement, with ``movement`` settings).

        ``total_timesteps`` is ignored: the loop stops on its own criteria; the env steps used
        are in :attr:`num_timesteps`. ``evaluate``: per phase, the true optimum the nMSE is
        recorded on (at :meth:`horizon`'s knots).
        """
        for j in self.phases:
            pl = learn_phase(
                self.env, j, self.bars, self.task, self.settings,
                evaluate=None if evaluate is None else evaluate.get(j), callback=callback,
                seed=self.seed + j, n_steps=self.horizon(j),
            )  # fmt: skip
            self.results[j] = pl
            self.models[j] = pl.composite.residual
            if pl.result.best is not None:
                self.laws[j] = pl.result.best.law
            self.num_timesteps += pl.result.env_steps
        if self.movement is not None:
            self._learn_movement(evaluate, movement_callback)
        return self

    def _learn_movement(
        self,
        evaluate: dict[int, TrueOptimum] | None,
        callback: Callable[[MovementEpisode], Any] | None,
    ) -> None:
        pls = [self.results[j] for j in self.phases]
        missing = [p.phase for p in pls if p.result.best is None or p.learner is None]
        if missing:
            raise RuntimeError(f"no learned plan for phases {missing}; cannot plan the movement")
        evaluators = None
        if evaluate is not None and all(j in evaluate for j in self.phases):
            evaluators = [
                (lambda c=p.composite, o=evaluate[p.phase]: true_optimum_nmse(c, o)) for p in pls
            ]
        ml = learn_movement(
            self.env, [p.learner for p in pls], [p.result.best.law.u[0] for p in pls],  # type: ignore[union-attr]
            [p.result.best.cost for p in pls], self.bars, self.task, self.movement,  # type: ignore[union-attr]
            evaluators, callback, seed=self.seed,
        )  # fmt: skip
        self.movement_result = ml
        law = FeedbackPlan.from_result(ml.best.result)
        for j in self.phases:
            self.laws[j] = FeedbackPlan(
                [law.x[j]], [law.u[j]], [law.L[j]], law.dt[j : j + 1], law.u_min, law.u_max
            )
        self.num_timesteps += ml.env_steps

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """The action of the learned feedback law; ``state = (phase, k, past)`` is its clock.

        The phase is read from the observation's ``phase_fraction``; ``k`` restarts at 0 on
        ``episode_start`` or a phase change; the grasp is commanded at the law's last knot.
        ``past``: the commands given before (a law whose state keeps the last commands; at an
        episode's start, the command that holds the observed servo positions; across a grasp,
        mapped into the new subsystem's coordinates as the executor and the env do).
        """
        obs = np.asarray(observation, dtype=float)
        n_ph = len(self.bars)
        phase = int(round(float(obs[10]) * max(1, n_ph - 1)))
        new_episode = state is None or bool(np.any(episode_start))
        restart = new_episode or state[0] != phase
        k = 0 if restart else int(state[1])
        law = self.laws.get(phase)
        if law is None:
            raise ValueError(
                f"no learned law for phase {phase}; learned phases: {sorted(self.laws)}"
            )
        base = self.env.unwrapped
        n_hist = (law.n_x - 8) // 2  # a law on the state with the last commands (oldest first)
        if new_episode or len(state) < 3 or np.size(state[2]) != 2 * n_hist:
            box = base.params.box
            past = np.tile(hold_command(obs[:8], box.low, box.high), (n_hist, 1))
        else:
            past = np.asarray(state[2], dtype=float).reshape(n_hist, 2)
            if restart:  # a grasp: the kept commands in the new subsystem's coordinates
                past = past @ COMMAND_AT_GRASP.T
        x = np.concatenate([obs[:8], past.ravel()])
        u = law.command(0, k * float(law.dt[0]), x)
        action = base.command_to_action(u, k + 1 >= law.u[0].shape[0])
        if n_hist:
            past = np.vstack([past[1:], base.action_to_command(action)[None]])
        return action, (phase, k + 1, past)

    def save(self, path: str | Path) -> None:
        """A directory: ``lwpr_phase{j}.npz`` (LWPR format), ``law_phase{j}.npz``, ``agent.json``."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        for j, m in self.models.items():
            m.save(path / f"lwpr_phase{j}.npz")
        for j, law in self.laws.items():
            np.savez(
                path / f"law_phase{j}.npz", x=law.x[0], u=law.u[0], L=law.L[0],
                dt=np.asarray(law.dt), u_min=law.u_min, u_max=law.u_max,
            )  # fmt: skip
        meta = {
            "phases": list(self.phases),
            "bars": list(self.bars),
            "seed": self.seed,
            "num_timesteps": self.num_timesteps,
            "movement": self.movement is not None,
            "settings": _jsonable(dataclasses.asdict(self.settings)),
        }
        (path / "agent.json").write_text(json.dumps(meta, indent=2))

    @classmethod
    def load(cls, path: str | Path, env: Any = None) -> ILQGLDAgent:
        """Read a directory written by :meth:`save`, checking every file before use.

        ``agent.json`` (phases: distinct task phases of the bars; bars: increasing positive
        intervals; seed and counts: non-negative ints; settings: what the dataclasses accept),
        the LWPR models (:meth:`LWPR.load`'s checks) and the laws (real, finite, shapes
        consistent with each other, the state of the phase's model, the box of the env).

        Raises:
            ArtifactError: (a ``ValueError``) naming the file, the entry and what was expected.
        """
        from agents.artifacts import ArtifactError, NpzReader, decode_dataclass, read_json_file

        path = Path(path)
        if not path.is_dir():
            raise ArtifactError(f"agent folder {str(path)!r} does not exist or is not a folder")
        meta_file = path / "agent.json"
        meta = read_json_file(meta_file, "agent file")
        where = f"agent file {str(meta_file)!r}"
        bars = _checked_bars(meta.get("bars"), where)
        n_task = len(task_phases(bars))
        phases = meta.get("phases")
        if (
            not isinstance(phases, list) or not phases
            or not all(isinstance(j, int) and not isinstance(j, bool) for j in phases)
            or not all(0 <= j < n_task for j in phases) or len(set(phases)) != len(phases)
        ):  # fmt: skip
            raise ArtifactError(
                f"{where}: 'phases' must be distinct ints in [0, {n_task - 1}], got {phases!r}"
            )
        for key in ("seed", "num_timesteps"):
            v = meta.get(key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ArtifactError(f"{where}: {key!r} must be an int >= 0, got {v!r}")
        if not isinstance(meta.get("movement", False), bool):
            raise ArtifactError(
                f"{where}: 'movement' must be true or false, got {meta['movement']!r}"
            )
        # every field by its type, then LearningSettings' own checks; the solver settings are
        # the defaults (not round-tripped)
        settings = decode_dataclass(
            LearningSettings, meta.get("settings"), f"{where}, 'settings'", skip=("ilqr",)
        )
        if env is not None and tuple(getattr(env.unwrapped, "bars", bars)) != bars:
            raise ArtifactError(
                f"{where}: the agent was learned for the bars {list(bars)}; the env given has "
                f"{list(env.unwrapped.bars)}"
            )
        agent = cls(
            env, phases, settings, seed=meta["seed"],
            movement=MovementSettings() if meta.get("movement") else None,
        )  # fmt: skip
        agent.bars = bars
        agent.num_timesteps = int(meta["num_timesteps"])
        box = nominal_params().box
        for j in agent.phases:
            f = path / f"lwpr_phase{j}.npz"
            if f.exists():
                parts = [LWPR.load(f)]
                while (g := f.with_name(f"{f.stem}.part{len(parts)}{f.suffix}")).exists():
                    parts.append(LWPR.load(g))
                try:
                    agent.models[j] = (
                        parts[0] if len(parts) == 1 else make_composite(
                            j, agent.bars, agent.task, agent.settings, lwpr=parts
                        ).residual
                    )  # fmt: skip
                except ValueError as e:
                    raise ArtifactError(
                        f"LWPR models {str(f)!r} do not fit phase {j}: {e}"
                    ) from None
            f = path / f"law_phase{j}.npz"
            if f.exists():
                with NpzReader(f, "feedback law") as d:
                    u = d.array("u", "f")
                    if u.ndim != 2 or u.shape[0] < 1 or u.shape[1] != 2:
                        raise ArtifactError(f"feedback law {str(f)!r}: 'u' must be (N >= 1, 2)")
                    n = u.shape[0]
                    x = d.array("x", "f")
                    if x.ndim != 2 or x.shape[0] != n + 1 or x.shape[1] < 8 or x.shape[1] % 2:
                        raise ArtifactError(
                            f"feedback law {str(f)!r}: 'x' must be ({n + 1}, 8 + 2h), got {x.shape}"
                        )
                    L = d.array("L", "f", (n, 2, x.shape[1]))
                    dt = d.array("dt", "f", (1,))
                    lo, hi = d.array("u_min", "f", (2,)), d.array("u_max", "f", (2,))
                if (
                    not (dt[0] > 0 and np.all(lo <= hi))
                    or np.any(lo < box.low - 1e-9)
                    or np.any(hi > box.high + 1e-9)
                ):
                    raise ArtifactError(
                        f"feedback law {str(f)!r}: dt must be > 0 and u_min <= u_max inside the "
                        f"command box {box.low.tolist()}..{box.high.tolist()}"
                    )
                agent.laws[j] = FeedbackPlan([x], [u], [L], dt, lo, hi)
        return agent


def _checked_bars(bars: Any, where: str) -> tuple[float, ...]:
    """``bars`` of an agent file: a non-empty list of finite positive floats."""
    from agents.artifacts import ArtifactError

    ok = isinstance(bars, list) and 0 < len(bars) <= 64 and all(
        isinstance(b, (int, float)) and not isinstance(b, bool) and math.isfinite(b) and b > 0
        for b in bars
    )  # fmt: skip
    if not ok:
        raise ArtifactError(f"{where}: 'bars' must be finite positive numbers, got {bars!r}")
    return tuple(float(b) for b in bars)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj
