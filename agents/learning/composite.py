"""The composite model of the paper's eq. (8): nominal dynamics plus a learned residual.

iLQG-LD plans on ``f_c(x, u) = f̃(x, u) + f̄(x, u)``, where ``f̃`` is an analytic (nominal)
model and ``f̄`` a learned correction of some state rows (LWPR in the paper). The residual's
Jacobian is split into its ``∂/∂x`` and ``∂/∂u`` blocks (eqs. 14–15) and added to the nominal
``f_x``, ``f_u``, so the iLQR solver sees one more :class:`agents.control.types.Dynamics`.
"""

from __future__ import annotations

import numpy as np

from agents.control.types import Array

__all__ = ["ResidualDynamics"]


class ResidualDynamics:
    """Composite model ``f_c = f̃ + f̄`` of the paper's eq. (8): a nominal model plus a
    learned residual on some state rows (iLQG-LD).

    The residual model maps ``z = (x; u)`` to the correction of ``rows`` of ``dx/dt`` (for
    the brachiator's mass error: the two joint accelerations, paper Sect. 4). Any object
    with ``predict(Z, cutoff) -> Y (N, r)`` and ``predict_J(Z, cutoff) -> (Y, J (N, r,
    n_x + n_u))`` works, e.g.
    :class:`agents.learning.lwpr.LWPR`; its Jacobian is split into the ``∂/∂x`` and ``∂/∂u`` blocks
    (eqs. 14-15) and added to the nominal ``f_x``, ``f_u``.

    Args:
        nominal: The analytic model ``f̃`` (a :class:`agents.control.types.Dynamics`).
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
