"""Continuous dynamics of the two-link MACCEPA brachiator, its Jacobians and kinematics.

State (paper eq. 7, SPEC §1), in the frame of the bar currently held (x forward, y up,
angles from the downward vertical, counter-clockwise positive)::

    x = [q1, q2, dq1, dq2, qm1, qm2, dqm1, dqm2]   (rad, rad, rad/s, rad/s, rad, rad, rad/s, rad/s)
    u = [u1, u2]                                   (rad) motor position commands

``q1`` is the absolute angle of the link holding the bar, ``q2`` the relative elbow angle,
``qm1`` the MACCEPA equilibrium motor, ``qm2`` the pretension motor.

Every function takes a single state ``(8,)`` or a batch ``(N, 8)`` and returns the matching
shape. ``f``, ``f_x``, ``f_u`` and :func:`linearize` run in compiled kernels
(:mod:`brachiation_env._kernels`); the rest is vectorised numpy. No Gymnasium import here.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _kernels
from .params import BrachiatorParams, MaccepaParams, RobotParams

__all__ = [
    "N_X",
    "N_U",
    "STATE_NAMES",
    "f",
    "f_x",
    "f_u",
    "linearize",
    "mass_matrix",
    "coriolis_vector",
    "gravity_vector",
    "maccepa_torque",
    "maccepa_stiffness",
    "spring_tension",
    "spring_tension_derivatives",
    "elbow_position",
    "gripper_position",
    "gripper_velocity",
    "gripper_jacobian",
    "gripper_state",
    "gripper_state_jacobian",
    "energy",
]

N_X = 8
N_U = 2
STATE_NAMES = ("q1", "q2", "dq1", "dq2", "qm1", "qm2", "dqm1", "dqm2")

Array = NDArray[np.float64]


def _as_batch(a: ArrayLike, width: int, name: str) -> tuple[Array, bool]:
    """Return ``a`` as a C-contiguous float64 (N, width) array and whether it was 1-D."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == width:
        return np.ascontiguousarray(arr[None, :]), True
    if arr.ndim == 2 and arr.shape[1] == width:
        return np.ascontiguousarray(arr), False
    raise ValueError(f"{name} must have shape ({width},) or (N, {width}), got {arr.shape}")


def _xu(x: ArrayLike, u: ArrayLike) -> tuple[Array, Array, bool]:
    xb, single = _as_batch(x, N_X, "x")
    ub, single_u = _as_batch(u, N_U, "u")
    if ub.shape[0] != xb.shape[0]:
        if ub.shape[0] == 1:
            ub = np.ascontiguousarray(np.broadcast_to(ub, (xb.shape[0], N_U)))
        else:
            raise ValueError(f"x and u batch sizes differ: {xb.shape[0]} vs {ub.shape[0]}")
    return xb, ub, single and single_u


def f(x: ArrayLike, u: ArrayLike, params: BrachiatorParams) -> Array:
    """State derivative ``dx/dt = f(x, u)``, eq. (7) with (21)-(22).

    Args:
        x: State ``(8,)`` or ``(N, 8)``.
        u: Command ``(2,)`` or ``(N, 2)`` (not clipped here).
        params: Parameters of the subsystem the state is expressed in.

    Returns:
        ``(8,)`` or ``(N, 8)``.
    """
    xb, ub, single = _xu(x, u)
    out = np.empty_like(xb)
    _kernels.f_batch(xb, ub, params.packed, out)
    return out[0] if single else out


def linearize(x: ArrayLike, u: ArrayLike, params: BrachiatorParams) -> tuple[Array, Array, Array]:
    """``(f, f_x, f_u)`` in one pass: shapes ``(N, 8)``, ``(N, 8, 8)``, ``(N, 8, 2)``.

    Single states give ``(8,)``, ``(8, 8)``, ``(8, 2)``.
    """
    xb, ub, single = _xu(x, u)
    n = xb.shape[0]
    out = np.empty_like(xb)
    fx = np.zeros((n, N_X, N_X))
    fu = np.zeros((n, N_X, N_U))
    _kernels.linearize_batch(xb, ub, params.packed, out, fx, fu)
    if single:
        return out[0], fx[0], fu[0]
    return out, fx, fu


def f_x(x: ArrayLike, u: ArrayLike, params: BrachiatorParams) -> Array:
    """``∂f/∂x`` (SPEC §4), ``(8, 8)`` or ``(N, 8, 8)``."""
    return linearize(x, u, params)[1]


def f_u(x: ArrayLike, u: ArrayLike, params: BrachiatorParams) -> Array:
    """``∂f/∂u`` (non-zero only in the servo rows: α²), ``(8, 2)`` or ``(N, 8, 2)``."""
    return linearize(x, u, params)[2]


# --- rigid body terms (numpy, for tests and analysis) ---------------------------------------


def _q(q: ArrayLike) -> tuple[Array, bool]:
    return _as_batch(q, 2, "q")


def mass_matrix(q: ArrayLike, robot: RobotParams) -> Array:
    """Inertia matrix M(q) of eq. (21), ``(2, 2)`` or ``(N, 2, 2)`` (SPEC §2)."""
    qb, single = _q(q)
    a, b = robot.link1, robot.link2
    c2 = np.cos(qb[:, 1])
    m22 = b.inertia + b.mass * b.com**2
    m12 = m22 + b.mass * a.length * b.com * c2
    m11 = (
        a.inertia
        + b.inertia
        + a.mass * a.com**2
        + b.mass * (a.length**2 + b.com**2 + 2 * a.length * b.com * c2)
    )
    m = np.empty((qb.shape[0], 2, 2))
    m[:, 0, 0] = m11
    m[:, 0, 1] = m[:, 1, 0] = m12
    m[:, 1, 1] = m22
    return m[0] if single else m


def coriolis_vector(q: ArrayLike, dq: ArrayLike, robot: RobotParams) -> Array:
    """Coriolis/centrifugal vector ``c = C(q, dq) dq`` (SPEC §2)."""
    qb, single = _q(q)
    dqb, _ = _as_batch(dq, 2, "dq")
    h = robot.link2.mass * robot.link1.length * robot.link2.com * np.sin(qb[:, 1])
    c = np.stack([-h * (2 * dqb[:, 0] * dqb[:, 1] + dqb[:, 1] ** 2), h * dqb[:, 0] ** 2], axis=-1)
    return c[0] if single else c


def gravity_vector(q: ArrayLike, robot: RobotParams) -> Array:
    """Gravity vector g(q) (SPEC §2)."""
    qb, single = _q(q)
    a, b, g = robot.link1, robot.link2, robot.gravity
    s1, s12 = np.sin(qb[:, 0]), np.sin(qb[:, 0] + qb[:, 1])
    g2 = b.mass * g * b.com * s12
    g1 = a.mass * g * a.com * s1 + b.mass * g * a.length * s1 + g2
    out = np.stack([g1, g2], axis=-1)
    return out[0] if single else out


# --- MACCEPA (SPEC §3) ------------------------------------------------------------------------


def _maccepa_geometry(x: Array, m: MaccepaParams) -> tuple[Array, Array, Array, Array]:
    phi = x[:, 4] - x[:, 1]
    bc = m.lever_length * m.pin_displacement
    a = np.sqrt(m.lever_length**2 + m.pin_displacement**2 - 2 * bc * np.cos(phi))
    beta = m.drum_radius * x[:, 5] - (m.pin_displacement - m.lever_length)
    return phi, a, beta, np.full_like(phi, bc)


def maccepa_torque(x: ArrayLike, maccepa: MaccepaParams) -> Array:
    """Elbow torque ``tau = κ B C sin φ [1 + (r_d qm2 − (C − B)) / A]``, φ = qm1 − q2 (eq. 5)."""
    xb, single = _as_batch(x, N_X, "x")
    phi, a, beta, bc = _maccepa_geometry(xb, maccepa)
    tau = maccepa.spring_constant * bc * np.sin(phi) * (1 + beta / a)
    return tau[0] if single else tau


def maccepa_stiffness(x: ArrayLike, maccepa: MaccepaParams) -> Array:
    """Joint stiffness ``K = −∂tau/∂q2`` (SPEC §3)."""
    xb, single = _as_batch(x, N_X, "x")
    phi, a, beta, bc = _maccepa_geometry(xb, maccepa)
    kap = maccepa.spring_constant
    k = kap * bc * np.cos(phi) * (1 + beta / a) - kap * (bc * np.sin(phi)) ** 2 * beta / a**3
    return k[0] if single else k


def spring_tension(x: ArrayLike, maccepa: MaccepaParams) -> Array:
    """Spring tension ``F = κ (A − (C − B) + r_d qm2)`` [N] (SPEC §3)."""
    xb, single = _as_batch(x, N_X, "x")
    _, a, beta, _ = _maccepa_geometry(xb, maccepa)
    tension = maccepa.spring_constant * (a + beta)
    return tension[0] if single else tension


def spring_tension_derivatives(x: ArrayLike, maccepa: MaccepaParams) -> tuple[Array, Array, Array]:
    """Tension F, gradient ``∂F/∂x`` ``(N, 8)`` and Hessian ``∂²F/∂x²`` ``(N, 8, 8)``.

    F depends on x only through φ = qm1 − q2 and qm2 (SPEC §3):
    ``∂F/∂q2 = −κ B C sin φ / A``, ``∂F/∂qm1 = +κ B C sin φ / A``, ``∂F/∂qm2 = κ r_d``,
    ``∂²F/∂φ² = κ [B C cos φ / A − (B C sin φ)² / A³]``.
    """
    xb, single = _as_batch(x, N_X, "x")
    phi, a, beta, bc = _maccepa_geometry(xb, maccepa)
    kap = maccepa.spring_constant
    tension = kap * (a + beta)
    dphi = kap * bc * np.sin(phi) / a
    d2phi = kap * (bc * np.cos(phi) / a - (bc * np.sin(phi)) ** 2 / a**3)
    n = xb.shape[0]
    grad = np.zeros((n, N_X))
    grad[:, 1] = -dphi
    grad[:, 4] = dphi
    grad[:, 5] = kap * maccepa.drum_radius
    hess = np.zeros((n, N_X, N_X))
    hess[:, 1, 1] = hess[:, 4, 4] = d2phi
    hess[:, 1, 4] = hess[:, 4, 1] = -d2phi
    if single:
        return tension[0], grad[0], hess[0]
    return tension, grad, hess


# --- kinematics (SPEC §1) ---------------------------------------------------------------------


def elbow_position(q: ArrayLike, robot: RobotParams) -> Array:
    """Elbow position ``(l1 sin q1, −l1 cos q1)`` in the held bar's frame."""
    qb, single = _q(q)
    l1 = robot.link1.length
    p = np.stack([l1 * np.sin(qb[:, 0]), -l1 * np.cos(qb[:, 0])], axis=-1)
    return p[0] if single else p


def gripper_position(q: ArrayLike, robot: RobotParams) -> Array:
    """Free gripper position r(q) in the held bar's frame, ``(2,)`` or ``(N, 2)``."""
    qb, single = _q(q)
    l1, l2 = robot.link1.length, robot.link2.length
    q12 = qb[:, 0] + qb[:, 1]
    r = np.stack(
        [l1 * np.sin(qb[:, 0]) + l2 * np.sin(q12), -l1 * np.cos(qb[:, 0]) - l2 * np.cos(q12)],
        axis=-1,
    )
    return r[0] if single else r


def gripper_jacobian(q: ArrayLike, robot: RobotParams) -> Array:
    """``J(q) = ∂r/∂q``, ``(2, 2)`` or ``(N, 2, 2)`` (SPEC §1)."""
    qb, single = _q(q)
    l1, l2 = robot.link1.length, robot.link2.length
    q12 = qb[:, 0] + qb[:, 1]
    jac = np.empty((qb.shape[0], 2, 2))
    jac[:, 0, 1] = l2 * np.cos(q12)
    jac[:, 0, 0] = l1 * np.cos(qb[:, 0]) + jac[:, 0, 1]
    jac[:, 1, 1] = l2 * np.sin(q12)
    jac[:, 1, 0] = l1 * np.sin(qb[:, 0]) + jac[:, 1, 1]
    return jac[0] if single else jac


def gripper_velocity(q: ArrayLike, dq: ArrayLike, robot: RobotParams) -> Array:
    """Free gripper velocity ``J(q) dq``."""
    qb, single = _q(q)
    dqb, _ = _as_batch(dq, 2, "dq")
    v = np.einsum("nij,nj->ni", gripper_jacobian(qb, robot), dqb)
    return v[0] if single else v


def gripper_state(x: ArrayLike, robot: RobotParams) -> Array:
    """``y = [r(q); J(q) dq]``: free gripper position and velocity, ``(4,)`` or ``(N, 4)``."""
    xb, single = _as_batch(x, N_X, "x")
    y = np.concatenate(
        [gripper_position(xb[:, :2], robot), gripper_velocity(xb[:, :2], xb[:, 2:4], robot)],
        axis=-1,
    )
    return y[0] if single else y


def gripper_state_jacobian(x: ArrayLike, robot: RobotParams) -> Array:
    """``∂y/∂x`` of :func:`gripper_state`, ``(4, 8)`` or ``(N, 4, 8)``."""
    xb, single = _as_batch(x, N_X, "x")
    l1, l2 = robot.link1.length, robot.link2.length
    q1, q12 = xb[:, 0], xb[:, 0] + xb[:, 1]
    dq1, w = xb[:, 2], xb[:, 2] + xb[:, 3]
    jac = gripper_jacobian(xb[:, :2], robot)
    out = np.zeros((xb.shape[0], 4, N_X))
    out[:, 0:2, 0:2] = jac
    out[:, 2:4, 2:4] = jac
    out[:, 2, 0] = -l1 * np.sin(q1) * dq1 - l2 * np.sin(q12) * w
    out[:, 2, 1] = -l2 * np.sin(q12) * w
    out[:, 3, 0] = l1 * np.cos(q1) * dq1 + l2 * np.cos(q12) * w
    out[:, 3, 1] = l2 * np.cos(q12) * w
    return out[0] if single else out


def energy(x: ArrayLike, params: BrachiatorParams) -> Array:
    """Mechanical energy: kinetic + gravity + MACCEPA spring ``F²/(2κ)`` [J].

    Conserved when the damping is zero and the motors are at rest (dqm = 0, u = qm).
    """
    xb, single = _as_batch(x, N_X, "x")
    r = params.robot
    a, b, g = r.link1, r.link2, r.gravity
    m = mass_matrix(xb[:, :2], r)
    dq = xb[:, 2:4]
    kinetic = 0.5 * np.einsum("ni,nij,nj->n", dq, m, dq)
    q1, q12 = xb[:, 0], xb[:, 0] + xb[:, 1]
    potential = -a.mass * g * a.com * np.cos(q1) - b.mass * g * (
        a.length * np.cos(q1) + b.com * np.cos(q12)
    )
    spring = spring_tension(xb, params.maccepa) ** 2 / (2 * params.maccepa.spring_constant)
    e = kinetic + potential + spring
    return e[0] if single else e
