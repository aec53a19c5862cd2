"""``python -m experiments.tuning``: a zoo Optuna study exported as a zoo-format config.

Reference for the conversions: rl_zoo3's ``hyperparams_opt`` (batch_size = 2**batch_size_pow,
gamma = 1 - one_minus_gamma, net sizes "tiny" = 64 and "medium" = 256 per layer, SAC/TD3 nets
"small" = [64, 64], TD3's action noise sigma = noise_std, gradient_steps = train_freq). The
study is built here with Optuna alone (rl_zoo3 is imported only by the tool, in a subprocess:
importing it patches Gymnasium's TimeLimit for the whole process).
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("rl_zoo3") is None, reason="rl_zoo3 not installed (the test extra)"
)

ROOT = Path(__file__).resolve().parents[1]

PPO_TRIAL = {
    "batch_size_pow": 7, "n_steps_pow": 9, "one_minus_gamma": 0.002, "one_minus_gae_lambda": 0.05,
    "learning_rate": 3e-4, "ent_coef": 1e-6, "clip_range": 0.3, "n_epochs": 5,
    "max_grad_norm": 0.8, "net_arch": "tiny", "activation_fn": "tanh",
}  # fmt: skip
TD3_TRIAL = {
    "one_minus_gamma": 0.01, "batch_size_pow": 8, "learning_rate": 1e-3, "train_freq": 4,
    "tau": 0.005, "noise_type": "normal", "noise_std": 0.25, "net_arch": "small",
}  # fmt: skip


def _study(tmp_path: Path, name: str, trials: list[tuple[dict, float]]) -> str:
    import optuna
    from optuna.distributions import CategoricalDistribution as C
    from optuna.distributions import FloatDistribution as F
    from optuna.distributions import IntDistribution as I

    def dist(v):
        if isinstance(v, str) or v is None:
            return C(
                ["tiny", "small", "medium", "tanh", "relu", "normal", "ornstein-uhlenbeck", None]
            )
        if isinstance(v, int):
            return I(0, 20)
        return F(0.0, 1.0)

    storage = f"sqlite:///{tmp_path / 'study.db'}"
    study = optuna.create_study(study_name=name, storage=storage, direction="maximize")
    for params, value in trials:
        study.add_trial(
            optuna.trial.create_trial(
                params=params, distributions={k: dist(v) for k, v in params.items()}, value=value
            )
        )
    study.add_trial(
        optuna.trial.create_trial(
            params=trials[0][0], distributions={k: dist(v) for k, v in trials[0][0].items()},
            state=optuna.trial.TrialState.PRUNED, intermediate_values={1: -9e9},
        )
    )  # fmt: skip
    return storage


def _export(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "experiments.tuning", *args],
        capture_output=True, text=True, timeout=300, cwd=cwd,
        env={**__import__("os").environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip


def test_the_best_ppo_trial_becomes_the_zoo_entry_the_zoo_would_train(tmp_path):
    worse = dict(PPO_TRIAL, learning_rate=1e-5, net_arch="medium")
    storage = _study(tmp_path, "s", [(worse, -500.0), (PPO_TRIAL, -120.5)])
    out = tmp_path / "export"
    res = _export(
        "--storage", storage, "--study", "s", "--algo", "ppo", "--task", "brachiation-1",
        "--trial-timesteps", "1000", "--out", str(out), "--command", "the search", cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    from agents.baselines.hyperparams import algo_kwargs, check_hyperparams, load_hyperparams

    hp = load_hyperparams("ppo", "brachiation", out / "ppo.yml")
    assert hp["batch_size"] == 2**7 and hp["n_steps"] == 2**9
    assert hp["gamma"] == pytest.approx(1 - 0.002, abs=1e-15)
    assert hp["gae_lambda"] == pytest.approx(1 - 0.05, abs=1e-15)
    assert hp["learning_rate"] == 3e-4 and hp["n_epochs"] == 5 and hp["clip_range"] == 0.3
    assert hp["policy_kwargs"] == {"net_arch": {"pi": [64], "vf": [64]}, "activation_fn": "tanh"}
    shaping = [w for w in hp["env_wrapper"] if isinstance(w, dict)][0]
    assert shaping == {"agents.baselines.wrappers.PotentialShaping": {"gamma": hp["gamma"]}}
    assert hp["use_sde"] is True and hp["n_envs"] == 8  # untuned keys kept from the shipped entry
    check_hyperparams("ppo", hp)
    import torch.nn as nn

    assert algo_kwargs("ppo", hp, 2)["policy_kwargs"]["activation_fn"] is nn.Tanh
    rec = json.loads((out / "study.json").read_text())
    assert rec["best"]["number"] == 1 and rec["best"]["value"] == -120.5
    assert rec["trials"] == {"COMPLETE": 2, "PRUNED": 1}
    assert rec["budget_env_steps_at_most"] == 3000 and rec["search_command"] == "the search"
    rows = (out / "trials.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[0].startswith("number,state,value")
    assert (out / "history.png").stat().st_size > 0
    assert "best trial 1" in res.stdout


def test_td3_action_noise_is_written_as_noise_type_and_std(tmp_path):
    storage = _study(tmp_path, "t", [(TD3_TRIAL, -10.0)])
    out = tmp_path / "export"
    res = _export(
        "--storage", storage, "--study", "t", "--algo", "td3", "--task", "swing-up",
        "--trial-timesteps", "10", "--out", str(out), cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    from agents.baselines.hyperparams import check_hyperparams, load_hyperparams

    hp = load_hyperparams("td3", "swing-up", out / "td3.yml")
    assert hp["noise_type"] == "normal" and hp["noise_std"] == 0.25
    assert hp["train_freq"] == 4 and hp["gradient_steps"] == 4  # the zoo's UTD of 1
    assert hp["policy_kwargs"]["net_arch"] == [64, 64] and hp["batch_size"] == 256
    check_hyperparams("td3", hp)


def test_usage_errors_exit_2_and_write_nothing(tmp_path):
    base = ["--study", "s", "--algo", "ppo", "--task", "brachiation-1", "--trial-timesteps", "5"]
    res = _export(
        "--storage", f"sqlite:///{tmp_path / 'none.db'}", *base, "--out", str(tmp_path / "o"),
        cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 2 and "no file" in res.stderr and res.stderr.count("\n") == 1
    assert not (tmp_path / "none.db").exists() and not (tmp_path / "o").exists()
    storage = _study(tmp_path, "s", [(PPO_TRIAL, 1.0)])
    res = _export("--storage", storage, *base[:-1], "0", "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert res.returncode == 2 and "--trial-timesteps must be >= 1" in res.stderr
    res = _export(
        "--storage", storage, *base[:1], "other", *base[2:], "--out", str(tmp_path / "o"),
        cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 2 and "cannot load study 'other'" in res.stderr
    assert not (tmp_path / "o").exists()
    # an untrusted storage: a file that is no database, a driver not installed, no URL at all
    (tmp_path / "junk.db").write_bytes(b"not a database" * 100)
    for bad, what in [
        (f"sqlite:///{tmp_path / 'junk.db'}", "DatabaseError"),
        ("mysql://host/db", "ImportError"),
        (str(tmp_path / "junk.db"), "ArgumentError"),
    ]:
        res = _export("--storage", bad, *base, "--out", str(tmp_path / "o"), cwd=tmp_path)
        assert res.returncode == 2 and "cannot load study 's'" in res.stderr, res.stderr
        assert what in res.stderr and res.stderr.count("\n") == 1, res.stderr
        assert not (tmp_path / "o").exists()
    (tmp_path / "o").mkdir()
    res = _export("--storage", storage, *base, "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert res.returncode == 2 and "exists" in res.stderr


def test_a_searched_config_with_n_envs_as_numeric_text_exports(tmp_path):
    """YAML reads ``n_envs: 8e0`` as the string "8e0", which the config checks accept as a
    number; the export read it with int() and failed ("invalid literal for int()")."""
    shipped = (ROOT / "agents" / "baselines" / "configs" / "ppo.yml").read_text()
    assert "  n_envs: 8\n" in shipped
    config = tmp_path / "ppo.yml"
    config.write_text(shipped.replace("  n_envs: 8\n", "  n_envs: 8e0\n"))
    storage = _study(tmp_path, "n", [(PPO_TRIAL, -1.0)])
    out = tmp_path / "export"
    res = _export(
        "--storage", storage, "--study", "n", "--algo", "ppo", "--task", "brachiation-1",
        "--trial-timesteps", "1000", "--config", str(config), "--out", str(out), cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("best trial 0") == 1
