"""Tests of the Gymnasium environments ``brachiation_env/VSABrachiator(Nominal)-v0``.

Contract tests parametrised over both registered ids, then the env's documented behaviour
(class docstring of :class:`brachiation_env.env.BrachiationEnv`, SPEC §5-§7): kwargs, action
mapping, reset options, grasping, reward = −J term by term, truncation, determinism,
pickling, rendering, the plant step against the reference integrators
(:mod:`agents.control.discretisation`), the step-size stability rule and the state bound.
"""

from __future__ import annotations

import math
import pickle
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
from helpers import near_target_state

import brachiation_env
from agents.control import discretisation
from brachiation_env import costs, dynamics, hybrid, integrators
from brachiation_env.costs import CostWeights
from brachiation_env.dynamics import gripper_position
from brachiation_env.env import (
    CONDITIONAL_INFO_KEYS,
    DIVERGENCE_PENALTY,
    INFO_KEYS,
    STATE_BOUND,
    BrachiationEnv,
)
from brachiation_env.params import (
    TABLE1_LINK2,
    TABLE1_NOMINAL_LINK1,
    TABLE1_TRUE_LINK1,
    link1_with_mass_change,
    min_mass_change,
    true_params,
)
from brachiation_env.vector import BrachiationVectorEnv

ZERO3 = np.zeros(3)

ENV_IDS = [brachiation_env.ENV_ID, brachiation_env.NOMINAL_ENV_ID]
ENV_ID_NAMES = ["true", "nominal"]
#: Registered Δm of each id (the true plant: Table 1's right column, SPEC §2.1).
MASS_CHANGE = {brachiation_env.ENV_ID: -0.15, brachiation_env.NOMINAL_ENV_ID: 0.0}
#: The command box of the paper (Sect. 3): u1 in [−π/2, π/2], u2 in [0, π/2].
U_LOW = np.array([-math.pi / 2, 0.0])
U_HIGH = np.array([math.pi / 2, math.pi / 2])
#: Warnings that gym.make's passive checker emits for the documented unbounded observation box.
UNBOUNDED_OBS_WARNINGS = ("minimum value is -infinity", "maximum value is infinity")

parametrize_ids = pytest.mark.parametrize("env_id", ENV_IDS, ids=ENV_ID_NAMES)


def make(env_id: str = brachiation_env.ENV_ID, **kwargs) -> gym.Env:
    """``gym.make`` with the standard wrappers (order enforcing, passive checker, time limit)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")
        return gym.make(env_id, **kwargs)


def sub_params(env_id: str, subsystem: int, damping: str = "per_link"):
    """Subsystem parameters built independently of the env."""
    return true_params(MASS_CHANGE[env_id]).subsystem(subsystem, damping)


def on_bar_state(interval: float, robot, rng: np.random.Generator | None = None) -> np.ndarray:
    """State with the free gripper exactly on the bar ``interval`` ahead (SPEC §6 posture)."""
    x = np.zeros(8)
    x[:2] = hybrid.target_posture(interval, robot)
    if rng is not None:  # small velocities and motor states
        x[2:4] = rng.normal(0.0, 0.05, 2)
        x[4] = rng.uniform(-0.5, 0.5)
        x[5] = rng.uniform(0.0, 1.0)
    return x


def action(u1: float = 0.0, u2: float = 0.0, grasp: float | None = -1.0) -> np.ndarray:
    a = [u1, u2] if grasp is None else [u1, u2, grasp]
    return np.array(a, dtype=np.float32)


def command(a: np.ndarray) -> np.ndarray:
    """Independent reference of the documented action mapping (clip, then affine)."""
    a = np.clip(np.asarray(a[:2], dtype=np.float64), -1.0, 1.0)
    return U_LOW + 0.5 * (a + 1.0) * (U_HIGH - U_LOW)


def random_state(rng: np.random.Generator) -> np.ndarray:
    x = np.empty(8)
    x[0] = rng.uniform(-1.0, 1.0)
    x[1] = rng.uniform(-2.5, 2.5)
    x[2:4] = rng.normal(0.0, 2.0, 2)
    x[4] = rng.uniform(-1.5, 1.5)
    x[5] = rng.uniform(0.0, 1.5)
    x[6:8] = rng.normal(0.0, 3.0, 2)
    return x


# --- environment checkers ----------------------------------------------------------------------


@parametrize_ids
@pytest.mark.parametrize(
    "kwargs", [{}, {"grasp": "auto"}, {"render_mode": "rgb_array"}], ids=["default", "auto", "rgb"]
)
def test_gymnasium_check_env(env_id, kwargs):
    from gymnasium.utils.env_checker import check_env

    env = make(env_id, **kwargs)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    others = [
        str(w.message)
        for w in caught
        if not any(s in str(w.message) for s in UNBOUNDED_OBS_WARNINGS)
    ]
    assert others == []
    env.close()


@parametrize_ids
@pytest.mark.parametrize("kwargs", [{}, {"grasp": "auto"}], ids=["default", "auto"])
def test_sb3_check_env(env_id, kwargs):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = make(env_id, **kwargs)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_checker.check_env(env, warn=True)
    others = [
        str(w.message)
        for w in caught
        if not any(s in str(w.message) for s in UNBOUNDED_OBS_WARNINGS)
    ]
    assert others == []
    env.close()


@parametrize_ids
def test_registration(env_id):
    spec = gym.spec(env_id)
    assert spec.entry_point == "brachiation_env.env:BrachiationEnv"
    assert spec.max_episode_steps == 1000  # default time_limit 10 s / dt 0.01 s
    env = make(env_id)
    u = env.unwrapped
    assert isinstance(u, BrachiationEnv)
    assert u.max_steps == spec.max_episode_steps
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    assert env.observation_space.shape == (11,)
    assert u.mass_change == MASS_CHANGE[env_id]


def test_registered_parameters_are_table1():
    """Table 1: the true plant's link 1 is the right column, the nominal's the left."""
    true_env, nominal_env = make(ENV_IDS[0]).unwrapped, make(ENV_IDS[1]).unwrapped
    assert true_env.params.robot.link1 == TABLE1_TRUE_LINK1
    assert nominal_env.params.robot.link1 == TABLE1_NOMINAL_LINK1
    assert true_env.params.robot.link2 == nominal_env.params.robot.link2 == TABLE1_LINK2


# --- make kwargs -------------------------------------------------------------------------------

KWARG_CASES = [
    ({"mass_change": -0.20}, lambda u: u.params.robot.link1 == link1_with_mass_change(-0.20)),
    ({"mass_change": 0.30}, lambda u: math.isclose(u.params.robot.link1.mass, 1.69, rel_tol=1e-12)),
    (
        {"bars": (0.30, 0.35)},
        lambda u: [p.interval for p in u.phases] == [0.30, 0.35] and u.bars == (0.30, 0.35),
    ),
    ({"bars": [0.5]}, lambda u: len(u.phases) == 1 and u.phases[0].kind == "swing-up"),
    ({"dt": 0.02}, lambda u: u.dt == 0.02 and u.max_steps == 1000),  # 1000 steps whatever dt
    ({"integrator": "euler"}, lambda u: u.integrator == "euler"),
    ({"substeps": 5}, lambda u: u.substeps == 5),
    ({"grasp": "auto"}, lambda u: u.grasp_mode == "auto" and u.action_space.shape == (2,)),
    (
        {"grasp": "commanded"},
        lambda u: u.grasp_mode == "commanded" and u.action_space.shape == (3,),
    ),
    ({"reseat": False}, lambda u: u.reseat is False),
    (
        {"damping": "per_joint"},
        lambda u: (
            u._sub_params[2].robot.link1.damping == TABLE1_NOMINAL_LINK1.damping
            and u._sub_params[2].robot.link2.damping == TABLE1_LINK2.damping
        ),
    ),
    (
        {"damping": "per_link"},
        lambda u: u._sub_params[2].robot.link1.damping == TABLE1_LINK2.damping,
    ),
    ({"cost_weights": {"tension": 0.5}}, lambda u: u.cost_weights == CostWeights(tension=0.5)),
    (
        {"cost_weights": CostWeights(terminal=(1.0, 2.0, 3.0, 4.0))},
        lambda u: u.cost_weights.terminal == (1.0, 2.0, 3.0, 4.0),
    ),
    ({"cost_weights": None}, lambda u: u.cost_weights == CostWeights()),
    ({"grasp_tolerance": 0.01}, lambda u: u.grasp_tolerance == 0.01),
    ({"time_limit": 2.0}, lambda u: u.time_limit == 2.0 and u.max_steps == 200),
    ({"render_mode": "rgb_array"}, lambda u: u.render_mode == "rgb_array"),
    ({"render_mode": None}, lambda u: u.render_mode is None),
    # numpy scalars and arrays of the right kind are accepted
    ({"reseat": np.bool_(False)}, lambda u: u.reseat is False),
    ({"substeps": np.int64(3)}, lambda u: u.substeps == 3 and type(u.substeps) is int),
    ({"mass_change": np.float64(-0.2)}, lambda u: u.mass_change == -0.2),
    ({"bars": np.array([0.3, 0.35])}, lambda u: u.bars == (0.3, 0.35)),
    ({"time_limit": 2}, lambda u: u.max_steps == 200),
    # the largest stable substeps: 0.5·2.785/25 = 0.0557 s (RK4), 0.5·1/25 = 0.02 s (Euler)
    ({"dt": 0.1, "substeps": 2}, lambda u: u.dt / u.substeps == 0.05),
    ({"dt": 0.1, "substeps": 5, "integrator": "euler"}, lambda u: u.dt / u.substeps == 0.02),
    ({"dt": 0.02, "substeps": 1, "integrator": "euler"}, lambda u: u.substeps == 1),
]


@pytest.mark.parametrize(
    ("kwargs", "check"),
    KWARG_CASES,
    ids=[",".join(f"{k}={v!r}" for k, v in c[0].items()) for c in KWARG_CASES],
)
def test_make_kwargs(kwargs, check):
    env = make(brachiation_env.ENV_ID, **kwargs)
    assert check(env.unwrapped)
    env.reset(seed=0)
    n = env.action_space.shape[0]
    env.step(np.zeros(n, dtype=np.float32))
    env.close()


def test_make_kwargs_change_behaviour():
    """The physics kwargs reach the plant: different values give different trajectories."""
    a = action(0.7, 0.3)

    def one_step(**kwargs):
        env = make(brachiation_env.ENV_ID, **kwargs)
        env.reset(seed=0, options={"state": [0.3, 0.4, 0.5, -0.2, 0.1, 0.4, 0.0, 0.0]})
        obs = env.step(a)[0]
        env.close()
        return obs

    base = one_step()
    for kwargs in ({"mass_change": 0.1}, {"dt": 0.02}, {"integrator": "euler"}, {"substeps": 1}):
        assert not np.array_equal(one_step(**kwargs), base), kwargs


def test_mass_change_bound_is_where_the_inertia_vanishes():
    """Δm* = −I m / (I + m (l1 − lc)²) = −0.0297·1.39 / (0.0297 + 1.39·0.098²) = −0.958965 kg
    (Table 1, hand computation): just above it the env builds a link 1 with a tiny positive
    inertia, at and below it the env refuses with that bound in the message."""
    dm_star = -0.0297 * 1.39 / (0.0297 + 1.39 * 0.098**2)
    assert dm_star == pytest.approx(-0.958965, abs=1e-6)
    assert min_mass_change() == pytest.approx(dm_star, rel=1e-12)
    link = BrachiationEnv(mass_change=dm_star + 1e-6).params.robot.link1
    assert 0.0 < link.inertia < 1e-6 and link.mass == pytest.approx(1.39 + dm_star, abs=2e-6)
    for dm in (dm_star, dm_star - 1e-6, -1.0, -1.2):
        with pytest.raises(ValueError, match=r"non-positive inertia.*must exceed -0\.95896 kg"):
            BrachiationEnv(mass_change=dm)


@pytest.mark.parametrize("env_id", ENV_IDS, ids=ENV_ID_NAMES)
def test_unknown_keyword_raises_type_error(env_id):
    with pytest.raises(TypeError, match="frobnicate"):
        gym.make(env_id, frobnicate=3)
    with pytest.raises(TypeError, match=re.escape("['mas_change']")):
        BrachiationEnv(mas_change=-0.15)


#: Bad keyword values: the exception and a pattern naming the value (and, for ranges, the
#: bound). Wrong types raise TypeError, wrong values of the right type ValueError.
BAD_KWARGS = [
    # mass_change: the point-mass rule's real bound, −I m / (I + m (l1 − lc)²) = −0.95896 kg
    ({"mass_change": -1.39}, ValueError, r"-1\.39 kg .*must exceed -0\.95896 kg"),
    ({"mass_change": -0.96}, ValueError, r"-0\.96 kg .*inertia.*must exceed -0\.95896 kg"),
    ({"mass_change": float("nan")}, ValueError, "finite"),
    ({"mass_change": "0.1"}, TypeError, r"mass_change must be a real number, got '0\.1' \(str\)"),
    ({"mass_change": True}, TypeError, r"mass_change .* got True \(bool\)"),
    ({"plant": 3}, TypeError, r"plant must be a Plant, a spec dict.*got int"),
    ({"plant": {"link1.inertia": 0.0}}, ValueError, r"'link1\.inertia': must be > 0"),
    ({"plant": {"base": "nominal"}, "mass_change": -0.1}, ValueError, "put 'mass_change' inside"),
    # bars
    ({"bars": ()}, ValueError, re.escape("got ()")),
    ({"bars": (0.4, 1.0)}, ValueError, re.escape("(0.4, 1.0)")),
    ({"bars": (0.4, -0.1)}, ValueError, "bars must be"),
    # a bar at 0 m is outside the open interval (0, l1 + l2) of the Arguments table
    ({"bars": (0.4, 0.0)}, ValueError, re.escape("(0, ") + r".*got \(0\.4, 0\.0\)"),
    ({"bars": 0.4}, TypeError, r"bars must be a list, tuple or 1-D array .*got 0\.4 \(float\)"),
    ({"bars": "0.4"}, TypeError, r"got '0\.4' \(str\)"),
    ({"bars": (0.4, "0.42")}, TypeError, r"bars\[1\] must be a real number, got '0\.42'"),
    ({"bars": [True]}, TypeError, r"bars\[0\] .* got True \(bool\)"),
    # dt
    ({"dt": 0.0}, ValueError, "dt must be"),
    ({"dt": float("inf")}, ValueError, "dt must be"),
    ({"dt": 0.2}, ValueError, r"dt must be in \[0\.0001, 0\.1\] s, got 0\.2"),
    ({"dt": 1e-320}, ValueError, r"dt must be in \[0\.0001, 0\.1\] s, got 1e-320"),
    ({"time_limit": 1e300}, ValueError, r"time_limit must be in \[dt, 3600\] s"),
    ({"cost_weights": {"a": 1}}, TypeError, r"cost_weights: unknown key\(s\) \[.a.\]"),
    ({"dt": "0.01"}, TypeError, r"dt must be a real number, got '0\.01' \(str\)"),
    ({"dt": True}, TypeError, r"dt .* got True \(bool\)"),
    # integrator
    ({"integrator": "rk45"}, ValueError, "'rk45'"),
    ({"integrator": 4}, TypeError, r"integrator must be a str, one of \('rk4', 'euler'\), got 4"),
    # substeps
    ({"substeps": 0}, ValueError, "substeps must be"),
    ({"substeps": 1.5}, TypeError, r"substeps must be an int >= 1, got 1\.5 \(float\)"),
    ({"substeps": True}, TypeError, r"got True \(bool\)"),
    ({"substeps": "2"}, TypeError, r"got '2' \(str\)"),
    ({"substeps": np.float64(2.0)}, TypeError, r"got np\.float64\(2\.0\) \(float64\)"),
    # grasp, reseat, damping
    ({"grasp": "sometimes"}, ValueError, "'sometimes'"),
    ({"grasp": None}, TypeError, r"grasp must be a str.*got None"),
    ({"reseat": "False"}, TypeError, r"reseat must be a bool, got 'False' \(str\)"),
    ({"reseat": 0}, TypeError, r"reseat must be a bool, got 0 \(int\)"),
    ({"reseat": None}, TypeError, r"reseat must be a bool, got None"),
    ({"damping": "per_bar"}, ValueError, "'per_bar'"),
    ({"damping": 1}, TypeError, r"damping must be a str.*got 1 \(int\)"),
    # cost_weights
    ({"cost_weights": 3}, TypeError, "int"),
    ({"cost_weights": {"effrt": (1, 1)}}, TypeError, "effrt"),
    ({"cost_weights": {"tension": -1.0}}, ValueError, "tension"),
    # grasp_tolerance, time_limit, render_mode
    ({"grasp_tolerance": 0.0}, ValueError, "grasp_tolerance"),
    ({"grasp_tolerance": "0.04"}, TypeError, r"grasp_tolerance must be a real number, got '0\.04'"),
    ({"time_limit": 0.001}, ValueError, "time_limit"),
    ({"time_limit": "2"}, TypeError, r"time_limit must be a real number, got '2' \(str\)"),
    ({"render_mode": "ascii"}, ValueError, "'ascii'"),
    ({"render_mode": 1}, TypeError, r"render_mode must be a str.*got 1 \(int\)"),
    # unstable substeps h = dt/substeps: h·25 rad/s must stay <= 0.5·2.785 (RK4), 0.5 (Euler)
    (
        {"dt": 0.1, "substeps": 1, "integrator": "euler"},
        ValueError,
        r"0\.1/1 = 0\.1 s per substep .*'euler'.*2\.5 exceeds 0\.5 .*<= 0\.02 s.*substeps >= 5",
    ),
    (
        {"dt": 0.07, "substeps": 1, "integrator": "euler"},
        ValueError,
        r"0\.07 s per substep .*1\.75 exceeds 0\.5 .*<= 0\.02 s, e\.g\. substeps >= 4",
    ),
    ({"dt": 0.1, "substeps": 4, "integrator": "euler"}, ValueError, r"0\.025 s per substep"),
    ({"dt": 0.021, "integrator": "euler", "substeps": 1}, ValueError, r"0\.021 s .*<= 0\.02 s"),
    (
        {"dt": 0.1, "substeps": 1, "integrator": "rk4"},
        ValueError,
        r"0\.1 s per substep .*'rk4'.*2\.5 exceeds 1\.393 .*<= 0\.05571 s.*substeps >= 2",
    ),
    ({"dt": 0.06, "substeps": 1}, ValueError, r"0\.06 s per substep .*<= 0\.05571 s"),
]


@pytest.mark.filterwarnings("ignore:.*not in the possible render_modes")
@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    BAD_KWARGS,
    ids=[",".join(f"{k}={v!r}" for k, v in c[0].items()) for c in BAD_KWARGS],
)
def test_bad_kwargs(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        BrachiationEnv(**kwargs)
    if not isinstance(kwargs.get("render_mode", ""), str):
        return  # gymnasium.make itself calls render_mode.endswith() before the env sees it
    with pytest.raises(exc, match=match):
        gym.make(brachiation_env.ENV_ID, **kwargs)


# --- public attributes and observation ---------------------------------------------------------


@parametrize_ids
def test_public_attributes_and_observation(env_id, rng):
    env = make(env_id)
    u = env.unwrapped
    obs, info = env.reset(seed=1)
    assert u.state.shape == (8,) and u.state.dtype == np.float64
    assert u.dt == 0.01
    assert u.phase == 0 and isinstance(u.phase, int)
    np.testing.assert_array_equal(obs[:8], u.state)
    assert set(info) >= {
        "phase",
        "subsystem",
        "time",
        "gripper_position",
        "distance_to_bar",
        "grasp",
        "cost_terms",
    }
    for _ in range(5):
        obs, _, _, _, info = env.step(env.action_space.sample())
        np.testing.assert_array_equal(obs[:8], u.state)
        robot = u.subsystem_params.robot
        r = dynamics.gripper_position(u.state[:2], robot)
        np.testing.assert_allclose(obs[8:10], [0.40 - r[0], -r[1]], rtol=0, atol=1e-14)
        np.testing.assert_allclose(info["gripper_position"], r, rtol=0, atol=1e-14)
        assert info["distance_to_bar"] == pytest.approx(math.hypot(r[0] - 0.40, r[1]), abs=1e-14)
        assert obs[10] == 0.0
    assert u.time == pytest.approx(0.05, abs=1e-15)
    # phase fraction: phase / (number of phases − 1)
    obs, _ = env.reset(options={"phase": 1})
    assert obs[10] == 0.5 and u.phase == 1
    obs, _ = env.reset(options={"phase": 2})
    assert obs[10] == 1.0
    env.close()


@parametrize_ids
def test_reset_and_step_info_have_the_documented_keys(env_id, rng):
    """reset's and step's info hold exactly INFO_KEYS (+ the documented conditional keys when
    they apply); terminal_cost after reset is φ of the start state (costs module reference)."""
    env = make(env_id)
    _, info = env.reset(seed=0)
    assert set(info) == set(INFO_KEYS)
    assert info["grasp"] == "none" and info["cost_terms"] == {} and info["time"] == 0.0
    phi = costs.target_cost_terms(
        np.zeros(8), [0.40, 0, 0, 0], CostWeights().terminal, sub_params(env_id, 1).robot
    )
    assert info["terminal_cost"] == pytest.approx(
        float(phi["position"] + phi["velocity"]), rel=1e-12
    )
    assert info["terminal_cost"] > 1e3  # the gripper hangs ~1 m from the bar, QT = 1e4
    x = random_state(rng)
    _, info = env.reset(options={"phase": 1, "state": x})
    phi = costs.target_cost_terms(
        x, [0.42, 0, 0, 0], CostWeights().terminal, sub_params(env_id, 2).robot
    )
    assert info["terminal_cost"] == pytest.approx(
        float(phi["position"] + phi["velocity"]), rel=1e-12
    )
    _, _, _, _, info = env.step(action())
    assert set(info) == set(INFO_KEYS)
    _, _, _, _, info = env.step(action(grasp=1.0))  # far from the bar: a missed grasp
    assert set(info) == set(INFO_KEYS) | {"grasp_distance"}
    env.reset(options={"state": on_bar_state(0.40, sub_params(env_id, 1).robot)})
    _, _, _, _, info = env.step(action(grasp=1.0))  # an intermediate grasp
    assert info["grasp"] == "success"
    assert set(info) == set(INFO_KEYS) | {"grasp_distance", "pre_grasp_state"}
    assert set(CONDITIONAL_INFO_KEYS).isdisjoint(INFO_KEYS)


def test_docstring_info_section_lists_every_key():
    doc = BrachiationEnv.__doc__
    section = doc[doc.index("## Info") : doc.index("## Grasping")]
    for key in INFO_KEYS + CONDITIONAL_INFO_KEYS:
        assert key in section, key


# --- action mapping ------------------------------------------------------------------------------


def test_action_to_command_mapping():
    u = make().unwrapped
    np.testing.assert_allclose(u.action_to_command(action(-1, -1)), U_LOW, rtol=0, atol=1e-15)
    np.testing.assert_allclose(u.action_to_command(action(1, 1)), U_HIGH, rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        u.action_to_command(action(0, 0)), (U_LOW + U_HIGH) / 2, rtol=0, atol=1e-15
    )
    np.testing.assert_allclose(
        u.action_to_command(action(7, -3)), [U_HIGH[0], U_LOW[1]], rtol=0, atol=1e-15
    )
    np.testing.assert_allclose(
        u.action_to_command(action(-1e9, 2)), [U_LOW[0], U_HIGH[1]], rtol=0, atol=1e-15
    )
    for a in ([0.3, -0.6], [-0.9, 0.1]):
        np.testing.assert_allclose(u.action_to_command(np.array(a)), command(a), rtol=0, atol=1e-15)
        back = u.command_to_action(u.action_to_command(np.array(a)))
        np.testing.assert_allclose(back[:2], a, rtol=0, atol=1e-6)  # float32
        assert back[2] == -1.0


@pytest.mark.parametrize(
    ("a", "u_expected"),
    [
        ((-1, -1), U_LOW),
        ((1, 1), U_HIGH),
        ((-1, 1), (U_LOW[0], U_HIGH[1])),
        ((5.0, -7.0), (U_HIGH[0], U_LOW[1])),  # clipped
        ((-2.0, 1.5), (U_LOW[0], U_HIGH[1])),  # clipped
    ],
    ids=["low", "high", "mixed", "clip-out", "clip-out2"],
)
def test_action_mapping_reaches_the_plant(a, u_expected, rng):
    """Stepping with action a equals the RK4 reference with the mapped command; the effort
    term is R1·u²·dt (SPEC §7) with that command."""
    env = make()
    x0 = random_state(rng)
    env.reset(options={"state": x0})
    _, reward, _, _, info = env.step(action(*a))
    params = sub_params(brachiation_env.ENV_ID, 1)
    ref = discretisation.rk4(lambda x, u: dynamics.f(x, u, params), 0.01, 2)(
        x0, np.asarray(u_expected, float)
    )
    np.testing.assert_allclose(env.unwrapped.state, ref, rtol=1e-12, atol=1e-12)
    effort = 1e-4 * float(np.sum(np.square(u_expected))) * 0.01
    assert info["cost_terms"]["effort"] == pytest.approx(effort, rel=1e-12)


NONFINITE_ACTIONS = [
    [np.nan, 0.0, 0.0],
    [0.0, np.inf, 0.0],
    [0.0, 0.0, np.nan],
    [-np.inf, 0.0, -1.0],
]


@pytest.mark.parametrize("bad", NONFINITE_ACTIONS, ids=["nan-u1", "inf-u2", "nan-grasp", "-inf-u1"])
def test_nonfinite_action_raises_and_leaves_state(bad, rng):
    env = make()
    env.reset(options={"state": random_state(rng)})
    env.step(action(0.2, 0.3))
    u = env.unwrapped
    before = (u.state.copy(), u.time, u.steps, u.phase)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array(bad, dtype=np.float32))
    np.testing.assert_array_equal(u.state, before[0])
    assert (u.time, u.steps, u.phase) == before[1:]
    # the env is still usable and behaves as if the bad call never happened
    twin = make()
    twin.reset()
    twin.unwrapped.state = before[0].copy()
    twin.unwrapped.time, twin.unwrapped.steps = before[1], before[2]
    np.testing.assert_array_equal(env.step(action(0.1))[0], twin.step(action(0.1))[0])


def test_large_finite_action_is_clipped_not_rejected():
    """Documented: entries outside [−1, 1] are clipped; only non-finite actions raise. A float64
    action of large *finite* entries must behave like the clipped one."""
    env, ref = make(), make()
    x0 = [0.3, 0.4, 0.5, -0.2, 0.1, 0.4, 0.0, 0.0]
    env.reset(options={"state": x0})
    ref.reset(options={"state": x0})
    big = np.array([1e308, 1e308, -1e308])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an overflowing reduction is the bug
        obs = env.step(big)[0]
    np.testing.assert_array_equal(obs, ref.step(np.array([1.0, 1.0, -1.0]))[0])


@pytest.mark.parametrize(
    ("grasp", "shape"),
    [
        ("commanded", (2,)),
        ("commanded", (4,)),
        ("commanded", (1, 3)),
        ("commanded", ()),
        ("auto", (3,)),
        ("auto", (2, 1)),
    ],
    ids=["cmd-2", "cmd-4", "cmd-1x3", "cmd-scalar", "auto-3", "auto-2x1"],
)
def test_wrong_action_shape_raises(grasp, shape):
    env = make(grasp=grasp)
    env.reset()
    u = env.unwrapped
    before = u.state.copy()
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(shape, dtype=np.float32))
    np.testing.assert_array_equal(u.state, before)
    assert u.steps == 0


# --- reset options -----------------------------------------------------------------------------


@parametrize_ids
def test_reset_default_start_states(env_id):
    """Phase 0: suspended posture (all zeros); phase j ≥ 1: the ideal grasp posture on the
    previous bar mapped by Δ, i.e. the free gripper exactly at (−interval_prev, 0) (SPEC §6)."""
    env = make(env_id)
    u = env.unwrapped
    obs, info = env.reset(seed=3)
    np.testing.assert_array_equal(u.state, np.zeros(8))
    assert info["phase"] == 0 and info["subsystem"] == 1
    for j, prev in [(1, 0.40), (2, 0.42)]:
        obs, info = env.reset(options={"phase": j})
        assert u.phase == j and info["phase"] == j
        assert info["subsystem"] == (2 if j == 1 else 1)
        robot_before = sub_params(env_id, 1 if j == 1 else 2).robot
        np.testing.assert_allclose(
            u.state, hybrid.grasp_posture_state(prev, robot_before), rtol=0, atol=0
        )
        np.testing.assert_array_equal(u.state[2:], 0.0)
        robot_now = sub_params(env_id, info["subsystem"]).robot
        np.testing.assert_allclose(
            dynamics.gripper_position(u.state[:2], robot_now), [-prev, 0.0], rtol=0, atol=1e-12
        )
        np.testing.assert_allclose(info["gripper_position"], [-prev, 0.0], rtol=0, atol=1e-12)
        # world position of the free gripper is the previous bar
        np.testing.assert_allclose(
            info["gripper_world"], [hybrid.bar_positions(u.bars)[j - 1], 0.0], atol=1e-12
        )
        np.testing.assert_array_equal(obs[:8], u.state)
        assert u.time == 0.0 and u.steps == 0


def test_reset_default_start_custom_bars():
    env = make(bars=(0.3, 0.5, 0.35, 0.45))
    for j, prev in enumerate((0.3, 0.5, 0.35), start=1):
        _, info = env.reset(options={"phase": j})
        np.testing.assert_allclose(info["gripper_position"], [-prev, 0.0], rtol=0, atol=1e-12)
        assert info["subsystem"] == (2 if j % 2 else 1)


@parametrize_ids
def test_reset_options_phase_and_state(env_id, rng):
    env = make(env_id)
    u = env.unwrapped
    for j in (0, 1, 2, np.int64(1)):
        x = random_state(rng)
        given = x.copy()
        obs, info = env.reset(options={"phase": j, "state": x})
        assert u.phase == j and info["phase"] == j
        np.testing.assert_array_equal(u.state, given)
        np.testing.assert_array_equal(obs[:8], given)
        x[:] = 99.0  # the env keeps its own copy
        np.testing.assert_array_equal(u.state, given)
    obs, _ = env.reset(options={"state": [0.1] * 8})  # a list works, phase defaults to 0
    assert u.phase == 0
    np.testing.assert_array_equal(obs[:8], 0.1)
    env.reset(options={"phase": 1, "state": None})  # None means the default start
    np.testing.assert_array_equal(u.state, u.default_start_state(1))
    # a reset after steps clears time and step count
    env.step(action())
    env.reset()
    assert u.time == 0.0 and u.steps == 0


BAD_OPTIONS = [
    ({"phse": 1}, "phse"),
    ({"phase": 1, "seed": 3}, "seed"),
    ({"phase": 3}, "got 3"),
    ({"phase": -1}, "got -1"),
    ({"phase": True}, "got True"),
    ({"phase": 1.0}, "got 1.0"),
    ({"phase": "1"}, "got '1'"),
    ({"state": np.zeros(7)}, re.escape(repr(np.zeros(7)))),
    ({"state": np.zeros((2, 8))}, "8 finite floats"),
    ({"state": [0.0] * 7 + [float("nan")]}, re.escape(repr([0.0] * 7 + [float("nan")]))),
    ({"state": [0.0] * 7 + [float("inf")]}, "inf"),
    ([("phase", 1)], re.escape("[('phase', 1)]")),
    ("phase", "'phase'"),
]


@pytest.mark.parametrize(
    ("options", "match"),
    BAD_OPTIONS,
    ids=[
        "typo",
        "extra-key",
        "phase-too-big",
        "phase-neg",
        "phase-bool",
        "phase-float",
        "phase-str",
        "state-7",
        "state-2x8",
        "state-nan",
        "state-inf",
        "list",
        "str",
    ],
)
@parametrize_ids
def test_reset_bad_options(env_id, options, match):
    env = make(env_id)
    with pytest.raises(ValueError, match=match):
        env.reset(options=options)


# --- grasping ------------------------------------------------------------------------------------


@parametrize_ids
@pytest.mark.parametrize("phase", [0, 1], ids=["sub1to2", "sub2to1"])
@pytest.mark.parametrize("reseat", [True, False], ids=["reseat", "no-reseat"])
def test_commanded_grasp_success(env_id, phase, reseat, rng):
    """Gripper on the bar, commanded grasp: phase advances, Δ applied, via terms in info."""
    bars = (0.40, 0.42, 0.46)
    interval = bars[phase]
    sub_before, sub_after = (1, 2) if phase % 2 == 0 else (2, 1)
    robot_before, robot_after = (
        sub_params(env_id, sub_before).robot,
        sub_params(env_id, sub_after).robot,
    )
    x0 = on_bar_state(interval, robot_before, rng)
    a = rng.uniform(-1, 1, 2)

    ref = make(env_id, reseat=reseat)  # same step without a grasp: the pre-grasp state x(T_j⁻)
    ref.reset(options={"phase": phase, "state": x0})
    ref.step(action(*a, grasp=-1.0))
    x_minus = ref.unwrapped.state.copy()

    env = make(env_id, reseat=reseat)
    env.reset(options={"phase": phase, "state": x0})
    obs, reward, terminated, truncated, info = env.step(action(*a, grasp=1.0))
    u = env.unwrapped
    assert info["grasp"] == "success"
    assert info["grasp_distance"] <= 0.04
    assert not terminated and not truncated
    assert u.phase == phase + 1 and info["phase"] == phase + 1
    assert info["subsystem"] == sub_after
    x_pre = hybrid.reseat(x_minus, interval, robot_before) if reseat else x_minus
    np.testing.assert_allclose(u.state, hybrid.transition(x_pre), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(obs[:8], u.state)
    r_new = dynamics.gripper_position(u.state[:2], robot_after)
    if reseat:  # new frame's free gripper exactly at the old pivot (−interval, 0)
        np.testing.assert_allclose(r_new, [-interval, 0.0], rtol=0, atol=1e-12)
    else:  # plain re-labelling: the new origin is the old gripper, the gripper the old pivot
        np.testing.assert_allclose(
            r_new, -dynamics.gripper_position(x_minus[:2], robot_before), rtol=0, atol=1e-12
        )
    np.testing.assert_allclose(info["gripper_position"], r_new, rtol=0, atol=1e-14)
    if reseat:
        np.testing.assert_allclose(
            info["gripper_world"], [hybrid.bar_positions(bars)[phase], 0.0], atol=1e-12
        )
    # via-point cost ψ_{j+1} with the pre-transition kinematics and weights (SPEC §7)
    terms = info["cost_terms"]
    via = f"via{phase + 1}"
    assert set(terms) == {"effort", "tension", f"{via}_position", f"{via}_velocity"}
    expect = costs.target_cost_terms(
        x_minus, costs.target_vector(interval), CostWeights().via_weights, robot_before
    )
    assert terms[f"{via}_position"] == pytest.approx(
        float(expect["position"]), rel=1e-12, abs=1e-18
    )
    assert terms[f"{via}_velocity"] == pytest.approx(
        float(expect["velocity"]), rel=1e-12, abs=1e-18
    )
    assert reward == pytest.approx(-sum(terms.values()), rel=1e-15)
    # continuing in the new phase works and targets the next bar
    obs, *_ = env.step(action())
    r = dynamics.gripper_position(u.state[:2], robot_after)
    np.testing.assert_allclose(obs[8:10], [bars[phase + 1] - r[0], -r[1]], atol=1e-14)


def test_via_weights_override():
    env = make(cost_weights={"via": (1.0, 2.0, 3.0, 4.0)})
    robot = sub_params(brachiation_env.ENV_ID, 1).robot
    env.reset(options={"state": on_bar_state(0.40, robot)})
    ref = make()
    ref.reset(options={"state": on_bar_state(0.40, robot)})
    ref.step(action())
    _, _, _, _, info = env.step(action(grasp=1.0))
    expect = costs.target_cost_terms(
        ref.unwrapped.state, [0.40, 0, 0, 0], (1.0, 2.0, 3.0, 4.0), robot
    )
    assert info["cost_terms"]["via1_position"] == pytest.approx(
        float(expect["position"]), rel=1e-12, abs=1e-18
    )
    assert info["cost_terms"]["via1_velocity"] == pytest.approx(
        float(expect["velocity"]), rel=1e-12, abs=1e-18
    )


@parametrize_ids
def test_missed_grasp(env_id):
    """From the suspended posture the gripper is ~0.98 m from the bar: missed, phase stays."""
    env, ref = make(env_id), make(env_id)
    env.reset()
    ref.reset()
    obs, reward, terminated, truncated, info = env.step(action(0.5, 0.5, grasp=1.0))
    obs_ref, reward_ref, *_, info_ref = ref.step(action(0.5, 0.5, grasp=-1.0))
    assert info["grasp"] == "missed" and info_ref["grasp"] == "none"
    assert info["grasp_distance"] > 0.9
    assert env.unwrapped.phase == 0 and info["phase"] == 0
    assert not terminated and not truncated
    np.testing.assert_array_equal(obs, obs_ref)
    assert (
        reward
        == reward_ref
        == pytest.approx(-(info["cost_terms"]["effort"] + info["cost_terms"]["tension"]), rel=1e-15)
    )
    assert set(info["cost_terms"]) == {"effort", "tension"}


def test_grasp_tolerance_boundary():
    """A grasp just outside ε_T misses, just inside succeeds (distance measured after the step)."""
    robot = sub_params(brachiation_env.ENV_ID, 1).robot
    x0 = on_bar_state(0.40, robot)
    probe = make()
    probe.reset(options={"state": x0})
    d_after = probe.step(action())[4]["distance_to_bar"]
    for tol, outcome in [(d_after * 0.999, "missed"), (d_after * 1.001, "success")]:
        env = make(grasp_tolerance=tol)
        env.reset(options={"state": x0})
        assert env.step(action(grasp=1.0))[4]["grasp"] == outcome


def test_no_grasp_without_command_in_commanded_mode():
    robot = sub_params(brachiation_env.ENV_ID, 1).robot
    env = make()
    env.reset(options={"state": on_bar_state(0.40, robot)})
    for g in (-1.0, 0.0):  # "> 0" closes the gripper; 0 does not
        _, _, _, _, info = env.step(action(grasp=g))
        assert info["grasp"] == "none" and env.unwrapped.phase == 0


@parametrize_ids
def test_auto_grasp(env_id):
    robot = sub_params(env_id, 1).robot
    env = make(env_id, grasp="auto")
    assert env.action_space.shape == (2,)
    env.reset(options={"state": on_bar_state(0.40, robot)})
    _, reward, terminated, _, info = env.step(action(grasp=None))
    assert info["grasp"] == "success" and env.unwrapped.phase == 1 and not terminated
    assert reward == pytest.approx(-sum(info["cost_terms"].values()), rel=1e-15)
    assert "via1_position" in info["cost_terms"]
    # far from the bar nothing happens (and nothing is reported as missed)
    env.reset()
    _, _, _, _, info = env.step(action(grasp=None))
    assert info["grasp"] == "none" and env.unwrapped.phase == 0


@parametrize_ids
@pytest.mark.parametrize("grasp_mode", ["commanded", "auto"])
def test_grasping_last_bar_terminates(env_id, grasp_mode, rng):
    """Last phase (j = 2, subsystem 1, bar 0.46 m): terminated, terminal terms φ, no Δ."""
    robot = sub_params(env_id, 1).robot
    x0 = on_bar_state(0.46, robot, rng)
    g = None if grasp_mode == "auto" else 1.0
    ref = make(env_id, grasp=grasp_mode, grasp_tolerance=1e-9)  # same step, no grasp
    ref.reset(options={"phase": 2, "state": x0})
    ref.step(action(0.1, 0.2, grasp=g))
    env = make(env_id, grasp=grasp_mode)
    env.reset(options={"phase": 2, "state": x0})
    obs, reward, terminated, truncated, info = env.step(action(0.1, 0.2, grasp=g))
    assert terminated and not truncated
    assert info["termination"] == "last bar grasped"
    assert info["grasp"] == "success" and env.unwrapped.phase == 2
    np.testing.assert_array_equal(env.unwrapped.state, ref.unwrapped.state)  # no transition
    terms = info["cost_terms"]
    assert set(terms) == {"effort", "tension", "terminal_position", "terminal_velocity"}
    expect = costs.target_cost_terms(
        env.unwrapped.state, [0.46, 0, 0, 0], CostWeights().terminal, robot
    )
    assert terms["terminal_position"] == pytest.approx(
        float(expect["position"]), rel=1e-12, abs=1e-18
    )
    assert terms["terminal_velocity"] == pytest.approx(
        float(expect["velocity"]), rel=1e-12, abs=1e-18
    )
    assert info["terminal_cost"] == pytest.approx(
        terms["terminal_position"] + terms["terminal_velocity"], rel=1e-14
    )
    assert reward == pytest.approx(-sum(terms.values()), rel=1e-15)


def test_single_bar_swing_up_terminates_on_grasp():
    robot = sub_params(brachiation_env.ENV_ID, 1).robot
    env = make(bars=(0.40,))
    env.reset(options={"state": on_bar_state(0.40, robot)})
    _, _, terminated, _, info = env.step(action(grasp=1.0))
    assert terminated and info["termination"] == "last bar grasped"
    assert "terminal_position" in info["cost_terms"]


def test_a_last_bar_grasp_on_the_time_limits_step_terminates_without_truncation():
    """A grasp of the last bar on the very step the time limit is reached (``time_limit = dt``,
    one step): the termination wins (class docstring, Episode End: the truncation is the env's
    count *without* an end): terminated, not truncated, no ``"truncation"`` key, and the same
    reward and cost terms as the same step in an env whose time limit is far away."""
    robot = sub_params(brachiation_env.ENV_ID, 1).robot
    out = []
    for limit in (0.01, None):
        env = BrachiationEnv(bars=(0.40,), time_limit=limit)
        env.reset(options={"state": on_bar_state(0.40, robot)})
        out.append(env.step(action(0.1, 0.2, grasp=1.0)))
        assert env.steps == 1 and env.max_steps == (1 if limit else 1000)
    (_, reward, terminated, truncated, info), (_, ref_reward, *_, ref_info) = out
    assert (terminated, truncated) == (True, False)
    assert info["termination"] == "last bar grasped" and "truncation" not in info
    assert info["cost_terms"] == ref_info["cost_terms"] and reward == ref_reward


# --- reward = −J -------------------------------------------------------------------------------


@parametrize_ids
@pytest.mark.parametrize("grasp_mode", ["commanded", "auto"])
def test_return_is_minus_J(env_id, grasp_mode, rng):
    """Over an episode (grasp at step 1, random swinging in phase 1, truncation at 0.4 s):
    Σ rewards = −Σ all cost terms; running part = Σ (uᵀR1u + R2F²)·dt at the pre-step states
    (costs.running_cost_terms); one via term ψ_1 and one terminal φ."""
    env = make(env_id, grasp=grasp_mode, time_limit=0.4)
    u = env.unwrapped
    env.reset(seed=5, options={"state": on_bar_state(0.40, sub_params(env_id, 1).robot, rng)})
    weights = CostWeights()
    n_act = env.action_space.shape[0]
    total_reward, all_terms, running_ref = 0.0, [], 0.0
    done, k = False, 0
    while not done:
        a = rng.uniform(-1.2, 1.2, n_act).astype(np.float32)  # some entries are clipped
        if n_act == 3:
            a[2] = 1.0 if k == 0 else -1.0
        x_pre = u.state.copy()
        mac = u.subsystem_params.maccepa
        _, reward, terminated, truncated, info = env.step(a)
        h = costs.running_cost_terms(x_pre, command(a), weights, mac)
        np.testing.assert_allclose(info["cost_terms"]["effort"], h["effort"] * 0.01, rtol=1e-12)
        np.testing.assert_allclose(info["cost_terms"]["tension"], h["tension"] * 0.01, rtol=1e-12)
        running_ref += (h["effort"] + h["tension"]) * 0.01
        total_reward += reward
        all_terms.append(info["cost_terms"])
        done = terminated or truncated
        k += 1
    assert truncated and not terminated and k == 40
    assert all_terms[0].keys() >= {"via1_position", "via1_velocity"}
    names = [n for t in all_terms for n in t]
    assert names.count("via1_position") == 1 and names.count("terminal_position") == 1
    assert "terminal_position" in all_terms[-1]
    cost_total = sum(v for t in all_terms for v in t.values())
    assert total_reward == pytest.approx(-cost_total, rel=1e-12)
    running = sum(t["effort"] + t["tension"] for t in all_terms)
    assert running == pytest.approx(running_ref, rel=1e-12)
    assert running > 0.0
    # the terminal term is φ against the phase-1 target (bar 0.42 m, subsystem 2)
    phi = costs.target_cost_terms(
        u.state, [0.42, 0, 0, 0], weights.terminal, sub_params(env_id, 2).robot
    )
    assert all_terms[-1]["terminal_position"] == pytest.approx(
        float(phi["position"]), rel=1e-12, abs=1e-18
    )
    assert all_terms[-1]["terminal_velocity"] == pytest.approx(
        float(phi["velocity"]), rel=1e-12, abs=1e-18
    )


@parametrize_ids
@pytest.mark.parametrize("phase", [0, 1, 2], ids=["phase0", "phase1", "phase2"])
def test_fast_target_cost_equals_costs_module(env_id, phase, rng):
    env = make(env_id)
    env.reset(options={"phase": phase})
    u = env.unwrapped
    robot = sub_params(env_id, u.phase_spec.subsystem).robot
    target = costs.target_vector(u.phase_spec.interval)
    for q_diag in (CostWeights().terminal, (1.0, 2.0, 3.0, 4.0), (0.0, 5.0, 0.0, 7.0)):
        for _ in range(10):
            x = random_state(rng)
            fast = u._target_cost(x, q_diag)
            ref = costs.target_cost_terms(x, target, q_diag, robot)
            assert fast.keys() == ref.keys()
            for k in fast:
                assert fast[k] == pytest.approx(float(ref[k]), rel=1e-12, abs=1e-15)


def test_target_vector_puts_the_bar_at_its_height():
    """``costs.target_vector(d, h) = [d, h, 0, 0]`` (SPEC §6: y* = the bar's position, zero
    gripper velocity). A gripper at rest on a bar at (0.40, 0.10) m (the posture from
    ``hybrid.target_posture``, checked here by the forward kinematics) costs 0 against it,
    and Q_y·h² = 1e5·0.01 = 1e3 against the bar at the same distance and height 0."""
    robot = true_params().robot
    q = hybrid.target_posture(0.40, robot, height=0.10)
    np.testing.assert_allclose(gripper_position(q, robot), [0.40, 0.10], rtol=0, atol=1e-12)
    x = np.zeros(8)
    x[:2] = q
    target = costs.target_vector(0.40, 0.10)
    np.testing.assert_array_equal(target, [0.40, 0.10, 0.0, 0.0])
    on_bar = costs.target_cost_terms(x, target, CostWeights().terminal, robot)
    assert on_bar["position"] == pytest.approx(0.0, abs=1e-18)
    assert on_bar["velocity"] == 0.0
    level = costs.target_cost_terms(x, costs.target_vector(0.40), CostWeights().terminal, robot)
    assert level["position"] == pytest.approx(1e5 * 0.10**2, rel=1e-9)


def test_running_cost_terms_by_hand():
    """``h = uᵀR1u + R2F²`` (SPEC §7) with distinct effort weights R1 = diag(1, 3), R2 = 0.02:
    u = (0.5, −0.2) gives effort 1·0.25 + 3·0.04 = 0.37 and h_u = 2 R1 u = (1.0, −1.2); the
    tension term uses F = κ (A − (C − B) + r_d qm2), A = sqrt(B² + C² − 2BC cos φ), written out
    from SPEC §3 (κ = 771 N/m, B = 0.03, C = 0.125, r_d = 0.01 m) at φ = 0.9 − 0.3, qm2 = 1.2."""
    w = CostWeights(effort=(1.0, 3.0), tension=0.02)
    x = np.zeros(8)
    x[1], x[4], x[5] = 0.3, 0.9, 1.2
    u = np.array([0.5, -0.2])
    a = math.sqrt(0.03**2 + 0.125**2 - 2 * 0.03 * 0.125 * math.cos(0.6))
    tension = 771.0 * (a - 0.095 + 0.01 * 1.2)
    mac = true_params().maccepa
    terms = costs.running_cost_terms(x, u, w, mac)
    assert terms["effort"] == pytest.approx(0.37, rel=1e-12)
    assert terms["tension"] == pytest.approx(0.02 * tension**2, rel=1e-12)
    h_u = costs.running_cost_derivatives(x, u, w, mac)[1]
    np.testing.assert_allclose(h_u, [[1.0, -1.2]], rtol=1e-12)


# --- episode end ---------------------------------------------------------------------------------


@parametrize_ids
def test_truncation_at_time_limit_adds_phi(env_id):
    env = make(env_id, time_limit=0.05)
    u = env.unwrapped
    env.reset()
    robot = sub_params(env_id, 1).robot
    for k in range(1, 6):
        _, reward, terminated, truncated, info = env.step(action(0.3, 0.2))
        phi = costs.target_cost_terms(u.state, [0.40, 0, 0, 0], CostWeights().terminal, robot)
        assert info["terminal_cost"] == pytest.approx(
            float(phi["position"] + phi["velocity"]), rel=1e-12
        )
        assert not terminated
        assert truncated == (k == 5)
        assert ("terminal_position" in info["cost_terms"]) == (k == 5)
    assert info["cost_terms"]["terminal_position"] == pytest.approx(
        float(phi["position"]), rel=1e-12
    )
    assert info["cost_terms"]["terminal_velocity"] == pytest.approx(
        float(phi["velocity"]), rel=1e-12
    )
    assert reward == pytest.approx(-sum(info["cost_terms"].values()), rel=1e-15)
    assert reward < -1e3  # φ of a gripper ~1 m from the bar, QT = diag(1e5, 1e5, 10, 10) (SPEC §7)
    assert u.time == pytest.approx(0.05)


def test_default_truncation_at_1000_steps_with_phi():
    """The env's own time limit (10 s / 0.01 s) and the registered TimeLimit agree: step 1000
    is truncated and carries φ."""
    env = make()
    env.reset()
    a = action()
    for k in range(1, 1001):
        _, _, terminated, truncated, info = env.step(a)
        assert not terminated
        if k < 1000:
            assert not truncated
    assert truncated and "terminal_position" in info["cost_terms"]


@pytest.mark.parametrize(
    ("kwargs", "n_expected"),
    [({"dt": 0.005}, 1000), ({"time_limit": 12.0, "max_episode_steps": 1200}, 1200)],
    ids=["dt=0.005", "time_limit=12+max_episode_steps"],
)
def test_make_episode_ends_at_time_limit_with_phi(kwargs, n_expected):
    """The env's own step count (1000 by default, whatever dt) agrees with the registered
    ``max_episode_steps``, so the episode ends by the env's truncation with φ added (return = −J);
    a longer ``time_limit`` needs the matching ``max_episode_steps`` (and then nothing warns)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = make(**kwargs)
        env.reset()
    a = action()
    terminated = truncated = False
    while not (terminated or truncated) and env.unwrapped.steps < n_expected + 5:
        _, _, terminated, truncated, info = env.step(a)
    assert (env.unwrapped.steps, truncated) == (n_expected, True)
    assert env.unwrapped.time == pytest.approx(env.unwrapped.time_limit)
    assert "terminal_position" in info["cost_terms"]
    assert info["truncation"] == "time limit"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.reset()  # the env's own end: no warning


def test_an_episode_cut_by_the_registered_time_limit_warns_at_the_next_reset():
    """``time_limit`` 12 s (1200 steps) without ``max_episode_steps``: make's registered
    ``TimeLimit`` of 1000 steps cuts the episode (truncated, no φ); the next reset says so,
    once, naming the value to pass. Building the env and the first reset do not warn."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = make(time_limit=12.0)
        env.reset()
    a = action()
    for _ in range(1000):
        _, _, terminated, truncated, info = env.step(a)
    assert (terminated, truncated, env.unwrapped.steps) == (False, True, 1000)
    assert "truncation" not in info and "terminal_position" not in info["cost_terms"]
    with pytest.warns(UserWarning, match=r"step 1000.*max_episode_steps=1200"):
        env.reset()
    for _ in range(1000):
        env.step(a)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.reset()  # once per env
    # an episode stopped early by the user is not a cut
    env2 = make(time_limit=12.0)
    env2.reset()
    for _ in range(10):
        env2.step(a)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env2.reset()


def test_an_episode_the_env_ends_itself_at_the_registered_step_is_not_a_cut():
    """``time_limit`` 12 s (1200 steps): an episode that the env terminates itself ("last bar
    grasped") at step 1000, the registered ``max_episode_steps``, was not cut by the
    ``TimeLimit`` (``_warn_if_cut``: only an episode the env did not end), so the next reset
    does not warn. Step 999 is reached through ``restore`` (a snapshot at the bar)."""
    robot = sub_params(brachiation_env.ENV_ID, 1).robot
    env = make(time_limit=12.0, bars=(0.40,))
    env.reset(seed=0)
    snap = env.unwrapped.snapshot()
    env.unwrapped.restore({**snap, "steps": 999, "state": on_bar_state(0.40, robot).tolist()})
    *_, terminated, _, info = env.step(action(grasp=1.0))
    assert terminated and info["termination"] == "last bar grasped"
    assert env.unwrapped.steps == 1000 < env.unwrapped.max_steps == 1200
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.reset()


def test_a_reset_at_the_envs_own_time_limit_is_not_a_cut():
    """The default env counts 1000 steps, the registered ``max_episode_steps``: a ``TimeLimit``
    of that length never cuts before the env's own end (``_warn_if_cut``: only a limit shorter
    than ``max_steps``). A reset right after a restore at step 1000 (no step since, so the
    env's own end is not recorded) does not warn."""
    env = make()
    env.reset(seed=0)
    env.unwrapped.restore({**env.unwrapped.snapshot(), "steps": 1000})
    assert env.unwrapped.steps == env.unwrapped.max_steps == 1000
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.reset()


def test_longer_time_limit_with_matching_max_episode_steps():
    env = make(time_limit=0.2, dt=0.02, max_episode_steps=10)
    env.reset()
    for _ in range(10):
        _, _, _, truncated, info = env.step(action())
    assert truncated and "terminal_position" in info["cost_terms"]
    assert env.unwrapped.steps == 10


def test_state_bound_terminates_with_the_penalty():
    """A step whose new state leaves ‖x‖₂ ≤ 1e3: terminated "state bound", reward exactly
    −1e6, the env keeps the pre-step state (finite observation), and a further step raises."""
    env = make()
    u = env.unwrapped
    x0 = np.zeros(8)
    x0[0], x0[2] = 999.1, 40.0  # ‖x0‖ = 999.9 (accepted by reset); q1 grows by ~0.4 rad
    assert np.linalg.norm(x0) < STATE_BOUND
    nxt = integrators.step(x0, command(action()), u.subsystem_params, 0.01, "rk4", 2)
    assert np.linalg.norm(nxt) > STATE_BOUND  # reference: the same step outside the env
    env.reset(options={"state": x0})
    obs, reward, terminated, truncated, info = env.step(action())
    assert terminated and not truncated
    assert info["termination"] == "state bound"
    assert reward == -DIVERGENCE_PENALTY == -1e6
    assert info["cost_terms"] == {"divergence": 1e6}
    np.testing.assert_array_equal(u.state, x0)  # the last state within the bound
    np.testing.assert_array_equal(obs[:8], x0)
    np.testing.assert_allclose(info["diverged_state"], nxt, rtol=1e-12)
    assert set(info) == set(INFO_KEYS) | {"termination", "diverged_state"}
    assert all(np.all(np.isfinite(v)) for v in info.values() if not isinstance(v, (str, dict)))
    with pytest.raises(RuntimeError, match="state bound.*call reset"):
        env.step(action())
    env.reset()  # clears it
    assert np.isfinite(env.step(action())[1])


@parametrize_ids
def test_nonfinite_state_terminates_finitely(env_id):
    """A state whose next step overflows to inf (set directly, since reset refuses it): the same
    "state bound" end, finite observation and reward, no warning."""
    env = make(env_id)
    env.reset()
    x = np.zeros(8)
    x[6] = 1e308  # finite, but the servo's −2α·dqm1 overflows in the next RK4 step
    env.unwrapped.state = x
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # and the check itself warns about nothing
        obs, reward, terminated, truncated, info = env.step(action())
    assert terminated and not truncated and info["termination"] == "state bound"
    assert not np.all(np.isfinite(info["diverged_state"]))
    assert reward == -1e6 and np.all(np.isfinite(obs))


@pytest.mark.parametrize(
    ("state", "match"),
    [
        ([1e3, 1.0, 0, 0, 0, 0, 0, 0], r"norm 1000 .*STATE_BOUND = 1000"),
        ([0, 0, 800.0, 0, 0, 0, 601.0, 0], r"norm 1000\.6 beyond the state bound"),
    ],
    ids=["q1", "velocities"],
)
def test_reset_refuses_states_beyond_the_bound(state, match):
    env = make()
    with pytest.raises(ValueError, match=match):
        env.reset(options={"state": state})
    env.reset(options={"state": [999.0, 0, 0, 0, 0, 0, 0, 0]})  # just inside: accepted


def test_reset_accepts_a_start_state_exactly_on_the_bound():
    """The bound is inclusive (class docstring, Starting State: ``‖x‖₂ ≤ 1e3``): states of
    norm exactly 1000 (600² + 800² = 1000², exact in floating point) are accepted as given."""
    env = make()
    for state in ([1e3, 0, 0, 0, 0, 0, 0, 0], [0, 0, 600.0, 0, 0, 0, 800.0, 0]):
        env.reset(options={"state": state})
        np.testing.assert_array_equal(env.unwrapped.state, state)


def test_unstable_integration_is_caught_by_the_bound():
    """The guard works even when the stability check is bypassed: Euler at dt = 0.1 s, one
    substep (refused by the constructor, forced here) ends with "state bound" before the state
    grows past 1e3 (it used to reach 1e306 and rewards of −1e276 and −inf)."""
    env = make(integrator="euler", dt=0.02, substeps=1)
    u = env.unwrapped
    u.dt, u.substeps = 0.1, 1  # h·25 = 2.5 > 2: the Euler servo itself diverges
    env.reset(seed=0)
    env.action_space.seed(0)
    rewards = []
    for _ in range(200):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        rewards.append(reward)
        assert np.linalg.norm(u.state) <= STATE_BOUND
        if terminated or truncated:
            break
    assert info["termination"] == "state bound" and len(rewards) < 200
    assert np.all(np.isfinite(rewards)) and min(rewards) == -1e6


@parametrize_ids
@pytest.mark.parametrize("grasp_mode", ["commanded", "auto"])
def test_rewards_and_observations_stay_finite_past_the_end(env_id, grasp_mode, rng):
    """Stepping on after "last bar grasped" and after truncation keeps returning finite values
    (documented); random starts, random actions (clipped entries included)."""
    robot = sub_params(env_id, 1).robot
    env = make(env_id, grasp=grasp_mode, time_limit=0.1)
    n = env.action_space.shape[0]
    for start in (on_bar_state(0.46, robot, rng), random_state(rng)):
        env.reset(options={"phase": 2, "state": start})
        ends = 0
        for k in range(60):
            a = rng.uniform(-1.5, 1.5, n).astype(np.float32)
            if n == 3:
                a[2] = 1.0 if k == 0 else a[2]
            obs, reward, terminated, truncated, info = env.step(a)
            ends += terminated or truncated
            assert np.all(np.isfinite(obs)) and np.isfinite(reward)
            assert math.isfinite(info["terminal_cost"])
            assert info.get("termination") != "state bound"
        assert ends >= 50  # steps 10.. are past the time limit


# --- the step-size stability rule ----------------------------------------------------------------


def test_stability_bounds_from_the_servo_bandwidth():
    """ω_max = α2 = 25 rad/s (ServoParams; the joint modes are slower) for every subsystem of
    both ids; the largest substeps are 0.5·2.7853/25 = 0.055706 s (RK4) and 0.5/25 = 0.02 s."""
    for env_id in ENV_IDS:
        for sub in (1, 2):
            p = sub_params(env_id, sub)
            assert integrators.stiffest_rate(p) == 25.0
            assert integrators.max_stable_substep(p, "rk4") == pytest.approx(0.0557059, rel=1e-6)
            assert integrators.max_stable_substep(p, "euler") == pytest.approx(0.02, rel=1e-15)


def test_stability_boundary_accepts_h_max_refuses_just_above():
    for integrator in ("rk4", "euler"):
        h_max = min(
            integrators.max_stable_substep(sub_params(ENV_IDS[0], i), integrator) for i in (1, 2)
        )
        BrachiationEnv(dt=h_max, substeps=1, integrator=integrator)
        BrachiationEnv(dt=1.5 * h_max, substeps=2, integrator=integrator)
        with pytest.raises(ValueError, match="per substep is unstable"):
            BrachiationEnv(dt=h_max * 1.0001, substeps=1, integrator=integrator)
        with pytest.raises(ValueError, match="per substep is unstable"):
            BrachiationEnv(dt=1.5 * h_max, substeps=1, integrator=integrator)


def _random_rollout_norm(env: gym.Env, seed: int, steps: int = 1000) -> tuple[float, str | None]:
    """Largest ‖x‖₂ over a random-action rollout (actions held 0.1 s), and how it ended."""
    rng = np.random.default_rng(seed)
    n = env.action_space.shape[0]
    env.reset(seed=seed, options={"state": random_state(rng)} if seed % 2 else None)
    hold = max(1, round(0.1 / env.unwrapped.dt))
    top, end = 0.0, None
    for k in range(steps):
        if k % hold == 0:
            a = rng.uniform(-1, 1, n).astype(np.float32)
            a[-1] = -1.0 if n == 3 else a[-1]
        _, _, terminated, truncated, info = env.step(a)
        top = max(top, float(np.linalg.norm(env.unwrapped.state)))
        if terminated or truncated:
            end = info.get("termination", info.get("truncation"))
            break
    return top, end


@parametrize_ids
@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_accepted_settings_at_the_bound_stay_bounded(env_id, integrator):
    """At the largest accepted substep (one per control step), random-action rollouts of the
    full 1000 steps stay far inside the state bound. Reference (same measurement, 32 runs per
    step size): max ‖x‖ 23 (RK4, h = 0.056 s) and 42 (Euler, h = 0.02 s); physically ≤ ~50."""
    h = 0.0557 if integrator == "rk4" else 0.02
    env = make(env_id, integrator=integrator, dt=h, substeps=1, grasp="auto", bars=(0.9,))
    for seed in range(4):
        top, end = _random_rollout_norm(env, seed)
        assert end == "time limit" and top < 100.0, (seed, top, end)


@pytest.mark.parametrize(
    ("integrator", "h"),
    [("euler", 0.08), ("euler", 0.1), ("rk4", 0.115), ("rk4", 0.12)],
    ids=["euler-h.08", "euler-h.1", "rk4-h.115", "rk4-h.12"],
)
def test_refused_settings_diverge(integrator, h):
    """Substeps the constructor refuses, run with the compiled step directly: at and beyond the
    integrators' limits (Euler: h·25 = 2.0, 2.5; RK4: h·25 = 2.875, 3.0 > 2.785, outside the
    env's dt range) every random-action rollout leaves ‖x‖ ≤ 1e3 within 1000 steps. (RK4
    substeps in (0.0557, 0.1] s are refused by the margin but do not diverge.)"""
    with pytest.raises(
        ValueError, match=r"per substep is unstable|dt must be in \[0\.0001, 0\.1\]"
    ):
        BrachiationEnv(integrator=integrator, dt=h, substeps=1)
    p = sub_params(ENV_IDS[0], 1)
    for seed in range(4):
        rng = np.random.default_rng(seed)
        x = np.zeros(8)
        for _ in range(1000):
            x = integrators.step(x, command(rng.uniform(-1, 1, 2)), p, h, integrator, 1)
            if not np.linalg.norm(x) <= 1e3:
                break
        assert not np.linalg.norm(x) <= 1e3, seed


def test_rk4_step_limit_is_the_real_axis_stability_boundary():
    """|R(z)| = 1 at z = −STEP_LIMIT["rk4"] for R(z) = 1 + z + z²/2 + z³/6 + z⁴/24, |R| < 1
    just inside; the Euler pole 1 − hα is 0 at STEP_LIMIT["euler"] = 1."""

    def amp(z):
        return 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24

    z = integrators.STEP_LIMIT["rk4"]
    assert amp(-z) == pytest.approx(1.0, abs=1e-13)
    assert abs(amp(-z + 1e-3)) < 1.0 < abs(amp(-z - 1e-3))
    assert 1.0 - integrators.STEP_LIMIT["euler"] == 0.0


# --- determinism and pickling --------------------------------------------------------------------


def rollout(
    env: gym.Env, actions: np.ndarray, seed: int, start: np.ndarray | None
) -> tuple[list, list]:
    opts = None if start is None else {"state": start}
    obs, _ = env.reset(seed=seed, options=opts)
    observations, rewards = [obs], []
    for a in actions:
        obs, r, terminated, truncated, _ = env.step(a)
        observations.append(obs)
        rewards.append(r)
        if terminated or truncated:
            obs, _ = env.reset(options=opts)
            observations.append(obs)
    return observations, rewards


@parametrize_ids
def test_determinism_rollout(env_id, rng):
    """Two envs, same seed, same actions (with a grasp and resets) -> identical, exactly."""
    start = on_bar_state(0.40, sub_params(env_id, 1).robot)
    actions = rng.uniform(-1, 1, (150, 3)).astype(np.float32)
    actions[0, 2] = 1.0  # grasp at the first step
    env1, env2 = make(env_id, time_limit=0.5), make(env_id, time_limit=0.5)
    obs1, rew1 = rollout(env1, actions, 123, start)
    obs2, rew2 = rollout(env2, actions, 123, start)
    assert len(obs1) == len(obs2) > len(actions)  # at least one reset happened
    for a, b in zip(obs1, obs2, strict=True):
        np.testing.assert_array_equal(a, b)
    assert rew1 == rew2
    # the same env re-run gives the same again
    obs3, rew3 = rollout(env1, actions, 123, start)
    assert rew3 == rew1
    np.testing.assert_array_equal(np.array(obs3), np.array(obs1))


@parametrize_ids
def test_seeded_action_space_is_reproducible(env_id):
    env1, env2 = make(env_id), make(env_id)
    env1.action_space.seed(7)
    env2.action_space.seed(7)
    np.testing.assert_array_equal(env1.action_space.sample(), env2.action_space.sample())
    env1.reset(seed=9)
    env2.reset(seed=9)
    assert env1.unwrapped.np_random.random() == env2.unwrapped.np_random.random()


@parametrize_ids
@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
def test_pickle_round_trip_mid_episode(env_id, render_mode, rng):
    env = make(env_id, render_mode=render_mode)
    env.reset(seed=11, options={"state": on_bar_state(0.40, sub_params(env_id, 1).robot)})
    env.step(action(0.2, 0.5, grasp=1.0))  # now in phase 1
    for a in rng.uniform(-1, 1, (20, 3)).astype(np.float32):
        env.step(a)
    if render_mode:
        env.render()
    clone = pickle.loads(pickle.dumps(env))
    assert clone.unwrapped.phase == env.unwrapped.phase == 1
    np.testing.assert_array_equal(clone.unwrapped.state, env.unwrapped.state)
    assert clone.unwrapped.time == env.unwrapped.time
    for a in rng.uniform(-1, 1, (30, 3)).astype(np.float32):
        o1, r1, te1, tr1, i1 = env.step(a)
        o2, r2, te2, tr2, i2 = clone.step(a)
        np.testing.assert_array_equal(o1, o2)
        assert (r1, te1, tr1, i1["grasp"], i1["phase"]) == (r2, te2, tr2, i2["grasp"], i2["phase"])
        assert i1["cost_terms"] == i2["cost_terms"]
    if render_mode:
        assert clone.render().shape == env.render().shape
    env.close()
    clone.close()


# --- rendering -----------------------------------------------------------------------------------


@parametrize_ids
def test_render_rgb_array(env_id):
    pytest.importorskip("matplotlib")
    env = make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[0] > 50 and frame.shape[1] > 50
    colours = np.unique(frame.reshape(-1, 3), axis=0)
    assert len(colours) > 10  # not blank: links, bars, spring and text are drawn
    assert frame.std() > 1.0
    env.reset(options={"phase": 1})
    frame2 = env.render()
    assert frame2.shape == frame.shape and not np.array_equal(frame, frame2)
    env.close()


def test_rgb_array_render_leaves_the_global_backend_alone():
    """rgb_array draws on its own Agg canvas: the user's backend (here "svg") is unchanged and
    pyplot is not involved (the old renderer called matplotlib.use("Agg"))."""
    matplotlib = pytest.importorskip("matplotlib")
    before = matplotlib.rcParams._get_backend_or_none()  # None: not yet resolved
    matplotlib.use("svg")
    try:
        env = make(render_mode="rgb_array")
        env.reset(seed=0)
        frame = env.render()
        assert frame.shape[2] == 3 and frame.std() > 1.0
        assert matplotlib.get_backend() == "svg"
        env.close()
        assert matplotlib.get_backend() == "svg"
    finally:
        # restore the user's state, including "not yet resolved"
        matplotlib.rcParams["backend"] = (
            before if before is not None else matplotlib.rcsetup._auto_backend_sentinel
        )


def test_dropped_rgb_array_envs_leak_no_figures():
    """Five rendered rgb_array envs dropped without close(): pyplot's figure list is unchanged."""
    plt = pytest.importorskip("matplotlib.pyplot")
    import gc

    before = plt.get_fignums()
    for seed in range(5):
        env = make(render_mode="rgb_array")
        env.reset(seed=seed)
        env.render()
        assert plt.get_fignums() == before  # nothing registered with pyplot at all
        del env
    gc.collect()
    assert plt.get_fignums() == before


def test_render_without_mode_warns_and_returns_none():
    env = make()
    env.reset()
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.unwrapped.render() is None


# --- the plant step against the reference integrators --------------------------------------------


@parametrize_ids
@pytest.mark.parametrize("integrator", ["rk4", "euler"])
@pytest.mark.parametrize(
    ("dt", "substeps"),
    [(0.01, 2), (0.01, 1), (0.005, 5)],
    ids=["dt0.01x2", "dt0.01x1", "dt0.005x5"],
)
@pytest.mark.parametrize("phase", [0, 1], ids=["sub1", "sub2"])
def test_plant_step_matches_reference_integrator(env_id, integrator, dt, substeps, phase, rng):
    """env.step == discretisation.rk4/euler(dynamics.f, dt, substeps) with the subsystem's
    parameters (built independently), 20 consecutive steps, to 1e-12."""
    env = make(env_id, integrator=integrator, dt=dt, substeps=substeps)
    params = sub_params(env_id, 1 if phase == 0 else 2)
    transformer = discretisation.rk4 if integrator == "rk4" else discretisation.euler
    ref_step = transformer(lambda x, u: dynamics.f(x, u, params), dt, substeps)
    x = random_state(rng)
    env.reset(options={"phase": phase, "state": x})
    for _ in range(20):
        a = rng.uniform(-1, 1, 3).astype(np.float32)
        a[2] = -1.0
        x = ref_step(x, command(a))
        env.step(a)
        np.testing.assert_allclose(env.unwrapped.state, x, rtol=1e-12, atol=1e-12)
        x = env.unwrapped.state.copy()  # compare one step at a time (no error accumulation)


def test_integrator_names_match_the_planner():
    """The env's plant integrators and the planner's discretisations are the same set."""
    assert set(integrators.INTEGRATORS) == set(discretisation.INTEGRATORS) == {"rk4", "euler"}
    assert not hasattr(integrators, "rk4") and not hasattr(integrators, "euler")  # one RK4


def test_euler_and_rk4_differ():
    """Sanity: the two integrators are really different (RK4 vs Euler at dt = 0.01)."""
    x0 = np.array([0.3, 0.4, 0.5, -0.2, 0.1, 0.4, 0.0, 0.0])
    out = {}
    for name in ("rk4", "euler"):
        env = make(integrator=name)
        env.reset(options={"state": x0})
        out[name] = env.step(action(0.5, 0.5))[0]
    assert np.max(np.abs(out["rk4"] - out["euler"])) > 1e-6


def test_docstring_arguments_table_lists_every_keyword():
    """The class docstring is the manual: its Arguments table names every accepted keyword."""
    from brachiation_env.env import ENV_DEFAULTS, BrachiationEnv

    doc = BrachiationEnv.__doc__
    table = doc[doc.index("## Arguments") : doc.index("## Version History")]
    rows = {line.split("|")[1].strip() for line in table.splitlines() if line.startswith("    | ")}
    assert set(ENV_DEFAULTS) <= rows, sorted(set(ENV_DEFAULTS) - rows)


def test_substeps_are_bounded_and_complex_input_is_refused():
    """``substeps=10**12`` would never return from ``step``: refused; complex input is not cast."""
    import gymnasium as gym

    from brachiation_env.constants import ENV_ID
    from brachiation_env.env import MAX_SUBSTEPS

    with pytest.raises(ValueError, match=r"substeps must be an integer in \[1, 10000\]"):
        gym.make(ENV_ID, substeps=10**12)
    env = gym.make(ENV_ID, substeps=MAX_SUBSTEPS)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be real"):
        env.step(np.array([0.1 + 1j, 0.0, -1.0]))
    with pytest.raises(ValueError, match="must be real"):
        env.reset(options={"state": np.zeros(8, dtype=complex)})


def test_is_success_and_render_fps_follow_the_episode_and_dt():
    """``is_success`` is True exactly on the step that grasps the last bar; fps = 1 / dt."""
    import gymnasium as gym

    from brachiation_env.constants import ENV_ID

    env = gym.make(ENV_ID, bars=(0.40,), grasp="auto")
    assert env.metadata["render_fps"] == 100
    assert gym.make(ENV_ID, dt=0.02).metadata["render_fps"] == 50
    env.reset(seed=0)
    _, _, term, trunc, info = env.step(env.action_space.sample() * 0)
    assert info["is_success"] is False and not term
    # a start at the bar: the automatic grasp holds at once and ends the episode
    base = env.unwrapped
    x = base.default_start_state(0)
    found = None
    for q1 in np.linspace(-np.pi, np.pi, 181):
        for q2 in np.linspace(-np.pi, np.pi, 91):
            s = x.copy()
            s[0], s[1] = q1, q2
            rx, ry = base._gripper(s)
            if np.hypot(rx - 0.40, ry) < 0.02:
                found = s
                break
        if found is not None:
            break
    assert found is not None
    env.reset(seed=0, options={"state": found})
    _, _, term, _, info = env.step(np.zeros(env.action_space.shape))
    assert term and info["termination"] == "last bar grasped" and info["is_success"] is True


def test_task_ids_define_the_task_for_every_episode():
    """``gymnasium.make(id)`` alone: bars, start phase and horizon hold across resets and the
    vector env's autoreset (the start phase is no longer lost after the first episode)."""
    import gymnasium as gym

    from brachiation_env.constants import TASK_ENV_IDS

    for env_id, task in TASK_ENV_IDS.items():
        env = gym.make(env_id)
        base = env.unwrapped
        assert base.bars == task["bars"] and env.spec.max_episode_steps == round(
            task["time_limit"] / 0.01
        )
        for seed in (0, 1):
            env.reset(seed=seed)
            assert base.phase == task["start_phase"]
    venv = gym.make_vec("brachiation_env/VSABrachiatorBrachiation1-v0", num_envs=2,
                        vectorization_mode="sync")  # fmt: skip
    venv.reset(seed=0)
    starts = 0
    for _ in range(260):  # past one 250-step episode: every sub-env autoresets once
        _, _, term, trunc, _ = venv.step(np.tile([0.0, -1.0, -1.0], (2, 1)).astype(np.float32))
        assert all(e.unwrapped.phase in (1, 2) for e in venv.envs)  # in the task's phases
        starts += int(np.sum(term | trunc))
    assert starts == 2
    assert all(e.unwrapped.phase == 1 for e in venv.envs)  # restarted in phase 1, not 0
    with pytest.raises(ValueError, match=r"start_phase must be in \[0, 0\]"):
        gym.make("brachiation_env/VSABrachiator-v0", bars=(0.40,), start_phase=1)
    with pytest.raises(TypeError, match="start_phase must be an int"):
        gym.make("brachiation_env/VSABrachiator-v0", start_phase=1.0)


# --- env: horizon, render_fps, reset options ---------------------------------------------


@pytest.mark.parametrize("limit, steps", [(0.3, 30), (0.07, 7), (0.29, 29)])
def test_time_limit_rounds_to_the_nearest_step(limit, steps):
    """Mutant: ``int(limit / dt)`` (floor) instead of ``round``: 0.29 / 0.01 is
    28.999999999999996 in float64, so the floor loses a step. Reference: hand count,
    ``limit / dt`` rounded (0.29 s at 10 ms = 29 steps), and the truncation comes exactly
    at that step, not one earlier or later."""
    if limit == 0.29:
        assert limit / 0.01 < steps  # 28.999999999999996: the quotient a floor cuts to 28
    env = BrachiationEnv(time_limit=limit)
    assert env.max_steps == steps
    assert env.time_limit == pytest.approx(limit, abs=1e-12)
    env.reset(seed=0)
    for k in range(1, steps + 1):
        _, _, term, trunc, info = env.step(ZERO3)
        assert not term
        assert trunc == (k == steps), k
    assert info["truncation"] == "time limit"


@pytest.mark.parametrize("dt, fps", [(0.0015, 667), (0.007, 143), (0.03, 33), (0.01, 100)])
def test_render_fps_is_one_over_dt_rounded_to_nearest(dt, fps):
    """Mutant: ``int(1 / dt)`` (truncation). Reference: 1 / 0.0015 = 666.67 -> 667,
    1 / 0.007 = 142.86 -> 143 (hand-computed), 1 / 0.03 = 33.3 -> 33."""
    env = BrachiationEnv(dt=dt)
    assert env.metadata["render_fps"] == fps
    assert abs(env.metadata["render_fps"] - 1.0 / dt) <= 0.5
    assert BrachiationEnv.metadata["render_fps"] == 50  # the class default is not touched


# --- env: the grasp condition ----------------------------------------------------------


def _distance_after_one_step(**kwargs) -> float:
    """Distance to the target after one step from ``near_target_state(1)`` without a grasp."""
    env = BrachiationEnv(**kwargs)
    env.reset(seed=0, options={"phase": 1, "state": near_target_state(1)})
    _, _, _, _, info = env.step(np.array([0.0, 0.0, -1.0]))
    assert info["grasp"] == "none" and info["phase"] == 1
    return info["distance_to_bar"]


def test_a_grasp_exactly_at_the_tolerance_succeeds_in_both_envs():
    """A grasp "within ε_T" includes ε_T. Mutant: ``dist < tol`` (env). Reference: the
    distance the same step reports without a grasp (deterministic: same start, same
    physics; checked against ``dynamics.gripper_position``), then an env whose tolerance is
    exactly that distance must grasp, one ulp less must miss; the vector env (its compiled
    ``dist <= tol``) agrees with the single env."""
    d = _distance_after_one_step()
    # an independent check of the reported distance: the kinematics of dynamics.py
    env = BrachiationEnv()
    env.reset(options={"phase": 1, "state": near_target_state(1)})
    env.step(np.array([0.0, 0.0, -1.0]))
    r = gripper_position(env.state[:2], true_params().subsystem(2).robot)
    assert d == pytest.approx(math.hypot(r[0] - 0.42, r[1]), abs=1e-12)
    assert 0.0005 < d < 0.01  # about 1 mm short of the bar after one 10-ms step from rest
    grasp = np.array([0.0, 0.0, 1.0])
    for tol, word in [(d, "success"), (float(np.nextafter(d, 0.0)), "missed")]:
        single = BrachiationEnv(grasp_tolerance=tol)
        single.reset(options={"phase": 1, "state": near_target_state(1)})
        _, _, _, _, info = single.step(grasp)
        assert info["grasp"] == word and info["grasp_distance"] == d
        assert info["phase"] == (2 if word == "success" else 1)
        vec = BrachiationVectorEnv(2, info="full", grasp_tolerance=tol)
        vec.reset(options={"phase": 1, "state": near_target_state(1)})
        _, _, _, _, vinfo = vec.step(np.tile(grasp, (2, 1)))
        assert list(vinfo["grasp"]) == [word, word]
        assert np.array_equal(vinfo["phase"], [info["phase"]] * 2)


# --- env: the episode option -------------------------------------------------------------


def test_the_episode_option_sets_the_drift_and_refuses_negative_episodes():
    """Mutant: ``options["episode"] < 0`` accepted (a drift from before the first episode).
    Reference: the linear schedule of docs/plant.md, ``v0 (1 + rate e)``, by hand: the base
    damping 0.03 N m s at rate 0.5 is 0.03 * 3 = 0.09 in episode 4."""
    drift = {"base": "true", "drift": [{"key": "link1.damping", "schedule": "linear", "rate": 0.5}]}
    env = BrachiationEnv(plant=drift)
    env.reset(seed=0, options={"episode": 4})
    assert env.episode == 4
    assert env.episode_plant.params.robot.link1.damping == pytest.approx(0.09, rel=1e-12)
    env.reset()
    assert env.episode == 5
    assert env.episode_plant.params.robot.link1.damping == pytest.approx(0.105, rel=1e-12)
    for bad in (-1, -3, True, 1.0):
        with pytest.raises(ValueError, match="episode"):
            env.reset(options={"episode": bad})
    assert env.episode == 5  # a refused reset changes nothing
    vec = BrachiationVectorEnv(2, plant=drift)
    with pytest.raises(ValueError, match="episode"):
        vec.reset(options={"episode": -1})


# --- rendering: geometry, colours, the target bar (mutation pass) ------------------------------


def test_robot_points_are_the_hand_computed_geometry():
    """l1 = l2 = 0.46 m, lever B = 0.03 m, pin C = 0.125 m (true_params), the MACCEPA drawn
    at 2x; q1 = 0.3, q2 = 0.5, qm1 = 0.2 (x[4]), qm2 = -0.4 (x[5], not drawn), held bar at
    0.4 m. Reference: elbow = pivot + l1 (sin q1, -cos q1), gripper = elbow + l2 (sin(q1+q2),
    -cos(q1+q2)), lever tip = elbow + 2B (sin(q1+qm1), ...), pin = elbow + 2C (sin(q1+q2), ...)."""
    from brachiation_env.render import robot_points

    p = true_params()
    r, m = p.robot, p.maccepa
    assert (r.link1.length, r.link2.length, m.lever_length, m.pin_displacement) == (
        0.46, 0.46, 0.03, 0.125,
    )  # fmt: skip
    x = np.array([0.3, 0.5, 0.0, 0.0, 0.2, -0.4, 0.0, 0.0])
    pts = robot_points(x, p, 0.4)

    def d(a):
        return np.array([math.sin(a), -math.cos(a)])

    elbow = np.array([0.4, 0.0]) + 0.46 * d(0.3)
    np.testing.assert_allclose(pts["pivot"], [0.4, 0.0], atol=1e-15)
    np.testing.assert_allclose(pts["elbow"], elbow, atol=1e-15)
    np.testing.assert_allclose(pts["gripper"], elbow + 0.46 * d(0.8), atol=1e-15)
    np.testing.assert_allclose(pts["lever"], elbow + 0.06 * d(0.5), atol=1e-15)
    np.testing.assert_allclose(pts["pin"], elbow + 0.25 * d(0.8), atol=1e-15)


def test_heavy_link_is_drawn_dark_in_both_subsystems():
    """draw_robot: physical link 1 (heavy) is dark; in subsystem 2 it is the swinging link, so
    the held link (drawn first) is the light one."""
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    from brachiation_env.render import draw_robot

    x = np.array([0.3, 0.5, 0.0, 0.0, 0.2, -0.4, 0.0, 0.0])
    for sub, (held, swing) in ((1, ("#1f3b73", "#6a9fd8")), (2, ("#6a9fd8", "#1f3b73"))):
        ax = Figure().add_subplot()
        arts = draw_robot(ax, x, true_params(), 0.0, subsystem=sub)
        assert (arts[0].get_color(), arts[1].get_color()) == (held, swing), sub


def test_render_marks_the_next_bar_red_and_the_frame_is_rgb():
    """Phase k swings to bar k + 1 (bar_positions: start bar 0.0, then 0.40, 0.82, 1.28): the
    red (tab:red, RGB (214, 39, 40)) square is there, and the frame keeps the red pixels."""
    pytest.importorskip("matplotlib")
    from brachiation_env.render import Renderer

    env = BrachiationEnv(render_mode="rgb_array")
    env.reset(seed=0)
    for phase, bar_x in ((0, 0.40), (1, 0.82)):
        ren = Renderer(env.bars)
        frame = ren.draw(env.state, env.subsystem_params, 0.0, phase, 1, 0.0)
        red = [ln for ln in ren.ax.lines if ln.get_color() == "tab:red"]
        assert len(red) == 1 and red[0].get_xdata() == pytest.approx(bar_x), phase
        assert np.all(frame == (214, 39, 40), axis=-1).sum() > 20  # the square's inside
        ren.close()
    env.close()


def test_spring_colour_follows_its_tension_and_saturates():
    """Spring drawn (0.9, 0.5 (1 - F / 38 N), 0.1), F capped at 38 N (full pretension).
    F = 0.604 N at qm1 - q2 = 0.2, qm2 = 0 and 54.0 N at qm2 = 3, q2 = 2
    (dynamics.spring_tension, true_params): the second is the saturated (0.9, 0, 0.1)."""
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    from brachiation_env.render import draw_robot

    p = true_params()
    for x, g in (([0.3, 0.0, 0, 0, 0.2, 0.0, 0, 0], None), ([0.3, 2.0, 0, 0, 0.2, 3.0, 0, 0], 0.0)):
        x = np.array(x, dtype=float)
        f = float(dynamics.spring_tension(x, p.maccepa))
        ax = Figure().add_subplot()
        spring = draw_robot(ax, x, p, 0.0)[3]
        want = 0.5 * (1 - f / 38.0) if g is None else g
        assert f < 38.0 if g is None else f > 38.0
        assert spring.get_color() == pytest.approx((0.9, want, 0.1)), f
