"""Every keyword of the env, single and vectorised, against hostile values (docs/untrusted_input.md).

``gymnasium.make(ENV_ID, **{key: value})`` and ``gymnasium.make_vec(..., "vector_entry_point")``
for each key of :data:`brachiation_env.env.ENV_DEFAULTS` and each of :data:`HOSTILE`: the env
must refuse the value with a ``ValueError`` or ``TypeError`` naming the key, or take it and
then run (reset and 30 random steps with finite observations, rewards and infos' numbers).
Anything else (another exception, a NaN, a step that does not return) is a defect. The
hand-picked cases with their messages are ``tests/test_env.py::BAD_KWARGS``.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import brachiation_env  # noqa: F401 (registers the ids)
from brachiation_env.constants import ENV_ID
from brachiation_env.env import ENV_DEFAULTS

#: Python values no keyword should take blindly.
HOSTILE = (
    None, True, 0, -1, 1, 2**63, 0.0, -0.0, 1e-320, 1e300, math.nan, math.inf, -math.inf,
    1 + 1j, "", "abc", "true", "../..", "x" * 5000, [], [0.4], [math.nan], {}, {"a": 1},
    (0.4, -0.4), np.float64(0.5), np.array([0.4, 0.42]), np.zeros((2, 2)), object(),
)  # fmt: skip


def _finite_numbers(tree) -> bool:
    """Every number in a (nested) info dict is finite."""
    if isinstance(tree, dict):
        return all(_finite_numbers(v) for v in tree.values())
    if isinstance(tree, (list, tuple)):
        return all(_finite_numbers(v) for v in tree)
    if isinstance(tree, (bool, str)) or tree is None:
        return True
    a = np.asarray(tree)
    return a.dtype.kind not in "fc" or bool(np.all(np.isfinite(a)))


def _run(env, vector: bool) -> str | None:
    """30 random steps; the first defect seen, or ``None``."""
    obs, info = env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(30):
        obs, reward, term, trunc, info = env.step(env.action_space.sample())
        if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(reward))):
            return f"non-finite observation or reward {obs}, {reward}"
        if not vector and not _finite_numbers(info):
            return f"non-finite number in info {info}"
        if not vector and (term or trunc):
            obs, info = env.reset()
    return None


@pytest.mark.parametrize("vector", [False, True], ids=["make", "make_vec"])
@pytest.mark.parametrize("key", sorted(ENV_DEFAULTS))
def test_hostile_keyword_values(key, vector):
    if key == "render_mode":
        pytest.skip("render_mode is checked by Gymnasium's make against metadata")
    defects = []
    for value in HOSTILE:
        try:
            if vector:
                env = gym.make_vec(
                    ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", **{key: value}
                )
            else:
                env = gym.make(ENV_ID, disable_env_checker=True, **{key: value})
        except (ValueError, TypeError) as e:
            if key not in str(e) and key.split("_")[0] not in str(e):
                defects.append(f"{value!r:.40}: refused without naming {key!r}: {e}"[:300])
            continue
        except Exception as e:  # another exception: the defect looked for
            defects.append(f"{value!r:.40}: {type(e).__name__}: {e}"[:300])
            continue
        try:
            bad = _run(env, vector)
        except Exception as e:  # accepted, then failed while running
            bad = f"accepted, then {type(e).__name__}: {e}"
        finally:
            env.close()
        if bad:
            defects.append(f"{value!r:.40}: {bad}"[:300])
    assert not defects, "\n".join(defects)
