"""The batched vector env (brachiation_env.vector) against N single envs stepped one by one.

Reference: Gymnasium's own ``SyncVectorEnv`` over ``gymnasium.make(id)`` (``make_vec(...,
"sync")``), stepped with the same actions. Equality is exact (``np.array_equal``: every value
bit for bit, ``-0.0 == 0.0``), on observations, rewards, flags and, with ``info="full"``, every
info entry; episodes include grasps that succeed and miss, the last grasp, truncations, the
state-bound termination, autoresets and plants with every effect.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode
from helpers import near_target_state

import brachiation_env
from brachiation_env.dynamics import gripper_position
from brachiation_env.env import BrachiationEnv
from brachiation_env.hybrid import target_posture, transition
from brachiation_env.params import true_params
from brachiation_env.vector import LEAN_INFO_KEYS, BrachiationVectorEnv

ZERO3 = np.zeros(3)

B1 = "brachiation_env/VSABrachiatorBrachiation1-v0"
MULTI = "brachiation_env/VSABrachiatorMulti-v0"
EFFECTS = {
    "base": "true",
    "delay_steps": 2,
    "command_noise": [0.05, 0.05],
    "sensor_noise": [0.01] * 8,
    "perturbation.count": 3,
    "perturbation.width": 0.05,
    "perturbation.amplitude": [0.2, 1.0],
}
DRIFT = {
    "base": "true",
    "drift": [{"key": "link1.damping", "schedule": "random_walk", "rate": 0.05}],
}


def info_equal(a, b) -> bool:
    """Vector infos equal entry by entry (nested dicts, object arrays, masks)."""
    if isinstance(a, dict) or isinstance(b, dict):
        return (
            isinstance(a, dict)
            and isinstance(b, dict)
            and set(a) == set(b)
            and all(info_equal(a[k], b[k]) for k in a)
        )
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype == object or b.dtype == object:
        return a.shape == b.shape and all(
            info_equal(x, y) if isinstance(x, (dict, np.ndarray)) else x == y
            for x, y in zip(a.ravel(), b.ravel(), strict=True)
        )
    return a.shape == b.shape and np.array_equal(a, b)


def pair(env_id, n, mode=AutoresetMode.NEXT_STEP, **kwargs):
    vec = gym.make_vec(
        env_id, num_envs=n, vectorization_mode="vector_entry_point", info="full",
        autoreset_mode=mode, **kwargs,
    )  # fmt: skip
    sync = gym.make_vec(
        env_id,
        num_envs=n,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": mode},
        **kwargs,
    )
    return vec, sync


def random_actions(rng, n, n_act, grasp_p=0.05):
    a = rng.uniform(-1, 1, (n, n_act)).astype(np.float32)
    if n_act == 3:
        a[:, 2] = np.where(rng.random(n) < grasp_p, 1.0, -1.0)
    return a


def run_both(vec, sync, actions, check_info=True):
    """Step both with every action; assert equality; return the number of episode ends."""
    ends = 0
    for a in actions:
        r1, r2 = vec.step(a), sync.step(a)
        for x, y, what in zip(
            r1[:4], r2[:4], ("obs", "reward", "terminated", "truncated"), strict=True
        ):
            assert x.dtype == y.dtype and np.array_equal(x, y), what
        if check_info:
            assert info_equal(r1[4], r2[4])
        ends += int((r1[2] | r1[3]).sum())
    return ends


@pytest.mark.parametrize(
    "env_id, kwargs, steps",
    [
        (B1, {}, 800),  # 250-step episodes: truncations and autoresets
        (brachiation_env.ENV_ID, {"grasp": "auto", "time_limit": 1.0}, 600),
        (MULTI, {"grasp": "auto", "integrator": "euler", "substeps": 4, "time_limit": 2.0}, 400),
        (B1, {"plant": EFFECTS}, 600),  # delay, both noises, pulses: per-row draws
        (B1, {"plant": DRIFT, "time_limit": 0.5}, 300),  # drift: parameters change per reset
        (
            B1,
            {
                "plant": {
                    "base": "nominal",
                    "link1.coulomb": 0.02,
                    "servo.load_sensitivity": [0.2, 0.1],
                }
            },
            300,
        ),
    ],
)
def test_random_episodes_equal_sync_vector_env(env_id, kwargs, steps):
    vec, sync = pair(env_id, 4, **kwargs)
    o1, i1 = vec.reset(seed=7)
    o2, i2 = sync.reset(seed=7)
    assert np.array_equal(o1, o2) and info_equal(i1, i2)
    rng = np.random.default_rng(0)
    actions = [random_actions(rng, 4, vec.single_action_space.shape[0]) for _ in range(steps)]
    assert run_both(vec, sync, actions) > 0


@pytest.mark.parametrize("reseat", [True, False])
def test_grasps_transitions_and_the_last_grasp_equal_sync(reseat):
    """Every row grasps its bar on the first step (Δ and the phase swap), later the last bar."""
    vec, sync = pair(MULTI, 3, reseat=reseat)
    opts = {"phase": 1, "state": near_target_state(1)}
    assert np.array_equal(vec.reset(seed=1, options=opts)[0], sync.reset(seed=1, options=opts)[0])
    grasp = np.array([[0.0, 0.0, 1.0]] * 3, dtype=np.float32)
    r1, r2 = vec.step(grasp), sync.step(grasp)
    assert (r1[4]["grasp"] == "success").all() and (r1[4]["phase"] == 2).all()
    assert info_equal(r1[4], r2[4]) and np.array_equal(r1[0], r2[0])
    # the post-grasp state is Δ of the (re-seated) pre-grasp state
    pre = r1[4]["pre_grasp_state"][0]
    if reseat:
        pre = pre.copy()
        pre[:2] = target_posture(0.42, true_params().subsystem(2).robot)
    assert np.array_equal(vec.unwrapped._state[0], transition(pre))
    opts = {"phase": 2, "state": near_target_state(2)}
    vec.reset(options=opts, seed=3), sync.reset(options=opts, seed=3)
    r1, r2 = vec.step(grasp), sync.step(grasp)
    assert r1[2].all() and r1[4]["is_success"].all()
    assert (r1[4]["termination"] == "last bar grasped").all() and info_equal(r1[4], r2[4])
    rng = np.random.default_rng(2)
    run_both(vec, sync, [random_actions(rng, 3, 3, 0.3) for _ in range(50)])  # autoreset, misses


def test_a_grasp_under_delay_and_noise_equals_sync():
    """At a grasp the pending commands keep their physical meaning (u1 flips sign, docs/plant.md)
    and the pre-grasp state's sensor noise is drawn before the observation's, in the batched env
    as in the single env: the grasp step and the steps its flipped commands drive are equal."""
    plant = {"base": "true", "delay_steps": 2, "command_noise": [0.02, 0.02],
             "sensor_noise": [0.01] * 8}  # fmt: skip
    vec, sync = pair(MULTI, 3, plant=plant)
    opts = {"phase": 1, "state": near_target_state(1)}
    o1, _ = vec.reset(seed=5, options=opts)
    o2, _ = sync.reset(seed=5, options=opts)
    assert np.array_equal(o1, o2)
    # u1 = π/4 ≠ 0: the command pending at the grasp changes when its sign flips
    grasp = np.array([[0.5, 0.8, 1.0]] * 3, dtype=np.float32)
    r1, r2 = vec.step(grasp), sync.step(grasp)
    assert (r1[4]["grasp"] == "success").all() and (r1[4]["phase"] == 2).all()
    assert info_equal(r1[4], r2[4]) and np.array_equal(r1[0], r2[0])
    rng = np.random.default_rng(3)
    run_both(vec, sync, [random_actions(rng, 3, 3, 0.0) for _ in range(4)])


def test_state_bound_termination_equals_sync():
    """A start state at ‖x‖ = 999.9 leaves the bound in one step (test_env's case)."""
    x0 = np.zeros(8)
    x0[0], x0[2] = 999.1, 40.0
    vec, sync = pair(B1, 2)
    vec.reset(options={"state": x0}), sync.reset(options={"state": x0})
    a = np.zeros((2, 3), dtype=np.float32)
    r1, r2 = vec.step(a), sync.step(a)
    assert r1[2].all() and np.array_equal(r1[1], [-1e6, -1e6])
    assert (r1[4]["termination"] == "state bound").all() and info_equal(r1[4], r2[4])
    assert np.array_equal(r1[0][:, :8], np.tile(x0, (2, 1)))  # the pre-step state is kept
    run_both(vec, sync, [a] * 3)  # the next step resets (no RuntimeError)


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.DISABLED])
def test_other_autoreset_modes_equal_sync(mode):
    vec, sync = pair(B1, 3, mode, time_limit=0.2)
    vec.reset(seed=0), sync.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(70):
        a = random_actions(rng, 3, 3)
        r1, r2 = vec.step(a), sync.step(a)
        for x, y in zip(r1[:4], r2[:4], strict=True):
            assert np.array_equal(x, y)
        if mode == AutoresetMode.SAME_STEP:
            if "final_obs" in r2[4]:
                assert np.array_equal(r1[4]["_final_obs"], r2[4]["_final_obs"])
                for i in np.flatnonzero(r2[4]["_final_obs"]):
                    assert np.array_equal(r1[4]["final_obs"][i], r2[4]["final_obs"][i])
                assert info_equal(r1[4]["final_info"], r2[4]["final_info"])
        elif (r1[2] | r1[3]).any():
            mask = r1[2] | r1[3]
            with pytest.raises(RuntimeError, match="Disabled"):
                vec.step(a)
            o1, _ = vec.reset(options={"reset_mask": mask})
            o2, _ = sync.reset(options={"reset_mask": mask})
            assert np.array_equal(o1, o2)


def test_next_step_autoreset_semantics():
    """Gymnasium 1.x: the step after an end returns the reset observation, reward 0, no flags."""
    vec = gym.make_vec(B1, num_envs=2, time_limit=0.05)  # 5 steps; default mode: ours
    assert (
        isinstance(vec, BrachiationVectorEnv)
        and vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    )
    obs0, _ = vec.reset(seed=0)
    a = np.zeros((2, 3), dtype=np.float32)
    for _ in range(4):
        assert not vec.step(a)[3].any()
    assert vec.step(a)[3].all()
    obs, reward, term, trunc, info = vec.step(a)
    assert np.array_equal(obs, obs0) and np.array_equal(reward, [0.0, 0.0])
    assert not term.any() and not trunc.any() and (info["phase"] == 1).all()


def test_time_limit_from_make_vec_truncates_like_the_wrapper():
    """``max_episode_steps`` below the env's own count cuts without φ, as TimeLimit does."""
    vec, sync = pair(B1, 2, max_episode_steps=30)
    vec.reset(seed=0), sync.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = [random_actions(rng, 2, 3, 0.0) for _ in range(65)]
    assert run_both(vec, sync, acts) == 4  # two episodes of 30 steps per row


def test_seeding_per_sub_env_and_reset_mask():
    vec = gym.make_vec(B1, num_envs=3, plant=EFFECTS)
    singles = [gym.make(B1, plant=EFFECTS) for _ in range(3)]
    obs, _ = vec.reset(seed=[5, None, 9])
    assert np.array_equal(obs[0], singles[0].reset(seed=5)[0])
    assert np.array_equal(obs[2], singles[2].reset(seed=9)[0])
    obs2, _ = vec.reset(seed=11)  # 11, 12, 13
    assert np.array_equal(obs2[1], singles[1].reset(seed=12)[0])
    mask = np.array([False, True, False])
    obs3, info = vec.reset(seed=20, options={"reset_mask": mask})
    assert np.array_equal(obs3[0], obs2[0]) and np.array_equal(info["_phase"], mask)
    assert np.array_equal(obs3[1], singles[1].reset(seed=21)[0])


def test_lean_info_keys_and_masks():
    vec = gym.make_vec(MULTI, num_envs=2)
    _, info = vec.reset(seed=0, options={"phase": 1, "state": near_target_state(1)})
    assert set(info) == {k for k in LEAN_INFO_KEYS if k != "grasp_distance"} | {
        f"_{k}" for k in LEAN_INFO_KEYS if k != "grasp_distance"
    }
    _, _, _, _, info = vec.step(np.array([[0, 0, 1.0], [0, 0, -1.0]], dtype=np.float32))
    assert np.array_equal(info["_grasp_distance"], [True, False])
    assert 0.0 < info["grasp_distance"][0] < 0.04 and np.array_equal(info["phase"], [2, 1])
    assert info["is_success"].dtype == np.bool_ and not info["is_success"].any()


def test_bad_input_is_refused_and_changes_nothing():
    vec = gym.make_vec(B1, num_envs=2)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros((2, 3)))
    vec.reset(seed=0)
    state = vec.unwrapped._state.copy()
    with pytest.raises(ValueError, match=r"rows \[1\]"):
        vec.step(np.array([[0, 0, 0], [np.nan, 0, 0]]))
    with pytest.raises(ValueError, match="shape"):
        vec.step(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="real"):
        vec.step(np.zeros((2, 3), dtype=complex))
    assert np.array_equal(vec.unwrapped._state, state)
    with pytest.raises(ValueError, match="num_envs"):
        BrachiationVectorEnv(0)
    with pytest.raises(ValueError, match=r"num_envs must be in \[1, 100000\], got 1000000000"):
        BrachiationVectorEnv(10**9)  # refused at once (it never finished building before)
    with pytest.raises(TypeError, match="num_envs"):
        BrachiationVectorEnv(2.0)
    with pytest.raises(ValueError, match="info must be one of"):
        BrachiationVectorEnv(2, info="verbose")
    with pytest.raises(ValueError, match="autoreset_mode"):
        BrachiationVectorEnv(2, autoreset_mode="Sometimes")
    with pytest.raises(TypeError, match="unrecognized keyword"):
        BrachiationVectorEnv(2, sub_steps=3)
    with pytest.raises(ValueError, match="reset_mask"):
        vec.reset(options={"reset_mask": [True, False]})
    with pytest.raises(ValueError, match="seed"):
        vec.reset(seed=[1, 2, 3])


def test_render_returns_one_frame_per_sub_env():
    vec = gym.make_vec(B1, num_envs=2, render_mode="rgb_array")
    vec.reset(seed=0)
    vec.step(np.zeros((2, 3), dtype=np.float32))
    frames = vec.render()
    assert len(frames) == 2 and frames[0].ndim == 3 and frames[0].shape[2] == 3
    vec.close()


# --- the SB3 adapter (agents.baselines.vec_env) -------------------------------------------

HELPERS = ["time_observation", {"potential_shaping": {"gamma": 0.99}}, "horizon_termination"]


def sb3_pair(task, n, wrappers, plant=None, tmp_path=None):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.baselines.evaluate import _EnvFactory
    from agents.baselines.vec_env import BatchedTaskVecEnv

    mon = None if tmp_path is None else tmp_path / "batched"
    if mon is not None:
        mon.mkdir()
        (tmp_path / "dummy").mkdir()
    dummy = DummyVecEnv(
        [
            _EnvFactory(task, "true", None, None if tmp_path is None else str(tmp_path / "dummy" / f"env{i}"), wrappers, plant)
            for i in range(n)
        ]
    )  # fmt: skip
    batched = BatchedTaskVecEnv(task, n, {"plant": plant or "true"}, wrappers, mon)
    return dummy, batched


@pytest.mark.parametrize("wrappers", [[], HELPERS])
@pytest.mark.parametrize("task_name, phase", [("brachiation", 1), ("multi", 1)])
def test_sb3_adapter_equals_dummy_vec_env(task_name, phase, wrappers, tmp_path):
    """Reference: SB3's DummyVecEnv over make_task_env (TaskEpisode, Monitor, the helpers)."""
    from agents.baselines.tasks import task_spec

    task = task_spec(task_name, phase, time_limit=0.3)
    dummy, batched = sb3_pair(task, 3, wrappers, tmp_path=tmp_path)
    for v in (dummy, batched):
        v.seed(4)
    assert np.array_equal(dummy.reset(), batched.reset())
    assert batched.observation_space == dummy.observation_space
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(200):
        a = random_actions(rng, 3, 3, 0.1)
        o1, r1, d1, i1 = dummy.step(a)
        o2, r2, d2, i2 = batched.step(a)
        assert np.array_equal(o1, o2) and r1.dtype == r2.dtype and np.array_equal(r1, r2)
        assert np.array_equal(d1, d2)
        for x, y in zip(i1, i2, strict=True):
            assert x["TimeLimit.truncated"] == y["TimeLimit.truncated"]
            if "terminal_observation" in x:
                ends += 1
                assert np.array_equal(x["terminal_observation"], y["terminal_observation"])
                for k in (
                    "is_success",
                    "final_distance_m",
                    "min_distance_m",
                    "phases_grasped",
                    "grasp_distances_m",
                ):
                    assert x[k] == y[k], k
                ex, ey = dict(x["episode"]), dict(y["episode"])
                ex.pop("t"), ey.pop("t")
                assert ex == ey
    assert ends >= 3 * 6
    dummy.close(), batched.close()
    rows = lambda p: [line.split(",")[:2] for line in p.read_text().splitlines()[2:]]  # noqa: E731
    for i in range(3):
        assert rows(tmp_path / "dummy" / f"env{i}.monitor.csv") == rows(
            tmp_path / "batched" / f"env{i}.monitor.csv"
        )


def test_sb3_adapter_with_a_grasp_and_a_plant_spec():
    """Rows start 1 mm from the bar (set_options): the grasp, success and its distance."""
    from agents.baselines.tasks import task_spec

    task = task_spec("brachiation", 1, time_limit=0.3)
    dummy, batched = sb3_pair(task, 2, HELPERS, plant={"base": "true", "link1.coulomb": 0.01})
    for v in (dummy, batched):
        v.seed(0)
        v.set_options({"state": near_target_state(1)})
    assert np.array_equal(dummy.reset(), batched.reset())
    a = np.array([[0, 0, 1.0], [0, 0, -1.0]], dtype=np.float32)
    o1, r1, d1, i1 = dummy.step(a)
    o2, r2, d2, i2 = batched.step(a)
    assert np.array_equal(d1, [True, False]) and np.array_equal(d2, d1)
    assert np.array_equal(o1, o2) and np.array_equal(r1, r2)
    assert i2[0]["is_success"] and i2[0]["grasp_distances_m"] == i1[0]["grasp_distances_m"]
    assert 0 < i2[0]["grasp_distances_m"][0] < 0.04


def test_sb3_adapter_meets_the_vec_env_contract_and_trains():
    """SB3's VecEnv API (VecMonitor/VecNormalize wrap it) and a short PPO run on it."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecEnv, VecNormalize

    from agents.baselines.tasks import task_spec
    from agents.baselines.vec_env import BatchedTaskVecEnv

    venv = BatchedTaskVecEnv(task_spec("brachiation", 1), 4, {}, HELPERS)
    assert isinstance(venv, VecEnv) and venv.num_envs == 4
    assert venv.get_attr("dt") == [0.01] * 4 and venv.env_is_wrapped(object) == [False] * 4
    norm = VecNormalize(venv)
    model = PPO("MlpPolicy", norm, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(512)
    assert model.num_timesteps == 512
    obs = norm.reset()
    assert obs.shape == (4, 12) and np.isfinite(obs).all()


def test_sb3_adapter_horizon_termination_converts_only_the_envs_own_time_limit():
    """As the single-env ``HorizonTermination`` (tests/test_baselines.py): the env's own time
    limit (5 steps here) ends as terminated (``TimeLimit.truncated`` False), a Gymnasium
    ``max_episode_steps`` cut (3 steps, before the env's 5) stays a truncation (True)."""
    from agents.baselines.tasks import task_spec
    from agents.baselines.vec_env import BatchedTaskVecEnv

    task = task_spec("brachiation", 1, time_limit=0.05)
    a = np.array([[0.0, -1.0, -1.0]], dtype=np.float32)  # never grasp
    for kwargs, steps, cut in (({}, 5, False), ({"max_episode_steps": 3}, 3, True)):
        venv = BatchedTaskVecEnv(task, 1, kwargs, ["horizon_termination"])
        venv.reset()
        for k in range(1, steps + 1):
            *_, done, infos = venv.step(a)
            assert bool(done[0]) == (k == steps)
        assert infos[0]["TimeLimit.truncated"] is cut and infos[0]["episode"]["l"] == steps
        venv.close()


def test_sb3_adapter_a_grasp_exactly_at_the_tolerance_is_a_success():
    """A grasp 1 mm short of the bar ends brachiation 1 as a success whose final and closest
    distances are the grasp's (TaskEpisode's rule, tests/test_baselines.py). The env's rule (``BrachiationEnv``: a grasp succeeds iff distance <= grasp_tolerance):
    with ``grasp_tolerance`` set to the very distance of a grasp (measured on a first run), the
    same grasp is a success in the adapter's episode statistics too, as in the env."""
    from agents.baselines.tasks import task_spec
    from agents.baselines.vec_env import BatchedTaskVecEnv

    task = task_spec("brachiation", 1, time_limit=0.3)
    a = np.array([[0.0, 0.0, 1.0]], dtype=np.float32)

    def grasp(kwargs):
        venv = BatchedTaskVecEnv(task, 1, kwargs)
        venv.set_options({"state": near_target_state(1)})
        venv.reset()
        *_, done, infos = venv.step(a)
        venv.close()
        assert done[0]
        return infos[0]

    first = grasp({})
    g = first["grasp_distances_m"][0]
    assert 0 < g < 0.04
    # TaskEpisode: a success's final and closest distances are its last grasp's
    assert first["final_distance_m"] == first["min_distance_m"] == g
    info = grasp({"grasp_tolerance": g})
    assert info["is_success"] and info["phases_grasped"] == 1
    assert info["grasp_distances_m"] == [g] and info["final_distance_m"] == g


def test_sb3_adapter_a_termination_cut_on_the_same_step_is_no_truncation():
    """SB3's ``DummyVecEnv`` sets ``TimeLimit.truncated = truncated and not terminated``: a
    success on the step a ``max_episode_steps`` cut (1 step) also truncates is a termination
    (no bootstrap), ``TimeLimit.truncated`` False."""
    from agents.baselines.tasks import task_spec
    from agents.baselines.vec_env import BatchedTaskVecEnv

    venv = BatchedTaskVecEnv(
        task_spec("brachiation", 1, time_limit=0.3), 1, {"max_episode_steps": 1}
    )
    venv.set_options({"state": near_target_state(1)})
    venv.reset()
    *_, done, infos = venv.step(np.array([[0.0, 0.0, 1.0]], dtype=np.float32))
    venv.close()
    assert done[0] and infos[0]["is_success"] and infos[0]["TimeLimit.truncated"] is False


def test_sb3_adapter_one_grasp_of_three_is_no_success_as_in_dummy_vec_env():
    """``multi`` (3 phases): row 0 grasps its first bar at step 1 and then never again, row 1
    never grasps (0.1 s = 10 steps). Reference: DummyVecEnv over make_task_env (TaskEpisode:
    success only when every phase's bar is grasped; tests/test_baselines.py checks it by hand):
    no success, 1 and 0 phases grasped, the same distances."""
    from agents.baselines.tasks import task_spec

    task = task_spec("multi", time_limit=0.1)
    dummy, batched = sb3_pair(task, 2, [])
    for v in (dummy, batched):
        v.seed(0)
        v.set_options({"state": near_target_state(0)})
        v.reset()
    grasp = np.array([[0, 0, 1.0], [0, -1.0, -1.0]], dtype=np.float32)
    never = np.tile(np.array([0, -1.0, -1.0], dtype=np.float32), (2, 1))
    for k in range(10):
        _, _, d1, i1 = dummy.step(grasp if k == 0 else never)
        _, _, d2, i2 = batched.step(grasp if k == 0 else never)
        assert np.array_equal(d1, d2) and d2.all() == (k == 9)
    assert [i["phases_grasped"] for i in i2] == [1, 0]
    assert [i["is_success"] for i in i2] == [False, False]
    for x, y in zip(i1, i2, strict=True):
        for k in ("is_success", "final_distance_m", "min_distance_m", "grasp_distances_m"):
            assert x[k] == y[k], k
    dummy.close(), batched.close()


#: Sensor noise: a reset's observation depends on the row's seed (and its RNG's state).
NOISY_SENSORS = {"base": "true", "sensor_noise": [0.01] * 8}


def test_sb3_adapter_takes_each_rows_options_and_uses_the_seeds_once_as_dummy_vec_env():
    """Mutants: every row reset with row 0's options; rows whose options differ only in
    ``phase`` reset as one group (the task's first phase in the group's key); the seeds of
    ``seed()`` used again at the next ``reset()``. Reference: SB3's DummyVecEnv over
    make_task_env (each row its own options, ``TaskEpisode`` lets a ``phase`` option
    override the first phase, seeds and options used by one reset only): ``multi``'s row 0
    starts in phase 2 at the last bar and grasps it, row 1 in phase 1 from the same state."""
    from agents.baselines.tasks import task_spec

    task = task_spec("multi", time_limit=0.3)
    dummy, batched = sb3_pair(task, 2, [], plant=NOISY_SENSORS)
    x, firsts = near_target_state(2), []
    for v in (dummy, batched):
        v.seed(3)
        v.set_options([{"phase": 2, "state": x}, {"phase": 1, "state": x}])
        firsts.append(v.reset())
    assert np.array_equal(firsts[0], firsts[1])
    a = np.array([[0, 0, 1.0], [0, -1.0, -1.0]], dtype=np.float32)
    (o1, r1, d1, i1), (o2, r2, d2, i2) = dummy.step(a), batched.step(a)
    assert np.array_equal(d1, [True, False]) and np.array_equal(d2, d1)
    assert np.array_equal(o1, o2) and np.array_equal(r1, r2)
    assert i1[0]["grasp_distances_m"] == i2[0]["grasp_distances_m"] and i2[0]["phases_grasped"]
    seconds = [v.reset() for v in (dummy, batched)]  # no seeds now: the rows' RNGs go on
    assert np.array_equal(seconds[0], seconds[1])
    assert not np.array_equal(seconds[1][1], firsts[1][1])  # row 1: not seed 4 again
    dummy.close(), batched.close()


def test_sb3_adapter_attributes_of_the_indices_given_as_dummy_vec_env():
    """Mutant: ``get_attr`` ignores ``indices`` (every row's attribute). Reference: SB3's
    DummyVecEnv, one entry per index given (an int or a list), the set one's value."""
    from agents.baselines.tasks import task_spec

    dummy, batched = sb3_pair(task_spec("brachiation", 1, time_limit=0.3), 3, [])
    for v in (dummy, batched):
        assert v.get_attr("dt") == [0.01] * 3
        assert v.get_attr("dt", indices=[2]) == v.get_attr("dt", indices=1) == [0.01]
        v.set_attr("marker", 7, indices=[1])
        assert v.get_attr("marker", indices=1) == [7]
        assert v.env_method("get_wrapper_attr", "marker", indices=[1]) == [7]
    dummy.close(), batched.close()


@pytest.mark.parametrize(
    "helper, error",
    [
        ({"potential_shaping": {"gamma": 0.0}}, ValueError),
        ({"potential_shaping": {}}, ValueError),  # no gamma (the adapter raised KeyError)
        ({"potential_shaping": {"gamma": 0.99, "scale": 0.0}}, ValueError),
        ({"potential_shaping": {"gamma": 0.99, "discount": 0.9}}, TypeError),
        ({"time_observation": {"max_steps": 0}}, ValueError),
        ({"time_observation": {"max_steps": 2.5}}, ValueError),
        ({"time_observation": {"max_steps": True}}, ValueError),
    ],
)
def test_sb3_adapter_refuses_the_helper_arguments_the_wrappers_refuse(helper, error):
    """Mutants: the adapter's checks of ``gamma`` (in (0, 1]), ``scale`` (> 0) and of unknown
    keywords removed or loosened. Reference: the helper wrappers over one env
    (``make_task_env``): ``PotentialShaping``'s and ``TimeObservation``'s ``ValueError``,
    Python's ``TypeError`` for a keyword the wrapper does not take.

    Defect (fixed): the adapter took ``max_steps`` through ``int()``: 0 gave a NaN time entry
    (0 / 0) at every reset, 2.5 and ``True`` became 2 and 1 steps."""
    from agents.baselines.tasks import make_task_env, task_spec
    from agents.baselines.vec_env import BatchedTaskVecEnv

    task = task_spec("brachiation", 1)
    with pytest.raises(error):
        make_task_env(task, wrappers=[helper])
    with pytest.raises(error):
        BatchedTaskVecEnv(task, 1, {}, [helper])


def test_sb3_adapter_snapshot_keeps_the_pending_seeds_and_refuses_bad_steps_and_seeds():
    """Mutants: ``restore`` drops the snapshot's pending seeds (those of ``seed()`` not yet
    used by a reset); ``restore`` accepts negative step counts or a bool seed. Reference:
    the adapter itself without the snapshot round trip (the next reset's observations, which
    depend on the seeds through the sensor noise) and ``restore``'s documented ValueError,
    which changes nothing."""
    from agents.baselines.tasks import task_spec
    from agents.baselines.vec_env import BatchedTaskVecEnv

    task = task_spec("brachiation", 1, time_limit=0.3)
    a, b = (BatchedTaskVecEnv(task, 2, {"plant": NOISY_SENSORS}) for _ in range(2))
    a.reset(), b.reset()
    for v in (a, b):
        v.step(np.zeros((2, 3), dtype=np.float32))
    a.seed(5)
    snap = a.snapshot()
    b.restore(snap)
    assert np.array_equal(a.reset(), b.reset())
    before = b.snapshot()
    for key, value in (("steps", [-1, 0]), ("seeds", [True, None])):
        with pytest.raises(ValueError, match=key):
            b.restore({**snap, key: value})
        assert b.snapshot() == before
    a.close(), b.close()


# --- vector env: returned arrays are the caller's --------------------------------------


LEAN = ("phase", "distance_to_bar", "terminal_cost", "is_success")


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_results_kept_by_the_caller_equal_single_envs_later(mode):
    """Missing copies: returned obs, flags or info arrays that alias the env's buffers change
    at the next step. Every result of a run is kept (no copy) and compared at the end with
    the single envs stepped alongside (the reference, bit for bit), through a grasp (phase
    1 -> 2), truncations and autoresets (back to phase 0), so the phases change too."""
    n, steps = 2, 14
    opts = {"phase": 1, "state": near_target_state(1)}
    vec = BrachiationVectorEnv(n, autoreset_mode=mode, time_limit=0.05)
    singles = [BrachiationEnv(time_limit=0.05) for _ in range(n)]
    kept = [vec.reset(seed=3, options=opts)]
    first = [s.reset(seed=3 + i, options=opts) for i, s in enumerate(singles)]
    rng = np.random.default_rng(4)
    ref = []
    done = [False] * n
    for k in range(steps):
        a = rng.uniform(-1, 1, (n, 3))
        a[:, 2] = 1.0 if k == 0 else -1.0  # both rows grasp the 0.42 m bar at the first step
        kept.append(vec.step(a))
        rows = []
        for i, s in enumerate(singles):
            if done[i] and mode == AutoresetMode.NEXT_STEP:
                o, info = s.reset()
                rows.append((o, 0.0, False, False, info))
                done[i] = False
                continue
            o, r, te, tr, info = s.step(a[i])
            if (te or tr) and mode == AutoresetMode.SAME_STEP:
                o, info = s.reset()
            done[i] = te or tr
            rows.append((o, r, te, tr, info))
        ref.append(rows)
    assert np.array_equal(kept[0][0], np.stack([f[0] for f in first]))
    for key in LEAN:
        assert np.array_equal(kept[0][1][key], [f[1][key] for f in first])
    phases = []
    for (obs, rew, term, trunc, info), rows in zip(kept[1:], ref, strict=True):
        assert np.array_equal(obs, np.stack([r[0] for r in rows]))
        assert np.array_equal(rew, [r[1] for r in rows])
        assert np.array_equal(term, [r[2] for r in rows])
        assert np.array_equal(trunc, [r[3] for r in rows])
        for key in LEAN:
            assert np.array_equal(info[key], [r[4][key] for r in rows]), key
        phases.append(info["phase"][0])
    assert phases[0] == 2 and 0 in phases  # the grasp, then the autoreset to phase 0
    assert sum(int(r[3].sum()) for r in kept[1:]) == 2 * n  # 5-step episodes: 2 ends per row


def test_the_lean_is_success_is_false_at_the_state_bound():
    """Mutant: the lean ``is_success`` taken from ``terminations`` (a "state bound" end
    would count as a success). Reference: the single env's ``info["is_success"]`` (False at
    the state bound, True only at the last grasp)."""
    x0 = np.zeros(8)
    x0[0], x0[2] = 999.1, 40.0  # one step leaves ‖x‖ <= 1e3
    vec = BrachiationVectorEnv(2)
    vec.reset(options={"state": x0})
    single = BrachiationEnv()
    single.reset(options={"state": x0})
    _, r, term, _, info = vec.step(np.zeros((2, 3)))
    _, r1, term1, _, info1 = single.step(ZERO3)
    assert term1 and info1["termination"] == "state bound" and info1["is_success"] is False
    assert np.array_equal(r, [r1, r1]) and term.all()
    assert info["is_success"].dtype == np.bool_
    assert np.array_equal(info["is_success"], [False, False])
    # and the last grasp is a success in both (phase 2 grasps the 0.46 m bar)
    opts = {"phase": 2, "state": near_target_state(2)}
    vec.reset(options=opts)
    single.reset(options=opts)
    _, _, term, _, info = vec.step(np.tile([0.0, 0.0, 1.0], (2, 1)))
    _, _, term1, _, info1 = single.step(np.array([0.0, 0.0, 1.0]))
    assert term1 and info1["is_success"] is True
    assert np.array_equal(info["is_success"], [True, True]) and term.all()


def test_a_vector_env_restored_under_drift_uses_the_drifted_parameters():
    """Mutant: ``restore`` does not reload the rows' parameters from the restored sub-envs.
    Under a drifting plant a later episode's parameters differ from the base plant's, so a
    vector env built afresh and restored mid-episode must step with the drifted ones.
    Reference: the vector env that took the snapshot, stepped on (bit for bit)."""
    drift = {"base": "true", "drift": [{"key": "link1.damping", "schedule": "linear", "rate": 0.5}]}
    make = lambda: BrachiationVectorEnv(2, plant=drift, time_limit=0.05)  # noqa: E731
    a = make()
    a.reset(seed=[1, 2])
    rng = np.random.default_rng(5)
    for _ in range(8):  # one 5-step episode, its autoreset (episode 1: drifted), 2 steps in it
        a.step(rng.uniform(-1, 1, a.action_space.shape))
    assert [e.episode for e in a.envs] == [1, 1]
    assert a.envs[0].episode_plant != a.envs[0].plant  # the drift changed the parameters
    b = make()
    b.restore(a.snapshot())
    for _ in range(2):
        act = rng.uniform(-1, 1, a.action_space.shape)
        ra, rb = a.step(act), b.step(act)
        for x, y in zip(ra[:4], rb[:4], strict=True):
            assert np.array_equal(x, y)


# --- unequal link lengths: the subsystems' geometry differs ------------------------------

#: A plant whose links differ in length (0.46 m and 0.38 m): subsystem 2 swaps them, so a
#: posture computed with the wrong subsystem's robot puts the gripper off the bar.
UNEQUAL = {"base": "true", "link2.length": 0.38}


def test_default_start_states_hold_the_previous_bar_with_unequal_links():
    """Mutant: the default start state of a phase computed with the current subsystem's
    robot instead of the previous phase's. Reference: geometry — at the nominal start of
    phase j the free gripper holds the bar just left, ``bars[j-1]`` m behind the held bar
    (kinematics of ``dynamics.gripper_position`` with the subsystem's own link lengths)."""
    bars = (0.40, 0.42, 0.46)
    env = BrachiationEnv(plant=UNEQUAL)
    assert [env._sub_params[i].robot.link1.length for i in (1, 2)] == [0.46, 0.38]
    for phase in (2, 1, 2):  # from phase 0, 2 and 1: the previous phase's subsystem differs
        obs, info = env.reset(options={"phase": phase})
        robot = env._sub_params[env.phases[phase].subsystem].robot
        r = gripper_position(env.state[:2], robot)
        assert r[0] == pytest.approx(-bars[phase - 1], abs=1e-12)
        assert r[1] == pytest.approx(0.0, abs=1e-12)
        assert obs[8] == pytest.approx(bars[phase] + bars[phase - 1], abs=1e-12)
        assert info["distance_to_bar"] == pytest.approx(bars[phase] + bars[phase - 1], abs=1e-12)
        assert np.array_equal(env.state[2:], np.zeros(6))  # at rest, motors at zero


def _unequal_near_target(phase: int, bars=(0.40, 0.42, 0.46)) -> np.ndarray:
    env = BrachiationEnv(plant=UNEQUAL)
    x = np.zeros(8)
    x[:2] = target_posture(bars[phase] - 0.001, env._sub_params[env.phases[phase].subsystem].robot)
    return x


@pytest.mark.parametrize("reseat", [True, False])
def test_the_vector_env_with_unequal_links_equals_single_envs_through_a_grasp(reseat):
    """Mutants of the batched grasp: the re-seat posture of the wrong subsystem, the link
    lengths of the old subsystem after Δ. Reference: the single env (bit for bit), and the
    geometry: right after a re-seated grasp the free gripper is on the bar just left."""
    opts = {"phase": 1, "state": _unequal_near_target(1)}
    vec = BrachiationVectorEnv(2, info="full", plant=UNEQUAL, reseat=reseat)
    singles = [BrachiationEnv(plant=UNEQUAL, reseat=reseat) for _ in range(2)]
    o, _ = vec.reset(seed=0, options=opts)
    assert np.array_equal(
        o, np.stack([s.reset(seed=i, options=opts)[0] for i, s in enumerate(singles)])
    )
    rng = np.random.default_rng(6)
    for k in range(7):
        a = np.array([[0.1, 0.4, 1.0], [-0.3, 0.6, 1.0]]) if k == 0 else rng.uniform(-1, 1, (2, 3))
        if k:
            a[:, 2] = -1.0
        obs, rew, term, trunc, info = vec.step(a)
        for i, s in enumerate(singles):
            o1, r1, te1, tr1, i1 = s.step(a[i])
            assert np.array_equal(obs[i], o1) and rew[i] == r1 and (term[i], trunc[i]) == (te1, tr1)
            for key in ("phase", "distance_to_bar", "terminal_cost", "grasp", "is_success"):
                assert info[key][i] == i1[key], (k, key)
            assert np.array_equal(info["gripper_position"][i], i1["gripper_position"])
            assert {c: info["cost_terms"][c][i] for c in i1["cost_terms"]} == i1["cost_terms"]
            assert not (te1 or tr1)  # no episode ends in these 7 steps
        if k == 0:
            assert list(info["grasp"]) == ["success"] * 2 and np.array_equal(info["phase"], [2, 2])
            if reseat:  # the gripper that let go is exactly on the 0.42 m bar behind
                assert np.allclose(info["gripper_position"], [[-0.42, 0.0]] * 2, atol=1e-12)
            assert np.allclose(info["distance_to_bar"], 0.42 + 0.46, atol=0.01)


# --- vector env: reset mask and restore bounds --------------------------------------------


def test_an_empty_reset_mask_and_an_out_of_range_phase_are_refused():
    """Mutants: the all-False ``reset_mask`` accepted (a reset that resets nothing), the
    restored phase bound off by one (``phase == len(bars)`` would index past the compiled
    step's arrays). Reference: the single env refuses phase 3 of 3 bars the same way."""
    vec = BrachiationVectorEnv(2)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="at least one True"):
        vec.reset(options={"reset_mask": np.zeros(2, dtype=np.bool_)})
    good = vec.snapshot()
    bad = {**good, "rows": {**good["rows"], "phase": [0, 3]}}
    with pytest.raises(ValueError, match="'phase'"):
        vec.restore(bad)
    assert vec.snapshot() == good
    single = BrachiationEnv()
    single.reset(seed=0)
    with pytest.raises(ValueError, match="phase"):
        single.restore({**single.snapshot(), "phase": 3})
    vec.restore({**good, "rows": {**good["rows"], "phase": [0, 2]}})  # the last phase is fine
    assert np.array_equal(vec.snapshot()["rows"]["phase"], [0, 2])


# --- vector env: SameStep infos as SyncVectorEnv merges them ------------------------------


def test_same_step_infos_of_ended_rows_are_their_reset_infos_as_in_sync_vector_env():
    """Mutant: in ``SameStep`` the ending step's entries (``termination``, ``truncation``,
    cost terms, ``grasp_distance``) are not cleared before the row's reset info is added.
    Reference: Gymnasium's ``SyncVectorEnv`` over single envs, whose row info after an
    autoreset is the reset's info only (the step's goes to ``final_info``).

    Defect (fixed): a key that only ended rows reported stayed in the info with an all-False
    mask (``SyncVectorEnv`` never adds it), and ``final_info`` turned ``is_success`` into an
    object array (``None`` for the rows that did not end) instead of a bool array."""
    mode = AutoresetMode.SAME_STEP
    vec = BrachiationVectorEnv(2, info="full", autoreset_mode=mode, time_limit=0.05)
    sync = gym.vector.SyncVectorEnv(
        [lambda: BrachiationEnv(time_limit=0.05) for _ in range(2)], autoreset_mode=mode
    )
    opts = {"phase": 2, "state": near_target_state(2)}
    o1, i1 = vec.reset(seed=0, options=opts)
    o2, i2 = sync.reset(seed=0, options=opts)
    assert np.array_equal(o1, o2) and info_equal(i1, i2)
    rng = np.random.default_rng(7)
    ends = 0
    for k in range(7):
        a = rng.uniform(-1, 1, (2, 3))
        a[:, 2] = -1.0
        if k == 0:
            a[0] = [0.0, 0.0, 1.0]  # row 0 grasps the last bar: terminated at once
        r1, r2 = vec.step(a), sync.step(a)
        for x, y in zip(r1[:4], r2[:4], strict=True):
            assert np.array_equal(x, y)
        if k == 0:
            assert r1[2][0] and r1[4]["final_info"]["is_success"][0]
        assert info_equal(r1[4], r2[4]), k
        ends += int((r1[2] | r1[3]).sum())
    assert ends >= 3  # the last grasp, then truncations after 5 steps
