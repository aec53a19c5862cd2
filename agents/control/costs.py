"""Generic named quadratic costs implementing the :mod:`agents.control.types` cost Protocols.

Conventions (no factor ½, as in SPEC §7):

* running density ``h(x, u) = (x − x_ref)ᵀ Q (x − x_ref) + (u − u_ref)ᵀ R (u − u_ref)``;
  the solver multiplies it by the phase step Δt_j (eq. 16);
* point cost ``φ(x) = (x − x_ref)ᵀ Q (x − x_ref)`` (terminal φ or via-point ψ_j, eq. 9).

Sums of named, weighted terms (``SumRunningCost``, ``SumPointCost``) report each term through
``h_terms`` / ``phi_terms``, so results can show the cost term by term.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .types import Array, PointCost, RunningCost, RunningCostDerivatives

__all__ = [
    "QuadraticRunningCost",
    "QuadraticPointCost",
    "SumRunningCost",
    "SumPointCost",
]


def _sym(M: Array, n: int, what: str) -> Array:
    M = np.array(M, dtype=float)
    if M.ndim == 1:
        M = np.diag(M)
    if M.shape != (n, n):
        raise ValueError(
            f"{what} must have shape ({n}, {n}) (or ({n},) for a diagonal), got {M.shape}"
        )
    return 0.5 * (M + M.T)


def _ref(r: Array | None, n: int, what: str) -> Array:
    if r is None:
        return np.zeros(n)
    r = np.array(r, dtype=float).reshape(-1)
    if r.shape != (n,):
        raise ValueError(f"{what} must have shape ({n},), got {r.shape}")
    return r


def _weighted_terms(terms: Mapping, sub_terms) -> dict:
    """Flatten the named terms of weighted sub-costs, each value times its weight.

    A single-term sub-cost keeps its own name, a multi-term one is reported as
    ``"name.term"``.
    """
    out: dict = {}
    for name, (c, w) in terms.items():
        sub = sub_terms(c)
        if len(sub) == 1:
            out[name] = w * next(iter(sub.values()))
        else:
            for k, v in sub.items():
                out[f"{name}.{k}"] = w * v
    return out


class QuadraticRunningCost:
    """``h = (x − x_ref)ᵀQ(x − x_ref) + (u − u_ref)ᵀR(u − u_ref)``, reported as two terms.

    Args:
        Q: State weight ``[n_x, n_x]`` (or its diagonal ``[n_x]``), symmetrised.
        R: Control weight ``[n_u, n_u]`` (or its diagonal ``[n_u]``), symmetrised.
        x_ref: State reference ``[n_x]`` (default 0).
        u_ref: Control reference ``[n_u]`` (default 0).
        name: Prefix of the term names ``f"{name}_x"`` and ``f"{name}_u"``.
    """

    def __init__(
        self,
        Q: Array,
        R: Array,
        x_ref: Array | None = None,
        u_ref: Array | None = None,
        name: str = "quadratic",
    ) -> None:
        Q = np.asarray(Q, dtype=float)
        R = np.asarray(R, dtype=float)
        self.n_x = Q.shape[0]
        self.n_u = R.shape[0]
        self.Q = _sym(Q, self.n_x, "Q")
        self.R = _sym(R, self.n_u, "R")
        self.x_ref = _ref(x_ref, self.n_x, "x_ref")
        self.u_ref = _ref(u_ref, self.n_u, "u_ref")
        self.name = name

    def h_terms(self, x: Array, u: Array) -> dict[str, Array]:
        """The two terms, each ``(N,)``."""
        dx = np.asarray(x, dtype=float) - self.x_ref
        du = np.asarray(u, dtype=float) - self.u_ref
        return {
            f"{self.name}_x": np.einsum("ni,ij,nj->n", dx, self.Q, dx),
            f"{self.name}_u": np.einsum("ni,ij,nj->n", du, self.R, du),
        }

    def h(self, x: Array, u: Array) -> Array:
        """Cost density, ``(N,)``."""
        t = self.h_terms(x, u)
        return t[f"{self.name}_x"] + t[f"{self.name}_u"]

    def h_derivatives(self, x: Array, u: Array) -> RunningCostDerivatives:
        """Exact derivatives (the cost is quadratic)."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        n = x.shape[0]
        return RunningCostDerivatives(
            h_x=2.0 * (x - self.x_ref) @ self.Q,
            h_u=2.0 * (u - self.u_ref) @ self.R,
            h_xx=np.broadcast_to(2.0 * self.Q, (n, self.n_x, self.n_x)).copy(),
            h_ux=np.zeros((n, self.n_u, self.n_x)),
            h_uu=np.broadcast_to(2.0 * self.R, (n, self.n_u, self.n_u)).copy(),
        )


class QuadraticPointCost:
    """``φ = (x − x_ref)ᵀ Q (x − x_ref)`` for a single state or a batch.

    Args:
        Q: Weight ``[n_x, n_x]`` (or its diagonal ``[n_x]``), symmetrised.
        x_ref: Target ``[n_x]`` (default 0).
        name: Term name reported by ``phi_terms``.
    """

    def __init__(self, Q: Array, x_ref: Array | None = None, name: str = "quadratic") -> None:
        Q = np.asarray(Q, dtype=float)
        self.n_x = Q.shape[0]
        self.Q = _sym(Q, self.n_x, "Q")
        self.x_ref = _ref(x_ref, self.n_x, "x_ref")
        self.name = name

    def phi(self, x: Array) -> float | Array:
        """Cost, ``float`` or ``(N,)``."""
        dx = np.asarray(x, dtype=float) - self.x_ref
        v = np.einsum("...i,ij,...j->...", dx, self.Q, dx)
        return float(v) if v.ndim == 0 else v

    def phi_x(self, x: Array) -> Array:
        """Gradient, ``(n_x,)`` or ``(N, n_x)``."""
        return 2.0 * (np.asarray(x, dtype=float) - self.x_ref) @ self.Q

    def phi_xx(self, x: Array) -> Array:
        """Hessian ``2Q``, ``(n_x, n_x)`` or ``(N, n_x, n_x)``."""
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:
            return 2.0 * self.Q
        return np.broadcast_to(2.0 * self.Q, (x.shape[0], self.n_x, self.n_x)).copy()

    def phi_terms(self, x: Array) -> dict[str, float | Array]:
        """``{name: φ}``."""
        return {self.name: self.phi(x)}


def _check_terms(terms: Mapping[str, tuple[object, float]], methods: tuple[str, ...]) -> dict:
    if not isinstance(terms, Mapping) or len(terms) == 0:
        raise ValueError(f"terms must be a non-empty mapping name -> (cost, weight), got {terms!r}")
    out = {}
    for name, entry in terms.items():
        try:
            cost, weight = entry
        except (TypeError, ValueError):
            raise ValueError(
                f"term {name!r} must be a (cost, weight) pair, got {entry!r}"
            ) from None
        for m in methods:
            if not callable(getattr(cost, m, None)):
                raise ValueError(f"term {name!r}: cost must provide a callable {m}()")
        w = float(weight)
        if not np.isfinite(w):
            raise ValueError(f"term {name!r}: weight must be finite, got {weight!r}")
        out[str(name)] = (cost, w)
    return out


class SumRunningCost:
    """Weighted sum of named running costs, ``h = Σ_i w_i h_i``.

    Args:
        terms: ``{name: (running_cost, weight)}``. ``h_terms`` reports ``w_i h_i`` under
            ``name`` (a sub-cost with several terms reports ``f"{name}.{sub}"``).
    """

    def __init__(self, terms: Mapping[str, tuple[RunningCost, float]]) -> None:
        self.terms = _check_terms(terms, ("h", "h_derivatives", "h_terms"))

    def h(self, x: Array, u: Array) -> Array:
        """Cost density, ``(N,)``."""
        return sum(w * c.h(x, u) for c, w in self.terms.values())

    def h_terms(self, x: Array, u: Array) -> dict[str, Array]:
        """Named weighted terms, each ``(N,)``."""
        return _weighted_terms(self.terms, lambda c: c.h_terms(x, u))

    def h_derivatives(self, x: Array, u: Array) -> RunningCostDerivatives:
        """Weighted sum of the terms' derivatives."""
        acc = None
        for c, w in self.terms.values():
            d = c.h_derivatives(x, u)
            acc = (
                [w * a for a in d]
                if acc is None
                else [s + w * a for s, a in zip(acc, d, strict=True)]
            )
        return RunningCostDerivatives(*acc)  # type: ignore[misc]


class SumPointCost:
    """Weighted sum of named point costs, ``φ = Σ_i w_i φ_i``.

    Args:
        terms: ``{name: (point_cost, weight)}``.
    """

    def __init__(self, terms: Mapping[str, tuple[PointCost, float]]) -> None:
        self.terms = _check_terms(terms, ("phi", "phi_x", "phi_xx", "phi_terms"))

    def phi(self, x: Array) -> float | Array:
        """Cost, ``float`` or ``(N,)``."""
        return sum(w * c.phi(x) for c, w in self.terms.values())

    def phi_x(self, x: Array) -> Array:
        """Gradient."""
        return sum(w * c.phi_x(x) for c, w in self.terms.values())

    def phi_xx(self, x: Array) -> Array:
        """Hessian."""
        return sum(w * c.phi_xx(x) for c, w in self.terms.values())

    def phi_terms(self, x: Array) -> dict[str, float | Array]:
        """Named weighted terms."""
        return _weighted_terms(self.terms, lambda c: c.phi_terms(x))
