"""The generic iLQG-LD loop (Algorithm 2) on the shared test pendulum with a mass error.

The plant is a Gymnasium env (registered here, made with ``gymnasium.make``) whose pendulum is
30 % heavier than the planner's nominal model; the loop touches it only through reset/step.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from helpers import Pendulum

from agents.control.costs import QuadraticPointCost, QuadraticRunningCost
from agents.control.discretisation import rk4
from agents.control.feedback import FeedbackPlan
from agents.control.ilqr import ILQRSettings, solve
from agents.control.ocp import HybridProblem, Phase
from agents.learning.composite import StepResidualDynamics, nmse
from agents.learning.ilqgld import (
    ILQGLDSettings,
    PlannedLaw,
    ResidualLearner,
    run_episode,
    run_ilqgld,
)
from agents.learning.lwpr import LWPR

DT, N, U_MAX, THETA_T = 0.02, 150, 4.0, 2.0
MASS = 1.3  # true mass / nominal mass (unit length: inertia scales with it)


class HeavyPendulum:
    """``m θ̈ = −m g sin θ − b θ̇ + u``: the nominal pendulum with its mass times ``MASS``."""

    n_x, n_u = 2, 1

    def f(self, x, u):
        return np.stack(
            [x[:, 1], -9.81 * np.sin(x[:, 0]) + (-0.1 * x[:, 1] + u[:, 0]) / MASS], axis=1
        )


class PendulumEnv(gym.Env):
    """The heavy pendulum as an env: RK4 with 2 substeps per 0.02-s step, torque action."""

    def __init__(self):
        self.action_space = spaces.Box(-U_MAX, U_MAX, (1,), np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self._step = rk4(HeavyPendulum().f, DT, substeps=2)
        self.state = np.zeros(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = np.zeros(2)
        return self.state.copy(), {}

    def step(self, action):
        u = np.clip(np.asarray(action, dtype=float), -U_MAX, U_MAX)
        self.state = self._step(self.state[None], u[None])[0]
        return self.state.copy(), -float(u[0] ** 2) * DT, False, False, {}


ENV = "test_ilqgld/HeavyPendulum-v0"
if ENV not in gym.registry:
    gym.register(id=ENV, entry_point=PendulumEnv)


class Interface:
    def reset_options(self):
        return {}

    def state(self, obs, info):
        return np.asarray(obs, dtype=float)

    def action(self, u, last):
        return np.asarray(u, dtype=float)

    def error(self, obs, info):
        return abs(float(obs[0]) - THETA_T)


class PendulumPlanner:
    """iLQR (RK4) to θ = target at rest in N steps; artificial targets ±0.3 rad."""

    def __init__(self):
        self.nominal = Pendulum()

    def problem(self, model, target):
        ph = Phase(model, QuadraticRunningCost(np.zeros((2, 2)), [0.01]), N, DT, integrator="rk4")
        term = QuadraticPointCost(np.diag([1000.0, 10.0]), [target, 0.0])
        return HybridProblem([ph], [], term, [0.0, 0.0], u_min=[-U_MAX], u_max=[U_MAX])

    def plan(self, model, target, warm):
        target = THETA_T if target is None else target
        prob = self.problem(self.nominal if model is None else model, target)
        if warm is None:  # one pumping period: 0.5-Hz square wave at full torque
            warm = U_MAX * np.sign(np.sin(np.pi * DT * np.arange(N)))[:, None]
        res = solve(prob, warm, ILQRSettings(max_iter=200, lambda_init=1e-3, warn=False))
        return PlannedLaw(
            FeedbackPlan.from_result(res), res.cost, res.cost_terms,
            abs(float(res.x[0][-1, 0]) - target), warm=res.u[0],
        )  # fmt: skip

    def sample_target(self, rng):
        return THETA_T + rng.uniform(-0.3, 0.3)


def make_learner(seed=0):
    lw = LWPR(3, 1, init_D=10.0, w_gen=0.2, init_alpha=50.0, norm_in=[np.pi, 8.0, U_MAX])
    comp = StepResidualDynamics(Pendulum(), lw, rows=(1,), coupled_rows=(0,))
    return ResidualLearner(comp, "rk4", seed=seed)


def true_step_targets(x, u):
    """Exact targets of the env's step: (F_true − F_nom)[rows]/Δt."""
    comp = make_learner().composite
    true = rk4(HeavyPendulum().f, DT, substeps=2)(x, u)
    return comp.targets(x, u, true, DT, "rk4")


def test_nominal_plan_misses_on_the_heavy_plant():
    """Reference for the convergence test: the nominal plan misses by more than 0.1 rad."""
    planner = PendulumPlanner()
    nominal = planner.plan(None, None, None)
    assert nominal.predicted_error < 1e-2  # the planner itself reaches the target
    data = run_episode(gym.make(ENV), nominal, Interface())
    assert data.error > 0.1, data.error


def test_loop_converges_with_a_mass_error():
    """Algorithm 2 recovers the target: error ≤ 0.01 rad within 6 iLQG-LD episodes (measured
    0.3+ rad for the nominal plan, see the test above), and the recorded episodes add up."""
    env = gym.make(ENV)
    s = ILQGLDSettings(
        n_pretrain=3, n_noisy=3, command_noise=(0.3,), eps_T=0.05, eps_M=0.05, max_episodes=6,
        patience=1, goal=0.01, seed=3,
    )  # fmt: skip
    res = run_ilqgld(env, PendulumPlanner(), make_learner(), Interface(), s)
    kinds = [e.kind for e in res.episodes]
    assert kinds[: 3 * 4] == ["pre-training"] * 12
    assert res.n_ilqgld == kinds.count("ilqg-ld") <= 6
    assert res.env_steps == sum(e.env_steps for e in res.episodes) == N * len(res.episodes)
    assert res.converged
    assert res.best_error <= 0.01, [e.final_distance_m for e in res.episodes]
    # each iLQG-LD episode keeps its plan's states and the model's one-step predictions before
    # training: the plan's end is the planner's predicted miss (computed another way by the
    # planner), the predictions' nMSE the recorded one
    for e in res.episodes:
        if e.kind == "pre-training":
            assert e.plan_trajectory is None and e.one_step is None
            continue
        assert e.plan_trajectory.shape == e.trajectory.shape == (N + 1, 2)
        assert abs(e.plan_trajectory[-1, 0] - THETA_T) == e.planned_distance_m
        y, y_hat = e.one_step
        assert y.shape == y_hat.shape == (N, 1)
        assert nmse(y, y_hat) == e.model_nmse


def test_learning_shrinks_one_step_prediction_error():
    """One-step error of the composite step on the heavy plant's transitions shrinks with
    learning: untrained it is the nominal error (nMSE 1 of the targets' scale), trained it
    drops below 0.05 on held-out transitions."""
    rng = np.random.default_rng(0)
    learner = make_learner()
    comp = learner.composite
    x = np.column_stack([rng.uniform(-0.5, 2.5, 3000), rng.uniform(-6, 6, 3000)])
    u = rng.uniform(-U_MAX, U_MAX, (3000, 1))
    true = rk4(HeavyPendulum().f, DT, substeps=2)(x, u)
    err0 = np.sqrt(np.mean((comp.step(x[2000:], u[2000:], DT, "rk4") - true[2000:]) ** 2))
    nmse0 = learner.prediction_nmse(x[2000:], u[2000:], true[2000:], DT)
    learner.add(x[:2000], u[:2000], true[:2000], DT, passes=5)
    err1 = np.sqrt(np.mean((comp.step(x[2000:], u[2000:], DT, "rk4") - true[2000:]) ** 2))
    nmse1 = learner.prediction_nmse(x[2000:], u[2000:], true[2000:], DT)
    assert nmse0 > 0.9  # predicting 0 gives mean(y²)/var(y) >= 1
    assert nmse1 < 0.05, nmse1
    assert err1 < 0.3 * err0, (err0, err1)


def test_settings_validation():
    with pytest.raises(ValueError, match="n_pretrain"):
        ILQGLDSettings(n_pretrain=-1)
    with pytest.raises(ValueError, match="eps_T"):
        ILQGLDSettings(eps_T=math.nan)
    with pytest.raises(ValueError, match="command_noise"):
        ILQGLDSettings(command_noise=(-1.0,))


@pytest.mark.slow
def test_brachiation_agent_learn_predict_save_load(tmp_path):
    """The SB3-shaped agent on the first brachiation (tiny budget): env steps add up, predict()
    through reset/step reproduces the best episode's grasp distance (deterministic env), and
    a saved agent loads to the same actions."""
    import dataclasses

    import brachiation_env  # noqa: F401
    from agents.brachiation.learning import ILQGLDAgent, LearningSettings
    from brachiation_env.constants import ENV_ID

    s = LearningSettings()
    s = dataclasses.replace(
        s, loop=dataclasses.replace(s.loop, n_pretrain=1, n_noisy=1, max_episodes=1),
        pretrain_passes=2, episode_passes=1,
    )  # fmt: skip
    env = gym.make(ENV_ID)
    agent = ILQGLDAgent(env, (1,), s, seed=0).learn()
    res = agent.results[1].result
    # the one iLQG-LD episode ends above the 2-mm goal (3.6 mm, measured), so the recipe's
    # fallback runs the nominal plan once more
    assert [e.kind for e in res.episodes] == ["pre-training"] * 2 + ["ilqg-ld", "fallback"]
    assert res.best_error > 0.002
    assert agent.num_timesteps == res.env_steps == 4 * 220
    obs, _ = env.reset(options={"phase": 1})
    state, start, info = None, True, {}
    for _ in range(220):
        action, state = agent.predict(obs, state, episode_start=start)
        start = False
        obs, _, term, trunc, info = env.step(action)
    assert info["grasp_distance"] == pytest.approx(res.best_error, abs=1e-9)
    agent.save(tmp_path / "agent")
    loaded = ILQGLDAgent.load(tmp_path / "agent", env)
    obs, _ = env.reset(options={"phase": 1})
    a1, _ = agent.predict(obs)
    a2, _ = loaded.predict(obs)
    np.testing.assert_array_equal(a1, a2)
    z0 = np.zeros(agent.results[1].composite.residual.n_z)  # one point of the model's inputs
    np.testing.assert_array_equal(loaded.models[1].predict(z0), agent.models[1].predict(z0))


@pytest.mark.slow
def test_reproduce_quick_report_and_resume(tmp_path):
    """``reproduce --quick`` end to end into a temporary folder: the report has every row; a
    second run over the same folder (as after an interruption) re-runs nothing."""
    from experiments.reproduce import ReproduceConfig, run

    cfg = ReproduceConfig(quick=True, seed=0, progress=False, partial=tmp_path / "rep.partial")
    out = tmp_path / "rep"
    res = run(cfg, out)
    assert not (tmp_path / "rep.partial").exists()  # removed once the report is written
    report = (out / "report.md").read_text()
    for row in (
        "brachiation error after learning, first", "brachiation error after learning, second",
        "swing-up error after learning", "Δm −0.20", "Δm +0.30", "final nMSE on the true optimum",
        "iLQG-LD episodes", "widest Δm range", "Fig. 6", "stick-figure GIF", "env steps",
        "## Range sweep", "## Beyond the paper", "`brachiation learn --task brachiation-1 --plant",
    ):  # fmt: skip
        assert row in report, row
    from experiments.discrepancies import KINDS

    beyond = {f"beyond/{k.replace(' ', '-')}" for k in KINDS}
    assert (
        set(res)
        == {"brachiation-1", "sweep/brachiation-1-0.40", "sweep/brachiation-1+0.60"} | beyond
    )
    assert all(res[b]["config"]["plant_spec"]["delay_steps"] == 2 for b in beyond if "delay" in b)
    assert (out / "sweep.png").exists()
    r = res["brachiation-1"]
    assert r["env_steps"] == sum(e["env_steps"] for e in r["episodes"])
    assert {e["kind"] for e in r["episodes"]} == {"pre-training", "ilqg-ld"}
    # an interrupted run: the finished experiment sits in the partial folder, --out is gone
    import shutil

    shutil.copytree(out, tmp_path / "rep.partial")
    from experiments.records import write_json

    write_json(tmp_path / "rep.partial" / "reproduce.json", cfg.identity())  # as the run left it
    stamp = (tmp_path / "rep.partial" / "brachiation-1" / "results.json").read_text()
    shutil.rmtree(out)
    res2 = run(cfg, out)  # resumes: reuses the finished experiment instead of re-running it
    assert (out / "brachiation-1" / "results.json").read_text() == stamp
    assert res2["brachiation-1"] == res["brachiation-1"]
    assert not list(out.glob(".*tmp*"))  # no half-written experiment folder


def test_residual_learner_sets_norm_out_once_from_the_targets():
    """``norm_out_from_data``: the first ``train_all`` sets LWPR's norm_out to the std of the
    stored targets (reference: numpy's std of :meth:`ResidualLearner.data`), later ones keep
    it; without the flag norm_out stays LWPR's default 1."""
    gen = np.random.default_rng(5)
    x = gen.uniform(-1.0, 1.0, (40, 2))
    u = gen.uniform(-U_MAX, U_MAX, (40, 1))
    xn = rk4(HeavyPendulum().f, DT, substeps=2)(x, u)
    plain = make_learner()
    plain.add(x, u, xn, DT, passes=0)
    plain.train_all(1)
    np.testing.assert_array_equal(plain.lwpr.norm_out, [1.0])
    comp = make_learner().composite
    learner = ResidualLearner(comp, "rk4", norm_out_from_data=True)
    learner.add(x[:20], u[:20], xn[:20], DT, passes=0)
    learner.train_all(1)
    want = learner.data()[1].std(axis=0)
    assert want[0] > 0.1, want  # a real scale, not the floor
    np.testing.assert_allclose(learner.lwpr.norm_out, want, rtol=1e-12)
    learner.add(x[20:], u[20:], xn[20:], DT, passes=0)
    learner.train_all(1)
    np.testing.assert_allclose(learner.lwpr.norm_out, want, rtol=1e-12)


def test_exploration_runs_are_learned_from_but_do_not_count_as_episodes():
    """``n_explore``: each iLQG-LD episode is followed by noisy runs of its law; they are
    recorded (noisy, same kind), their data goes into the learner, and only the clean runs
    count as iLQG-LD episodes and decide the best error."""
    env = gym.make(ENV)
    s = ILQGLDSettings(
        n_pretrain=1, n_noisy=1, command_noise=(0.3,), eps_T=0.0, max_episodes=2, n_explore=2,
        seed=1,
    )  # fmt: skip
    learner = make_learner()
    res = run_ilqgld(env, PendulumPlanner(), learner, Interface(), s)
    ilqg = [e for e in res.episodes if e.kind == "ilqg-ld"]
    assert [e.noisy for e in ilqg] == [False, True, True] * 2
    assert res.n_ilqgld == 2
    assert res.best_error == min(e.final_distance_m for e in ilqg if not e.noisy)
    assert learner.data()[0].shape[0] == N * len(res.episodes)  # every run was learned from
    with pytest.raises(ValueError, match="n_explore"):
        ILQGLDSettings(n_explore=-1)


def test_stopping_rule_waits_for_the_criteria_then_for_no_improvement():
    """Algorithm 2's stop: nothing stops before the criteria first hold; from then on
    ``patience`` episodes without a new best stop it; an ok episode within ``goal`` stops at once."""
    from agents.learning.ilqgld import StoppingRule

    rule = StoppingRule(goal=0.002, patience=2)
    seq = [(0.10, False), (0.20, False), (0.30, False), (0.05, True), (0.06, True), (0.07, True)]
    out = [rule.update(e, ok) for e, ok in seq]
    assert [b for b, _ in out] == [True, False, False, True, False, False]
    assert [r for _, r in out] == [None] * 5 + ["no further improvement"]
    assert rule.best_error == 0.05 and rule.converged
    rule = StoppingRule(goal=0.002, patience=5)
    assert rule.update(0.001, False) == (True, None)  # within goal but the criteria fail
    assert rule.update(0.0015, True) == (False, "goal")
    rule = StoppingRule(goal=0.002, patience=1, min_episodes=3)  # keep going to 3 episodes
    assert [rule.update(e, True) for e in (0.001, 0.003, 0.0005)] == [
        (True, None), (False, None), (True, "goal")
    ]  # fmt: skip
    with pytest.raises(ValueError, match="min_episodes"):
        ILQGLDSettings(min_episodes=-1)


def test_proximal_cost_adds_the_anchor_term_with_exact_derivatives():
    """:class:`ProximalRunningCost`: ``h + ρ w_k ‖(x − r_k)/S‖²`` by hand, its derivatives
    against central differences (1e-6 step, tol 1e-6), the knot-major layout of stacked
    line-search rollouts, no term past a short anchor's end, and a bad batch size refused."""
    from agents.learning.ilqgld import ProximalRunningCost

    gen = np.random.default_rng(2)
    base = QuadraticRunningCost(np.diag([1.0, 2.0]), [0.5])
    n, rho, scales = 4, 3.0, np.array([2.0, 0.5])
    ref = gen.normal(size=(n, 2))
    cost = ProximalRunningCost(base, ref, rho, scales, n)
    x, u = gen.normal(size=(n, 2)), gen.normal(size=(n, 1))
    want = base.h(x, u) + rho * np.sum(((x - ref) / scales) ** 2, axis=1)
    np.testing.assert_allclose(cost.h(x, u), want, rtol=1e-12)
    terms = cost.h_terms(x, u)
    np.testing.assert_allclose(terms["trust"], want - base.h(x, u), rtol=1e-12)
    d, eps = cost.h_derivatives(x, u), 1e-6
    for i in range(2):
        e = np.zeros(2)
        e[i] = eps
        fd = (cost.h(x + e, u) - cost.h(x - e, u)) / (2 * eps)
        np.testing.assert_allclose(d.h_x[:, i], fd, atol=1e-6)
        fd2 = (cost.h_derivatives(x + e, u).h_x - cost.h_derivatives(x - e, u).h_x) / (2 * eps)
        np.testing.assert_allclose(d.h_xx[:, :, i], fd2, atol=1e-6)
    # three rollouts stacked knot-major (row k·3 + a), as the solver's line search calls it
    X = gen.normal(size=(n, 3, 2))
    U = gen.normal(size=(n, 3, 1))
    stacked = cost.h(X.reshape(3 * n, 2), U.reshape(3 * n, 1)).reshape(n, 3)
    for a in range(3):
        np.testing.assert_allclose(stacked[:, a], cost.h(X[:, a], U[:, a]), rtol=1e-12)
    short = ProximalRunningCost(base, ref[:2], rho, scales, n)
    np.testing.assert_allclose(short.h_terms(x, u)["trust"][2:], 0.0)
    np.testing.assert_allclose(short.h_terms(x, u)["trust"][:2], terms["trust"][:2])
    with pytest.raises(ValueError, match="N·n_a"):
        cost.h(np.zeros((5, 2)), np.zeros((5, 1)))
    with pytest.raises(ValueError, match="scales"):
        ProximalRunningCost(base, ref, rho, [1.0, 0.0], n)


def test_solver_batches_running_costs_knot_major():
    """The layout :class:`ProximalRunningCost` relies on: the solver's batched rollout (the
    line search's step sizes in one call) passes its running cost the rows knot-major, so
    each step size's cost in the batch equals its cost rolled out alone (to 1e-12). A
    rollout-major batch would score each member on the wrong knots' anchors."""
    import dataclasses

    from agents.control.ilqr import rollout
    from agents.learning.ilqgld import ProximalRunningCost

    planner = PendulumPlanner()
    base = planner.problem(planner.nominal, THETA_T)
    res = solve(base, np.zeros((N, 1)), ILQRSettings(max_iter=5, warn=False))
    gen = np.random.default_rng(3)
    ref = res.x[0][:-1] + gen.normal(0, 0.3, (N, 2))
    ph = base.phases[0]
    prox = ProximalRunningCost(ph.running_cost, ref, 5.0, [1.0, 2.0], N)
    prob = dataclasses.replace(base, phases=(dataclasses.replace(ph, running_cost=prox),))
    step = gen.normal(0, 0.5, (N, 1))
    L = gen.normal(0, 0.5, (N, 1, 2))
    alphas = [1.0, 0.5, 0.25]
    batch = rollout(prob, res.u, res.x, step, L, alphas)
    alone = [rollout(prob, res.u, res.x, step, L, [a]).cost[0] for a in alphas]
    np.testing.assert_allclose(batch.cost, alone, rtol=1e-12)
    assert np.ptp(alone) > 1e-3  # the members differ, so a scrambled layout would show


class RecordingPlanner(PendulumPlanner):
    """The pendulum planner with the trust region's anchor as a proximal cost; records it."""

    def __init__(self):
        super().__init__()
        self.trusts = []

    def plan(self, model, target, warm, trust=None):
        from agents.learning.ilqgld import ProximalRunningCost

        if model is not None:
            self.trusts.append(trust)
        if trust is None:
            return super().plan(model, target, warm)
        prob = self.problem(model, THETA_T)
        ph = prob.phases[0]
        cost = ProximalRunningCost(ph.running_cost, trust.x[:N], trust.weight, [np.pi, 8.0], N)
        prob = HybridProblem(
            [Phase(model, cost, N, DT, integrator="rk4")], [], prob.terminal_cost, [0.0, 0.0],
            u_min=[-U_MAX], u_max=[U_MAX],
        )  # fmt: skip
        res = solve(prob, warm, ILQRSettings(max_iter=200, lambda_init=1e-3, warn=False))
        trust_cost = res.cost_terms.pop("phase0.trust")
        return PlannedLaw(
            FeedbackPlan.from_result(res), res.cost - trust_cost, res.cost_terms,
            abs(float(res.x[0][-1, 0]) - THETA_T), warm=res.u[0],
        )  # fmt: skip


def test_trust_region_anchors_at_the_best_episode_and_adapts_its_weight():
    """``trust_weight``: the first re-plan has no anchor; every later one is anchored at the
    executed states of the best episode so far, with ρ shrunk by ``trust_shrink`` after a new
    best and grown by ``trust_grow`` otherwise, clamped to ``trust_bounds`` (reference: the
    rule replayed on the recorded errors)."""
    env = gym.make(ENV)
    s = ILQGLDSettings(
        n_pretrain=1, n_noisy=1, command_noise=(0.3,), eps_T=0.0, max_episodes=5, seed=1,
        trust_weight=2.0, trust_shrink=0.5, trust_grow=4.0, trust_bounds=(0.75, 10.0),
    )  # fmt: skip
    planner = RecordingPlanner()
    res = run_ilqgld(env, planner, make_learner(), Interface(), s)
    eps = [e for e in res.episodes if e.kind == "ilqg-ld"]
    assert len(eps) == len(planner.trusts) == 5
    assert planner.trusts[0] is None and "trust_weight" not in eps[0].info
    best, rho = 0, 2.0
    for i in range(1, 5):
        tr = planner.trusts[i]
        np.testing.assert_array_equal(tr.x, eps[best].trajectory)
        assert tr.weight == pytest.approx(rho) == eps[i].info["trust_weight"]
        is_best = eps[i].final_distance_m < eps[best].final_distance_m
        best = i if is_best else best
        rho = min(max(rho * (0.5 if is_best else 4.0), 0.75), 10.0)
    assert res.best_error == min(e.final_distance_m for e in eps)
    with pytest.raises(ValueError, match="trust_bounds"):
        ILQGLDSettings(trust_bounds=(2.0, 1.0))
    with pytest.raises(ValueError, match="trust_grow"):
        ILQGLDSettings(trust_grow=0.0)


def test_brachiation_planner_trust_region_pulls_the_plan_to_the_anchor():
    """``BrachiationPlanner.plan(..., trust)``: anchored at the nominal plan's rollout on the
    Δm −0.15 plant, ρ = 100 halves the plan's RMS distance to the anchor (in the trust scales)
    — measured 0.049 without the term, 0.024 with it — and the reported J excludes the term
    (J + ``info["trust_cost"]`` = the solver's J)."""
    import brachiation_env  # noqa: F401
    from agents.brachiation.learning import (
        BrachiationInterface,
        BrachiationPlanner,
        LearningSettings,
    )
    from agents.learning.ilqgld import TrustRegion
    from brachiation_env.constants import ENV_ID

    bp = BrachiationPlanner(1)
    nominal = bp.plan(None, None, None)
    env = gym.make(ENV_ID, mass_change=-0.15)
    data = run_episode(env, nominal, BrachiationInterface(env, 1))
    scales = np.asarray(LearningSettings().trust_scales)

    def distance(p):  # over the robot's state (the kept commands are the plan's own)
        d = (p.law.x[0][:-1, :8] - data.x[:-1, :8]) / scales
        return float(np.sqrt(np.mean(d**2)))

    anchored = bp.plan(None, None, nominal.warm, TrustRegion(data.x, data.u, 100.0))
    assert distance(nominal) == pytest.approx(0.049, abs=0.005)
    assert distance(anchored) == pytest.approx(0.024, abs=0.005)
    assert "phase0.trust" not in anchored.cost_terms
    assert anchored.cost + anchored.info["trust_cost"] == pytest.approx(
        anchored.warm.cost, rel=1e-12
    )
    assert anchored.info["trust_cost"] > 0.5  # measured 1.04: the term is active
    assert anchored.predicted_error < 2e-3  # still reaches the bar on its model


def test_learn_cli_trust_weight_option():
    """``brachiation learn --trust-weight RHO`` sets the loop's initial trust-region weight (the
    recipe's default without it); a negative or non-finite weight is refused."""
    import argparse

    from agents.brachiation.learning import LearningSettings
    from experiments.learn import add_arguments, from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    parser.add_argument("--seed", type=int, default=0)

    def config(*argv):
        return from_args(parser.parse_args(list(argv)))

    default = LearningSettings().loop.trust_weight
    assert config().settings.loop.trust_weight == default
    assert config("--trust-weight", "0").settings.loop.trust_weight == 0.0
    assert config("--trust-weight", "2.5").settings.loop.trust_weight == 2.5
    assert config("--trust-weight", "1000").settings.loop.trust_weight == 1000.0
    for bad in ("-1", "nan", "inf", "0.5", "1e-320", "1000.5"):  # outside {0} ∪ trust_bounds
        with pytest.raises(
            ValueError,
            match=r"--trust-weight: trust_weight must be (a finite number >= 0|0 \(off\) or "
            r"within trust_bounds \(1\.0, 1000\.0\))",
        ):
            config("--trust-weight", bad)


def test_trust_region_only_on_the_trust_phases():
    """``LearningSettings.trust_phases``: the recipe's trust region (ρ0 = 1, never below it)
    is on for the phase kinds listed (default: both) and off (ρ0 = 0, the paper's loop) for
    the others; every other loop knob and the seed pass through; unknown kinds are refused."""
    import dataclasses

    from agents.brachiation.learning import LearningSettings, phase_loop

    s = LearningSettings(min_episodes_by_kind=())
    assert s.loop.trust_weight == 1.0 and s.loop.trust_bounds == (1.0, 1e3)
    assert s.trust_phases == ("swing-up", "brachiation")
    assert phase_loop(s, 0, seed=4) == dataclasses.replace(s.loop, seed=4)
    assert phase_loop(s, 2, seed=5) == dataclasses.replace(s.loop, seed=5)
    swing_only = dataclasses.replace(s, trust_phases=("swing-up",))
    assert phase_loop(swing_only, 0, seed=4) == dataclasses.replace(s.loop, seed=4)
    brach = phase_loop(swing_only, 1, seed=5)
    assert brach == dataclasses.replace(s.loop, seed=5, trust_weight=0.0)
    with pytest.raises(ValueError, match="trust_phases"):
        LearningSettings(trust_phases=("walk",))


def test_min_episodes_by_kind():
    """``LearningSettings.min_episodes_by_kind``: the swing-up runs 8 iLQG-LD episodes by
    default (= ``loop.max_episodes``, which stays the cap), the brachiations 4; a kind not
    listed keeps ``loop.min_episodes``; bad pairs are refused naming the value."""
    import dataclasses

    from agents.brachiation.learning import LearningSettings, phase_loop

    s = LearningSettings()
    assert s.min_episodes_by_kind == (("swing-up", 8), ("brachiation", 4))
    assert phase_loop(s, 0).min_episodes == 8 and phase_loop(s, 0).max_episodes == 8
    assert phase_loop(s, 1) == dataclasses.replace(s.loop, seed=0, min_episodes=4)
    more = LearningSettings(min_episodes_by_kind=[["brachiation", 12]])  # JSON round trip
    assert more.min_episodes_by_kind == (("brachiation", 12),)
    assert phase_loop(more, 2).min_episodes == 12 and phase_loop(more, 2).max_episodes == 8
    assert phase_loop(more, 0).min_episodes == s.loop.min_episodes
    for bad in ((("walk", 3),), (("swing-up", -1),), (("swing-up", 2.5),), (("swing-up",),)):
        with pytest.raises(ValueError, match="min_episodes_by_kind must be"):
            LearningSettings(min_episodes_by_kind=bad)


class _RecordingPlanner(PendulumPlanner):
    """Records the warm start of each nominal-model plan."""

    def __init__(self):
        super().__init__()
        self.nominal_warm = []

    def plan(self, model, target, warm):
        if model is None:
            self.nominal_warm.append(warm)
        return super().plan(model, target, warm)


@pytest.mark.parametrize("pretrain_warm", [False, True])
def test_pretraining_plans_start_from_the_warm_plan_when_asked(pretrain_warm):
    """``pretrain_warm``: every artificial-target plan starts from the loop's ``warm`` (the
    real-target nominal plan); off, from the planner's cold guess (``warm=None``)."""
    env = gym.make(ENV)
    s = ILQGLDSettings(
        n_pretrain=2, n_noisy=1, command_noise=(0.3,), eps_T=0.0, max_episodes=1,
        pretrain_warm=pretrain_warm, seed=2,
    )  # fmt: skip
    planner = _RecordingPlanner()
    warm = planner.plan(None, None, None).warm
    planner.nominal_warm.clear()
    run_ilqgld(env, planner, make_learner(), Interface(), s, warm=warm)
    assert len(planner.nominal_warm) == 2
    for w in planner.nominal_warm:
        if pretrain_warm:
            assert w is warm
        else:
            assert w is None


def test_true_optimum_is_the_multi_start_optimum():
    """The nMSE is evaluated on the true-model optimum found by the planner's multi-start, not
    on a capped cold solve: first brachiation (2.2 s, Δm −0.15) J ≤ 20.80, grasp ≤ 0.5 mm
    (reference: Crocoddyl's BoxFDDP, J = 20.79, grasp 0.23 mm; docs/crosscheck.md); the recipe's old
    cold solve stopped at the 24.5 optimum."""
    from agents.brachiation.learning import LearningSettings, true_optimum

    opt = true_optimum(1, -0.15)
    assert opt.cost <= 20.80, opt.cost
    assert opt.distance_m <= 5e-4, opt.distance_m
    # the residual rows of the recipe: joint and servo accelerations (2, 3, 6, 7)
    # the learner's layout: the state with the kept commands
    h = LearningSettings().command_history
    assert opt.x.shape == (220, 8 + 2 * h) and opt.y.shape == (220, 4)
    assert np.all(np.isfinite(opt.y))
    # a mass error leaves the servo equations undisturbed: their targets are only the step's
    # integration error (the plant's RK4 at 2 substeps against the planner's 1; servo
    # accelerations ~1e3 rad/s², measured ≤ 0.15 rad/s² here), the joint rows' are the mass error
    assert np.abs(opt.y[:, 2:]).max() < 0.3 and np.abs(opt.y[:, :2]).max() > 1.0


# --- a servo-like lag: the generic loop learns an actuator error without the robot -------------

LAG_NOMINAL, LAG_TRUE = 0.05, 0.15  # [s] time constant of the torque actuator: model / plant


class LagPendulum:
    """The pendulum driven through a first-order actuator ``τ̇ = (u − τ)/T``; x = (θ, θ̇, τ)."""

    n_x, n_u = 3, 1

    def __init__(self, lag: float) -> None:
        self.lag = lag

    def f(self, x, u):
        return np.stack(
            [
                x[:, 1],
                -9.81 * np.sin(x[:, 0]) - 0.1 * x[:, 1] + x[:, 2],
                (u[:, 0] - x[:, 2]) / self.lag,
            ],
            axis=1,
        )

    def linearize(self, x, u):
        n = x.shape[0]
        fx = np.zeros((n, 3, 3))
        fx[:, 0, 1] = 1.0
        fx[:, 1, 0] = -9.81 * np.cos(x[:, 0])
        fx[:, 1, 1] = -0.1
        fx[:, 1, 2] = 1.0
        fx[:, 2, 2] = -1.0 / self.lag
        fu = np.zeros((n, 3, 1))
        fu[:, 2, 0] = 1.0 / self.lag
        return self.f(x, u), fx, fu

    def f_x(self, x, u):
        return self.linearize(x, u)[1]

    def f_u(self, x, u):
        return self.linearize(x, u)[2]


class LagPendulumEnv(PendulumEnv):
    """The plant: the actuator three times slower than the model's (RK4, 2 substeps)."""

    def __init__(self):
        super().__init__()
        self.observation_space = spaces.Box(-np.inf, np.inf, (3,), np.float64)
        self._step = rk4(LagPendulum(LAG_TRUE).f, DT, substeps=2)
        self.state = np.zeros(3)

    def reset(self, *, seed=None, options=None):
        gym.Env.reset(self, seed=seed)
        self.state = np.zeros(3)
        return self.state.copy(), {}


LAG_ENV = "test_ilqgld/LagPendulum-v0"
if LAG_ENV not in gym.registry:
    gym.register(id=LAG_ENV, entry_point=LagPendulumEnv)


class LagPlanner(PendulumPlanner):
    """The pendulum planner on the 3-state model (the actuator state free at the end)."""

    def __init__(self):
        self.nominal = LagPendulum(LAG_NOMINAL)

    def problem(self, model, target):
        ph = Phase(model, QuadraticRunningCost(np.zeros((3, 3)), [0.01]), N, DT, integrator="rk4")
        term = QuadraticPointCost(np.diag([1000.0, 10.0, 0.0]), [target, 0.0, 0.0])
        return HybridProblem([ph], [], term, [0.0, 0.0, 0.0], u_min=[-U_MAX], u_max=[U_MAX])


def test_loop_learns_a_servo_like_lag():
    """An actuator 3x slower than modelled: the nominal plan misses by 0.054 rad; iLQG-LD
    with the residual on the velocity and actuator rows and inputs (x; u) reaches 5e-3 rad
    (the plan on the plant's own model reaches 1.2e-4, asserted first)."""
    oracle = LagPlanner()
    oracle.nominal = LagPendulum(LAG_TRUE)
    assert run_episode(gym.make(LAG_ENV), oracle.plan(None, None, None), Interface()).error < 1e-2
    planner = LagPlanner()
    nominal = run_episode(gym.make(LAG_ENV), planner.plan(None, None, None), Interface())
    assert nominal.error > 0.05, nominal.error
    lw = LWPR(4, 2, init_D=10.0, w_gen=0.2, init_alpha=50.0, norm_in=[np.pi, 8.0, U_MAX, U_MAX])
    comp = StepResidualDynamics(LagPendulum(LAG_NOMINAL), lw, rows=(1, 2), coupled_rows=(0, -1))
    learner = ResidualLearner(comp, "rk4", seed=0, norm_out_from_data=True)
    s = ILQGLDSettings(
        n_pretrain=3, n_noisy=3, command_noise=(0.3,), eps_T=0.05, eps_M=0.05, max_episodes=6,
        patience=1, goal=0.005, seed=3,
    )  # fmt: skip
    res = run_ilqgld(gym.make(LAG_ENV), planner, learner, Interface(), s)
    assert res.best_error <= 0.005, [e.final_distance_m for e in res.episodes]


def test_loop_seeds_the_plants_randomness_once():
    """``run_ilqgld`` seeds the plant with ``settings.seed`` before any episode (a noisy plant's
    draws then follow from the seed), and every later reset continues that generator."""
    seeds = []

    class Recording(PendulumEnv):
        def reset(self, *, seed=None, options=None):
            seeds.append(seed)
            return super().reset(seed=seed, options=options)

    s = ILQGLDSettings(n_pretrain=1, n_noisy=1, command_noise=(0.3,), max_episodes=1, seed=7)
    run_ilqgld(Recording(), PendulumPlanner(), make_learner(), Interface(), s)
    assert seeds[0] == 7 and all(x is None for x in seeds[1:]) and len(seeds) > 2


def test_without_pretraining_the_first_training_add_sets_norm_out():
    """A run without pre-training (``--recipe lean``) trains first in :meth:`add`: norm_out is
    then set from the targets stored so far (reference: numpy's std), once; an ``add`` with
    ``passes=0`` (pre-training's) leaves it to ``train_all``."""
    gen = np.random.default_rng(6)
    x = gen.uniform(-1.0, 1.0, (40, 2))
    u = gen.uniform(-U_MAX, U_MAX, (40, 1))
    xn = rk4(HeavyPendulum().f, DT, substeps=2)(x, u)
    learner = ResidualLearner(make_learner().composite, "rk4", norm_out_from_data=True)
    learner.add(x[:20], u[:20], xn[:20], DT, passes=0)
    np.testing.assert_array_equal(learner.lwpr.norm_out, [1.0])  # not trained yet
    learner.add(x[20:30], u[20:30], xn[20:30], DT, passes=2)
    want = learner.data()[1].std(axis=0)
    assert want[0] > 0.1
    np.testing.assert_allclose(learner.lwpr.norm_out, want, rtol=1e-12)
    learner.add(x[30:], u[30:], xn[30:], DT, passes=2)
    np.testing.assert_allclose(learner.lwpr.norm_out, want, rtol=1e-12)  # set once


class WrongLearner:
    """A learner whose model never improves: a pendulum with half the gravity (its plans
    swing far past the target on the heavy plant: 1.79 rad, measured)."""

    def __init__(self):
        self.n = 0

    def model(self):
        return Pendulum(g=5.0)

    def add(self, x, u, x_next, dt, passes):
        self.n += x.shape[0]

    def prediction_nmse(self, x, u, x_next, dt):
        return 1.0

    def n_rfs(self):
        return [0]


@pytest.mark.parametrize("fallback", [False, True])
def test_fallback_hands_back_the_reference_law_when_learning_made_things_worse(fallback):
    """``fallback``: a loop that ends above ``goal`` runs the reference (nominal) law once
    and keeps it if it did better. Here the learned plans miss by 1.79 rad, the nominal plan
    by 0.28 rad (the nominal miss of ``test_nominal_plan_misses_on_the_heavy_plant``)."""
    env, planner = gym.make(ENV), PendulumPlanner()
    nominal = planner.plan(None, None, None)
    s = ILQGLDSettings(
        n_pretrain=1, n_noisy=1, command_noise=(0.3,), eps_T=0.05, max_episodes=2, goal=0.01,
        fallback=fallback, seed=0,
    )  # fmt: skip
    res = run_ilqgld(env, planner, WrongLearner(), Interface(), s, reference=nominal)
    kinds = [e.kind for e in res.episodes]
    learned = [e.final_distance_m for e in res.episodes if e.kind == "ilqg-ld"]
    assert min(learned) > 1.0, learned
    assert res.n_ilqgld == 2 and res.reason == "max_episodes"
    if not fallback:
        assert "fallback" not in kinds and not res.fell_back
        assert res.best_error == min(learned) and res.best is not nominal
        return
    assert kinds[-1] == "fallback" and kinds.count("fallback") == 1
    fb = res.episodes[-1]
    assert 0.1 < fb.final_distance_m < 0.5, fb.final_distance_m
    assert res.fell_back and res.best is nominal
    assert res.best_error == fb.final_distance_m
    assert res.best_data is not None and res.best_data.error == fb.final_distance_m
    assert res.env_steps == N * len(res.episodes)  # the fallback episode is counted


def test_fallback_runs_nothing_after_the_goal_and_keeps_a_better_learned_law():
    """Met goal: no fallback episode. Missed goal (goal 0) with learned laws better than the
    reference: the reference runs once and the learned best stays."""
    env, planner = gym.make(ENV), PendulumPlanner()
    nominal = planner.plan(None, None, None)
    base = dict(n_pretrain=3, n_noisy=3, command_noise=(0.3,), eps_T=0.05, eps_M=0.05, seed=3)
    s = ILQGLDSettings(**base, max_episodes=6, patience=1, goal=0.01, fallback=True)
    res = run_ilqgld(env, planner, make_learner(), Interface(), s, reference=nominal)
    assert res.reason == "goal" and "fallback" not in [e.kind for e in res.episodes]
    s = ILQGLDSettings(**base, max_episodes=3, patience=5, goal=0.0, fallback=True)
    res = run_ilqgld(env, planner, make_learner(), Interface(), s, reference=nominal)
    kinds = [e.kind for e in res.episodes]
    assert res.reason == "max_episodes" and kinds[-1] == "fallback"
    learned = [e.final_distance_m for e in res.episodes if e.kind == "ilqg-ld"]
    assert res.episodes[-1].final_distance_m > 0.1 > 0.01 > min(learned)
    assert not res.fell_back and res.best_error == min(learned) and res.best is not nominal


def test_brachiation_recipe_falls_back_to_the_nominal_plan_under_sensor_noise():
    """The recipe's fallback on the robot: with sensor noise of std 0.03 on every state entry,
    the quick budget's learned plans miss the first brachiation's bar by 70 and 146 mm
    (measured, seed 0: the residual is learned from one-step differences of noisy states;
    189 and 143 mm with the earlier servo metric 5 along (q2, qm)), the nominal plan by
    3.4 mm; the phase hands back the nominal plan."""
    import brachiation_env  # noqa: F401
    from agents.brachiation.learning import learn_phase, quick_settings

    env = gym.make(
        "brachiation_env/VSABrachiatorBrachiation1-v0",
        plant={"base": "nominal", "sensor_noise": [0.03] * 8},
    )
    pl = learn_phase(env, 1, settings=quick_settings(), seed=0)
    res = pl.result
    kinds = [e.kind for e in res.episodes]
    assert kinds == ["pre-training"] * 3 + ["ilqg-ld"] * 2 + ["fallback"]
    learned = [e.final_distance_m for e in res.episodes if e.kind == "ilqg-ld"]
    assert min(learned) > 0.05, learned  # 70, 146 mm
    assert res.fell_back and res.best is pl.nominal
    assert res.best_error == res.episodes[-1].final_distance_m < 0.01  # 3.4 mm


def test_cold_restart_where_the_warm_replan_misses_on_its_model():
    """``LearningSettings.cold_restart_distance``: a re-plan on a learned model is also made
    from the cold guesses when the warm-started one and the plan it started from both miss the
    bar on their models by more than the distance, and the cheaper J is kept (``None``: never; pre-training plans on the
    nominal model: never); the choice is in the plan's info. 5-iteration solves keep it
    fast: their plans miss by far more than 0 m, so distance 0 always triggers."""
    import dataclasses

    from agents.brachiation.learning import BrachiationPlanner, LearningSettings, make_composite
    from agents.control.ilqr import ILQRSettings

    base = dataclasses.replace(LearningSettings(), ilqr=ILQRSettings(max_iter=5, warn=False))
    first = BrachiationPlanner(1, settings=base).plan(None, None, None)
    model = make_composite(1, settings=base)  # an empty residual: the nominal model
    never = BrachiationPlanner(1, settings=dataclasses.replace(base, cold_restart_distance=None))
    warm_only = never.plan(model, None, first.warm)
    cold = never._cold(never.problem(model, None))
    assert warm_only.info == {**warm_only.info, "cold_restart": False, "cold_won": False}
    assert warm_only.predicted_error > 0.0 and cold.cost != warm_only.cost
    always = BrachiationPlanner(1, settings=dataclasses.replace(base, cold_restart_distance=0.0))
    p = always.plan(model, None, first.warm)
    assert p.info["cold_restart"] is True
    assert p.info["cold_won"] is bool(cold.cost < warm_only.cost)
    assert p.cost == pytest.approx(min(cold.cost, warm_only.cost), rel=1e-12)
    pre = always.plan(None, None, first.warm)  # pre-training: on the nominal model
    assert pre.info["cold_restart"] is False
    # both the re-plan and the plan it starts from must miss by more than the distance
    d_start, d_new = first.predicted_error, warm_only.predicted_error
    assert d_start != d_new
    for limit, restarted in (((d_start + d_new) / 2, False), (min(d_start, d_new) / 2, True)):
        s = dataclasses.replace(base, cold_restart_distance=limit)
        p = BrachiationPlanner(1, settings=s).plan(model, None, first.warm)
        assert p.info["cold_restart"] is restarted, (limit, d_start, d_new)
    for bad in (-0.01, math.nan, math.inf, True, "0.04"):
        with pytest.raises(ValueError, match="cold_restart_distance"):
            LearningSettings(cold_restart_distance=bad)
    assert LearningSettings().cold_restart_distance == LearningSettings().loop.eps_T == 0.04


def test_the_planned_cost_without_the_trust_term_survives_its_cancellation():
    """J without the trust term: J − term where that keeps its digits (the same number as
    before), the other terms' sum where the term dominates J. Measured on a swing-up re-plan
    far from the data: J = 1.3296e35, almost all trust term, gave J 0.0 against the other
    terms' 100,337."""
    from agents.brachiation.learning import cost_without

    others = {"effort": 0.0012337, "tension": 49.291157, "position": 100288.00282}
    big = 1.3296300958881454e35
    assert big + sum(others.values()) - big == 0.0  # the cancellation itself
    assert cost_without(big + sum(others.values()), big, others) == pytest.approx(100337.2952)
    normal = {"effort": 0.0014, "tension": 20.94, "position": 0.028}
    J = 2.8587 + sum(normal.values())
    assert cost_without(J, 2.8587, normal) == J - 2.8587  # bit for bit as before


# --- the loop's bookkeeping on stubs: a hand-computed trace of episodes, data and records ------


class _SumEnv(gym.Env):
    """``x_{k+1} = x_k + a_k`` (1-D, no clipping); terminates after ``stop_after`` steps, and
    observes NaN from step ``nan_from`` on (``None``: never)."""

    def __init__(self, stop_after=None, nan_from=None):
        self.action_space = spaces.Box(-np.inf, np.inf, (1,), np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, (1,), np.float64)
        self.stop_after, self.nan_from = stop_after, nan_from

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.k = np.zeros(1), 0
        return self.x.copy(), {}

    def step(self, action):
        self.k += 1
        self.x = self.x + np.asarray(action, dtype=float)
        obs = (
            self.x.copy() if self.nan_from is None or self.k < self.nan_from else np.full(1, np.nan)
        )
        done = self.stop_after is not None and self.k >= self.stop_after
        return obs, 0.0, done, False, {}


class _SumInterface(Interface):
    def error(self, obs, info):
        return abs(float(obs[0]) - 1.0)  # the target x_N = 1


def _stub_law(u, lo=-2.0, hi=2.0):
    """An open-loop law ``u`` (N, 1) with Δt 0.5, zero gains, and nominal states 0 (unlike any
    executed rollout, so the loop's data shows which states it used)."""
    u = np.asarray(u, dtype=float).reshape(-1, 1)
    n = u.shape[0]
    return FeedbackPlan([np.zeros((n + 1, 1))], [u], [np.zeros((n, 1, 1))], [0.5], [lo], [hi])


class _ScriptedPlanner:
    """Composite-model plan i commands ``(c_i − 1/8, c_i + 1/8)`` (so x_N = 2 c_i), predicts
    the miss ``10 + i`` and hands out the warm start ``("w", i)``; nominal-model plans
    (pre-training) command ``nominal``; every call is recorded."""

    def __init__(self, c, nominal=(0.9, 0.9)):
        self.c, self.nominal, self.calls, self.plans = list(c), nominal, [], []

    def plan(self, model, target, warm, trust=None):
        self.calls.append((model, target, warm))
        if model is None:
            return PlannedLaw(_stub_law(self.nominal, -1.0, 1.0), 0.0, {}, 0.0, warm="nominal")
        i = len(self.plans)
        law = _stub_law([self.c[i] - 0.125, self.c[i] + 0.125])
        self.plans.append(PlannedLaw(law, float(i), {"a": float(i)}, 10.0 + i, warm=("w", i)))
        return self.plans[-1]

    def sample_target(self, rng):
        return float(rng.uniform(-1.0, 1.0))


class _ScriptedLearner:
    """Records every ``add``/``train_all``; its one-step nMSE is ``nmse_by_adds[len(adds)]``."""

    def __init__(self, nmse_by_adds=(1.0,) * 20):
        self.nmse_by_adds, self.adds, self.train_passes = list(nmse_by_adds), [], []

    def model(self):
        return "composite"

    def add(self, x, u, x_next, dt, passes):
        self.adds.append((x.copy(), u.copy(), x_next.copy(), dt, passes))

    def train_all(self, passes):
        self.train_passes.append(passes)

    def prediction_nmse(self, x, u, x_next, dt):
        return self.nmse_by_adds[len(self.adds)]

    def n_rfs(self):
        return [len(self.adds)]


def test_loop_trace_on_stubs_stop_rule_best_warm_and_the_learned_data():
    """A hand-computed run of Algorithm 2 (no pre-training; ε_T 0.5, ε_M 1, patience 2): the
    plans reach x_N = 2c for c = 0.625, 0.75, 1, 0.875, so the errors are 0.25, 0.5, 1, 0.75
    (exact in binary); the model's nMSE before training is 2, then 0.5. Episode 1 is the best
    but fails ε_M; episode 2 meets both criteria with its error exactly ε_T (≤), without a new
    best, and the patience counts from there: episodes 3 and 4 bring no new best, so the loop
    stops after episode 4 (not 3) with episode 1's law. Each re-plan starts from the best
    plan's warm start (``warm_from_best``); the learner is given the executed states and
    applied commands at the law's Δt, and the records hold the executed and planned misses."""
    c = [0.625, 0.75, 1.0, 0.875, 0.875, 0.875]
    planner, learner = _ScriptedPlanner(c), _ScriptedLearner([2.0] + [0.5] * 10)
    s = ILQGLDSettings(
        n_pretrain=0, eps_T=0.5, eps_M=1.0, patience=2, goal=0.0, max_episodes=6,
        warm_from_best=True, seed=0,
    )  # fmt: skip
    res = run_ilqgld(_SumEnv(), planner, learner, _SumInterface(), s, episode_passes=3, warm="w0")
    assert (res.reason, res.n_ilqgld, res.converged) == ("no further improvement", 4, True)
    assert res.best is planner.plans[0] and res.best_error == 0.25 and res.last is planner.plans[3]
    assert res.best_data is not None and res.best_data.error == 0.25
    assert [w for _, _, w in planner.calls] == ["w0", ("w", 0), ("w", 0), ("w", 0)]
    assert all(m == "composite" and t is None for m, t, _ in planner.calls)
    eps = res.episodes
    assert [e.index for e in eps] == [0, 1, 2, 3] and {e.kind for e in eps} == {"ilqg-ld"}
    assert [e.final_distance_m for e in eps] == [0.25, 0.5, 1.0, 0.75]
    assert [e.planned_distance_m for e in eps] == [10.0, 11.0, 12.0, 13.0]
    assert [e.model_nmse for e in eps] == [2.0, 0.5, 0.5, 0.5]
    assert [e.receptive_fields for e in eps] == [[1], [2], [3], [4]]
    assert [e.J for e in eps] == [0.0, 1.0, 2.0, 3.0] and not any(e.noisy for e in eps)
    for i, (e, (x, u, xn, dt, passes)) in enumerate(zip(eps, learner.adds, strict=True)):
        executed = np.array([[0.0], [c[i] - 0.125], [2 * c[i]]])
        np.testing.assert_array_equal(e.trajectory, executed)
        np.testing.assert_array_equal(e.plan_trajectory, np.zeros((3, 1)))
        np.testing.assert_array_equal(x, executed[:-1])
        np.testing.assert_array_equal(xn, executed[1:])
        np.testing.assert_array_equal(u, [[c[i] - 0.125], [c[i] + 0.125]])
        assert (dt, passes) == (0.5, 3)


def test_loop_noise_draws_pretraining_exploration_and_fallback_on_stubs():
    """The random draws of a run, replayed from ``default_rng(seed)`` in the loop's order:
    the artificial target, then ``command_noise`` per step of each noisy pre-training run
    (clipped to the law's box ±1; the clean run first applies ū exactly), the iLQG-LD episode
    clean (``explore_noise`` None), its exploration run with ``command_noise``, and the
    fallback run of the reference clean (it misses by 0.125 < 0.25: kept). Pre-training data is stored untrained and trained
    once with ``pretrain_passes``; the evaluator's number lands on the last pre-training
    record."""
    s = ILQGLDSettings(
        n_pretrain=1, n_noisy=2, command_noise=(0.5,), eps_T=0.0, max_episodes=1, n_explore=1,
        fallback=True, goal=0.0, seed=11,
    )  # fmt: skip
    planner, learner = _ScriptedPlanner([0.625]), _ScriptedLearner()
    reference = PlannedLaw(_stub_law([0.25, 0.625]), 0.0, {}, 0.0)
    res = run_ilqgld(
        _SumEnv(), planner, learner, _SumInterface(), s, pretrain_passes=7, episode_passes=3,
        evaluator=lambda: 0.125, reference=reference,
    )  # fmt: skip
    rng = np.random.default_rng(11)
    target = rng.uniform(-1.0, 1.0)
    nominal = np.array([[0.9], [0.9]])
    noisy = [np.clip(nominal + 0.5 * rng.standard_normal((2, 1)), -1.0, 1.0) for _ in range(2)]
    assert np.max(noisy) == 1.0  # the box clipped at least one noisy command (seed 11)
    law_u = np.array([[0.5], [0.75]])
    explore = np.clip(law_u + 0.5 * rng.standard_normal((2, 1)), -2.0, 2.0)
    assert planner.calls[0] == (None, target, None)
    kinds = [e.kind for e in res.episodes]
    assert kinds == ["pre-training"] * 3 + ["ilqg-ld"] * 2 + ["fallback"]
    assert [e.noisy for e in res.episodes] == [False, True, True, False, True, False]
    assert [e.target for e in res.episodes[:3]] == [target] * 3
    assert [e.eval_nmse for e in res.episodes[:3]][2] == 0.125
    assert all(math.isnan(e.eval_nmse) for e in res.episodes[:2])
    want_u = [nominal, *noisy, law_u, explore]
    assert len(learner.adds) == 5
    for (x, u, xn, dt, passes), w, p in zip(learner.adds, want_u, [0, 0, 0, 3, 3], strict=True):
        np.testing.assert_array_equal(u, w)
        np.testing.assert_array_equal(x[:, 0], [0.0, w[0, 0]])
        np.testing.assert_array_equal(xn[:, 0], np.cumsum(w[:, 0]))
        assert (dt, passes) == (0.5, p)
    assert learner.train_passes == [7]
    fb = res.episodes[-1]
    np.testing.assert_array_equal(fb.trajectory[:, 0], [0.0, 0.25, 0.875])
    assert res.episodes[3].final_distance_m == 0.25  # the learned law's miss
    assert (
        fb.final_distance_m == 0.125
        and res.best_error == 0.125
        and res.fell_back
        and res.best is reference
    )


def test_run_episode_truncates_at_termination_and_the_loop_drops_non_finite_transitions():
    """``run_episode`` on an env that terminates after 2 of 3 steps keeps x_0..x_2 and u_0, u_1;
    the loop learns only the transitions finite at both ends (an env observing NaN from its
    2nd step on leaves 1 of 3); :class:`ResidualLearner` drops a NaN target too."""
    law = PlannedLaw(_stub_law([0.25, 0.5, 0.75]), 0.0, {}, 0.0)
    data = run_episode(_SumEnv(stop_after=2), law, _SumInterface())
    np.testing.assert_array_equal(data.x[:, 0], [0.0, 0.25, 0.75])
    np.testing.assert_array_equal(data.u[:, 0], [0.25, 0.5])
    assert (data.env_steps, data.error) == (2, 0.25)

    class Once(_ScriptedPlanner):
        def plan(self, model, target, warm, trust=None):
            return law

    learner = _ScriptedLearner()
    s = ILQGLDSettings(n_pretrain=0, max_episodes=1, seed=0)
    run_ilqgld(_SumEnv(nan_from=2), Once([0.0]), learner, _SumInterface(), s)
    ((x, u, xn, _, _),) = learner.adds
    np.testing.assert_array_equal(np.hstack([x, u, xn]), [[0.0, 0.25, 0.25]])
    real = make_learner()
    xs = np.array([[0.1, 0.0], [0.2, 0.5], [0.3, -0.5]])
    us = np.array([[1.0], [0.0], [-1.0]])
    xns = rk4(HeavyPendulum().f, DT, substeps=2)(xs, us)
    xns[1, 1] = np.nan
    real.add(xs, us, xns, DT, passes=0)
    z, y = real.data()
    np.testing.assert_array_equal(y, true_step_targets(xs[[0, 2]], us[[0, 2]]))
    np.testing.assert_array_equal(z, real.composite.z(xs[[0, 2]], us[[0, 2]]))


# --- ILQGLDAgent: acting, save/load with the gains, learn's bookkeeping, learn_drifting's recipe -


def test_agent_acts_its_law_and_acts_bit_for_bit_the_same_after_save_and_load(tmp_path):
    """A phase-1 agent with random gains and nominal states: ``predict`` over 6 steps of the env
    equals the law by hand (reference: ``u = law.command(0, kΔt, (obs[:8], past))``, the grasp
    commanded exactly at the last knot, ``past`` the last 4 commands given, starting from the
    hold command), and the agent saved and loaded acts bit for bit the same, with its step
    count and seed."""
    from helpers import phase1_agent

    from agents.brachiation.learning import ILQGLDAgent
    from agents.brachiation.problem import hold_command

    agent = phase1_agent(6)
    gen = np.random.default_rng(4)
    law0 = agent.laws[1]
    xbar = law0.x[0] + gen.normal(0.0, 0.05, law0.x[0].shape)
    gains = gen.normal(0.0, 0.5, law0.L[0].shape)
    law = FeedbackPlan([xbar], law0.u, [gains], law0.dt, law0.u_min, law0.u_max)
    agent.laws[1], agent.num_timesteps, agent.seed = law, 123, 5
    agent.save(tmp_path / "agent")
    again = ILQGLDAgent.load(tmp_path / "agent", env=agent.env)
    assert (again.phases, again.num_timesteps, again.seed) == ((1,), 123, 5)
    env, base = agent.env, agent.env.unwrapped
    obs, _ = env.reset(seed=0, options={"phase": 1})
    box = base.params.box
    past = np.tile(hold_command(np.asarray(obs[:8], dtype=float), box.low, box.high), (4, 1))
    s1 = s2 = None
    grasps = []
    for k in range(6):
        x = np.concatenate([np.asarray(obs[:8], dtype=float), past.ravel()])
        want = base.command_to_action(law.command(0, k * 0.01, x), k == 5)
        a1, s1 = agent.predict(obs, s1)
        a2, s2 = again.predict(obs, s2)
        np.testing.assert_array_equal(a1, want)
        np.testing.assert_array_equal(a2, want)
        past = np.vstack([past[1:], base.action_to_command(want)[None]])
        np.testing.assert_array_equal(s1[2], past)
        grasps.append(float(want[2]))
        obs, *_ = env.step(want)
    assert grasps == [-1.0] * 5 + [1.0]
    assert np.ptp(gains) > 0 and not np.array_equal(  # the gains act: not the open-loop law
        want, base.command_to_action(law.command(0, 0.05, x, feedback=False), True)
    )


def test_agent_learn_keeps_each_phases_best_law_model_seed_and_steps(monkeypatch):
    """``ILQGLDAgent.learn`` on a stubbed :func:`learn_phase`: phase j is learned with seed
    ``seed + j`` at the agent's horizon, and the agent keeps its best (not its last) law, its
    residual model and the env steps of all phases."""
    import types

    import gymnasium as gym

    import brachiation_env  # noqa: F401
    from agents.brachiation import learning
    from agents.learning.ilqgld import ILQGLDResult
    from brachiation_env.constants import ENV_ID

    calls = []

    def fake_learn_phase(env, j, bars, task, settings, evaluate=None, callback=None, seed=0,
                         n_steps=None):  # fmt: skip
        calls.append((j, seed, n_steps))
        best, last = (PlannedLaw(_stub_law([0.1 * j + d]), 0.0, {}, 0.0) for d in (0.0, 0.5))
        steps = [types.SimpleNamespace(env_steps=10 * j + 1)]
        res = ILQGLDResult(steps, best, 0.0, None, last, True, 2, "goal")  # type: ignore[arg-type]
        comp = types.SimpleNamespace(residual=f"lwpr{j}")
        return learning.PhaseLearning(j, comp, res, 0.0)  # type: ignore[arg-type]

    monkeypatch.setattr(learning, "learn_phase", fake_learn_phase)
    agent = learning.ILQGLDAgent(gym.make(ENV_ID), (0, 2), seed=7).learn()
    assert calls == [(0, 7, agent.horizon(0)), (2, 9, agent.horizon(2))]
    assert [agent.laws[j].u[0][0, 0] for j in (0, 2)] == [0.0, 0.2]
    assert agent.models == {0: "lwpr0", 2: "lwpr2"} and agent.num_timesteps == 1 + 21


def test_learn_drifting_runs_every_episode_and_advances_the_drift_per_ilqgld_episode(
    monkeypatch,
):
    """:func:`learn_drifting`'s recipe on a stubbed :func:`learn_phase`: seed ``seed + phase``;
    the loop runs exactly ``episodes`` iLQG-LD episodes (goal 0, patience and the minimum of
    both kinds = ``episodes``, no fallback); the interface's reset asks for drift episode 0
    until the first iLQG-LD record, then one more per iLQG-LD record (not per pre-training
    or fallback record)."""
    import types

    import gymnasium as gym

    import brachiation_env  # noqa: F401
    from agents.brachiation import learning
    from brachiation_env.constants import ENV_ID

    seen = {}

    def fake_learn_phase(env, phase, bars, settings=None, seed=0, callback=None, interface=None):
        seen.update(phase=phase, seed=seed, loop=settings.loop, kinds=settings.min_episodes_by_kind)
        opts = [interface.reset_options()]
        for kind in ("pre-training", "pre-training", "ilqg-ld", "ilqg-ld", "fallback"):
            callback(types.SimpleNamespace(kind=kind))
            opts.append(interface.reset_options()["episode"])
        seen["opts"] = opts
        return "done"

    monkeypatch.setattr(learning, "learn_phase", fake_learn_phase)
    out = learning.learn_drifting(gym.make(ENV_ID), 1, seed=3, episodes=5)
    assert out == "done" and (seen["phase"], seen["seed"]) == (1, 4)
    lp = seen["loop"]
    assert (lp.max_episodes, lp.goal, lp.patience, lp.fallback) == (5, 0.0, 5, False)
    assert seen["kinds"] == (("brachiation", 5), ("swing-up", 5))
    assert seen["opts"][0]["phase"] == 1 and seen["opts"][0]["episode"] == 0
    assert seen["opts"][1:] == [0, 0, 1, 2, 2]


def test_agent_with_the_recipes_two_part_model_loads_every_part(tmp_path):
    """The shipped recipe's residual is a stack of two LWPR models, saved as
    ``lwpr_phase1.npz`` and ``lwpr_phase1.part1.npz``; the loaded agent's model predicts bit
    for bit what the saved one did (reference: the saved model itself), with every part's
    fields. A loader that missed the second part would give a one-model residual."""
    from helpers import phase1_agent

    from agents.brachiation.learning import ILQGLDAgent, make_composite

    agent = phase1_agent(5)
    model = make_composite(1, agent.bars, agent.task, agent.settings).residual
    gen = np.random.default_rng(8)
    Z = gen.normal(0.0, 0.5, (300, model.n_z))
    Y = np.column_stack([np.sin(Z[:, 0]), Z[:, 1] ** 2, np.cos(Z[:, -1]), Z[:, 2] * Z[:, 3]])
    model.update(Z, Y)
    agent.models[1] = model
    agent.save(tmp_path / "agent")
    assert (tmp_path / "agent" / "lwpr_phase1.part1.npz").exists()
    again = ILQGLDAgent.load(tmp_path / "agent", env=agent.env).models[1]
    assert [m.num_rfs.tolist() for m in again.models] == [m.num_rfs.tolist() for m in model.models]
    assert len(again.models) == 2 and min(model.num_rfs) > 1
    Zt = gen.normal(0.0, 0.5, (50, model.n_z))
    np.testing.assert_array_equal(again.predict(Zt), model.predict(Zt))


def test_agent_maps_its_kept_commands_into_the_new_subsystem_at_a_phase_change():
    """``predict`` across a grasp: a phase-1 agent that has given 3 commands, shown phase 2's
    observation, restarts its clock and reads its kept commands in the new subsystem's
    coordinates (reference: ``past @ COMMAND_AT_GRASP.T``, as the executor and the env map
    them; the first servo's command changes sign) before acting phase 2's law at knot 0. Phase
    2's law has random gains on the kept commands, so an unmapped past acts differently."""
    import brachiation_env  # noqa: F401  (registers the ids)
    from agents.brachiation.learning import ILQGLDAgent
    from agents.brachiation.problem import COMMAND_AT_GRASP
    from brachiation_env.constants import ENV_ID

    env = gym.make(ENV_ID)
    base = env.unwrapped
    agent = ILQGLDAgent(env, (1, 2))
    box = base.params.box
    gen = np.random.default_rng(11)
    for j in (1, 2):
        n = 6
        agent.laws[j] = FeedbackPlan(
            [gen.normal(0.0, 0.05, (n + 1, 16))], [np.zeros((n, 2)) + (box.low + box.high) / 2],
            [gen.normal(0.0, 0.5, (n, 2, 16))], [0.01], box.low, box.high,
        )  # fmt: skip
    obs1, _ = env.reset(seed=0, options={"phase": 1})
    state = None
    for _ in range(3):
        _, state = agent.predict(obs1, state)
    assert state[0] == 1 and state[1] == 3
    past = np.asarray(state[2], dtype=float)
    assert past.shape == (4, 2) and np.count_nonzero(past[:, 0]) == 3  # hold (0), 3 given
    obs2, _ = env.reset(seed=0, options={"phase": 2})
    action, state2 = agent.predict(obs2, state)
    mapped = past @ COMMAND_AT_GRASP.T
    np.testing.assert_array_equal(mapped[:, 0], -past[:, 0])
    law = agent.laws[2]
    want = base.command_to_action(
        law.command(0, 0.0, np.concatenate([np.asarray(obs2[:8], float), mapped.ravel()])), False
    )
    np.testing.assert_array_equal(action, want)
    assert (state2[0], state2[1]) == (2, 1)
    np.testing.assert_array_equal(
        state2[2], np.vstack([mapped[1:], base.action_to_command(want)[None]])
    )
    unmapped = base.command_to_action(
        law.command(0, 0.0, np.concatenate([np.asarray(obs2[:8], float), past.ravel()])), False
    )
    assert not np.array_equal(unmapped, want)


def test_interface_keeps_the_command_the_env_applies_after_float32_rounding():
    """``BrachiationInterface.action``: the kept commands are what the env applies, the action's
    float32 rounding included (reference: ``action_to_command(command_to_action(u))``), not the
    planner's float64 command; the planner's model is fitted on the env's transitions, which
    saw the rounded command. The rounding is real: it moves the command by 2.9e-9 and 9.0e-9
    here."""
    import brachiation_env  # noqa: F401  (registers the ids)
    from agents.brachiation.learning import BrachiationInterface
    from brachiation_env.constants import ENV_ID

    env = gym.make(ENV_ID)
    base = env.unwrapped
    iface = BrachiationInterface(env, 1, 2)
    iface.reset_options()
    obs, info = env.reset(seed=0, options={"phase": 1})
    hold = iface.state(obs, info)[8:].reshape(2, 2)[1].copy()
    u = np.array([0.123456789012345, 0.987654321098765])
    a = iface.action(u, False)
    applied = base.action_to_command(a)
    assert a.dtype == np.float32 and 0.0 < np.max(np.abs(applied - u)) < 1e-6
    kept = iface.state(obs, info)[8:].reshape(2, 2)
    np.testing.assert_array_equal(kept[0], hold)
    np.testing.assert_array_equal(kept[1], applied)


class _Diverging:
    """A model whose every rollout is NaN: a learned model far from its data."""

    n_x, n_u = 16, 2

    def f(self, x, u):
        return np.full(np.shape(x), np.nan)

    def f_x(self, x, u):
        return np.full((*np.shape(x), 16), np.nan)

    def f_u(self, x, u):
        return np.full((*np.shape(x), 2), np.nan)

    def linearize(self, x, u):
        return self.f(x, u), self.f_x(x, u), self.f_u(x, u)


def test_planner_runs_the_previous_plan_again_where_the_model_diverges_from_every_start():
    """``BrachiationPlanner.plan`` on a model whose rollout is NaN from the warm start and the
    cold guesses: no plan has a finite J, so the loop is given the previous plan again
    (reference: ``FeedbackPlan.from_result(warm)``, its J), whose episode teaches the model
    where it is wrong; the plan's info says a cold restart was tried."""
    import dataclasses

    from agents.brachiation.learning import BrachiationPlanner, LearningSettings

    s = dataclasses.replace(LearningSettings(), ilqr=ILQRSettings(max_iter=3, warn=False))
    bp = BrachiationPlanner(1, settings=s)
    first = bp.plan(None, None, None)
    assert math.isfinite(first.cost)
    again = bp.plan(_Diverging(), None, first.warm)
    assert again.warm is first.warm
    assert again.cost == first.cost and again.info["cold_restart"] is True
    np.testing.assert_array_equal(again.law.u[0], first.law.u[0])
    np.testing.assert_array_equal(again.law.L[0], first.law.L[0])
