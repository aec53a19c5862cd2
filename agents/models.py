"""Generic :class:`agents.types.Dynamics` implementations.

* :class:`LinearDynamics` — continuous-time ``f = A x + B u (+ c)``.
* :class:`ResidualDynamics` — nominal model plus a learned residual (eq. 8), e.g. LWPR.
* :class:`FiniteDiffDynamics` — wraps any batched ``f(x, u)`` and supplies ``f_x``, ``f_u``
  by central differences, evaluating all perturbed states in one batched call.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .types import Array

__all__ = ["LinearDynamics", "FiniteDiffDynamics", "ResidualDynamics"]


class LinearDynamics:
    """Continuous-time linear dynamics ``dx/dt = A x + B u + c``.

    Args:
        A: ``[n_x, n_x]``.
        B: ``[n_x, n_u]``.
        c: Constant drift ``[n_x]`` (default 0).
    """

    def __init__(self, A: Array, B: Array, c: Array | None = None) -> None:  # noqa: N803
        A = np.array(A, dtype=float)
        B = np.array(B, dtype=float)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square, got shape {A.shape}")
        if B.ndim != 2 or B.shape[0] != A.shape[0]:
            raise ValueError(f"B must have shape ({A.shape[0]}, n_u), got {B.shape}")
        self.A, self.B = A, B
        self.n_x, self.n_u = A.shape[0], B.shape[1]
        self.c = np.zeros(self.n_x) if c is None else np.array(c, dtype=float).reshape(self.n_x)

    def f(self, x: Array, u: Array) -> Array:
        """``(N, n_x)``."""
        return x @ self.A.T + u @ self.B.T + self.c

    def f_x(self, x: Array, u: Array) -> Array:
        """``(N, n_x, n_x)``."""
        return np.broadcast_to(self.A, (x.shape[0],) + self.A.shape).copy()

    def f_u(self, x: Array, u: Array) -> Array:
        """``(N, n_x, n_u)``."""
        return np.broadcast_to(self.B, (x.shape[0],) + self.B.shape).copy()

    def linearize(self, x: Array, u: Array) -> tuple[Array, Array, Array]:
        """``(f, f_x, f_u)``."""
        return self.f(x, u), self.f_x(x, u), self.f_u(x, u)


class FiniteDiffDynamics:
    """Dynamics from a batched ``f(x, u) -> (N, n_x)`` with central-difference Jacobians.

    One call of ``linearize`` evaluates ``f`` once on a batch of ``N (1 + 2 n_x + 2 n_u)``
    points (nominal and all perturbations). Truncation error is ``O(eps²)``.

    Args:
        f: Batched continuous-time dynamics.
        n_x: State dimension.
        n_u: Control dimension.
        eps: Perturbation size (absolute).
    """

    def __init__(
        self, f: Callable[[Array, Array], Array], n_x: int, n_u: int, eps: float = 1e-6
    ) -> None:
        if not callable(f):
            raise ValueError(f"f must be callable, got {f!r}")
        if int(n_x) < 1 or int(n_u) < 1:
            raise ValueError(f"n_x and n_u must be positive, got n_x={n_x!r}, n_u={n_u!r}")
        if not (np.isfinite(eps) and eps > 0):
            raise ValueError(f"eps must be positive and finite, got {eps!r}")
        self._f = f
        self.n_x, self.n_u, self.eps = int(n_x), int(n_u), float(eps)

    def f(self, x: Array, u: Array) -> Array:
        """``(N, n_x)``."""
        return np.asarray(self._f(x, u), dtype=float)

    def linearize(self, x: Array, u: Array) -> tuple[Array, Array, Array]:
        """``(f, f_x, f_u)`` from one batched call."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        u = np.atleast_2d(np.asarray(u, dtype=float))
        n, nx, nu, e = x.shape[0], self.n_x, self.n_u, self.eps
        m = 1 + 2 * nx + 2 * nu
        X = np.repeat(x[:, None, :], m, axis=1)
        U = np.repeat(u[:, None, :], m, axis=1)
        ix = np.arange(nx)
        iu = np.arange(nu)
        X[:, 1 + ix, ix] += e
        X[:, 1 + nx + ix, ix] -= e
        U[:, 1 + 2 * nx + iu, iu] += e
        U[:, 1 + 2 * nx + nu + iu, iu] -= e
        F = self.f(X.reshape(n * m, nx), U.reshape(n * m, nu)).reshape(n, m, nx)
        f0 = F[:, 0]
        fx = (F[:, 1 : 1 + nx] - F[:, 1 + nx : 1 + 2 * nx]).transpose(0, 2, 1) / (2 * e)
        fu = (F[:, 1 + 2 * nx : 1 + 2 * nx + nu] - F[:, 1 + 2 * nx + nu :]).transpose(0, 2, 1) / (
            2 * e
        )
        return f0.copy(), fx, fu

    def f_x(self, x: Array, u: Array) -> Array:
        """``(N, n_x, n_x)``."""
        return self.linearize(x, u)[1]

    def f_u(self, x: Array, u: Array) -> Array:
        """``(N, n_x, n_u)``."""
        return self.linearize(x, u)[2]


class ResidualDynamics:
    """Composite model ``f_c = f̃ + f̄`` of the paper's eq. (8): a nominal model plus a
    learned residual on some state rows (iLQG-LD).

    The residual model maps ``z = (x; u)`` to the correction of ``rows`` of ``dx/dt`` (for
    the brachiator's mass error: the two joint accelerations, paper Sect. 4). Any object
    with ``predict(Z, cutoff) -> Y (N, r)`` and ``predict_J(Z, cutoff) -> (Y, J (N, r,
    n_x + n_u))`` works, e.g.
    :class:`agents.lwpr.LWPR`; its Jacobian is split into the ``∂/∂x`` and ``∂/∂u`` blocks
    (eqs. 14-15) and added to the nominal ``f_x``, ``f_u``.

    Args:
        nominal: The analytic model ``f̃`` (a :class:`agents.types.Dynamics`).
        residual: The learned model ``f̄``.
        rows: State rows the residual corrects (default ``(2, 3)``: ``ddq``).
        cutoff: Activation cutoff passed to the residual's ``predict_J``.
    """

    def __init__(self, nominal, residual, rows=(2, 3), cutoff: float = 0.001) -> None:
        self.nominal = nominal
        self.residual = residual
        self.rows = tuple(int(r) for r in rows)
        self.cutoff = float(cutoff)
        self.n_x, self.n_u = int(nominal.n_x), int(nominal.n_u)
        if not self.rows or not all(0 <= r < self.n_x for r in self.rows):
            raise ValueError(f"rows must index the state (0..{self.n_x - 1}), got {rows!r}")
        for attr in ("n_in", "n_out"):
            if hasattr(residual, attr):
                want = self.n_x + self.n_u if attr == "n_in" else len(self.rows)
                if int(getattr(residual, attr)) != want:
                    raise ValueError(
                        f"residual.{attr} must be {want}, got {getattr(residual, attr)}"
                    )

    def _z(self, x: Array, u: Array) -> tuple[Array, bool]:
        x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
        single = x.ndim == 1
        xb, ub = np.atleast_2d(x), np.atleast_2d(u)
        if ub.shape[0] == 1 and xb.shape[0] > 1:
            ub = np.broadcast_to(ub, (xb.shape[0], ub.shape[1]))
        return np.concatenate([xb, ub], axis=1), single

    def f(self, x: Array, u: Array) -> Array:
        """``f̃ + f̄``."""
        z, single = self._z(x, u)
        out = np.array(self.nominal.f(z[:, : self.n_x], z[:, self.n_x :]), dtype=float)
        out[:, self.rows] += self.residual.predict(z, self.cutoff)
        return out[0] if single else out

    def linearize(self, x: Array, u: Array) -> tuple[Array, Array, Array]:
        """``(f, f_x, f_u)`` of the composite model."""
        z, single = self._z(x, u)
        f, fx, fu = (
            np.array(a, dtype=float)
            for a in self.nominal.linearize(z[:, : self.n_x], z[:, self.n_x :])
        )
        y, jac = self.residual.predict_J(z, self.cutoff)
        f[:, self.rows] += y
        fx[:, self.rows, :] += jac[:, :, : self.n_x]
        fu[:, self.rows, :] += jac[:, :, self.n_x :]
        if single:
            return f[0], fx[0], fu[0]
        return f, fx, fu

    def f_x(self, x: Array, u: Array) -> Array:
        """``∂f/∂x``."""
        return self.linearize(x, u)[1]

    def f_u(self, x: Array, u: Array) -> Array:
        """``∂f/∂u``."""
        return self.linearize(x, u)[2]
