"""SB3 baselines: tasks, helper wrappers, tiny training runs through the command, save/load,
seeding, sweeps (local processes, Ray if installed) and ``brachiation compare``.

Training runs here are a few hundred steps with tiny networks (``--hyperparams``): they check
the plumbing and the bookkeeping, not learning.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("yaml")

import brachiation_env
from agents.baselines.evaluate import load_agent
from agents.baselines.hyperparams import load_hyperparams
from agents.baselines.tasks import GRASP_TOLERANCE_M, PAPER_BARS, make_task_env, task_spec
from agents.baselines.wrappers import PotentialShaping
from agents.jobs import ray_available, run_jobs
from experiments import baseline
from experiments.cli import main as cli_main
from experiments.records import read_json

TINY = {
    # (hyperparameter overrides, timesteps, eval_freq, env steps SB3 actually runs)
    # SAC collects train_freq = 8 steps at a time: 320 = 40 x 8.
    "sac": (
        [
            "learning_starts=100",
            "batch_size=32",
            "buffer_size=2000",
            "policy_kwargs={log_std_init: -3, net_arch: [16, 16]}",
        ],
        320,
        160,
        320,
    ),
    # TQC (sb3-contrib): SAC's settings (its config is SAC's), the same 40 x 8 steps.
    "tqc": (
        [
            "learning_starts=100",
            "batch_size=32",
            "buffer_size=2000",
            "policy_kwargs={log_std_init: -3, net_arch: [16, 16], n_quantiles: 5}",
        ],
        320,
        160,
        320,
    ),
    # TD3 trains after every episode (train_freq [1, episode]): two whole 250-step episodes.
    "td3": (
        ["learning_starts=100", "batch_size=32", "policy_kwargs={net_arch: [16, 16]}"],
        300,
        150,
        500,
    ),
    # PPO: 2 envs x n_steps 64 = 128 steps per rollout, two rollouts.
    "ppo": (
        ["n_envs=2", "n_steps=64", "batch_size=64", "n_epochs=2", "policy_kwargs={net_arch: [16]}"],
        256,
        128,
        256,
    ),
}


def _parse(argv: list[str]) -> argparse.Namespace:
    """Parse like ``brachiation baseline`` (the runner adds ``--seed``)."""
    parser = argparse.ArgumentParser()
    baseline.add_arguments(parser)
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args(argv)


def _tiny_argv(algo: str, seed: int = 0) -> list[str]:
    hp, steps, freq, _ = TINY[algo]
    return [
        "--algo", algo, "--seed", str(seed), "--timesteps", str(steps),
        "--eval-freq", str(freq), "--hyperparams", *hp,
    ]  # fmt: skip


def _run_command(argv: list[str], out: Path, command: str = "baseline") -> None:
    """``brachiation <command> ARGV --out OUT`` through the CLI (exit code 0)."""
    assert cli_main([command, *argv, "--out", str(out)]) == 0


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory) -> dict[str, Path]:
    """One tiny run per algorithm (seed 0), through the command module."""
    root = tmp_path_factory.mktemp("tiny")
    out = {}
    for algo in TINY:
        _run_command(_tiny_argv(algo), root / algo)
        out[algo] = root / algo
    return out


def _replay_on_raw_env(actions: list[np.ndarray]) -> tuple[float, dict]:
    """Return and last info of ``actions`` on the registered env made by hand (no wrappers)."""
    env = gym.make(brachiation_env.ENV_ID, bars=PAPER_BARS[:2], time_limit=2.5)
    env.reset(seed=0, options={"phase": 1})
    total, info = 0.0, {}
    for a in actions:
        _, r, term, trunc, info = env.step(a)
        total += r
        if term or trunc:
            break
    return total, info


# --- tasks and wrappers -----------------------------------------------------------------------


def test_paper_bars_are_the_env_defaults():
    """The tasks cut the env's own default bars (documented in the env's Arguments table)."""
    env = gym.make(brachiation_env.ENV_ID)
    assert env.unwrapped.bars == PAPER_BARS


def test_grasp_tolerance_is_the_envs():
    """``agents.baselines`` may not import ``brachiation_env.hybrid``: its ε_T copy is pinned here
    to the env's grasp tolerance (0.04 m, paper §4.1) and the env's default ``grasp_tolerance``."""
    from brachiation_env.hybrid import GRASP_TOLERANCE

    assert GRASP_TOLERANCE_M == GRASP_TOLERANCE == 0.04
    assert gym.make(brachiation_env.ENV_ID).unwrapped.grasp_tolerance == GRASP_TOLERANCE_M


def test_task_start_distance_and_time_limit_end():
    """Brachiation 1 starts at the ideal grasp posture on the 0.40-m bar, 0.40 + 0.42 m from the
    0.42-m bar (bars at equal height); its episode ends after 2.5 s = 250 steps with the env's
    time-limit truncation (reported as terminated by ``horizon_termination``)."""
    task = task_spec("brachiation", 1)
    env = make_task_env(task, wrappers=["time_observation", "horizon_termination"])
    obs, info = env.reset(seed=0)
    assert info["phase"] == 1
    assert info["distance_to_bar"] == pytest.approx(0.82, abs=1e-9)
    assert obs.shape == (12,) and obs[-1] == 0.0
    a = np.array([0.0, -1.0, -1.0], dtype=np.float32)  # never grasp
    for k in range(1, 251):
        obs, _, term, trunc, info = env.step(a)
        assert obs[-1] == pytest.approx(k / 250)
        if term or trunc:
            break
    assert k == 250 and term and not trunc
    assert info["truncation"] == "time limit"
    assert info["is_success"] is False and info["phases_grasped"] == 0
    assert info["final_distance_m"] == pytest.approx(info["distance_to_bar"])
    assert info["min_distance_m"] <= info["final_distance_m"]


def _near_bar_state(phase: int) -> np.ndarray:
    """A state of ``phase`` (paper bars) whose free gripper is 1 mm short of its bar, at rest."""
    from brachiation_env.hybrid import target_posture
    from brachiation_env.params import true_params

    x = np.zeros(8)
    x[:2] = target_posture(PAPER_BARS[phase] - 0.001, true_params().subsystem(phase % 2 + 1).robot)
    return x


_GRASP = np.array([0.0, 0.0, 1.0], dtype=np.float32)
_NO_GRASP = np.array([0.0, -1.0, -1.0], dtype=np.float32)


def test_one_grasp_of_three_is_no_success_and_min_distance_restarts_at_the_grasp():
    """``multi`` (3 phases) grasps its first bar at step 1, then never again (0.1 s = 10 steps):
    not a success, 1 phase grasped; ``min_distance_m`` is the closest approach to the bar of the
    phase it ended in (TaskEpisode's docstring), computed here from the steps' own infos."""
    task = task_spec("multi", time_limit=0.1)
    env = make_task_env(task)
    env.reset(seed=0, options={"state": _near_bar_state(0)})
    _, _, term, trunc, info = env.step(_GRASP)
    assert info["grasp"] == "success" and info["phase"] == 1 and not (term or trunc)
    first, later = info["grasp_distance"], [info["distance_to_bar"]]
    while not (term or trunc):
        _, _, term, trunc, info = env.step(_NO_GRASP)
        later.append(info["distance_to_bar"])
    assert len(later) == 10 and info["truncation"] == "time limit"
    assert info["is_success"] is False and info["phases_grasped"] == 1
    assert info["grasp_distances_m"] == [first] and 0 < first < GRASP_TOLERANCE_M
    assert info["final_distance_m"] == later[-1]
    assert info["min_distance_m"] == min(later) and min(later) > 0.5  # phase 1's bar, ~0.82 m


def test_a_new_episode_forgets_the_last_episodes_grasps():
    """Episode 1 grasps the bar (success); episode 2 in the same env never grasps: its own
    statistics (0 phases grasped, no success, no grasp distances)."""
    env = make_task_env(task_spec("brachiation", 1, time_limit=0.05))
    env.reset(seed=0, options={"state": _near_bar_state(1)})
    *_, term, _, info = env.step(_GRASP)
    assert term and info["is_success"] is True and info["phases_grasped"] == 1
    assert info["final_distance_m"] == info["min_distance_m"] == info["grasp_distances_m"][0]
    env.reset(seed=0)
    for _ in range(5):
        *_, term, trunc, info = env.step(_NO_GRASP)
    assert trunc and info["is_success"] is False
    assert info["phases_grasped"] == 0 and info["grasp_distances_m"] == []


def test_task_specs_of_the_module_table_and_their_checks():
    """``task_spec`` against the module docstring's table (phases, bars, horizon), the labels
    (``"brachiation1"``, ``"brachiation2"``) and the refusals: a brachiation's phase outside
    [1, 2], a first phase beyond the bars."""
    from agents.baselines.tasks import TaskSpec

    for name, phase, first, bars, horizon, label in (
        ("swing-up", 1, 0, (0.40,), 4.5, "swing-up"),
        ("brachiation", 1, 1, (0.40, 0.42), 2.5, "brachiation1"),
        ("brachiation", 2, 2, (0.40, 0.42, 0.46), 2.5, "brachiation2"),
        ("multi", 1, 0, (0.40, 0.42, 0.46), 6.0, "multi"),
    ):
        t = task_spec(name, phase)
        assert (t.first_phase, t.bars, t.time_limit, t.label) == (first, bars, horizon, label)
        assert t.n_phases == len(bars) - first
    for phase in (0, 3, True):
        with pytest.raises(ValueError, match=r"phase must be an int in \[1, 2\]"):
            task_spec("brachiation", phase)
    with pytest.raises(ValueError, match=r"first_phase must be in \[0, 2\]"):
        TaskSpec("multi", 3, PAPER_BARS, 6.0)


def test_a_task_of_another_dt_makes_its_env_with_that_dt():
    """``TaskSpec.env_kwargs`` passes ``dt``: a task at dt = 0.02 s and 1 s horizon is an env
    of dt 0.02 s and 50 steps (reference: the spec's own ``max_steps``)."""
    from agents.baselines.tasks import TaskSpec

    task = TaskSpec("swing-up", 0, (0.40,), 1.0, dt=0.02)
    env = make_task_env(task)
    assert (env.unwrapped.dt, env.unwrapped.max_steps, task.max_steps) == (0.02, 50, 50)


def test_min_distance_counts_the_start_of_the_episode():
    """``TaskEpisode``: the closest approach includes the reset's distance. Started at rest
    with the free gripper on the 0.42-m bar and never grasping, the robot falls away from it,
    so over 5 steps the closest approach is the start's own distance (reference: the reset's
    info)."""
    from brachiation_env.hybrid import target_posture
    from brachiation_env.params import true_params

    x = np.zeros(8)
    x[:2] = target_posture(PAPER_BARS[1], true_params().subsystem(2).robot)
    env = make_task_env(task_spec("brachiation", 1, time_limit=0.05))
    _, info0 = env.reset(seed=0, options={"state": x})
    dists = []
    for _ in range(5):
        *_, trunc, info = env.step(_NO_GRASP)
        dists.append(info["distance_to_bar"])
    assert trunc and min(dists) > info0["distance_to_bar"]
    assert info["min_distance_m"] == info0["distance_to_bar"] < 1e-12


def test_task_episode_snapshot_round_trip_keeps_each_statistic():
    """``TaskEpisode.restore`` of a ``snapshot``: the closest and the last distance and the
    grasp distances come back in their own places (reference: the values restored)."""
    from agents.baselines.tasks import TaskEpisode

    task = task_spec("brachiation", 1)
    te = TaskEpisode(gym.make(brachiation_env.ENV_ID, **task.env_kwargs()), task)
    te.reset(seed=0)
    te.restore({"min": 0.25, "last": 0.75, "grasps": [0.01]})
    assert te.snapshot() == {"min": 0.25, "last": 0.75, "grasps": [0.01]}


def test_the_monitor_records_the_episode_statistics(tmp_path):
    """``make_task_env``: SB3's Monitor logs :data:`EPISODE_KEYS` with each episode (its
    ``info["episode"]`` and its CSV columns), what the training curves read."""
    from agents.baselines.tasks import EPISODE_KEYS

    env = make_task_env(
        task_spec("brachiation", 1, time_limit=0.02), monitor_file=str(tmp_path / "m")
    )
    env.reset(seed=0)
    env.step(_NO_GRASP)
    *_, trunc, info = env.step(_NO_GRASP)
    assert trunc and all(info["episode"][k] == info[k] for k in EPISODE_KEYS)
    env.close()
    header = (tmp_path / "m.monitor.csv").read_text().splitlines()[1].split(",")
    assert header == ["r", "l", "t", *EPISODE_KEYS]


def test_a_horizon_that_is_not_a_whole_float_quotient_rounds_to_its_steps():
    """0.29 s / 0.01 s is 28.999999999999996 in floating point: 29 steps, the env's own count
    (``int(round(time_limit / dt))``), so the time entry is k / 29 and reaches 1 at the end."""
    assert 0.29 / 0.01 < 29  # what makes the rounding matter
    task = task_spec("brachiation", 1, time_limit=0.29)
    env = make_task_env(task, wrappers=["time_observation"])
    assert task.max_steps == env.unwrapped.max_steps == 29
    env.reset(seed=0)
    for k in range(1, 30):
        obs, _, term, trunc, info = env.step(_NO_GRASP)
        assert obs[-1] == pytest.approx(k / 29, rel=1e-6)
    assert trunc and info["truncation"] == "time limit"


def test_horizon_termination_converts_only_the_envs_own_time_limit():
    """The env's time limit (``info["truncation"] == "time limit"``) becomes a termination; a
    Gymnasium ``TimeLimit`` cut (here 3 steps, before the env's 5) stays a truncation."""
    from agents.baselines.wrappers import HorizonTermination

    own = HorizonTermination(gym.make(brachiation_env.ENV_ID, time_limit=0.03))
    cut = HorizonTermination(gym.make(brachiation_env.ENV_ID, time_limit=0.05, max_episode_steps=3))
    for env, ends in ((own, (True, False)), (cut, (False, True))):
        env.reset(seed=0)
        for _ in range(3):
            _, _, term, trunc, info = env.step(_NO_GRASP)
        assert (term, trunc) == ends
    assert "truncation" not in info  # the cut is Gymnasium's, not the env's


@pytest.mark.parametrize("gamma", [1.0, 0.99])
def test_potential_shaping_changes_every_return_by_minus_phi0(gamma, rng):
    """Ng et al. (1999): with Φ(end) = 0, Σ γᵗ r'ₜ = Σ γᵗ rₜ − Φ(s₀) for any action sequence;
    Φ(s₀) = −scale · 0.82 m here (start distance of brachiation 1, no later phases)."""
    task = task_spec("brachiation", 1)
    env = PotentialShaping(make_task_env(task), task, gamma=gamma, scale=1000.0)
    env.reset(seed=0)
    raw = shaped = 0.0
    for t in range(task.max_steps):
        a = rng.uniform(-1, 1, 3).astype(np.float32)
        _, r, term, trunc, info = env.step(a)
        shaped += gamma**t * r
        raw += gamma**t * (r - info["shaping"])
        if term or trunc:
            break
    assert shaped - raw == pytest.approx(1000.0 * 0.82, rel=1e-9)


def test_potential_does_not_jump_at_a_grasp():
    """In the multi-phase task Φ adds the later phases' start distances (b_{k-1} + b_k), which
    after re-seating is exactly the new phase's distance: Φ is continuous through a grasp."""
    task = task_spec("multi")
    env = PotentialShaping(make_task_env(task), task, gamma=1.0)
    rest = env._rest
    assert rest == pytest.approx([0.82 + 0.88, 0.88, 0.0])


def test_potential_at_an_intermediate_grasp_is_the_next_phases_not_zero():
    """Only the episode's end has Φ = 0: a grasp of the first of three bars shapes by
    γΦ(s′) − Φ(s) with Φ = −1000 · (d + rest) on each side (rest 1.70 m before, 0.88 m after,
    the later phases' b_{k−1} + b_k); Φ itself does not jump (< 10 of its ~1700: the re-seated
    start is b₀ + b₁ = 0.82 m from the next bar), so γ = 0.99 shapes by about −0.01 Φ."""
    task = task_spec("multi", time_limit=0.1)
    env = PotentialShaping(make_task_env(task), task, gamma=0.99, scale=1000.0)
    _, info0 = env.reset(seed=0, options={"state": _near_bar_state(0)})
    *_, term, trunc, info = env.step(_GRASP)
    assert info["grasp"] == "success" and info["phase"] == 1 and not (term or trunc)
    phi0 = -1000.0 * (info0["distance_to_bar"] + (0.40 + 0.42) + (0.42 + 0.46))
    phi1 = -1000.0 * (info["distance_to_bar"] + (0.42 + 0.46))
    assert info["shaping"] == pytest.approx(0.99 * phi1 - phi0, rel=1e-9)
    assert abs(phi1 - phi0) < 10.0


def test_a_time_observation_horizon_shorter_than_the_episode_stays_at_one():
    """``max_steps`` given shorter than the env's episode (2 of its 5 steps): the time entry
    is min(1, k / 2), i.e. 0.5 then 1.0 for the rest of the episode, never above the
    observation space's upper bound 1 (the wrapper's docstring: "at most 1")."""
    from agents.baselines.wrappers import TimeObservation

    env = TimeObservation(gym.make(brachiation_env.ENV_ID, time_limit=0.05), max_steps=2)
    env.reset(seed=0)
    seen = []
    for _ in range(5):
        obs, _, term, trunc, _ = env.step(_NO_GRASP)
        seen.append(float(obs[-1]))
        assert obs[-1] <= env.observation_space.high[-1]
    assert seen == [0.5, 1.0, 1.0, 1.0, 1.0] and trunc and not term


@pytest.mark.parametrize("gamma", [None, 0.0, -0.5, 1.01, 1.5])
def test_potential_shaping_refuses_a_discount_outside_zero_one(gamma):
    """γ is a discount factor in (0, 1] (the class's ``ValueError``); γ > 1 would make the
    shaped return differ from the env's by a policy-dependent amount, not −Φ(s₀)."""
    task = task_spec("brachiation", 1)
    with pytest.raises(ValueError, match="gamma"):
        PotentialShaping(make_task_env(task), task, gamma=gamma)


@pytest.mark.parametrize("max_steps", [0, -1, 2.5, True])
def test_time_observation_refuses_a_horizon_that_is_not_a_positive_int(max_steps):
    """``max_steps`` is a step count >= 1 (the class's ``ValueError``): 0 would divide by zero
    at the first observation, a float or bool is no count."""
    from agents.baselines.wrappers import TimeObservation

    with pytest.raises(ValueError, match="max_steps"):
        TimeObservation(gym.make(brachiation_env.ENV_ID, time_limit=0.05), max_steps=max_steps)


def test_summary_of_a_non_finite_mean_is_the_largest_float():
    """``summarise_episodes``: means by hand over two records (J 1 and 3 → 2; successes 1 of
    2 → 0.5); a non-finite mean (an episode with J = inf, a diverged run) becomes the largest
    finite float, so the summary stays finite (JSON) and ranks that run last."""
    from agents.baselines.evaluate import summarise_episodes

    def rec(J, ok, d):
        return {"J": J, "length": 5, "is_success": ok, "final_distance_m": d,
                "min_distance_m": d, "phases_grasped": int(ok), "grasp_distances_m": []}  # fmt: skip

    s = summarise_episodes([rec(1.0, True, 0.01), rec(3.0, False, 0.03)], 10)
    assert (s.episodes, s.J, s.success_rate, s.env_steps) == (2, 2.0, 0.5, 10)
    assert s.final_distance_m == pytest.approx(0.02, abs=1e-15)
    s = summarise_episodes([rec(1.0, False, 0.5), rec(math.inf, False, math.nan)], 10)
    assert s.J == s.final_distance_m == s.min_distance_m == np.finfo(float).max
    assert s.success_rate == 0.0
    with pytest.raises(ValueError, match="no finished episode"):
        summarise_episodes([], 0)


def test_algo_class_maps_each_name_to_its_library_class():
    """``algo_class``'s docstring: ``"ppo"``, ``"sac"``, ``"td3"`` are stable-baselines3's PPO,
    SAC, TD3 and ``"tqc"`` is sb3-contrib's TQC (reference: the libraries' own classes; the
    training and the loader both go through it, so a swapped class trains and reloads
    consistently and only this check sees it); other names are refused."""
    from sb3_contrib import TQC
    from stable_baselines3 import PPO, SAC, TD3

    from agents.baselines.evaluate import ALGO_NAMES, algo_class

    want = {"ppo": PPO, "sac": SAC, "td3": TD3, "tqc": TQC}
    assert set(want) == set(ALGO_NAMES)
    for name, cls in want.items():
        assert algo_class(name) is cls
    with pytest.raises(ValueError, match="algo must be one of"):
        algo_class("a2c")


def test_agent_spec_survives_its_json_round_trip_field_by_field():
    """``AgentSpec.from_dict`` is the inverse of ``to_dict`` (its docstring), through JSON as
    ``agent.json`` stores it: every field set away from its default (a Δm, helpers, the
    normalisation, a plant spec) comes back equal; reference, the spec itself."""
    from agents.baselines.evaluate import AgentSpec

    spec = AgentSpec(
        algo="td3",
        task=task_spec("brachiation", 2, time_limit=1.5),
        model="nominal",
        mass_change=-0.3,
        env_wrapper=["time_observation", {"potential_shaping": {"gamma": 0.99}}],
        normalize={"norm_obs": True, "norm_reward": False},
        plant={"base": "true", "delay_steps": 1},
    )
    back = AgentSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert back == spec and back.task.bars == (0.40, 0.42, 0.46)
    assert AgentSpec.from_dict(AgentSpec("sac", task_spec("multi")).to_dict()).mass_change is None


@pytest.mark.parametrize("vec_env", ["dummy", "batched"])
def test_make_vec_env_gives_the_true_plant_its_mass_change_and_the_nominal_none(vec_env):
    """``make_vec_env``: the spec's Δm is the true plant's (``AgentSpec``: "Δm [kg] of the true
    plant"); the ``model="nominal"`` override (fine-tuning from the nominal model) builds the
    nominal env without it. Reference: the envs' own ``mass_change`` (Δm given, or 0.0 for
    the nominal base, ``BrachiationEnv.__init__``)."""
    from agents.baselines.evaluate import AgentSpec, make_vec_env

    def inner(venv):
        return venv.venv.envs[0] if vec_env == "batched" else venv.envs[0].unwrapped

    spec = AgentSpec("sac", task_spec("brachiation", 1), mass_change=-0.3)
    for model, dm in ((None, -0.3), ("true", -0.3), ("nominal", 0.0)):
        venv = make_vec_env(spec, 2, model=model, vec_env=vec_env)
        assert [inner(venv).mass_change, venv.num_envs] == [dm, 2]
        venv.close()


def test_make_vec_env_writes_one_monitor_file_per_env(tmp_path):
    """``monitor_dir``: each of the ``n_envs`` copies logs to its own SB3 Monitor CSV
    (``env{i}.monitor.csv``), so no env overwrites another's episodes; reference, SB3's
    Monitor file naming (``<prefix>.monitor.csv``)."""
    from agents.baselines.evaluate import AgentSpec, make_vec_env

    venv = make_vec_env(AgentSpec("sac", task_spec("brachiation", 1)), 3, monitor_dir=tmp_path)
    venv.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"env{i}.monitor.csv" for i in range(3)]


@pytest.mark.parametrize("n", [0, -1, True, 1.0])
def test_evaluate_agent_refuses_a_count_that_is_not_an_int_of_at_least_one(n):
    """``evaluate_agent``: ``n_episodes`` must be an int >= 1 (its docstring and check), refused
    before any model or env is touched (here: none is given)."""
    from agents.baselines.evaluate import evaluate_agent

    with pytest.raises(ValueError, match=rf"n_episodes must be an int >= 1, got {n!r}$"):
        evaluate_agent(None, None, n)


def test_summary_means_each_distance_of_its_own_key():
    """``summarise_episodes``: ``final_distance_m`` and ``min_distance_m`` are the means of
    their own keys (``Evaluation``'s docstring), by hand: finals 0.3 and 0.5 → 0.4, closest
    approaches 0.1 and 0.2 → 0.15; lengths are not summed here (``env_steps`` is given)."""
    from agents.baselines.evaluate import summarise_episodes

    recs = [
        {"J": 2.0, "length": 7, "is_success": False, "final_distance_m": f,
         "min_distance_m": m, "phases_grasped": 0, "grasp_distances_m": []}
        for f, m in ((0.3, 0.1), (0.5, 0.2))
    ]  # fmt: skip
    s = summarise_episodes(recs, 14)
    assert s.final_distance_m == pytest.approx(0.4, abs=1e-15)
    assert s.min_distance_m == pytest.approx(0.15, abs=1e-15)
    assert (s.J, s.env_steps, s.per_episode) == (2.0, 14, recs)


def test_normalization_statistics_round_trip_and_are_checked(tmp_path):
    """``save_normalization`` → ``load_normalization``: every statistic and setting comes back
    as set (reference: the values set here by hand, including ``gamma`` = 1, the closed end of
    (0, 1]); an evaluation env (``training=False``) returns raw rewards (``norm_reward`` off),
    a fine-tuning one keeps the saved flag; a negative variance is refused."""
    from stable_baselines3.common.vec_env import VecNormalize

    from agents.artifacts import ArtifactError
    from agents.baselines.evaluate import (
        AgentSpec,
        load_normalization,
        make_vec_env,
        save_normalization,
    )

    spec = AgentSpec("sac", task_spec("brachiation", 1))
    vn = VecNormalize(make_vec_env(spec), gamma=1.0, epsilon=1e-6, clip_obs=7.0, clip_reward=3.0)
    vn.obs_rms.mean, vn.obs_rms.var, vn.obs_rms.count = np.arange(11.0), np.arange(1.0, 12.0), 5.0
    vn.ret_rms.mean, vn.ret_rms.var, vn.ret_rms.count = np.array(-2.0), np.array(4.0), 9.0
    path = tmp_path / "vecnormalize.npz"
    save_normalization(vn, path)
    for training in (False, True):
        got = load_normalization(path, make_vec_env(spec), training)
        np.testing.assert_array_equal(got.obs_rms.mean, np.arange(11.0))
        np.testing.assert_array_equal(got.obs_rms.var, np.arange(1.0, 12.0))
        assert (got.obs_rms.count, got.ret_rms.count) == (5.0, 9.0)
        assert (float(got.ret_rms.mean), float(got.ret_rms.var)) == (-2.0, 4.0)
        assert (got.gamma, got.epsilon, got.clip_obs, got.clip_reward) == (1.0, 1e-6, 7.0, 3.0)
        assert (got.training, got.norm_obs, got.norm_reward) == (training, True, training)
    data = dict(np.load(path))
    data["obs_var"] = np.r_[-1.0, np.ones(10)]
    np.savez(path, **data)
    with pytest.raises(ArtifactError, match="variances must be >= 0"):
        load_normalization(path, make_vec_env(spec))


def test_agent_folder_prefers_the_given_folder_when_it_holds_the_agent(tmp_path):
    """``agent_folder``: ``path`` itself if it holds ``agent.json``, else its ``agent/`` if that
    does, else ``path`` (its docstring); reference, the three layouts built here."""
    from agents.baselines.evaluate import agent_folder

    (tmp_path / "agent").mkdir()
    assert agent_folder(tmp_path) == tmp_path  # neither holds one
    (tmp_path / "agent" / "agent.json").write_text("{}")
    assert agent_folder(tmp_path) == tmp_path / "agent"  # a run folder
    (tmp_path / "agent.json").write_text("{}")
    assert agent_folder(tmp_path) == tmp_path  # an agent folder (with a subfolder "agent")


def test_the_curve_callback_counts_training_episodes_and_keeps_the_closest_distance(tmp_path):
    """``curve_callback``'s training statistics from the infos of SB3's steps (no evaluation:
    ``eval_freq`` 0), by hand: three ended episodes (final distances 0.5, 0.2, 0.3 m, the last
    a success of return −7) and a step without an episode → 3 episodes, 1 success, the closest
    final distance 0.2 m (``best_train_distance_m``), the first success at episode 3 with J = 7."""
    from agents.baselines.callbacks import curve_callback
    from agents.baselines.evaluate import AgentSpec, make_vec_env

    eval_env = make_vec_env(AgentSpec("ppo", task_spec("brachiation", 1)))
    cb = curve_callback(eval_env, 0, 1, tmp_path / "curve.csv", 0.0)

    def ended(d, ok, r):
        return {"episode": {"r": r, "l": 250}, "final_distance_m": d, "is_success": ok}

    for infos in (
        [ended(0.5, False, -9.0), {}],
        [ended(0.2, False, -8.0)],
        [ended(0.3, True, -7.0)],
    ):
        cb.locals = {"infos": infos}
        assert cb._on_step() is True
    assert (cb.episodes, cb.successes, cb.best_distance) == (3, 1, 0.2)
    assert cb.first_success == {"env_steps": 0, "episodes": 3, "final_distance_m": 0.3, "J": 7.0}
    assert cb.curve == [] and not (tmp_path / "curve.csv").exists()
    eval_env.close()


def _eval_info(length, final, closest, ok):
    """The last info of one evaluation episode (Monitor's ``episode`` and TaskEpisode's keys)."""
    return {"episode": {"r": -10.0 * length, "l": length, "t": 0.0}, "is_success": ok,
            "final_distance_m": final, "min_distance_m": closest, "phases_grasped": int(ok),
            "grasp_distances_m": [final] if ok else []}  # fmt: skip


def test_the_curve_callback_records_each_evaluation_of_its_own_episodes(tmp_path, monkeypatch):
    """Mutants: the statistics of an evaluation not cleared before the next; its env steps
    taken of the first evaluation's lengths, or not summed over evaluations; the final and
    closest distances swapped in the curve point; an evaluation also at the last step (the
    final one is ``train``'s, after the last update); SB3's success record bypassed; the
    stochastic policy evaluated (``deterministic`` False). SB3's
    evaluation is replaced by two given ones (episodes of 5 + 5, then 3 + 4 steps), every
    2nd of 6 calls: reference by hand, points at steps 2 and 4 with the means of their own
    episodes (final 0.4 and 0.8 m, closest 0.15 and 0.5 m, J 50 and 35, success 0.5 and 0),
    17 evaluation env steps, SB3's ``_is_success_buffer`` holding every episode's flag."""
    from types import SimpleNamespace

    from stable_baselines3.common.callbacks import EvalCallback

    from agents.baselines.callbacks import curve_callback
    from agents.baselines.evaluate import AgentSpec, make_vec_env

    given = iter([[(5, 0.5, 0.2, True), (5, 0.3, 0.1, False)],
                  [(3, 0.9, 0.4, False), (4, 0.7, 0.6, False)]])  # fmt: skip

    def evaluation(self):
        episodes = next(given)
        for ep in episodes:
            self._log_success_callback({"done": True, "info": _eval_info(*ep)}, {})
        self.evaluations_length.append([ep[0] for ep in episodes])
        return True

    monkeypatch.setattr(EvalCallback, "_on_step", evaluation)
    eval_env = make_vec_env(AgentSpec("ppo", task_spec("brachiation", 1)))
    cb = curve_callback(eval_env, 2, 2, tmp_path / "curve.csv", 0.0)
    assert cb.deterministic  # as the first and final points (train._evaluate_now)
    cb.model = SimpleNamespace(_total_timesteps=6)
    for n in range(1, 7):
        cb.n_calls = cb.num_timesteps = n
        cb.locals = {"infos": [{}]}
        assert cb._on_step() is True
    got = [(p.env_steps, p.final_distance_m, p.min_distance_m, p.J, p.success_rate)
           for p in cb.curve]  # fmt: skip
    assert np.allclose(
        got, [(2, 0.4, 0.15, 50.0, 0.5), (4, 0.8, 0.5, 35.0, 0.0)], rtol=0, atol=1e-12
    )
    assert cb.eval_steps == 17 and cb._is_success_buffer == [True, False, False, False]
    eval_env.close()


def test_the_curve_callback_restores_an_earlier_releases_state(tmp_path):
    """Mutants: ``best_distance`` kept as inf in the state before any training episode
    (``checkpoint_record``, which ``compare`` reads, refuses a non-finite one); the
    resumptions of a state without ``resumed_exactly`` (an earlier release's) counted one
    too many; a state's missing best and last mean rewards restored as +inf
    (no later evaluation could be a new best); the elapsed time not carried over.
    Reference: a fresh SB3 ``EvalCallback`` (best and last mean rewards −inf) and the
    earlier release, which had no resume state (no sitting of it resumed exactly)."""
    import math
    import time
    from types import SimpleNamespace

    from agents.baselines.callbacks import curve_callback
    from agents.baselines.evaluate import AgentSpec, make_vec_env

    eval_env = make_vec_env(AgentSpec("ppo", task_spec("brachiation", 1)))
    cb = curve_callback(eval_env, 0, 1, tmp_path / "curve.csv", time.perf_counter())
    cb.model = SimpleNamespace(num_timesteps=512)
    fresh = cb.state()  # before any training episode: JSON without inf (checkpoint_record)
    assert fresh["best_distance"] is None and json.loads(json.dumps(fresh, allow_nan=False))
    none = {"timesteps": [], "results": [], "ep_lengths": [], "successes": [],
            "best_mean_reward": None, "last_mean_reward": None}  # fmt: skip
    st = {"curve": [], "episodes": 3, "successes": 1, "first_success": None,
          "best_distance": 0.2, "eval_steps": 10, "elapsed_s": 100.0, "n_calls": 256,
          "num_timesteps": 256, "resumed_at": [256], "evaluations": none}  # fmt: skip
    cb.restore(st, exact=True)
    assert cb.resumed_at == [256, 512] and cb.resumed_exactly == [False, True]
    assert cb.best_mean_reward == cb.last_mean_reward == -math.inf
    assert 100.0 <= cb.state()["elapsed_s"] < 200.0
    assert (cb.episodes, cb.successes, cb.best_distance, cb.eval_steps) == (3, 1, 0.2, 10)
    eval_env.close()


def test_shipped_configs_are_zoo_files_keyed_by_task_id():
    """One file per algorithm, one entry per registered task id, wrappers as importable paths
    (what rl-baselines3-zoo's ``-conf`` reads); both brachiations share one entry (<<)."""
    from agents.baselines.tasks import task_env_id
    from agents.baselines.wrappers import WRAPPER_PATHS, wrapper_names

    for algo in ("ppo", "sac", "td3", "tqc"):
        for task, phase in (("swing-up", 1), ("brachiation", 1), ("brachiation", 2), ("multi", 1)):
            spec = task_spec(task, phase)
            assert task_env_id(spec) in brachiation_env.TASK_ENV_IDS
            hp = load_hyperparams(algo, spec)
            assert float(hp["n_timesteps"]) >= 2e4 and "eval_freq" not in hp
            assert all(
                w in WRAPPER_PATHS
                for w in [next(iter(e)) if isinstance(e, dict) else e for e in hp["env_wrapper"]]
            )
            assert wrapper_names(hp["env_wrapper"]) == [
                "time_observation",
                "potential_shaping",
                "horizon_termination",
            ]
        assert load_hyperparams(algo, task_spec("brachiation", 2)) == load_hyperparams(
            algo, "brachiation"
        )


def test_the_tuned_configs_are_read_by_name_and_tag_the_method(tmp_path):
    """``config_file="tuned"`` reads the shipped ``configs/tuned/<algo>.yml`` (Optuna's pick,
    docs/baselines.md "Tuning"); any other file tags the method with its name, so compare
    never pools runs of different hyperparameters."""
    from agents.baselines.config import BaselineConfig
    from agents.baselines.hyperparams import TUNED, check_hyperparams, config_path
    from agents.baselines.records import BaselineResult

    tuned = config_path("ppo", tuned=True)
    assert tuned.parent.name == "tuned" and tuned.is_file()
    hp = load_hyperparams("ppo", "brachiation", TUNED)
    check_hyperparams("ppo", hp)
    assert hp != load_hyperparams("ppo", "brachiation")
    with pytest.raises(ValueError, match="no tuned hyperparameters ship for td3"):
        load_hyperparams("td3", "brachiation", TUNED)

    def method(**kw):  # the label of a result of this config (the property, on a stand-in)
        from types import SimpleNamespace

        return BaselineResult.method.fget(SimpleNamespace(config=BaselineConfig("ppo", **kw)))

    assert method() == "PPO"
    assert method(config_file=TUNED) == "PPO (tuned)"
    assert method(config_file=str(tmp_path / "mine.yml")) == "PPO (config mine.yml)"


# --- training through the command ------------------------------------------------------------


@pytest.mark.parametrize("algo", list(TINY))
def test_tiny_training_run(algo, tiny_runs):
    """The command writes the record and the agent; J is the env's own return (replayed by hand)."""
    res = read_json(tiny_runs[algo] / "results.json")
    expected_steps = TINY[algo][3]
    assert res["kind"] == "baseline" and res["algo"] == algo
    assert res["timesteps"] == expected_steps == res["true_plant_steps"]
    assert res["config"]["seed"] == 0
    assert res["versions"]["stable-baselines3"] != "not installed"
    steps = [p["env_steps"] for p in res["curve"]]
    assert steps[0] == 0 and steps[-1] == expected_steps and steps == sorted(steps)
    # finished 250-step episodes: SAC 320 steps -> 1, TD3 500 -> 2, PPO 2 envs x 128 -> 0
    assert res["train_episodes"] == {"sac": 1, "tqc": 1, "td3": 2, "ppo": 0}[algo]
    for name in ("model.zip", "agent.json"):
        assert (tiny_runs[algo] / "agent" / name).exists()
    assert (tiny_runs[algo] / "agent" / "vecnormalize.pkl").exists()  # normalize: helpers on
    assert (tiny_runs[algo] / "curve.csv").read_text().count("\n") == len(res["curve"]) + 1

    # the final evaluation's actions, replayed on the raw registered env, give back -J
    agent = load_agent(tiny_runs[algo])
    venv = agent.env
    obs = venv.reset()
    actions = []
    for _ in range(250):
        a, _ = agent.model.predict(obs, deterministic=True)
        actions.append(a[0])
        obs, _, done, _ = venv.step(a)
        if done[0]:
            break
    ret, info = _replay_on_raw_env(actions)
    ep = res["final"]["per_episode"][0]
    assert ep["J"] == pytest.approx(-ret, abs=1e-6)  # SB3's Monitor rounds returns to 1e-6
    assert ep["length"] == len(actions)
    d = info["grasp_distance"] if info.get("grasp") == "success" else info["distance_to_bar"]
    assert ep["final_distance_m"] == pytest.approx(d, rel=1e-12)


def test_save_load_gives_identical_actions(tiny_runs):
    """The reloaded agent repeats the final evaluation (taken in memory before saving) exactly:
    the deterministic env and policy give bit-identical J and distance only if every action is."""
    for algo in TINY:
        res = read_json(tiny_runs[algo] / "results.json")
        ev = load_agent(tiny_runs[algo]).evaluate(1)
        assert ev.J == res["final"]["J"]
        assert ev.final_distance_m == res["final"]["final_distance_m"]


def test_same_seed_same_first_evaluation(tiny_runs, tiny_sweep, tmp_path):
    """Seed 0 again reproduces the learning curve of the fixture run; seed 1 changes it."""
    ref = read_json(tiny_runs["sac"] / "results.json")
    _run_command(_tiny_argv("sac", 0), tmp_path / "again")
    again = read_json(tmp_path / "again" / "results.json")
    other = read_json(tiny_sweep / "brachiation1-sac-s1" / "results.json")

    def strip(curve):
        return [{k: v for k, v in p.items() if k != "wall_time_s"} for p in curve]

    assert strip(again["curve"]) == strip(ref["curve"])
    assert other["curve"][1]["J"] != ref["curve"][1]["J"]


def test_progress_bar_of_a_run_or_of_a_sweep():
    """On by default: a single run's bar counts env steps, a sweep's counts finished runs."""
    one = baseline.from_args(_parse(["--seed", "0"]))
    assert one.runs[0].progress and not one.progress
    sweep = baseline.from_args(_parse(["--seeds", "0", "1"]))
    assert sweep.progress and not any(c.progress for c in sweep.runs)
    off = baseline.from_args(_parse(["--seeds", "0", "1", "--no-progress"]))
    assert not off.progress and not any(c.progress for c in off.runs)


def test_from_args_rejects_bad_values():
    with pytest.raises(ValueError, match="KEY=VALUE"):
        baseline.from_args(_parse(["--hyperparams", "n_steps"]))
    with pytest.raises(ValueError, match="timesteps"):
        baseline.from_args(_parse(["--timesteps", "0"]))
    with pytest.raises(ValueError, match="differ"):
        baseline.from_args(_parse(["--seeds", "1", "1"]))


# --- sweeps -----------------------------------------------------------------------------------


def _sweep_argv() -> list[str]:
    hp, steps, freq, _ = TINY["sac"]
    return [
        "--algo", "sac", "--seeds", "0", "1", "--timesteps", str(steps), "--eval-freq", str(freq),
        "--hyperparams", *hp,
    ]  # fmt: skip


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory) -> Path:
    """SAC seeds 0 and 1 on two spawned worker processes (the local backend)."""
    out = tmp_path_factory.mktemp("sweep") / "sweep"
    _run_command([*_sweep_argv(), "--workers", "2"], out)
    return out


def test_local_sweep_matches_single_runs(tiny_sweep, tiny_runs):
    """Each worker's run equals the in-process run of the same seed (curves, final J)."""
    sweep = read_json(tiny_sweep / "sweep.json")
    assert sweep["runs"] == ["brachiation1-sac-s0", "brachiation1-sac-s1"]
    s0 = read_json(tiny_sweep / "brachiation1-sac-s0" / "results.json")
    ref = read_json(tiny_runs["sac"] / "results.json")
    assert s0["final"]["J"] == ref["final"]["J"]
    assert [p["J"] for p in s0["curve"]] == [p["J"] for p in ref["curve"]]


def test_run_jobs_local_and_errors():
    """Results in job order from two spawned workers; a failing job is reported, not raised."""
    out = run_jobs(math.factorial, [3, 4, 5], workers=2)
    assert [o.result for o in out] == [6, 24, 120]
    bad = run_jobs(math.sqrt, [4.0, -1.0], workers=1)
    assert bad[0].result == 2.0 and not bad[1].ok and "ValueError" in bad[1].error
    with pytest.raises(ValueError, match="backend"):
        run_jobs(math.factorial, [1], backend="slurm")


@pytest.mark.skipif(not ray_available(), reason="ray is not installed (optional extra)")
def test_ray_sweep_matches_local(tiny_runs, ray_lock):
    """The same SAC job on a local Ray instance gives the in-process run's result."""
    config = baseline.from_args(_parse(_tiny_argv("sac", 0)))
    out = run_jobs(baseline.run_job, config.runs, backend="ray", workers=1)
    assert out[0].ok, out[0].error
    ref = read_json(tiny_runs["sac"] / "results.json")
    assert out[0].result["results"]["final"]["J"] == ref["final"]["J"]


# --- compare ----------------------------------------------------------------------------------


def _fake_learn(path: Path) -> None:
    """A ``brachiation learn`` record (its format): brachiation 1, two pre-training rollouts
    and three iLQG-LD episodes of 220 true-plant steps, missing by 60, 70, 50, 30, 10 mm."""
    path.mkdir(parents=True)
    kinds = ["pre-training"] * 2 + ["ilqg-ld"] * 3
    misses = [0.06, 0.07, 0.05, 0.03, 0.01]
    episodes = [
        {"kind": k, "phase": 1, "env_steps": 220, "final_distance_m": {"1": d}, "J_env": 20.0 + d}
        for k, d in zip(kinds, misses, strict=True)
    ]
    rec = {
        "config": {"task": "brachiation", "seed": 0},
        "phases": [{"phase": 1, "executed_final_distance_m": 0.01, "grasped": True}],
        "final_distance_m": 0.01, "env_steps": 1100, "episodes": episodes, "wall_time_s": 12.0,
    }  # fmt: skip
    (path / "results.json").write_text(json.dumps(rec))


def test_compare_table(tiny_sweep, tiny_runs, tmp_path):
    """The table pools the seeds, shows iLQG-LD and iLQR as missing without their folders, and
    computes the sample-efficiency bound from a learn record (first success at 3 x 220 steps)."""
    _run_command(["--runs", str(tiny_sweep)], tmp_path / "cmp", "compare")
    table = (tmp_path / "cmp" / "table.md").read_text()
    assert "| SAC | brachiation1 | 320 | 0/2 seeds |" in table
    assert "| iLQG-LD | brachiation1 | missing |" in table
    assert "| iLQR (nominal model) | brachiation1 | missing |" in table
    assert (tmp_path / "cmp" / "learning_curves.png").stat().st_size > 1000

    _fake_learn(tmp_path / "learn")
    argv = ["--runs", str(tiny_sweep), "--learn", str(tmp_path / "learn")]
    _run_command(argv, tmp_path / "cmp2", "compare")
    record = read_json(tmp_path / "cmp2" / "results.json")
    row = next(r for r in record["rows"] if r["method"] == "iLQG-LD")
    # first episode within 40 mm: the 4th (30 mm), after 4 x 220 true-plant steps
    assert row["first_success_steps"] == [880] and row["first_success_episodes"] == [4]
    eff = record["efficiency"]["brachiation1"]
    # no SAC run succeeded within 320 steps: the ratio is only bounded, > 320 / 880
    assert eff["bound"] == "lower" and eff["ratio"] == pytest.approx(320 / 880)
    # final: 10 mm; J = J_env of the best iLQG-LD episode, 20.01; 5 x 220 steps in all
    table = (tmp_path / "cmp2" / "table.md").read_text()
    assert "| iLQG-LD | brachiation1 | 1,100 | yes | 10.0 | 20.0 | 880 | 4 | — | 12 |" in table


def test_fine_tune_from_nominal_counts_true_plant_steps_only(tmp_path, capsys):
    """Adaptation: a tiny SAC agent trained on the nominal model, fine-tuned on the true plant.
    The record counts the 320 fine-tuning steps as true-plant steps and keeps the nominal ones
    apart; the fine-tuned agent acts in the true plant and its first evaluation (step 0) is the
    nominal agent's zero-shot transfer."""
    _run_command([*_tiny_argv("sac"), "--plant", "nominal"], tmp_path / "nominal")
    nominal = read_json(tmp_path / "nominal" / "results.json")
    assert nominal["label"] == "brachiation1-sac-nominal-s0" and nominal["true_plant_steps"] == 0
    _run_command([*_tiny_argv("sac"), "--from-nominal", str(tmp_path / "nominal")], tmp_path / "ft")
    ft = read_json(tmp_path / "ft" / "results.json")
    assert ft["label"] == "brachiation1-sac-ft-s0"
    assert ft["true_plant_steps"] == 320 and ft["pretraining"]["nominal_steps"] == 320
    assert ft["agent"]["model"] == "true"
    # step 0 is the nominal agent's zero-shot transfer: its policy evaluated on the true plant
    zero_shot = load_agent(tmp_path / "nominal", model="true").evaluate(1)
    assert ft["curve"][0]["J"] == zero_shot.J != nominal["final"]["J"]
    assert load_agent(tmp_path / "ft").spec.model == "true"
    # refused before any work, one line, exit 2: a true-plant agent (not trained with --plant
    # nominal), an agent of another algorithm, a folder without an SB3 agent (e.g. iLQG-LD's)
    wrong = [
        (["--from-nominal", str(tmp_path / "ft")], "trained on the 'true' plant"),
        ([*_tiny_argv("ppo")[2:], "--algo", "ppo", "--from-nominal", str(tmp_path / "nominal")],
         "an agent of algo 'sac'"),
    ]  # fmt: skip
    (tmp_path / "ilqgld" / "agent").mkdir(parents=True)
    (tmp_path / "ilqgld" / "agent" / "agent.json").write_text("{}")
    wrong.append((["--from-nominal", str(tmp_path / "ilqgld")], "agent/model.zip"))
    for extra, match in wrong:
        argv = [*_tiny_argv("sac"), *extra] if extra[0] == "--from-nominal" else extra
        capsys.readouterr()
        assert cli_main(["baseline", *argv, "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and match in err[0], err
        assert not (tmp_path / "bad").exists()


def test_efficiency_ratio_uses_the_best_rl_row():
    """Best RL row = fewest steps to its first training success, median over seeds with a seed
    that never succeeded counted as +∞: PPO (1,000, 3,000, never) → 3,000; SAC (500, never,
    never) → never, although its one success came first. 3,000 ÷ iLQG-LD's 100 steps = 30."""
    from experiments.compare_rows import censored_median, efficiency

    def rl(method, firsts):
        return {"method": method, "task": "b1", "kind": "rl", "first_success_steps": firsts,
                "steps_to_first_success": censored_median(firsts),
                "true_plant_steps": [50_000] * len(firsts)}  # fmt: skip

    assert censored_median([1000, None, 3000]) == 3000.0
    assert censored_median([500, None, None]) is None
    assert censored_median([1000, 3000]) == 2000.0 and censored_median([1000, None]) is None
    learn = {"method": "iLQG-LD", "task": "b1", "kind": "learn", "steps_to_first_success": 100.0}
    rows = [rl("PPO", [1000, None, 3000]), rl("SAC", [500, None, None]), learn]
    e = efficiency(rows)["b1"]
    assert e["ratio"] == 30.0 and e["bound"] is None
    assert e["rl_best"] == {"method": "PPO", "steps": 3000.0, "seeds": "2/3"}
    e = efficiency([rows[1], learn])["b1"]  # no median success: bound from the 50,000 budget
    assert e["ratio"] == 500.0 and e["bound"] == "lower"
    # the iLQG-LD reference is its recipe with the fewest steps (median over its seeds), not
    # the first --learn record: lean seeds 40, 60 -> 50; 3,000 / 50 = 60
    lean = [{**learn, "method": "iLQG-LD (lean)", "steps_to_first_success": v} for v in (40, 60)]
    e = efficiency([learn, *lean, rows[0]])["b1"]
    assert e["ilqgld_method"] == "iLQG-LD (lean)" and e["ilqgld_steps"] == 50.0
    assert e["ratio"] == 60.0


def test_learn_row_counts_only_episodes_aimed_at_the_bar():
    """A pre-training rollout that ends near the bar on its way to an artificial target is not
    the method's success (measured: the first pre-training rollout of `brachiation learn
    --task brachiation-1 --seed 0` ended 11.9 mm from the bar); the first iLQG-LD episode within
    ε_T is, and the steps before it (pre-training included) are what it cost."""
    from experiments.compare_rows import learn_row

    eps = [
        {"kind": "pre-training", "phase": 1, "env_steps": 220, "final_distance_m": {"1": 0.012}},
        {"kind": "pre-training", "phase": 1, "env_steps": 220, "final_distance_m": {"1": 0.09}},
        {
            "kind": "ilqg-ld",
            "phase": 1,
            "env_steps": 220,
            "final_distance_m": {"1": 0.06},
            "J_env": 30.0,
        },
        {
            "kind": "ilqg-ld",
            "phase": 1,
            "env_steps": 220,
            "final_distance_m": {"1": 0.005},
            "J_env": 25.0,
        },
    ]
    rec = {"config": {"task": "brachiation-1", "seed": 0}, "phases": [{"phase": 1}],
           "episodes": eps, "final_distance_m": 0.005}  # fmt: skip
    row = learn_row(rec)
    assert row["steps_to_first_success"] == 880.0
    assert row["first_success_episodes"] == [4]
    assert row["true_plant_steps"] == [880]


# --- the robustness benchmark's sb3 controller ------------------------------------------------


def test_sb3_controller_replays_the_saved_agent(tiny_runs):
    """``sb3:PATH`` on the plant the agent was saved with gives its own evaluation's J."""
    from agents.brachiation.controllers import TASKS, make_controller
    from brachiation_env.plant import Plant

    path = tiny_runs["sac"]
    ctrl = make_controller(f"sb3:{path}")
    task = TASKS["brachiation-1"]
    plant = Plant.from_spec({"base": "true"})
    prepared = ctrl.prepare(task, plant, 0)
    out = prepared.policy.run_episode(task.make_env(plant), 0, task.reset_options(0))
    ref = load_agent(path).evaluate(1)
    assert out.J == pytest.approx(ref.J, rel=1e-9)
    assert out.env_steps == ref.env_steps and out.grasped == bool(ref.success_rate)
    with pytest.raises(ValueError, match="not 'swing-up'"):
        ctrl.prepare(TASKS["swing-up"], plant, 0)


# --- every baseline option checked before work ------------------------------------------------


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--n-eval-episodes", "0"], "n_eval_episodes must be an int in [1, 1000]"),
        (["--mass-change", "nan"], "mass_change must be finite"),
        (["--plant", "nominal", "--mass-change", "0.1"], "would be ignored"),
        (["--hyperparams", "n_timesteps=abc"], "n_timesteps must be a number in [1, 1e+09]"),
        (["--hyperparams", "batch_sizes=64"], "unknown sac hyperparameter"),
        (["--hyperparams", "gamma=!!python/object:os.system x"], "not plain YAML"),
        (["--hyperparams", "novalue"], "KEY=VALUE"),
        (["--hyperparams", "learning_rate=lin_abc"], "lin_<number>"),
        (["--config", "missing.yaml"], "is not a file"),
        (["--config", "BAD_YAML"], "not readable YAML"),
        (["--task", "swing-up", "--phase", "2"], "applies to a brachiation task"),
        (["--ray-address", "auto"], "needs --backend ray"),
    ],
)
def test_baseline_refuses_bad_options_before_work(tmp_path, capsys, argv, match):
    bad = tmp_path / "bad.yaml"
    bad.write_text("sac: [unclosed\n")
    argv = [str(bad) if a == "BAD_YAML" else a for a in argv]
    out = tmp_path / "out"
    code = cli_main(["baseline", "--algo", "sac", *argv, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert match in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


# --- loading a policy never runs code ---------------------------------------------------------


class _Payload:
    """Unpickling this writes a marker file (what an attacker's pickle would do)."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path(self.marker).write_text, ("pwned",))


def _poison(agent_dir: Path, marker: Path) -> None:
    """Put a pickle payload into ``model.zip``'s data and into ``vecnormalize.pkl``."""
    import base64
    import pickle
    import zipfile

    payload = base64.b64encode(pickle.dumps(_Payload(str(marker)))).decode()
    src = agent_dir / "model.zip"
    with zipfile.ZipFile(src) as z:
        members = {n: z.read(n) for n in z.namelist()}
    data = json.loads(members["data"])
    data["policy_class"] = {":type:": "<class 'type'>", ":serialized:": payload}
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(src, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)
    (agent_dir / "vecnormalize.pkl").write_bytes(pickle.dumps(_Payload(str(marker))))


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_load_agent_never_unpickles(tiny_runs, tmp_path, algo):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_runs[algo], run)
    ref = load_agent(tiny_runs[algo]).evaluate(1)
    marker = tmp_path / "marker"
    _poison(run / "agent", marker)
    loaded = load_agent(run)
    assert loaded.evaluate(1).J == ref.J  # the same policy, from its tensors alone
    assert not marker.exists()  # no payload ran
    import contextlib

    from agents.baselines.evaluate import algo_class

    with contextlib.suppress(Exception):  # the control: SB3's own loader runs the payload
        algo_class(algo).load(str(run / "agent" / "model.zip"), device="cpu")
    assert marker.read_text() == "pwned"


def test_a_loaded_agent_keeps_its_replay_buffer_only_for_fine_tuning(tiny_runs):
    """``rebuild_model``: an evaluation load (``training=False``) needs no replay memory
    (``buffer_size`` 1); a fine-tuning load keeps the saved hyperparameter (TINY's SAC:
    ``buffer_size=2000``, the reference). PPO has no replay buffer at all."""
    assert load_agent(tiny_runs["sac"]).model.buffer_size == 1
    tuned = load_agent(tiny_runs["sac"], training=True)
    assert tuned.hyperparams["buffer_size"] == tuned.model.buffer_size == 2000
    assert not hasattr(load_agent(tiny_runs["ppo"], training=True).model, "buffer_size")


def test_load_agent_refuses_foreign_members_and_old_format(tiny_runs, tmp_path):
    import shutil
    import zipfile

    from agents.artifacts import ArtifactError

    run = tmp_path / "run"
    shutil.copytree(tiny_runs["td3"], run)
    meta = json.loads((run / "agent" / "agent.json").read_text())
    hp = meta.pop("hyperparams")
    (run / "agent" / "agent.json").write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match="without its hyperparameters"):
        load_agent(run)
    meta["hyperparams"] = {**hp, "not_an_arg": 1}
    (run / "agent" / "agent.json").write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match="unknown td3 hyperparameter"):
        load_agent(run)
    meta["hyperparams"] = hp
    (run / "agent" / "agent.json").write_text(json.dumps(meta))
    with zipfile.ZipFile(run / "agent" / "model.zip", "a") as z:
        z.writestr("evil.pkl", b"x")
    with pytest.raises(ArtifactError, match="unexpected members"):
        load_agent(run)


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_batched_and_dummy_vec_envs_train_the_same_agent(algo, tiny_runs, tmp_path):
    """The default training VecEnv ("batched") gives the numbers of SB3's DummyVecEnv: the same
    evaluation curve and the same final weights, bit for bit (same seed, one torch thread)."""
    _run_command([*_tiny_argv(algo), "--vec-env", "dummy"], tmp_path / "dummy")
    batched, dummy = (
        read_json(tiny_runs[algo] / "results.json"),
        read_json(tmp_path / "dummy" / "results.json"),
    )
    assert batched["config"]["vec_env"] == "batched" and dummy["config"]["vec_env"] == "dummy"
    assert [(p["env_steps"], p["J"]) for p in batched["curve"]] == [
        (p["env_steps"], p["J"]) for p in dummy["curve"]
    ]
    a, b = load_agent(tiny_runs[algo]), load_agent(tmp_path / "dummy")
    for x, y in zip(
        a.model.policy.state_dict().values(), b.model.policy.state_dict().values(), strict=True
    ):
        assert np.array_equal(x.numpy(), y.numpy())


# --- the run's configuration and hyperparameters: bounds and errors (mutation pass) ----------


def test_baseline_config_bounds_are_inclusive_and_name_the_refused_value():
    """Every bound of ``BaselineConfig`` is inclusive (``MAX_TIMESTEPS`` = 1e9 env steps and
    ``MAX_EVAL_EPISODES`` = 1000, agents/baselines/hyperparams.py and config.py); a bool is
    not an int (``seed=True`` would be seed 1)."""
    from agents.baselines.config import MAX_EVAL_EPISODES, BaselineConfig
    from agents.baselines.hyperparams import MAX_TIMESTEPS

    assert (MAX_TIMESTEPS, MAX_EVAL_EPISODES) == (10**9, 1000)
    cfg = BaselineConfig(
        timesteps=10**9, eval_freq=10**9, checkpoint_freq=10**9, n_eval_episodes=1000, seed=0
    )
    assert (cfg.timesteps, cfg.n_eval_episodes) == (10**9, 1000)
    for name in ("timesteps", "eval_freq", "checkpoint_freq"):
        with pytest.raises(ValueError, match=f"{name} must be at most 1e\\+09 .*got 1000000001"):
            BaselineConfig(**{name: 10**9 + 1})
    msg = r"n_eval_episodes must be an int in \[1, 1000\], got 1001"
    with pytest.raises(ValueError, match=msg):
        BaselineConfig(n_eval_episodes=1001)
    for seed in (True, -1, 1.0):
        with pytest.raises(ValueError, match=f"seed must be an int >= 0, got {seed!r}"):
            BaselineConfig(seed=seed)


def test_phase_two_is_refused_for_every_task_but_brachiation():
    from agents.baselines.config import BaselineConfig

    assert BaselineConfig(task="brachiation", phase=2).label == "brachiation2-sac-s0"
    for task in ("swing-up", "multi"):
        msg = f"phase 2 applies to a brachiation task, not to '{task}'"
        with pytest.raises(ValueError, match=msg):
            BaselineConfig(task=task, phase=2)


def test_fine_tuning_from_nominal_is_refused_on_the_nominal_model():
    from agents.baselines.config import BaselineConfig

    with pytest.raises(ValueError, match="from_nominal fine-tunes on the true plant"):
        BaselineConfig(from_nominal="nominal-run", model="nominal")


def test_a_run_identity_leaves_out_exactly_the_volatile_fields():
    """``progress``, ``torch_threads``, ``vec_env``, ``checkpoint_dir`` and ``checkpoint_freq``
    do not change a run's numbers (config.py ``_VOLATILE``): a run resumed with other ones is
    the same run; the seed, budget or a hyperparameter make another run."""
    from dataclasses import replace

    from agents.baselines.config import BaselineConfig, run_identity

    cfg = BaselineConfig(timesteps=640, checkpoint_dir="a", checkpoint_freq=256)
    hp = {"n_timesteps": 640, "gamma": 0.99}
    ident = run_identity(cfg, hp)
    assert set(ident["config"]) == {
        "algo", "task", "phase", "seed", "timesteps", "model", "mass_change", "plant",
        "helpers", "from_nominal", "eval_freq", "n_eval_episodes", "config_file", "overrides",
    }  # fmt: skip
    same = replace(cfg, progress=True, torch_threads=2, vec_env="dummy", checkpoint_dir="b",
                   checkpoint_freq=128)  # fmt: skip
    assert run_identity(same, hp) == ident
    assert run_identity(replace(cfg, seed=1), hp) != ident
    assert run_identity(replace(cfg, timesteps=641), hp) != ident
    assert run_identity(cfg, {**hp, "gamma": 0.98}) != ident


def test_hyperparameter_ranges_keep_their_open_and_closed_ends():
    """``_RANGES`` (agents/baselines/hyperparams.py): gamma, gae_lambda and tau may be 1,
    learning_rate, clip_range and tau not 0, gradient_steps -1 but not 0; ints are whole
    numbers and not bools; the zoo's numeric text (n_timesteps "2e5") and schedules pass."""
    from agents.baselines.hyperparams import check_hyperparams

    check_hyperparams("ppo", {"gamma": 1.0, "gae_lambda": 1.0, "n_timesteps": 10**9,
                              "n_envs": "2", "batch_size": 64.0, "clip_range": "lin_0.2"})  # fmt: skip
    check_hyperparams("sac", {"tau": 1.0, "gradient_steps": -1, "n_timesteps": "2e5",
                              "ent_coef": "auto_0.1", "learning_rate": "lin_3e-4"})  # fmt: skip
    import re

    for algo, key, value, message in [
        ("sac", "learning_rate", 0, "must be a number > 0 (or lin_<number>), got 0"),
        ("sac", "learning_rate", "lin_0", "must be a number > 0 (or lin_<number>), got 'lin_0'"),
        ("ppo", "clip_range", 0.0, "must be a number > 0 (or lin_<number>), got 0.0"),
        ("sac", "tau", 0.0, "must be a number in (0, 1], got 0.0"),
        ("sac", "gamma", 1.01, "must be a number in [0, 1], got 1.01"),
        ("sac", "gradient_steps", 0, "must be an int >= 1, or -1, got 0"),
        ("ppo", "batch_size", 32.5, "must be an int >= 1, got 32.5"),
        ("ppo", "n_envs", True, "must be an int in [1, 1e+09], got True"),
        ("ppo", "n_epochs", True, "must be an int >= 1, got True"),
        ("sac", "ent_coef", "autox", "must be a number >= 0 (or 'auto'), got 'autox'"),
    ]:
        with pytest.raises(ValueError, match=re.escape(f"hyperparameter {key} {message}") + "$"):
            check_hyperparams(algo, {key: value})


def test_a_config_entry_that_is_not_a_mapping_is_refused_naming_it(tmp_path):
    from agents.baselines.tasks import task_env_id

    key = task_env_id(task_spec("brachiation", 1))
    path = tmp_path / "sac.yml"
    path.write_text(f"{key}: [1, 2]\n")
    with pytest.raises(ValueError, match=f"the entry '{key}' must be a mapping, got \\[1, 2\\]"):
        load_hyperparams("sac", "brachiation", path)


def test_zoo_schedules_and_td3_noise_become_sb3_arguments():
    """``lin_<x>`` falls linearly from x at the start (progress_remaining 1) to 0; TD3's
    ``noise_type`` gives SB3's noise class with sigma ``noise_std`` (0.1 if absent, the zoo's);
    ``activation_fn`` names torch's class."""
    import torch.nn as nn
    from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

    from agents.baselines.hyperparams import LinearSchedule, algo_kwargs

    kw = algo_kwargs("ppo", {"n_envs": 2, "learning_rate": "lin_0.001", "clip_range": 0.2,
                             "policy_kwargs": {"activation_fn": "relu"}}, 2)  # fmt: skip
    assert "n_envs" not in kw and kw["clip_range"] == 0.2
    lr = kw["learning_rate"]
    assert isinstance(lr, LinearSchedule) and repr(lr) == "lin_0.001"
    assert (lr(1.0), lr(0.25), lr(0.0)) == (0.001, 0.00025, 0.0)
    assert kw["policy_kwargs"]["activation_fn"] is nn.ReLU
    normal = algo_kwargs("td3", {"noise_type": "normal"}, 2)["action_noise"]
    assert type(normal) is NormalActionNoise and normal._sigma.tolist() == [0.1, 0.1]
    ou = algo_kwargs("td3", {"noise_type": "ornstein-uhlenbeck", "noise_std": 0.3}, 1)
    assert type(ou["action_noise"]) is OrnsteinUhlenbeckActionNoise
    assert ou["action_noise"]._sigma.tolist() == [0.3]


def test_zoo_normalize_true_is_vecnormalize_of_observations_and_rewards():
    """The zoo's ``normalize: true`` is SB3's ``VecNormalize()`` defaults (both on)."""
    from agents.baselines.hyperparams import _normalize_kwargs

    assert _normalize_kwargs(True) == {"norm_obs": True, "norm_reward": True}
    assert _normalize_kwargs(False) is None and _normalize_kwargs(None) is None
    assert _normalize_kwargs({"norm_obs": False}) == {"norm_obs": False}
    with pytest.raises(ValueError, match="normalize must be a bool or a mapping, got 'yes'"):
        _normalize_kwargs("yes")


def test_a_run_gives_the_learners_gamma_to_its_helpers_and_seeds_its_evaluation_env_apart(
    tmp_path, monkeypatch
):
    """A 64-step PPO run with ``gamma`` 0.9 (the shipped configs all use 0.99, SB3's default):
    the normalisation and the potential shaping take 0.9 (policy invariance), the rewards are
    normalised too (``normalize: true``), and the evaluation env is seeded with the run's seed
    + ``EVAL_SEED_OFFSET`` (1e6). The same run without helpers has neither wrapper."""
    from dataclasses import replace

    from agents.baselines import train as train_mod
    from agents.baselines.train import EVAL_SEED_OFFSET, BaselineConfig, train

    seeds = []
    make = train_mod.make_vec_env

    def recording(*args, **kwargs):
        venv = make(*args, **kwargs)
        seed = venv.seed

        def recorded(value=None):
            seeds.append(value)
            return seed(value)

        venv.seed = recorded
        return venv

    monkeypatch.setattr(train_mod, "make_vec_env", recording)
    hp = {"n_steps": 64, "batch_size": 64, "n_epochs": 1, "policy_kwargs": {"net_arch": [8]},
          "gamma": 0.9}  # fmt: skip
    cfg = BaselineConfig(algo="ppo", seed=3, timesteps=64, eval_freq=64, overrides=hp)
    res = train(cfg, tmp_path / "a")
    assert EVAL_SEED_OFFSET == 1_000_000 and 1_000_003 in seeds
    norm = np.load(tmp_path / "a" / "agent" / "vecnormalize.npz")
    assert float(norm["gamma"]) == 0.9 and bool(norm["norm_obs"]) and bool(norm["norm_reward"])
    meta = json.loads((tmp_path / "a" / "agent" / "agent.json").read_text())
    assert {"potential_shaping": {"gamma": 0.9}} in meta["env_wrapper"] == res.agent.env_wrapper
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        plain = train(replace(cfg, helpers=False), tmp_path / "b")
    # batched training env, DummyVecEnv evaluation: by design, so no SB3 warning about it
    assert not [w for w in caught if "not of the same type" in str(w.message)]
    assert plain.to_dict()["label"] == "brachiation1-ppo-plain-s3"
    assert plain.agent.env_wrapper == [] and plain.agent.normalize is None
    assert not (tmp_path / "b" / "agent" / "vecnormalize.npz").exists()


def test_n_envs_and_eval_freq_given_as_numeric_text_train(tmp_path):
    """YAML reads ``1e0`` and ``6.4e1`` (no dot) as text, which ``check_hyperparams`` takes
    as numbers (hyperparams.py ``_RANGES``: ``text="number"``); the run reads them as the
    numbers 1 and 64 (it failed with ``int('1e0')`` before)."""
    import yaml

    from agents.baselines.hyperparams import check_hyperparams
    from agents.baselines.train import BaselineConfig, train

    hp = {"n_steps": 64, "batch_size": 64, "n_epochs": 1, "policy_kwargs": {"net_arch": [8]},
          **yaml.safe_load("{n_envs: 1e0, eval_freq: 6.4e1}")}  # fmt: skip
    assert (hp["n_envs"], hp["eval_freq"]) == ("1e0", "6.4e1")
    check_hyperparams("ppo", hp)
    res = train(BaselineConfig(algo="ppo", timesteps=128, overrides=hp), tmp_path / "run")
    assert [p.env_steps for p in res.curve] == [0, 64, 128] and res.timesteps == 128


def test_the_progress_bar_counts_every_envs_steps_from_the_resumed_step():
    """Mutant: one step per call counted with several envs. Reference by hand: a run
    resumed at step 2 of 10 with 4 envs, two calls of SB3's ``on_step`` → 2 + 2 x 4 = 10."""
    from types import SimpleNamespace

    from agents.baselines.callbacks import progress_callback

    cb = progress_callback(10, initial=2)
    model = SimpleNamespace(
        get_env=lambda: SimpleNamespace(num_envs=4), logger=None, num_timesteps=2
    )
    cb.init_callback(model)
    cb.on_training_start({}, {})
    assert cb.bar.n == 2
    for _ in range(2):
        assert cb.on_step() is True
    assert cb.bar.n == 10 and cb.bar.total == 10
    cb.on_training_end()
