"""Locally weighted projection regression (LWPR), incremental, with analytic Jacobians.

An implementation, written from the published algorithm, of

* S. Vijayakumar, A. D'Souza, S. Schaal, "Incremental online learning in high dimensions",
  Neural Computation 17(12), 2005 (the algorithm, the Jacobian of eq. 14-15), and
* S. Klanke, S. Vijayakumar, S. Schaal, "A library for locally weighted projection
  regression", JMLR 9, 2008 (the reference library ``lwpr`` 1.2.6, whose Python binding's
  names, defaults and numbers this module follows).

Each output has its own set of receptive fields (RFs). An RF k has a centre c_k, a distance
metric D_k = M_kᵀ M_k (M_k upper triangular) and a local linear model fitted by incremental
partial least squares (PLS) with forgetting. Its activation is w_k = exp(-q/2) (Gaussian) or
(1 - q/4)² for q < 4 (BiSquare), with q = (x - c_k)ᵀ D_k (x - c_k). The prediction is the
activation-weighted mean of the trustworthy local models with w_k > cutoff.

Quick start::

    model = LWPR(2, 1, init_D=50.0, init_alpha=250.0, w_gen=0.2)
    for x, y in stream:                      # x: (2,), y: (1,)
        model.update(x, y)
    y, J = model.predict_J(X, cutoff=0.001)   # X: (N, 2) -> y: (N, 1), J: (N, 1, 2)

Batched calls (a leading axis of N samples) give exactly the same numbers as N single calls.
See ``docs/lwpr.md`` for the hyperparameters, the file format and the deviations from the
reference library.
"""

from __future__ import annotations

import os
from typing import Any, Generic, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _lwpr_common as _c
from . import _lwpr_predict as _p
from . import _lwpr_update as _u

Array = NDArray[np.float64]

__all__ = ["LWPR", "FORMAT_VERSION", "KERNELS"]

#: Version of the ``.npz`` file layout written by :meth:`LWPR.save`.
FORMAT_VERSION = 1
_FORMAT_TAG = "agents.lwpr"  # format name (kept from the first release), not a module path

#: Activation kernels and their ids in the compiled code.
KERNELS: dict[str, int] = {"Gaussian": 0, "BiSquare": 1}

_MIN_CAPACITY = 16

#: The prediction tables (tab_n, tab_c, tab_d, tab_lin, tab_D, tab_full, tab_order, tab_key,
#: tab_same, tab_lt) of :func:`agents.learning._lwpr_predict.build_tables`: tab_order and
#: tab_key are the activation window, tab_same marks outputs sharing their RFs.
_Tables = tuple[
    NDArray[np.int64], Array, Array, Array, Array, NDArray[np.int64], NDArray[np.int64], Array,
    NDArray[np.int64], Array,
]  # fmt: skip

T = TypeVar("T")


# ------------------------------------------------------------------------------------------
# hyperparameter descriptors
# ------------------------------------------------------------------------------------------
class _Hyper(Generic[T]):
    """A validated hyperparameter stored in ``obj._hp[name]``."""

    def __init__(self, doc: str) -> None:
        self.__doc__ = doc
        self.name = ""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, objtype: type | None = None) -> T:
        if obj is None:
            return self  # type: ignore[return-value]
        value = obj._hp[self.name]
        return value.copy() if isinstance(value, np.ndarray) else value

    def __set__(self, obj: Any, value: Any) -> None:
        obj._hp[self.name] = self.convert(obj, value)
        obj._hp_vec = None

    def convert(self, obj: Any, value: Any) -> T:  # pragma: no cover - overridden
        raise NotImplementedError


class _Float(_Hyper[float]):
    def __init__(self, doc: str, lo: float, hi: float, lo_open: int, hi_open: int) -> None:
        """``lo_open``/``hi_open``: 1 if the bound itself is excluded, 0 if allowed."""
        super().__init__(doc)
        self.lo, self.hi, self.lo_open, self.hi_open = lo, hi, lo_open, hi_open

    def convert(self, obj: Any, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise TypeError(f"{self.name} must be a real number, got {value!r}")
        v = float(value)
        ok = np.isfinite(v) and (v > self.lo if self.lo_open else v >= self.lo)
        ok = ok and (v < self.hi if self.hi_open else v <= self.hi)
        if not ok:
            lb = "(" if self.lo_open else "["
            rb = ")" if self.hi_open else "]"
            raise ValueError(f"{self.name} must be in {lb}{self.lo}, {self.hi}{rb}, got {value!r}")
        return v


class _Bool(_Hyper[bool]):
    def convert(self, obj: Any, value: Any) -> bool:
        if isinstance(value, (bool, np.bool_)) or (
            isinstance(value, (int, np.integer)) and value in (0, 1)
        ):
            return bool(value)
        raise TypeError(f"{self.name} must be a bool (or 0/1), got {value!r}")


class _Kernel(_Hyper[str]):
    def convert(self, obj: Any, value: Any) -> str:
        if not isinstance(value, str) or value not in KERNELS:
            raise ValueError(f"kernel must be one of {sorted(KERNELS)}, got {value!r}")
        return value


class _Norm(_Hyper[Array]):
    def __init__(self, doc: str, size_attr: str) -> None:
        super().__init__(doc)
        self.size_attr = size_attr

    def convert(self, obj: Any, value: Any) -> Array:
        size = getattr(obj, self.size_attr)
        v = _real_array(self.name, value)
        if v.ndim == 0:
            v = np.full(size, float(v))
        if v.shape != (size,):
            raise ValueError(f"{self.name} must be a scalar or have shape ({size},), got {v.shape}")
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(f"{self.name} must be finite and > 0, got {v}")
        return v.copy()


class _Alpha(_Hyper[Array]):
    def convert(self, obj: Any, value: Any) -> Array:
        n = obj.n_in
        v = _real_array("init_alpha", value)
        if v.ndim == 0:
            v = np.full((n, n), float(v))
        if v.shape != (n, n):
            raise ValueError(f"init_alpha must be a scalar or have shape ({n}, {n}), got {v.shape}")
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(f"init_alpha must be finite and > 0, got {v}")
        return v.copy()


def _real_array(name: str, value: Any) -> Array:
    """value as a float64 array (a new one unless it already is); TypeError if not real."""
    if type(value) is np.ndarray and value.dtype == np.float64:
        return value
    try:
        a = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise ValueError(f"{name} must be an array of real numbers: {exc}") from exc
    if a.dtype.kind not in "biuf":
        raise TypeError(f"{name} must contain real numbers, got dtype {a.dtype}")
    return a.astype(np.float64)


# ------------------------------------------------------------------------------------------
# the model
# ------------------------------------------------------------------------------------------

#: Bounds of a model file's declared sizes (a file claiming more is refused unread).
_MAX_DIM = 1000
_MAX_RFS = 1_000_000
#: Largest magnitude of a receptive field's statistic in a model file: a learned model's are
#: many orders below (sums of weights and squares over its data), and a product of up to four
#: of them, as the prediction and its Jacobian form, stays finite.
_MAX_MAGNITUDE = 1e75


def _check_metric(D: np.ndarray, where: str) -> None:
    """Every ``D[k]`` symmetric positive definite (what the kernels' distances rely on)."""
    if D.size and not np.allclose(D, np.swapaxes(D, -1, -2), rtol=1e-10, atol=1e-12):
        raise _artifact_error(f"{where}: a distance metric D is not symmetric")
    for k in range(D.shape[0]):
        try:
            np.linalg.cholesky(D[k])
        except np.linalg.LinAlgError:
            raise _artifact_error(
                f"{where}: distance metric D of receptive field {k} is not positive definite"
            ) from None


def _check_rfs(model: LWPR, d: int, K: int, where: str) -> None:
    """The per-field invariants of output ``d``'s ``K`` receptive fields."""
    ints = dict(zip(model._RF_INT_FIELDS, np.moveaxis(model._rf_int[d, :K], -1, 0), strict=True))
    n_reg = ints["nReg"]
    if np.any((n_reg < 1) | (n_reg > model.n_in)):
        raise _artifact_error(f"{where}: nReg must be in [1, {model.n_in}], got {n_reg.tolist()}")
    for flag in ("trustworthy", "full", "slope_ok"):
        if np.any((ints[flag] != 0) & (ints[flag] != 1)):
            raise _artifact_error(f"{where}: {flag} must be 0 or 1")
    vec = dict(zip(model._RF_VEC_FIELDS, np.moveaxis(model._rf_vec[d, :K], -2, 0), strict=True))
    for name in ("var_x", "sum_w", "n_data"):
        if np.any(vec[name] < 0):
            raise _artifact_error(f"{where}: {name} must be >= 0")
    # the forgetting factors of a field's projections divide its statistics (a projection
    # added later is initialised by the kernel)
    active = np.arange(model.n_in)[None, :] < n_reg[:, None]
    lam = vec["lambda"][active]
    if np.any((lam <= 0) | (lam > 1)):
        raise _artifact_error(
            f"{where}: lambda (forgetting factors) of the projections must be in (0, 1]"
        )
    for table, fields in model._rf_tables()[:3]:  # the float tables, fields on axis 2
        for i, name in enumerate(fields):
            if np.any(np.abs(table[d, :K, i]) > _MAX_MAGNITUDE):
                raise _artifact_error(
                    f"{where}: {name} has values beyond ±{_MAX_MAGNITUDE:g} (products of "
                    "up to four such stay finite in the kernels)"
                )
    i_D = model._RF_MAT_FIELDS.index("D")
    _check_metric(model._rf_mat[d, :K, i_D], where)


def _artifact_error(msg: str) -> ValueError:
    from agents.artifacts import ArtifactError

    return ArtifactError(msg)


class LWPR:
    """Incremental LWPR model with ``n_in`` inputs and ``n_out`` outputs.

    Names follow the reference library's Python binding (``lwpr.LWPR``). Hyperparameters are
    validated attributes and may also be given as keyword arguments; an unknown keyword is a
    ``TypeError``. Defaults are the reference library's (see ``docs/lwpr.md``).

    Args:
        n_in: Number of inputs (>= 1).
        n_out: Number of outputs (>= 1); each output gets its own set of receptive fields.
        **hyperparameters: Any of :attr:`HYPERPARAMETERS`, e.g. ``init_D=50.0``.

    Attributes:
        n_in: Number of inputs.
        n_out: Number of outputs.
        n_data: Number of training samples seen.
        num_rfs: Receptive fields per output, int array ``(n_out,)``.
        n_pruned: Pruned receptive fields per output, int array ``(n_out,)``.
        mean_x: Mean of the raw training inputs ``(n_in,)`` (statistics only).
        var_x: Variance of the raw training inputs ``(n_in,)`` (statistics only).

    The model is deterministic: it uses no random numbers.
    """

    w_gen = _Float("Create an RF when no activation exceeds this (default 0.1).", 0, 1, 1, 1)
    w_prune = _Float(
        "Prune one of two RFs both activated above this (default 1.0: never).", 0, np.inf, 1, 1
    )
    penalty = _Float("Smoothness penalty gamma on D (used as gamma/n_in; 1e-6).", 0, np.inf, 0, 1)
    meta = _Bool("Meta-learn the learning rates of M by IDBD (default False).")
    meta_rate = _Float("Meta learning rate (default 250).", 0, np.inf, 0, 1)
    diag_only = _Bool("Adapt only the diagonal of M (default True).")
    update_D = _Bool("Adapt the distance metrics at all (default True).")
    init_lambda = _Float("Initial forgetting factor (default 0.999).", 0, 1, 1, 0)
    final_lambda = _Float("Final forgetting factor (default 0.99999).", 0, 1, 1, 0)
    tau_lambda = _Float("Annealing rate of the forgetting factor (default 0.9999).", 0, 1, 0, 0)
    init_S2 = _Float("Initial sum of squared projections (default 1e-10).", 0, np.inf, 1, 1)
    add_threshold = _Float("nMSE ratio below which a projection is added (0.5).", 0, np.inf, 1, 1)
    kernel = _Kernel("Activation kernel, 'Gaussian' (default) or 'BiSquare'.")
    norm_in = _Norm("Input normalisation (n_in,): x / norm_in before kernels (default 1).", "n_in")
    norm_out = _Norm("Output normalisation (n_out,) (default 1).", "n_out")
    init_alpha = _Alpha("Initial learning rates of M, (n_in, n_in) (scalar accepted; 50).")

    _tables: _Tables | None  # see _lwpr_predict.build_tables

    #: Names accepted as keyword arguments (and saved with the model).
    HYPERPARAMETERS: tuple[str, ...] = (
        "init_D",
        "init_alpha",
        "w_gen",
        "w_prune",
        "penalty",
        "meta",
        "meta_rate",
        "diag_only",
        "update_D",
        "init_lambda",
        "final_lambda",
        "tau_lambda",
        "init_S2",
        "add_threshold",
        "kernel",
        "norm_in",
        "norm_out",
    )

    def __init__(self, n_in: int, n_out: int, **hyperparameters: Any) -> None:
        for name, v in (("n_in", n_in), ("n_out", n_out)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"{name} must be an int, got {v!r}")
            if v < 1:
                raise ValueError(f"{name} must be >= 1, got {v}")
        unknown = sorted(set(hyperparameters) - set(self.HYPERPARAMETERS) - {"init_M"})
        if unknown:
            raise TypeError(
                f"unrecognized keyword(s): {', '.join(unknown)}; "
                f"allowed: {', '.join(self.HYPERPARAMETERS)}"
            )
        if "init_D" in hyperparameters and "init_M" in hyperparameters:
            raise TypeError("give init_D or init_M, not both")
        self.n_in = int(n_in)
        self.n_out = int(n_out)
        self._hp: dict[str, Any] = {}
        self._hp_vec: Array | None = None
        # reference defaults (lwpr_init_model)
        self.init_D = 25.0
        self.init_alpha = 50.0
        self.w_gen = 0.1
        self.w_prune = 1.0
        self.penalty = 1e-6
        self.meta = False
        self.meta_rate = 250.0
        self.diag_only = True
        self.update_D = True
        self.init_lambda = 0.999
        self.final_lambda = 0.99999
        self.tau_lambda = 0.9999
        self.init_S2 = 1e-10
        self.add_threshold = 0.5
        self.kernel = "Gaussian"
        self.norm_in = 1.0
        self.norm_out = 1.0
        for name, value in hyperparameters.items():
            setattr(self, name, value)
        self._n_data = np.zeros(1, np.int64)
        self._stats = np.zeros((2, self.n_in))
        self._num_rfs = np.zeros(self.n_out, np.int64)
        self._n_pruned = np.zeros(self.n_out, np.int64)
        self._allocate(_MIN_CAPACITY)

    # --------------------------------------------------------------------------- metric init
    @property
    def init_D(self) -> Array:
        """Initial distance metric of new RFs, SPD ``(n_in, n_in)`` (default 25·I).

        Accepts a scalar s (s·I), a vector d (diag(d)) or an SPD matrix; stores its upper
        Cholesky factor as :attr:`init_M`.
        """
        return self._hp["init_D"].copy()

    @init_D.setter
    def init_D(self, value: ArrayLike) -> None:
        n = self.n_in
        v = _real_array("init_D", value)
        if v.ndim == 0:
            v = np.eye(n) * float(v)
        elif v.ndim == 1 and v.shape == (n,):
            v = np.diag(v)
        if v.shape != (n, n):
            raise ValueError(
                f"init_D must be a scalar, a vector ({n},) or a matrix ({n}, {n}), got {v.shape}"
            )
        if not np.all(np.isfinite(v)) or not np.array_equal(v, v.T):
            raise ValueError("init_D must be finite and symmetric")
        try:
            L = np.linalg.cholesky(v)
        except np.linalg.LinAlgError:
            raise ValueError("init_D must be positive definite") from None
        M = L.T.copy()
        if np.count_nonzero(v - np.diag(np.diag(v))) == 0:  # exact for diagonal metrics
            M = np.diag(np.sqrt(np.diag(v)))
        self._hp["init_D"] = v.copy()
        self._hp["init_M"] = M
        self._hp_vec = None

    @property
    def init_M(self) -> Array:
        """Upper-triangular factor of :attr:`init_D` (init_D = init_Mᵀ init_M)."""
        return self._hp["init_M"].copy()

    @init_M.setter
    def init_M(self, value: ArrayLike) -> None:
        n = self.n_in
        v = _real_array("init_M", value)
        if v.shape != (n, n) or not np.all(np.isfinite(v)):
            raise ValueError(f"init_M must be a finite ({n}, {n}) matrix, got shape {v.shape}")
        if np.any(np.tril(v, -1) != 0) or np.any(np.diag(v) == 0):
            raise ValueError("init_M must be upper triangular with a non-zero diagonal")
        self._hp["init_M"] = v.copy()
        self._hp["init_D"] = v.T @ v
        self._hp_vec = None

    # --------------------------------------------------------------------------- statistics
    @property
    def n_data(self) -> int:
        """Number of training samples seen."""
        return int(self._n_data[0])

    @property
    def num_rfs(self) -> NDArray[np.int64]:
        """Number of receptive fields per output, ``(n_out,)``."""
        return self._num_rfs.copy()

    @property
    def n_pruned(self) -> NDArray[np.int64]:
        """Number of pruned receptive fields per output, ``(n_out,)``."""
        return self._n_pruned.copy()

    @property
    def mean_x(self) -> Array:
        """Mean of the raw training inputs, ``(n_in,)``."""
        return self._stats[0].copy()

    @property
    def var_x(self) -> Array:
        """Variance of the raw training inputs, ``(n_in,)``."""
        return self._stats[1].copy()

    @property
    def hyperparameters(self) -> dict[str, Any]:
        """Current hyperparameters (copies), usable as ``LWPR(n_in, n_out, **hp)``."""
        return {name: getattr(self, name) for name in self.HYPERPARAMETERS}

    def rf_center(self, dim: int, n: int) -> Array:
        """Centre of RF ``n`` of output ``dim`` in raw input units, ``(n_in,)``."""
        self._check_rf(dim, n)
        return self._rf_vec[dim, n, _c.C] * self._hp["norm_in"]

    def rf_D(self, dim: int, n: int) -> Array:
        """Distance metric of RF ``n`` of output ``dim`` (normalised inputs), ``(n_in, n_in)``."""
        self._check_rf(dim, n)
        return self._rf_mat[dim, n, _c.D].copy()

    def rf_nreg(self, dim: int, n: int) -> int:
        """Number of PLS projections of RF ``n`` of output ``dim``."""
        self._check_rf(dim, n)
        return int(self._rf_int[dim, n, _c.NREG])

    def kernel_state(self) -> tuple[Any, ...]:
        """The arrays the compiled prediction reads, for fused kernels (private layout).

        Returns ``(norm_in, norm_out, tab_n, tab_c, tab_d, tab_lin, tab_D, tab_full, tab_order,
        tab_key, tab_same, tab_lt, kernel_id)``,
        the prediction tables as :func:`agents.learning._lwpr_predict.predict_tab_point` takes
        them (built from the RF arrays once per model change, returned without copying).
        Valid until the next :meth:`update`.
        """
        g = self._hp
        return (g["norm_in"], g["norm_out"], *self._prediction_tables(), KERNELS[g["kernel"]])

    def _prediction_tables(self) -> _Tables:
        """The trustworthy RFs in contiguous tables (built once per model change)."""
        if self._tables is None:
            self._tables = _p.build_tables(
                self._rf_mat, self._rf_vec, self._rf_scal, self._rf_int, self._num_rfs
            )
        return self._tables

    def _check_rf(self, dim: int, n: int) -> None:
        if not 0 <= dim < self.n_out:
            raise ValueError(f"dim must be in [0, {self.n_out}), got {dim}")
        if not 0 <= n < self._num_rfs[dim]:
            raise ValueError(f"n must be in [0, {self._num_rfs[dim]}) for output {dim}, got {n}")

    # --------------------------------------------------------------------------- storage
    def _allocate(self, cap: int) -> None:
        n, m = self.n_in, self.n_out
        self._rf_mat = np.zeros((m, cap, _c.N_MAT, n, n))
        self._rf_vec = np.zeros((m, cap, _c.N_VEC, n))
        self._rf_scal = np.zeros((m, cap, _c.N_SCAL))
        self._rf_int = np.zeros((m, cap, _c.N_INT), np.int64)
        self._tables = None  # prediction tables; None: stale

    def _grow(self) -> None:
        old = (self._rf_mat, self._rf_vec, self._rf_scal, self._rf_int)
        cap = old[0].shape[1]
        self._allocate(2 * cap)
        new = (self._rf_mat, self._rf_vec, self._rf_scal, self._rf_int)
        for dst, src in zip(new, old, strict=True):
            dst[:, :cap] = src

    def _hp_vector(self) -> Array:
        if self._hp_vec is None:
            hp = np.zeros(_u.N_HP)
            g = self._hp
            hp[_u.HP_W_GEN] = g["w_gen"]
            hp[_u.HP_W_PRUNE] = g["w_prune"]
            hp[_u.HP_PENALTY] = g["penalty"]
            hp[_u.HP_META] = g["meta"]
            hp[_u.HP_META_RATE] = g["meta_rate"]
            hp[_u.HP_DIAG_ONLY] = g["diag_only"]
            hp[_u.HP_UPDATE_D] = g["update_D"]
            hp[_u.HP_INIT_LAMBDA] = g["init_lambda"]
            hp[_u.HP_FINAL_LAMBDA] = g["final_lambda"]
            hp[_u.HP_TAU_LAMBDA] = g["tau_lambda"]
            hp[_u.HP_INIT_S2] = g["init_S2"]
            hp[_u.HP_ADD_THRESHOLD] = g["add_threshold"]
            hp[_u.HP_KERNEL] = KERNELS[g["kernel"]]
            hp[_u.HP_INIT_FULL] = float(np.count_nonzero(np.triu(g["init_M"], 1)) > 0)
            self._hp_vec = hp
        return self._hp_vec

    # --------------------------------------------------------------------------- inputs
    def _inputs(self, x: ArrayLike, name: str = "x") -> tuple[Array, bool]:
        """x as a C-contiguous (N, n_in) array and whether it was a single sample."""
        a = _real_array(name, x)
        if a.ndim == 1 and a.shape[0] == self.n_in:
            single, a = True, a[None, :]
        elif a.ndim == 2 and a.shape[1] == self.n_in:
            single = False
        else:
            raise ValueError(
                f"{name} must have shape ({self.n_in},) or (N, {self.n_in}), got {a.shape}"
            )
        if not np.isfinite(a).all():
            raise ValueError(f"{name} must be finite (no NaN or inf)")
        return np.ascontiguousarray(a), single

    def _targets(self, y: ArrayLike, n: int, single: bool) -> Array:
        a = _real_array("y", y)
        m = self.n_out
        if single:
            if a.ndim == 0 and m == 1:
                a = a.reshape(1)
            if a.shape != (m,):
                raise ValueError(f"y must have shape ({m},) for a single x, got {a.shape}")
            a = a[None, :]
        else:
            if a.ndim == 1 and m == 1:
                a = a[:, None]
            if a.shape != (n, m):
                raise ValueError(f"y must have shape ({n}, {m}) for X of {n} rows, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("y must be finite (no NaN or inf)")
        return np.ascontiguousarray(a)

    @staticmethod
    def _cutoff(cutoff: float) -> float:
        if type(cutoff) is not float and (
            isinstance(cutoff, bool)
            or not isinstance(cutoff, (int, float, np.integer, np.floating))
        ):
            raise TypeError(f"cutoff must be a real number, got {cutoff!r}")
        if not (0.0 <= float(cutoff) < 1.0):
            raise ValueError(f"cutoff must be in [0, 1), got {cutoff!r}")
        return float(cutoff)

    # --------------------------------------------------------------------------- training
    def update(self, x: ArrayLike, y: ArrayLike) -> Array:
        """Train on one sample, or on a sequence of samples one after another.

        Args:
            x: Input ``(n_in,)``, or a batch ``(N, n_in)`` processed in row order.
            y: Target ``(n_out,)`` (a scalar if n_out = 1), or ``(N, n_out)`` (``(N,)`` if
                n_out = 1).

        Returns:
            The model's prediction for x blended from the already updated local models (as the
            reference's ``update``): ``(n_out,)``, or ``(N, n_out)`` for a batch, each row
            computed just after its own update. A batch gives exactly the same model as N
            single calls.

        Raises:
            ValueError: Wrong shape or non-finite values; the model is left unchanged.
        """
        X, single = self._inputs(x)
        Y = self._targets(y, X.shape[0], single)
        yp = np.zeros((X.shape[0], self.n_out))
        hp = self._hp_vector()
        g = self._hp
        self._tables = None
        i = 0
        while i < X.shape[0]:
            i = _u.update_batch(
                X, Y, i, g["norm_in"], g["norm_out"], self._rf_mat, self._rf_vec,
                self._rf_scal, self._rf_int, self._num_rfs, self._n_pruned, self._stats,
                self._n_data, hp, g["init_M"], g["init_D"], g["init_alpha"], yp,
            )  # fmt: skip
            if i < X.shape[0]:
                self._grow()
        return yp[0] if single else yp

    # --------------------------------------------------------------------------- prediction
    def _predict(self, x: ArrayLike, cutoff: float, mode: int) -> tuple[Array, Array, Array, bool]:
        X, single = self._inputs(x)
        cutoff = self._cutoff(cutoff)
        N = X.shape[0]
        y = np.empty((N, self.n_out))
        conf = np.empty((N if mode == 1 else 0, self.n_out))
        J = np.empty((N if mode == 2 else 0, self.n_out, self.n_in))
        g = self._hp
        if mode == 1:
            _p.predict_batch(
                X, g["norm_in"], g["norm_out"], self._rf_mat, self._rf_vec, self._rf_scal,
                self._rf_int, self._num_rfs, KERNELS[g["kernel"]], cutoff, mode, y, conf, J,
            )  # fmt: skip
        else:
            _p.predict_tab_batch(
                X, g["norm_in"], g["norm_out"], *self._prediction_tables(),
                KERNELS[g["kernel"]], cutoff, mode == 2, y, J,
            )  # fmt: skip
        return y, conf, J, single

    def predict(self, x: ArrayLike, cutoff: float = 0.0) -> Array:
        """Predict ``(n_out,)`` for x ``(n_in,)``, or ``(N, n_out)`` for X ``(N, n_in)``.

        Args:
            x: Query point(s).
            cutoff: Only RFs with activation > cutoff take part (reference default 0.0;
                the reference demos and C++ wrapper use 0.001).

        Returns:
            The activation-weighted mean of the trustworthy local models; 0 for an output where
            no RF qualifies.
        """
        y, _, _, single = self._predict(x, cutoff, 0)
        return y[0] if single else y

    def predict_conf(self, x: ArrayLike, cutoff: float = 0.0) -> tuple[Array, Array]:
        """Prediction and its one-standard-deviation confidence bound.

        Returns:
            ``(y, conf)``, each ``(n_out,)`` or ``(N, n_out)``; conf is 1e20 where no RF
            qualifies.
        """
        y, conf, _, single = self._predict(x, cutoff, 1)
        return (y[0], conf[0]) if single else (y, conf)

    def predict_J(self, x: ArrayLike, cutoff: float = 0.0) -> tuple[Array, Array]:
        """Prediction and its analytic Jacobian ∂y/∂x (paper eq. 14-15).

        Returns:
            ``(y, J)`` with y ``(n_out,)`` and J ``(n_out, n_in)`` for a single x, or y
            ``(N, n_out)`` and J ``(N, n_out, n_in)`` for a batch. J is the derivative of
            :meth:`predict` with the same cutoff wherever no activation crosses the cutoff.
        """
        y, _, J, single = self._predict(x, cutoff, 2)
        return (y[0], J[0]) if single else (y, J)

    # --------------------------------------------------------------------------- files
    _RF_MAT_FIELDS = ("U", "P", "SXresYres", "SSXres", "M", "D", "alpha", "b", "h")
    _RF_VEC_FIELDS = (
        "c", "mean_x", "var_x", "slope", "beta", "SSs2", "SSYres", "sum_w", "sum_e_cv2",
        "n_data", "lambda", "H", "r",
    )  # fmt: skip
    _RF_SCAL_FIELDS = ("beta0", "sum_e2", "SSp")
    _RF_INT_FIELDS = ("nReg", "trustworthy", "full", "slope_ok")

    def _rf_tables(self) -> tuple[tuple[np.ndarray, tuple[str, ...]], ...]:
        """The four per-field tables and their file field names (what save/load walk)."""
        return (
            (self._rf_mat, self._RF_MAT_FIELDS),
            (self._rf_vec, self._RF_VEC_FIELDS),
            (self._rf_scal, self._RF_SCAL_FIELDS),
            (self._rf_int, self._RF_INT_FIELDS),
        )

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the model to ``path`` as an uncompressed ``.npz`` (no pickle).

        Layout (format version 1, see ``docs/lwpr.md``): ``format`` = "agents.lwpr",
        ``format_version``, ``n_in``, ``n_out``, ``n_data``, ``mean_x``, ``var_x``, one entry per
        hyperparameter plus ``init_M``, and per output d ``sub{d}.num_rfs``, ``sub{d}.n_pruned``
        and ``sub{d}.<field>`` with a leading axis of num_rfs (field names as in the reference).
        The cached slopes are saved too, so a loaded model predicts bit-identically.
        """
        out: dict[str, Any] = {
            "format": np.array(_FORMAT_TAG),
            "format_version": np.array(FORMAT_VERSION),
            "n_in": np.array(self.n_in),
            "n_out": np.array(self.n_out),
            "n_data": self._n_data.copy(),
            "mean_x": self._stats[0].copy(),
            "var_x": self._stats[1].copy(),
            "init_M": self._hp["init_M"].copy(),
        }
        for name in self.HYPERPARAMETERS:
            out[f"hp.{name}"] = np.array(self._hp[name])
        for d in range(self.n_out):
            K = int(self._num_rfs[d])
            p = f"sub{d}."
            out[p + "num_rfs"] = np.array(K)
            out[p + "n_pruned"] = np.array(self._n_pruned[d])
            for arr, fields in self._rf_tables():
                for f, name in enumerate(fields):
                    out[p + name] = arr[d, :K, f].copy()
        with open(path, "wb") as fh:
            np.savez(fh, **out)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> LWPR:
        """Read a model written by :meth:`save`, checking every member first.

        Every member is checked (:class:`agents.artifacts.NpzReader`: declared sizes bounded,
        no pickles, real dtypes, exact shapes from ``n_in``/``n_out``/``num_rfs``, finite) and
        so are the invariants the compiled kernels rely on: ``1 ≤ nReg ≤ n_in``, flags 0/1,
        variances ≥ 0, every distance metric D symmetric positive definite. Nothing reaches a
        kernel unchecked.

        Raises:
            ArtifactError: (a ``ValueError``) naming the file, the member and what was expected.
        """
        from agents.artifacts import ArtifactError, NpzReader

        with NpzReader(path, "LWPR model") as f:
            where = f"LWPR model {os.fspath(path)!r}"
            if "format" not in f or f.scalar("format", "U") != _FORMAT_TAG:
                raise ArtifactError(f"{where} is not an {_FORMAT_TAG} file (member 'format')")
            version = f.scalar("format_version", "i")
            if version != FORMAT_VERSION:
                raise ArtifactError(
                    f"{where}: unsupported format_version {version}; this code reads "
                    f"{FORMAT_VERSION}"
                )
            n_in = f.scalar("n_in", "i", 1, _MAX_DIM)
            n_out = f.scalar("n_out", "i", 1, _MAX_DIM)
            hp: dict[str, Any] = {}
            shapes = {"init_alpha": (n_in, n_in), "norm_in": (n_in,), "norm_out": (n_out,)}
            for name in cls.HYPERPARAMETERS:
                if name == "init_D":
                    continue  # restored verbatim below, together with init_M
                key = f"hp.{name}"
                if name == "kernel":
                    hp[name] = f.scalar(key, "U")
                elif name in ("meta", "diag_only", "update_D"):
                    hp[name] = bool(f.scalar(key, "b", 0, 1))
                elif name in shapes:
                    hp[name] = f.array(key, "f", shapes[name])
                else:
                    hp[name] = f.scalar(key, "f")
            try:
                model = cls(n_in, n_out, **hp)
            except (TypeError, ValueError) as e:
                raise ArtifactError(f"{where}: a hyperparameter is out of range: {e}") from None
            init_M = f.array("init_M", "f", (n_in, n_in))
            init_D = f.array("hp.init_D", "f", (n_in, n_in))
            _check_metric(init_D[None], f"{where}, member 'hp.init_D'")
            model._hp["init_M"] = init_M.copy()  # exactly as saved
            model._hp["init_D"] = init_D.copy()
            model._hp_vec = None
            model._n_data[:] = f.array("n_data", "i", model._n_data.shape)
            mean_x = f.array("mean_x", "f", (n_in,))
            var_x = f.array("var_x", "f", (n_in,))
            if np.any(model._n_data < 0) or np.any(var_x < 0):
                raise ArtifactError(f"{where}: n_data and var_x must be >= 0")
            model._stats[0] = mean_x
            model._stats[1] = var_x
            K = [f.scalar(f"sub{d}.num_rfs", "i", 0, _MAX_RFS) for d in range(n_out)]
            cap = _MIN_CAPACITY
            while cap < max(K):
                cap *= 2
            model._allocate(cap)
            dims = {"mat": (n_in, n_in), "vec": (n_in,), "scal": (), "int": ()}
            for d in range(n_out):
                p = f"sub{d}."
                model._num_rfs[d] = K[d]
                model._n_pruned[d] = f.scalar(p + "n_pruned", "i", 0)
                for (arr, fields), dim in zip(model._rf_tables(), dims.values(), strict=True):
                    kind = "i" if arr.dtype.kind == "i" else "f"
                    for i, name in enumerate(fields):
                        arr[d, : K[d], i] = f.array(p + name, kind, (K[d], *dim))
                _check_rfs(model, d, K[d], f"{where}, output {d}")
        model._tables = None  # (also reset by _allocate; the arrays were written after it)
        return model

    def __repr__(self) -> str:
        return (
            f"LWPR(n_in={self.n_in}, n_out={self.n_out}, n_data={self.n_data}, "
            f"num_rfs={self._num_rfs.tolist()})"
        )
