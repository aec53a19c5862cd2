"""iLQG-LD on the multi-phase movement (:mod:`agents.brachiation.movement`) and the range sweep
summary of ``brachiation reproduce``."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.brachiation.executor import Execution, GraspEvent
from agents.brachiation.learning import make_composite
from agents.brachiation.movement import (
    MovementSettings,
    movement_problem,
    phase_transitions,
)
from agents.brachiation.problem import multi_phase_problem
from agents.learning.composite import StepResidualDynamics
from brachiation_env.params import nominal_params


def _execution() -> Execution:
    """Phase 0: 3 steps then a grasp (pre-grasp sample, no command); phase 1: 2 steps, final."""
    nan = np.full(2, np.nan)
    x = np.arange(8 * 8, dtype=float).reshape(8, 8)
    u = np.array([[0, 0], [1, 1], [2, 2], nan, [3, 3], [4, 4], [5, 5], nan], dtype=float)
    t = np.array([0.0, 0.01, 0.02, 0.03, 0.03, 0.04, 0.05, 0.06])
    # sample 3: phase 0's pre-grasp state; sample 4: post-transition state, phase 1
    phase = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    g = GraspEvent(0, 0.03, 0.001, True, 3)
    return Execution(t, x, u, phase, [g], np.zeros(6), completed=False)


def test_phase_transitions_split_by_phase_and_skip_the_grasp():
    """Transitions pair consecutive samples of one phase with a finite command: phase 0 has
    samples 0→1, 1→2, 2→3 (the last into the pre-grasp state), phase 1 has 4→5, 5→6, 6→7; the
    pre-grasp→post-transition pair (3→4, no command, frame change) is not a transition."""
    ex = _execution()
    (x0, u0, n0), (x1, u1, n1), (x2, _, _) = phase_transitions(ex, 3)
    np.testing.assert_array_equal(x0, ex.x[[0, 1, 2]])
    np.testing.assert_array_equal(n0, ex.x[[1, 2, 3]])
    np.testing.assert_array_equal(u0, ex.u[[0, 1, 2]])
    np.testing.assert_array_equal(x1, ex.x[[4, 5, 6]])
    np.testing.assert_array_equal(n1, ex.x[[5, 6, 7]])
    np.testing.assert_array_equal(u1, ex.u[[4, 5, 6]])
    assert x2.shape == (0, 8)


def test_movement_problem_plans_each_phase_on_its_model():
    """Eq. (9) on learned models: phase j's dynamics is composites[j]; the switches, costs,
    horizons and start are the nominal movement's; the subsystem of each composite matches."""
    nominal = multi_phase_problem(nominal_params())
    comps = [make_composite(j) for j in range(nominal.n_phases)]
    prob = movement_problem(comps)
    assert all(ph.dynamics is c for ph, c in zip(prob.phases, comps, strict=True))
    assert all(isinstance(ph.dynamics, StepResidualDynamics) for ph in prob.phases)
    assert prob.n_steps == nominal.n_steps
    assert [s.name for s in prob.switches] == [s.name for s in nominal.switches]
    for a, b in zip(prob.switches, nominal.switches, strict=True):
        np.testing.assert_array_equal(a.via_cost.y_target, b.via_cost.y_target)
    # the recipe's models keep the last commands: the start is the nominal one, then the
    # command that holds its servos (0, 0) once per kept command
    h = (comps[0].n_x - 8) // 2
    np.testing.assert_array_equal(prob.x0, np.concatenate([nominal.x0, np.zeros(2 * h)]))
    for ph, nom in zip(prob.phases, nominal.phases, strict=True):
        assert ph.dynamics.nominal.params == nom.dynamics.params
    with pytest.raises(ValueError, match="need 3 phase models, got 2"):
        movement_problem(comps[:2])


def test_movement_settings_validation():
    with pytest.raises(ValueError, match="max_episodes"):
        MovementSettings(max_episodes=-1)
    with pytest.raises(ValueError, match="goal"):
        MovementSettings(goal=math.inf)


def _sweep_results(recovered: dict[tuple[str, float], bool]) -> dict:
    out = {}
    for (task, dm), ok in recovered.items():
        d = 0.01 if ok else 0.2
        out[f"sweep/{task}{dm:+.2f}"] = {
            "episodes": [
                {"kind": "pre-training", "final_distance_m": {"1": 0.3}},
                {"kind": "ilqg-ld", "final_distance_m": {"1": 0.1}},
                {"kind": "ilqg-ld", "final_distance_m": {"1": d}},
            ],
            "phases": [{"ilqgld_episodes": 2}],
            "final_distance_m": d,
            "env_steps": 100,
        }
    return out


def test_sweep_summary_widest_interval_recovered_in_every_phase():
    """The widest Δm interval around 0 in which every phase recovered: a failure of one phase
    at −0.40 and of another at +0.60 bound it to [−0.35, +0.55]; episodes needed = the first
    iLQG-LD episode within ε_T (here the second)."""
    from experiments.reproduce import (
        SWEEP_MASS_CHANGES,
        SWEEP_TASKS,
        ReproduceConfig,
        sweep_summary,
    )

    rec = {(t, dm): True for t in SWEEP_TASKS for dm in SWEEP_MASS_CHANGES}
    rec[("swing-up", -0.40)] = False
    rec[("brachiation-2", 0.60)] = False
    rec[("brachiation-1", 0.50)] = True
    summary = sweep_summary(ReproduceConfig(), _sweep_results(rec))
    assert summary["widest"] == (-0.35, 0.55)
    assert len(summary["rows"]) == 3 * 21
    row = next(
        r for r in summary["rows"] if r["task"] == "brachiation-1" and r["mass_change"] == 0.0
    )
    assert row["recovered"] and row["episodes_needed"] == 2
    rec[("brachiation-1", 0.0)] = False  # no recovery at the centre: no interval
    assert sweep_summary(ReproduceConfig(), _sweep_results(rec))["widest"] == (None, None)


def test_sweep_grid_is_the_issues():
    """Δm from −0.40 to +0.60 kg in 0.05-kg steps, on every phase."""
    from experiments.reproduce import SWEEP_MASS_CHANGES, SWEEP_TASKS, ReproduceConfig

    assert SWEEP_MASS_CHANGES[0] == -0.40 and SWEEP_MASS_CHANGES[-1] == 0.60
    np.testing.assert_allclose(np.diff(SWEEP_MASS_CHANGES), 0.05, atol=1e-12)
    assert SWEEP_TASKS == ("swing-up", "brachiation-1", "brachiation-2")
    names = [e.name for e in ReproduceConfig().experiments]
    from experiments.discrepancies import KINDS

    # 6 experiments of the paper, one per kind beyond it, the 63-run sweep
    assert len(names) == len(set(names)) == 6 + len(KINDS) + 63


@pytest.mark.slow
def test_learn_multi_runs_the_movement_and_the_agent_replays_it(tmp_path):
    """``learn --task multi`` on a tiny budget: per-phase learning at the movement's horizons,
    then multi-phase episodes; the records add up, and the saved agent's ``predict`` run
    through reset/step reproduces the final movement's grasp distances (deterministic env)."""
    import dataclasses

    import gymnasium as gym

    from agents.brachiation.learning import ILQGLDAgent, LearningSettings
    from experiments.learn import LearnConfig, run_learn
    from experiments.records import read_npz

    s = LearningSettings()
    s = dataclasses.replace(
        s, loop=dataclasses.replace(s.loop, n_pretrain=1, n_noisy=1, max_episodes=1),
        pretrain_passes=2, episode_passes=1,
    )  # fmt: skip
    cfg = LearnConfig(
        task="multi", settings=s, evaluate=False, progress=False,
        movement=MovementSettings(max_episodes=2, patience=0),
    )  # fmt: skip
    r = run_learn(cfg, tmp_path)
    kinds = [e["kind"] for e in r["episodes"]]
    assert kinds.count("multi-phase") == r["movement"]["episodes"] >= 1
    assert [p["n_steps"] for p in r["phases"]] == [400, 70, 70]  # the movement's horizons
    assert r["env_steps"] == sum(e["env_steps"] for e in r["episodes"])
    m = r["movement"]
    assert len(m["J_phase_inits"]) == 3 and m["J_multi"] > 0 and m["J_multi_env"] > 0
    traj = read_npz(tmp_path / "trajectory.npz")
    assert set(np.unique(traj["phase"])) <= {0, 1, 2}
    for f in ("learning.png", "phase0.png", "movement.png", "movement.gif"):
        assert (tmp_path / f).stat().st_size > 1000, f
    env = gym.make(r["config"]["env_id"], plant=r["config"]["plant_spec"])
    agent = ILQGLDAgent.load(tmp_path / "agent", env)
    env = agent.env
    obs, _ = env.reset(options={"phase": 0})
    state, start, dists = None, True, []
    for _ in range(1000):
        action, state = agent.predict(obs, state, episode_start=start)
        start = False
        obs, _, term, trunc, info = env.step(action)
        if info.get("grasp", "none") != "none":  # a commanded grasp (success or miss)
            dists.append(info["grasp_distance"])
        if term or trunc or info.get("grasp") == "missed":  # the executor stops at a miss too
            break
    np.testing.assert_allclose(dists, m["grasp_distances_m"], atol=1e-9)


# --- phase_transitions: a phase change or a non-finite state is no transition


def test_phase_transitions_skip_a_phase_change_with_a_command_and_non_finite_states():
    """The docstring's rule, case by case: consecutive samples of one phase with a finite
    command and finite states. Here sample 3's command is finite but sample 4 is another
    phase (no transition), and sample 6 is not finite (5→6 and 6→7 are no transitions)."""
    x = np.arange(8 * 8, dtype=float).reshape(8, 8)
    x[6, 2] = np.nan
    u = np.arange(16, dtype=float).reshape(8, 2)
    phase = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    ex = Execution(np.arange(8) * 0.01, x, u, phase, [], np.zeros(7))
    (x0, u0, n0), (x1, u1, n1) = phase_transitions(ex, 2)
    np.testing.assert_array_equal(x0, x[[0, 1, 2]])
    np.testing.assert_array_equal(n0, x[[1, 2, 3]])
    np.testing.assert_array_equal(u0, u[[0, 1, 2]])
    np.testing.assert_array_equal(x1, x[[4]])
    np.testing.assert_array_equal(n1, x[[5]])
    np.testing.assert_array_equal(u1, u[[4]])


# --- learn_movement: the loop on scripted executions (planner and executor replaced)


def _scripted_execution(grasps):
    """Phases ``0..len(grasps)-1`` reached, 3 steps each then a pre-grasp sample (no command);
    ``grasps``: ``(distance, success)`` of each grasp."""
    n = 4 * len(grasps)
    u = np.ones((n, 2))
    u[3::4] = np.nan
    ph = np.repeat(np.arange(len(grasps)), 4)
    ev = [GraspEvent(j, 0.03 * (j + 1), d, ok, 4 * j + 3) for j, (d, ok) in enumerate(grasps)]
    return Execution(np.arange(n) * 0.01, np.zeros((n, 16)), u, ph, ev, -np.ones(n - 1))


class _Learner:
    def __init__(self, comp, j, log):
        self.comp, self.j, self.log = comp, j, log

    def model(self):
        return self.comp

    def prediction_nmse(self, x, u, xn, dt):
        self.log.append(("nmse", self.j, len(x), dt))
        return 0.1 * (self.j + 1)

    def add(self, x, u, xn, dt, passes):
        self.log.append(("add", self.j, len(x), dt, passes))

    def n_rfs(self):
        return [self.j, 1]


def _scripted_loop(monkeypatch, script, settings, seed=4, initial=None):
    """``learn_movement`` with the planner, solver and executor replaced by recorders: plan k
    is the k-th made, episode e runs ``script[e]``."""
    import types

    import agents.brachiation.movement as mv

    comps = [make_composite(j) for j in range(3)]
    problem = movement_problem(comps)
    rec: dict = {"log": [], "exec": [], "inits": None}

    def result(k):
        return types.SimpleNamespace(
            k=k, problem=types.SimpleNamespace(n_steps=[400, 70, 70]), dt=[0.01, 0.01, 0.02],
            cost=float(k), cost_terms={"k": float(k)},
        )  # fmt: skip

    made = []

    def fake_optimise(prob, init, s):
        rec["inits"] = init
        made.append(mv.Plan(prob, result(len(made))))
        return made[-1]

    def fake_solve(prob, res, s):
        return result(len(made) + len(rec["exec"]) * 100)

    def fake_execute(env, law, seed, options):
        rec["exec"].append((law, seed, options))
        return _scripted_execution(script[len(rec["exec"]) - 1])

    monkeypatch.setattr(mv, "optimise_plan", fake_optimise)
    monkeypatch.setattr(mv, "solve", fake_solve)
    monkeypatch.setattr(mv, "execute_plan", fake_execute)
    monkeypatch.setattr(mv, "final_distances", lambda prob, res: [0.0, 0.0, 0.0])
    monkeypatch.setattr(mv, "FeedbackPlan", types.SimpleNamespace(from_result=lambda r: r.k))
    env = types.SimpleNamespace(unwrapped=types.SimpleNamespace(dt=0.01))
    learners = [_Learner(c, j, rec["log"]) for j, c in enumerate(comps)]
    if initial is None:
        initial = [np.zeros((ph.n_steps, 2)) for ph in problem.phases]
    out = mv.learn_movement(env, learners, initial, [1.0, 2.0, 3.0], settings=settings, seed=seed)
    return out, rec, problem


def test_learn_movement_stops_at_the_goal_after_a_non_holding_and_an_unfinished_episode(
    monkeypatch,
):
    """Hand-traced: episode 0 grasps everything but 50 mm > ε_T (not converged: no stop by
    patience 1 although episode 1 is no better); episode 1 misses phase 2's grasp (its
    distance nan → inf); episode 2 meets the 2-mm goal. Records, plans, seeds, data and passes."""
    script = [
        [(0.01, True), (0.01, True), (0.05, True)],
        [(0.03, True), (0.02, True), (np.nan, False)],
        [(0.001, True), (0.0015, True), (0.001, True)],
    ]
    s = MovementSettings(max_episodes=5, patience=1, episode_passes=7)
    out, rec, problem = _scripted_loop(monkeypatch, script, s)
    assert [len(out.episodes), out.reason, out.converged] == [3, "goal", True]
    assert out.first.result.k == 0 and out.best.result.k == 201
    assert [law for law, _, _ in rec["exec"]] == [0, 101, 201]  # the re-plans warm-start
    assert all(sd == 4 and opt == {"phase": 0} for _, sd, opt in rec["exec"])
    e0, e1, e2 = out.episodes
    assert e0.final_distance_m == [0.01, 0.01, 0.05] and e0.holds and e0.worst == 0.05
    assert e1.final_distance_m == [0.03, 0.02, math.inf] and e1.grasped == [True, True, False]
    assert out.best_error == 0.0015 and out.env_steps == 3 * 11
    np.testing.assert_allclose(e2.durations_s, [4.0, 0.7, 1.4], rtol=1e-15)
    np.testing.assert_allclose(e2.switching_times_s, [4.0, 4.7, 6.1], rtol=1e-14)
    assert e0.model_nmse == pytest.approx([0.1, 0.2, 0.3]) and e0.receptive_fields[2] == [2, 1]
    # each episode: every phase's nMSE on its 3 transitions, then training on them (7 passes)
    per_episode = [("nmse", j, 3, 0.01) for j in range(3)] + [
        ("add", j, 3, 0.01, 7) for j in range(3)
    ]
    assert rec["log"] == per_episode * 3
    assert out.single_costs == [1.0, 2.0, 3.0]


def test_learn_movement_runs_one_episode_and_keeps_it_even_if_no_grasp_was_reached(monkeypatch):
    """``max_episodes`` 0 still runs the first plan; an episode that reached no grasp
    (worst inf, never a new best) is the best there is."""
    out, rec, _ = _scripted_loop(
        monkeypatch, [[(0.2, False)]], MovementSettings(max_episodes=0, patience=0)
    )
    assert len(out.episodes) == 1 and out.best is out.first and not out.converged
    assert out.episodes[0].worst == math.inf and out.best_error == 0.2
    # phases 1, 2 never ran: no nMSE (nan) and nothing to train on
    np.testing.assert_array_equal(out.episodes[0].model_nmse, [0.1, np.nan, np.nan])
    assert rec["log"] == [("nmse", 0, 3, 0.01), ("add", 0, 3, 0.01, 5)]


def test_learn_movement_clips_and_checks_the_initial_controls(monkeypatch):
    """Initial commands outside the box are clipped to it (reference: np.clip on the problem's
    bounds); a wrong horizon is refused."""
    comps = [make_composite(j) for j in range(3)]
    problem = movement_problem(comps)
    rng = np.random.default_rng(0)
    init = [rng.uniform(-5, 5, (ph.n_steps, 2)) for ph in problem.phases]
    s = MovementSettings(max_episodes=1)
    _, rec, problem = _scripted_loop(monkeypatch, [[(0.001, True)] * 3], s, initial=init)
    for got, u in zip(rec["inits"], init, strict=True):
        np.testing.assert_array_equal(got, np.clip(u, problem.u_min, problem.u_max))
    assert not np.array_equal(rec["inits"][0], init[0])  # the check is not vacuous
    with pytest.raises(ValueError, match=r"initial_controls\[1\] must have shape \(70, 2\)"):
        _scripted_loop(monkeypatch, [], s, initial=[init[0], init[1][:5], init[2]])


def test_movement_settings_refuse_bools_for_counts():
    for name in ("max_episodes", "patience", "episode_passes"):
        with pytest.raises(ValueError, match=f"{name} must be an int >= 0, got True"):
            MovementSettings(**{name: True})


# --- movement_problem: the kept commands through a grasp


def test_movement_grasp_maps_each_kept_command_as_the_env_does():
    """A grasp changes frame: the robot's state by the nominal transition Δ, and each kept
    command (u1, u2) to (−u1, u2) (COMMAND_AT_GRASP, SPEC §5.2; by hand below)."""
    nominal = multi_phase_problem(nominal_params())
    comps = [make_composite(j) for j in range(nominal.n_phases)]
    prob = movement_problem(comps)
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.normal(size=8) * 0.3, [0.5, 0.25, -0.4, 0.1, 0.2, 0.3, -0.6, 0.7]])
    for sw, nom_sw in zip(prob.switches, nominal.switches, strict=True):
        out = sw.transition.Delta(x)
        np.testing.assert_array_equal(out[:8], nom_sw.transition.Delta(x[:8]))
        np.testing.assert_array_equal(out[8:], [-0.5, 0.25, 0.4, 0.1, -0.2, 0.3, 0.6, 0.7])
