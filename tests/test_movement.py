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
