"""The command history as state: delayed plants and models that may depend on past commands.

A plant whose command acts ``d`` steps after it is given is not a function of (x, u): its next
state depends on the commands still pending. Appending the last ``h ≥ d`` commands to the state
makes it one again (the standard augmentation of a delayed system)::

    x_a = (x, p_1, ..., p_h)          p_h = u_{k-1}, p_1 = u_{k-h}   (oldest first)
    x_{k+1} = F(x_k, a_k)             a_k = u_k (d = 0) or p_{h-d+1} = u_{k-d}
    p' = (p_2, ..., p_h, u_k)

:class:`CommandHistory` is that discrete model around any :class:`agents.control.types.Dynamics`
with a discrete step; :func:`with_command_history` lifts a hybrid problem onto it (the costs
see only the original state and the command; the initial history is the commands given before
the first phase; at a switch each kept command is mapped into the next phase's coordinates). With ``d = 0`` the history is carried but unused: a learned residual on top
(:class:`agents.learning.composite.StepResidualDynamics`) may take it as an input, so a delayed
plant's error becomes a function of its inputs. Knows no robot.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from .discretisation import discrete_jacobians, discrete_step
from .ocp import HybridProblem
from .types import Array, RunningCostDerivatives

__all__ = [
    "CommandHistory",
    "HistoryRunningCost",
    "HistoryPointCost",
    "HistoryTransition",
    "with_command_history",
]


class CommandHistory:
    """Discrete dynamics of ``x_a = (x, p_1..p_h)``: the last ``h`` commands appended (module doc).

    Args:
        inner: The dynamics of ``x`` (its ``step``/``discrete_jacobians`` hooks are used when
            present, else :mod:`agents.control.discretisation`).
        n_hist: ``h`` ≥ 1, commands kept.
        delay: ``d`` in ``[0, h]``: the command that drives ``inner`` was given ``d`` steps ago.
    """

    def __init__(self, inner: Any, n_hist: int = 1, delay: int = 0) -> None:
        if isinstance(n_hist, bool) or not isinstance(n_hist, int) or n_hist < 1:
            raise ValueError(f"n_hist must be an int >= 1, got {n_hist!r}")
        if isinstance(delay, bool) or not isinstance(delay, int) or not 0 <= delay <= n_hist:
            raise ValueError(f"delay must be an int in [0, n_hist={n_hist}], got {delay!r}")
        self.inner = inner
        self.n_hist, self.delay = n_hist, delay
        self.n_base, self.n_u = int(inner.n_x), int(inner.n_u)
        self.n_x = self.n_base + n_hist * self.n_u

    #: The inner model's solver hooks (agents.control.types) work on its own state: not passed on.
    _NOT_INHERITED = ("inner", "rollout_feedback")

    def __getattr__(self, name: str) -> Any:
        """Other attributes (e.g. a robot model's ``params``) are the inner model's."""
        if name in self._NOT_INHERITED or name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.inner, name)

    def _split(self, x: Array, u: Array) -> tuple[Array, Array, Array, bool]:
        xa, ua = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
        single = xa.ndim == 1
        xa, ua = np.atleast_2d(xa), np.atleast_2d(ua)
        if ua.shape[0] == 1 and xa.shape[0] > 1:
            ua = np.broadcast_to(ua, (xa.shape[0], self.n_u))
        if xa.shape[1] != self.n_x or ua.shape[1] != self.n_u:
            raise ValueError(
                f"x must be (N, {self.n_x}) and u (N, {self.n_u}), got {xa.shape}, {ua.shape}"
            )
        return np.ascontiguousarray(xa[:, : self.n_base]), xa, np.ascontiguousarray(ua), single

    def applied(self, x_aug: Array, u: Array) -> Array:
        """The command that drives ``inner``: ``u`` (d = 0) or ``u_{k-d}`` from the history."""
        if self.delay == 0:
            return u
        i = self.n_base + (self.n_hist - self.delay) * self.n_u
        return np.ascontiguousarray(x_aug[:, i : i + self.n_u])

    def _shift(self, x_aug: Array, u: Array) -> Array:
        hist = x_aug[:, self.n_base :]
        return np.concatenate([hist[:, self.n_u :], u], axis=1)

    def step(self, x: Array, u: Array, dt: float, integrator: str = "rk4") -> Array:
        """``x_a' = (F(x, a), p_2..p_h, u)`` for a batch (the solver's hook)."""
        xb, xa, ub, single = self._split(x, u)
        a = self.applied(xa, ub)
        stepper = getattr(self.inner, "step", None)
        if stepper is not None:
            nxt = np.asarray(stepper(xb, np.ascontiguousarray(a), dt, integrator), dtype=float)
        else:
            nxt = discrete_step(self.inner, xb, a, dt, integrator)
        out = np.concatenate([nxt, self._shift(xa, ub)], axis=1)
        return out[0] if single else out

    def discrete_jacobians(
        self, x: Array, u: Array, dt: float, integrator: str = "rk4"
    ) -> tuple[Array, Array, Array]:
        """``(∂x_a'/∂Δt, A_a, B_a)``: the inner Jacobians placed on the applied command's block."""
        xb, xa, ub, _ = self._split(x, u)
        a = np.ascontiguousarray(self.applied(xa, ub))
        d_dt, A, B = discrete_jacobians(self.inner, xb, a, dt, integrator)
        n, nb, m, h = xb.shape[0], self.n_base, self.n_u, self.n_hist
        Aa = np.zeros((n, self.n_x, self.n_x))
        Ba = np.zeros((n, self.n_x, m))
        Aa[:, :nb, :nb] = A
        if self.delay == 0:
            Ba[:, :nb, :] = B
        else:
            i = nb + (h - self.delay) * m
            Aa[:, :nb, i : i + m] = B
        for j in range(h - 1):  # p_j' = p_{j+1}
            Aa[:, nb + j * m : nb + (j + 1) * m, nb + (j + 1) * m : nb + (j + 2) * m] = np.eye(m)
        Ba[:, nb + (h - 1) * m :, :] = np.eye(m)
        dd = np.zeros((n, self.n_x))
        dd[:, :nb] = d_dt
        return dd, Aa, Ba

    def f(self, x: Array, u: Array) -> Array:
        """``(f(x, a), 0)``: the history has no continuous rate (the solver uses :meth:`step`)."""
        xb, xa, ub, single = self._split(x, u)
        out = np.zeros((xb.shape[0], self.n_x))
        out[:, : self.n_base] = self.inner.f(xb, self.applied(xa, ub))
        return out[0] if single else out

    def linearize(self, x: Array, u: Array) -> tuple[Array, Array, Array]:
        """Continuous-time ``(f, f_x, f_u)`` of :meth:`f` (the solver uses the discrete hook)."""
        xb, xa, ub, single = self._split(x, u)
        f, fx, fu = (
            np.asarray(a, dtype=float) for a in self.inner.linearize(xb, self.applied(xa, ub))
        )
        n, nb, m = xb.shape[0], self.n_base, self.n_u
        F = np.zeros((n, self.n_x))
        Fx = np.zeros((n, self.n_x, self.n_x))
        Fu = np.zeros((n, self.n_x, m))
        F[:, :nb], Fx[:, :nb, :nb] = f, fx
        if self.delay == 0:
            Fu[:, :nb] = fu
        else:
            i = nb + (self.n_hist - self.delay) * m
            Fx[:, :nb, i : i + m] = fu
        if single:
            return F[0], Fx[0], Fu[0]
        return F, Fx, Fu

    def f_x(self, x: Array, u: Array) -> Array:
        """``∂f/∂x`` of :meth:`f`."""
        return self.linearize(x, u)[1]

    def f_u(self, x: Array, u: Array) -> Array:
        """``∂f/∂u`` of :meth:`f`."""
        return self.linearize(x, u)[2]


def _pad(a: Any, n: int, axes: int = 1) -> Array:
    """``a`` zero-padded to size ``n`` along its last ``axes`` axes (a derivative in x → x_a)."""
    a = np.asarray(a, dtype=float)
    out = np.zeros((*a.shape[: a.ndim - axes], *(n,) * axes))
    index: tuple[Any, ...] = (Ellipsis,) + tuple(slice(0, k) for k in a.shape[a.ndim - axes :])
    out[index] = a
    return out


class _OnBaseState:
    """A cost or map of ``x`` used on ``x_a = (x, history)``: delegates the rest to ``base``."""

    def __init__(self, base: Any, n_base: int, n_x: int) -> None:
        self.base, self.n_base, self.n_x = base, int(n_base), int(n_x)

    def __getattr__(self, name: str) -> Any:
        """Other attributes (e.g. a target) are the base's."""
        if name == "base" or name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.base, name)

    def _x(self, x: Array) -> Array:
        """The base state, the first ``n_base`` entries."""
        return np.ascontiguousarray(np.asarray(x, dtype=float)[..., : self.n_base])


class HistoryRunningCost(_OnBaseState):
    """A running cost of ``(x, u)`` evaluated on ``x_a = (x, history)`` (zero derivatives in it)."""

    def h(self, x: Array, u: Array) -> Array:
        """``h(x, u)``."""
        return self.base.h(self._x(x), u)

    def h_terms(self, x: Array, u: Array) -> dict[str, Array]:
        """The base cost's named terms."""
        return self.base.h_terms(self._x(x), u)

    def h_derivatives(self, x: Array, u: Array) -> RunningCostDerivatives:
        """The base derivatives, zero-padded over the history."""
        d = self.base.h_derivatives(self._x(x), u)
        n = self.n_x
        return RunningCostDerivatives(
            _pad(d.h_x, n), d.h_u, _pad(d.h_xx, n, 2), _pad(d.h_ux, n), d.h_uu
        )


class HistoryPointCost(_OnBaseState):
    """A point cost of ``x`` evaluated on ``x_a = (x, history)`` (zero derivatives in it)."""

    def phi(self, x: Array) -> Any:
        """``φ(x)``."""
        return self.base.phi(self._x(x))

    def phi_terms(self, x: Array) -> Any:
        """The base cost's named terms."""
        return self.base.phi_terms(self._x(x))

    def phi_x(self, x: Array) -> Array:
        """Gradient, zero over the history."""
        return _pad(self.base.phi_x(self._x(x)), self.n_x)

    def phi_xx(self, x: Array) -> Array:
        """Hessian, zero over the history."""
        return _pad(self.base.phi_xx(self._x(x)), self.n_x, 2)

    def phi_derivatives(self, x: Array) -> tuple[Array, Array]:
        """``(φ_x, φ_xx)``, from the base's one-evaluation hook when it has one."""
        hook = getattr(self.base, "phi_derivatives", None)
        if hook is None:
            return self.phi_x(x), self.phi_xx(x)
        g, H = hook(self._x(x))
        return _pad(g, self.n_x), _pad(H, self.n_x, 2)


class HistoryTransition(_OnBaseState):
    """A switch's ``Δ`` on ``x_a``: ``(Δ(x), p M^T)``, each kept command mapped by ``M``."""

    def __init__(self, base: Any, n_base: int, n_hist: int, command_map: Array) -> None:
        self.M = np.asarray(command_map, dtype=float)
        self.n_hist = int(n_hist)
        super().__init__(base, n_base, int(n_base) + self.n_hist * self.M.shape[0])

    def Delta(self, x: Array) -> Array:  # noqa: N802 (paper's symbol)
        """``(Δ(x), p_1 M^T, ..., p_h M^T)``."""
        xa = np.asarray(x, dtype=float)
        m = self.M.shape[0]
        hist = xa[..., self.n_base :].reshape(*xa.shape[:-1], self.n_hist, m) @ self.M.T
        head = np.asarray(self.base.Delta(self._x(xa)))
        return np.concatenate([head, hist.reshape(*xa.shape[:-1], -1)], axis=-1)

    def Gamma(self, x: Array) -> Array:  # noqa: N802 (paper's symbol)
        """``blockdiag(Γ, I_h ⊗ M)``."""
        out = _pad(self.base.Gamma(self._x(x)), self.n_x, 2)
        out[..., self.n_base :, self.n_base :] = np.kron(np.eye(self.n_hist), self.M)
        return out


def with_command_history(
    problem: HybridProblem,
    history: Sequence[float] | Array,
    delay: int = 0,
    dynamics: Sequence[Any] | None = None,
    command_map: Array | None = None,
) -> HybridProblem:
    """``problem`` lifted onto ``x_a = (x, p_1..p_h)`` (every phase, cost and switch).

    Args:
        problem: Any hybrid problem.
        history: The commands given before the first phase, ``(h, n_u)`` or ``(n_u,)``
            (h = 1), oldest first: the initial ``p``.
        delay: The delay ``d`` the lifted dynamics model (0: the history is only carried).
        dynamics: Per phase, dynamics on ``x_a`` to use instead of
            ``CommandHistory(phase dynamics)`` (e.g. learned models built on it).
        command_map: ``M`` (n_u, n_u): how a kept command reads in the next phase's
            coordinates at a switch (default the identity).
    """
    hist = np.atleast_2d(np.asarray(history, dtype=float))
    n_u = int(problem.n_u)
    if hist.shape[1] != n_u or not np.all(np.isfinite(hist)):
        raise ValueError(f"history must be finite commands (h, {n_u}), got shape {hist.shape}")
    if dynamics is not None and len(dynamics) != problem.n_phases:
        raise ValueError(f"need {problem.n_phases} phase dynamics, got {len(dynamics)}")
    M = np.eye(n_u) if command_map is None else np.asarray(command_map, dtype=float)
    if M.shape != (n_u, n_u):
        raise ValueError(f"command_map must be ({n_u}, {n_u}), got {M.shape}")
    nb = int(problem.phases[0].dynamics.n_x)
    n = nb + hist.size
    phases = []
    for j, ph in enumerate(problem.phases):
        dyn = CommandHistory(ph.dynamics, hist.shape[0], delay) if dynamics is None else dynamics[j]
        if int(dyn.n_x) != n:
            raise ValueError(f"phase {j}: dynamics.n_x must be {n}, got {dyn.n_x}")
        rc = HistoryRunningCost(ph.running_cost, nb, n)
        phases.append(dataclasses.replace(ph, dynamics=dyn, running_cost=rc))
    switches = tuple(
        dataclasses.replace(
            sw,
            transition=HistoryTransition(sw.transition, nb, hist.shape[0], M),
            via_cost=None if sw.via_cost is None else HistoryPointCost(sw.via_cost, nb, n),
        )
        for sw in problem.switches
    )
    terminal = problem.terminal_cost
    terminal = None if terminal is None else HistoryPointCost(terminal, nb, n)
    x0 = np.concatenate([np.asarray(problem.x0, dtype=float), hist.ravel()])
    return dataclasses.replace(
        problem, phases=tuple(phases), switches=switches, terminal_cost=terminal, x0=x0
    )
