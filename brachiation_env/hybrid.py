"""Hybrid structure of the brachiation task: phases, the grasp transition Δ and targets.

A movement is a list of phases with time-based switching (paper eqs. 1-2, SPEC §5):
phase 0 is the swing-up in subsystem 1 (hanging from link 1), then each brachiation
alternates the subsystem (sequence 1, 2, 1, ...). At each grasp the swinging link's
gripper takes the new bar, the other releases, and the state is re-labelled by the
transition map Δ (SPEC §5.2): the new link 1 is the old link 2 and the origin moves to the
new bar. Δ is linear, so its Jacobian Γ is a constant matrix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .dynamics import N_X, _as_batch, gripper_position
from .params import RobotParams

__all__ = [
    "GAMMA",
    "transition",
    "wrap_angle",
    "target_posture",
    "grasp_posture_state",
    "reseat",
    "PHASE_KINDS",
    "PhaseSpec",
    "task_phases",
    "bar_positions",
    "DEFAULT_BARS",
    "GRASP_TOLERANCE",
    "gripper_to_bar",
]

Array = NDArray[np.float64]

#: Bar intervals of the paper's task (paper §4): swing-up to 0.40 m, then 0.42 m and 0.46 m.
DEFAULT_BARS = (0.40, 0.42, 0.46)
#: ε_T, the grasp tolerance on the gripper-to-bar distance [m]: the paper's target threshold
#: (Sect. 4.1, 0.040 m), used as the grasp condition in footnote 6 (Sect. 4.2); SPEC §5.2, §6.
GRASP_TOLERANCE = 0.04

#: Γ = ∂Δ/∂x of the grasp transition (SPEC §5.2), state order of dynamics.STATE_NAMES.
GAMMA = np.array(
    [
        [1, 1, 0, 0, 0, 0, 0, 0],
        [0, -1, 0, 0, 0, 0, 0, 0],
        [0, 0, 1, 1, 0, 0, 0, 0],
        [0, 0, 0, -1, 0, 0, 0, 0],
        [0, 0, 0, 0, -1, 0, 0, 0],
        [0, 0, 0, 0, 0, 1, 0, 0],
        [0, 0, 0, 0, 0, 0, -1, 0],
        [0, 0, 0, 0, 0, 0, 0, 1],
    ],
    dtype=np.float64,
)
GAMMA.setflags(write=False)


def wrap_angle(a: ArrayLike) -> Array:
    """Wrap angles to (−π, π]."""
    a = np.asarray(a, dtype=np.float64)
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


def transition(x: ArrayLike, wrap: bool = False) -> Array:
    """Grasp transition Δ^{1,2} = Δ^{2,1} (eq. 2, SPEC §5.2).

    ``q1⁺ = q1 + q2 − π``, ``q2⁺ = −q2``, ``dq1⁺ = dq1 + dq2``, ``dq2⁺ = −dq2``,
    ``qm1⁺ = −qm1``, ``dqm1⁺ = −dqm1``, pretension motor unchanged. The physical
    configuration is continuous: the old pivot becomes the free gripper, the elbow stays.

    Args:
        x: Pre-grasp state ``(8,)`` or ``(N, 8)``, in the frame of the bar being released.
        wrap: Wrap ``q1⁺`` to (−π, π] (off by default so that Δ stays exactly linear).

    Returns:
        Post-grasp state in the frame of the new bar, same shape as ``x``.
    """
    xb, single = _as_batch(x, N_X, "x")
    out = xb @ GAMMA.T
    out[:, 0] -= np.pi
    if wrap:
        out[:, 0] = wrap_angle(out[:, 0])
    return out[0] if single else out


def target_posture(distance: float, robot: RobotParams, height: float = 0.0) -> Array:
    """Joint angles (q1, q2) that put the free gripper on a bar at (distance, height).

    Elbow-below solution of the two-link inverse kinematics (SPEC §6): for equal links and
    equal bar heights ``q1* = asin(d / 2l)``, ``q2* = π − 2 q1*``.

    Raises:
        ValueError: if the bar is out of reach.
    """
    l1, l2 = robot.link1.length, robot.link2.length
    d2 = distance**2 + height**2
    cos_q2 = (d2 - l1**2 - l2**2) / (2 * l1 * l2)
    if not (np.isfinite(cos_q2) and -1.0 <= cos_q2 <= 1.0):
        raise ValueError(
            f"bar at ({distance!r}, {height!r}) m is out of reach of links ({l1}, {l2}) m"
        )
    q2 = math.acos(cos_q2)
    # angle of the gripper direction from the downward vertical, minus the elbow offset
    q1 = math.atan2(distance, -height) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
    return np.array([q1, q2])


def grasp_posture_state(previous_interval: float, robot_before: RobotParams) -> Array:
    """Nominal start state of a brachiation phase (SPEC §6).

    The ideal grasp posture on the bar ``previous_interval`` ahead, at rest, motors at
    zero, mapped through Δ into the new bar's frame (i.e. the rear-bar mirror posture).

    Args:
        previous_interval: Interval [m] of the bar that was just grasped.
        robot_before: Robot parameters of the subsystem *before* the grasp.
    """
    x = np.zeros(N_X)
    x[:2] = target_posture(previous_interval, robot_before)
    return transition(x)


def reseat(x: ArrayLike, distance: float, robot: RobotParams) -> Array:
    """Footnote 6 of the paper: move the configuration exactly onto the target posture.

    Keeps velocities and motor states (SPEC §5.2, a guess for the velocities).
    """
    out = np.array(x, dtype=np.float64, copy=True)
    out[:2] = target_posture(distance, robot)
    return out


#: The kinds of task phase: the first is the swing-up, every later one a brachiation.
PHASE_KINDS = ("swing-up", "brachiation")


@dataclass(frozen=True)
class PhaseSpec:
    """One phase of the task (time-based switching with a given sequence)."""

    index: int  # j = 0..K
    subsystem: int  # 1: hanging from link 1, 2: from link 2
    interval: float  # [m] distance of the target bar ahead of the held bar
    kind: str  # one of PHASE_KINDS


def task_phases(bars: tuple[float, ...] = DEFAULT_BARS) -> tuple[PhaseSpec, ...]:
    """Phases of the multi-phase task (SPEC §5.1): swing-up, then brachiations, (1, 2, 1, ...)."""
    if len(bars) == 0:
        raise ValueError("bars must name at least one bar interval")
    return tuple(
        PhaseSpec(
            index=j,
            subsystem=1 if j % 2 == 0 else 2,
            interval=float(d),
            kind=PHASE_KINDS[0] if j == 0 else PHASE_KINDS[1],
        )
        for j, d in enumerate(bars)
    )


def bar_positions(bars: tuple[float, ...]) -> Array:
    """World x-positions of all bars (the start bar at 0), ``(len(bars) + 1,)``; equal heights."""
    return np.concatenate([[0.0], np.cumsum(np.asarray(bars, dtype=np.float64))])


def gripper_to_bar(x: ArrayLike, interval: float, robot: RobotParams) -> Array:
    """Distance [m] from the free gripper to the bar ``interval`` ahead, ``()`` or ``(N,)``."""
    xb, single = _as_batch(x, N_X, "x")
    r = gripper_position(xb[:, :2], robot)
    d = np.hypot(r[:, 0] - interval, r[:, 1])
    return d[0] if single else d
