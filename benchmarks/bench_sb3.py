"""Env throughput under stable-baselines3, beside gymnasium's Acrobot-v1, in one run.

Measures, for the first-brachiation task env (``agents.baselines``: the registered true plant,
task wrapper, SB3 ``Monitor``; optionally the helper wrappers) and for ``Acrobot-v1`` (made
with ``gymnasium.make`` and wrapped in the same ``Monitor``):

1. vectorised stepping with random actions (pre-drawn, seeded): ``DummyVecEnv`` with 1 and 8
   envs, ``SubprocVecEnv`` with 2 envs (one process each), env steps per second;
   and the batched ``BatchedTaskVecEnv`` (``agents.baselines.vec_env``) with 8 and 64 rows;
2. PPO training (``MlpPolicy``, SB3 defaults but ``n_steps=256``, ``batch_size=256``,
   ``n_epochs=4``; one torch thread) on each multi-env setup: env steps per second of
   ``model.learn`` (policy inference and gradient steps included) and the share of its wall
   time spent inside the VecEnv (``step_wait``/``reset``), the rest being SB3's rollout
   bookkeeping, policy inference and updates.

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
        self.wrappers = (
            ["time_observation", {"potential_shaping": {"gamma": 0.99}}, "horizon_termination"]
            if helpers
            else []
        )

    def __call__(self) -> Any:
        import brachiation_env  # noqa: F401
        from agents.baselines.tasks import make_task_env, task_spec

        return make_task_env(task_spec("brachiation", 1), "true", wrappers=self.wrappers)


def _vec(factory: Any, n: int, kind: str) -> Any:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if kind == "batched":
        from agents.baselines.tasks import task_spec
        from agents.baselines.vec_env import BatchedTaskVecEnv

        return BatchedTaskVecEnv(task_spec("brachiation", 1), n, {}, factory.wrappers)
    fns = [factory] * n
    return DummyVecEnv(fns) if kind == "dummy" else SubprocVecEnv(fns, start_method="spawn")


def _timed(venv: Any) -> Any:
    """``venv`` wrapped so that the seconds spent inside it accumulate in ``.seconds``."""
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class Timed(VecEnvWrapper):
        seconds = 0.0

        def reset(self):
            t0 = time.perf_counter()
            out = self.venv.reset()
            Timed.seconds += time.perf_counter() - t0
            return out

        def step_wait(self):
            t0 = time.perf_counter()
            out = self.venv.step_wait()
            Timed.seconds += time.perf_counter() - t0
            return out

    return Timed(venv)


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


def train_rate(factory: Any, n: int, kind: str, steps: int, repeats: int) -> tuple[float, float]:
    """Env steps per second of ``PPO.learn`` and the VecEnv's share of its wall time (best run)."""
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    venv = _timed(_vec(factory, n, kind))
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, n_epochs=4, seed=SEED, device="cpu")
    model.learn(256 * n)  # warm-up
    best, share = 0.0, 0.0
    for _ in range(repeats):
        type(venv).seconds = 0.0
        t0 = time.perf_counter()
        model.learn(max(steps, 256 * n), reset_num_timesteps=True)
        wall = time.perf_counter() - t0
        if model.num_timesteps / wall > best:
            best, share = model.num_timesteps / wall, type(venv).seconds / wall
    venv.close()
    return best, share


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
    setups = [("dummy", 1), ("dummy", 8), ("subproc", 2), ("batched", 8), ("batched", 64)]
    results: dict[str, Any] = {
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0],
        },
        "random_steps_per_s": {},
        "ppo_train_steps_per_s": {},
        "ppo_env_share": {},
    }
    print(
        f"{'env':<26} {'setup':<12} {'random steps/s':>15} {'PPO train steps/s':>18} {'env share':>10}"
    )
    for name, fac in envs.items():
        for kind, n in setups:
            if kind == "batched" and not isinstance(fac, _Brachiation):
                continue
            key = f"{kind}x{n}"
            r = step_rate(fac, n, kind, args.steps, args.repeats)
            results["random_steps_per_s"].setdefault(name, {})[key] = r
            t = share = None
            if n > 1:
                t, share = train_rate(fac, n, kind, args.train_steps, args.repeats)
                results["ppo_train_steps_per_s"].setdefault(name, {})[key] = t
                results["ppo_env_share"].setdefault(name, {})[key] = share
            print(
                f"{name:<26} {key:<12} {r:>15,.0f} {'—' if t is None else f'{t:,.0f}':>18} "
                f"{'—' if share is None else f'{share:.0%}':>10}",
                flush=True,
            )
    ref = results["random_steps_per_s"]["Acrobot-v1"]
    ours = results["random_steps_per_s"]["brachiation1 (task env)"]
    results["ratio_to_acrobot"] = {k: ours[k] / ref[k] for k in ref if k in ours}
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
