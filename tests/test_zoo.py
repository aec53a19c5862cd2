"""The shipped configs run in rl-baselines3-zoo as they are (``python -m rl_zoo3.train``).

Reference: the zoo itself (``rl_zoo3``, installed by the ``test`` extra): its config reader
keys a ``-conf`` file by env id and imports the ``env_wrapper`` paths; a run must finish and
save its model and the config it ran with.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

# not imported here: importing rl_zoo3 patches Gymnasium's TimeLimit for the whole process
pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("rl_zoo3") is None, reason="rl_zoo3 not installed (the test extra)"
)

CONFIGS = Path(__file__).resolve().parents[1] / "agents" / "baselines" / "configs"


@pytest.mark.parametrize(
    "algo, env_id, params",
    [
        (
            "ppo",
            "brachiation_env/VSABrachiatorBrachiation1-v0",
            ["n_envs:2", "n_steps:32", "batch_size:32", "n_epochs:1"],
        ),
        ("sac", "brachiation_env/VSABrachiatorSwingUp-v0", ["learning_starts:50", "batch_size:32"]),
    ],
)
def test_the_zoo_trains_on_a_task_id_with_the_shipped_config(algo, env_id, params, tmp_path):
    cmd = [
        sys.executable, "-m", "rl_zoo3.train", "--algo", algo, "--env", env_id,
        "--gym-packages", "brachiation_env", "-conf", str(CONFIGS / f"{algo}.yml"),
        "-n", "128", "--eval-freq", "-1", "-f", str(tmp_path), "--seed", "0",
        "--device", "cpu", "--vec-env", "dummy", "--log-interval", "1", "-params", *params,
    ]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    run = tmp_path / algo / f"{env_id.replace('/', '-')}_1"
    assert (run / f"{env_id.replace('/', '-')}.zip").is_file()
    saved = (run / env_id.replace("/", "-") / "config.yml").read_text()
    assert "agents.baselines.wrappers.PotentialShaping" in saved  # the wrappers by path
