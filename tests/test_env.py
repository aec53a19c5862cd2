"""Tests of the Gymnasium environments ``brachiation_env/VSABrachiator(Nominal)-v0``.

Contract tests parametrised over both registered ids, then the env's documented behaviour
(class docstring of :class:`brachiation_env.env.BrachiationEnv`, SPEC §5-§7): kwargs, action
mapping, reset options, grasping, reward = −J term by term, truncation, determinism,
pickling, rendering, and the plant step against the reference integrators.
"""

from __future__ import annotations

import math
import pickle
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest

import brachiation_env
from brachiation_env import costs, dynamics, hybrid, integrators
from brachiation_env.costs import CostWeights
from brachiation_env.env import BrachiationEnv
from brachiation_env.params import (
    TABLE1_LINK2,
    TABLE1_NOMINAL_LINK1,
    TABLE1_TRUE_LINK1,
    link1_with_mass_change,
    true_params,
)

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


@pytest.fixture
def rng() -> np.random.Generator:
    """Seeded generator for every random input of this module."""
    return np.random.default_rng(31415)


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


@pytest.mark.parametrize("env_id", ENV_IDS, ids=ENV_ID_NAMES)
def test_unknown_keyword_raises_type_error(env_id):
    with pytest.raises(TypeError, match="frobnicate"):
        gym.make(env_id, frobnicate=3)
    with pytest.raises(TypeError, match=re.escape("['mas_change']")):
        BrachiationEnv(mas_change=-0.15)


BAD_KWARGS = [
    ({"mass_change": -1.39}, ValueError, "non-positive mass"),
    ({"mass_change": float("nan")}, ValueError, "finite"),
    ({"bars": ()}, ValueError, re.escape("got ()")),
    ({"bars": (0.4, 1.0)}, ValueError, re.escape("(0.4, 1.0)")),
    ({"bars": (0.4, -0.1)}, ValueError, "bars must be"),
    ({"bars": 0.4}, ValueError, "bars must be a sequence"),
    ({"dt": 0.0}, ValueError, "dt must be"),
    ({"dt": float("inf")}, ValueError, "dt must be"),
    ({"integrator": "rk45"}, ValueError, "'rk45'"),
    ({"substeps": 0}, ValueError, "substeps must be"),
    ({"substeps": 1.5}, ValueError, "1.5"),
    ({"substeps": True}, ValueError, "True"),
    ({"grasp": "sometimes"}, ValueError, "'sometimes'"),
    ({"damping": "per_bar"}, ValueError, "'per_bar'"),
    ({"cost_weights": 3}, TypeError, "int"),
    ({"cost_weights": {"effrt": (1, 1)}}, TypeError, "effrt"),
    ({"cost_weights": {"tension": -1.0}}, ValueError, "tension"),
    ({"grasp_tolerance": 0.0}, ValueError, "grasp_tolerance"),
    ({"time_limit": 0.001}, ValueError, "time_limit"),
    ({"render_mode": "ascii"}, ValueError, "'ascii'"),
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
    ref = integrators.rk4(lambda x, u: dynamics.f(x, u, params), 0.01, 2)(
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
    assert reward < -1e3  # φ of a gripper ~1 m from the bar with QT = 1e4 (SPEC §7)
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
    a longer ``time_limit`` needs the matching ``max_episode_steps`` (see the warning test)."""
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


def test_time_limit_off_the_registered_steps_warns():
    with pytest.warns(UserWarning, match="max_episode_steps=1200"):
        make(time_limit=12.0, max_episode_steps=1200)


def test_longer_time_limit_with_matching_max_episode_steps():
    env = make(time_limit=0.2, dt=0.02, max_episode_steps=10)
    env.reset()
    for _ in range(10):
        _, _, _, truncated, info = env.step(action())
    assert truncated and "terminal_position" in info["cost_terms"]
    assert env.unwrapped.steps == 10


@parametrize_ids
def test_nonfinite_state_terminates(env_id):
    env = make(env_id)
    x = np.zeros(8)
    x[2] = 1e200  # finite, but the next RK4 step overflows
    env.reset(options={"state": x})
    obs, reward, terminated, truncated, info = env.step(action())
    assert terminated and not truncated
    assert info["termination"] == "non-finite state"
    assert info["cost_terms"]["nonfinite"] == 1e6
    assert reward == pytest.approx(-sum(info["cost_terms"].values()), rel=1e-15)
    assert np.all(np.isfinite(obs)) and np.isfinite(reward)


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
    """env.step == integrators.rk4/euler(dynamics.f, dt, substeps) with the subsystem's
    parameters (built independently), 20 consecutive steps, to 1e-12."""
    env = make(env_id, integrator=integrator, dt=dt, substeps=substeps)
    params = sub_params(env_id, 1 if phase == 0 else 2)
    transformer = integrators.rk4 if integrator == "rk4" else integrators.euler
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
