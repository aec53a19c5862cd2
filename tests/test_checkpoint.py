"""Checkpoint and resume of a baseline training run (agents.baselines.checkpoint).

Reference: the same run without interruption. Up to the checkpoint both runs are the same
computation (same seed), so their curves agree there exactly; the resumed run then continues
from the checkpoint's tensors, counters, replay buffer and normalisation to the same budget
(and, with the checkpoint's resume state, is the uninterrupted run: tests/test_resume.py).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agents.artifacts import NpzReader
from agents.baselines import checkpoint as ckpt_mod
from agents.baselines.train import BaselineConfig, train

TINY = {
    "ppo": {
        "n_envs": 2,
        "n_steps": 64,
        "batch_size": 64,
        "n_epochs": 1,
        "policy_kwargs": {"net_arch": [16]},
    },
    "sac": {"learning_starts": 50, "batch_size": 32, "policy_kwargs": {"net_arch": [16, 16]}},
}


class _KilledError(Exception):
    """Stands for the process being killed right after a checkpoint."""


def _interrupt_after_first_checkpoint(monkeypatch):
    real = ckpt_mod.save_checkpoint
    seen = []

    def save_then_stop(folder, model, *args, **kwargs):
        real(folder, model, *args, **kwargs)
        seen.append(int(model.num_timesteps))
        raise _KilledError

    monkeypatch.setattr(ckpt_mod, "save_checkpoint", save_then_stop)
    return seen


def _ppo_argv(out):
    """``brachiation baseline`` of a 384-step PPO run checkpointed every 128 steps into ``out``."""
    return [
        "baseline", "--algo", "ppo", "--seed", "0", "--timesteps", "384", "--eval-freq", "128",
        "--checkpoint-freq", "128", "--hyperparams", "n_envs=2", "n_steps=64", "batch_size=64",
        "n_epochs=1", "policy_kwargs={net_arch: [16]}", "--out", str(out),
    ]  # fmt: skip


def _first_sitting(cfg, run_dir, monkeypatch):
    """Train ``cfg`` until its first checkpoint is written, then stop: its env step."""
    seen = _interrupt_after_first_checkpoint(monkeypatch)
    with pytest.raises(_KilledError):
        train(cfg, run_dir)
    monkeypatch.undo()
    return seen[0]


@pytest.mark.parametrize("algo", ["sac"])  # PPO and the others: tests/test_resume.py
def test_an_interrupted_run_resumes_from_its_checkpoint(algo, tmp_path, monkeypatch):
    cfg = BaselineConfig(
        algo=algo, timesteps=640, eval_freq=128, overrides=TINY[algo],
        checkpoint_dir=str(tmp_path / "ckpt"), checkpoint_freq=256,
    )  # fmt: skip
    full = train(replace(cfg, checkpoint_dir=None), tmp_path / "full")
    at = _first_sitting(cfg, tmp_path / "sitting1", monkeypatch)
    assert 256 <= at < 640 and (tmp_path / "ckpt" / "state.json").is_file()
    if algo == "sac":  # the replay buffer is in the checkpoint
        with NpzReader(tmp_path / "ckpt" / "state.npz", "state", 2**30) as f:
            assert f.scalar("buffer_pos", "i") == at
    resumed = train(cfg, tmp_path / "sitting2")
    assert resumed.timesteps == full.timesteps == 640 and resumed.resumed_at == [at]
    steps = [p.env_steps for p in resumed.curve]
    assert steps == [p.env_steps for p in full.curve] and steps.count(0) == 1
    before = [p.J for p in full.curve if p.env_steps <= at]
    assert [p.J for p in resumed.curve if p.env_steps <= at] == before  # the same computation
    assert (tmp_path / "sitting2" / "monitor" / f"until-{at}").is_dir()
    assert resumed.to_dict()["resumed_at"] == [at] and np.isfinite(resumed.final.J)


def test_a_checkpoint_of_another_run_is_refused(tmp_path, monkeypatch):
    cfg = BaselineConfig(
        algo="ppo", timesteps=384, eval_freq=128, overrides=TINY["ppo"],
        checkpoint_dir=str(tmp_path / "ckpt"), checkpoint_freq=128,
    )  # fmt: skip
    _first_sitting(cfg, tmp_path / "a", monkeypatch)
    with pytest.raises(ValueError, match="belongs to another run"):
        train(replace(cfg, seed=1), tmp_path / "b")


def test_the_command_resumes_from_out_partial_and_removes_it(tmp_path, monkeypatch, capsys):
    """``brachiation baseline`` twice with the same arguments: the second run resumes."""
    from experiments.cli import main as cli_main
    from experiments.records import read_json

    out = tmp_path / "run"
    argv = _ppo_argv(out)
    seen = _interrupt_after_first_checkpoint(monkeypatch)
    with pytest.raises(RuntimeError, match="_KilledError"):  # the run's failure, reported
        cli_main(argv)
    partial = tmp_path / "run.partial"
    assert not out.exists() and (partial / "brachiation1-ppo-s0" / "state.json").is_file()
    monkeypatch.undo()
    # the same run with another budget into the same --out is refused before any work
    other = [a if a != "384" else "512" for a in argv]
    assert cli_main(other) == 2 and "holds a checkpoint of another run" in capsys.readouterr().err
    assert cli_main(argv) == 0
    printed = capsys.readouterr()
    bar = printed.err  # the progress bar (on by default) starts at the checkpoint
    assert f" {seen[0]}/384 " in bar and " 0/384 " not in bar
    assert (
        f"brachiation1-ppo-s0: resumes from its checkpoint at {seen[0]:,} env steps, exactly"
        in printed.out
    )
    res = read_json(out / "results.json")
    assert res["resumed_at"] == seen and res["timesteps"] == 384 and not partial.exists()


def test_a_diverging_learner_is_a_result_not_a_crash(tmp_path, monkeypatch):
    """SAC's log-std turned NaN on one seed of the first brachiation at ~2e5 steps (torch's
    Normal then raised in SB3's training step). Here the weights are poisoned at the first
    training step from the 300th env step on (the config trains every 8 steps): the run ends there, records where, keeps the curve up to its last evaluation
    (which becomes the final one) and saves no agent; an error with finite weights still
    propagates."""
    import torch
    from stable_baselines3 import SAC

    real = SAC.train

    def poisoned(self, *args, **kwargs):
        if self.num_timesteps >= 300:
            with torch.no_grad():
                next(self.actor.parameters()).fill_(float("nan"))
            raise ValueError("Expected parameter scale ... but found invalid values")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(SAC, "train", poisoned)
    cfg = BaselineConfig(algo="sac", timesteps=640, eval_freq=128, overrides=TINY["sac"])
    res = train(cfg, tmp_path / "run")
    rec = res.to_dict()
    at = rec["diverged"]["at_step"]
    assert at == res.timesteps and 300 <= at < 300 + 8  # the first training step from 300 on
    assert rec["diverged"]["last_evaluation_at_step"] == 256 == res.curve[-1].env_steps
    assert rec["diverged"]["error"].startswith("Expected parameter scale")
    assert [p.env_steps for p in res.curve] == [0, 128, 256]
    assert res.final.J == res.curve[-1].J and res.final.per_episode == []
    assert not (tmp_path / "run" / "agent").exists()

    def failing(self, *args, **kwargs):  # a bug, not a divergence: the weights are finite
        raise ValueError("something else")

    monkeypatch.setattr(SAC, "train", failing)
    with pytest.raises(ValueError, match="something else"):
        train(replace(cfg, timesteps=200), tmp_path / "run2")
    monkeypatch.undo()
    assert train(replace(cfg, timesteps=128), tmp_path / "ok").to_dict()["diverged"] is None


def test_a_continued_run_is_reproducible(tmp_path, monkeypatch):
    """A checkpoint without its resume state (an earlier release's) resumes as a continued
    run, not the uninterrupted one; still, two resumptions from copies of it give the same
    curve to the last digit (that an exact resume is the uninterrupted run:
    tests/test_resume.py)."""
    import shutil

    cfg = BaselineConfig(
        algo="sac", timesteps=640, eval_freq=128, overrides=TINY["sac"],
        checkpoint_dir=str(tmp_path / "ckpt"), checkpoint_freq=256,
    )  # fmt: skip
    _first_sitting(cfg, tmp_path / "sitting1", monkeypatch)
    (tmp_path / "ckpt" / "resume.json").unlink()
    shutil.copytree(tmp_path / "ckpt", tmp_path / "copy")
    a = train(cfg, tmp_path / "a")
    b = train(replace(cfg, checkpoint_dir=str(tmp_path / "copy")), tmp_path / "b")
    assert a.resumed_at == b.resumed_at and len(a.curve) == 6
    assert a.resumed_exactly == b.resumed_exactly == [False]
    assert [(p.env_steps, p.J) for p in a.curve] == [(p.env_steps, p.J) for p in b.curve]


def test_a_checkpoint_keeps_a_wrapped_replay_buffer_the_counters_and_the_normalisation(tmp_path):
    """``save_checkpoint`` then ``load_checkpoint`` into a fresh SAC: 20 transitions in a
    16-transition buffer (wrapped: ``pos`` 4, ``full``), two of them time-outs, the counters
    and the entropy coefficient come back as written; the VecNormalize statistics are saved."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from agents.baselines.tasks import make_task_env, task_spec

    def model():
        venv = VecNormalize(DummyVecEnv([lambda: make_task_env(task_spec("brachiation", 1))]))
        return SAC("MlpPolicy", venv, seed=0, device="cpu", buffer_size=16,
                   policy_kwargs={"net_arch": [8]}), venv  # fmt: skip

    a, venv = model()
    rb, rng = a.replay_buffer, np.random.default_rng(0)
    n_obs, n_act = rb.observations.shape[-1], rb.actions.shape[-1]
    for i in range(20):
        rb.add(rng.normal(size=(1, n_obs)), rng.normal(size=(1, n_obs)),
               rng.uniform(-1, 1, (1, n_act)), np.array([float(i)]), np.array([i % 5 == 4]),
               [{"TimeLimit.truncated": i % 10 == 9}])  # fmt: skip
    a.num_timesteps, a._n_updates, a._episode_num = 20, 7, 3
    a.log_ent_coef.data[...] = 0.25
    assert (rb.pos, rb.full, int(rb.timeouts.sum())) == (4, True, 2)
    (tmp_path / "run").mkdir()
    ckpt_mod.save_checkpoint(tmp_path / "ckpt", a, venv, {"config": {}}, {}, tmp_path / "run")
    assert (tmp_path / "ckpt" / "vecnormalize.npz").is_file()
    b, _ = model()
    ckpt_mod.load_checkpoint(tmp_path / "ckpt", b)
    assert (b.replay_buffer.pos, b.replay_buffer.full) == (4, True)
    assert (b.num_timesteps, b._n_updates, b._episode_num) == (20, 7, 3)
    assert b.log_ent_coef.item() == 0.25
    for key in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        assert np.array_equal(getattr(b.replay_buffer, key), getattr(rb, key)), key


def test_read_state_refuses_another_format_and_finds_none_in_an_empty_folder(tmp_path):
    import json

    from agents.artifacts import ArtifactError

    assert ckpt_mod.read_state(tmp_path) is None
    (tmp_path / "state.json").write_text(json.dumps({"format": "other", "identity": {}}))
    with pytest.raises(ArtifactError, match="is not a training checkpoint's state"):
        ckpt_mod.read_state(tmp_path)
    good = {"format": ckpt_mod.CHECKPOINT_FORMAT, "identity": {"config": {}}}
    (tmp_path / "state.json").write_text(json.dumps(good))
    assert ckpt_mod.read_state(tmp_path) == good


def test_checkpoints_default_to_a_tenth_of_the_budget_and_keep_the_resolved_hyperparameters(
    tmp_path, monkeypatch
):
    """No ``checkpoint_freq``: every 640 // 10 = 64 env steps (SAC collects 8 at a time, so the
    first is at step 64); the identity holds the hyperparameters with the overrides applied
    (``learning_starts`` 50, ``batch_size`` 32; the shipped sac.yml has 1000 and 256)."""
    cfg = BaselineConfig(algo="sac", timesteps=640, eval_freq=640, overrides=TINY["sac"],
                         checkpoint_dir=str(tmp_path / "ckpt"))  # fmt: skip
    assert _first_sitting(cfg, tmp_path / "s1", monkeypatch) == 64
    hp = ckpt_mod.read_state(tmp_path / "ckpt")["identity"]["hyperparams"]
    assert (hp["learning_starts"], hp["batch_size"], hp["train_freq"]) == (50, 32, 8)


def test_checkpoints_at_the_first_rollout_start_after_each_multiple_of_the_frequency(
    monkeypatch,
):
    """Mutants: the first due step taken as the current one (a checkpoint at the start of a
    run); the due step itself not due (``>`` for ``>=``); the next due step counted on from
    the last due step instead of from the checkpoint's step; the training env checkpointed
    instead of the ``VecNormalize`` under it (``get_vec_normalize_env``). Rollouts of varying length
    (TD3's per-episode rollouts) start at steps 0, 200, 210, 300, 320 with ``freq`` 64.
    Reference by hand (``checkpoint_callback``'s rule: the first rollout start at or after
    each multiple of ``freq`` passed since the last checkpoint): checkpoints at 200 (next
    due 256), 300 (next 320) and 320, each of the ``VecNormalize`` found under the training
    env. A run resumed at step 130 is next due at 192."""
    from types import SimpleNamespace

    from agents.baselines import resume
    from agents.baselines.callbacks import checkpoint_callback

    saved = []
    monkeypatch.setattr(resume, "capture", lambda model, eval_env: None)
    monkeypatch.setattr(
        ckpt_mod, "save_checkpoint", lambda _f, model, venv, *a: saved.append((model.t, venv))
    )

    def run(start, rollouts):
        saved.clear()
        model = SimpleNamespace(t=start, num_timesteps=start, logger=None,
                                get_env=lambda: "outer", get_vec_normalize_env=lambda: "norm")  # fmt: skip
        cb = checkpoint_callback(None, 64, {}, SimpleNamespace(state=dict), None, None)
        cb.init_callback(model)
        cb.on_training_start({}, {})
        for t in rollouts:
            model.t = model.num_timesteps = cb.num_timesteps = t
            cb.on_rollout_start()
        return [t for t, _ in saved], {v for _, v in saved}

    assert run(0, [0, 200, 210, 300, 320]) == ([200, 300, 320], {"norm"})
    assert run(130, [130, 180, 192]) == ([192], {"norm"})
