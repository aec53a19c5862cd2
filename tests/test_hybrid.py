"""Tests of the hybrid structure: grasp transition Δ, its Jacobian Γ, targets and phases.

References: SPEC §5.2 (Δ, Γ and the physical meaning of the re-labelling), SPEC §6 (target
postures, bar positions), SPEC §5.1 (phase sequence). Positions are compared in the world
frame: the start bar at world x = 0, the next bar at world x = d (SPEC §6).
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from helpers import central_diff, random_states

from brachiation_env import dynamics, hybrid
from brachiation_env.params import nominal_params, true_params

PARAMS = {
    "nominal": nominal_params(),
    "true": true_params(-0.15),
    "heavier": true_params(0.30),
}


def grasp_state(d: float, robot, rng: np.random.Generator | None = None) -> np.ndarray:
    """Pre-grasp state: gripper exactly on the bar (d, 0), optionally random velocities/motors."""
    x = np.zeros(dynamics.N_X)
    x[:2] = hybrid.target_posture(d, robot)
    if rng is not None:
        x[2:4] = rng.normal(0.0, 2.0, 2)
        x[4] = rng.uniform(-1.5, 1.5)
        x[5] = rng.uniform(0.0, 1.5)
        x[6:8] = rng.normal(0.0, 3.0, 2)
    return x


# --- Δ keeps the physical configuration continuous ---------------------------------------------


@pytest.mark.parametrize("which", list(PARAMS), ids=list(PARAMS))
@pytest.mark.parametrize("d", [0.40, 0.42, 0.46], ids=["d=0.40", "d=0.42", "d=0.46"])
def test_transition_keeps_world_configuration(which, d, rng):
    """Old pivot -> new free gripper, elbow fixed, new pivot at the new bar (world frame, 1e-12)."""
    sub1, sub2 = PARAMS[which].subsystem(1), PARAMS[which].subsystem(2)
    x = grasp_state(d, sub1.robot, rng)
    xp = hybrid.transition(x)
    old_bar, new_bar = np.array([0.0, 0.0]), np.array([d, 0.0])
    # before: hanging from the bar at world 0 in subsystem 1
    elbow_before = old_bar + dynamics.elbow_position(x[:2], sub1.robot)
    gripper_before = old_bar + dynamics.gripper_position(x[:2], sub1.robot)
    np.testing.assert_allclose(gripper_before, new_bar, rtol=0, atol=1e-12)
    # after: hanging from the bar at world d in subsystem 2 (flipped model)
    elbow_after = new_bar + dynamics.elbow_position(xp[:2], sub2.robot)
    gripper_after = new_bar + dynamics.gripper_position(xp[:2], sub2.robot)
    np.testing.assert_allclose(elbow_after, elbow_before, rtol=0, atol=1e-12)
    np.testing.assert_allclose(gripper_after, old_bar, rtol=0, atol=1e-12)


@pytest.mark.parametrize("which", list(PARAMS), ids=list(PARAMS))
@pytest.mark.parametrize("direction", ["1->2", "2->1"], ids=["1to2", "2to1"])
def test_transition_continuity_general_states(which, direction, rng):
    """For any state, with the new origin at the old free gripper, the elbow does not move and
    the old pivot becomes the free gripper (SPEC §5.2; Δ^{1,2} = Δ^{2,1}; batch of 64, 1e-12)."""
    before, after = (1, 2) if direction == "1->2" else (2, 1)
    pb, pa = PARAMS[which].subsystem(before).robot, PARAMS[which].subsystem(after).robot
    x = random_states(rng, 64)
    xp = hybrid.transition(x)
    new_origin = dynamics.gripper_position(x[:, :2], pb)
    np.testing.assert_allclose(
        new_origin + dynamics.elbow_position(xp[:, :2], pa),
        dynamics.elbow_position(x[:, :2], pb),
        rtol=0,
        atol=1e-12,
    )
    np.testing.assert_allclose(
        new_origin + dynamics.gripper_position(xp[:, :2], pa), 0.0, rtol=0, atol=1e-12
    )


def test_transition_keeps_absolute_link_angular_velocities(rng):
    """Old link 2 (abs. rate dq1 + dq2) becomes new link 1 and vice versa (SPEC §5.2)."""
    x = random_states(rng, 64)
    xp = hybrid.transition(x)
    old_link1, old_link2 = x[:, 2], x[:, 2] + x[:, 3]
    new_link1, new_link2 = xp[:, 2], xp[:, 2] + xp[:, 3]
    np.testing.assert_allclose(new_link1, old_link2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(new_link2, old_link1, rtol=0, atol=1e-12)
    # absolute orientations: new link 1 points opposite to old link 2 (it hangs from the other end)
    np.testing.assert_allclose(xp[:, 0], x[:, 0] + x[:, 1] - math.pi, rtol=0, atol=1e-12)
    np.testing.assert_allclose(xp[:, 0] + xp[:, 1], x[:, 0] - math.pi, rtol=0, atol=1e-12)


def test_transition_maccepa_torque_and_tension(rng):
    """τ⁺ = −τ⁻ (same physical torque in the flipped joint coordinate), F⁺ = F⁻ (SPEC §5.2)."""
    mac = nominal_params().maccepa
    x = random_states(rng, 64)
    xp = hybrid.transition(x)
    tau, tau_p = dynamics.maccepa_torque(x, mac), dynamics.maccepa_torque(xp, mac)
    assert np.max(np.abs(tau)) > 0.1  # non-trivial torques were tested
    np.testing.assert_allclose(tau_p, -tau, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        dynamics.spring_tension(xp, mac), dynamics.spring_tension(x, mac), rtol=1e-12, atol=0
    )
    np.testing.assert_allclose(
        dynamics.maccepa_stiffness(xp, mac),
        dynamics.maccepa_stiffness(x, mac),
        rtol=1e-12,
        atol=1e-12,
    )
    # pretension motor unchanged, equilibrium motor mirrored
    np.testing.assert_array_equal(xp[:, [5, 7]], x[:, [5, 7]])
    np.testing.assert_array_equal(xp[:, [4, 6]], -x[:, [4, 6]])


def test_transition_single_matches_batch(rng):
    x = random_states(rng, 5)
    xp = hybrid.transition(x)
    for i in range(5):
        np.testing.assert_array_equal(hybrid.transition(x[i]), xp[i])
    assert hybrid.transition(x[0]).shape == (8,)


def test_transition_wrap(rng):
    """``wrap=True`` puts q1⁺ in (−π, π] and changes nothing else (modulo 2π)."""
    x = random_states(rng, 64)
    xp, xw = hybrid.transition(x), hybrid.transition(x, wrap=True)
    assert np.all((xw[:, 0] > -math.pi) & (xw[:, 0] <= math.pi))
    np.testing.assert_allclose(np.cos(xw[:, 0]), np.cos(xp[:, 0]), atol=1e-12)
    np.testing.assert_allclose(np.sin(xw[:, 0]), np.sin(xp[:, 0]), atol=1e-12)
    np.testing.assert_array_equal(xw[:, 1:], xp[:, 1:])


# --- Γ and Δ∘Δ -------------------------------------------------------------------------------


def test_gamma_matches_central_differences(rng):
    """Γ = ∂Δ/∂x vs central differences of Δ (h = 1e-6; Δ is affine, so the difference
    quotient is exact up to rounding, ≈ 1e-16·|x|/h ≈ 1e-9: tolerance 1e-8)."""
    for x in random_states(rng, 8):
        fd = central_diff(hybrid.transition, x)
        np.testing.assert_allclose(hybrid.GAMMA, fd, rtol=0, atol=1e-8)


def test_gamma_spec_rows_and_read_only():
    """Γ rows as written in SPEC §5.2; GAMMA is read-only."""
    expected = np.zeros((8, 8))
    expected[0, :2] = 1, 1
    expected[1, 1] = -1
    expected[2, 2:4] = 1, 1
    expected[3, 3] = -1
    expected[4, 4], expected[5, 5], expected[6, 6], expected[7, 7] = -1, 1, -1, 1
    np.testing.assert_array_equal(hybrid.GAMMA, expected)
    with pytest.raises(ValueError):
        hybrid.GAMMA[0, 0] = 2.0


def test_transition_is_involution_up_to_2pi(rng):
    """Δ∘Δ = id except q1, which comes back shifted by −2π (q1⁺⁺ = q1 − 2π), the convention of
    the unwrapped Δ; with wrap=True the result is the identity modulo 2π."""
    x = random_states(rng, 64)
    xx = hybrid.transition(hybrid.transition(x))
    shift = np.zeros(8)
    shift[0] = -2 * math.pi
    np.testing.assert_allclose(xx, x + shift, rtol=0, atol=1e-12)
    np.testing.assert_allclose(hybrid.GAMMA @ hybrid.GAMMA, np.eye(8), rtol=0, atol=0)
    xw = hybrid.transition(hybrid.transition(x, wrap=True), wrap=True)
    np.testing.assert_allclose(hybrid.wrap_angle(xw[:, 0] - x[:, 0]), 0.0, atol=1e-12)
    np.testing.assert_allclose(xw[:, 1:], x[:, 1:], rtol=0, atol=1e-12)


def test_wrap_angle_range():
    a = np.array([-math.pi, math.pi, 3 * math.pi, -3 * math.pi + 1e-9, 0.0, 7.0])
    w = hybrid.wrap_angle(a)
    assert np.all((w > -math.pi) & (w <= math.pi))
    np.testing.assert_allclose(np.exp(1j * w), np.exp(1j * a), atol=1e-12)
    assert hybrid.wrap_angle(-math.pi) == pytest.approx(math.pi)


# --- targets -----------------------------------------------------------------------------------

#: SPEC §6 (q1*, q2*) = (asin(d/2l), π − 2 asin(d/2l)) for l = 0.46 m, printed to 4 decimals.
SPEC_POSTURES = {0.40: (0.4498, 2.2420), 0.42: (0.4741, 2.1934), 0.46: (0.5236, 2.0944)}


@pytest.mark.parametrize("which", list(PARAMS), ids=list(PARAMS))
@pytest.mark.parametrize("sub", [1, 2], ids=["sub1", "sub2"])
@pytest.mark.parametrize("d", list(SPEC_POSTURES), ids=[f"d={d}" for d in SPEC_POSTURES])
def test_target_posture_matches_spec(which, sub, d):
    """SPEC §6 values to 1e-4 (their rounding) and the closed form to 1e-12; the gripper sits
    on the bar (d, 0) to 1e-12."""
    robot = PARAMS[which].subsystem(sub).robot
    q = hybrid.target_posture(d, robot)
    np.testing.assert_allclose(q, SPEC_POSTURES[d], rtol=0, atol=1e-4)
    q1 = math.asin(d / (2 * 0.46))
    np.testing.assert_allclose(q, [q1, math.pi - 2 * q1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(dynamics.gripper_position(q, robot), [d, 0.0], rtol=0, atol=1e-12)
    assert q[1] > 0  # elbow below the bars for a forward bar


def test_target_posture_with_height_and_unequal_links():
    """General two-link IK: the gripper reaches (d, h) to 1e-12 for unequal links."""
    from dataclasses import replace

    base = nominal_params().robot
    robot = replace(base, link2=replace(base.link2, length=0.30, com=0.15))
    for d, h in [(0.40, 0.0), (0.5, 0.1), (0.3, -0.2), (0.2, 0.05)]:
        q = hybrid.target_posture(d, robot, height=h)
        np.testing.assert_allclose(dynamics.gripper_position(q, robot), [d, h], rtol=0, atol=1e-12)


@pytest.mark.parametrize("d", [0.40, 0.46], ids=["d=0.40", "d=0.46"])
def test_grasp_posture_state(d):
    """grasp_posture_state = Δ(target at rest) puts the free gripper on the rear bar (−d, 0) to
    1e-12 (SPEC §6); for equal links its angles are the mirror −(q1*, q2*) of the target."""
    p = nominal_params()
    robot1, robot2 = p.subsystem(1).robot, p.subsystem(2).robot
    mirror = -hybrid.target_posture(d, robot2)
    np.testing.assert_allclose(dynamics.gripper_position(mirror, robot2), [-d, 0.0], atol=1e-12)
    x0 = hybrid.grasp_posture_state(d, robot1)
    assert x0.shape == (8,)
    np.testing.assert_allclose(
        dynamics.gripper_position(x0[:2], robot2), [-d, 0.0], rtol=0, atol=1e-12
    )
    np.testing.assert_array_equal(x0[2:], 0.0)
    # equal link lengths: Δ of the target is the rear posture up to the 2π convention
    np.testing.assert_allclose(hybrid.wrap_angle(x0[:2]), mirror, rtol=0, atol=1e-12)


def test_reseat_moves_configuration_only(rng):
    robot = nominal_params().robot
    x = random_states(rng, 1)[0]
    out = hybrid.reseat(x, 0.42, robot)
    np.testing.assert_array_equal(out[:2], hybrid.target_posture(0.42, robot))
    np.testing.assert_array_equal(out[2:], x[2:])
    assert out is not x and not np.shares_memory(out, x)


@pytest.mark.parametrize(
    ("d", "h"),
    [(0.93, 0.0), (2.0, 0.0), (0.0, 0.95), (0.9, 0.3), (float("nan"), 0.0), (float("inf"), 0.0)],
    ids=["just-beyond", "far", "above", "diagonal", "nan", "inf"],
)
def test_target_posture_out_of_reach(d, h):
    robot = nominal_params().robot
    with pytest.raises(ValueError, match="out of reach"):
        hybrid.target_posture(d, robot, height=h)


def test_gripper_to_bar(rng):
    robot = nominal_params().robot
    x = grasp_state(0.40, robot)
    assert hybrid.gripper_to_bar(x, 0.40, robot) == pytest.approx(0.0, abs=1e-12)
    assert hybrid.gripper_to_bar(x, 0.46, robot) == pytest.approx(0.06, abs=1e-12)
    xb = random_states(rng, 4)
    d = hybrid.gripper_to_bar(xb, 0.4, robot)
    r = dynamics.gripper_position(xb[:, :2], robot)
    np.testing.assert_allclose(d, np.hypot(r[:, 0] - 0.4, r[:, 1]), rtol=1e-14)


# --- phases and bars -------------------------------------------------------------------------


def test_task_phases_default():
    """SPEC §5.1: swing-up in subsystem 1, then brachiations in 2 and 1; intervals of SPEC §6."""
    phases = hybrid.task_phases()
    assert [p.subsystem for p in phases] == [1, 2, 1]
    assert [p.index for p in phases] == [0, 1, 2]
    assert [p.interval for p in phases] == [0.40, 0.42, 0.46]
    assert [p.kind for p in phases] == ["swing-up", "brachiation", "brachiation"]
    assert hybrid.task_phases(hybrid.DEFAULT_BARS) == phases


def test_task_phases_alternate_and_reject_empty():
    phases = hybrid.task_phases((0.3, 0.35, 0.4, 0.45, 0.5))
    assert [p.subsystem for p in phases] == [1, 2, 1, 2, 1]
    with pytest.raises(ValueError, match="at least one"):
        hybrid.task_phases(())


def test_bar_positions():
    """World x of the bars: 0, 0.40, 0.82, 1.28 m (SPEC §6, cumulative intervals)."""
    np.testing.assert_allclose(
        hybrid.bar_positions(hybrid.DEFAULT_BARS), [0.0, 0.40, 0.82, 1.28], rtol=0, atol=1e-15
    )
    assert hybrid.bar_positions((0.5,)).shape == (2,)


def test_constants():
    assert hybrid.GRASP_TOLERANCE == 0.04  # ε_T, paper §4.1
    assert hybrid.DEFAULT_BARS == (0.40, 0.42, 0.46)


BAD_INPUTS = [
    (hybrid.transition, (np.zeros(7),), ValueError, re.escape("(8,) or (N, 8)")),
    (hybrid.transition, (np.zeros((2, 3, 8)),), ValueError, re.escape("got (2, 3, 8)")),
    (
        hybrid.gripper_to_bar,
        (np.zeros(4), 0.4, nominal_params().robot),
        ValueError,
        "x must have shape",
    ),
    (hybrid.target_posture, (1.5, nominal_params().robot), ValueError, "out of reach"),
    (hybrid.task_phases, ((),), ValueError, "at least one bar"),
]


@pytest.mark.parametrize(
    ("call", "args", "exc", "match"),
    BAD_INPUTS,
    ids=[f"{c.__name__}-{i}" for i, (c, *_) in enumerate(BAD_INPUTS)],
)
def test_bad_inputs(call, args, exc, match):
    with pytest.raises(exc, match=match):
        call(*args)
