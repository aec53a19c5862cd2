"""Box-constrained quadratic programme by projected Newton (Tassa, Mansard & Todorov, ICRA 2014).

``min ½xᵀHx + gᵀx`` subject to ``lower ≤ x ≤ upper``: the per-knot control problem of the
box-limited iLQR backward pass (paper §2.4; Tassa's ``boxQP.m``). The compiled kernel is
shared with :func:`agents.control.ilqr.backward_pass`; :func:`box_qp` is its checked wrapper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import _kernels as _k
from .types import Array

__all__ = ["BOXQP_MESSAGES", "BoxQPSettings", "BoxQPResult", "box_qp"]

BOXQP_MESSAGES: dict[int, str] = {
    -1: "Hessian is not positive definite",
    0: "no descent direction found",
    1: "maximum main iterations exceeded",
    2: "maximum line-search iterations exceeded",
    3: "no bounds, returning Newton point",
    4: "improvement smaller than tolerance",
    5: "gradient norm smaller than tolerance",
    6: "all dimensions are clamped",
}


@dataclass(frozen=True)
class BoxQPSettings:
    """Knobs of the projected-Newton solver; defaults are those of Tassa's ``boxQP.m``.

    Attributes:
        max_iter: Projected-Newton iterations.
        min_grad: Stop when the free gradient norm is below this.
        min_rel_improve: Stop when the relative improvement is below this.
        step_dec: Armijo backtracking factor, in (0, 1).
        min_step: Smallest Armijo step.
        armijo: Armijo sufficient-decrease constant.
    """

    max_iter: int = 100
    min_grad: float = 1e-8
    min_rel_improve: float = 1e-8
    step_dec: float = 0.6
    min_step: float = 1e-22
    armijo: float = 0.1

    def __post_init__(self) -> None:
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int):
            raise TypeError(f"max_iter must be an int, got {self.max_iter!r}")
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter!r}")
        if not (0 < self.step_dec < 1):
            raise ValueError(f"step_dec must be in (0, 1), got {self.step_dec!r}")
        for name in ("min_grad", "min_rel_improve", "min_step", "armijo"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")

    @property
    def kernel_args(self) -> tuple[int, float, float, float, float, float]:
        """The knobs in the order the compiled kernels take them."""
        return (
            self.max_iter,
            self.min_grad,
            self.min_rel_improve,
            self.step_dec,
            self.min_step,
            self.armijo,
        )


@dataclass(frozen=True)
class BoxQPResult:
    """Solution of ``min ½xᵀHx + gᵀx`` s.t. ``lower ≤ x ≤ upper``.

    Attributes:
        x: Minimiser ``[n]``.
        status: Code of :data:`BOXQP_MESSAGES` (``< 1`` is a failure).
        free: Free (not clamped) dimensions at the solution ``[n]`` (bool).
        n_iter: Projected-Newton iterations.
    """

    x: Array
    status: int
    free: Array
    n_iter: int

    @property
    def message(self) -> str:
        """Text of :attr:`status`."""
        return BOXQP_MESSAGES[self.status]


def box_qp(
    H: Array,
    g: Array,
    lower: Array,
    upper: Array,
    x0: Array | None = None,
    settings: BoxQPSettings | None = None,
) -> BoxQPResult:
    """Projected-Newton box-constrained QP (Tassa, Mansard & Todorov, ICRA 2014, ``boxQP.m``).

    Args:
        H: Hessian ``[n, n]`` (positive definite on the free set).
        g: Gradient ``[n]``.
        lower: Lower bounds ``[n]`` (``-inf`` allowed).
        upper: Upper bounds ``[n]`` (``+inf`` allowed).
        x0: Warm start ``[n]`` (clamped into the box; default the origin clamped).
        settings: Solver knobs (default :class:`BoxQPSettings`).

    Returns:
        A :class:`BoxQPResult`.
    """
    s = settings or BoxQPSettings()
    H = np.ascontiguousarray(H, dtype=float)
    g = np.ascontiguousarray(g, dtype=float).reshape(-1)
    n = g.shape[0]
    if H.shape != (n, n):
        raise ValueError(f"H must have shape ({n}, {n}), got {H.shape}")
    lower = np.ascontiguousarray(np.broadcast_to(np.asarray(lower, dtype=float), (n,)))
    upper = np.ascontiguousarray(np.broadcast_to(np.asarray(upper, dtype=float), (n,)))
    if np.any(lower > upper):
        raise ValueError(f"lower must be <= upper, got lower={lower}, upper={upper}")
    x0 = np.zeros(n) if x0 is None else np.ascontiguousarray(x0, dtype=float).reshape(n)
    x, res, free, _, _, _, it = _k.box_qp_kernel(H, g, lower, upper, x0, *s.kernel_args)
    return BoxQPResult(x=x, status=int(res), free=free.copy(), n_iter=int(it))
