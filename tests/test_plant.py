"""The plant as a value (brachiation_env.plant): specs, new physical effects, env effects.

References: the Coulomb and servo-load terms against their formulas (docs/plant.md) evaluated
with the numpy rigid-body functions of brachiation_env.dynamics (independent of the compiled
kernel), Jacobians against central differences, the env effects against the undisturbed env
fed the commands/torques the effect describes.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

import brachiation_env  # noqa: F401  (registers the ids)
from brachiation_env import _kernels
from brachiation_env import dynamics as dyn
from brachiation_env.constants import ENV_ID, NOMINAL_ENV_ID
from brachiation_env.env import BrachiationEnv
from brachiation_env.hybrid import target_posture
from brachiation_env.integrators import stiffest_rate
from brachiation_env.params import P_TE1, P_TE2, nominal_params, true_params
from brachiation_env.plant import SPEC_KEYS, Plant, resolve_plant

FRICTION_SERVO = {
    "link1.coulomb": 0.05,
    "link2.coulomb": 0.08,
    "coulomb_velocity": 0.1,
    "servo.load_sensitivity": [0.7, 3.0],
}


def _states(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    x = rng.normal(size=(n, 8))
    x[:, 2:4] *= 0.2  # include velocities inside and outside the tanh's knee (v_c = 0.1)
    return x, rng.uniform(-1.5, 1.5, size=(n, 2))


# --- the spec ---------------------------------------------------------------------------------


def test_spec_round_trip_through_json(tmp_path):
    spec = {
        "base": "nominal", "link1.damping": 0.06, "maccepa.spring_constant": 700.0,
        "servo.bandwidth": [14, 17.5], "delay_steps": 1, "scale": {"link2.mass": 1.1},
        "sensor_noise": [1e-3] * 8, "perturbation.count": 2, "perturbation.amplitude": [0.1, 0.3],
        "drift": [{"key": "link1.coulomb", "schedule": "linear", "rate": 0.05}],
    }  # fmt: skip
    plant = Plant.from_spec(spec)
    assert plant.params.robot.link2.mass == pytest.approx(0.527 * 1.1, rel=1e-15)
    assert plant.params.servo.bandwidth == (14.0, 17.5)
    path = tmp_path / "plant.json"
    plant.to_json(path)
    assert Plant.from_json(path) == plant
    resolved = json.loads(path.read_text())
    assert set(resolved) == set(SPEC_KEYS) | {"drift"}
    # a run record's config.plant_spec re-makes the plant
    rec = tmp_path / "results.json"
    rec.write_text(json.dumps({"config": {"plant_spec": resolved}}))
    assert resolve_plant(str(rec)) == plant


def test_bases_and_mass_change_shorthand():
    assert Plant.from_spec({}).params == nominal_params()
    assert Plant.from_spec({"base": "true"}).params == true_params()
    assert Plant.from_spec({"mass_change": -0.15}).params == true_params(-0.15)
    assert resolve_plant("true") == Plant.true() and resolve_plant("nominal") == Plant.nominal()
    assert resolve_plant('{"link1.coulomb": 0.02}').params.robot.link1.coulomb == 0.02


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ({"link1.inertia": 0.0}, r"'link1\.inertia': must be > 0"),
        ({"maccepa.pin_displacement": 0.03}, r"'maccepa\.pin_displacement': must exceed"),
        ({"command_noise": [0.1, -0.1]}, r"'command_noise': must be >= 0"),
        ({"link1.mass ": 1.0}, r"unknown plant spec key"),
        ({"servo.bandwidth": 20.0}, r"'servo\.bandwidth': must be a list of 2"),
        ({"link2.damping": "0.1"}, r"'link2\.damping': must be a real number"),
        ({"delay_steps": 0.5}, r"'delay_steps': must be an int"),
        ({"base": "real"}, r"'base': must be one of"),
        ({"scale": {"link1.mass": -1}}, r"'scale\.link1\.mass': must be a finite factor"),
        ({"scale": {"link1.inertia": 0.0}}, r"'link1\.inertia': must be > 0"),
        ({"link1.com": 0.5}, r"'link1\.com': must lie in \[0, link1\.length"),
        ({"perturbation.amplitude": [0.3, 0.1]}, r"min <= max"),
        ({"drift": [{"key": "delay_steps"}]}, r"'drift\[0\]\.key': must be a physical key"),
        ({"drift": [{"key": ["link1.mass"]}]}, r"'drift\[0\]\.key': must be a physical key"),
        ({"drift": [{"key": "gravity", "schedule": "sudden"}]}, r"schedule': must be one of"),
        ({"mass_change": -0.99}, r"'mass_change'.*must exceed -0\.95896"),
    ],
)
def test_bad_specs_name_the_key(spec, match):
    with pytest.raises(ValueError, match=match):
        Plant.from_spec(spec)


def test_scale_applies_to_the_absolute_value_of_its_key():
    """docs/plant.md's resolution order: absolute keys, then ``scale`` on the resolved value, so
    an absolute key and a scale of the same key combine (0.06 · 2 = 0.12; (14, 17.5) · 0.5)."""
    spec = {
        "link1.damping": 0.06,
        "servo.bandwidth": [14.0, 17.5],
        "scale": {"link1.damping": 2.0, "servo.bandwidth": 0.5},
    }
    p = Plant.from_spec(spec).params
    assert p.robot.link1.damping == pytest.approx(0.12, rel=1e-15)
    assert p.servo.bandwidth == pytest.approx((7.0, 8.75), rel=1e-15)


@pytest.mark.parametrize(
    ("key", "edge", "beyond"),
    [
        ("delay_steps", 50, 51),  # an int in [0, 50]
        ("perturbation.count", 1000, 1001),  # an int in [0, 1000]
        ("delay_steps", 0, -1),
        ("link1.damping", 0.0, -1e-12),  # >= 0
    ],
)
def test_range_edges_of_the_spec_table_are_allowed(key, edge, beyond):
    """The closed ends of docs/plant.md's "allowed" column are accepted, one step past is not."""
    plant = Plant.from_spec({key: edge})
    assert plant.spec()[key] == edge
    with pytest.raises(ValueError, match=rf"'{key}': must be"):
        Plant.from_spec({key: beyond})


def test_resolve_plant_refuses_other_types_and_missing_files(tmp_path):
    with pytest.raises(TypeError, match="plant must be"):
        resolve_plant(1.5)
    with pytest.raises(ValueError, match="no file"):
        resolve_plant(str(tmp_path / "nope.json"))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        resolve_plant(str(bad))
    for text, kind in (("[]", "array"), ("null", "null"), ("3", "number")):
        with pytest.raises(ValueError, match=f"must be a JSON object {{...}}, got JSON {kind}"):
            resolve_plant(text)


# --- the new physical terms ---------------------------------------------------------------------


def test_coulomb_friction_matches_its_formula():
    """f(c) − f(0) = M⁻¹ [−c1 tanh(q̇1/v_c), −c2 tanh(q̇2/v_c)] in the joint rows, 0 elsewhere."""
    base = nominal_params()
    plant = Plant.from_spec({"link1.coulomb": 0.05, "link2.coulomb": 0.08, "coulomb_velocity": 0.1})
    x, u = _states(np.random.default_rng(1), 64)
    diff = dyn.f(x, u, plant.params) - dyn.f(x, u, base)
    m = dyn.mass_matrix(x[:, :2], base.robot)
    tau = np.stack([-0.05 * np.tanh(x[:, 2] / 0.1), -0.08 * np.tanh(x[:, 3] / 0.1)], axis=1)
    expect = np.linalg.solve(m, tau[:, :, None])[:, :, 0]
    np.testing.assert_allclose(diff[:, 2:4], expect, rtol=1e-9, atol=1e-12)
    assert np.all(diff[:, [0, 1, 4, 5, 6, 7]] == 0.0)


def test_load_dependent_servo_matches_its_formula():
    """Servo rows with α_i / (1 + γ_i ℓ_i²), ℓ1 = τ, ℓ2 = r_d F (docs/plant.md)."""
    plant = Plant.from_spec({"servo.load_sensitivity": [0.7, 3.0]})
    p = plant.params
    x, u = _states(np.random.default_rng(2), 64)
    f = dyn.f(x, u, p)
    tau = dyn.maccepa_torque(x, p.maccepa)
    load2 = p.maccepa.drum_radius * dyn.spring_tension(x, p.maccepa)
    a1 = 20.0 / (1 + 0.7 * tau**2)
    a2 = 25.0 / (1 + 3.0 * load2**2)
    np.testing.assert_allclose(
        f[:, 6], -(a1**2) * (x[:, 4] - u[:, 0]) - 2 * a1 * x[:, 6], rtol=1e-12
    )
    np.testing.assert_allclose(
        f[:, 7], -(a2**2) * (x[:, 5] - u[:, 1]) - 2 * a2 * x[:, 7], rtol=1e-12
    )
    np.testing.assert_array_equal(f[:, :6], dyn.f(x, u, nominal_params())[:, :6])


def test_external_torques_enter_each_joints_equation():
    """The pulses' torques are added to b like the friction (docs/plant.md):
    f(τ_e) − f(0) = M⁻¹ [τ_e1, τ_e2] in the joint rows, 0 elsewhere (M from the numpy
    ``dynamics.mass_matrix``, independent of the kernel), in both subsystems."""
    for sub in (1, 2):
        params = true_params().subsystem(sub)
        x, u = _states(np.random.default_rng(4), 32)
        base = np.empty((32, 8))
        pushed = np.empty((32, 8))
        _kernels.f_batch(x, u, params.packed, base)
        p = params.packed.copy()
        p[P_TE1], p[P_TE2] = 0.3, -0.7
        _kernels.f_batch(x, u, p, pushed)
        m = dyn.mass_matrix(x[:, :2], params.robot)
        expect = np.linalg.solve(m, np.broadcast_to([0.3, -0.7], (32, 2))[:, :, None])[:, :, 0]
        np.testing.assert_allclose(pushed[:, 2:4] - base[:, 2:4], expect, rtol=1e-9, atol=1e-12)
        assert np.all(pushed[:, [0, 1, 4, 5, 6, 7]] == base[:, [0, 1, 4, 5, 6, 7]])


@pytest.mark.parametrize("subsystem", [1, 2])
def test_jacobians_of_the_new_terms_match_finite_differences(subsystem):
    p = Plant.from_spec(FRICTION_SERVO).params.subsystem(subsystem)
    x, u = _states(np.random.default_rng(3), 16)
    _, fx, fu = dyn.linearize(x, u, p)
    eps = 1e-6
    for i in range(8):
        e = np.zeros(8)
        e[i] = eps
        num = (dyn.f(x + e, u, p) - dyn.f(x - e, u, p)) / (2 * eps)
        np.testing.assert_allclose(fx[:, :, i], num, rtol=1e-6, atol=1e-6 * (1 + np.abs(num).max()))
    for i in range(2):
        e = np.zeros(2)
        e[i] = eps
        num = (dyn.f(x, u + e, p) - dyn.f(x, u - e, p)) / (2 * eps)
        np.testing.assert_allclose(fu[:, :, i], num, rtol=1e-6, atol=1e-6)


def test_coulomb_friction_travels_with_the_link_in_the_flipped_model():
    r = Plant.from_spec({"link1.coulomb": 0.05, "link2.coulomb": 0.08}).params.robot
    per_link, per_joint = r.flipped("per_link"), r.flipped("per_joint")
    assert (per_link.link1.coulomb, per_link.link2.coulomb) == (0.08, 0.05)
    assert (per_joint.link1.coulomb, per_joint.link2.coulomb) == (0.05, 0.08)


def test_friction_dissipates_energy():
    """With Coulomb friction only (no viscous damping, motors at rest), E never increases."""
    spec = {
        "link1.damping": 0.0,
        "link2.damping": 0.0,
        "link1.coulomb": 0.05,
        "link2.coulomb": 0.05,
    }
    p = Plant.from_spec(spec).params
    x = np.array([0.8, -0.5, 0.0, 0.0, 0.0, 0.3, 0.0, 0.0])
    u = x[4:6].copy()
    energies = [float(dyn.energy(x, p))]
    out = np.empty(8)
    for _ in range(300):
        _kernels.rk4_step(x, u, p.packed, 0.01, 4, out)
        x = out.copy()
        energies.append(float(dyn.energy(x, p)))
    assert np.all(np.diff(energies) <= 1e-9)
    assert energies[-1] < energies[0] - 0.05  # friction took out a visible share (≈ 3.3 J swing)


# --- the env's effects ---------------------------------------------------------------------------


def _actions(env: BrachiationEnv, n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [
        env.command_to_action(rng.uniform(env._u_low, env._u_low + env._u_span)) for _ in range(n)
    ]


@pytest.mark.parametrize("delay", [1, 3])
def test_delay_applies_each_command_d_steps_later(delay):
    """The delayed env equals the undelayed env fed [hold]*d + the commands shifted by d."""
    delayed = BrachiationEnv(plant={"delay_steps": delay})
    plain = BrachiationEnv(plant="nominal")
    start = np.array([0.2, -0.4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # hold (0, 0) is exact as an action
    delayed.reset(seed=0, options={"state": start})
    plain.reset(seed=0, options={"state": start})
    acts = _actions(delayed, 40)
    hold = plain.command_to_action(start[4:6])
    shifted = [hold] * delay + acts[:-delay]
    for a, b in zip(acts, shifted, strict=True):
        _, _, _, _, info = delayed.step(a)
        plain.step(b)
        np.testing.assert_array_equal(delayed.state, plain.state)
        np.testing.assert_allclose(info["applied_command"], plain.action_to_command(b), atol=1e-6)


def test_pending_commands_keep_their_physical_meaning_across_a_grasp():
    env = BrachiationEnv(plant={"delay_steps": 2}, grasp="auto")
    env.reset(seed=0, options={"phase": 0})
    env._pending[0][:] = (0.3, 0.2)
    env._pending[1][:] = (-0.1, 0.4)
    # put the gripper on the bar at rest: the next step grasps
    x = np.zeros(8)
    x[:2] = target_posture(env.phases[0].interval, env.subsystem_params.robot)
    env.state = x
    _, _, _, _, info = env.step(env.command_to_action(np.zeros(2)))
    assert info["grasp"] == "success"
    np.testing.assert_allclose(info["applied_command"], (0.3, 0.2))
    np.testing.assert_allclose(env._pending[0], (0.1, 0.4))  # u1 flips sign with qm1 (SPEC §5.2)


def test_delay_holds_the_start_servo_positions_over_the_first_d_steps():
    """docs/plant.md: over the first d steps ``clip((qm1, qm2), box)`` acts (the servos stay where
    they are, whatever their velocities), then the first command given. Here qm2 = −0.3 lies
    below the box's u2 >= 0, so the hold command is (0.4, 0.0)."""
    env = BrachiationEnv(plant={"delay_steps": 2})
    start = np.array([0.2, -0.4, 0.0, 0.0, 0.4, -0.3, 1.5, -2.0])
    env.reset(seed=0, options={"state": start})
    acts = _actions(env, 3)
    applied = [env.step(a)[4]["applied_command"] for a in acts]
    np.testing.assert_allclose(applied[:2], [(0.4, 0.0), (0.4, 0.0)], rtol=0, atol=1e-15)
    np.testing.assert_allclose(applied[2], env.action_to_command(acts[0]), rtol=0, atol=1e-15)


def test_command_noise_is_drawn_after_the_delay_line():
    """docs/plant.md: the applied command is ``clip(u_(k−d) + σ_u ⊙ ξ_k, box)``, ξ_k drawn from
    the env's ``np_random`` at every step, the hold command of the first d steps included.
    Reference: a copy of the env's generator after reset, drawn once per step."""
    sigma = np.array([0.05, 0.02])
    env = BrachiationEnv(plant={"delay_steps": 2, "command_noise": sigma.tolist()})
    start = np.array([0.0, 0.0, 0.0, 0.0, 0.3, 0.6, 0.0, 0.0])
    env.reset(seed=4, options={"state": start})
    rng = copy.deepcopy(env.np_random)
    low, high = env.params.box.low, env.params.box.high
    acts = _actions(env, 8)
    given = [start[4:6]] * 2 + [env.action_to_command(a) for a in acts]
    for k, a in enumerate(acts):
        applied = env.step(a)[4]["applied_command"]
        want = np.clip(given[k] + sigma * rng.standard_normal(2), low, high)
        np.testing.assert_allclose(applied, want, rtol=0, atol=1e-15)


def test_noisy_command_is_clipped_to_the_box():
    """``clip(u + σ_u ⊙ ξ, box)`` at the box's corner (π/2, 0): about half the draws leave the
    box and are clipped to its edge. Reference: a copy of the env's generator after reset."""
    sigma = np.array([0.2, 0.2])
    env = BrachiationEnv(plant={"command_noise": sigma.tolist()})
    env.reset(seed=2)
    rng = copy.deepcopy(env.np_random)
    low, high = env.params.box.low, env.params.box.high
    a = env.command_to_action(np.array([high[0], low[1]]))
    u = env.action_to_command(a)
    applied = np.array([env.step(a)[4]["applied_command"] for _ in range(200)])
    want = np.array([np.clip(u + sigma * rng.standard_normal(2), low, high) for _ in range(200)])
    np.testing.assert_allclose(applied, want, rtol=0, atol=1e-15)
    assert np.all((applied >= low) & (applied <= high))
    at_edge = np.sum(np.isclose(applied, [high[0], low[1]], rtol=0, atol=1e-15), axis=0)
    assert np.all((at_edge > 70) & (at_edge < 130))  # 100 expected per entry (binomial sd 7)


def test_command_noise_statistics_and_reproducibility():
    spec = {"command_noise": [0.1, 0.05]}
    env = BrachiationEnv(plant=spec)
    env.reset(seed=3, options={"state": np.array([0, 0, 0, 0, 0, 0.7, 0, 0.0])})
    cmd = np.array([0.0, 0.7])  # inside the box: clipping does not bias the noise
    diffs = np.array(
        [env.step(env.command_to_action(cmd))[4]["applied_command"] - cmd for _ in range(2000)]
    )
    np.testing.assert_allclose(diffs.std(axis=0), (0.1, 0.05), rtol=0.06)
    np.testing.assert_allclose(diffs.mean(axis=0), 0.0, atol=0.01)
    a, b = BrachiationEnv(plant=spec), BrachiationEnv(plant=spec)
    for e in (a, b):
        e.reset(seed=7)
        for act in _actions(e, 20):
            e.step(act)
    np.testing.assert_array_equal(a.state, b.state)


def test_sensor_noise_is_on_the_observation_only():
    sigma = np.array([1e-3, 2e-3, 1e-2, 1e-2, 1e-3, 1e-3, 1e-2, 1e-2])
    noisy = BrachiationEnv(plant={"sensor_noise": sigma.tolist()})
    plain = BrachiationEnv(plant="nominal")
    obs, _ = noisy.reset(seed=0)
    plain.reset(seed=0)
    errs = []
    for a in _actions(noisy, 1500):
        obs, *_ = noisy.step(a)
        plain.step(a)
        np.testing.assert_array_equal(noisy.state, plain.state)  # the plant is not disturbed
        errs.append(obs[:8] - noisy.state)
    np.testing.assert_allclose(np.std(errs, axis=0), sigma, rtol=0.08)


def test_sensor_noise_on_the_pre_grasp_state_then_on_the_observation():
    """docs/plant.md: ``info["pre_grasp_state"]`` and ``obs[:8]`` are ``x + σ_x ⊙ ξ``, ξ from the
    env's ``np_random`` (the pre-grasp state's draw first, then the observation's); the plant
    itself is not disturbed. Reference: the noiseless env stepped alike, and a copy of the noisy
    env's generator after reset."""
    sigma = np.array([1e-2, 2e-2, 3e-2, 4e-2, 1e-2, 1e-2, 5e-2, 5e-2])
    noisy = BrachiationEnv(plant={"sensor_noise": sigma.tolist()}, grasp="auto")
    plain = BrachiationEnv(plant="nominal", grasp="auto")
    x = np.zeros(8)
    x[:2] = target_posture(plain.phases[0].interval, plain.subsystem_params.robot)
    for e in (noisy, plain):
        e.reset(seed=0, options={"state": x})
    rng = copy.deepcopy(noisy.np_random)
    a = noisy.command_to_action(np.zeros(2))
    obs, _, _, _, info = noisy.step(a)
    _, _, _, _, ref = plain.step(a)
    assert info["grasp"] == ref["grasp"] == "success" and noisy.phase == 1
    np.testing.assert_array_equal(noisy.state, plain.state)
    want_pre = ref["pre_grasp_state"] + sigma * rng.standard_normal(8)
    np.testing.assert_allclose(info["pre_grasp_state"], want_pre, rtol=0, atol=1e-12)
    want_obs = plain.state + sigma * rng.standard_normal(8)
    np.testing.assert_allclose(obs[:8], want_obs, rtol=0, atol=1e-12)


def test_pulse_starts_lie_in_zero_to_the_limit_minus_the_width():
    """docs/plant.md: starts uniform in ``[0, T_limit − width]``, so every pulse ends within the
    episode; |τ| uniform in ``[min, max]`` with either sign. 1000 pulses of 1.5 s in a 2-s
    episode: starts in [0, 0.5], the largest within 0.01 of 0.5 (a miss has probability
    0.98^1000 ≈ 2e-9), the smallest within 0.01 of 0."""
    spec = {"perturbation.count": 1000, "perturbation.width": 1.5,
            "perturbation.amplitude": [0.1, 0.3]}  # fmt: skip
    env = BrachiationEnv(plant=spec, time_limit=2.0)
    env.reset(seed=9)
    start, width, tau = env._pulses[:, 0], env._pulses[:, 1], env._pulses[:, 2:]
    assert np.all(width == 1.5) and np.all((start >= 0.0) & (start + width <= 2.0))
    assert start.max() > 0.49 and start.min() < 0.01
    assert np.all((np.abs(tau) >= 0.1) & (np.abs(tau) <= 0.3))
    assert 900 < np.sum(tau > 0) < 1100  # signs: 1000 of the 2000 expected positive (sd 22)


def test_torque_pulses_act_as_their_impulse():
    """Each step equals the kernel step with the pulse torque averaged over the step.

    ``time_limit`` 3 s: the pulses start in [0, 3 − 0.035] s, so all three act within the 300
    steps (with the default 10-s limit this seed's pulses all start after 5 s and the check
    was vacuous; found by a mutation pass)."""
    env = BrachiationEnv(plant={"perturbation.count": 3, "perturbation.width": 0.035,
                                "perturbation.amplitude": [0.2, 0.4]}, time_limit=3.0)  # fmt: skip
    env.reset(seed=5)
    pulses = env._pulses.copy()
    assert pulses.shape == (3, 4)
    assert np.all((np.abs(pulses[:, 2:]) >= 0.2) & (np.abs(pulses[:, 2:]) <= 0.4))
    impulse = np.zeros(2)
    p0 = env.subsystem_params.packed
    for a in _actions(env, 300):
        x = env.state.copy()
        t = env.time
        ov = np.clip(
            np.minimum(pulses[:, 0] + 0.035, t + 0.01) - np.maximum(pulses[:, 0], t), 0, None
        )
        te = (ov / 0.01) @ pulses[:, 2:]
        impulse += te * 0.01
        p = p0.copy()
        p[P_TE1], p[P_TE2] = te
        want = np.empty(8)
        _kernels.rk4_step(x, env.action_to_command(a), p, 0.01, 2, want)
        env.step(a)
        np.testing.assert_array_equal(env.state, want)
    assert np.all(pulses[:, 0] + 0.035 <= 3.0)  # every pulse acted within the 300 steps
    np.testing.assert_allclose(impulse, (0.035 * pulses[:, 2:]).sum(axis=0), rtol=1e-12)


def test_drift_is_computed_from_the_base_value_never_compounded():
    spec = {"link1.coulomb": 0.02, "drift": [{"key": "link1.coulomb", "rate": 0.05}]}
    env = BrachiationEnv(plant=spec)
    values = []
    for _ in range(6):
        env.reset(seed=0)
        values.append(env.subsystem_params.robot.link1.coulomb)
    np.testing.assert_allclose(values, [0.02 * (1 + 0.05 * e) for e in range(6)], rtol=1e-15)
    env.reset(options={"episode": 20})
    assert env.subsystem_params.robot.link1.coulomb == pytest.approx(0.04, rel=1e-15)
    assert env.plant.params.robot.link1.coulomb == 0.02  # the base is untouched
    cyc = BrachiationEnv(
        plant={"drift": {"key": "gravity", "schedule": "cyclic", "rate": 0.1, "period": 4}}
    )
    cyc.reset(options={"episode": 1})
    assert cyc.subsystem_params.robot.gravity == pytest.approx(9.80665 * 1.1, rel=1e-12)


def test_drifted_plant_keeps_per_joint_friction_in_subsystem_2():
    """With ``damping="per_joint"`` the friction stays with the joint in the flipped model
    (docs/plant.md), also in a drifted episode: episode 1 of a linear drift of rate 0.5 has
    c1 = 0.05 · 1.5 = 0.075 on joint 1 of subsystem 2, c2 = 0.08 on joint 2, and Table 1's
    viscous d1, d2 likewise."""
    spec = {"link1.coulomb": 0.05, "link2.coulomb": 0.08,
            "drift": [{"key": "link1.coulomb", "schedule": "linear", "rate": 0.5}]}  # fmt: skip
    env = BrachiationEnv(plant=spec, damping="per_joint")
    env.reset(seed=0, options={"episode": 1, "phase": 1})
    assert env.phase_spec.subsystem == 2
    r2 = env.subsystem_params.robot
    assert r2.link1.coulomb == pytest.approx(0.075, rel=1e-15) and r2.link2.coulomb == 0.08
    nominal = nominal_params().robot
    assert (r2.link1.damping, r2.link2.damping) == (nominal.link1.damping, nominal.link2.damping)


def test_random_walk_starts_at_the_base_value_and_steps_once_per_reset():
    """docs/plant.md: the n-th reset has ``v0 (1 + rate Σ_{i<n} ξ_i)``, ξ_i the normal drawn
    from the env's ``np_random`` at reset i + 1 (the only draw of a reset without noise or
    pulses), so the first reset has ``v0`` exactly; the walk ignores the ``episode`` option.
    The reference replays Gymnasium's seeding of ``reset(seed=11)``."""
    from gymnasium.utils import seeding

    rate, v0 = 0.02, 0.527
    env = BrachiationEnv(plant={"drift": [{"key": "link2.mass", "schedule": "random_walk",
                                           "rate": rate}]})  # fmt: skip
    xi = seeding.np_random(11)[0].standard_normal(5)
    env.reset(seed=11)
    assert env.subsystem_params.robot.link2.mass == v0  # the base value, exactly
    walk = 0.0
    for n in range(1, 5):
        walk += float(xi[n - 1])
        env.reset(options={"episode": 20})
        assert env.subsystem_params.robot.link2.mass == pytest.approx(
            v0 * (1.0 + rate * walk), rel=1e-15
        ), n


def test_a_key_drifted_twice_is_refused():
    spec = {"drift": [{"key": "link1.damping", "rate": 0.1},
                      {"key": "link1.damping", "schedule": "cyclic", "rate": 0.2}]}  # fmt: skip
    with pytest.raises(ValueError, match=r"drift\[1\]\.key.*drifted twice"):
        BrachiationEnv(plant=spec)


def test_random_walk_drift_is_seeded():
    spec = {"drift": [{"key": "link2.mass", "schedule": "random_walk", "rate": 0.02}]}
    runs = []
    for _ in range(2):
        env = BrachiationEnv(plant=spec)
        env.reset(seed=11)
        runs.append([env.reset()[1] and env.subsystem_params.robot.link2.mass for _ in range(5)])
    assert runs[0] == runs[1]
    assert len(set(runs[0])) == 5


# --- gym.make and the registered ids ---------------------------------------------------------


def test_gym_make_takes_a_plant_in_every_form(tmp_path):
    spec = {"link1.coulomb": 0.03}
    path = tmp_path / "p.json"
    path.write_text(json.dumps(spec))
    plants = [
        gym.make(ENV_ID, plant=v).unwrapped.plant
        for v in (spec, str(path), Plant.from_spec(spec), json.dumps(spec))
    ]
    assert all(p == plants[0] for p in plants)
    assert gym.make(ENV_ID).unwrapped.params == true_params()
    assert gym.make(NOMINAL_ENV_ID).unwrapped.params == nominal_params()
    assert gym.make(ENV_ID, mass_change=-0.2).unwrapped.params == true_params(-0.2)


def test_table1_plants_step_as_before():
    """The rigid-body plants take the kernel's Table-1 path (no effect state is used)."""
    env = gym.make(ENV_ID).unwrapped
    env.reset(seed=0)
    x = env.state.copy()
    a = env.command_to_action(np.array([0.5, 0.2]))
    want = np.empty(8)
    _kernels.rk4_step(x, env.action_to_command(a), true_params().packed, 0.01, 2, want)
    _, _, _, _, info = env.step(a)
    np.testing.assert_array_equal(env.state, want)
    assert "applied_command" not in info


def test_friction_is_in_the_stability_rule():
    """A stiff Coulomb knee (large c / v_c) is refused at the default step like a fast servo."""
    with pytest.raises(ValueError, match="unstable"):
        BrachiationEnv(plant={"link2.coulomb": 1.0, "coulomb_velocity": 0.005}, substeps=1)
    assert math.isfinite(BrachiationEnv(plant={"link2.coulomb": 0.05}).dt)


@pytest.mark.parametrize("key", ["link1.mass", "link2.inertia", "link1.length"])
def test_a_plant_beyond_float_range_is_refused_by_name(key):
    """Finite, positive and still too large: M(q) overflows to inf (a LinAlgError deep in the
    stability rule before); the env names the differing key instead."""
    plant = Plant.from_spec({key: 1e300})
    assert max(stiffest_rate(plant.params.subsystem(i)) for i in (1, 2)) == math.inf
    with pytest.raises(ValueError, match=rf"not finite .* with \{{'{key}': 1e\+300\}}"):
        BrachiationEnv(plant=plant)


def test_planner_model_of_a_plant_is_the_env_step():
    """The planner's dynamics built from the plant's params step exactly as the env does."""
    from agents.brachiation.problem import BrachiatorDynamics

    plant = Plant.from_spec(FRICTION_SERVO)
    env = BrachiationEnv(plant=plant, substeps=1)
    env.reset(seed=0)
    model = BrachiatorDynamics(plant.params.subsystem(1))
    for a in _actions(env, 50):
        x = env.state.copy()
        env.step(a)
        np.testing.assert_array_equal(
            model.step(x[None], env.action_to_command(a)[None], 0.01, "rk4")[0], env.state
        )
    assert replace(plant, delay_steps=0).is_rigid_body


def test_baseline_trains_on_a_plant_spec():
    """``brachiation baseline --plant SPEC``: the config holds the resolved spec and the task env
    runs that plant (a mass change with it is refused)."""
    from agents.baselines.tasks import make_task_env, task_spec
    from experiments import baseline
    from experiments.cli import build_parser

    args = build_parser().parse_args(
        ["baseline", "--plant", '{"link1.coulomb": 0.03}', "--task", "brachiation-1", "--seed", "0"]
    )
    run = baseline.from_args(args)
    cfg = run.runs[0]
    assert cfg.model == "true" and cfg.plant == Plant.from_spec({"link1.coulomb": 0.03}).spec()
    env = make_task_env(task_spec("brachiation", 1), plant=cfg.plant)
    assert env.unwrapped.plant == Plant.from_spec({"link1.coulomb": 0.03})
    with pytest.raises(ValueError, match="plant spec replaces"):
        make_task_env(task_spec("brachiation", 1), mass_change=-0.1, plant=cfg.plant)


def test_plant_path_that_cannot_be_looked_at_is_a_value_error():
    """A 5000-character or NUL-holding ``plant`` is refused as a ValueError, not an OSError."""
    import gymnasium as gym

    from brachiation_env.constants import ENV_ID
    from brachiation_env.plant import resolve_plant

    with pytest.raises(ValueError, match="plant: cannot look at the file"):
        resolve_plant("x" * 5000)
    with pytest.raises(ValueError, match="no file 'a\\\\x00b'"):
        resolve_plant("a\x00b")
    with pytest.raises(ValueError, match="File name too long"):
        gym.make(ENV_ID, plant="x" * 5000)


def test_a_spec_nested_deeper_than_json_recurses_is_a_value_error(tmp_path):
    """JSON nested deeper than Python's decoder recurses (inline or in a file) is refused as a
    ValueError naming the cause, like any other bad spec (it raised RecursionError), also
    through ``gym.make``; no spec is nested more than a few levels."""
    import gymnasium as gym

    deep_file = tmp_path / "deep.json"
    deep_file.write_text("[" * 5000 + "]" * 5000)
    deep_inline = '{"a":' * 5000 + "1" + "}" * 5000
    for value in (str(deep_file), deep_inline):
        with pytest.raises(ValueError, match="is nested too deeply to be read"):
            resolve_plant(value)
    with pytest.raises(ValueError, match="is nested too deeply to be read"):
        gym.make("brachiation_env/VSABrachiator-v0", plant=str(deep_file))
