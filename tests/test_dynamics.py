"""Physics checks: Jacobians vs finite differences, energy, M(q), Table 1, MACCEPA."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import central_diff, random_commands, random_states

from agents.control import discretisation
from brachiation_env import dynamics as dyn
from brachiation_env import integrators
from brachiation_env.params import (
    TABLE1_NOMINAL_LINK1,
    TABLE1_TRUE_LINK1,
    BrachiatorParams,
    LinkParams,
    RobotParams,
    ServoParams,
    link1_with_mass_change,
    min_mass_change,
    nominal_params,
    true_params,
)

# --- Jacobians -------------------------------------------------------------------------------


def test_f_x_f_u_match_finite_differences(any_params, rng):
    """Analytic f_x, f_u vs central differences (step 1e-6): agreement to 1e-6 relative."""
    xs, us = random_states(rng, 20), random_commands(rng, 20)
    _, fx, fu = dyn.linearize(xs, us, any_params)
    for x, u, ax, au in zip(xs, us, fx, fu, strict=True):
        nx = central_diff(lambda z, u=u: dyn.f(z, u, any_params), x)
        nu = central_diff(lambda v, x=x: dyn.f(x, v, any_params), u)
        scale = max(1.0, np.abs(nx).max())
        np.testing.assert_allclose(ax, nx, atol=1e-6 * scale, rtol=0)
        np.testing.assert_allclose(au, nu, atol=1e-6 * scale, rtol=0)


def test_batched_equals_single(any_params, rng):
    xs, us = random_states(rng, 7), random_commands(rng, 7)
    fb, fxb, fub = dyn.linearize(xs, us, any_params)
    for i in range(7):
        f1, fx1, fu1 = dyn.linearize(xs[i], us[i], any_params)
        assert (
            np.array_equal(f1, fb[i])
            and np.array_equal(fx1, fxb[i])
            and np.array_equal(fu1, fub[i])
        )
    np.testing.assert_array_equal(dyn.f(xs, us, any_params), fb)
    np.testing.assert_array_equal(dyn.f_x(xs, us, any_params), fxb)
    np.testing.assert_array_equal(dyn.f_u(xs, us, any_params), fub)


def test_f_matches_numpy_rigid_body_terms(any_params, rng):
    """The compiled f equals M⁻¹(−c − g − D dq + [0, τ]) built from the numpy terms (eq. 21)."""
    xs, us = random_states(rng, 10), random_commands(rng, 10)
    r = any_params.robot
    m = dyn.mass_matrix(xs[:, :2], r)
    b = -dyn.coriolis_vector(xs[:, :2], xs[:, 2:4], r) - dyn.gravity_vector(xs[:, :2], r)
    b -= xs[:, 2:4] * np.array([r.link1.damping, r.link2.damping])
    b[:, 1] += dyn.maccepa_torque(xs, any_params.maccepa)
    ddq = np.linalg.solve(m, b[..., None])[..., 0]
    np.testing.assert_allclose(dyn.f(xs, us, any_params)[:, 2:4], ddq, rtol=1e-12, atol=1e-10)
    alpha = np.array(any_params.servo.bandwidth)
    servo = -(alpha**2) * (xs[:, 4:6] - us) - 2 * alpha * xs[:, 6:8]
    np.testing.assert_allclose(dyn.f(xs, us, any_params)[:, 6:8], servo, rtol=1e-14)


def test_maccepa_derivatives(rng):
    """K = −∂τ/∂q2, ∂τ/∂qm1 = K, tension gradient/Hessian vs finite differences (SPEC §3)."""
    mac = nominal_params().maccepa
    for x in random_states(rng, 10):
        tau_grad = central_diff(lambda z: dyn.maccepa_torque(z, mac), x)
        k = dyn.maccepa_stiffness(x, mac)
        assert tau_grad[1] == pytest.approx(-k, rel=1e-6, abs=1e-8)
        assert tau_grad[4] == pytest.approx(k, rel=1e-6, abs=1e-8)
        np.testing.assert_allclose(tau_grad[[0, 2, 3, 6, 7]], 0, atol=1e-9)
        tension, grad, hess = dyn.spring_tension_derivatives(x, mac)
        np.testing.assert_allclose(
            grad, central_diff(lambda z: dyn.spring_tension(z, mac), x), atol=1e-6
        )
        num_hess = central_diff(lambda z: dyn.spring_tension_derivatives(z, mac)[1], x, eps=1e-5)
        np.testing.assert_allclose(hess, num_hess, atol=1e-5)


def test_maccepa_magnitudes():
    """SPEC §3 (derived there): K(φ=0) = κBC r_d qm2/(C−B) ≤ 0.478 N m/rad; F ∈ [0, 38] N; max |τ|."""
    mac = nominal_params().maccepa
    x = np.zeros(8)
    x[5] = np.pi / 2
    assert dyn.maccepa_stiffness(x, mac) == pytest.approx(0.4778, abs=5e-4)
    assert dyn.spring_tension(np.zeros(8), mac) == pytest.approx(0.0, abs=1e-12)
    xs = np.zeros((181, 8))
    xs[:, 4] = np.linspace(-np.pi / 2, np.pi / 2, 181)
    for qm2, tau_max in [(0.0, 0.75), (np.pi / 4, 0.93), (np.pi / 2, 1.11)]:
        xs[:, 5] = qm2
        assert np.abs(dyn.maccepa_torque(xs, mac)).max() == pytest.approx(tau_max, abs=0.01)
    xs[:, 5] = np.pi / 2
    assert dyn.spring_tension(xs, mac).max() == pytest.approx(38.0, abs=0.5)


def test_gripper_jacobians(any_params, rng):
    r = any_params.robot
    for x in random_states(rng, 10):
        np.testing.assert_allclose(
            dyn.gripper_jacobian(x[:2], r),
            central_diff(lambda q: dyn.gripper_position(q, r), x[:2]),
            atol=1e-8,
        )
        np.testing.assert_allclose(
            dyn.gripper_state_jacobian(x, r),
            central_diff(lambda z: dyn.gripper_state(z, r), x),
            atol=1e-7,
        )


def test_gripper_kinematics_with_unequal_links():
    """Table 1 has l1 = l2 = 0.46 m, which hides a swapped length. With l1 = 0.30, l2 = 0.55 m
    the elbow, the gripper and J(q) equal the hand formulas of SPEC §1 (elbow
    ``l1 (sin q1, −cos q1)``, gripper = elbow + ``l2 (sin(q1+q2), −cos(q1+q2))``,
    ``J = [[l1 c1 + l2 c12, l2 c12], [l1 s1 + l2 s12, l2 s12]]``), to 1e-14."""
    r = RobotParams(
        link1=LinkParams(mass=1.0, inertia=0.02, length=0.30, com=0.15, damping=0.0),
        link2=LinkParams(mass=0.5, inertia=0.01, length=0.55, com=0.20, damping=0.0),
    )
    q1, q2 = 0.7, -1.1
    s1, c1, s12, c12 = math.sin(q1), math.cos(q1), math.sin(q1 + q2), math.cos(q1 + q2)
    elbow = np.array([0.30 * s1, -0.30 * c1])
    np.testing.assert_allclose(dyn.elbow_position([q1, q2], r), elbow, rtol=0, atol=1e-14)
    np.testing.assert_allclose(
        dyn.gripper_position([q1, q2], r), elbow + [0.55 * s12, -0.55 * c12], rtol=0, atol=1e-14
    )
    jac = [[0.30 * c1 + 0.55 * c12, 0.55 * c12], [0.30 * s1 + 0.55 * s12, 0.55 * s12]]
    np.testing.assert_allclose(dyn.gripper_jacobian([q1, q2], r), jac, rtol=0, atol=1e-14)


# --- mass matrix, energy ---------------------------------------------------------------------


def test_mass_matrix_spd(any_params):
    q = np.column_stack([np.zeros(721), np.linspace(-2 * np.pi, 2 * np.pi, 721)])
    m = dyn.mass_matrix(q, any_params.robot)
    np.testing.assert_array_equal(m, np.swapaxes(m, 1, 2))
    assert np.linalg.eigvalsh(m).min() > 1e-3


def _undamped(p: BrachiatorParams) -> BrachiatorParams:
    from dataclasses import replace

    r = p.robot
    return replace(
        p,
        robot=replace(r, link1=replace(r.link1, damping=0.0), link2=replace(r.link2, damping=0.0)),
    )


@pytest.mark.parametrize("qm", [(0.0, 0.0), (0.6, 1.2), (-1.2, 0.4)])
def test_energy_conserved_without_damping(any_params, qm):
    """Zero damping, motors at rest (u = qm, dqm = 0): energy drift < 1e-6 J over 3 s (RK4, 1 ms)."""
    p = _undamped(any_params)
    x = np.array([0.9, -0.7, 1.5, -2.0, qm[0], qm[1], 0.0, 0.0])
    u = np.array(qm)
    e0 = dyn.energy(x, p)
    es = []
    for _ in range(3000):
        x = integrators.step(x, u, p, 1e-3, "rk4", 1)
        es.append(dyn.energy(x, p))
    assert np.abs(np.array(es) - e0).max() < 1e-6
    assert np.abs(x[4:6] - qm).max() < 1e-12  # motors stay at rest


def test_energy_decreases_with_damping(any_params):
    """With Table 1 damping and motors at rest, E(t) is non-increasing (to integration noise)."""
    x = np.array([1.2, 0.5, 0.0, 3.0, 0.3, 0.8, 0.0, 0.0])
    u = x[4:6].copy()
    es = [dyn.energy(x, any_params)]
    for _ in range(2000):
        x = integrators.step(x, u, any_params, 1e-3, "rk4", 1)
        es.append(dyn.energy(x, any_params))
    assert np.diff(es).max() < 1e-9
    assert es[-1] < es[0] - 0.05  # and it does dissipate


def test_gravity_vector_by_hand_at_a_horizontal_posture():
    """SPEC §2: g = 9.80665 m/s² ([CODE-MT]) and g(q) with q1 = π/2, q2 = 0 (both links
    horizontal): g1 = g (m1 lc1 + m2 (l1 + lc2)) = 9.80665·(1.39·0.362 + 0.527·0.693) and
    g2 = g m2 lc2 = 9.80665·0.527·0.233, from Table 1 (rel. 1e-12)."""
    r = nominal_params().robot
    assert r.gravity == 9.80665
    g = dyn.gravity_vector([math.pi / 2, 0.0], r)
    assert g[0] == pytest.approx(9.80665 * (1.39 * 0.362 + 0.527 * (0.46 + 0.233)), rel=1e-12)
    assert g[1] == pytest.approx(9.80665 * 0.527 * 0.233, rel=1e-12)


def test_servo_bandwidths_are_table_values_per_motor():
    """SPEC §4 / paper §3: α = diag(20, 25) rad/s, motor 1 (equilibrium) the slower one. A unit
    command step from rest gives the initial servo accelerations α1² = 400 and α2² = 625 rad/s²;
    a motor velocity of 1 rad/s at u = qm gives −2α_i = (−40, −50)."""
    p = nominal_params()
    assert p.servo.bandwidth == (20.0, 25.0)
    np.testing.assert_allclose(dyn.f(np.zeros(8), [1.0, 1.0], p)[6:8], [400.0, 625.0], rtol=1e-14)
    x = np.zeros(8)
    x[6:8] = 1.0
    np.testing.assert_allclose(dyn.f(x, [0.0, 0.0], p)[6:8], [-40.0, -50.0], rtol=1e-14)


# --- parameters (Table 1) --------------------------------------------------------------------


def test_table1_true_column_exact():
    assert true_params().robot.link1 == TABLE1_TRUE_LINK1
    assert (TABLE1_TRUE_LINK1.mass, TABLE1_TRUE_LINK1.inertia, TABLE1_TRUE_LINK1.com) == (
        1.240,
        0.0278,
        0.350,
    )
    assert true_params().robot.link2 == nominal_params().robot.link2


@pytest.mark.parametrize(
    "dm, mass, com, inertia",
    [  # SPEC §2.1 values (derived there) (3-4 significant digits)
        (-0.200, 1.190, 0.3455, 0.0275),
        (+0.300, 1.690, 0.3794, 0.0321),
    ],
)
def test_point_mass_rule(dm, mass, com, inertia):
    link = link1_with_mass_change(dm)
    assert link.mass == pytest.approx(mass, abs=1e-9)
    assert link.com == pytest.approx(com, abs=5e-5)
    assert link.inertia == pytest.approx(inertia, abs=5e-5)


def test_point_mass_rule_on_another_link_at_the_table_mass_change():
    """Table 1's right column stands in for the rule only on Table 1's link 1: for another link
    (m 2.0 kg, I 0.04 kg m², l 0.5 m, lc 0.3 m) Δm = −0.15 kg gives the hand values of the
    rule (SPEC §2.1): m' = 1.85, lc' = (2.0·0.3 − 0.15·0.5)/1.85 and
    I' = I + m (lc − lc')² + Δm (l − lc')² (rel. 1e-12)."""
    base = LinkParams(mass=2.0, inertia=0.04, length=0.5, com=0.3, damping=0.03)
    link = link1_with_mass_change(-0.15, base)
    lc = (2.0 * 0.3 - 0.15 * 0.5) / 1.85
    assert link.mass == pytest.approx(1.85, rel=1e-12)
    assert link.com == pytest.approx(lc, rel=1e-12)
    inertia = 0.04 + 2.0 * (0.3 - lc) ** 2 - 0.15 * (0.5 - lc) ** 2
    assert link.inertia == pytest.approx(inertia, rel=1e-12)
    assert (link.length, link.damping) == (0.5, 0.03)


def test_point_mass_rule_near_table_value():
    """The rule itself gives lc 0.3501 and I 0.0281 at −0.15 kg (SPEC §2.1): 1e-9 away from −0.15."""
    link = link1_with_mass_change(-0.15 + 1e-9)
    assert link.com == pytest.approx(0.3501, abs=1e-4)
    assert link.inertia == pytest.approx(0.0281, abs=1e-4)


def test_flipped_model_values():
    """SPEC §2.2: subsystem 2 has m' = [0.527, 1.390], lc' = [0.227, 0.098], I' = [0.0104, 0.0297]."""
    r = nominal_params().subsystem(2).robot
    assert (r.link1.mass, r.link2.mass) == (0.527, 1.390)
    assert r.link1.com == pytest.approx(0.227) and r.link2.com == pytest.approx(0.098)
    assert (r.link1.inertia, r.link2.inertia) == (0.0104, 0.0297)
    assert (r.link1.damping, r.link2.damping) == (0.035, 0.03)
    rj = nominal_params().robot.flipped("per_joint")
    assert (rj.link1.damping, rj.link2.damping) == (0.03, 0.035)
    t = true_params().subsystem(2).robot
    assert t.link2.com == pytest.approx(0.110) and t.link2.mass == 1.240
    assert nominal_params().robot.flipped().flipped() == nominal_params().robot


@pytest.mark.parametrize("com", [0.0, 0.46])
def test_link_com_may_sit_on_either_joint(com):
    """LinkParams.com is admitted on the closed interval [0, length] (its error message's range):
    a COM exactly on the proximal joint (0) or at the far end (l = 0.46 m) is a valid rigid
    link; 1e-12 m beyond either end is refused. With com = 0 the link's own gravity moment
    vanishes: g(q) at q = (π/2, 0) is g m2 (l1 + lc2) on joint 1 (hand value)."""
    link = LinkParams(mass=1.39, inertia=0.0297, length=0.46, com=com, damping=0.03)
    assert link.com == com
    for bad in (-1e-12, 0.46 + 1e-12):
        with pytest.raises(ValueError, match="com must lie in"):
            LinkParams(mass=1.39, inertia=0.0297, length=0.46, com=bad, damping=0.03)
    r = RobotParams(link1=link)
    g = dyn.gravity_vector([math.pi / 2, 0.0], r)
    assert g[0] == pytest.approx(9.80665 * (1.39 * com + 0.527 * (0.46 + 0.233)), rel=1e-12)


# --- bad inputs --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "call, exc, match",
    [
        (lambda: link1_with_mass_change(-1.39), ValueError, r"-1\.39 kg .*exceed -0\.95896 kg"),
        (lambda: link1_with_mass_change(-2.0), ValueError, "non-positive inertia"),
        (lambda: link1_with_mass_change(-0.959), ValueError, r"-0\.959 kg .*inertia"),
        (lambda: link1_with_mass_change(float("nan")), ValueError, "finite"),
        (lambda: link1_with_mass_change("0.1"), TypeError, r"got '0\.1' \(str\)"),
        (lambda: link1_with_mass_change(True), TypeError, r"got True \(bool\)"),
        (lambda: true_params(-1.5), ValueError, r"-1\.5 kg .*exceed -0\.95896 kg"),
        (lambda: LinkParams(0.0, 0.01, 0.46, 0.2, 0.0), ValueError, "mass"),
        (lambda: LinkParams(1.0, 0.01, 0.46, 0.5, 0.0), ValueError, "com"),
        (lambda: RobotParams().flipped("both"), ValueError, "per_link"),
        (lambda: nominal_params().subsystem(3), ValueError, "subsystem"),
        (lambda: dyn.f(np.zeros(7), np.zeros(2), nominal_params()), ValueError, r"shape \(8,\)"),
        (lambda: dyn.f(np.zeros((3, 8)), np.zeros((2, 2)), nominal_params()), ValueError, "batch"),
        (lambda: dyn.linearize(np.zeros(8), np.zeros(3), nominal_params()), ValueError, r"\(2,\)"),
        (
            lambda: integrators.step(np.zeros(8), np.zeros(2), nominal_params(), 0.01, "rk5"),
            ValueError,
            "rk4",
        ),
        (
            lambda: integrators.step(np.zeros(8), np.zeros(2), nominal_params(), -0.1),
            ValueError,
            r"dt must be a finite positive number, got -0\.1",
        ),
        (
            lambda: integrators.step(np.zeros(8), np.zeros(2), nominal_params(), 0.0),
            ValueError,
            r"dt must be a finite positive number, got 0\.0",
        ),
        (
            lambda: integrators.step(np.zeros(8), np.zeros(2), nominal_params(), 0.1, "rk4", 0),
            ValueError,
            "substeps must be an integer >= 1, got 0",
        ),
        (lambda: integrators.max_stable_substep(nominal_params(), "rk5"), ValueError, "rk5"),
        (lambda: discretisation.rk4(lambda x, u: x, -0.1), ValueError, "dt"),
        (lambda: discretisation.euler(lambda x, u: x, 0.1, 0), ValueError, "substeps"),
        (lambda: discretisation.euler(lambda x, u: x, 0.0), ValueError, "dt"),  # dt > 0
    ],
)
def test_bad_inputs(call, exc, match):
    with pytest.raises(exc, match=match):
        call()


def test_rk4_is_fourth_order():
    """Halving dt divides the RK4 one-second error by ~16 (a pendulum-like swing)."""
    p = nominal_params()
    x0 = np.array([0.8, 0.3, 0.0, 0.0, 0.2, 0.5, 0.0, 0.0])
    u = np.array([0.2, 0.5])

    def run(dt, steps):
        x = x0.copy()
        for _ in range(steps):
            x = integrators.step(x, u, p, dt, "rk4", 1)
        return x

    ref = run(1e-4, 10000)
    e1 = np.abs(run(0.02, 50) - ref).max()
    e2 = np.abs(run(0.01, 100) - ref).max()
    assert 12 < e1 / e2 < 20
    assert math.isfinite(e1)


# --- point-mass bound, stiffest mode, compiled step vs the reference integrators ---------------


def test_mass_change_bound_closed_form():
    """I'(Δm) of the point-mass rule vanishes at Δm* = −I m / (I + m (l1 − lc)²): the inertia
    just above Δm* is ≈ (dI'/dΔm)·ε > 0 (slope by central differences); mass and COM bounds
    (−1.39 kg, −m lc / l1 = −1.0939 kg) are weaker."""
    link = TABLE1_NOMINAL_LINK1
    dm_star = min_mass_change(link)
    assert dm_star == pytest.approx(-0.0297 * 1.39 / (0.0297 + 1.39 * 0.098**2), rel=1e-12)
    assert -link.mass < -link.mass * link.com / link.length < dm_star
    lo, hi = link1_with_mass_change(dm_star + 1e-4), link1_with_mass_change(dm_star + 2e-4)
    slope = (hi.inertia - lo.inertia) / 1e-4
    assert lo.inertia == pytest.approx(slope * 1e-4, rel=1e-3)  # linear through 0 at Δm*
    assert link1_with_mass_change(dm_star + 1e-9).inertia > 0.0
    with pytest.raises(ValueError, match="non-positive inertia"):
        link1_with_mass_change(dm_star)


def test_stiffest_rate_is_the_servo_and_joint_modes_match_small_oscillations(any_params):
    """ω_max = 25 rad/s (α2) for the Table 1 plants. With the servos slowed to 1 rad/s the rate
    is the fastest joint mode at the suspended posture: the small-oscillation frequency
    sqrt(eig(M⁻¹K)), K = ∂(g(q) − [0, τ(q)])/∂q by central differences at full pretension
    (damping only shifts |λ| by ~d/(2M), < 1 %)."""
    from dataclasses import replace

    assert integrators.stiffest_rate(any_params) == 25.0
    slow = replace(any_params, servo=ServoParams(bandwidth=(1.0, 1.0)))
    rate = integrators.stiffest_rate(slow)

    def torque(q, qm2):
        x = np.zeros(8)
        x[:2], x[5] = q, qm2
        g = dyn.gravity_vector(q, any_params.robot)
        return g - np.array([0.0, float(dyn.maccepa_torque(x, any_params.maccepa))])

    omegas = []
    for qm2 in (0.0, np.pi / 2):
        k = central_diff(lambda q, qm2=qm2: torque(q, qm2), np.zeros(2))
        m = dyn.mass_matrix(np.zeros(2), any_params.robot)
        omegas.append(np.sqrt(np.linalg.eigvals(np.linalg.solve(m, k)).real.max()))
    assert rate == pytest.approx(max(omegas), rel=1e-2)
    assert 7.0 < rate < 10.0  # SPEC §2 plants: well below the servo's 20-25 rad/s


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_compiled_step_matches_the_reference_integrators(any_params, integrator, rng):
    """integrators.step == agents.control.discretisation.rk4/euler(dynamics.f) to 1e-12."""
    make = discretisation.rk4 if integrator == "rk4" else discretisation.euler
    for dt, substeps in ((0.01, 1), (0.02, 3)):
        ref = make(lambda x, u: dyn.f(x, u, any_params), dt, substeps)
        for x, u in zip(random_states(rng, 5), random_commands(rng, 5), strict=True):
            np.testing.assert_allclose(
                integrators.step(x, u, any_params, dt, integrator, substeps),
                ref(x, u),
                rtol=1e-12,
                atol=1e-12,
            )
