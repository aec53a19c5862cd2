"""The servos' loads as inputs of the learned residual: the feature model ``(f̃; ℓ)``.

A load-dependent servo (the paper's footnote 7; docs/plant.md) slows down with its load, the
elbow torque ``ℓ_1 = τ`` and the pretension drum's ``ℓ_2 = r_d F`` (SPEC §3). Its error in
``q̈_m`` is a nonlinear function of ℓ times the servo's position error and velocity. Given
(q2, qm1, qm2), from which the loads follow, LWPR must resolve that function in three inputs;
given the loads themselves, in one per servo. :class:`ServoLoads` is the feature model of
:class:`agents.learning.composite.ResidualDynamics` that appends the two loads of the
*nominal* MACCEPA to f̃ (known functions of x, as f̃ is): ``f_ext = (f̃(x, u); τ(x); r_d F(x))``
with its Jacobian; :func:`eval_state_loads` and :func:`eval_state_hist_loads` are the same for
the fused compiled kernels (``CompiledStep.f_fn``). Measured in docs/plant.md ("The servo
model's inputs").
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.brachiation._kernels import eval_state_hist_loads, eval_state_loads, loads_batch

__all__ = ["N_LOADS", "ServoLoads", "eval_state_loads", "eval_state_hist_loads", "servo_loads"]

#: Entries the feature model appends to f̃: (τ, r_d F).
N_LOADS = 2


def servo_loads(x: Any, packed: Any) -> np.ndarray:
    """The nominal servo loads ``(τ, r_d F)`` [N m] of states ``x`` ``(N, ≥ 8)``, ``(N, 2)``."""
    xb = np.ascontiguousarray(np.atleast_2d(x), dtype=float)
    out = np.empty((xb.shape[0], N_LOADS))
    loads_batch(xb, np.asarray(packed, float), out, np.zeros((xb.shape[0], N_LOADS, 0)), False)
    return out


class ServoLoads:
    """The feature model ``(f̃; τ; r_d F)`` of a nominal brachiator model (module doc).

    Args:
        nominal: The composite's nominal model (a ``BrachiatorDynamics``, or one wrapped in
            ``agents.control.history.CommandHistory``: the loads read x[:8]).
        packed: The packed parameters of its subsystem (``BrachiatorParams.packed``).
    """

    def __init__(self, nominal: Any, packed: Any) -> None:
        self.nominal = nominal
        self.packed = np.ascontiguousarray(packed, dtype=float)
        self.n_x, self.n_u = int(nominal.n_x), int(nominal.n_u)
        self.n_f = self.n_x + N_LOADS

    def f(self, x: Any, u: Any) -> np.ndarray:
        """``(f̃(x, u); τ(x); r_d F(x))``, ``(N, n_f)``."""
        f = np.atleast_2d(np.asarray(self.nominal.f(x, u), dtype=float))
        return np.concatenate([f, servo_loads(x, self.packed)], axis=1)

    def linearize(self, x: Any, u: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(f_ext, ∂f_ext/∂x (N, n_f, n_x), ∂f_ext/∂u (N, n_f, n_u))``."""
        f, fx, fu = (
            np.atleast_2d(np.asarray(a, dtype=float)) for a in self.nominal.linearize(x, u)
        )
        if fx.ndim == 2:  # a single state
            fx, fu = fx[None], fu[None]
        xb = np.ascontiguousarray(np.atleast_2d(x), dtype=float)
        n = xb.shape[0]
        loads, dloads = np.empty((n, N_LOADS)), np.zeros((n, N_LOADS, self.n_x))
        loads_batch(xb, self.packed, loads, dloads, True)
        return (
            np.concatenate([f, loads], axis=1),
            np.concatenate([fx, dloads], axis=1),
            np.concatenate([fu, np.zeros((n, N_LOADS, self.n_u))], axis=1),
        )
