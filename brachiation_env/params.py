"""Physical parameters of the two-link VSA brachiating robot (paper Sect. 3, Table 1).

All parameter sets are frozen dataclasses with SI units. The packed float vector that the
compiled kernels consume is built by :meth:`BrachiatorParams.packed`; its layout is the
``P_*`` index constants below (kept in one place so the kernels and the dataclasses cannot
drift apart).

Subsystems (SPEC §2.2): subsystem 1 hangs from link 1's gripper (the Table 1 link order);
subsystem 2 hangs from link 2's gripper and uses the *flipped* model, in which the per-link
parameters are swapped and the COM distances are re-measured from the new proximal joint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property
from numbers import Real

import numpy as np

__all__ = [
    "LinkParams",
    "RobotParams",
    "MaccepaParams",
    "ServoParams",
    "CommandBox",
    "BrachiatorParams",
    "TABLE1_NOMINAL_LINK1",
    "TABLE1_LINK2",
    "TABLE1_TRUE_LINK1",
    "TABLE1_MASS_CHANGE",
    "nominal_params",
    "true_params",
    "link1_with_mass_change",
    "min_mass_change",
    "DAMPING_MODES",
]

# Layout of the packed parameter vector used by the compiled kernels (brachiation_env._kernels).
P_M1, P_M2, P_I1, P_I2, P_L1, P_L2, P_LC1, P_LC2, P_D1, P_D2, P_G = range(11)
P_KAPPA, P_B, P_C, P_RD, P_A1, P_A2 = range(11, 17)
# Coulomb friction per joint and its smoothing velocity, servo load sensitivities, and the
# external joint torques (zero in every model; the env sets them while a pulse acts).
P_CF1, P_CF2, P_VC, P_LS1, P_LS2, P_TE1, P_TE2 = range(17, 24)
N_PACKED = 24


@dataclass(frozen=True)
class LinkParams:
    """Inertial and geometric parameters of one link (Table 1 column)."""

    mass: float  # [kg]
    inertia: float  # [kg m^2] about the link's COM
    length: float  # [m] gripper-to-elbow distance
    com: float  # [m] COM distance from the link's proximal joint
    damping: float  # [N m s/rad] viscous friction of the joint this link's row drives
    coulomb: float = 0.0  # [N m] Coulomb friction of that joint, τ_c = −c tanh(q̇ / v_c)

    def __post_init__(self) -> None:
        for name in ("mass", "inertia", "length"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(
                    f"LinkParams.{name} must be a finite positive number, got {value!r}"
                )
        if not (math.isfinite(self.com) and 0.0 <= self.com <= self.length):
            raise ValueError(
                f"LinkParams.com must lie in [0, length={self.length}] m, got {self.com!r}"
            )
        for name in ("damping", "coulomb"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"LinkParams.{name} must be finite and >= 0, got {value!r}")


#: Table 1, link 1 of the nominal (assumed) model.
TABLE1_NOMINAL_LINK1 = LinkParams(mass=1.390, inertia=0.0297, length=0.46, com=0.362, damping=0.03)
#: Table 1, link 2 (identical in the nominal model and the true plant).
TABLE1_LINK2 = LinkParams(mass=0.527, inertia=0.0104, length=0.46, com=0.233, damping=0.035)
#: Table 1, right column: link 1 of the true plant (150 g removed at the elbow end of link 1).
TABLE1_TRUE_LINK1 = LinkParams(mass=1.240, inertia=0.0278, length=0.46, com=0.350, damping=0.03)
#: The mass change (kg) that Table 1's right column describes.
TABLE1_MASS_CHANGE = -0.150

#: How the joint damping is assigned in the flipped model (SPEC §2.2).
#: ``"per_link"``: damping travels with the link (D' = diag(d2, d1)), the default;
#: ``"per_joint"``: joint 1 keeps d1 and the elbow keeps d2 (D' = diag(d1, d2)).
DAMPING_MODES = ("per_link", "per_joint")


@dataclass(frozen=True)
class RobotParams:
    """Rigid-body parameters of the two-link robot in one subsystem's link order."""

    link1: LinkParams = TABLE1_NOMINAL_LINK1  # the link whose gripper holds the bar
    link2: LinkParams = TABLE1_LINK2  # the swinging link
    gravity: float = 9.80665  # [m/s^2] (SPEC §2)
    coulomb_velocity: float = 0.05  # [rad/s] v_c of the Coulomb friction's tanh smoothing

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gravity) and self.gravity >= 0.0):
            raise ValueError(f"RobotParams.gravity must be finite and >= 0, got {self.gravity!r}")
        if not (math.isfinite(self.coulomb_velocity) and self.coulomb_velocity > 0.0):
            raise ValueError(
                f"RobotParams.coulomb_velocity must be finite and > 0, got {self.coulomb_velocity!r}"
            )

    def flipped(self, damping: str = "per_link") -> RobotParams:
        """The flipped model: hang from the other link's gripper (SPEC §2.2).

        Args:
            damping: ``"per_link"`` (D' = diag(d2, d1)) or ``"per_joint"`` (D' = diag(d1, d2)).

        Returns:
            Parameters with links swapped, COMs re-measured from the new proximal joint.
        """
        if damping not in DAMPING_MODES:
            raise ValueError(f"damping must be one of {DAMPING_MODES}, got {damping!r}")
        a, b = self.link1, self.link2
        new1 = replace(b, com=b.length - b.com)
        new2 = replace(a, com=a.length - a.com)
        if damping == "per_joint":  # the joint friction (viscous and Coulomb) stays with the joint
            new1 = replace(new1, damping=a.damping, coulomb=a.coulomb)
            new2 = replace(new2, damping=b.damping, coulomb=b.coulomb)
        return replace(self, link1=new1, link2=new2)


@dataclass(frozen=True)
class MaccepaParams:
    """MACCEPA variable stiffness actuator at the elbow (paper Sect. 3, SPEC §3)."""

    spring_constant: float = 771.0  # [N/m] kappa
    lever_length: float = 0.03  # [m] B
    pin_displacement: float = 0.125  # [m] C (must exceed B)
    drum_radius: float = 0.01  # [m] r_d of the pretension drum

    def __post_init__(self) -> None:
        for name in ("spring_constant", "lever_length", "pin_displacement", "drum_radius"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"MaccepaParams.{name} must be finite and > 0, got {value!r}")
        if self.pin_displacement <= self.lever_length:
            raise ValueError(
                "MaccepaParams.pin_displacement (C) must exceed lever_length (B), got "
                f"C={self.pin_displacement!r}, B={self.lever_length!r}"
            )


@dataclass(frozen=True)
class ServoParams:
    """Critically damped second-order servo dynamics, eq. (4)/(22), optionally load-dependent.

    With ``load_sensitivity`` γ ≠ 0 each servo slows down under load, in the spirit of the
    paper's footnote 7 ("the speed of the motor dynamics (4) is indeed a function of the
    overall load"): ``α_i(x) = α_i / (1 + γ_i ℓ_i(x)²)`` with the load torques
    ``ℓ_1 = τ`` (the equilibrium servo holds the MACCEPA lever against the spring's torque)
    and ``ℓ_2 = r_d F`` (the pretension drum against the spring tension); see docs/plant.md.
    """

    bandwidth: tuple[float, float] = (20.0, 25.0)  # [rad/s] alpha = diag(a1, a2)
    load_sensitivity: tuple[float, float] = (0.0, 0.0)  # [1/(N m)^2] γ; 0: load-independent

    def __post_init__(self) -> None:
        if len(self.bandwidth) != 2 or not all(
            math.isfinite(a) and a > 0.0 for a in self.bandwidth
        ):
            raise ValueError(
                f"ServoParams.bandwidth must be two positive numbers, got {self.bandwidth!r}"
            )
        if len(self.load_sensitivity) != 2 or not all(
            math.isfinite(g) and g >= 0.0 for g in self.load_sensitivity
        ):
            raise ValueError(
                "ServoParams.load_sensitivity must be two finite numbers >= 0, got "
                f"{self.load_sensitivity!r}"
            )


@dataclass(frozen=True)
class CommandBox:
    """Box limits of the motor position commands u = (u1, u2) (paper Sect. 3)."""

    u_min: tuple[float, float] = (-math.pi / 2, 0.0)  # [rad]
    u_max: tuple[float, float] = (math.pi / 2, math.pi / 2)  # [rad]

    def __post_init__(self) -> None:
        if len(self.u_min) != 2 or len(self.u_max) != 2:
            raise ValueError(
                f"CommandBox needs two bounds each, got {self.u_min!r}, {self.u_max!r}"
            )
        for lo, hi in zip(self.u_min, self.u_max, strict=True):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(
                    f"CommandBox bounds must be finite with u_min < u_max, got {lo!r}, {hi!r}"
                )

    @property
    def low(self) -> np.ndarray:
        """Lower bounds as an array, shape (2,)."""
        return np.array(self.u_min, dtype=np.float64)

    @property
    def high(self) -> np.ndarray:
        """Upper bounds as an array, shape (2,)."""
        return np.array(self.u_max, dtype=np.float64)


@dataclass(frozen=True)
class BrachiatorParams:
    """Everything the dynamics of one subsystem needs: robot, MACCEPA, servos, command box."""

    robot: RobotParams = field(default_factory=RobotParams)
    maccepa: MaccepaParams = field(default_factory=MaccepaParams)
    servo: ServoParams = field(default_factory=ServoParams)
    box: CommandBox = field(default_factory=CommandBox)

    def flipped(self, damping: str = "per_link") -> BrachiatorParams:
        """The same robot hanging from its other gripper (subsystem 1 <-> 2), SPEC §2.2."""
        return replace(self, robot=self.robot.flipped(damping))

    def subsystem(self, i: int, damping: str = "per_link") -> BrachiatorParams:
        """Parameters of subsystem ``i`` (1: hanging from link 1, 2: from link 2).

        ``self`` is taken to be subsystem 1 (Table 1 link order).
        """
        if i not in (1, 2):
            raise ValueError(f"subsystem must be 1 or 2, got {i!r}")
        return self if i == 1 else self.flipped(damping)

    @cached_property
    def packed(self) -> np.ndarray:
        """Flat float64 vector for the compiled kernels (layout: the ``P_*`` constants)."""
        r, m, s = self.robot, self.maccepa, self.servo
        p = np.empty(N_PACKED, dtype=np.float64)
        p[[P_M1, P_M2]] = r.link1.mass, r.link2.mass
        p[[P_I1, P_I2]] = r.link1.inertia, r.link2.inertia
        p[[P_L1, P_L2]] = r.link1.length, r.link2.length
        p[[P_LC1, P_LC2]] = r.link1.com, r.link2.com
        p[[P_D1, P_D2]] = r.link1.damping, r.link2.damping
        p[P_G] = r.gravity
        p[[P_KAPPA, P_B, P_C, P_RD]] = (
            m.spring_constant,
            m.lever_length,
            m.pin_displacement,
            m.drum_radius,
        )
        p[[P_A1, P_A2]] = s.bandwidth
        p[[P_CF1, P_CF2]] = r.link1.coulomb, r.link2.coulomb
        p[P_VC] = r.coulomb_velocity
        p[[P_LS1, P_LS2]] = s.load_sensitivity
        p[[P_TE1, P_TE2]] = 0.0
        p.setflags(write=False)
        return p


def min_mass_change(link1: LinkParams = TABLE1_NOMINAL_LINK1) -> float:
    """The most negative Δm [kg] the point-mass rule admits (exclusive bound).

    Removing a point mass ``|Δm|`` at the elbow end (distance ``d = l1 − lc`` from the COM)
    leaves the inertia about the new COM
    ``I'(Δm) = I + m lc² + Δm l1² − (m lc + Δm l1)² / (m + Δm)`` (parallel-axis rule about
    the gripper, then back to the new COM). ``I'(Δm) = 0`` at
    ``Δm* = −I m / (I + m d²)``, and ``I' > 0`` for every ``Δm > Δm*``. The mass and the COM
    bounds (``m + Δm > 0``, i.e. ``Δm > −m``; ``lc' ≥ 0``, i.e. ``Δm ≥ −m lc / l1``) are
    weaker (``Δm* > −m lc / l1 > −m``), so the inertia is what fails first.
    For Table 1's nominal link 1: ``Δm* = −0.0297·1.390 / (0.0297 + 1.390·0.098²) =
    −0.95896`` kg (mass bound −1.390, COM bound −1.094).
    """
    d = link1.length - link1.com
    return -link1.inertia * link1.mass / (link1.inertia + link1.mass * d * d)


def link1_with_mass_change(
    mass_change: float, link1: LinkParams = TABLE1_NOMINAL_LINK1
) -> LinkParams:
    """Link 1 with a point mass ``mass_change`` added at its elbow end (SPEC §2.1).

    The mass change Δm sits at distance ``l1`` from the gripper. The new COM is
    ``lc' = (m lc + Δm l1) / (m + Δm)`` and the inertia about the new COM follows the
    parallel-axis rule ``I' = I + m (lc - lc')² + Δm (l1 - lc')²``. For Δm = -0.150 kg
    Table 1's right column is returned exactly (I = 0.0278 there; the rule gives 0.0281).

    Args:
        mass_change: Δm [kg], a real number > :func:`min_mass_change` (−0.959 kg for Table 1);
            0 returns ``link1`` unchanged.
        link1: the nominal link 1.

    Raises:
        TypeError: if Δm is not a real number (``bool`` and strings are refused).
        ValueError: if Δm is not finite or is ``<=`` :func:`min_mass_change` (the inertia
            about the new COM would not be positive).
    """
    if isinstance(mass_change, (bool, np.bool_)) or not isinstance(mass_change, Real):
        raise TypeError(
            f"mass_change must be a real number in kg, got {mass_change!r} "
            f"({type(mass_change).__name__})"
        )
    dm = float(mass_change)
    if not math.isfinite(dm):
        raise ValueError(f"mass_change must be finite, got {mass_change!r}")
    if dm == 0.0:
        return link1
    if link1 == TABLE1_NOMINAL_LINK1 and abs(dm - TABLE1_MASS_CHANGE) < 1e-12:
        return TABLE1_TRUE_LINK1
    dm_min = min_mass_change(link1)
    if dm <= dm_min:
        raise ValueError(
            f"mass_change={dm!r} kg leaves link 1 with a non-positive inertia about its COM "
            f"(point-mass rule: I' = 0 at dm = -I m / (I + m (l1 - lc)^2)); it must exceed "
            f"{dm_min:.5f} kg"
        )
    m = link1.mass + dm
    lc = (link1.mass * link1.com + dm * link1.length) / m
    inertia = link1.inertia + link1.mass * (link1.com - lc) ** 2 + dm * (link1.length - lc) ** 2
    return replace(link1, mass=m, com=lc, inertia=inertia)


def nominal_params() -> BrachiatorParams:
    """Subsystem-1 parameters of the nominal model (Table 1, left columns)."""
    return BrachiatorParams()


def true_params(mass_change: float = TABLE1_MASS_CHANGE) -> BrachiatorParams:
    """Subsystem-1 parameters of the true plant: link 1 changed by ``mass_change`` kg."""
    link1 = link1_with_mass_change(mass_change)
    return BrachiatorParams(robot=RobotParams(link1=link1, link2=TABLE1_LINK2))
