"""The compiled brachiator step used by the environment, and its step-size stability rule.

* :func:`step`: explicit Euler (the planner's discretisation, eq. 12) or classical RK4 (the
  plant's), with substeps, in the compiled kernels of :mod:`brachiation_env._kernels`. The
  Python reference integrators for any ``f(x, u)`` live in
  :mod:`agents.control.discretisation` (``euler``, ``rk4``); this package does not import them.
* :func:`stiffest_rate` and :func:`max_stable_substep`: the longest substep
  ``h = dt / substeps`` that the environment accepts for an integrator (see below).

Stability rule (what the environment checks at construction)
------------------------------------------------------------
The stiffest mode of the plant is the servo: eq. (4)/(22), ``ddqm = −α²(qm − u) − 2α dqm``, a
critically damped mode with the double eigenvalue ``λ = −α`` (``α = (20, 25)`` rad/s,
:class:`~brachiation_env.params.ServoParams`). The joint modes are slower: at the suspended
posture the mechanical Jacobian's eigenvalues have ``|λ| ≈ 7–9`` rad/s for Table 1
(≈ 16 rad/s near the lightest admissible link 1). :func:`stiffest_rate` returns
``ω_max = max(α1, α2, |λ|_joint)``. A substep is accepted iff

    ``h · ω_max ≤ STABILITY_MARGIN · STEP_LIMIT[integrator]``  (margin ½)

with ``STEP_LIMIT`` the largest ``h·α`` at which the integrator still treats a critically
damped mode correctly:

* ``"rk4"``: 2.7853, the real-axis boundary of the RK4 stability region
  (``|1 + z + z²/2 + z³/6 + z⁴/24| ≤ 1`` for ``z ≥ −2.7853``); RK4's amplification stays
  positive on the real axis, so this is the only limit. Measured (random-action rollouts,
  1000 steps, 4 plants, 32 runs per step size): no run left ``‖x‖ ≤ 1e3`` up to
  ``h·25 = 2.5``, 1/32 at 2.625, 9/32 at 2.75, 32/32 at 2.875.
* ``"euler"``: 1.0, where the Euler servo pole ``1 − hα`` turns negative: beyond it the motor
  positions alternate sign every substep and pump the swinging links, whose oscillatory modes
  explicit Euler amplifies at any step (``|1 + iωh| > 1``). Measured the same way: 0/32
  diverged up to ``h·25 = 0.875``, 2/32 at 1.0, 8/32 at 1.125–1.5, 27/32 at 1.75, 32/32 from
  2.0 (the servo's own Euler limit ``|1 − hα| ≤ 1``).

So with Table 1's servos (``ω_max = 25`` rad/s) the env accepts ``h ≤ 0.0557`` s with RK4 and
``h ≤ 0.02`` s with Euler. The margin ½ keeps every accepted setting away from the measured
onset of divergence; settings between the bound and the onset are refused although they may
not blow up (their servo response is wrong by tens of per cent per substep).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from . import _kernels
from .dynamics import linearize
from .params import BrachiatorParams

__all__ = [
    "INTEGRATORS",
    "STEP_LIMIT",
    "STABILITY_MARGIN",
    "step",
    "stiffest_rate",
    "max_stable_substep",
]

Array = NDArray[np.float64]

#: Names accepted by :func:`step` (and the env's ``integrator`` argument).
INTEGRATORS = ("rk4", "euler")
#: Largest ``h·α`` for a critically damped mode of rate α [rad/s] per integrator (see the
#: module docstring): RK4's real-axis stability boundary (root of z³ + 4z² + 12z + 24), and
#: the sign change of the Euler pole 1 − hα.
STEP_LIMIT: dict[str, float] = {"rk4": 2.785293563405289, "euler": 1.0}
#: Fraction of :data:`STEP_LIMIT` that the environment allows.
STABILITY_MARGIN = 0.5


def _check(dt: float, substeps: int, integrator: str) -> None:
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    if not (isinstance(dt, (int, float, np.number)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite positive number, got {dt!r}")
    if isinstance(substeps, bool) or not (
        isinstance(substeps, (int, np.integer)) and substeps >= 1
    ):
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")


def step(
    x: Array,
    u: Array,
    params: BrachiatorParams,
    dt: float,
    integrator: str = "rk4",
    substeps: int = 1,
) -> Array:
    """One compiled step of the brachiator dynamics for a single state ``(8,)``.

    Args:
        x: State ``(8,)`` (float64, contiguous).
        u: Command ``(2,)`` [rad] held constant over the step.
        params: Parameters of the current subsystem.
        dt: Step length [s].
        integrator: ``"rk4"`` or ``"euler"``.
        substeps: Number of equal substeps.

    Returns:
        The state after ``dt``, ``(8,)``. No stability check here (see
        :func:`max_stable_substep`).

    Raises:
        ValueError: for an unknown integrator, a non-positive ``dt`` or ``substeps < 1``.
    """
    _check(dt, substeps, integrator)
    x = np.ascontiguousarray(x, dtype=np.float64)
    u = np.ascontiguousarray(u, dtype=np.float64)
    out = np.empty(8)
    if integrator == "rk4":
        _kernels.rk4_step(x, u, params.packed, dt, substeps, out)
    else:
        _kernels.euler_step(x, u, params.packed, dt, substeps, out)
    return out


def stiffest_rate(params: BrachiatorParams) -> float:
    """``ω_max`` [rad/s]: the fastest linear mode of one subsystem, servo or joints.

    The larger servo bandwidth ``max(α1, α2)`` (eq. 4, double eigenvalue −α) and the largest
    ``|λ|`` of the joint block ``∂(dq, ddq)/∂(q, dq)`` at the suspended posture (at rest,
    motors at (0, 0) and at full pretension (0, π/2), where the MACCEPA is stiffest).
    ``inf`` where that linearisation is not finite (parameters beyond float64's range, e.g. a
    mass of 1e300 kg), so no substep is stable.
    """
    rate = max(params.servo.bandwidth)
    for qm2 in (0.0, 0.5 * math.pi):
        x = np.zeros(8)
        x[5] = qm2
        with np.errstate(all="ignore"):
            _, fx, _ = linearize(x, np.array([0.0, qm2]), params)
        block = fx[:4, :4]
        if not np.all(np.isfinite(block)):
            return math.inf
        rate = max(rate, float(np.abs(np.linalg.eigvals(block)).max()))
    return rate


def max_stable_substep(params: BrachiatorParams, integrator: str) -> float:
    """Longest substep ``h`` [s] the environment accepts: ``margin · STEP_LIMIT / ω_max``.

    Args:
        params: Parameters of one subsystem (the env takes the minimum over both).
        integrator: ``"rk4"`` or ``"euler"``.
    """
    if integrator not in STEP_LIMIT:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    return STABILITY_MARGIN * STEP_LIMIT[integrator] / stiffest_rate(params)
