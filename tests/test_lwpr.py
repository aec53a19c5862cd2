"""Tests of agents.learning.lwpr (LWPR: locally weighted projection regression).

Reference numbers come from the issue (#4) and the reference C library (docs/lwpr.md)
(ipab-slmc/lwpr 1.2.6) reaches nMSE 0.070 / 0.036 / 0.024 / 0.018 on the cross function after
1k / 5k / 20k / 100k updates with 42 / 54 / 57 / 57 receptive fields (demo settings).
The goal is within 10 % of those nMSE values with at most 1.3x the fields.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import central_diff

from agents.learning.lwpr import FORMAT_VERSION, LWPR

CROSS_SETTINGS = dict(init_D=50.0, init_alpha=250.0, w_gen=0.2)  # reference demo settings
CUTOFF = 0.001  # reference demo prediction cutoff


def cross(X: np.ndarray) -> np.ndarray:
    """The 'cross' benchmark function, (N, 2) -> (N,)."""
    return np.maximum.reduce(
        [
            np.exp(-10.0 * X[:, 0] ** 2),
            np.exp(-50.0 * X[:, 1] ** 2),
            1.25 * np.exp(-5.0 * (X[:, 0] ** 2 + X[:, 1] ** 2)),
        ]
    )


def cross_stream(n: int, seed: int = 0, noise: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """First n samples of the benchmark's fixed-seed stream (as benchmarks/bench_lwpr.py).

    x ~ U[-1, 1]^2, y = cross(x) + N(0, noise^2); 100k inputs are drawn first, then the noise.
    """
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, (100_000, 2))
    y = cross(X) + noise * rng.standard_normal(100_000)
    return X[:n], y[:n, None]


def cross_grid() -> tuple[np.ndarray, np.ndarray]:
    g = np.linspace(-1.0, 1.0, 41)
    G = np.array([[a, b] for a in g for b in g])
    return G, cross(G)


def nmse(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    return np.mean((pred - target) ** 2, axis=0) / np.var(target, axis=0)


def dyn_task(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(0.0, 0.8, (6, 4)), rng.normal(0.0, 0.3, 6)


def dyn_sample(n: int, task, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Dynamics-like data: z = (x; u) with x = (q1, q2, dq1, dq2) and closed-loop u (6-D).

    Outputs are smooth 'residual accelerations' (2-D); the inputs have intrinsic dimension ~4.
    """
    K, k = task
    x = rng.uniform(-1.0, 1.0, (n, 4))
    u = np.tanh(x @ K.T + k) + rng.normal(0.0, 0.05, (n, 6))
    Z = np.hstack([x, u])
    q1, q2, dq1, dq2 = Z[:, 0], Z[:, 1], Z[:, 2], Z[:, 3]
    y1 = (
        0.8 * np.sin(q1 + q2) * dq1**2
        - 0.5 * np.cos(q2) * u[:, 0]
        + 0.3 * np.tanh(2.0 * u[:, 1] * u[:, 2])
        + 0.2 * dq2 * u[:, 3]
    )
    y2 = (
        0.6 * np.cos(q1) * dq2 + 0.4 * q2 * u[:, 4] - 0.3 * np.sin(2.0 * u[:, 5]) + 0.25 * dq1 * dq2
    )
    return Z, np.stack([y1, y2], axis=1)


def state(m: LWPR) -> dict[str, np.ndarray]:
    """Every array of the model's state, trimmed to the RFs in use."""
    K = int(m.num_rfs.max())
    return {
        "mat": m._rf_mat[:, :K],
        "vec": m._rf_vec[:, :K],
        "scal": m._rf_scal[:, :K],
        "int": m._rf_int[:, :K],
        "num_rfs": m.num_rfs,
        "n_pruned": m.n_pruned,
        "stats": m._stats,
        "n_data": m._n_data,
    }


def assert_same_state(a: LWPR, b: LWPR) -> None:
    sa, sb = state(a), state(b)
    for key in sa:
        np.testing.assert_array_equal(sa[key], sb[key], err_msg=key)


@pytest.fixture(scope="module")
def cross_model() -> LWPR:
    X, y = cross_stream(5000)
    m = LWPR(2, 1, **CROSS_SETTINGS)
    m.update(X, y)
    return m


@pytest.fixture(scope="module")
def dyn_model() -> tuple[LWPR, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    task = dyn_task(0)
    Z, Y = dyn_sample(3000, task, rng)
    m = LWPR(10, 2, init_D=3.0, init_alpha=100.0, w_gen=0.2, norm_in=1.0, norm_out=[1.0, 0.5])
    m.update(Z, Y + rng.normal(0.0, 0.02, Y.shape))
    Zt, Yt = dyn_sample(500, task, rng)
    return m, Zt, Yt


# ----------------------------------------------------------------------------- defaults
def test_defaults_follow_reference():
    """Defaults of lwpr_init_model (the reference library's lwpr_init_model, docs/lwpr.md)."""
    m = LWPR(3, 2)
    np.testing.assert_array_equal(m.init_D, 25.0 * np.eye(3))
    np.testing.assert_array_equal(m.init_M, 5.0 * np.eye(3))
    np.testing.assert_array_equal(m.init_alpha, np.full((3, 3), 50.0))
    expected = dict(
        w_gen=0.1, w_prune=1.0, penalty=1e-6, meta=False, meta_rate=250.0, diag_only=True,
        update_D=True, init_lambda=0.999, final_lambda=0.99999, tau_lambda=0.9999,
        init_S2=1e-10, add_threshold=0.5, kernel="Gaussian",
    )  # fmt: skip
    for name, value in expected.items():
        assert getattr(m, name) == value, name
    np.testing.assert_array_equal(m.norm_in, np.ones(3))
    np.testing.assert_array_equal(m.norm_out, np.ones(2))
    assert m.n_data == 0 and m.num_rfs.tolist() == [0, 0]
    np.testing.assert_array_equal(m.predict(np.zeros(3)), np.zeros(2))


def test_init_D_forms():
    m = LWPR(2, 1, init_D=[4.0, 9.0])
    np.testing.assert_array_equal(m.init_M, np.diag([2.0, 3.0]))
    A = np.array([[4.0, 1.0], [1.0, 3.0]])
    m.init_D = A
    np.testing.assert_allclose(m.init_M.T @ m.init_M, A, rtol=1e-15)
    assert m.init_M[1, 0] == 0.0


# ----------------------------------------------------------------------------- accuracy
def test_cross_5k_matches_reference(cross_model):
    """Reference: nMSE 0.036 with 54 RFs after 5k updates (the reference C library, docs/lwpr.md); goal within 10 %, <= 1.3x.

    Regression value 0.0341 (55 RFs): this implementation, seed 0, 2025-06 (tolerance 5 %).
    """
    G, yt = cross_grid()
    e = nmse(cross_model.predict(G, cutoff=CUTOFF)[:, 0], yt)
    assert e <= 0.036 * 1.10
    assert cross_model.num_rfs[0] <= 1.3 * 54
    assert e == pytest.approx(0.0341, rel=0.05)


def test_cross_1k():
    """Reference: nMSE 0.070 with 42 RFs after 1k updates."""
    X, y = cross_stream(1000)
    m = LWPR(2, 1, **CROSS_SETTINGS)
    m.update(X, y)
    G, yt = cross_grid()
    assert nmse(m.predict(G, cutoff=CUTOFF)[:, 0], yt) <= 0.070 * 1.10
    assert m.num_rfs[0] <= 1.3 * 42


@pytest.mark.slow
def test_cross_benchmark_100k():
    """Full benchmark: within 10 % of the reference nMSE (or better) with <= 1.3x the fields."""
    X, y = cross_stream(100_000)
    G, yt = cross_grid()
    m = LWPR(2, 1, **CROSS_SETTINGS)
    for n, ref_e, ref_k in [(1000, 0.070, 42), (5000, 0.036, 54), (20000, 0.024, 57),
                            (100000, 0.018, 57)]:  # fmt: skip
        m.update(X[m.n_data : n], y[m.n_data : n])
        e = nmse(m.predict(G, cutoff=CUTOFF)[:, 0], yt)
        assert e <= ref_e * 1.10, (n, e)
        assert m.num_rfs[0] <= 1.3 * ref_k, (n, m.num_rfs)


def test_dynamics_10_in_2_out_learns(dyn_model):
    """10 inputs, 2 outputs: nMSE on fresh samples well below 1 after 3000 updates.

    Measured (seed 1/0): about 0.04 and 0.02; the bound 0.1 leaves room for platforms.
    """
    m, Zt, Yt = dyn_model
    e = nmse(m.predict(Zt, cutoff=CUTOFF), Yt)
    assert np.all(e < 0.1), e
    assert np.all(m.num_rfs > 10)


@pytest.mark.parametrize(
    "options",
    [
        dict(diag_only=False),
        dict(meta=True),
        dict(diag_only=False, meta=True, init_D=25.0),
        dict(kernel="BiSquare"),
        dict(update_D=False),
    ],
    ids=["full-metric", "meta", "full-meta", "bisquare", "fixed-D"],
)
def test_variants_learn_cross(options):
    X, y = cross_stream(3000)
    m = LWPR(2, 1, **{**CROSS_SETTINGS, **options})
    m.update(X, y)
    G, yt = cross_grid()
    assert nmse(m.predict(G, cutoff=CUTOFF)[:, 0], yt) < 0.1
    if options.get("diag_only") is False:
        D = m.rf_D(0, 0)
        assert np.all(np.isfinite(D)) and np.all(np.linalg.eigvalsh(D) > 0)


def test_pruning_removes_overlapping_rfs():
    X, y = cross_stream(3000)
    m = LWPR(2, 1, **{**CROSS_SETTINGS, "w_prune": 0.3})
    m.update(X, y)
    assert m.n_pruned[0] > 0
    G, yt = cross_grid()
    assert nmse(m.predict(G, cutoff=CUTOFF)[:, 0], yt) < 0.2


def test_projections_are_added_in_10d(dyn_model):
    m = dyn_model[0]
    nreg = [m.rf_nreg(d, k) for d in range(2) for k in range(m.num_rfs[d])]
    assert min(nreg) >= 2 and max(nreg) > 2 and max(nreg) <= 10


# ----------------------------------------------------------------------------- forgetting
FORGET_D = 0.5  # wide: on [-1, 1] every activation is >= exp(-1) > w_gen, so one field only


def _one_field(lam: float) -> LWPR:
    """1-D model whose first sample creates its only field; λ constant, metric fixed."""
    return LWPR(1, 1, init_D=FORGET_D, w_gen=0.1, update_D=False, init_lambda=lam, final_lambda=lam)


def forgotten_mean(lam: float, w: np.ndarray, v: np.ndarray) -> tuple[float, float]:
    """(Σ_k λ^(N-1-k) w_k v_k / S, S) with S = Σ_k λ^(N-1-k) w_k, over samples k = 0..N-1.

    The closed form of a field's forgotten statistics, unrolled from ``_update_rf`` step 1 in
    agents/learning/_lwpr_update.py: with a = λ sum_w, mean <- (a mean + w v) / (a + w) and
    sum_w <- λ sum_w + w, so a + w is the new sum_w and sum_w · mean is a forgotten sum
    (n_data <- λ n_data + 1, step 7, is the same with w = v = 1). Sample 0 creates the field
    (``_add_rf``: centre and mean_x x_0, beta0 y_0, var_x 0) with sum_w = n_data = 1e-10
    (INIT_SUM) instead of updating it, so callers pass w_0 = 1e-10.
    """
    f = lam ** np.arange(len(w) - 1, -1, -1.0)
    S = float(f @ w)
    return float(f @ (w * v)) / S, S


def test_forgetting_weights_a_fields_statistics_exponentially():
    from agents.learning import _lwpr_common as _c

    lam = 0.6  # > 0.5: n_data -> 1 / (1 - λ) must pass 2 n_in for the field to be trusted
    rng = np.random.default_rng(7)
    x, y = rng.uniform(-1.0, 1.0, 40), rng.normal(0.0, 1.0, 40)
    m = _one_field(lam)
    m.update(x[:, None], y[:, None])
    assert m.num_rfs.tolist() == [1]
    w = np.exp(-0.5 * FORGET_D * (x - x[0]) ** 2)  # activation at the centre x_0, D fixed
    w[0] = 1e-10
    beta0, sum_w = forgotten_mean(lam, w, y)
    mean_x, _ = forgotten_mean(lam, w, x)
    ones = np.ones(len(x))
    _, n_data = forgotten_mean(lam, np.r_[1e-10, ones[1:]], ones)  # a forgotten count
    # var_x: the same recursion on (x_k - mean_x just after sample k)^2, starting from 0
    dev2 = [(x[k] - forgotten_mean(lam, w[: k + 1], x[: k + 1])[0]) ** 2 for k in range(len(x))]
    var_x, _ = forgotten_mean(lam, w, np.array(dev2))
    vec, scal = m._rf_vec[0, 0], m._rf_scal[0, 0]
    got = dict(
        beta0=scal[_c.BETA0], sum_w=vec[_c.SUM_W, 0], n_data=vec[_c.N_DATA, 0],
        mean_x=vec[_c.MEAN_X, 0], var_x=vec[_c.VAR_X, 0],
    )  # fmt: skip
    ref = dict(beta0=beta0, sum_w=sum_w, n_data=n_data, mean_x=mean_x, var_x=var_x)
    for key in ref:
        np.testing.assert_allclose(got[key], ref[key], rtol=1e-10, err_msg=key)
    # the numbers (seed 7): forgetting moves them far from the plain weighted averages
    np.testing.assert_allclose([beta0, mean_x, sum_w], [-0.13403, -0.26232, 2.10627], atol=1e-5)
    assert abs(beta0 - w @ y / w.sum()) > 0.15 and abs(mean_x - w @ x / w.sum()) > 0.2
    # the prediction at the field's mean input is its offset beta0 (the local slope drops out)
    np.testing.assert_allclose(m.predict([mean_x]), [beta0], rtol=1e-10)


@pytest.mark.parametrize("lam", [0.6, 0.99999])
def test_forgetting_follows_a_change_of_target(lam):
    """Target 0 for 50 samples, then 1, all at the field's centre (w = 1): the prediction is
    the forgotten mean of the targets, ~1 - λ^j j updates after the change."""
    n = 50
    m = _one_field(lam)
    m.update(np.zeros((n, 1)), np.zeros((n, 1)))
    pred = []
    for _ in range(n):
        m.update([0.0], [1.0])
        pred.append(m.predict([0.0])[0])
    y = np.r_[np.zeros(n), np.ones(n)]
    w = np.r_[1e-10, np.ones(2 * n - 1)]
    ref = [forgotten_mean(lam, w[: n + j], y[: n + j])[0] for j in range(1, n + 1)]
    np.testing.assert_allclose(pred, ref, rtol=1e-9)
    if lam == 0.6:  # follows the new target within a few updates
        np.testing.assert_allclose(pred[:3], [0.4, 0.64, 0.784], atol=1e-9)
        assert pred[4] > 0.92 and pred[9] > 0.99 and pred[-1] > 1.0 - 1e-9
    else:  # remembers (almost) everything: the average of the whole stream
        assert abs(pred[-1] - n / (2 * n - 1)) < 1e-3
        assert pred[4] < 0.1 and pred[9] < 0.2  # 5 / 54 and 10 / 59


# ----------------------------------------------------------------------------- Jacobian
def _activations(m: LWPR, d: int, x: np.ndarray) -> np.ndarray:
    """Activations of all RFs of output d at raw input x (Gaussian kernel)."""
    xn = x / m.norm_in
    w = []
    for k in range(m.num_rfs[d]):
        xt = xn - m.rf_center(d, k) / m.norm_in
        w.append(np.exp(-0.5 * xt @ m.rf_D(d, k) @ xt))
    return np.array(w)


def _crosses_cutoff(m: LWPR, x: np.ndarray, cutoff: float, h: float) -> bool:
    for d in range(m.n_out):
        ref = _activations(m, d, x) > cutoff
        for j in range(m.n_in):
            for sign in (-1.0, 1.0):
                e = np.zeros(m.n_in)
                e[j] = sign * h
                if np.any((_activations(m, d, x + e) > cutoff) != ref):
                    return True
    return False


@pytest.mark.parametrize("cutoff", [0.0, CUTOFF])
@pytest.mark.parametrize("case", ["cross", "dyn"])
def test_predict_J_matches_finite_differences(case, cutoff, cross_model, dyn_model):
    """Relative error <= 1e-6 of central differences (h = 1e-6), away from cutoff crossings."""
    rng = np.random.default_rng(7)
    if case == "cross":
        m, pts = cross_model, rng.uniform(-1.0, 1.0, (15, 2))
    else:
        m, pts = dyn_model[0], dyn_model[1][:15]
    h = 1e-6
    checked = 0
    for x in pts:
        if cutoff > 0 and _crosses_cutoff(m, x, cutoff, h):
            continue
        y, J = m.predict_J(x, cutoff)
        np.testing.assert_array_equal(y, m.predict(x, cutoff))
        J_fd = central_diff(lambda z: m.predict(z, cutoff), x, eps=h)
        rel = np.linalg.norm(J - J_fd) / max(np.linalg.norm(J), 1e-3)
        assert rel <= 1e-6, (x, rel)
        checked += 1
    assert checked >= 10


def test_predict_J_scales_with_normalisation(cross_model, tmp_path):
    """J in raw units: scaling inputs by a (with norm_in = a) divides J by a."""
    X, y = cross_stream(2000)
    a, b = np.array([2.0, 0.5]), 3.0
    m1 = LWPR(2, 1, **CROSS_SETTINGS)
    m1.update(X, y)
    m2 = LWPR(2, 1, **CROSS_SETTINGS, norm_in=a, norm_out=b)
    m2.update(X * a, y * b)
    x = np.array([0.1, -0.2])
    y1, J1 = m1.predict_J(x)
    y2, J2 = m2.predict_J(x * a)
    np.testing.assert_allclose(y2, b * y1, rtol=1e-9)
    np.testing.assert_allclose(J2, b * J1 / a, rtol=1e-7)


# ----------------------------------------------------------------------------- batching
def test_batched_update_equals_one_by_one():
    rng = np.random.default_rng(3)
    task = dyn_task(2)
    Z, Y = dyn_sample(400, task, rng)
    a = LWPR(10, 2, init_D=3.0, w_gen=0.2, norm_out=[1.0, 2.0])
    b = LWPR(10, 2, init_D=3.0, w_gen=0.2, norm_out=[1.0, 2.0])
    yp_batch = a.update(Z, Y)
    yp_single = np.array([b.update(z, y) for z, y in zip(Z, Y, strict=True)])
    np.testing.assert_array_equal(yp_batch, yp_single)
    assert_same_state(a, b)
    assert a.num_rfs.max() > 16  # the RF arrays grew during the batch


@pytest.mark.parametrize("cutoff", [0.0, CUTOFF])
def test_batched_predict_equals_one_by_one(dyn_model, cutoff):
    m, Zt, _ = dyn_model
    Zq = Zt[:40]
    y = m.predict(Zq, cutoff)
    yc, conf = m.predict_conf(Zq, cutoff)
    yj, J = m.predict_J(Zq, cutoff)
    assert y.shape == (40, 2) and conf.shape == (40, 2) and J.shape == (40, 2, 10)
    for i, z in enumerate(Zq):
        np.testing.assert_array_equal(m.predict(z, cutoff), y[i])
        c1 = m.predict_conf(z, cutoff)
        np.testing.assert_array_equal(c1[0], yc[i])
        np.testing.assert_array_equal(c1[1], conf[i])
        j1 = m.predict_J(z, cutoff)
        np.testing.assert_array_equal(j1[0], yj[i])
        np.testing.assert_array_equal(j1[1], J[i])
    np.testing.assert_array_equal(y, yc)
    np.testing.assert_array_equal(y, yj)


@pytest.mark.parametrize("options", [dict(), dict(diag_only=False), dict(kernel="BiSquare")])
@pytest.mark.parametrize("cutoff", [0.0, CUTOFF])
def test_prediction_tables_equal_the_rf_arrays(options, cutoff):
    """predict/predict_J read the prediction tables (trustworthy RFs, structure of arrays);
    reference: the kernel over the RF arrays themselves (_lwpr_predict.predict_batch, modes 0
    and 2), bit for bit, also for full metrics and the BiSquare kernel."""
    from agents.learning import _lwpr_common as _c
    from agents.learning import _lwpr_predict as _p

    X, y = cross_stream(2000, seed=3)
    m = LWPR(2, 1, **{**CROSS_SETTINGS, **options})
    m.update(X, y)
    G = cross_grid()[0][::7]
    ref_y, ref_J = np.empty((len(G), 1)), np.empty((len(G), 1, 2))
    for mode, out_J in ((0, np.empty((0, 1, 2))), (2, ref_J)):
        _p.predict_batch(
            G, m.norm_in, m.norm_out, m._rf_mat, m._rf_vec, m._rf_scal, m._rf_int, m._num_rfs,
            1 if options.get("kernel") == "BiSquare" else 0, cutoff, mode,
            ref_y, np.empty((0, 1)), out_J,
        )  # fmt: skip
        if mode == 0:
            np.testing.assert_array_equal(m.predict(G, cutoff), ref_y)
    yj, J = m.predict_J(G, cutoff)
    np.testing.assert_array_equal(yj, ref_y)
    np.testing.assert_array_equal(J, ref_J)
    assert np.count_nonzero(J) > len(G)  # the Jacobians are not trivially zero
    if options.get("diag_only") is False:
        assert m._rf_int[0, : m.num_rfs[0], _c.FULL].all()


@pytest.mark.parametrize("full", [False, True])
def test_activation_window_predicts_as_the_full_scan(full):
    """With >= WINDOW_MIN_RFS trustworthy fields the tables predict through the activation
    window (a binary search on the key input's sorted centres, active fields summed in field
    order); reference: the kernel over the RF arrays (_lwpr_predict.predict_batch), bit for
    bit, at the cutoff (window) and at cutoff 0 (no window: every field is active). Full
    metrics (here an init_D with D_01 = 600, which every field keeps) never take the window,
    whose per-input bound and q read only the diagonal of D: the tables scan every field."""
    from agents.learning import _lwpr_common as _c
    from agents.learning import _lwpr_predict as _p

    X, y = cross_stream(4000, seed=4)
    init_D = np.array([[4000.0, 600.0], [600.0, 400.0]]) if full else np.diag([4000.0, 400.0])
    m = LWPR(2, 1, **{**CROSS_SETTINGS, "init_D": init_D})
    m.update(X, y)
    m.update(X, y)
    tabs = m._prediction_tables()
    assert tabs[0][0] >= _p.WINDOW_MIN_RFS, tabs[0]
    # the key input: the narrow one, where the centres spread most; none for full metrics
    assert tabs[6][0, 0] == (-1 if full else 0)
    K = m.num_rfs[0]
    assert np.all(m._rf_int[0, :K, _c.FULL] == full)
    assert np.all(m._rf_mat[0, :K, _c.D, 0, 1] != 0) == full
    G = np.concatenate([cross_grid()[0][::3], X[:300]])
    for cutoff in (CUTOFF, 0.0):
        ref_y, ref_J = np.empty((len(G), 1)), np.empty((len(G), 1, 2))
        _p.predict_batch(
            G, m.norm_in, m.norm_out, m._rf_mat, m._rf_vec, m._rf_scal, m._rf_int, m._num_rfs,
            0, cutoff, 2, ref_y, np.empty((0, 1)), ref_J,
        )  # fmt: skip
        yj, J = m.predict_J(G, cutoff)
        np.testing.assert_array_equal(yj, ref_y)
        np.testing.assert_array_equal(J, ref_J)
        np.testing.assert_array_equal(m.predict(G, cutoff), ref_y)
    assert np.count_nonzero(J) > len(G)


@pytest.mark.parametrize(
    ("update_D", "window"), [(False, False), (True, False), (False, True)]
)  # fmt: skip
def test_outputs_sharing_their_fields_predict_as_the_rf_arrays(update_D, window):
    """Outputs whose fields are the same (no metric adaptation: every output places its fields
    at the same points with the same metric) share one activation scan (``tab_same``); with
    adapted metrics each output scans its own (the windowed case without sharing:
    test_activation_window_predicts_as_the_full_scan). Reference: the kernel over the RF arrays
    (_lwpr_predict.predict_batch, modes 0 and 2), bit for bit, for three different outputs,
    through the full scan and through the activation window."""
    from agents.learning import _lwpr_predict as _p

    X, y = cross_stream(4000 if window else 2000, seed=6)
    Y = np.column_stack([y[:, 0], X[:, 0] - 2.0 * y[:, 0], 0.5 * y[:, 0] ** 2])
    init_D = np.diag([4000.0, 400.0]) if window else 50.0
    m = LWPR(2, 3, **{**CROSS_SETTINGS, "init_D": init_D, "update_D": update_D})
    m.update(X, Y)
    m.update(X, Y)
    tabs = m._prediction_tables()
    assert tabs[8].tolist() == ([0, 0, 0] if update_D else [0, 1, 1])  # tab_same
    assert (tabs[0] >= _p.WINDOW_MIN_RFS).all() == window, tabs[0]
    G = np.concatenate([cross_grid()[0][::5], X[:200]])
    for cutoff in (CUTOFF, 0.0):
        ref_y, ref_J = np.empty((len(G), 3)), np.empty((len(G), 3, 2))
        _p.predict_batch(
            G, m.norm_in, m.norm_out, m._rf_mat, m._rf_vec, m._rf_scal, m._rf_int, m._num_rfs,
            0, cutoff, 2, ref_y, np.empty((0, 3)), ref_J,
        )  # fmt: skip
        yj, J = m.predict_J(G, cutoff)
        np.testing.assert_array_equal(yj, ref_y)
        np.testing.assert_array_equal(J, ref_J)
        np.testing.assert_array_equal(m.predict(G, cutoff), ref_y)
    # the outputs differ, so a shared scan that mixed up their local models would show
    assert np.abs(ref_y[:, 1] - ref_y[:, 0]).max() > 0.1
    assert np.abs(J[:, 2] - J[:, 0]).max() > 0.1


def test_determinism():
    X, y = cross_stream(1500, seed=5)
    a = LWPR(2, 1, **CROSS_SETTINGS)
    b = LWPR(2, 1, **CROSS_SETTINGS)
    a.update(X, y)
    b.update(X, y)
    assert_same_state(a, b)


# ----------------------------------------------------------------------------- files
def test_save_load_round_trip(dyn_model, tmp_path):
    m, Zt, _ = dyn_model
    m.meta = True  # non-default hyperparameters survive too
    m.kernel = "Gaussian"
    path = tmp_path / "model.lwpr"  # any name; no suffix is appended
    m.save(path)
    assert path.exists()
    with np.load(path, allow_pickle=False) as f:
        assert int(f["format_version"]) == FORMAT_VERSION
    r = LWPR.load(path)
    assert_same_state(m, r)
    for name in LWPR.HYPERPARAMETERS + ("init_M",):
        np.testing.assert_array_equal(getattr(r, name), getattr(m, name), err_msg=name)
    np.testing.assert_array_equal(r.predict_J(Zt)[1], m.predict_J(Zt)[1])
    np.testing.assert_array_equal(r.predict_conf(Zt)[1], m.predict_conf(Zt)[1])
    # both continue identically
    m2 = LWPR.load(path)
    rng = np.random.default_rng(4)
    Z, Y = dyn_sample(50, dyn_task(0), rng)
    m2.update(Z, Y)
    r.update(Z, Y)
    assert_same_state(m2, r)
    m.meta = False


def test_load_rejects_other_files(tmp_path):
    np.savez(tmp_path / "x.npz", a=np.zeros(2))
    with pytest.raises(ValueError, match="not an agents.lwpr file"):
        LWPR.load(tmp_path / "x.npz")
    m = LWPR(1, 1)
    m.save(tmp_path / "m.npz")
    data = dict(np.load(tmp_path / "m.npz"))
    data["format_version"] = np.array(99)
    np.savez(tmp_path / "future.npz", **data)
    with pytest.raises(ValueError, match="unsupported format_version 99"):
        LWPR.load(tmp_path / "future.npz")


# ----------------------------------------------------------------------------- confidence
def test_confidence_bounds_sensible():
    """conf ~ the noise std inside the data, grows with the noise, 1e20 where no RF is active."""
    G, _ = cross_grid()
    medians = []
    for noise in (0.1, 0.3):
        X, y = cross_stream(5000, noise=noise)
        m = LWPR(2, 1, **CROSS_SETTINGS)
        m.update(X, y)
        _, conf = m.predict_conf(G, cutoff=CUTOFF)
        assert np.all(np.isfinite(conf)) and np.all(conf > 0)
        medians.append(np.median(conf))
        assert 0.5 * noise < medians[-1] < 2.0 * noise
        y_far, conf_far = m.predict_conf(np.array([5.0, 5.0]), cutoff=CUTOFF)
        assert conf_far[0] == 1e20 and y_far[0] == 0.0
    assert medians[1] > 2.0 * medians[0]


# ----------------------------------------------------------------------------- bad inputs
def _m() -> LWPR:
    return LWPR(2, 1)


BAD_INPUTS = [
    (lambda: LWPR(0, 1), ValueError, "n_in must be >= 1"),
    (lambda: LWPR(2.0, 1), TypeError, "n_in must be an int"),
    (lambda: LWPR(2, 1, wgen=0.2), TypeError, "unrecognized keyword"),
    (lambda: LWPR(2, 1, w_gen=1.5), ValueError, "w_gen must be in"),
    (lambda: LWPR(2, 1, w_gen="0.2"), TypeError, "w_gen must be a real number"),
    (lambda: LWPR(2, 1, init_lambda=1.2), ValueError, "init_lambda must be in"),
    (lambda: LWPR(2, 1, penalty=-1.0), ValueError, "penalty must be in"),
    (lambda: LWPR(2, 1, meta="yes"), TypeError, "meta must be a bool"),
    (lambda: LWPR(2, 1, kernel="gauss"), ValueError, "kernel must be one of"),
    (lambda: LWPR(2, 1, init_D=[[1.0, 2.0], [2.0, 1.0]]), ValueError, "positive definite"),
    (lambda: LWPR(2, 1, init_D=[[1.0, 0.5], [0.0, 1.0]]), ValueError, "symmetric"),
    (lambda: LWPR(2, 1, init_D=np.eye(3)), ValueError, "init_D must be"),
    (lambda: LWPR(2, 1, init_alpha=-1.0), ValueError, "init_alpha must be finite and > 0"),
    (lambda: LWPR(2, 1, norm_in=[1.0, 0.0]), ValueError, "norm_in must be finite and > 0"),
    (lambda: LWPR(2, 1, norm_out=[1.0, 1.0]), ValueError, r"norm_out must be .* shape \(1,\)"),
    (lambda: _m().update([0.0, 0.0, 0.0], [1.0]), ValueError, r"x must have shape \(2,\)"),
    (lambda: _m().update([0.0, 0.0], [1.0, 2.0]), ValueError, r"y must have shape \(1,\)"),
    (lambda: _m().update(np.zeros((3, 2)), np.zeros(4)), ValueError, r"y must have shape \(3, 1\)"),
    (lambda: _m().update([np.nan, 0.0], [1.0]), ValueError, "x must be finite"),
    (lambda: _m().update([0.0, 0.0], [np.inf]), ValueError, "y must be finite"),
    (lambda: _m().update(["a", "b"], [1.0]), TypeError, "x must contain real numbers"),
    (lambda: _m().predict(np.zeros((4, 3))), ValueError, r"x must have shape"),
    (lambda: _m().predict([0.0, np.inf]), ValueError, "x must be finite"),
    (lambda: _m().predict([0.0, 0.0], cutoff=-0.1), ValueError, "cutoff must be in"),
    (lambda: _m().predict([0.0, 0.0], cutoff=1.0), ValueError, r"cutoff must be in \[0, 1\)"),
    (lambda: LWPR(2, 1, w_gen=0.0), ValueError, r"w_gen must be in \(0, 1\)"),
    (lambda: _m().predict_J([0.0, 0.0], cutoff=None), TypeError, "cutoff must be a real"),
    (lambda: _m().rf_center(0, 0), ValueError, r"n must be in \[0, 0\)"),
]


@pytest.mark.parametrize(
    "call, exception, match", BAD_INPUTS, ids=[str(i) for i in range(len(BAD_INPUTS))]
)
def test_bad_inputs(call, exception, match):
    with pytest.raises(exception, match=match):
        call()


@pytest.mark.parametrize(
    "x, y",
    [
        (np.array([[0.1, 0.2], [np.nan, 0.0]]), np.zeros((2, 1))),  # NaN in the 2nd row
        (np.zeros((2, 2)), np.array([[0.0], [np.inf]])),
        (np.zeros((2, 3)), np.zeros((2, 1))),
    ],
)
def test_failed_update_leaves_model_unchanged(cross_model, x, y):
    before = {k: v.copy() for k, v in state(cross_model).items()}
    with pytest.raises(ValueError):
        cross_model.update(x, y)
    after = state(cross_model)
    for key in before:
        np.testing.assert_array_equal(before[key], after[key], err_msg=key)


# ----------------------------------------------------------------------------- one update step
def _np_rf_step(F: dict, x, y, w, dwdq, hp: dict) -> tuple[dict, float]:
    """One update of a receptive field, in plain numpy, from the notes' §3.2-§3.5
    (docs/lwpr.md; the paper's incremental PLS and leave-one-out metric gradient, without meta
    learning). ``F`` holds the field's arrays (copies, changed in place); returns (F, ŷ_k)."""
    n = len(x)
    R = int(F["nreg"])
    lam, nd, sw = F["lambda"], F["n_data"], F["sum_w"]
    a = sw[0] * lam[0]
    F["mean_x"] = (a * F["mean_x"] + w * x) / (a + w)
    F["var_x"] = (a * F["var_x"] + w * (x - F["mean_x"]) ** 2) / (a + w)
    F["beta0"] = (a * F["beta0"] + w * y) / (a + w)
    t = y - F["beta0"]
    U, P, beta = F["U"], F["P"], F["beta"]
    z = [x - F["mean_x"]]
    s = np.zeros(n)
    ecv = np.zeros(n)
    res = t
    for r in range(R):  # projections with the current directions: cumulative residuals e_cv
        s[r] = U[r] @ z[r]
        z.append(z[r] - s[r] * P[r])
        res -= beta[r] * s[r]
        ecv[r] = res
    ratio = 0.0
    for r in range(R):
        sw[r] = lam[r] * sw[r] + w
        target = t if r == 0 else ecv[r - 1]
        F["SXY"][r] = (0.9 + 0.1 * lam[r]) * F["SXY"][r] + w * target * z[r]
        if F["SXY"][r] @ F["SXY"][r] > 1e-24:
            U[r] = F["SXY"][r] / np.linalg.norm(F["SXY"][r])
        F["SSs2"][r] = lam[r] * F["SSs2"][r] + w * s[r] ** 2
        F["SSYres"][r] = lam[r] * F["SSYres"][r] + w * target * s[r]
        F["SXX"][r] = lam[r] * F["SXX"][r] + w * s[r] * z[r]
        beta[r] = F["SSYres"][r] / F["SSs2"][r]
        P[r] = F["SXX"][r] / F["SSs2"][r]
        ratio += s[r] ** 2 / F["SSs2"][r]
    F["SSp"] = lam[R - 1] * F["SSp"] + w * w * ratio
    zz = x - F["mean_x"]
    for r in range(R):  # re-projected with the new directions
        s[r] = U[r] @ zz
        zz = zz - s[r] * P[r]
    R_used = R if nd[R - 1] > 2 * n else R - 1
    yk = F["beta0"] + beta[:R_used] @ s[:R_used]
    e = y - yk
    mature = nd[0] * (1 - lam[0]) > 0.1
    if mature:
        F["sum_e2"] = lam[R - 1] * F["sum_e2"] + w * e * e
        F["sum_e_cv2"][:R] = lam[:R] * F["sum_e_cv2"][:R] + w * ecv[:R] ** 2
    if nd[0] > 2 * n:
        F["trust"] = 1
    if hp["update_D"] and mature:
        Rd = int(np.sum(nd[:R] * (1 - lam[0]) > 0.1))
        W, E, e_cv = sw[0], F["sum_e_cv2"][Rd - 1], ecv[Rd - 1]
        Pr = s[:Rd] / F["SSs2"][:Rd]
        h = w * np.sum(s[:Rd] * Pr)
        tau = min(1.0, (F["sum_e2"] / (E + 1e-10)) ** 4)  # transient multiplier
        dJ1dw = (-E / W + e_cv**2 - np.sum(2 * e * Pr * F["H"][:Rd] + 2 * Pr**2 * F["r"][:Rd])) / W
        M, xt = F["M"], x - F["c"]
        free = np.eye(n, dtype=bool) if hp["diag_only"] else np.triu(np.ones((n, n), bool))
        dqdM = 2.0 * np.outer(M @ xt, xt)  # dq/dM_ij = 2 (M xt)_i xt_j
        dJ = w / W * 4.0 * hp["penalty"] / n * (M @ F["D"]) + dwdq * dqdM * dJ1dw
        dM = F["alpha"] * tau * dJ
        skip = free & (dM > 0.1 * np.abs(M[free]).max())  # would widen too fast
        F["alpha"][skip] *= 0.5
        M[free & ~skip] -= dM[free & ~skip]
        F["D"] = M.T @ M
        F["H"][:Rd] = lam[:Rd] * F["H"][:Rd] + w / (1 - h) * s[:Rd] * e_cv * tau
        F["r"][:Rd] = lam[:Rd] * F["r"][:Rd] + w * w * e_cv**2 / (1 - h) * s[:Rd] ** 2 * tau
    if R < n:  # §3.4: a new projection u = p = e_R
        mse = F["sum_e_cv2"][R - 2 : R] / sw[R - 2 : R] + 1e-10
        if mse[1] < hp["add_threshold"] * mse[0] and nd[R - 1] > 0.99 * nd[0]:
            if nd[R - 1] * (1 - lam[R - 1]) > 0.5:
                for key in ("U", "P", "SXY", "SXX"):
                    F[key][R] = 0.0
                U[R, R] = P[R, R] = 1.0
                for key, v in (("beta", 0.0), ("SSs2", hp["init_S2"]), ("SSYres", 0.0),
                               ("sum_w", 1e-10), ("sum_e_cv2", 0.0), ("n_data", 0.0),
                               ("lambda", hp["init_lambda"]), ("H", 0.0), ("r", 0.0)):  # fmt: skip
                    F[key][R] = v
                F["SSp"] = 0.0
                F["nreg"] = R + 1
    nd[:R] = lam[:R] * nd[:R] + 1.0  # an unweighted forgotten count of the updates
    lam[:R] = hp["tau_lambda"] * lam[:R] + hp["final_lambda"] * (1 - hp["tau_lambda"])
    return F, yk


def _np_fields() -> dict:
    """The layout (agents/learning/_lwpr_common.py) by the names of _np_rf_step."""
    from agents.learning import _lwpr_common as _c

    return dict(
        mat=dict(U=_c.U, P=_c.P, SXY=_c.SXY, SXX=_c.SXX, M=_c.M, D=_c.D, alpha=_c.ALPHA),
        vec={
            "c": _c.C,
            "mean_x": _c.MEAN_X,
            "var_x": _c.VAR_X,
            "beta": _c.BETA,
            "SSs2": _c.SS_S2,
            "SSYres": _c.SS_YRES,
            "sum_w": _c.SUM_W,
            "sum_e_cv2": _c.SUM_ECV2,
            "n_data": _c.N_DATA,
            "lambda": _c.LAMBDA,
            "H": _c.H_MEM,
            "r": _c.R_MEM,
        },  # fmt: skip
        scal=dict(beta0=_c.BETA0, sum_e2=_c.SUM_E2, SSp=_c.SSP),
        int=dict(nreg=_c.NREG, trust=_c.TRUST),
    )


def _np_field(m: LWPR, d: int, k: int) -> dict:
    """Copies of RF k of output d's arrays, by the names of _np_rf_step."""
    tabs = dict(mat=m._rf_mat, vec=m._rf_vec, scal=m._rf_scal, int=m._rf_int)
    return {
        name: np.array(tabs[t][d, k, i], dtype=float if t != "int" else np.int64)
        for t, fields in _np_fields().items()
        for name, i in fields.items()
    }


@pytest.mark.parametrize("diag_only", [True, False])
def test_each_update_step_follows_the_published_algorithm(diag_only):
    """Every update of a stream (300 samples, 3 inputs, normalised units, fast forgetting so the
    metric and projection rules take part early), replayed in plain numpy from the state the
    model held just before it (_np_rf_step: means, incremental PLS, confidence statistic,
    metric gradient step with its rejection rule and memory terms, projection addition,
    forgetting schedule; docs/lwpr.md §3.2-§3.5), and the field creation rule (§3.3: an RF at
    x when no activation exceeds w_gen, copying a trustworthy template's metric, alpha, beta0
    and nReg): every statistic of every field to 1e-9, and the returned prediction (the blend
    of the updated trustworthy local models)."""
    hp = dict(
        init_D=2.0, init_alpha=20.0, w_gen=0.3, penalty=1e-3, diag_only=diag_only,
        init_lambda=0.95, final_lambda=0.999, tau_lambda=0.99, norm_in=[2.0, 1.0, 0.5],
        norm_out=3.0,
    )  # fmt: skip
    m = LWPR(3, 1, **hp)
    rng = np.random.default_rng(11)
    X = rng.uniform(-1.0, 1.0, (300, 3))
    Y = np.sin(2 * X[:, 0]) + X[:, 1] * X[:, 2] + 0.5 * X[:, 2] + 0.05 * rng.standard_normal(300)
    X, Y = X * m.norm_in, 3.0 * Y
    full = {**m.hyperparameters}
    seen = dict(steps=0, rejected=0, added=0, template=0, trusted=0)
    for xr, yr in zip(X, Y, strict=True):
        x, y = xr / m.norm_in, yr / 3.0
        K = m.num_rfs[0]
        before = [_np_field(m, 0, k) for k in range(K)]
        yp = m.update(xr, [yr])[0]
        ws, ref, S, wsum = [], [], 0.0, 0.0
        for F in before:
            xt = x - F["c"]
            w = np.exp(-0.5 * xt @ F["D"] @ xt)
            ws.append(w)
            if w > 0.001:
                alpha0, nreg0, trust0 = F["alpha"].copy(), F["nreg"], F["trust"]
                F, yk = _np_rf_step(F, x, y, w, -0.5 * w, full)
                seen["steps"] += 1
                seen["rejected"] += int(np.any(F["alpha"] < alpha0))
                seen["added"] += int(F["nreg"] > nreg0)
                seen["trusted"] += int(F["trust"] > trust0)
                if F["trust"]:
                    S, wsum = S + w * yk, wsum + w
            ref.append(F)
        np.testing.assert_allclose(yp, 3.0 * S / wsum if wsum > 0 else 0.0, rtol=1e-9, atol=1e-12)
        got = [_np_field(m, 0, k) for k in range(K)]
        flat = [np.concatenate([np.ravel(F[key]) for key in F]) for F in (*got, *ref)]
        if K and not np.allclose(np.concatenate(flat[:K]), np.concatenate(flat[K:]), 1e-9, 1e-12):
            for g, F in zip(got, ref, strict=True):  # name the field
                for key in F:
                    np.testing.assert_allclose(g[key], F[key], 1e-9, 1e-12, err_msg=key)
        if K == 0 or max(ws) <= m.w_gen:  # a new field at x
            assert m.num_rfs[0] == K + 1
            i = int(np.argmax(ws)) if K else -1
            tmpl = got[i] if K and ws[i] > 0.1 * m.w_gen and ref[i]["trust"] else None
            seen["template"] += tmpl is not None
            new = _np_field(m, 0, K)
            np.testing.assert_array_equal(new["c"], x)
            np.testing.assert_array_equal(new["mean_x"], x)
            for key, init in (("D", m.init_D), ("M", m.init_M), ("alpha", m.init_alpha)):
                np.testing.assert_array_equal(new[key], tmpl[key] if tmpl else init, err_msg=key)
            assert new["beta0"] == (tmpl["beta0"] if tmpl else y)
            assert new["nreg"] == (tmpl["nreg"] if tmpl else 2)
            np.testing.assert_array_equal(new["U"][: new["nreg"]], np.eye(3)[: new["nreg"]])
            np.testing.assert_array_equal(new["sum_w"][: new["nreg"]], 1e-10)
        else:
            assert m.num_rfs[0] == K
    # the stream exercised every rule checked above
    assert seen["steps"] > 1000 and seen["added"] >= 1 and seen["trusted"] >= 5, seen
    assert seen["rejected"] >= 1 and seen["template"] >= 1, seen
    assert m.num_rfs[0] >= 5


# ----------------------------------------------------------------------------- prediction
def _np_predict(m: LWPR, x: np.ndarray, cutoff: float) -> tuple[np.ndarray, ...]:
    """Prediction, confidence and Jacobian at raw x in plain numpy from the fields' arrays, by
    the notes' §3.6-§3.7 (docs/lwpr.md): over the trustworthy fields with w > cutoff, the
    weighted mean of the local PLS models ŷ_k = β0 + Σ_r β_r s_r (the last projection left out
    while its n_data <= 2 n_in), σ_k² = sum_e_cv2 / (sum_w - SSp) (1 + w Σ_r s_r² / SSs2_r),
    and ∇ŷ = Σ_k (w_k b_k + (ŷ_k - ŷ) ∇w_k) / W with the PLS chain's slope b_k (G_1 = I,
    g_r = G_rᵀ u_r, G_{r+1} = G_r - p_r g_rᵀ) and ∇w_k = 2 w'(q) D_k (x - c_k)."""
    from agents.learning import _lwpr_common as _c

    n = m.n_in
    xn = x / m.norm_in
    y, conf, J = np.zeros(m.n_out), np.full(m.n_out, 1e20), np.zeros((m.n_out, n))
    for d in range(m.n_out):
        ws, ys, s2s, gs = [], [], [], []
        for k in range(m.num_rfs[d]):
            mat, vec, scal = m._rf_mat[d, k], m._rf_vec[d, k], m._rf_scal[d, k]
            if not m._rf_int[d, k, _c.TRUST]:
                continue
            xt = xn - vec[_c.C]
            q = xt @ mat[_c.D] @ xt
            if m.kernel == "Gaussian":
                w, dw = np.exp(-0.5 * q), -0.5 * np.exp(-0.5 * q)
            else:
                w, dw = (max(1.0 - q / 4.0, 0.0) ** 2, -0.5 * max(1.0 - q / 4.0, 0.0))
            if not w > cutoff:
                continue
            R = m._rf_int[d, k, _c.NREG]
            R_used = R if vec[_c.N_DATA, R - 1] > 2 * n else R - 1
            z, G = xn - vec[_c.MEAN_X], np.eye(n)
            yk, ratio, b = scal[_c.BETA0], 0.0, np.zeros(n)
            for r in range(R_used):
                u, p, beta = mat[_c.U, r], mat[_c.P, r], vec[_c.BETA, r]
                s = u @ z
                g = G.T @ u
                yk, b = yk + beta * s, b + beta * g
                z, G = z - s * p, G - np.outer(p, g)
                ratio += s * s / vec[_c.SS_S2, r]
            rl = max(R_used - 1, 0)
            s2 = vec[_c.SUM_ECV2, rl] / (vec[_c.SUM_W, rl] - scal[_c.SSP]) * (1.0 + w * ratio)
            ws.append(w)
            ys.append(yk)
            s2s.append(s2)
            gs.append((w * b, 2.0 * dw * mat[_c.D] @ xt))
        if not ws:
            continue
        w, yk, W = np.array(ws), np.array(ys), sum(ws)
        yhat = w @ yk / W
        y[d] = yhat * m.norm_out[d]
        var = w @ np.array(s2s) + w @ yk**2 - (w @ yk) ** 2 / W
        conf[d] = np.sqrt(abs(var)) / W * m.norm_out[d]
        grad = sum(wb + (yk[i] - yhat) * gw for i, (wb, gw) in enumerate(gs)) / W
        J[d] = grad * m.norm_out[d] / m.norm_in
    return y, conf, J


@pytest.mark.parametrize("case", ["cross", "full-metric", "bisquare", "dyn"])
def test_prediction_confidence_and_jacobian_follow_the_local_pls_models(case, cross_model,
                                                                        dyn_model):  # fmt: skip
    """predict, predict_conf and predict_J equal a plain-numpy evaluation of the fields' own
    PLS chains (_np_predict, docs/lwpr.md §3.6-§3.7; no cached slope, no tables) to 1e-9, at
    cutoff 0 and 0.001, on diagonal and full metrics, both kernels and 10 inputs with immature
    projections; at cutoff 0 points far from every field still get the blend of their nearest
    fields, as the reference's w > 0: (1.8, -1.9) (nearest q ~ 80-95) and (3, 3) (nearest q ~ 410,
    w ~ e^-205: beyond q = 150, inside the q_limit of 1500 where exp(-q/2) underflows)."""
    rng = np.random.default_rng(5)
    if case in ("cross", "dyn"):
        m = cross_model if case == "cross" else dyn_model[0]
    else:
        X, y = cross_stream(1500, seed=8)
        opt = dict(diag_only=False) if case == "full-metric" else dict(kernel="BiSquare")
        m = LWPR(2, 1, **{**CROSS_SETTINGS, **opt}, norm_in=[1.0, 2.0], norm_out=0.5)
        m.update(X * [1.0, 2.0], 0.5 * y)
    pts = dyn_model[1][:8] if case == "dyn" else rng.uniform(-1.0, 1.0, (8, 2)) * m.norm_in
    if case in ("cross", "full-metric"):
        pts = np.vstack([pts, [[1.8, -1.9], [3.0, 3.0]] * m.norm_in])  # far outside the data
    for cutoff in (0.0, CUTOFF):
        for i, x in enumerate(pts):
            ref_y, ref_conf, ref_J = _np_predict(m, x, cutoff)
            y, conf = m.predict_conf(x, cutoff)
            np.testing.assert_allclose(m.predict(x, cutoff), ref_y, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(y, ref_y, rtol=1e-9, atol=1e-12)
            # the variance is a difference of sums (nearly equal far away, with one field): 1e-5
            # at (1.8, -1.9); at (3, 3) (W ~ e^-205) it is all rounding, so not compared
            if i < 9:
                rtol = 1e-5 if i == 8 else 1e-9
                np.testing.assert_allclose(conf, ref_conf, rtol=rtol, atol=1e-8)
            np.testing.assert_allclose(m.predict_J(x, cutoff)[1], ref_J, rtol=1e-8, atol=1e-10)
        if case in ("cross", "full-metric"):  # the far points
            for x in pts[8:]:
                ref_y = _np_predict(m, x, cutoff)[0]
                assert abs(ref_y[0]) > 1e-3 if cutoff == 0.0 else ref_y[0] == 0.0


# ----------------------------------------------------------------------------- add and prune
def test_fields_are_added_at_w_gen_and_the_narrower_of_two_is_pruned(tmp_path):
    """§3.3 (docs/lwpr.md; paper and MATLAB code): a field is created when the largest
    activation is <= w_gen (equality included), and when the two largest exceed w_prune the
    one with the larger trace(D) (the narrower) is deleted; one active field is never pruned.
    BiSquare activations here are exact binary fractions: at x = 0.5 from a field at 0 with
    D = 4, q = 1 and w = (1 - 1/4)² = 0.5625 = w_gen. The file keeps the pruned count."""
    m = LWPR(1, 1, kernel="BiSquare", init_D=4.0, w_gen=0.5625, w_prune=0.3, update_D=False)
    m.update([0.0], [1.0])
    m.update([0.0], [1.0])  # w = 1 > w_gen and the only active field: neither added nor pruned
    assert m.num_rfs.tolist() == [1] and m.n_pruned.tolist() == [0]
    m.init_D = 100.0  # the next field is narrower
    m.update([0.5], [2.0])  # w = 0.5625 exactly
    assert m.num_rfs.tolist() == [2]
    assert m.rf_center(0, 1).tolist() == [0.5] and m.rf_D(0, 1).tolist() == [[100.0]]
    m.update([0.45], [2.0])  # w = 0.636 (D = 4) and 0.879 (D = 100), both > w_prune
    assert m.num_rfs.tolist() == [1] and m.n_pruned.tolist() == [1]
    assert m.rf_center(0, 0).tolist() == [0.0] and m.rf_D(0, 0).tolist() == [[4.0]]
    m.save(tmp_path / "m.npz")
    assert LWPR.load(tmp_path / "m.npz").n_pruned.tolist() == [1]


# ----------------------------------------------------------------------------- units
def test_statistics_centres_and_init_M_are_in_raw_units():
    """mean_x is the plain mean of the raw inputs (numpy) and var_x the reference's running
    variance of them (v_k = (k v_(k-1) + (x_k - mean_k)²) / (k + 1), unrolled here), rf_center gives a centre in raw units whatever norm_in (the first field sits at the first
    input), and init_M = M sets init_D = MᵀM (closed form, also for a full M)."""
    rng = np.random.default_rng(2)
    X = rng.normal([1.0, -2.0], [0.5, 3.0], (200, 2))
    m = LWPR(2, 1, norm_in=[4.0, 0.25])
    m.update(X, X[:, 0])
    np.testing.assert_allclose(m.mean_x, X.mean(axis=0), rtol=1e-12)
    v = np.zeros(2)
    for k, x in enumerate(X):
        v = (k * v + (x - X[: k + 1].mean(axis=0)) ** 2) / (k + 1)
    np.testing.assert_allclose(m.var_x, v, rtol=1e-10)
    np.testing.assert_allclose(m.rf_center(0, 0), X[0], rtol=1e-15)
    M = np.array([[2.0, 1.0], [0.0, -3.0]])
    m.init_M = M
    np.testing.assert_array_equal(m.init_D, [[4.0, 2.0], [2.0, 10.0]])
