"""The composite model of the paper's eq. (8): nominal dynamics plus a learned residual.

iLQG-LD plans on ``f_c(x, u) = f̃(x, u) + f̄(x, u)``, where ``f̃`` is an analytic (nominal)
model and ``f̄`` a learned correction of some state rows (LWPR in the paper). The residual's
Jacobian is split into its ``∂/∂x`` and ``∂/∂u`` blocks (eqs. 14–15) and added to the nominal
``f_x``, ``f_u``, so the iLQR solver sees one more :class:`agents.control.types.Dynamics`.

Two forms:

* :class:`ResidualDynamics` adds f̄ inside the continuous-time f (eq. 8 literally), so an RK4
  planner evaluates it at all four stages; no finite set of observed transitions gives its
  exact training target.
* :class:`StepResidualDynamics` (what iLQG-LD uses) adds the learned residual to the planner's
  *discrete step*: ``x_{k+1} = F̃(x_k, u_k) + Δt P f̄(z_k)``, trained on the target
  ``y_k = (x_{k+1} − F̃(x_k, u_k))[rows] / Δt`` computed from an observed plant transition.
  With the exact residual this step *is* the plant's step (tested), whatever integrator the
  plant and the planner use; f̄ is an acceleration (rate) like eq. 8's, evaluated once per
  knot. It gives the solver the ``step``, ``rollout_feedback`` and ``discrete_jacobians`` hooks
  of :class:`agents.control.types.Dynamics`.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import numpy as np

from agents.control import _kernels as _ck
from agents.control.discretisation import check_integrator, discrete_jacobians, discrete_step
from agents.control.types import Array

__all__ = ["ResidualDynamics", "StepResidualDynamics", "CompiledStep", "nmse"]


def nmse(y: Array, y_hat: Array) -> float:
    """Normalised mean squared error ``(1/(n σ_y²)) Σ (y − ŷ)²`` (paper §4.1), mean over outputs.

    Args:
        y: Targets ``(n, r)``.
        y_hat: Predictions ``(n, r)``.

    Returns:
        The nMSE averaged over the r outputs (an output with zero target variance uses the
        mean square of its targets as σ²). An output whose targets are all zero carries no
        signal: it is left out of the average unless every output is such (then σ² = 1), so
        a residual with rows a plant does not disturb (e.g. the servo rows under a mass
        error) does not dilute the nMSE of the rows it does.
    """
    y = np.atleast_2d(np.asarray(y, dtype=float))
    y_hat = np.atleast_2d(np.asarray(y_hat, dtype=float))
    if y.shape != y_hat.shape or y.shape[0] == 0:
        raise ValueError(
            f"y and y_hat must have the same non-empty shape, got {y.shape}, {y_hat.shape}"
        )
    var = np.var(y, axis=0)
    ms = np.mean(y * y, axis=0)
    signal = ms > 0
    var = np.where(var > 0, var, np.where(signal, ms, 1.0))
    per_output = np.mean((y - y_hat) ** 2, axis=0) / var
    return float(np.mean(per_output[signal] if signal.any() else per_output))


class ResidualDynamics:
    """Composite model ``f_c = f̃ + f̄`` of eq. (8): nominal model + learned residual in f.

    The residual model maps ``z = (x; u; f̃(x, u)[features])[inputs]`` to the correction of
    ``rows`` of ``dx/dt`` (for the brachiator's mass error: the two joint accelerations, paper
    Sect. 4). ``features`` (default none) appends rows of the nominal model's own ``f̃`` to the
    paper's inputs (x; u): still a function of (x, u) (f̃ is known), but one in which an
    error of the model's mass parameters is simple. For a mechanical system
    ``M_t⁻¹ b_t − M̃⁻¹ b̃ = (M_t⁻¹ M̃ − I) ã + M_t⁻¹ (b_t − b̃)``: *linear* in the nominal
    acceleration ã with coefficients of q alone, plus the change of the Coriolis and gravity
    terms, a function of (q, q̇) — actuator, servo states and commands enter only through ã.
    With inputs (q, q̇, ã) LWPR's local linear models are exact along ã, and its fields need
    only resolve q and q̇. Any object
    with ``predict(Z, cutoff) -> Y (N, r)`` and ``predict_J(Z, cutoff) -> (Y, J (N, r,
    n_in))`` works, e.g.
    :class:`agents.learning.lwpr.LWPR`; its Jacobian is split into the ``∂/∂x`` and ``∂/∂u`` blocks
    (eqs. 14-15) and added to the nominal ``f_x``, ``f_u``.

    Args:
        nominal: The analytic model ``f̃`` (a :class:`agents.control.types.Dynamics`).
        residual: The learned model ``f̄``.
        rows: State rows the residual corrects (default ``(2, 3)``: ``ddq``).
        cutoff: Activation cutoff passed to the residual's ``predict_J``.
        inputs: Indices into ``z = (x; u; f̃[features])`` the residual takes (default all
            ``n_x + n_u`` of (x; u)).
        features: Rows of the nominal ``f̃(x, u)`` appended to z (default none: the paper's
            z = (x; u)); their Jacobians enter by the chain rule through ``f̃_x``, ``f̃_u``.
        feature_model: Where the features come from, if not ``f̃`` itself: a model of the
            same state whose ``f(x, u)`` ``(N, n_f)`` is f̃ followed by ``n_f − n_x`` further
            known functions of (x, u) (e.g. the brachiator's servo loads), with ``n_f`` and
            ``linearize(x, u)`` -> ``(f, f_x (N, n_f, n_x), f_u (N, n_f, n_u))``; ``features``
            then index its ``n_f`` rows, and its first ``n_x`` rows stand for f̃ (evaluated
            once for both). Default: the nominal model (``n_f = n_x``).
    """

    def __init__(
        self,
        nominal: Any,
        residual: Any,
        rows: Sequence[int] = (2, 3),
        cutoff: float = 0.001,
        inputs: Sequence[int] | None = None,
        features: Sequence[int] = (),
        feature_model: Any = None,
    ) -> None:
        self.nominal = nominal
        self.residual = residual
        self.n_x, self.n_u = int(nominal.n_x), int(nominal.n_u)
        self.rows = tuple(int(r) for r in rows)
        if not self.rows or not all(0 <= r < self.n_x for r in self.rows):
            raise ValueError(f"rows must index the state (0..{self.n_x - 1}), got {rows!r}")
        self.feature_model = nominal if feature_model is None else feature_model
        self.n_f = int(getattr(self.feature_model, "n_f", self.n_x))
        if self.n_f < self.n_x:
            raise ValueError(f"feature_model.n_f must be >= n_x = {self.n_x}, got {self.n_f}")
        self.features = tuple(int(r) for r in features)
        if not all(0 <= r < self.n_f for r in self.features):
            raise ValueError(
                f"features must be rows of the feature model's f (0..{self.n_f - 1}), "
                f"got {features!r}"
            )
        n_xu = self.n_x + self.n_u
        n_z = n_xu + len(self.features)
        self.inputs = tuple(range(n_xu)) if inputs is None else tuple(int(i) for i in inputs)
        if not self.inputs or not all(0 <= i < n_z for i in self.inputs):
            raise ValueError(
                f"inputs must index z = (x; u; f̃[features]) (0..{n_z - 1}), got {inputs!r}"
            )
        self.cutoff = float(cutoff)
        for attr, want in (("n_in", len(self.inputs)), ("n_out", len(self.rows))):
            if hasattr(residual, attr) and int(getattr(residual, attr)) != want:
                raise ValueError(f"residual.{attr} must be {want}, got {getattr(residual, attr)}")
        self._inputs = np.array(self.inputs, dtype=np.int64)
        self._rows = np.array(self.rows, dtype=np.int64)
        self._features = np.array(self.features, dtype=np.int64)
        # the features the inputs actually use (f̃ is evaluated only then)
        self._uses_f = any(i >= n_xu for i in self.inputs)
        # every feature a row of f̃ itself (then the nominal's own f serves, and a step's
        # first stage holds them: CompiledStep.f_in_scratch)
        self._features_in_f = all(r < self.n_x for r in self.features)

    def _f_source(self) -> Any:
        """The model f̃ is evaluated from: the feature model if features are used, else f̃.

        The feature model's first n_x rows are f̃, so one evaluation gives both.
        """
        return self.feature_model if self._uses_f else self.nominal

    def _batch(self, x: Array, u: Array) -> tuple[Array, Array, bool]:
        x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
        single = x.ndim == 1
        xb, ub = np.atleast_2d(x), np.atleast_2d(u)
        if ub.shape[0] == 1 and xb.shape[0] > 1:
            ub = np.broadcast_to(ub, (xb.shape[0], ub.shape[1]))
        return np.ascontiguousarray(xb), np.ascontiguousarray(ub), single

    def _zb(self, xb: Array, ub: Array, f: Array | None = None) -> Array:
        """:meth:`z` of arrays already through :meth:`_batch`.

        ``f``: the feature model's f(xb, ub) if known.
        """
        parts = [xb, ub]
        if self._uses_f:
            f = np.asarray(self.feature_model.f(xb, ub) if f is None else f, dtype=float)
            parts.append(f[:, self._features])
        return np.ascontiguousarray(np.concatenate(parts, axis=1)[:, self._inputs])

    def z(self, x: Array, u: Array) -> Array:
        """Residual inputs ``(x; u; f̃[features])[inputs]`` for a batch, ``(N, n_in)``."""
        xb, ub, _ = self._batch(x, u)
        return self._zb(xb, ub)

    def _jz(self, J: Array, fx: Array | None = None, fu: Array | None = None) -> Array:
        """The residual's Jacobian ``(N, r, n_in)`` as ``∂/∂(x; u)``, ``(N, r, n_x + n_u)``.

        Scattered into the columns of (x; u), plus the feature columns by the chain rule through
        the feature model's ``fx``, ``fu`` ``(N, n_f, ·)`` (needed when features are used).
        """
        n_xu = self.n_x + self.n_u
        jz = np.zeros((J.shape[0], len(self.rows), n_xu + len(self.features)))
        jz[:, :, self._inputs] = J
        if not self._uses_f:
            return jz[:, :, :n_xu]
        assert fx is not None and fu is not None
        df = np.concatenate([fx, fu], axis=2)[:, self._features, :]  # (N, n_f, n_x + n_u)
        return jz[:, :, :n_xu] + np.einsum("nrf,nfj->nrj", jz[:, :, n_xu:], df)

    def f(self, x: Array, u: Array) -> Array:
        """``f̃ + f̄``."""
        xb, ub, single = self._batch(x, u)
        fe = np.array(self._f_source().f(xb, ub), dtype=float)
        out = fe if fe.shape[1] == self.n_x else fe[:, : self.n_x].copy()
        out[:, self._rows] += self.residual.predict(self._zb(xb, ub, fe), self.cutoff)
        return out[0] if single else out

    def linearize(self, x: Array, u: Array) -> tuple[Array, Array, Array]:
        """``(f, f_x, f_u)`` of the composite model."""
        xb, ub, single = self._batch(x, u)
        fe, fxe, fue = (np.array(a, dtype=float) for a in self._f_source().linearize(xb, ub))
        y, J = self.residual.predict_J(self._zb(xb, ub, fe), self.cutoff)
        jz = self._jz(J, fxe, fue)
        n = self.n_x  # the feature model's first n_x rows are f̃ and its Jacobian
        f, fx, fu = fe[:, :n], fxe[:, :n], fue[:, :n]
        f[:, self._rows] += y
        fx[:, self._rows, :] += jz[:, :, : self.n_x]
        fu[:, self._rows, :] += jz[:, :, self.n_x :]
        if single:
            return f[0], fx[0], fu[0]
        return f, fx, fu

    def f_x(self, x: Array, u: Array) -> Array:
        """``∂f/∂x``."""
        return self.linearize(x, u)[1]

    def f_u(self, x: Array, u: Array) -> Array:
        """``∂f/∂u``."""
        return self.linearize(x, u)[2]


#: The fused kernels' empty second model (no outputs; the tables are never read).
_NO_MODEL = (
    np.zeros(0), np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 0, 0)), np.zeros((0, 0, 0)),
    np.zeros((0, 0, 0)), np.zeros((0, 0, 0, 0)), np.zeros((0, 0), np.int64),
    np.zeros((0, 0), np.int64), np.zeros((0, 0, 0)), np.zeros(0, np.int64), np.zeros((0, 0, 0)),
    0, np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64),
)  # fmt: skip


@functools.cache
def _no_f_arg() -> Any:
    """The kernels' ``f_fn`` argument of a model without feature inputs (made once, lazily)."""
    from . import _composite_kernels as _ck2

    return _ck2.FunctionAddress(_ck2.no_f, _ck2.F_FN)


def _writable(a: Any) -> Array:
    """``a`` as a C-contiguous, writeable float64 array (the compiled kernels' argument type)."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    return a if a.flags.writeable else a.copy()


class CompiledStep:
    """A nominal model's compiled one-state step, for the fused rollout.

    Used by :class:`StepResidualDynamics`; see :mod:`agents.learning._composite_kernels` for
    the contract of ``fn``.

    Args:
        fn: numba-compiled ``fn(x, u, p, dt, substeps, rk4, out, scratch, dummy)``.
        params: Its packed parameter vector ``p``.
        substeps: Substeps per step (must equal the nominal model's own ``step``; default 1).
        f_fn: numba-compiled continuous ``f̃``: ``f_fn(x, u, p, fout, fx, fu, jac)`` writes
            f̃(x, u) into ``fout`` and, if ``jac``, its nonzero Jacobian entries into the
            zero-initialised ``fx`` (n, n), ``fu`` (n, m) (e.g.
            :func:`brachiation_env._kernels.eval_state`). Needed by the fused kernels only
            when the residual takes features of f̃ (``inputs`` beyond (x; u)). With a
            ``feature_model`` of ``n_f`` rows it computes that model's f: ``fout`` (n_f,),
            ``fx`` (n_f, n), ``fu`` (n_f, m).
        f_in_scratch: ``fn`` with one substep leaves f̃(x, u), as ``f_fn`` computes it, in
            ``scratch[0]`` (its first RK4 / Euler stage): the fused rollout then takes the
            features from there and saves one evaluation of f̃ per knot (~9 % of a rollout
            on the brachiator). With more substeps it is set False (the first stage of the
            last substep is not f̃(x, u)).
    """

    def __init__(
        self, fn: Any, params: Array, substeps: int = 1, f_fn: Any = None,
        f_in_scratch: bool = False,
    ) -> None:  # fmt: skip
        from . import _composite_kernels as _ck2

        self.fn = fn
        self.params = _writable(params)
        self.substeps = int(substeps)
        self.f_fn = f_fn
        self.f_in_scratch = bool(f_in_scratch) and self.substeps == 1
        # the kernels' arguments: the functions by address (_ck2.FunctionAddress, looked up once)
        self.fn_arg = _ck2.FunctionAddress(fn, _ck2.STEP_FN)
        self.f_fn_arg = None if f_fn is None else _ck2.FunctionAddress(f_fn, _ck2.F_FN)


class StepResidualDynamics(ResidualDynamics):
    """Composite model on the discrete step: ``x_{k+1} = F̃(x_k, u_k) + Δt P f̄(z_k)`` (iLQG-LD).

    ``F̃`` is the nominal model's step with the phase's integrator (its compiled ``step`` hook
    when it has one); ``f̄`` maps ``z = (x; u)[inputs]`` to one correction per entry of ``rows``
    (a rate: it is multiplied by Δt). For a second-order model the correction of a velocity
    row also moves its position row by ``Δt²/2 f̄`` (a constant acceleration over the step),
    set by ``coupled_rows``; the default pairs the joint accelerations (rows 2, 3) with the
    joint angles (rows 0, 1), which captures 95 % of the angle rows' residual of a step (the
    rest, ~5e-5 rad per 0.01-s step on the brachiator, stays unmodelled unless the angle rows
    are learned too: ``rows=(0, 1, 2, 3), coupled_rows=None``).

    The residual model needs ``predict(Z, cutoff)`` and ``predict_J(Z, cutoff)`` (e.g.
    :class:`agents.learning.lwpr.LWPR`); with ``compiled_step`` and an LWPR residual the
    solver's closed-loop rollout runs as one compiled call per phase. ``f``/``linearize`` are
    :class:`ResidualDynamics`' continuous-time ``f̃ + E f̄`` (the solver uses the discrete hooks).

    Args:
        nominal: The analytic model ``f̃`` (a :class:`agents.control.types.Dynamics`).
        residual: The learned model.
        rows: State rows the residual corrects (default ``(2, 3)``: ``ddq``, paper §4).
        coupled_rows: Per entry of ``rows``, the row that also gets ``Δt²/2 ×`` the correction
            (``-1``/``None`` for none); default ``(0, 1)``.
        inputs: Indices into ``z = (x; u; f̃[features])`` the residual takes (default all
            ``n_x + n_u`` of (x; u)).
        cutoff: Activation cutoff of the residual's predictions.
        compiled_step: The nominal's compiled step for the fused rollout (optional; with
            features, its ``f_fn`` too, else the rollout runs knot by knot).
        features: Rows of the nominal ``f̃(x, u)`` appended to z (see
            :class:`ResidualDynamics`).
        feature_model: The features' model if not f̃ (see :class:`ResidualDynamics`); the
            ``compiled_step``'s ``f_fn`` must then compute it.
    """

    def __init__(
        self,
        nominal: Any,
        residual: Any,
        rows: Sequence[int] = (2, 3),
        coupled_rows: Sequence[int] | None = (0, 1),
        inputs: Sequence[int] | None = None,
        cutoff: float = 0.001,
        compiled_step: CompiledStep | None = None,
        features: Sequence[int] = (),
        feature_model: Any = None,
    ) -> None:
        super().__init__(nominal, residual, rows, cutoff, inputs, features, feature_model)
        if coupled_rows is None:
            coupled = (-1,) * len(self.rows)
        else:
            coupled = tuple(-1 if c is None else int(c) for c in coupled_rows)
        if len(coupled) != len(self.rows) or not all(-1 <= c < self.n_x for c in coupled):
            raise ValueError(
                f"coupled_rows must give one state row (or -1) per entry of rows {self.rows}, "
                f"got {coupled_rows!r}"
            )
        self.coupled_rows = coupled
        self.compiled_step = compiled_step
        self._coupled = np.array(self.coupled_rows, dtype=np.int64)
        # P: (n_x, r) maps one residual output onto the state, as a function of Δt
        self._P1 = np.zeros((self.n_x, len(self.rows)))  # × Δt
        self._P2 = np.zeros((self.n_x, len(self.rows)))  # × Δt²/2
        for o, (r, c) in enumerate(zip(self.rows, self.coupled_rows, strict=True)):
            self._P1[r, o] = 1.0
            if c >= 0:
                self._P2[c, o] = 0.5

    def __getattr__(self, name: str) -> Any:
        """Other attributes (e.g. a robot model's ``params``) are the nominal model's."""
        if name in ("nominal", "residual") or name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.nominal, name)

    # ------------------------------------------------------------------ helpers
    def _fused_f(self) -> tuple[Any, Array] | None:
        """``(f_fn, p)`` for the fused kernels, or ``None`` if features need an f̃ they lack."""
        cs = self.compiled_step
        if not self._uses_f:
            return _no_f_arg(), np.zeros(0) if cs is None else cs.params
        if cs is None or cs.f_fn_arg is None:
            return None
        return cs.f_fn_arg, cs.params

    def _kernel_models(self) -> tuple[tuple[Any, ...], tuple[Any, ...]] | None:
        """The residual as the fused kernels' two models, or ``None`` if it is not LWPR.

        Each model: its ``kernel_state()``, its inputs into z = (x; u; f̃[features]), its
        state rows and their coupled rows. One LWPR fills the first slot, a
        :class:`agents.learning.stack.ResidualStack` of up to two LWPR models both (an
        unused slot has no outputs).
        """
        res = self.residual
        if hasattr(res, "kernel_states"):
            states = res.kernel_states()
            if states is None or len(states) > 2:
                return None
            models = [
                (*st, np.ascontiguousarray(self._inputs[ix]), self._rows[sl], self._coupled[sl])
                for st, ix, sl in zip(states, res.inputs, res.outputs, strict=True)
            ]
        else:
            state = getattr(res, "kernel_state", None)
            if state is None:
                return None
            models = [(*state(), self._inputs, self._rows, self._coupled)]
        while len(models) < 2:
            models.append(_NO_MODEL)
        return models[0], models[1]

    def _map(self, dt: float) -> Array:
        """``P(Δt) = Δt P1 + Δt² P2`` ``(n_x, r)``: state change per unit residual."""
        return dt * self._P1 + dt * dt * self._P2

    def nominal_step(self, x: Array, u: Array, dt: float, integrator: str) -> Array:
        """``F̃(x, u)`` for a batch, ``(N, n_x)``."""
        xb, ub, _ = self._batch(x, u)
        return self._nominal_step(xb, ub, dt, integrator)

    def _nominal_step(self, xb: Array, ub: Array, dt: float, integrator: str) -> Array:
        """:meth:`nominal_step` of arrays already through :meth:`_batch`."""
        stepper = getattr(self.nominal, "step", None)
        if stepper is not None:
            return np.asarray(stepper(xb, ub, dt, integrator), dtype=float)
        return discrete_step(self.nominal, xb, ub, dt, integrator)

    def targets(self, x: Array, u: Array, x_next: Array, dt: float, integrator: str) -> Array:
        """Training targets of observed transitions: ``(x_{k+1} − F̃(x_k, u_k))[rows] / Δt``.

        Args:
            x: States ``(N, n_x)``.
            u: Applied commands ``(N, n_u)``.
            x_next: Observed next states ``(N, n_x)``.
            dt: Step of the transitions [s] (the phase's Δt).
            integrator: The planner's integrator of the phase.

        Returns:
            ``(N, r)``. For coupled rows, only the velocity rows define the target.
        """
        xn = np.atleast_2d(np.asarray(x_next, dtype=float))
        return (xn - self.nominal_step(x, u, dt, integrator))[:, self._rows] / dt

    # ------------------------------------------------------------------ Dynamics
    def step(self, x: Array, u: Array, dt: float, integrator: str = "rk4") -> Array:
        """The composite step ``F̃(x, u) + P(Δt) f̄(z)`` for a batch (the solver's hook)."""
        check_integrator(integrator)
        xb, ub, single = self._batch(x, u)
        out = self._nominal_step(xb, ub, dt, integrator)
        z = self._zb(xb, ub)
        ok = np.isfinite(z).all(axis=1)
        if ok.all():
            pred = self.residual.predict(z, self.cutoff)
        else:  # a diverged rollout stays non-finite (the solver rejects it), it does not raise
            pred = np.full((z.shape[0], len(self.rows)), np.nan)
            if ok.any():
                pred[ok] = self.residual.predict(z[ok], self.cutoff)
        out = out + pred @ self._map(dt).T
        return out[0] if single else out

    def discrete_jacobians(
        self, x: Array, u: Array, dt: float, integrator: str = "rk4"
    ) -> tuple[Array, Array, Array]:
        """``(∂x_{k+1}/∂Δt, A, B)`` of :meth:`step` (the solver's hook; eqs. 12, 14-15).

        ``A = Ã + P(Δt) ∂f̄/∂x``, ``B = B̃ + P(Δt) ∂f̄/∂u`` with the LWPR Jacobian (eq. 14)
        split into its state and command columns; ``∂x_{k+1}/∂Δt`` adds ``(P1 + 2Δt P2) f̄``
        (the residual treated as a rate of Δt, for temporal optimisation).
        """
        xb, ub, _ = self._batch(x, u)
        d_dt, A, B = discrete_jacobians(self.nominal, xb, ub, dt, integrator)
        Pm = self._map(dt)
        models = self._kernel_models()
        fused = self._fused_f()
        if (
            models is not None and fused is not None
            and np.isfinite(xb).all() and np.isfinite(ub).all()
        ):  # fmt: skip
            # LWPR: one compiled call for its predict_J and the chain rule below (the same
            # numbers; non-finite inputs take the path below, whose predict_J rejects them)
            from . import _composite_kernels as _ck2

            out = (np.empty(d_dt.shape), np.empty(A.shape), np.empty(B.shape))
            args = (
                _writable(xb), _writable(ub), Pm, self._P1 + 2.0 * dt * self._P2,
                *fused, self._features, *models, self.cutoff,
                _writable(d_dt), _writable(A), _writable(B), *out,
            )  # fmt: skip
            _ck2.residual_jacobians(*args)
            return out
        fx = fu = None
        if self._uses_f:
            _, fx, fu = (np.asarray(a, float) for a in self.feature_model.linearize(xb, ub))
        y, J = self.residual.predict_J(self._zb(xb, ub), self.cutoff)
        jz = self._jz(J, fx, fu)
        A = A + np.einsum("ir,nrj->nij", Pm, jz[:, :, : self.n_x])
        B = B + np.einsum("ir,nrj->nij", Pm, jz[:, :, self.n_x :])
        d_dt = d_dt + y @ (self._P1 + 2.0 * dt * self._P2).T
        return d_dt, A, B

    def rollout_feedback(
        self,
        x0: Array,
        uff: Array,
        xbar: Array,
        gains: Array,
        u_min: Array,
        u_max: Array,
        dt: float,
        integrator: str,
    ) -> tuple[Array, Array]:
        """A whole phase of the solver's batched closed-loop rollout (the solver's hook).

        ``u_k = clip(uff_k + L_k (x_k − x̄_k))`` then :meth:`step`, for every batch member:
        one compiled call with ``compiled_step`` and an LWPR residual (fused nominal step and
        LWPR prediction), else a loop over the knots. Shapes as
        ``agents.brachiation.problem.BrachiatorDynamics.rollout_feedback``.
        """
        n, na = uff.shape[0], uff.shape[1]
        X = np.empty((n + 1, na, self.n_x))
        U = np.empty((n, na, self.n_u))
        x0, uff, xbar, gains, u_min, u_max = (
            _writable(a) for a in (x0, uff, xbar, gains, u_min, u_max)
        )
        models = self._kernel_models()
        cs = self.compiled_step
        fused = self._fused_f()
        if cs is not None and models is not None and fused is not None:
            from . import _composite_kernels as _ck2

            args = (
                cs.fn_arg, cs.params, cs.substeps, x0, uff, xbar, gains, u_min, u_max, float(dt),
                check_integrator(integrator) == "rk4", fused[0],
                cs.f_in_scratch and self._uses_f and self._features_in_f, self._features, 0.5,
                *models, self.cutoff, X, U,
            )  # fmt: skip
            _ck2.rollout_feedback(*args)
            return X, U
        X[0] = x0
        for k in range(n):
            _ck.feedback_row(X, k, uff, xbar, gains, u_min, u_max, U)
            X[k + 1] = self.step(X[k], U[k], dt, integrator)
        return X, U

    def f(self, x: Array, u: Array) -> Array:
        """Continuous-time approximation ``f̃ + E f̄`` (the solver uses :meth:`step`)."""
        return super().f(x, u)

    def linearize(self, x: Array, u: Array) -> tuple[Array, Array, Array]:
        """Continuous-time approximation of ``(f, f_x, f_u)`` (the solver uses the discrete hook)."""
        return super().linearize(x, u)
