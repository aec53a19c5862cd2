"""Benchmark of agents.learning.lwpr against the reference LWPR C library's numbers (docs/lwpr.md).

Prints nMSE, receptive fields, µs per update / predict / predict_J and the batched
predict_J time for 500 points, for

* cross-2D with the reference demo settings (init_D = 50·I, init_alpha = 250, w_gen = 0.2,
  diagonal metric, no meta learning, cutoff 0.001), one pass over a fixed-seed stream with
  noise N(0, 0.1²), nMSE on the noise-free 41×41 grid after 1k/5k/20k/100k updates;
* a 10-input / 2-output dynamics-like case (z = (x; u), closed-loop controls, smooth residual
  accelerations), 20k updates, nMSE on 2000 fresh noise-free samples.

Usage::

    python benchmarks/bench_lwpr.py            # full run (about half a minute)
    python benchmarks/bench_lwpr.py --quick    # short run (20k / 5k updates)
    python benchmarks/bench_lwpr.py --seeds 5  # also: cross nMSE over 5 seeds

The first-call time includes numba's compilation (about 15 s) unless the kernels are already
in numba's cache (``agents/__pycache__``); set ``NUMBA_CACHE_DIR`` to an empty folder to
measure the compile time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

# Reference C library: its cross-2D nMSE and RF counts and its update time (docs/lwpr.md)
REF_CROSS = {1000: (0.070, 42), 5000: (0.036, 54), 20000: (0.024, 57), 100000: (0.018, 57)}
C_CROSS_UPDATE_US = 3.5  # ~3-4 µs
C_CROSS_PREDICT_US = 1.6
C_DYN_UPDATE_US = 74.0
C_DYN_PREDICT_J_US = 90.0
CROSS_SETTINGS = dict(init_D=50.0, init_alpha=250.0, w_gen=0.2)
CUTOFF = 0.001


def cross(X: np.ndarray) -> np.ndarray:
    """y = max(exp(-10 x1²), exp(-50 x2²), 1.25 exp(-5 (x1² + x2²))), (N, 2) -> (N,)."""
    return np.maximum.reduce(
        [
            np.exp(-10.0 * X[:, 0] ** 2),
            np.exp(-50.0 * X[:, 1] ** 2),
            1.25 * np.exp(-5.0 * (X[:, 0] ** 2 + X[:, 1] ** 2)),
        ]
    )


def cross_stream(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Same stream as tests/test_lwpr.py: n inputs first, then the noise."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, (n, 2))
    return X, (cross(X) + 0.1 * rng.standard_normal(n))[:, None]


def cross_grid() -> tuple[np.ndarray, np.ndarray]:
    """The noise-free 41×41 test grid on [-1, 1]²: inputs (1681, 2) and targets (1681,)."""
    g = np.linspace(-1.0, 1.0, 41)
    G = np.array([[a, b] for a in g for b in g])
    return G, cross(G)


def dyn_sample(n: int, task, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Dynamics-like 10-in/2-out data (as in tests/test_lwpr.py)."""
    K, k = task
    x = rng.uniform(-1.0, 1.0, (n, 4))
    u = np.tanh(x @ K.T + k) + rng.normal(0.0, 0.05, (n, 6))
    q1, q2, dq1, dq2 = x.T
    y1 = (
        0.8 * np.sin(q1 + q2) * dq1**2
        - 0.5 * np.cos(q2) * u[:, 0]
        + 0.3 * np.tanh(2.0 * u[:, 1] * u[:, 2])
        + 0.2 * dq2 * u[:, 3]
    )
    y2 = (
        0.6 * np.cos(q1) * dq2 + 0.4 * q2 * u[:, 4] - 0.3 * np.sin(2.0 * u[:, 5]) + 0.25 * dq1 * dq2
    )
    return np.hstack([x, u]), np.stack([y1, y2], axis=1)


def nmse(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Normalised mean squared error per output: MSE / variance of the target."""
    return np.mean((pred - target) ** 2, axis=0) / np.var(target, axis=0)


def per_call_us(fn, args_list) -> float:
    """Mean wall time [µs] of ``fn(*a)`` over the argument tuples ``a`` of ``args_list``."""
    t = time.perf_counter()
    for a in args_list:
        fn(*a)
    return (time.perf_counter() - t) / len(args_list) * 1e6


def bench_cross(n_total: int, lwpr_cls) -> None:
    """Cross-2D with the reference settings: nMSE/RFs against the C library, and timings."""
    print(f"== cross-2D, reference demo settings, one pass over seed 0 ({n_total} updates)")
    X, y = cross_stream(100_000, seed=0)
    G, yt = cross_grid()
    m = lwpr_cls(2, 1, **CROSS_SETTINGS)
    t_upd = 0.0
    print(f"{'updates':>8} {'nMSE':>8} {'ref':>6} {'ratio':>6} {'RFs':>4} {'ref':>4} {'ratio':>6}")
    for n, (ref_e, ref_k) in REF_CROSS.items():
        if n > n_total:
            break
        t = time.perf_counter()
        for i in range(m.n_data, n):  # single-sample calls, as the C library's lwpr_update
            m.update(X[i], y[i])
        t_upd += time.perf_counter() - t
        e = nmse(m.predict(G, cutoff=CUTOFF)[:, 0], yt)
        k = int(m.num_rfs[0])
        print(f"{n:8d} {e:8.4f} {ref_e:6.3f} {e / ref_e:6.2f} {k:4d} {ref_k:4d} {k / ref_k:6.2f}")
    us_upd = t_upd / m.n_data * 1e6
    pts = [(g, CUTOFF) for g in G]
    us_pred = per_call_us(m.predict, pts)
    us_j = per_call_us(m.predict_J, pts)
    t = time.perf_counter()
    m.predict_J(G[:500], cutoff=CUTOFF)
    ms_b = (time.perf_counter() - t) * 1e3
    Xb, yb = cross_stream(20_000, seed=1)
    mb = lwpr_cls(2, 1, **CROSS_SETTINGS)
    t = time.perf_counter()
    mb.update(Xb, yb)
    us_batch = (time.perf_counter() - t) / 20_000 * 1e6
    cu, cp = C_CROSS_UPDATE_US, C_CROSS_PREDICT_US
    print(f"update    {us_upd:7.2f} µs/call   (C ~{cu} µs: x{us_upd / cu:.1f})")
    print(f"update    {us_batch:7.2f} µs/sample in a batch of 20k (x{us_batch / cu:.1f})")
    print(f"predict   {us_pred:7.2f} µs/call   (C ~{cp} µs: x{us_pred / cp:.1f})")
    print(f"predict_J {us_j:7.2f} µs/call")
    print(f"predict_J batched, 500 points: {ms_b:.3f} ms ({ms_b * 2:.2f} µs/point)")


def cross_seeds(n_seeds: int, lwpr_cls) -> None:
    """Cross-2D nMSE and receptive fields over seeds ``0..n_seeds-1`` (batched updates)."""
    print(f"== cross-2D nMSE over seeds 0..{n_seeds - 1} (batched updates)")
    G, yt = cross_grid()
    res = {n: [] for n in REF_CROSS}
    rfs = {n: [] for n in REF_CROSS}
    for s in range(n_seeds):
        X, y = cross_stream(100_000, seed=s)
        m = lwpr_cls(2, 1, **CROSS_SETTINGS)
        for n in REF_CROSS:
            m.update(X[m.n_data : n], y[m.n_data : n])
            res[n].append(nmse(m.predict(G, cutoff=CUTOFF)[:, 0], yt))
            rfs[n].append(int(m.num_rfs[0]))
    for n, (ref_e, ref_k) in REF_CROSS.items():
        e = np.array(res[n])
        print(
            f"{n:8d} nMSE {e.mean():.4f} ± {e.std():.4f} (min {e.min():.4f}, max {e.max():.4f};"
            f" ref {ref_e}) RFs {np.mean(rfs[n]):.1f} (ref {ref_k})"
        )


def bench_dyn(n_total: int, lwpr_cls) -> None:
    """The 10-input / 2-output dynamics-like case: nMSE, receptive fields and timings."""
    print(f"== 10-in/2-out dynamics-like, {n_total} updates (init_D = 3·I, init_alpha = 100,"
          " w_gen = 0.2)")  # fmt: skip
    rng = np.random.default_rng(0)
    task = (rng.normal(0.0, 0.8, (6, 4)), rng.normal(0.0, 0.3, 6))
    Z, Y = dyn_sample(n_total, task, rng)
    Y = Y + rng.normal(0.0, 0.02, Y.shape)
    Zt, Yt = dyn_sample(2000, task, rng)
    m = lwpr_cls(10, 2, init_D=3.0, init_alpha=100.0, w_gen=0.2)
    t = time.perf_counter()
    for i in range(n_total):
        m.update(Z[i], Y[i])
    us_upd = (time.perf_counter() - t) / n_total * 1e6
    e = nmse(m.predict(Zt, cutoff=CUTOFF), Yt)
    print(f"nMSE {e[0]:.4f} / {e[1]:.4f}, RFs {m.num_rfs.tolist()} (C case: 148 / 665)")
    pts = [(z, CUTOFF) for z in Zt[:500]]
    us_pred = per_call_us(m.predict, pts)
    us_j = per_call_us(m.predict_J, pts)
    t = time.perf_counter()
    m.predict_J(Zt[:500], cutoff=CUTOFF)
    ms_b = (time.perf_counter() - t) * 1e3
    t = time.perf_counter()
    m.predict_J(Zt[:500], cutoff=0.0)
    ms_b0 = (time.perf_counter() - t) * 1e3
    c500 = 500 * C_DYN_PREDICT_J_US / 1e3
    cu, cj = C_DYN_UPDATE_US, C_DYN_PREDICT_J_US
    print(f"update    {us_upd:8.2f} µs/call (C ~{cu} µs: x{us_upd / cu:.2f})")
    print(f"predict   {us_pred:8.2f} µs/call")
    print(f"predict_J {us_j:8.2f} µs/call (C ~{cj} µs: x{us_j / cj:.2f})")
    print(f"predict_J batched, 500 points: {ms_b:.2f} ms (500 C calls ~{c500:.0f} ms: "
          f"x{ms_b / c500:.3f}); with cutoff 0: {ms_b0:.2f} ms")  # fmt: skip


def main() -> None:
    """Parse the options, time the first calls and run the benchmarks."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="20k cross / 5k dynamics updates")
    ap.add_argument("--seeds", type=int, default=0, help="also run cross-2D over this many seeds")
    args = ap.parse_args()
    t = time.perf_counter()
    from agents.learning.lwpr import LWPR

    m = LWPR(2, 1)
    m.update(np.zeros((3, 2)), np.zeros((3, 1)))
    m.predict(np.zeros(2))
    m.predict_J(np.zeros(2))
    m.predict_conf(np.zeros(2))
    print(f"import + first calls (numba compile or cache load): {time.perf_counter() - t:.2f} s")
    bench_cross(20_000 if args.quick else 100_000, LWPR)
    bench_dyn(5_000 if args.quick else 20_000, LWPR)
    if args.seeds:
        cross_seeds(args.seeds, LWPR)


if __name__ == "__main__":
    main()
