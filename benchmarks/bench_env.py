"""Speed of the brachiation environment and of the batched dynamics.

Measures, in one run:

1. first-call time of the numba kernels (``dynamics.f``, ``dynamics.linearize``, one env step):
   in this process (numba's on-disk cache, what a user normally sees) and, unless ``--quick``,
   in a fresh subprocess with an empty ``NUMBA_CACHE_DIR`` (a true cold compile);
2. env steps per second of ``brachiation_env/VSABrachiator-v0`` against gymnasium's
   ``Acrobot-v1``, both made with ``gymnasium.make`` (standard wrappers), the same loop:
   random actions pre-drawn from a seeded rng, reset when an episode ends, several
   repetitions after a warm-up (goal: at least as fast as Acrobot);
3. batched ``dynamics.linearize`` (f + f_x + f_u) for 500 states: µs per call, median of many
   (goal: < 1 ms), and single-state ``dynamics.f``;
4. vector envs: sub-env steps per second for N = 1, 8, 64, 256 of the batched
   ``gymnasium.make_vec(ENV_ID, N)`` (:mod:`brachiation_env.vector`, lean and full info)
   against ``make_vec(..., "sync")`` of the same env, ``Acrobot-v1`` and ``Pendulum-v1``, in
   the same run (goal: at least 10x Acrobot's sync rate at N = 64).

Run::

    . .venv/bin/activate && python benchmarks/bench_env.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

SEED = 2024
N_BATCH = 500
GOAL_LINEARIZE_US = 1000.0


def first_call_times() -> dict[str, float]:
    """Seconds taken by the first call of each compiled entry point (compile or cache load)."""
    t0 = time.perf_counter()
    import gymnasium as gym

    import brachiation_env
    from brachiation_env import dynamics
    from brachiation_env.params import true_params

    out = {"import": time.perf_counter() - t0}
    params = true_params()
    x, u = np.zeros(8), np.zeros(2)
    t0 = time.perf_counter()
    dynamics.f(x, u, params)
    out["f"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    dynamics.linearize(np.zeros((N_BATCH, 8)), np.zeros((N_BATCH, 2)), params)
    out["linearize"] = time.perf_counter() - t0
    env = gym.make(brachiation_env.ENV_ID)
    env.reset(seed=0)
    t0 = time.perf_counter()
    env.step(np.zeros(3, dtype=np.float32))
    out["env_step"] = time.perf_counter() - t0
    return out


def cold_first_call_times() -> dict[str, float] | None:
    """``first_call_times`` in a subprocess whose numba cache is empty (true compile time)."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        here = os.path.dirname(os.path.abspath(__file__))
        code = (
            f"import json, sys; sys.path.insert(0, {here!r}); import bench_env; "
            "print(json.dumps(bench_env.first_call_times()))"
        )
        res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    if res.returncode != 0:
        print(res.stderr, file=sys.stderr)
        return None
    return json.loads(res.stdout.strip().splitlines()[-1])


def draw_actions(space, n: int, rng: np.random.Generator) -> list:
    """Pre-drawn random actions for a Box or Discrete space."""
    import gymnasium as gym

    if isinstance(space, gym.spaces.Discrete):
        return [int(a) for a in space.start + rng.integers(0, space.n, n)]
    low, high = np.broadcast_to(space.low, space.shape), np.broadcast_to(space.high, space.shape)
    return list(rng.uniform(low, high, (n, *space.shape)).astype(space.dtype))


def env_us_per_step(env_id: str, n_steps: int, reps: int, warmup: int) -> tuple[list[float], int]:
    """µs per step for each repetition, and the number of episode resets in the timed runs."""
    import gymnasium as gym

    env = gym.make(env_id)
    rng = np.random.default_rng(SEED)
    actions = draw_actions(env.action_space, n_steps, rng)
    env.reset(seed=SEED)
    for a in actions[:warmup]:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    times, resets = [], 0
    for _ in range(reps):
        env.reset(seed=SEED)
        step, reset = env.step, env.reset
        t0 = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = step(a)
            if terminated or truncated:
                reset()
                resets += 1
        times.append((time.perf_counter() - t0) / n_steps * 1e6)
    env.close()
    return times, resets


VECTOR_SIZES = (1, 8, 64, 256)
GOAL_VECTOR_RATIO = 10.0


def vector_rate(env_id: str, n: int, mode: str, n_steps: int, reps: int, **kwargs) -> float:
    """Sub-env steps per second of ``make_vec(env_id, n, mode)``: median over ``reps`` timings."""
    import gymnasium as gym

    env = gym.make_vec(env_id, num_envs=n, vectorization_mode=mode, **kwargs)
    env.action_space.seed(SEED)
    actions = [env.action_space.sample() for _ in range(64)]
    env.reset(seed=SEED)
    for a in actions[:16]:  # warm-up (numba dispatch, first autoresets)
        env.step(a)
    rates = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for k in range(n_steps):
            env.step(actions[k % 64])
        rates.append(n_steps * n / (time.perf_counter() - t0))
    env.close()
    return statistics.median(rates)


def vector_table(quick: bool) -> dict[int, dict[str, float]]:
    """Print and return steps/s per N for the batched env and the sync references."""
    import brachiation_env

    env_id = brachiation_env.ENV_ID
    budget, reps = (20_000, 3) if quick else (200_000, 5)
    cases = {
        "batched (lean info)": (env_id, "vector_entry_point", {}),
        "batched (full info)": (env_id, "vector_entry_point", {"info": "full"}),
        "VSABrachiator sync": (env_id, "sync", {}),
        "Acrobot-v1 sync": ("Acrobot-v1", "sync", {}),
        "Pendulum-v1 sync": ("Pendulum-v1", "sync", {}),
    }
    out: dict[int, dict[str, float]] = {}
    print(f"  {'N':>4s} " + " ".join(f"{name:>20s}" for name in cases))
    for n in VECTOR_SIZES:
        row = {}
        for name, (eid, mode, kw) in cases.items():
            # the sync envs are ~30x slower: fewer steps for the same wall time
            steps = max(20, budget // n // (1 if mode == "vector_entry_point" else 20))
            row[name] = vector_rate(eid, n, mode, steps, reps, **kw)
        out[n] = row
        print(f"  {n:4d} " + " ".join(f"{v:14.0f} st/s" for v in row.values()))
    return out


def per_call_us(fn, n_calls: int, reps: int) -> list[float]:
    """µs per call of ``fn()``: ``reps`` timings, each averaged over ``n_calls`` calls."""
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(n_calls):
            fn()
        out.append((time.perf_counter() - t0) / n_calls * 1e6)
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its table; returns the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--quick", action="store_true", help="short run (a few seconds), no cold compile"
    )
    args = parser.parse_args(argv)
    n_steps, reps, warmup = (3000, 3, 300) if args.quick else (20000, 5, 2000)
    lin_calls, lin_reps = (20, 25) if args.quick else (50, 100)
    f_calls, f_reps = (2000, 10) if args.quick else (10000, 30)

    print(
        f"python {platform.python_version()}, numpy {np.__version__}, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
        f"mode={'quick' if args.quick else 'full'}"
    )

    print("\n== first call (numba compile / cache load) ==")
    warm = first_call_times()  # also the warm-up of every kernel used below
    for k, v in warm.items():
        print(f"  {k:<10s} {v * 1e3:9.1f} ms   (this process, numba on-disk cache)")
    if not args.quick:
        cold = cold_first_call_times()
        if cold is not None:
            for k, v in cold.items():
                where = "fresh process, empty NUMBA_CACHE_DIR: cold compile"
                print(f"  {k:<10s} {v * 1e3:9.1f} ms   ({where})")

    import gymnasium as gym  # noqa: F401  (imported by first_call_times)

    import brachiation_env
    from brachiation_env import dynamics
    from brachiation_env.params import true_params

    print(
        f"\n== env steps: {n_steps} random steps x {reps} repetitions, "
        "gym.make wrappers, resets included =="
    )
    results = {}
    for env_id in (brachiation_env.ENV_ID, "Acrobot-v1"):
        times, resets = env_us_per_step(env_id, n_steps, reps, warmup)
        results[env_id] = statistics.median(times)
        print(
            f"  {env_id:<34s} median {results[env_id]:7.2f} µs/step  "
            f"({1e6 / results[env_id]:9.0f} steps/s)  "
            f"min {min(times):6.2f}  max {max(times):6.2f}  resets {resets}"
        )
    ratio = results["Acrobot-v1"] / results[brachiation_env.ENV_ID]
    verdict = "goal met" if ratio >= 1.0 else "goal NOT met"
    print(f"  speed ratio VSABrachiator / Acrobot = {ratio:.2f}x  ({verdict}: at least as fast)")

    print("\n== dynamics, true plant, subsystem 1 ==")
    params = true_params()
    rng = np.random.default_rng(SEED)
    xb = np.column_stack(
        [
            rng.uniform(-1, 1, N_BATCH),
            rng.uniform(-2.5, 2.5, N_BATCH),
            rng.normal(0, 2, (N_BATCH, 2)),
            rng.uniform(-1.5, 1.5, N_BATCH),
            rng.uniform(0, 1.5, N_BATCH),
            rng.normal(0, 3, (N_BATCH, 2)),
        ]
    )
    ub = np.column_stack(
        [rng.uniform(-np.pi / 2, np.pi / 2, N_BATCH), rng.uniform(0, np.pi / 2, N_BATCH)]
    )
    dynamics.linearize(xb, ub, params)  # warm-up
    lin = per_call_us(lambda: dynamics.linearize(xb, ub, params), lin_calls, lin_reps)
    lin_med = statistics.median(lin)
    verdict = "goal met" if lin_med < GOAL_LINEARIZE_US else "goal NOT met"
    print(
        f"  linearize (f + f_x + f_u), {N_BATCH} states: median {lin_med:7.1f} µs/call "
        f"({lin_med / N_BATCH * 1e3:.0f} ns/state; {lin_reps}x{lin_calls} calls; {verdict}: < 1 ms)"
    )
    fb = per_call_us(lambda: dynamics.f(xb, ub, params), lin_calls, lin_reps)
    print(
        f"  f only, {N_BATCH} states:                 median {statistics.median(fb):7.1f} µs/call"
    )
    x1, u1 = xb[0].copy(), ub[0].copy()
    fs = per_call_us(lambda: dynamics.f(x1, u1, params), f_calls, f_reps)
    print(
        f"  f, single state:                   median {statistics.median(fs):7.2f} µs/call "
        f"({f_reps}x{f_calls} calls)"
    )
    ls = per_call_us(lambda: dynamics.linearize(x1, u1, params), f_calls, f_reps)
    print(f"  linearize, single state:           median {statistics.median(ls):7.2f} µs/call")

    print("\n== vector envs: sub-env steps per second, random actions, autoreset included ==")
    table = vector_table(args.quick)
    at64 = table[64]
    ratio = at64["batched (lean info)"] / at64["Acrobot-v1 sync"]
    verdict = "goal met" if ratio >= GOAL_VECTOR_RATIO else "goal NOT met"
    print(
        f"  N = 64: batched / Acrobot-v1 sync = {ratio:.1f}x, batched / VSABrachiator sync = "
        f"{at64['batched (lean info)'] / at64['VSABrachiator sync']:.1f}x "
        f"({verdict}: at least {GOAL_VECTOR_RATIO:g}x Acrobot)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
