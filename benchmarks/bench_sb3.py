"""Env throughput under stable-baselines3, beside gymnasium's Acrobot-v1, in one run.

Measures, for the first-brachiation task env (``agents.baselines``: the registered true plant,
task wrapper, SB3 ``Monitor``; optionally the helper wrappers) and for ``Acrobot-v1`` (made
with ``gymnasium.make`` and wrapped in the same ``Monitor``):

1. vectorised stepping with random actions (pre-drawn, seeded): ``DummyVecEnv`` with 1 and 8
   envs, ``SubprocVecEnv`` with 2 envs (one process each), env steps per second;
2. PPO training (``MlpPolicy``, SB3 defaults but ``n_steps=256``, ``batch_size=256``,
   ``n_epochs=4``; one torch thread) on ``DummyVecEnv(8)`` and ``SubprocVecEnv(2)``: env steps
   per second of ``model.learn`` (policy inference and gradient steps included).

Each figure is the best of ``--repeats`` after a warm-up (the machine is shared). Run::

    python benchmarks/bench_sb3.py [--steps 20000] [--train-steps 8192] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from typing import Any

import numpy as np

SEED = 2024


class _Acrobot:
    """Picklable factory of a Monitor-wrapped Acrobot-v1."""

    def __call__(self) -> Any:
        import gymnasium as gym
        from stable_baselines3.common.monitor import Monitor

        return Monitor(gym.make("Acrobot-v1"))


class _Brachiation:
    """Picklable factory of the first-brachiation task env."""

    def __init__(self, helpers: bool) -> None:
        self.helpers = helpers

    def __call__(self) -> Any:
        import brachiation_env  # noqa: F401
        from agents.baselines.tasks import make_task_env, task_spec

        wrappers = (
            ["time_observation", {"potential_shaping": {"gamma": 0.99}}, "horizon_termination"]
            if self.helpers
            else []
        )
        return make_task_env(task_spec("brachiation", 1), "true", wrappers=wrappers)


def _vec(factory: Any, n: int, kind: str) -> Any:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    fns = [factory] * n
    return DummyVecEnv(fns) if kind == "dummy" else SubprocVecEnv(fns, start_method="spawn")


def step_rate(factory: Any, n: int, kind: str, steps: int, repeats: int) -> float:
    """Env steps per second of random actions through a VecEnv (best of ``repeats``)."""
    venv = _vec(factory, n, kind)
    venv.seed(SEED)
    venv.action_space.seed(SEED)
    venv.reset()
    per = max(1, steps // n)
    actions = [np.stack([venv.action_space.sample() for _ in range(n)]) for _ in range(per)]
    for a in actions[: min(200, per)]:  # warm-up (numba kernels, processes)
        venv.step(a)
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        for a in actions:
            venv.step(a)
        best = max(best, per * n / (time.perf_counter() - t0))
    venv.close()
    return best


def train_rate(factory: Any, n: int, kind: str, steps: int, repeats: int) -> float:
    """Env steps per second of ``PPO.learn`` (best of ``repeats``)."""
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    venv = _vec(factory, n, kind)
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, n_epochs=4, seed=SEED, device="cpu")
    model.learn(256 * n)  # warm-up
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        model.learn(steps, reset_num_timesteps=True)
        best = max(best, model.num_timesteps / (time.perf_counter() - t0))
    venv.close()
    return best


def main() -> None:
    """Run every measurement and print the table (and the JSON with ``--json``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000, help="random steps per measurement")
    parser.add_argument("--train-steps", type=int, default=8192, help="PPO steps per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    args = parser.parse_args()

    envs = {
        "brachiation1 (task env)": _Brachiation(False),
        "brachiation1 + helpers": _Brachiation(True),
        "Acrobot-v1": _Acrobot(),
    }
    setups = [("dummy", 1), ("dummy", 8), ("subproc", 2)]
    results: dict[str, Any] = {
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0],
        },
        "random_steps_per_s": {},
        "ppo_train_steps_per_s": {},
    }
    print(f"{'env':<26} {'setup':<12} {'random steps/s':>15} {'PPO train steps/s':>18}")
    for name, fac in envs.items():
        for kind, n in setups:
            key = f"{kind}x{n}"
            r = step_rate(fac, n, kind, args.steps, args.repeats)
            results["random_steps_per_s"].setdefault(name, {})[key] = r
            t = None
            if n > 1:
                t = train_rate(fac, n, kind, args.train_steps, args.repeats)
                results["ppo_train_steps_per_s"].setdefault(name, {})[key] = t
            print(
                f"{name:<26} {key:<12} {r:>15,.0f} {'—' if t is None else f'{t:,.0f}':>18}",
                flush=True,
            )
    ref = results["random_steps_per_s"]["Acrobot-v1"]
    ours = results["random_steps_per_s"]["brachiation1 (task env)"]
    results["ratio_to_acrobot"] = {k: ours[k] / ref[k] for k in ref}
    print(
        "brachiation1 / Acrobot-v1 (random steps):",
        ", ".join(f"{k} {v:.2f}x" for k, v in results["ratio_to_acrobot"].items()),
    )
    results["machine"]["load_avg_1min_end"] = os.getloadavg()[0]
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
