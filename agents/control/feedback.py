"""The optimal feedback law of a multi-phase plan (Algorithm 1, output).

``u(x, t) = clip(u_opt(t) + L_opt(t) (x − x_opt(t)), u_min, u_max)``, per phase, on each phase's
own knot grid Δt_j. :class:`FeedbackPlan` is the one Python API of the law; it evaluates the
compiled kernel :func:`agents.control._kernels.feedback_law`, which the solver's rollouts use too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import _kernels as _k
from .types import Array

__all__ = ["FeedbackPlan"]


@dataclass(frozen=True)
class FeedbackPlan:
    """A multi-phase, time-varying feedback law (per-phase knots, steps and gains).

    Plans come from the hybrid iLQR with per-phase steps Δt_j (after temporal optimisation
    they differ from a plant's control interval), so :meth:`command` resamples: at time ``τ``
    since the start of phase ``j`` it uses knot ``k = ⌊τ/Δt_j⌋`` for ``u_opt`` and ``L_opt`` and
    interpolates ``x_opt`` linearly between knots ``k`` and ``k + 1``.

    Attributes:
        x: Nominal states per phase, ``(N_j + 1, n_x)``.
        u: Nominal commands per phase, ``(N_j, n_u)``.
        L: Feedback gains per phase, ``(N_j, n_u, n_x)``.
        dt: Step Δt_j of each phase [s].
        u_min: Lower command bounds ``(n_u,)``.
        u_max: Upper command bounds ``(n_u,)``.
    """

    x: Sequence[Array]
    u: Sequence[Array]
    L: Sequence[Array]
    dt: Array
    u_min: Array
    u_max: Array

    def __post_init__(self) -> None:
        n = len(self.u)
        if not (len(self.x) == len(self.L) == n == len(self.dt)) or n == 0:
            raise ValueError(
                "x, u, L and dt need one entry per phase; got "
                f"{len(self.x)}, {n}, {len(self.L)}, {len(self.dt)}"
            )
        c = np.ascontiguousarray
        xs = [c(a, dtype=np.float64) for a in self.x]
        us = [c(a, dtype=np.float64) for a in self.u]
        ls = [c(a, dtype=np.float64) for a in self.L]
        n_x, n_u = xs[0].shape[-1], us[0].shape[-1]
        for j in range(n):
            nj = us[j].shape[0]
            if us[j].ndim != 2 or nj == 0 or us[j].shape[1] != n_u:
                raise ValueError(f"phase {j}: u must have shape (N, {n_u}), got {us[j].shape}")
            if xs[j].shape != (nj + 1, n_x) or ls[j].shape != (nj, n_u, n_x):
                raise ValueError(
                    f"phase {j}: need x of shape ({nj + 1}, {n_x}) and L of shape "
                    f"({nj}, {n_u}, {n_x}); got {xs[j].shape} and {ls[j].shape}"
                )
        dt = np.asarray(self.dt, dtype=np.float64).reshape(n)
        if not np.all(np.isfinite(dt) & (dt > 0)):
            raise ValueError(f"dt must be finite and positive, got {dt}")
        lo = c(np.broadcast_to(np.asarray(self.u_min, dtype=np.float64), (n_u,)))
        hi = c(np.broadcast_to(np.asarray(self.u_max, dtype=np.float64), (n_u,)))
        if np.any(lo > hi):
            raise ValueError(f"u_min must be <= u_max, got {lo} and {hi}")
        for name, v in (("x", xs), ("u", us), ("L", ls), ("dt", dt), ("u_min", lo), ("u_max", hi)):
            object.__setattr__(self, name, v)

    @classmethod
    def from_result(cls, result: Any, u_min: Array | None = None, u_max: Array | None = None):
        """From a solver result with fields ``x``, ``u``, ``L``, ``dt`` (e.g. ``ILQRResult``).

        The box defaults to the result's problem (``result.problem.u_min/u_max``).
        """
        problem: Any = getattr(result, "problem", None)
        lo = problem.u_min if u_min is None else u_min
        hi = problem.u_max if u_max is None else u_max
        return cls(x=result.x, u=result.u, L=result.L, dt=result.dt, u_min=lo, u_max=hi)

    @property
    def n_phases(self) -> int:
        """Number of phases."""
        return len(self.u)

    @property
    def n_x(self) -> int:
        """State dimension."""
        return int(self.x[0].shape[1])

    @property
    def n_u(self) -> int:
        """Command dimension."""
        return int(self.u[0].shape[1])

    @property
    def durations(self) -> Array:
        """Phase durations N_j Δt_j [s]."""
        return np.array([u.shape[0] * dt for u, dt in zip(self.u, self.dt, strict=True)])

    def command(self, phase: int, tau: float, x: Array, feedback: bool = True) -> Array:
        """The feedback law at time ``tau`` [s] since the start of ``phase`` and state ``x``.

        Args:
            phase: Phase index, ``0 ≤ phase < n_phases``.
            tau: Time since the start of the phase [s]; beyond the phase the last knot holds.
            x: Measured state ``(n_x,)``.
            feedback: Apply ``L (x − x̄)``; ``False`` gives the clipped nominal command.

        Returns:
            The command ``(n_u,)``, inside ``[u_min, u_max]``.
        """
        if not 0 <= phase < self.n_phases:
            raise ValueError(f"phase must be in [0, {self.n_phases - 1}], got {phase}")
        if not math.isfinite(tau):
            raise ValueError(f"tau must be finite, got {tau!r}")
        dt = float(self.dt[phase])
        u_bar, x_bar, gains = self.u[phase], self.x[phase], self.L[phase]
        s = max(0.0, tau / dt)
        k = min(int(math.floor(s + 1e-9)), u_bar.shape[0] - 1)
        if not feedback:
            return np.clip(u_bar[k], self.u_min, self.u_max)
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.shape != (self.n_x,):
            raise ValueError(f"x must have shape ({self.n_x},), got {x.shape}")
        frac = min(1.0, max(0.0, s - k))
        xk = x_bar[k] + frac * (x_bar[k + 1] - x_bar[k])
        out = np.empty(self.n_u)
        _k.feedback_law(u_bar[k], gains[k], x, xk, self.u_min, self.u_max, out)
        return out
