"""Exact resume (agents.baselines.resume): a run resumed from a checkpoint is the whole run.

Reference: the same run without interruption, same seed. With the checkpoint's resume state
(the episodes in progress, the RNGs, gSDE's matrices) the resumed run must equal it exactly,
every evaluation of the curve and the training episodes, for every learner and both VecEnvs;
without it (an earlier release's checkpoint) the same runs differ after the checkpoint, which
shows the comparison can fail. The env snapshots under it are checked on their own against
the env stepped on without interruption.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
from test_checkpoint import TINY, _first_sitting

import brachiation_env
from agents.artifacts import ArtifactError
from agents.baselines import checkpoint as ckpt_mod
from agents.baselines import resume
from agents.baselines.train import BaselineConfig, train
from brachiation_env.env import DIVERGENCE_PENALTY, BrachiationEnv
from brachiation_env.vector import BrachiationVectorEnv

ZERO3 = np.zeros(3)

B1 = "brachiation_env/VSABrachiatorBrachiation1-v0"
#: Every effect that draws from an env's RNG or keeps state across steps and episodes.
NOISY = {
    "base": "true",
    "sensor_noise": [1e-3] * 8,
    "command_noise": [0.01, 0.01],
    "delay_steps": 2,
    "perturbation.count": 2,
    "perturbation.width": 0.05,
    "perturbation.amplitude": [0.1, 0.3],
    "drift": [{"key": "link1.damping", "schedule": "random_walk", "rate": 0.05}],
}
OFF_POLICY = {"learning_starts": 50, "batch_size": 32, "policy_kwargs": {"net_arch": [16, 16]}}
SETTINGS = {**TINY, "td3": OFF_POLICY, "tqc": OFF_POLICY}


def _config(algo, tmp_path, **kwargs):
    """A 640-step run of ``algo`` with a checkpoint every 256 steps into ``tmp_path/ckpt``."""
    return BaselineConfig(
        algo=algo, timesteps=640, eval_freq=128, overrides=SETTINGS[algo],
        checkpoint_dir=str(tmp_path / "ckpt"), checkpoint_freq=256, **kwargs,
    )  # fmt: skip


def _curve(res):
    return [
        (p.env_steps, p.J, p.final_distance_m, p.episodes, p.train_successes) for p in res.curve
    ]


def _outcome(res):
    return (_curve(res), res.final.J, res.train_episodes, res.first_success,
            res.best_train_distance_m)  # fmt: skip


def _monitor_rows(run_dir):
    """Every training episode of a run's Monitor CSVs (the earlier sittings' first), per env
    file, without the wall-clock column ``t``: (r, l, the task's episode keys)."""
    import csv

    rows: dict[str, list[tuple]] = {}
    root = run_dir / "monitor"
    sittings = sorted(root.glob("until-*"), key=lambda p: int(p.name.split("-")[1]))
    for folder in [*sittings, root]:
        for f in sorted(folder.glob("*.monitor.csv")):
            lines = f.read_text().splitlines()[1:]  # the first line is Monitor's JSON header
            for rec in csv.DictReader(lines):
                rows.setdefault(f.name, []).append(tuple(v for k, v in rec.items() if k != "t"))
    return rows


def _interrupted(cfg, tmp_path, monkeypatch):
    """The run, stopped at its first checkpoint and resumed: (first sitting's step, result)."""
    at = _first_sitting(cfg, tmp_path / "sitting1", monkeypatch)
    return at, train(cfg, tmp_path / "sitting2")


@pytest.mark.parametrize(
    "algo, vec_env",
    [("ppo", "batched"), ("ppo", "dummy"), ("sac", "batched"), ("sac", "dummy"),
     ("td3", "batched"), ("tqc", "batched")],
)  # fmt: skip
def test_a_resumed_run_is_the_uninterrupted_run(algo, vec_env, tmp_path, monkeypatch):
    cfg = _config(algo, tmp_path, vec_env=vec_env)
    full = train(replace(cfg, checkpoint_dir=None), tmp_path / "full")
    at, resumed = _interrupted(cfg, tmp_path, monkeypatch)
    assert 256 <= at < full.timesteps and resumed.resumed_at == [at]
    assert resumed.resumed_exactly == [True] and resumed.to_dict()["resumed_exactly"] == [True]
    assert max(p.env_steps for p in full.curve) > at  # evaluations after the checkpoint
    assert _outcome(resumed) == _outcome(full)
    # every training episode's return and statistics, the one across the checkpoint included
    episodes = _monitor_rows(tmp_path / "full")
    assert (
        _monitor_rows(tmp_path / "sitting2") == episodes and sum(map(len, episodes.values())) >= 2
    )


@pytest.mark.parametrize("vec_env", ["batched", pytest.param("dummy", marks=pytest.mark.slow)])
def test_a_resumed_run_without_helpers_is_the_uninterrupted_run(vec_env, tmp_path, monkeypatch):
    """The env as is (no wrappers, no ``VecNormalize``: the learner's observations are the
    env's own); TD3, whose action noise draws from NumPy's global generator."""
    cfg = _config("td3", tmp_path, vec_env=vec_env, helpers=False)
    full = train(replace(cfg, checkpoint_dir=None), tmp_path / "full")
    _, resumed = _interrupted(cfg, tmp_path, monkeypatch)
    assert resumed.resumed_exactly == [True] and _outcome(resumed) == _outcome(full)


@pytest.mark.parametrize(
    "algo, overrides, vec_env",
    [
        # SB3 vectorizes the OU noise over the envs in learn(), after the first apply
        ("td3", {"noise_type": "ornstein-uhlenbeck", "n_envs": 2, "train_freq": [1, "step"]},
         "batched"),
        pytest.param("td3", {"n_envs": 2, "train_freq": [1, "step"], "gradient_steps": -1},
                     "batched", marks=pytest.mark.slow),
        pytest.param("sac", {"n_envs": 2, "gradient_steps": -1, "sde_sample_freq": 3,
                             "learning_rate": "lin_0.001"}, "dummy", marks=pytest.mark.slow),
    ],
)  # fmt: skip
def test_several_envs_noise_and_schedules_resume_exactly(
    algo, overrides, vec_env, tmp_path, monkeypatch
):
    """Configurations found by an independent review of the module: several training envs
    (vectorized action noise, per-env gSDE matrices), Ornstein-Uhlenbeck noise, all gradient
    steps per rollout, gSDE resampled within a rollout, a linear learning-rate schedule.
    SB3's own ``evaluations.npz`` is the uninterrupted run's too."""
    cfg = replace(
        _config(algo, tmp_path, vec_env=vec_env), overrides={**SETTINGS[algo], **overrides}
    )
    full = train(replace(cfg, checkpoint_dir=None), tmp_path / "full")
    _, resumed = _interrupted(cfg, tmp_path, monkeypatch)
    assert resumed.resumed_exactly == [True] and _outcome(resumed) == _outcome(full)
    a, b = (
        np.load(tmp_path / "full" / "evaluations.npz"),
        np.load(tmp_path / "sitting2" / "evaluations.npz"),
    )
    assert a["timesteps"].tolist() == b["timesteps"].tolist() and len(a["timesteps"]) >= 4
    assert np.array_equal(a["results"], b["results"])


def test_a_checkpoint_in_the_warm_up_resumes_exactly(tmp_path, monkeypatch):
    """SAC's first ``learning_starts`` actions are the action space's random samples: a
    checkpoint within them must restore the action space's generator (a mutation pass that
    dropped it was caught only by this test)."""
    cfg = replace(_config("sac", tmp_path), overrides={**SETTINGS["sac"], "learning_starts": 400})
    full = train(replace(cfg, checkpoint_dir=None), tmp_path / "full")
    at, resumed = _interrupted(cfg, tmp_path, monkeypatch)
    assert at < 400 and resumed.resumed_exactly == [True] and _outcome(resumed) == _outcome(full)


def test_capture_and_apply_restore_every_generator():
    """Python's ``random`` is not drawn by SB3's learners here (a mutation that drops its
    restore passes the run tests), so its round trip is checked directly, with the others."""
    import random

    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.baselines.tasks import make_task_env, task_spec

    venv = DummyVecEnv([lambda: make_task_env(task_spec("brachiation", 1))])
    model = SAC("MlpPolicy", venv, seed=0, device="cpu", learning_starts=10)
    model._last_obs = venv.reset()
    state = resume.capture(model, venv)
    draws = lambda: (random.random(), np.random.random(), torch.rand(1).item(),  # noqa: E731
                     model.action_space.sample().tolist())  # fmt: skip
    first = draws()
    resume.apply(model, venv, state)
    assert draws() == first


def test_a_run_resumed_twice_is_the_uninterrupted_run(tmp_path, monkeypatch):
    cfg = replace(_config("sac", tmp_path), checkpoint_freq=192)
    full = train(replace(cfg, checkpoint_dir=None), tmp_path / "full")
    a = _first_sitting(cfg, tmp_path / "s1", monkeypatch)
    b = _first_sitting(cfg, tmp_path / "s2", monkeypatch)
    resumed = train(cfg, tmp_path / "s3")
    assert resumed.resumed_at == [a, b] and a < b and resumed.resumed_exactly == [True, True]
    assert _outcome(resumed) == _outcome(full)


def test_another_vec_env_resumes_as_a_continued_run(tmp_path, monkeypatch):
    """``--vec-env`` is not part of a run's identity (the same numbers), so a run may resume on
    another VecEnv: the resume state, taken of the other one, is left aside with a warning."""
    cfg = _config("sac", tmp_path, vec_env="dummy")
    _first_sitting(cfg, tmp_path / "s1", monkeypatch)
    with pytest.warns(UserWarning, match="other training envs"):
        resumed = train(replace(cfg, vec_env="batched"), tmp_path / "s2")
    assert resumed.resumed_exactly == [False] and resumed.timesteps == 640


def test_without_the_resume_state_the_run_is_a_continued_one(tmp_path, monkeypatch):
    """An earlier release's checkpoint (no resume.json) still resumes, but not exactly: the
    curve after the checkpoint differs (SAC, the run of the test above)."""
    cfg = _config("sac", tmp_path)
    full = train(replace(cfg, checkpoint_dir=None), tmp_path / "full")
    at = _first_sitting(cfg, tmp_path / "sitting1", monkeypatch)
    (tmp_path / "ckpt" / "resume.json").unlink()
    resumed = train(cfg, tmp_path / "sitting2")
    assert resumed.resumed_exactly == [False]
    before = [c for c in _curve(full) if c[0] <= at]
    assert [c for c in _curve(resumed) if c[0] <= at] == before
    assert _curve(resumed) != _curve(full)


@pytest.mark.parametrize("vec_env", ["batched", pytest.param("dummy", marks=pytest.mark.slow)])
def test_a_noisy_drifting_plant_repeats_and_resumes_exactly(vec_env, tmp_path, monkeypatch):
    """Sensor and command noise, a delay line, torque pulses and a random-walk drift: two
    uninterrupted runs are equal (the evaluation env is seeded from the run's seed), and the
    resumed run equals them (the envs' RNGs, delay lines, pulses and walks are restored)."""
    cfg = _config("sac", tmp_path, vec_env=vec_env, plant=NOISY)
    a = train(replace(cfg, checkpoint_dir=None), tmp_path / "a")
    b = train(replace(cfg, checkpoint_dir=None), tmp_path / "b")
    assert _outcome(a) == _outcome(b)
    _, resumed = _interrupted(cfg, tmp_path, monkeypatch)
    assert resumed.resumed_exactly == [True] and _outcome(resumed) == _outcome(a)
    assert _monitor_rows(tmp_path / "sitting2") == _monitor_rows(tmp_path / "a")


def test_a_resume_state_that_does_not_fit_is_refused(tmp_path, monkeypatch):
    cfg = _config("sac", tmp_path)
    _first_sitting(cfg, tmp_path / "sitting1", monkeypatch)
    path = tmp_path / "ckpt" / "resume.json"
    good = json.loads(path.read_text())
    opened = _record_closes(monkeypatch)
    for broken, match in [
        ({**good, "train_env": {**good["train_env"], "returns": [0.0, 0.0]}}, "'returns'"),
        (_changed(good, ["eval_env", "kind"], "batched"), "a normalize VecEnv's state"),
        ({**good, "num_timesteps": good["num_timesteps"] + 1}, "at step"),
        ({**good, "rng": {**good["rng"], "torch": None}}, "torch's RNG state"),
        ({**good, "last_obs": {**good["last_obs"], "shape": [3]}}, "last_obs"),
        ({**good, "rng": {**good["rng"], "python": [3, [1, 2], None]}}, "state vector"),
        (_with_monitor(good, {"rewards": ["x"]}), "Monitor.rewards must be of kind"),
        ({**good, "ep_info_buffer": [{"r": "x"}]}, "episode buffers"),
        ({**good, "last_obs": {**good["last_obs"], "data": [None] * 13}}, "last_obs"),
        (_nan_obs(good), "last_obs: data must be finite"),
        # found by an independent review: values that passed the checks, then failed mid-run
        (_changed(good, ["rng", "python", 1, 0], 2**64), "fit the run"),
        (_changed(good, ["rng", "numpy", "gauss"], 10**400), "fit the run"),
        (_with_monitor(good, {"needs_reset": True}), "must be reset"),
        (_with_monitor(good, {"rewards": [{"float": "nan"}]}), "Monitor.rewards"),
        (
            _changed(good, ["sde", 0, 0], {"dtype": "float32", "shape": [1, 1], "data": [0.5]}),
            "exploration_mat must be float32 of shape",
        ),
        (
            _changed(good, ["train_env", "inner", "snapshot", "venv", "was_reset"], False),
            "must be reset",
        ),
    ]:
        path.write_text(json.dumps(broken))
        with pytest.raises(ArtifactError, match=match):
            train(cfg, tmp_path / "again")
        # the refused run closed its training and evaluation envs (the Monitor CSVs)
        assert len(opened) == 2 and all(opened), (match, opened)
        opened.clear()
    path.write_text("{not json")
    with pytest.raises(ArtifactError, match="not valid JSON"):
        train(cfg, tmp_path / "again")
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ArtifactError, match="nested too deeply"):
        train(cfg, tmp_path / "again")
    state = tmp_path / "ckpt" / "state.json"
    st = json.loads(state.read_text())
    del st["callback"]["elapsed_s"]
    state.write_text(json.dumps(st))
    path.write_text(json.dumps(good))
    with pytest.raises(ArtifactError, match="state.json does not fit"):
        train(cfg, tmp_path / "again")


def _record_closes(monkeypatch):
    """Every VecEnv ``train`` makes from now on, as a list (one per env) of its ``close`` calls."""
    import agents.baselines.train as train_mod

    opened: list[list[bool]] = []
    make = train_mod.make_vec_env

    def recording(*args, **kwargs):
        env, closes = make(*args, **kwargs), []
        close = env.close

        def counted():
            closes.append(True)
            close()

        env.close = counted
        opened.append(closes)
        return env

    monkeypatch.setattr(train_mod, "make_vec_env", recording)
    return opened


def _changed(good, where, value):
    st = json.loads(json.dumps(good))
    node = st
    for k in where[:-1]:
        node = node[k]
    node[where[-1]] = value
    return st


def test_the_command_refuses_a_resume_state_that_is_not_json_before_any_work(
    tmp_path, monkeypatch, capsys
):
    from test_checkpoint import _interrupt_after_first_checkpoint, _ppo_argv

    from experiments.cli import main as cli_main

    out = tmp_path / "run"
    argv = _ppo_argv(out)
    _interrupt_after_first_checkpoint(monkeypatch)
    with pytest.raises(RuntimeError, match="_KilledError"):
        cli_main(argv)
    monkeypatch.undo()
    state = tmp_path / "run.partial" / "brachiation1-ppo-s0" / "resume.json"
    assert json.loads(state.read_text())["format"] == resume.RESUME_FORMAT
    state.write_text("[1, 2")
    capsys.readouterr()
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not valid JSON" in err[0] and not out.exists()
    # the checkpoint's state.json is checked before any work too
    state.unlink()
    st_path = state.with_name("state.json")
    st = json.loads(st_path.read_text())
    st["callback"]["num_timesteps"] = "many"
    st_path.write_text(json.dumps(st))
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "its state does not fit" in err[0] and not out.exists()


def _nan_obs(good):
    st = json.loads(json.dumps(good))
    st["last_obs"]["data"][0] = float("nan")
    return st


def _with_monitor(good, change):
    """``good`` with ``change`` in the evaluation env's Monitor (a DummyVecEnv's wrappers)."""
    st = json.loads(json.dumps(good))
    layers = st["eval_env"]["inner"]["envs"][0]
    monitor = next(lay for lay in layers if lay["class"].endswith("Monitor"))
    monitor["state"].update(change)
    return st


def test_an_unknown_wrapper_leaves_the_checkpoint_without_resume_state(tmp_path):
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import DummyVecEnv

    class Unknown(gym.Wrapper):
        pass

    venv = DummyVecEnv([lambda: Unknown(gym.make(B1))])
    model = SAC("MlpPolicy", venv, seed=0, device="cpu", **{"learning_starts": 10})
    model._last_obs = venv.reset()
    with pytest.raises(resume.NotResumableError, match="Unknown"):
        resume.capture(model, venv)
    seen = {}
    real = ckpt_mod.save_checkpoint

    def keep(folder, model, venv, identity, callback, run_dir, exact=None):
        seen["exact"] = exact
        real(folder, model, venv, identity, callback, run_dir, exact)

    ckpt_mod.save_checkpoint = keep
    try:
        from agents.baselines.callbacks import checkpoint_callback

        cb = checkpoint_callback(tmp_path / "c", 1, {}, _NoCurve(), tmp_path / "run", venv)
        (tmp_path / "run").mkdir()
        cb.init_callback(model)
        cb.on_training_start({}, {})
        model.num_timesteps = cb.num_timesteps = 5
        cb.on_rollout_start()
    finally:
        ckpt_mod.save_checkpoint = real
    assert seen == {"exact": None} and not (tmp_path / "c" / "resume.json").exists()
    assert (tmp_path / "c" / "state.json").is_file()


class _NoCurve:
    def state(self):
        return {}


def test_the_json_codec_keeps_every_float_exactly():
    values = [0.1, -0.0, 1e-320, 2.0**-1074, 1.7976931348623157e308, float("inf"), -np.inf]
    back = resume.decode(json.loads(json.dumps(resume.encode({"v": values}), allow_nan=False)))
    assert [float.hex(v) for v in back["v"]] == [float.hex(float(v)) for v in values]
    assert np.isnan(resume.decode(resume.encode(float("nan"))))


# --- the env snapshots under it ------------------------------------------------------------


def _through_json(snap):
    return resume.decode(json.loads(json.dumps(resume.encode(snap), allow_nan=False)))


@pytest.mark.parametrize("plant", [None, NOISY])
def test_an_env_restored_from_its_snapshot_steps_on_bit_for_bit(plant):
    """Two envs: one steps on, the other is built afresh and restored from the first's
    snapshot mid-episode; both then take the same actions through resets (drift and pulses
    are drawn again at each) and must agree in every observation, reward and flag."""
    kwargs = {"time_limit": 0.5} if plant is None else {"plant": plant, "time_limit": 0.5}
    a = gym.make(B1, **kwargs).unwrapped
    a.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(17):
        a.step(rng.uniform(-1, 1, a.action_space.shape))
    b = gym.make(B1, **kwargs).unwrapped
    b.restore(_through_json(a.snapshot()))
    resets = 0
    for _ in range(200):
        act = rng.uniform(-1, 1, a.action_space.shape)
        ra, rb = a.step(act), b.step(act)
        assert np.array_equal(ra[0], rb[0]) and ra[1:4] == rb[1:4]
        if ra[2] or ra[3]:
            oa, ob = a.reset()[0], b.reset()[0]
            assert np.array_equal(oa, ob)
            resets += 1
    assert resets >= 3 and a.episode == b.episode
    if plant is not None:
        assert a.episode_plant == b.episode_plant != a.plant  # drifted alike


def test_a_vector_env_restored_from_its_snapshot_steps_on_bit_for_bit():
    make = lambda: BrachiationVectorEnv(3, plant=NOISY, time_limit=0.3, **{"grasp": "auto"})  # noqa: E731
    a = make()
    a.reset(seed=[1, 2, 3])
    rng = np.random.default_rng(1)
    for _ in range(11):
        a.step(rng.uniform(-1, 1, a.action_space.shape))
    b = make()
    b.restore(_through_json(a.snapshot()))
    for _ in range(120):
        act = rng.uniform(-1, 1, a.action_space.shape)
        ra, rb = a.step(act), b.step(act)
        for x, y in zip(ra[:4], rb[:4], strict=True):
            assert np.array_equal(x, y)


def test_a_snapshot_that_does_not_fit_is_refused_and_changes_nothing():
    env = gym.make(B1, plant=NOISY).unwrapped
    env.reset(seed=0)
    good = env.snapshot()
    before = json.dumps(good)
    for broken, match in [
        ({k: v for k, v in good.items() if k != "rng"}, "has the keys"),
        ({**good, "state": [0.0] * 7}, "shape"),
        ({**good, "state": [float("nan")] * 8}, "finite"),
        ({**good, "phase": 5}, "phase"),
        ({**good, "steps": -1}, "steps"),
        ({**good, "pending": [[0.0, 0.0]]}, "pending"),
        ({**good, "walk": {"link2.mass": 0.0}}, "walk"),
        ({**good, "walk": {"link1.damping": -1e3}}, "out of its range"),  # as at a reset
        ({**good, "walk": {"link1.damping": 1e5}}, "unstable"),
        ({**good, "rng": {"bit_generator": "Evil"}}, "bit_generator"),
        ({**good, "rng": {**good["rng"], "state": "x"}}, "PCG64"),
    ]:
        with pytest.raises(ValueError, match=match):
            env.restore(broken)
        assert json.dumps(env.snapshot()) == before
    assert brachiation_env.ENV_ID  # the package registered its ids


def test_a_vector_snapshot_out_of_range_is_refused_and_changes_nothing():
    """The compiled step indexes arrays with the rows' phases and trusts the bounds, so a
    snapshot's rows are checked (phase, steps, time, the state's norm) before anything is set."""
    env = BrachiationVectorEnv(2, plant=NOISY)
    env.reset(seed=[4, 5])
    env.step(np.zeros(env.action_space.shape))
    good = _through_json(env.snapshot())
    before = json.dumps(resume.encode(env.snapshot()))

    def rows(**change):
        return {**good, "rows": {**good["rows"], **change}}

    for broken, match in [
        (rows(phase=[0, 7]), "'phase'.* must be in"),
        (rows(phase=[-1, 0]), "'phase'.* must be in"),
        (rows(steps=[-3, 1]), "'steps'.* must be in"),
        (rows(time=[-0.5, 0.0]), "'time'.* must be in"),
        (rows(state=[[1e4] * 8, [0.0] * 8]), "norms"),
        (rows(terminations=[0.5, 0.0]), "bool"),
        ({**good, "envs": [good["envs"][0], {**good["envs"][1], "steps": -1}]}, "steps"),
        ({**good, "envs": good["envs"][:1]}, "2 env snapshots"),
    ]:
        with pytest.raises(ValueError, match=match):
            env.restore(broken)
        assert json.dumps(resume.encode(env.snapshot())) == before


def test_a_wrapper_state_that_is_not_finite_is_refused(tmp_path, monkeypatch):
    """A DummyVecEnv's wrapper layers (the batched env checks its own rows)."""
    cfg = _config("sac", tmp_path, vec_env="dummy")
    _first_sitting(cfg, tmp_path / "s1", monkeypatch)
    path = tmp_path / "ckpt" / "resume.json"
    st = json.loads(path.read_text())
    layers = st["train_env"]["inner"]["envs"][0]
    next(lay for lay in layers if lay["class"].endswith("PotentialShaping"))["state"]["phi"] = {
        "float": "inf"
    }
    path.write_text(json.dumps(st))
    with pytest.raises(ArtifactError, match="'phi'.* finite"):
        train(cfg, tmp_path / "s2")


@pytest.mark.parametrize(
    "where, value",
    [
        (("callback", "num_timesteps"), float("inf")),
        (("callback", "episodes"), "many"),
        (("callback", "episodes"), None),
        (("callback", "elapsed_s"), KeyError),
        (("callback", "resumed_at"), 5),
        (("callback",), KeyError),
        (("identity", "hyperparams"), KeyError),
        (("callback", "curve", 0, "J"), float("nan")),
    ],
)
def test_compare_refuses_a_malformed_checkpoint_state_naming_it(where, value):
    """Found by the same review: each raised another error than the ValueError promised."""
    from agents.baselines.config import run_identity
    from agents.baselines.records import checkpoint_record

    point = {"env_steps": 0, "episodes": 0, "train_successes": 0, "success_rate": 0.0,
             "final_distance_m": 0.3, "min_distance_m": 0.1, "J": 100.0, "wall_time_s": 1.0}  # fmt: skip
    st = {
        "identity": run_identity(BaselineConfig(algo="sac", timesteps=640), {"n_timesteps": 640}),
        "callback": {"curve": [point], "episodes": 0, "successes": 0, "first_success": None,
                     "best_distance": None, "eval_steps": 0, "elapsed_s": 1.0, "n_calls": 0,
                     "num_timesteps": 256, "resumed_at": []},
    }  # fmt: skip
    assert checkpoint_record(st, "ckpt")["in_progress"] == {"env_steps": 256, "budget": 640}
    node = st
    for k in where[:-1]:
        node = node[k]
    if value is KeyError:
        del node[where[-1]]
    else:
        node[where[-1]] = value
    with pytest.raises(ValueError, match="checkpoint 'ckpt': its state does not fit"):
        checkpoint_record(st, "ckpt")


@pytest.mark.slow
def test_every_kind_of_leaf_of_a_resume_state_corrupted(tmp_path, monkeypatch):
    """Leaves of a real resume state (sampled over its parts) each replaced by the values of
    ``tests/test_fuzz_files.py``: the resumed run is refused with an ``ArtifactError`` before
    any training, or it trains to its budget with finite numbers. Slow (about a minute)."""
    import math

    from test_fuzz_files import JSON_VALUES

    cfg = _config("sac", tmp_path)
    _first_sitting(cfg, tmp_path / "sitting1", monkeypatch)
    pristine = tmp_path / "pristine"
    shutil.copytree(tmp_path / "ckpt", pristine)  # a resumed run writes new checkpoints
    path = tmp_path / "ckpt" / "resume.json"
    good = json.loads(path.read_text())
    leaves = []

    def walk(node, where):
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, (*where, k))
        elif isinstance(node, list) and node:
            walk(node[0], (*where, 0))  # the first entry of each list stands for the others
            if len(node) > 1:
                walk(node[-1], (*where, len(node) - 1))
        else:
            leaves.append(where)

    walk(good, ())
    rng = np.random.default_rng(0)
    picked = [leaves[i] for i in rng.choice(len(leaves), size=min(40, len(leaves)), replace=False)]
    outcomes = {"refused": 0, "trained": 0}
    for where in picked:
        value = JSON_VALUES[int(rng.integers(len(JSON_VALUES)))]
        st = json.loads(json.dumps(good))
        node = st
        for k in where[:-1]:
            node = node[k]
        node[where[-1]] = value
        shutil.rmtree(tmp_path / "ckpt")
        shutil.copytree(pristine, tmp_path / "ckpt")
        path.write_text(json.dumps(st))
        shutil.rmtree(tmp_path / "again", ignore_errors=True)
        try:
            res = train(cfg, tmp_path / "again")
        except ArtifactError:
            outcomes["refused"] += 1
            continue
        assert all(math.isfinite(p.J) for p in res.curve), (where, value)
        outcomes["trained"] += 1
    print(f"\n{len(leaves)} leaves, {len(picked)} corrupted: {outcomes}")
    assert sum(outcomes.values()) == len(picked) and outcomes["refused"] > 0


def test_compare_shows_a_run_in_progress_from_its_checkpoint(tmp_path, monkeypatch):
    """``brachiation compare --runs OUT.partial``: each checkpoint is a row labelled with its
    progress, whose curve is the checkpoint's (the uninterrupted run's up to that step) and
    whose budget is the steps so far; a checkpoint being replaced is skipped."""
    from experiments import compare, compare_rows

    cfg = _config("sac", tmp_path)
    full = train(replace(cfg, checkpoint_dir=None), tmp_path / "full")
    partial = tmp_path / "run.partial" / cfg.label
    at = _first_sitting(replace(cfg, checkpoint_dir=str(partial)), tmp_path / "s1", monkeypatch)
    shutil.copytree(partial, partial.with_name(partial.name + ".writing"))
    recs = compare._records([tmp_path / "run.partial"], "baseline")
    assert len(recs) == 1 and recs[0]["in_progress"] == {"env_steps": at, "budget": 640}
    (row,) = compare_rows.baseline_rows(recs)
    assert row["method"] == f"SAC (in progress: {at:,} of 640 steps)" and row["budget"] == at
    assert row["true_plant_steps"] == [at] and row["seeds"] == [0]
    before = [(p.env_steps, p.J) for p in full.curve if p.env_steps <= at]
    assert [(p["env_steps"], p["J"]) for p in row["curves"][0]] == before
    assert row["final_distance_m"][0] == full.curve[len(before) - 1].final_distance_m
    (partial / "state.json").write_text('{"format": "agents.baselines.checkpoint"}')
    with pytest.raises(ValueError, match="not a training checkpoint"):
        compare._records([tmp_path / "run.partial"], "baseline")


# --- snapshots ---------------------------------------------------------------------------


def test_a_snapshot_after_the_state_bound_restores_the_ended_episode():
    """Mutant: ``restore`` drops the ``diverged`` flag. Reference: the env that took the
    snapshot, which refuses a further step (RuntimeError) until reset; so must the restored."""
    x0 = np.zeros(8)
    x0[0], x0[2] = 999.1, 40.0  # ‖x0‖ = 999.9: one step leaves the bound (test_env's case)
    a = BrachiationEnv()
    a.reset(seed=0, options={"state": x0})
    _, r, term, trunc, info = a.step(ZERO3)
    assert (r, term, trunc, info["termination"]) == (
        -DIVERGENCE_PENALTY,
        True,
        False,
        "state bound",
    )
    b = BrachiationEnv()
    b.restore(a.snapshot())
    for env in (a, b):
        with pytest.raises(RuntimeError, match="state bound"):
            env.step(ZERO3)
    assert np.array_equal(a.reset(seed=1)[0], b.reset(seed=1)[0])
    assert np.array_equal(a.step(ZERO3)[0], b.step(ZERO3)[0])


@pytest.mark.parametrize(
    "change, match",
    [
        ({"state": []}, "shape"),  # an empty list is no 8-vector
        ({"time": True}, "time"),  # a bool is no number (though True == 1)
        ({"steps": True}, "steps"),
        ({"extra": 0}, "has the keys"),  # a key the env does not know
    ],
)
def test_a_snapshot_with_a_wrong_leaf_is_refused_and_changes_nothing(change, match):
    """Mutants of ``snapshots``: empty arrays accepted for any shape, bools taken as
    numbers, extra keys accepted. Reference: the env's snapshot before the failed restore."""
    env = BrachiationEnv(time_limit=0.5)
    env.reset(seed=2)
    env.step(np.array([0.3, -0.2, -1.0]))
    good = env.snapshot()
    with pytest.raises(ValueError, match=match):
        env.restore({**good, **change})
    assert env.snapshot() == good


def test_a_snapshot_past_the_time_limit_restores():
    """Stepping past the env's own limit is allowed (## Episode End: further steps keep
    integrating), so its snapshot must restore. Defect (fixed): ``restore`` bounded
    ``steps`` by ``max_steps`` and refused it. Reference: the env that took the snapshot;
    the restored one continues bit for bit (another truncation with −φ every step)."""
    a = BrachiationEnv(time_limit=0.03)
    a.reset(seed=0)
    for k in range(1, 6):
        _, _, _, trunc, _ = a.step(ZERO3)
        assert trunc == (k >= 3)
    assert a.steps == 5
    b = BrachiationEnv(time_limit=0.03)
    b.restore(a.snapshot())
    assert b.steps == 5 and b.time == a.time
    for _ in range(3):
        ra, rb = a.step(np.array([0.5, 0.5, -1.0])), b.step(np.array([0.5, 0.5, -1.0]))
        assert np.array_equal(ra[0], rb[0]) and ra[1:4] == rb[1:4] and ra[3]
        assert (
            ra[4]["cost_terms"] == rb[4]["cost_terms"]
            and "terminal_position" in ra[4]["cost_terms"]
        )
    with pytest.raises(ValueError, match="steps"):
        b.restore({**a.snapshot(), "steps": -1})


def test_a_snapshot_before_the_first_reset_restores():
    """Mutant: ``restore`` bounds ``episode`` below by 0. Before the first reset the env's
    episode index is −1 (``__init__``; the first reset makes it 0), and that snapshot must
    restore: reference, a fresh env, which the restored one then equals step for step."""
    a, b = BrachiationEnv(time_limit=0.5), BrachiationEnv(time_limit=0.5)
    snap = a.snapshot()
    assert snap["episode"] == -1 and snap["rng"] is None
    b.restore(snap)
    assert b.episode == -1
    assert np.array_equal(a.reset(seed=4)[0], b.reset(seed=4)[0]) and a.episode == b.episode == 0
    act = np.array([0.3, -0.2, -1.0])
    ra, rb = a.step(act), b.step(act)
    assert np.array_equal(ra[0], rb[0]) and ra[1:4] == rb[1:4]


def test_a_snapshot_with_a_negative_time_is_refused_and_changes_nothing():
    """Mutant: ``restore`` drops its ``time >= 0`` check. The time since reset is never
    negative (``reset`` sets 0, each step adds dt > 0); reference: the env's own snapshot."""
    env = BrachiationEnv(time_limit=0.5)
    env.reset(seed=2)
    env.step(np.array([0.3, -0.2, -1.0]))
    good = env.snapshot()
    for time in (-0.5, -1e-9):
        with pytest.raises(ValueError, match=r"snapshot\['time'\] must be a finite number >= 0"):
            env.restore({**good, "time": time})
    assert env.snapshot() == good


def test_apply_replaces_the_episode_buffers_with_the_captured_ones():
    """SB3's ``ep_info_buffer`` and ``ep_success_buffer`` (its logged episode means) are the
    checkpoint's after ``apply``, not the checkpoint's appended to what the run held."""
    from collections import deque

    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.baselines.tasks import make_task_env, task_spec

    venv = DummyVecEnv([lambda: make_task_env(task_spec("brachiation", 1))])
    model = SAC("MlpPolicy", venv, seed=0, device="cpu", learning_starts=10)
    model._last_obs = venv.reset()
    model.ep_info_buffer = deque([{"r": -9.0, "l": 250, "t": 1.0}], maxlen=100)
    model.ep_success_buffer = deque([False], maxlen=100)
    state = resume.capture(model, venv)
    model.ep_info_buffer.append({"r": -8.0, "l": 250, "t": 2.0})
    model.ep_success_buffer.append(True)
    resume.apply(model, venv, state)
    assert list(model.ep_info_buffer) == [{"r": -9.0, "l": 250, "t": 1.0}]
    assert list(model.ep_success_buffer) == [False]


def _sac_on(venv):
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", venv, seed=0, device="cpu", learning_starts=10)
    model._last_obs = venv.reset()
    return model


def test_apply_restores_the_vecnormalize_returns_and_the_dummy_vec_envs_next_seeds():
    """``VecNormalize``'s discounted returns (its reward scaling goes on from them) and the
    seeds and options ``DummyVecEnv`` uses at its next reset come back as captured."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from agents.baselines.tasks import make_task_env, task_spec

    inner = DummyVecEnv([lambda: make_task_env(task_spec("brachiation", 1))])
    venv = VecNormalize(inner)
    model = _sac_on(venv)
    venv.returns = np.array([1.5])
    inner._seeds, inner._options = [7], [{"phase": 1}]
    state = resume.capture(model, venv)
    venv.returns = np.array([0.0])
    inner._seeds, inner._options = [None], [{}]
    resume.apply(model, venv, state)
    assert venv.returns.tolist() == [1.5]
    assert (inner._seeds, inner._options) == ([7], [{"phase": 1}])


def test_a_resume_state_whose_evaluation_env_must_be_reset_is_refused():
    """An evaluation env restored to a state before its first reset (``OrderEnforcing``'s
    ``_has_reset`` false) would fail at its first step: refused, naming the evaluation env."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.baselines.tasks import make_task_env, task_spec

    def venv():
        return DummyVecEnv([lambda: make_task_env(task_spec("brachiation", 1))])

    eval_env = venv()
    eval_env.reset()
    model = _sac_on(venv())
    state = resume.capture(model, eval_env)
    (layer,) = [
        lay for lay in state["eval_env"]["envs"][0]
        if lay["class"] == "gymnasium.wrappers.common.OrderEnforcing"
    ]  # fmt: skip
    layer["state"]["_has_reset"] = False
    with pytest.raises(ArtifactError, match="the evaluation env: an env that must be reset"):
        resume.apply(model, eval_env, state)


def test_apply_restores_the_ornstein_uhlenbeck_noise_state():
    """TD3's Ornstein-Uhlenbeck noise carries its last value into the next step's draw."""
    from stable_baselines3 import TD3
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.baselines.tasks import make_task_env, task_spec

    venv = DummyVecEnv([lambda: make_task_env(task_spec("brachiation", 1))])
    noise = OrnsteinUhlenbeckActionNoise(np.zeros(2), 0.1 * np.ones(2))
    model = TD3("MlpPolicy", venv, seed=0, device="cpu", action_noise=noise)
    model._last_obs = venv.reset()
    noise.noise_prev = np.array([0.25, -0.5])
    state = resume.capture(model, venv)
    noise.reset()
    resume.apply(model, venv, state)
    assert model.action_noise is noise and noise.noise_prev.tolist() == [0.25, -0.5]


def test_checkpoint_record_refuses_a_count_that_is_negative_or_a_bool_naming_it():
    from agents.baselines.config import run_identity
    from agents.baselines.records import checkpoint_record

    def state(point=None, first=None):
        p = {"env_steps": 0, "episodes": 0, "train_successes": 0, "success_rate": 0.0,
             "final_distance_m": 0.3, "min_distance_m": 0.1, "J": 100.0, "wall_time_s": 1.0}  # fmt: skip
        ident = run_identity(BaselineConfig(algo="sac", timesteps=640), {"n_timesteps": 640})
        return {"identity": ident,
                "callback": {"curve": [{**p, **(point or {})}], "episodes": 3, "first_success": first,
                             "best_distance": 0.2, "elapsed_s": 1.0, "num_timesteps": 256}}  # fmt: skip

    first = {"env_steps": 200, "episodes": 1, "final_distance_m": 0.01, "J": 7.0}
    rec = checkpoint_record(state(first=first), "ckpt")
    assert (rec["train_episodes"], rec["first_success"], rec["timesteps"]) == (3, first, 256)
    for st, what, value in [
        (state(point={"train_successes": -1}), "a curve point's train_successes", -1),
        (state(point={"episodes": True}), "a curve point's episodes", True),
        (state(first={**first, "env_steps": -5}), "first_success's env_steps", -5),
        (state(first={**first, "episodes": True}), "first_success's episodes", True),
    ]:
        with pytest.raises(ValueError, match=f"ckpt.*{what} must be an int >= 0, got {value!r}"):
            checkpoint_record(st, "ckpt")
