"""Generic :class:`agents.control.types.Dynamics` implementations.

* :class:`LinearDynamics` — continuous-time ``f = A x + B u (+ c)``.
* :class:`FiniteDiffDynamics` — wraps any batched ``f(x, u)`` and supplies ``f_x``, ``f_u``
  by central differences, evaluating all perturbed states in one batched call.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .types import Array

__all__ = ["LinearDynamics", "FiniteDiffDynamics"]


class LinearDynamics:
    """Continuous-time linear dynamics ``dx/dt = A x + B u + c``.

    Args:
        A: ``[n_x, n_x]``.
        B: ``[n_x, n_u]``.
        c: Constant drift ``[n_x]`` (default 0).
    """

    def __init__(self, A: Array, B: Array, c: Array | None = None) -> None:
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
