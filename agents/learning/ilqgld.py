"""iLQG-LD: learn the plant's residual dynamics through the env API and re-plan (Algorithm 2).

The generic loop of the paper's Algorithm 2 (§2.2, §4.1; SPEC §10). It knows no robot: the
caller supplies

* the **plant**, a Gymnasium env, touched only through ``reset`` and ``step``;
* a :class:`Planner`: plans a single-phase feedback law on a given model for the real target
  or an artificial one sampled around it;
* a :class:`PlantInterface`: how a command becomes an action, an observation a state, and an
  episode's outcome a task error (e.g. the gripper-to-bar distance);
* a :class:`Learner`: stores observed transitions, trains the residual and hands out the
  composite model (:class:`ResidualLearner` is the LWPR one).

Algorithm 2:

1. **Pre-training** (``n_pretrain`` episodes of plans): plan on the nominal model for an
   artificial target, run the feedback law on the plant closed loop, once clean and
   ``n_noisy`` times with i.i.d. Gaussian command noise; train on all the data.
2. **iLQG-LD**: plan on the composite model for the real target (warm-started from the last
   plan), run it on the plant, add the data, re-train, re-plan — until the task error is
   within ``eps_T`` **and** the model error below ``eps_M``, and then on while it still improves
   (``patience``) or until ``goal`` / ``max_episodes``.

**Trust region** (``trust_weight`` > 0; not in the paper): each re-plan after the first is
anchored to the rollout the learned model has seen best — the executed states of the episode
with the smallest error so far — by a proximal cost ``ρ Σ_k ‖S (x_k − x^e_k)‖² Δt`` that the
planner adds to its cost (:class:`TrustRegion`; ``S``: the planner's state scales). A re-plan on
the composite model is only trustworthy near the data it was trained on; without the anchor,
one re-plan can move a long movement into states the model never saw, where its prediction is
arbitrary (the swing-up's errors jumped from tens to hundreds of mm). ``ρ`` adapts as a trust
region's radius does: after an episode that improved on the best, the anchor moves to it and
``ρ`` shrinks by ``trust_shrink`` (the model was trustworthy that far: allow larger steps);
after one that did not, the anchor stays at the best episode, the re-plan restarts from the
best plan and ``ρ`` grows by ``trust_grow`` (a smaller step), within ``trust_bounds``.

**Fallback** (``fallback``; not in the paper): a loop that ends without an episode within
``goal`` runs the ``reference`` law it started from (the nominal plan) once more and keeps it
if it did better. Learning can make things worse where the data cannot teach the model what
it needs, e.g. under sensor noise, whose one-step differences are larger than the residual to
be learned (docs/robustness.md); the loop then hands back the law it began with, not a worse
one. A loop that met ``goal`` runs nothing more.

The model error is measured from plant data only: the nMSE of the composite model's one-step
prediction on the transitions of the episode just run, *before* training on them (how well the
model predicted the trajectory its plan produced). An ``evaluator`` (e.g. the nMSE on the true
optimal trajectory, which needs the true model) is only recorded, never used to decide.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from agents.control.feedback import FeedbackPlan
from agents.control.types import Array, RunningCostDerivatives

from .composite import StepResidualDynamics, nmse

__all__ = [
    "ILQGLDSettings",
    "PlannedLaw",
    "Planner",
    "PlantInterface",
    "Learner",
    "ResidualLearner",
    "EpisodeData",
    "EpisodeRecord",
    "ILQGLDResult",
    "run_episode",
    "run_ilqgld",
    "StoppingRule",
    "TrustRegion",
    "ProximalRunningCost",
]

KINDS = ("pre-training", "ilqg-ld", "fallback", "multi-phase")


@dataclass(frozen=True)
class ILQGLDSettings:
    """Knobs of Algorithm 2 (defaults: SPEC §10's guesses unless stated).

    Attributes:
        n_pretrain: Artificial targets ``p`` planned on the nominal model (SPEC: 5).
        n_noisy: Noise-contaminated closed-loop runs of each pre-training plan (paper: 10).
        include_clean: Also run each pre-training plan once without noise.
        pretrain_warm: Plan the artificial targets warm-started from ``run_ilqgld``'s
            ``warm`` (the real-target nominal plan), so the pre-training data lies around the
            optimum the loop starts from; ``False``: the planner's cold guesses, whose plans
            may fall into other local optima (other pumping patterns, other swings).
        command_noise: Std of the i.i.d. Gaussian command noise per command entry (the robot's
            recipe sets it; ``None``: no noise).
        eps_T: Task-error threshold ε_T (paper: 0.04 m).
        eps_M: Model-error threshold ε_M (nMSE of the one-step prediction on the new episode).
        max_episodes: Cap on iLQG-LD episodes.
        patience: Once ε_T and ε_M have held, stop after this many further episodes without a
            new best error.
        goal: Stop as soon as the error is ≤ ``goal`` and ε_M holds (0: never early).
        min_episodes: iLQG-LD episodes run before either stop may end the loop ("then keep
            going while it still improves": the model goes on improving along the optimum
            after the task error is met; the best episode's law is kept whatever follows).
        explore_noise: Command noise of the iLQG-LD episodes (``None``: run the law as planned).
        n_explore: After each iLQG-LD episode, also run its law this many times with
            ``command_noise`` and learn from those runs too (data around the current plan,
            as the pre-training gathers it around the nominal plans); their error is recorded
            but does not count as the episode's error.
        warm_from_best: Warm-start each re-plan from the plan of the best episode so far
            (``False``: from the last plan, which lets the planner wander off into regions
            the model has not seen after a bad episode).
        trust_weight: Initial weight ρ of the trust region's proximal cost (module docstring;
            0: off, plans as the paper).
        trust_shrink: Factor on ρ after an episode with a new best error (< 1 to widen the
            region).
        trust_grow: Factor on ρ after an episode without a new best (> 1 to narrow it).
        trust_bounds: ``(ρ_min, ρ_max)`` clamp of the adapted weight.
        fallback: When the loop ends without an episode within ``goal``, run the law it
            started from (``run_ilqgld``'s ``reference``, e.g. the nominal model's plan for
            the real target) once on the plant and keep it as the best law if its error is
            smaller, so the loop never hands back a law worse than the one it began with
            (not in the paper; :func:`run_ilqgld`).
        seed: Seed of the noise and target sampling.
    """

    n_pretrain: int = 5
    n_noisy: int = 10
    include_clean: bool = True
    pretrain_warm: bool = False
    command_noise: tuple[float, ...] | None = None
    eps_T: float = 0.04
    eps_M: float = 1e-3
    max_episodes: int = 20
    patience: int = 2
    goal: float = 0.0
    min_episodes: int = 0
    explore_noise: tuple[float, ...] | None = None
    n_explore: int = 0
    warm_from_best: bool = False
    trust_weight: float = 0.0
    trust_shrink: float = 0.5
    trust_grow: float = 4.0
    trust_bounds: tuple[float, float] = (1e-3, 1e3)
    fallback: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        for name in (
            "n_pretrain", "n_noisy", "max_episodes", "patience", "n_explore", "min_episodes"
        ):  # fmt: skip
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{name} must be an int >= 0, got {v!r}")
        for name in ("eps_T", "eps_M", "goal", "trust_weight"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        for name in ("trust_shrink", "trust_grow"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        lo_hi = tuple(self.trust_bounds)
        if len(lo_hi) != 2 or not all(
            isinstance(b, (int, float)) and math.isfinite(b) and b > 0 for b in lo_hi
        ) or lo_hi[0] > lo_hi[1]:  # fmt: skip
            raise ValueError(
                f"trust_bounds must be (ρ_min, ρ_max) with 0 < ρ_min <= ρ_max finite, "
                f"got {self.trust_bounds!r}"
            )
        object.__setattr__(self, "trust_bounds", (float(lo_hi[0]), float(lo_hi[1])))
        if self.trust_weight != 0 and not lo_hi[0] <= self.trust_weight <= lo_hi[1]:
            # ρ adapts within the bounds, so it must start there (or be 0: off)
            raise ValueError(
                f"trust_weight must be 0 (off) or within trust_bounds {self.trust_bounds}, "
                f"got {self.trust_weight!r}"
            )
        for name in ("command_noise", "explore_noise"):
            v = getattr(self, name)
            if v is not None:
                a = np.asarray(v, dtype=float)
                if a.ndim != 1 or not np.all(np.isfinite(a) & (a >= 0)):
                    raise ValueError(f"{name} must be None or finite stds >= 0, got {v!r}")
                object.__setattr__(self, name, tuple(float(s) for s in a))


@dataclass
class PlannedLaw:
    """A single-phase feedback law from a :class:`Planner`.

    Attributes:
        law: The law ``u_k = clip(ū_k + L_k (x − x̄_k))`` (one phase).
        cost: Planned J on the planning model.
        cost_terms: Its named terms.
        predicted_error: Task error the planning model predicts (e.g. planned distance) [m].
        warm: Opaque warm start for the next :meth:`Planner.plan`.
        info: Anything else worth recording (e.g. switching times).
    """

    law: FeedbackPlan
    cost: float
    cost_terms: dict[str, float]
    predicted_error: float
    warm: Any = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        """Knots of the law."""
        return int(self.law.u[0].shape[0])

    @property
    def dt(self) -> float:
        """Step of the law [s]."""
        return float(self.law.dt[0])


@dataclass(frozen=True)
class TrustRegion:
    """The anchor of a re-plan: add ``weight · Σ_k ‖S (x_k − x[k])‖² Δt`` to the plan's cost.

    Attributes:
        x: Executed states of the anchor episode ``(M + 1, n_x)`` (``M`` ≤ the law's knots:
            an episode that ended early is shorter; the planner decides how to treat the rest).
        u: Its applied commands ``(M, n_u)``.
        weight: ρ ≥ 0 (the state scales ``S`` are the planner's).
    """

    x: Array
    u: Array
    weight: float


class ProximalRunningCost:
    """A phase's running cost plus a trust region's proximal term (``"trust"``).

    ``h(x_k, u_k) + ρ w_k ‖(x_k − r_k)/S‖²`` at knot ``k`` (the solver multiplies by Δt, eq. 16),
    with ``r_k`` the anchor's executed state and ``w_k`` = 1 where the anchor has one (0 past
    the end of an episode that stopped early). The term is time-varying while a running cost
    is called on a batch of states, so it reads the knot from the batch's layout, as
    :mod:`agents.control.ilqr` calls it: one phase's ``N`` knots in order (derivatives and
    cost terms), or ``N · n_a`` rows for ``n_a`` line-search rollouts stacked knot-major
    (row ``k · n_a + a``; the solver's side of this contract is pinned by
    ``tests/test_ilqgld.py::test_solver_batches_running_costs_knot_major``); any other batch
    size is a ``ValueError``.

    Args:
        base: The phase's running cost.
        reference: Anchor states ``(M, n_x)``, ``M`` ≤ ``n_steps``.
        weight: ρ ≥ 0.
        scales: ``S`` ``(n_x,)`` > 0.
        n_steps: The phase's knots ``N``.
    """

    def __init__(
        self, base: Any, reference: Array, weight: float, scales: Sequence[float],
        n_steps: int,
    ) -> None:  # fmt: skip
        ref = np.asarray(reference, dtype=float)
        sc = np.asarray(scales, dtype=float)
        if ref.ndim != 2 or ref.shape[1] != sc.shape[0] or ref.shape[0] > n_steps:
            raise ValueError(
                f"reference must be (M <= {n_steps}, {sc.shape[0]}), got shape {ref.shape}"
            )
        if not (np.all(np.isfinite(sc)) and np.all(sc > 0)):
            raise ValueError(f"scales must be finite and > 0, got {scales!r}")
        if not (math.isfinite(weight) and weight >= 0):
            raise ValueError(f"weight must be a finite number >= 0, got {weight!r}")
        self.base = base
        self.n_steps = int(n_steps)
        self.weight = float(weight)
        self.ref = np.zeros((self.n_steps, sc.shape[0]))
        self.ref[: ref.shape[0]] = ref
        # ρ w_k per knot: ρ where the anchor has a state, 0 past the end of a short episode
        self.knot_weight = np.zeros(self.n_steps)
        self.knot_weight[: ref.shape[0]] = self.weight
        self.w2 = 1.0 / sc**2  # diag(S⁻²)

    def _deviation(self, x: Array) -> tuple[Array, Array]:
        """``x − r`` row by row and the weight ``ρ w_k`` of each row (knot-major batch)."""
        x = np.asarray(x, dtype=float)
        rows = x.shape[0]
        if rows % self.n_steps:
            raise ValueError(
                f"ProximalRunningCost expects a batch of N·n_a = {self.n_steps}·n_a states "
                f"(knot-major), got {rows}"
            )
        na = rows // self.n_steps
        d = (x.reshape(self.n_steps, na, -1) - self.ref[:, None, :]).reshape(rows, -1)
        w = np.broadcast_to(self.knot_weight[:, None], (self.n_steps, na)).reshape(rows)
        return d, w

    def _trust(self, x: Array) -> Array:
        d, w = self._deviation(x)
        return w * np.einsum("ni,i,ni->n", d, self.w2, d)

    def h_terms(self, x: Array, u: Array) -> dict[str, Array]:
        """The base terms and ``"trust"``, each ``(N,)``."""
        out = dict(self.base.h_terms(x, u))
        out["trust"] = self._trust(x)
        return out

    def h(self, x: Array, u: Array) -> Array:
        """Cost density."""
        return np.asarray(self.base.h(x, u), dtype=float) + self._trust(x)

    def h_derivatives(self, x: Array, u: Array) -> RunningCostDerivatives:
        """The base derivatives plus the proximal term's (exact: it is quadratic)."""
        d = self.base.h_derivatives(x, u)
        dev, w = self._deviation(x)
        h_x = np.array(d.h_x, dtype=float) + 2.0 * w[:, None] * dev * self.w2
        h_xx = np.array(d.h_xx, dtype=float)
        idx = np.arange(h_xx.shape[1])
        h_xx[:, idx, idx] += 2.0 * w[:, None] * self.w2
        return RunningCostDerivatives(h_x, d.h_u, h_xx, d.h_ux, d.h_uu)


class Planner(Protocol):
    """Plans on a model (``None``: the nominal model) for a target (``None``: the real one)."""

    def plan(
        self, model: Any | None, target: Any | None, warm: Any | None,
        trust: TrustRegion | None = None,
    ) -> PlannedLaw:  # fmt: skip
        """A feedback law; ``warm`` is a previous :attr:`PlannedLaw.warm` (or ``None``).

        ``trust``: the proximal anchor (only passed when the loop's trust region is on; the
        reported :attr:`PlannedLaw.cost` must exclude the proximal term).
        """
        ...

    def sample_target(self, rng: np.random.Generator) -> Any:
        """An artificial target around the real one (Algorithm 2, pre-training)."""
        ...


class PlantInterface(Protocol):
    """How the loop talks to the env (only through ``reset``/``step``)."""

    def reset_options(self) -> dict[str, Any]:
        """``options`` of ``env.reset``."""
        ...

    def state(self, obs: Array, info: dict[str, Any]) -> Array:
        """The model's state ``(n_x,)`` from an observation (and its info)."""
        ...

    def action(self, u: Array, last: bool) -> Array:
        """The env action for command ``u``; ``last`` marks the law's final step."""
        ...

    def error(self, obs: Array, info: dict[str, Any]) -> float:
        """Task error after the final step (e.g. the gripper-to-bar distance [m])."""
        ...


class Learner(Protocol):
    """The learned model of the loop."""

    def model(self) -> Any:
        """The composite model to plan on."""
        ...

    def add(self, x: Array, u: Array, x_next: Array, dt: float, passes: int) -> None:
        """Store transitions and train on them ``passes`` times."""
        ...

    def prediction_nmse(self, x: Array, u: Array, x_next: Array, dt: float) -> float:
        """nMSE of the current model's one-step prediction of the learned rows."""
        ...

    def n_rfs(self) -> list[int]:
        """Receptive fields per output."""
        ...

    # Optional: ``one_step(x, u, x_next, dt) -> (targets, predictions)``, both (N, rows): the
    # current model's one-step prediction of the learned rows and what it should have been;
    # when present, recorded per iLQG-LD episode (:attr:`EpisodeRecord.one_step`), and the
    # episode's one-step nMSE is that of these (``prediction_nmse``'s number, predicted once).


class ResidualLearner:
    """LWPR residual of the discrete step (:class:`StepResidualDynamics`) as a :class:`Learner`.

    Trained on the targets ``(x_{k+1} − F̃(x_k, u_k))[rows]/Δt`` of observed transitions.

    Args:
        composite: The composite model (holds the nominal model and the LWPR residual).
        integrator: The planner's integrator (the targets must match it).
        replay: After each episode also re-train on this many old transitions, drawn at
            random (0: only the new data).
        seed: Seed of the shuffling.
        norm_out_from_data: Set the residual's ``norm_out`` to the std of the stored targets
            (floored at 1e-6) when it is first trained on more than one transition: at the
            first :meth:`train_all` (after pre-training), or at the first :meth:`add` that
            trains (a run without pre-training).
    """

    def __init__(
        self, composite: StepResidualDynamics, integrator: str = "rk4", replay: int = 0,
        seed: int = 0, norm_out_from_data: bool = False,
    ) -> None:  # fmt: skip
        self.composite = composite
        self.integrator = integrator
        self.replay = int(replay)
        self._set_norm_out = bool(norm_out_from_data)
        self._rng = np.random.default_rng(seed)
        self._Z: list[Array] = []
        self._Y: list[Array] = []

    @property
    def lwpr(self) -> Any:
        """The residual model."""
        return self.composite.residual

    def model(self) -> StepResidualDynamics:
        """The composite model."""
        return self.composite

    def data(self) -> tuple[Array, Array]:
        """All stored inputs and targets ``(N, n_in)``, ``(N, r)``."""
        if not self._Z:
            return np.zeros((0, len(self.composite.inputs))), np.zeros(
                (0, len(self.composite.rows))
            )
        return np.concatenate(self._Z), np.concatenate(self._Y)

    def add(self, x: Array, u: Array, x_next: Array, dt: float, passes: int = 1) -> None:
        """Store the transitions and train ``passes`` shuffled passes over them (+ replay)."""
        z = self.composite.z(x, u)
        y = self.composite.targets(x, u, x_next, dt, self.integrator)
        ok = np.all(np.isfinite(z), axis=1) & np.all(np.isfinite(y), axis=1)
        z, y = z[ok], y[ok]
        old_z, old_y = self.data()
        self._Z.append(z)
        self._Y.append(y)
        if self._set_norm_out and int(passes) > 0 and old_y.shape[0] + y.shape[0] > 1:
            # no pre-training set it (train_all): the std of the first data trained on
            self.lwpr.norm_out = np.maximum(np.concatenate([old_y, y]).std(axis=0), 1e-6)
            self._set_norm_out = False
        for _ in range(int(passes)):
            zs, ys = z, y
            if self.replay and old_z.shape[0]:
                idx = self._rng.choice(old_z.shape[0], min(self.replay, old_z.shape[0]), False)
                zs, ys = np.concatenate([z, old_z[idx]]), np.concatenate([y, old_y[idx]])
            order = self._rng.permutation(zs.shape[0])
            self.lwpr.update(zs[order], ys[order])

    def train_all(self, passes: int) -> None:
        """``passes`` shuffled passes over every stored transition."""
        z, y = self.data()
        if self._set_norm_out and y.shape[0] > 1:
            self.lwpr.norm_out = np.maximum(y.std(axis=0), 1e-6)
            self._set_norm_out = False
        for _ in range(int(passes)):
            order = self._rng.permutation(z.shape[0])
            self.lwpr.update(z[order], y[order])

    def prediction_nmse(self, x: Array, u: Array, x_next: Array, dt: float) -> float:
        """nMSE of the residual's prediction of the step targets (learned rows)."""
        return nmse(*self.one_step(x, u, x_next, dt))

    def one_step(self, x: Array, u: Array, x_next: Array, dt: float) -> tuple[Array, Array]:
        """``(targets, predictions)`` of the learned rows, ``(N, rows)`` each."""
        y = self.composite.targets(x, u, x_next, dt, self.integrator)
        return y, self.lwpr.predict(self.composite.z(x, u), self.composite.cutoff)

    def n_rfs(self) -> list[int]:
        """Receptive fields per output."""
        return [int(k) for k in self.lwpr.num_rfs]


def _one_step(
    learner: Learner, x: Array, u: Array, x_next: Array, dt: float
) -> tuple[tuple[Array, Array] | None, float]:
    """``(one_step or None, one-step nMSE)`` of an episode's transitions (``inf`` if none)."""
    if not x.shape[0]:
        return None, math.inf
    hook = getattr(learner, "one_step", None)  # optional (Learner)
    if hook is None:
        return None, learner.prediction_nmse(x, u, x_next, dt)
    pair = hook(x, u, x_next, dt)
    return pair, nmse(*pair)


@dataclass
class EpisodeData:
    """One closed-loop run on the plant.

    Attributes:
        x: States ``(N + 1, n_x)`` (the last one before any grasp transition).
        u: Applied commands ``(N, n_u)`` (after noise and clipping).
        error: Task error at the end [m].
        env_steps: ``env.step`` calls.
        reward: Sum of the rewards (−J on the env).
    """

    x: Array
    u: Array
    error: float
    env_steps: int
    reward: float


@dataclass
class EpisodeRecord:
    """What the loop records per true-plant episode (one per ``reset``)."""

    index: int
    kind: str  # "pre-training" | "ilqg-ld" | "multi-phase"
    env_steps: int
    final_distance_m: float
    planned_distance_m: float
    J: float
    J_terms: dict[str, float]
    J_env: float
    noisy: bool
    model_nmse: float  # one-step prediction nMSE on this episode, before training on it
    eval_nmse: float  # evaluator's nMSE after training (nan without an evaluator)
    receptive_fields: list[int]
    wall_time_s: float
    target: Any = None
    info: dict[str, Any] = field(default_factory=dict)
    trajectory: Array | None = None  # executed states (iLQG-LD episodes only; Fig. 5)
    # the law's planned states x̄ of its (first) phase, beside ``trajectory``
    plan_trajectory: Array | None = None
    # (targets, predictions) of the learned rows along this episode's transitions, by the
    # model that planned it (before training on them; iLQG-LD episodes, if the learner has
    # ``one_step``): where the model was wrong, e.g. before the run left its plan
    one_step: tuple[Array, Array] | None = None


@dataclass
class ILQGLDResult:
    """Outcome of :func:`run_ilqgld`.

    Attributes:
        episodes: Every true-plant episode in order.
        best: The law whose iLQG-LD episode had the smallest error (``None`` if none ran), or
            the ``reference`` law if its fallback episode did better (``fell_back``).
        best_error: Its error [m].
        best_data: Its executed rollout.
        last: The last planned law.
        converged: ε_T and ε_M were met at some episode.
        n_ilqgld: iLQG-LD episodes run.
        reason: Why the loop stopped.
        fell_back: The ``reference`` law's fallback episode beat every iLQG-LD episode, so
            ``best`` is that law.
    """

    episodes: list[EpisodeRecord]
    best: PlannedLaw | None
    best_error: float
    best_data: EpisodeData | None
    last: PlannedLaw | None
    converged: bool
    n_ilqgld: int
    reason: str
    fell_back: bool = False

    @property
    def env_steps(self) -> int:
        """All ``env.step`` calls of the run."""
        return int(sum(e.env_steps for e in self.episodes))


@dataclass
class StoppingRule:
    """Algorithm 2's stop: the task holds, then on while it still improves.

    Feed each episode's error and whether its criteria held (``ok``: task error ≤ ε_T and
    model error < ε_M); :meth:`update` says whether the episode is the best so far and, if the
    loop should stop, why: ``"goal"`` (``ok`` and error ≤ ``goal``) or ``"no further
    improvement"`` (``patience`` episodes without a new best since the criteria first held);
    neither before ``min_episodes`` episodes.
    """

    goal: float
    patience: int
    min_episodes: int = 0
    best_error: float = math.inf
    converged: bool = False
    since_best: int = 0
    n_episodes: int = 0

    def update(self, error: float, ok: bool) -> tuple[bool, str | None]:
        """Record an episode; returns (it is the new best, stop reason or ``None``)."""
        self.n_episodes += 1
        is_best = error < self.best_error
        if is_best:
            self.best_error, self.since_best = error, 0
        else:
            self.since_best += 1
        if ok and not self.converged:
            self.since_best = 0  # "then keep going while it still improves": count from here
        self.converged = self.converged or ok
        if self.n_episodes < self.min_episodes:
            return is_best, None
        if ok and error <= self.goal:
            return is_best, "goal"
        if self.converged and self.since_best >= self.patience:
            return is_best, "no further improvement"
        return is_best, None


def run_episode(
    env: Any,
    planned: PlannedLaw,
    interface: PlantInterface,
    noise: Sequence[float] | None = None,
    rng: np.random.Generator | None = None,
) -> EpisodeData:
    """Run a single-phase law on ``env`` closed loop, through ``reset``/``step`` only.

    ``u_k = clip(ū_k + L_k (x_k − x̄_k))``, plus i.i.d. Gaussian ``noise`` (std per entry),
    clipped again to the box (Algorithm 2's noise-contaminated commands).
    """
    law = planned.law
    lo, hi = law.u_min, law.u_max
    obs, info = env.reset(options=interface.reset_options())
    x = np.asarray(interface.state(obs, info), dtype=float)
    n = planned.n_steps
    xs = np.empty((n + 1, law.n_x))
    us = np.empty((n, law.n_u))
    xs[0] = x
    sig = None if noise is None else np.asarray(noise, dtype=float)
    reward = 0.0
    steps = 0
    for k in range(n):
        u = law.command(0, k * planned.dt, x)
        if sig is not None and rng is not None:
            u = np.clip(u + sig * rng.standard_normal(u.shape), lo, hi)
        obs, r, terminated, truncated, info = env.step(interface.action(u, k == n - 1))
        steps += 1
        reward += float(r)
        x = np.asarray(interface.state(obs, info), dtype=float)
        us[k] = u
        xs[k + 1] = x
        if (terminated or truncated) and k < n - 1:
            xs, us = xs[: k + 2], us[: k + 1]
            break
    return EpisodeData(xs, us, float(interface.error(obs, info)), steps, reward)


def _finite(x: Array, u: Array) -> tuple[Array, Array, Array]:
    ok = np.all(np.isfinite(x[:-1]), axis=1) & np.all(np.isfinite(x[1:]), axis=1)
    return x[:-1][ok], u[ok], x[1:][ok]


def _pretrain(
    env, planner, learner, interface, s: ILQGLDSettings, rng, record, passes: int, warm: Any
) -> None:
    """Algorithm 2's pre-training: nominal plans for artificial targets, clean + noisy runs."""
    pre: list[tuple[EpisodeData, float]] = []
    for _ in range(s.n_pretrain):
        t0 = time.perf_counter()
        target = planner.sample_target(rng)
        planned = planner.plan(None, target, warm if s.pretrain_warm else None)
        runs = ([None] if s.include_clean else []) + [s.command_noise] * s.n_noisy
        for i, noise in enumerate(runs):
            t1 = t0 if i == 0 else time.perf_counter()
            data = run_episode(env, planned, interface, noise, rng)
            pre.append((data, planned.dt))
            record("pre-training", planned, data, math.nan, math.nan, t1, target, noise is not None)
    for data, dt in pre:
        x, u, xn = _finite(data.x, data.u)
        learner.add(x, u, xn, dt, passes=0)
    train_all = getattr(learner, "train_all", None)
    if pre and train_all is not None:
        train_all(passes)


def run_ilqgld(
    env: Any,
    planner: Planner,
    learner: Learner,
    interface: PlantInterface,
    settings: ILQGLDSettings | None = None,
    *,
    pretrain_passes: int = 20,
    episode_passes: int = 10,
    evaluator: Callable[[], float] | None = None,
    callback: Callable[[EpisodeRecord], Any] | None = None,
    warm: Any = None,
    reference: PlannedLaw | None = None,
) -> ILQGLDResult:
    """Algorithm 2 on one phase: pre-training, then iLQG-LD episodes (module docstring).

    Args:
        env: The plant (a Gymnasium env); only ``reset``/``step`` are called.
        planner: Plans on the nominal (``model=None``) or the composite model.
        learner: Stores data, trains, gives the composite model.
        interface: Commands/actions, observations/states, task error.
        settings: Loop knobs.
        pretrain_passes: Training passes over all pre-training data.
        episode_passes: Training passes over each iLQG-LD episode's data.
        evaluator: Called after each training to record an evaluation nMSE (not used to decide).
        callback: Called with each :class:`EpisodeRecord`.
        warm: Warm start of the first composite-model plan (default: the nominal real-target
            plan), and of the pre-training plans if ``settings.pretrain_warm``.
        reference: The law the loop starts from (e.g. the nominal real-target plan): with
            ``settings.fallback``, run once after a loop that missed ``goal`` and kept if it
            did better (module docstring).

    Returns:
        An :class:`ILQGLDResult`.
    """
    s = settings or ILQGLDSettings()
    rng = np.random.default_rng(s.seed)
    # seed the plant's own randomness (noise, pulses, drift) once: the episodes' reset()s,
    # which pass no seed, continue its generator, so a run is reproducible from s.seed
    env.reset(seed=s.seed)
    episodes: list[EpisodeRecord] = []

    def record(
        kind, planned, data, model_err, ev, t0, target=None, noisy=False, keep=False,
        one_step=None,
    ):  # fmt: skip
        rec = EpisodeRecord(
            index=len(episodes), kind=kind, env_steps=data.env_steps,
            final_distance_m=data.error, planned_distance_m=planned.predicted_error,
            J=planned.cost, J_terms=dict(planned.cost_terms), J_env=-data.reward, noisy=noisy,
            model_nmse=model_err, eval_nmse=ev, receptive_fields=learner.n_rfs(),
            wall_time_s=time.perf_counter() - t0, target=target, info=dict(planned.info),
            trajectory=data.x.copy() if keep else None,
            plan_trajectory=np.array(planned.law.x[0], dtype=float) if keep else None,
            one_step=one_step,
        )  # fmt: skip
        episodes.append(rec)
        if callback is not None:
            callback(rec)
        return rec

    # ---- 1. pre-training on artificial targets, nominal model ------------------------------
    _pretrain(env, planner, learner, interface, s, rng, record, pretrain_passes, warm)
    if episodes and evaluator is not None:
        episodes[-1].eval_nmse = float(evaluator())

    # ---- 2. iLQG-LD episodes on the composite model ------------------------------------
    best: PlannedLaw | None = None
    best_data: EpisodeData | None = None
    last: PlannedLaw | None = None
    rule = StoppingRule(s.goal, s.patience, s.min_episodes)
    reason = "max_episodes"
    n_ilqgld = 0
    rho = float(s.trust_weight)
    for _ in range(s.max_episodes):
        t0 = time.perf_counter()
        trust = None
        if rho > 0 and best_data is not None:
            trust = TrustRegion(best_data.x, best_data.u, rho)
        if trust is None:
            planned = planner.plan(learner.model(), None, warm)
        else:
            planned = planner.plan(learner.model(), None, warm, trust)
            planned.info["trust_weight"] = rho
        last = planned
        data = run_episode(env, planned, interface, s.explore_noise, rng)
        n_ilqgld += 1
        x, u, xn = _finite(data.x, data.u)
        one_step, model_err = _one_step(learner, x, u, xn, planned.dt)
        learner.add(x, u, xn, planned.dt, passes=episode_passes)
        ev = float(evaluator()) if evaluator is not None else math.nan
        record(
            "ilqg-ld", planned, data, model_err, ev, t0, None, s.explore_noise is not None, True,
            one_step,
        )  # fmt: skip
        for _ in range(s.n_explore):
            t1 = time.perf_counter()
            extra = run_episode(env, planned, interface, s.command_noise, rng)
            xe, ue, xne = _finite(extra.x, extra.u)
            if xe.shape[0]:
                learner.add(xe, ue, xne, planned.dt, passes=episode_passes)
            record("ilqg-ld", planned, extra, math.nan, math.nan, t1, None, True)
        is_best, stop = rule.update(data.error, data.error <= s.eps_T and model_err < s.eps_M)
        if is_best:
            best, best_data = planned, data
        if rho > 0 and n_ilqgld > 1:  # the first re-plan had no anchor: nothing to adapt
            lo, hi = s.trust_bounds
            rho = min(max(rho * (s.trust_shrink if is_best else s.trust_grow), lo), hi)
        from_best = s.warm_from_best or (rho > 0 and not is_best)
        warm = best.warm if from_best and best is not None else planned.warm
        if stop is not None:
            reason = stop
            break

    # ---- 3. fallback: never end below the law the loop started from ----------------------
    best_error, fell_back = rule.best_error, False
    if s.fallback and reference is not None and not best_error <= s.goal:
        t0 = time.perf_counter()
        data = run_episode(env, reference, interface, None, rng)
        record("fallback", reference, data, math.nan, math.nan, t0, keep=True)
        if data.error < best_error:
            best, best_data, best_error, fell_back = reference, data, data.error, True
    return ILQGLDResult(
        episodes, best, best_error, best_data, last, rule.converged, n_ilqgld, reason, fell_back
    )
