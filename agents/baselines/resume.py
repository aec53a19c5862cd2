"""Exact resume: what a checkpoint keeps beyond SB3's save, so a resumed run is the whole run.

SB3's ``save`` and the replay buffer (:mod:`agents.baselines.checkpoint`) hold what the
learner has learned; an uninterrupted run also carries on with

* the **episodes in progress** of the training envs and the evaluation env's state between
  evaluations: every layer's snapshot (the env's and the vector env's
  :meth:`~brachiation_env.env.BrachiationEnv.snapshot`, the helper wrappers', the task's
  statistics; SB3's ``Monitor`` and Gymnasium's wrappers by their attributes), the seeds and
  options a ``DummyVecEnv`` would use at its next reset, ``VecNormalize``'s discounted returns;
* the learner's last observation and episode starts;
* the **random number generators**: Python's, NumPy's global one (replay sampling, TD3's
  action noise), torch's (policy sampling), the action space's (warm-up actions), and the gSDE
  exploration matrices, which SB3 draws at a rollout's start, just before the checkpoint.

:func:`capture` takes all of it at a rollout's start, where checkpoints are written.
:func:`apply` puts it back twice: when the resumed run has built its model (so a state that
does not fit is refused before any training, and ``learn`` starts from the episodes in
progress), and at its first rollout start, after SB3 has drawn that rollout's gSDE matrices
and before anything else reads them or the generators. Everything is plain JSON (floats exact by
``repr``, the non-finite ones as ``{"float": "inf"}``): a checkpoint never unpickles. A VecEnv,
wrapper or action noise this module does not know raises :class:`NotResumableError`; the
checkpoint is then written without it and resumes as a continued run (docs/baselines.md).
"""

from __future__ import annotations

import math
import random
from typing import Any

import numpy as np

from agents.artifacts import ArtifactError
from brachiation_env.snapshots import (
    check_keys,
    generator_from_state,
    is_finite_number,
    snapshot_array,
)

__all__ = ["NotResumableError", "capture", "apply", "fits", "encode", "decode", "RESUME_FORMAT"]

RESUME_FORMAT = "agents.baselines.resume/1"
#: Array dtypes a snapshot may name.
_DTYPES = ("float32", "float64", "bool", "int64", "uint8", "uint32")
#: Third-party wrappers' state, by class: the attributes a step or reset reads later, and
#: their kinds ("bool", "int": an int >= 0, "numbers": a list of finite numbers).
_WRAPPER_ATTRS: dict[str, dict[str, str]] = {
    "stable_baselines3.common.monitor.Monitor": {
        "rewards": "numbers", "needs_reset": "bool", "episode_returns": "numbers",
        "episode_lengths": "numbers", "episode_times": "numbers", "total_steps": "int",
    },
    "gymnasium.wrappers.common.TimeLimit": {"_elapsed_steps": "int"},
    "gymnasium.wrappers.common.OrderEnforcing": {"_has_reset": "bool"},
    # its checks only warn; the data-reuse check compares objects it does not keep here
    "gymnasium.wrappers.common.PassiveEnvChecker": {
        "checked_reset": "bool", "checked_step": "bool", "checked_render": "bool",
        "checked_data_reuse": "bool",
    },
}  # fmt: skip


class NotResumableError(Exception):
    """A part of the run whose state :func:`capture` cannot take (the message names it)."""


# --- JSON with exact floats --------------------------------------------------------------


def encode(obj: Any) -> Any:
    """``obj`` with every non-finite float as ``{"float": "inf" | "-inf" | "nan"}`` (JSON)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return {"float": repr(obj)}
    if isinstance(obj, dict):
        return {k: encode(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [encode(v) for v in obj]
    return obj


def decode(obj: Any) -> Any:
    """The inverse of :func:`encode`."""
    if isinstance(obj, dict):
        if set(obj) == {"float"} and obj["float"] in ("inf", "-inf", "nan"):
            return float(obj["float"])
        return {k: decode(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [decode(v) for v in obj]
    return obj


def _array(a: Any) -> dict[str, Any] | None:
    if a is None:
        return None
    a = np.asarray(a)
    if a.dtype.name not in _DTYPES:
        raise NotResumableError(f"an array of dtype {a.dtype} (allowed: {_DTYPES})")
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.ravel().tolist()}


def _from_array(d: Any, what: str) -> np.ndarray | None:
    if d is None:
        return None
    check_keys(d, ("dtype", "shape", "data"), what)
    if d["dtype"] not in _DTYPES or not isinstance(d["shape"], list):
        raise ValueError(f"{what}: dtype must be one of {_DTYPES}, got {d['dtype']!r}")
    shape = tuple(d["shape"])
    if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise ValueError(f"{what}: shape must be ints >= 0, got {d['shape']!r}")
    data = d["data"]
    if not isinstance(data, list) or len(data) != math.prod(shape):
        raise ValueError(f"{what}: data must be a list of {math.prod(shape)} numbers")
    try:
        a = np.array(data, dtype=d["dtype"]).reshape(shape)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{what}: data must be {d['dtype']} numbers") from None
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError(f"{what}: data must be finite")
    return a


# --- envs --------------------------------------------------------------------------------


def _qualname(obj: Any) -> str:
    return f"{type(obj).__module__}.{type(obj).__qualname__}"


def _layer_state(env: Any) -> Any:
    if callable(getattr(type(env), "snapshot", None)):
        return env.snapshot()
    attrs = _WRAPPER_ATTRS.get(_qualname(env))
    if attrs is None:
        raise NotResumableError(f"the wrapper {_qualname(env)} (no snapshot)")
    return {a: getattr(env, a) for a in attrs}


def _restore_layer(env: Any, state: Any) -> None:
    if callable(getattr(type(env), "restore", None)):
        env.restore(state)
        return
    attrs = _WRAPPER_ATTRS[_qualname(env)]
    check_keys(state, attrs, f"the state of {_qualname(env)}")
    for a, kind in attrs.items():  # checked first: nothing is set from a state that does not fit
        if not _is_kind(state[a], kind):
            raise ValueError(f"{_qualname(env)}.{a} must be of kind {kind!r}, got {state[a]!r}")
    for a in attrs:
        new = state[a]
        setattr(env, a, list(new) if isinstance(new, list) else new)
    if hasattr(env, "_previous_data"):  # PassiveEnvChecker: the reuse check needs the objects
        env._previous_data = None
        env.checked_data_reuse = env.checked_data_reuse or env.checked_step


def _is_kind(v: Any, kind: str) -> bool:
    """Whether ``v`` is of ``kind`` (see :data:`_WRAPPER_ATTRS`)."""
    if kind == "bool":
        return isinstance(v, bool)
    if kind == "int":
        return isinstance(v, int) and not isinstance(v, bool) and v >= 0
    return isinstance(v, list) and all(is_finite_number(e) for e in v)


def _chain(env: Any) -> list[Any]:
    import gymnasium as gym

    layers = [env]
    while isinstance(layers[-1], gym.Wrapper):
        layers.append(layers[-1].env)
    return layers


def _kind(venv: Any) -> str | None:
    """``"normalize"``, ``"batched"``, ``"dummy"``: a VecEnv this module knows; else ``None``."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from .vec_env import BatchedTaskVecEnv

    for cls, kind in ((VecNormalize, "normalize"), (BatchedTaskVecEnv, "batched"),
                      (DummyVecEnv, "dummy")):  # fmt: skip
        if isinstance(venv, cls):
            return kind
    return None


def _vec_state(venv: Any) -> dict[str, Any]:
    kind = _kind(venv)
    if kind == "normalize":
        return {
            "kind": "normalize",
            "returns": venv.returns.tolist(),
            "inner": _vec_state(venv.venv),
        }
    if kind == "batched":
        return {"kind": "batched", "snapshot": venv.snapshot()}
    if kind == "dummy":
        envs = [
            [{"class": _qualname(layer), "state": _layer_state(layer)} for layer in _chain(e)]
            for e in venv.envs
        ]
        return {"kind": "dummy", "envs": envs, "seeds": list(venv._seeds),
                "options": list(venv._options)}  # fmt: skip
    raise NotResumableError(f"the VecEnv {_qualname(venv)}")


def _restore_vec(venv: Any, st: Any, what: str) -> None:
    kind = st.get("kind") if isinstance(st, dict) else None
    expected = _kind(venv)
    if kind != expected:
        raise ValueError(f"{what}: a {expected} VecEnv's state, got {kind!r}")
    if kind == "normalize":
        check_keys(st, ("kind", "returns", "inner"), what)
        returns = snapshot_array(st, "returns", venv.returns.shape)
        _restore_vec(venv.venv, st["inner"], what)
        venv.returns = returns
    elif kind == "batched":
        check_keys(st, ("kind", "snapshot"), what)
        venv.restore(st["snapshot"])
    else:
        check_keys(st, ("kind", "envs", "seeds", "options"), what)
        if not isinstance(st["envs"], list) or len(st["envs"]) != venv.num_envs:
            raise ValueError(f"{what}: {venv.num_envs} envs' states")
        for env, layers in zip(venv.envs, st["envs"], strict=True):
            chain = _chain(env)
            if not isinstance(layers, list) or [
                lay.get("class") if isinstance(lay, dict) else None for lay in layers
            ] != [_qualname(e) for e in chain]:
                raise ValueError(f"{what}: the env's wrappers differ from the checkpoint's")
            for layer, lay in zip(chain, layers, strict=True):
                _restore_layer(layer, lay["state"])
        for k in ("seeds", "options"):
            if not isinstance(st[k], list) or len(st[k]) != venv.num_envs:
                raise ValueError(f"{what}: {k} of {venv.num_envs} envs")
        if not all(isinstance(o, dict) for o in st["options"]) or not all(
            s is None or _is_kind(s, "int") for s in st["seeds"]
        ):
            raise ValueError(f"{what}: seeds must be ints or None, options dicts")
        venv._seeds, venv._options = list(st["seeds"]), list(st["options"])


def _check_steppable(venv: Any, what: str) -> None:
    """``ValueError`` unless every env can take the next step (as at any rollout's start).

    A VecEnv resets an env whose episode ended, so at a rollout's start no env needs a reset:
    a restored state that says otherwise would fail at the first step.
    """
    kind = _kind(venv)
    if kind == "normalize":
        _check_steppable(venv.venv, what)
    elif kind == "batched":
        v = venv.venv
        if not v._was_reset or v._autoreset.any() or any(e._diverged for e in v.envs):
            raise ValueError(f"{what}: a row that must be reset before its next step")
    elif kind == "dummy":
        for env in venv.envs:
            for layer in _chain(env):
                if (
                    getattr(layer, "needs_reset", False) is True  # SB3's Monitor
                    or getattr(layer, "_has_reset", True) is False  # OrderEnforcing
                    or getattr(layer, "_diverged", False) is True  # the env
                ):
                    raise ValueError(f"{what}: an env that must be reset before its next step")


def _kinds(venv: Any) -> list[str]:
    """The VecEnv's layers by :func:`_kind` (the class where it knows none)."""
    kind = _kind(venv)
    if kind == "normalize":
        return ["normalize", *_kinds(venv.venv)]
    return [kind or _qualname(venv)]


def fits(model: Any, state: dict[str, Any]) -> bool:
    """Whether ``state`` was taken of training envs of the model's kind.

    The VecEnv is not part of a run's identity (``--vec-env`` gives the same numbers), so a
    run may resume on another one; its checkpoint's resume state then does not apply, and
    the run resumes as a continued one.
    """
    got, node = [], state.get("train_env") if isinstance(state, dict) else None
    while isinstance(node, dict) and isinstance(node.get("kind"), str):
        got.append(node["kind"])
        node = node.get("inner")
    return got == _kinds(model.get_env())


# --- the learner -------------------------------------------------------------------------


def _sde_dists(model: Any) -> list[Any]:
    """The learner's gSDE distributions (``exploration_mat`` drawn per rollout)."""
    out: list[Any] = []
    for owner in (getattr(model, "actor", None), getattr(model, "policy", None)):
        dist = getattr(owner, "action_dist", None)
        if dist is not None and hasattr(dist, "exploration_mat") and dist not in out:
            out.append(dist)
    return out


def _noise_state(noise: Any) -> Any:
    from stable_baselines3.common.noise import (
        NormalActionNoise,
        OrnsteinUhlenbeckActionNoise,
        VectorizedActionNoise,
    )

    if noise is None or type(noise) is NormalActionNoise:  # draws from NumPy's global RNG
        return None
    if type(noise) is OrnsteinUhlenbeckActionNoise:
        return _array(noise.noise_prev)
    if type(noise) is VectorizedActionNoise:
        return [_noise_state(n) for n in noise.noises]
    raise NotResumableError(f"the action noise {_qualname(noise)}")


def _restore_noise(noise: Any, st: Any) -> None:
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise, VectorizedActionNoise

    if type(noise) is OrnsteinUhlenbeckActionNoise:
        if isinstance(st, list):  # before learn(): SB3 vectorizes it over the envs there
            for s in st:  # (so only checked here; set at the first rollout start)
                prev = _from_array(s, "the action noise's state")
                if prev is None or prev.shape != noise.noise_prev.shape:
                    raise ValueError("the action noise's state does not fit")
            return
        prev = _from_array(st, "the action noise's state")
        if prev is None or prev.shape != noise.noise_prev.shape:
            raise ValueError("the action noise's state does not fit")
        noise.noise_prev = prev
    elif type(noise) is VectorizedActionNoise:
        if not isinstance(st, list) or len(st) != len(noise.noises):
            raise ValueError("the action noise's state does not fit")
        for n, s in zip(noise.noises, st, strict=True):
            _restore_noise(n, s)


def capture(model: Any, eval_env: Any) -> dict[str, Any]:
    """Everything of a run at a rollout's start that SB3's save leaves out (JSON-able).

    Raises:
        NotResumableError: a part whose state cannot be taken (the message names it).
    """
    import torch

    py_version, py_state, py_gauss = random.getstate()
    np_state = np.random.get_state(legacy=False)
    space_rng = getattr(model.action_space, "_np_random", None)
    sde = []
    for dist in _sde_dists(model):
        mats = [getattr(dist, k, None) for k in ("exploration_mat", "exploration_matrices")]
        sde.append([None if m is None else _array(m.detach().cpu().numpy()) for m in mats])
    state = {
        "format": RESUME_FORMAT,
        "num_timesteps": int(model.num_timesteps),
        "train_env": _vec_state(model.get_env()),
        "eval_env": _vec_state(eval_env),
        "last_obs": _array(model._last_obs),
        "last_original_obs": _array(getattr(model, "_last_original_obs", None)),
        "last_episode_starts": _array(getattr(model, "_last_episode_starts", None)),
        "rng": {
            "python": [py_version, list(py_state), py_gauss],
            "numpy": np_state,
            "torch": _array(torch.get_rng_state().numpy()),
            "action_space": None if space_rng is None else space_rng.bit_generator.state,
        },
        "action_noise": _noise_state(getattr(model, "action_noise", None)),
        "sde": sde,
        "ep_info_buffer": list(model.ep_info_buffer or []),
        "ep_success_buffer": list(model.ep_success_buffer or []),
    }
    return encode(_plain(state))


def _plain(obj: Any) -> Any:
    """NumPy scalars and arrays (e.g. in the global RNG's state) as Python values."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def apply(model: Any, eval_env: Any, state: dict[str, Any]) -> None:
    """Put :func:`capture`'s ``state`` back into ``model``, its envs and the RNGs.

    Raises:
        ArtifactError: a state that does not fit this run (the message says what).
    """
    try:
        _apply(model, eval_env, decode(state))
    except (
        ValueError, TypeError, KeyError, IndexError, AttributeError, RuntimeError, OverflowError,
        RecursionError,
    ) as e:  # fmt: skip
        msg = " ".join(str(e).split())[:300]
        raise ArtifactError(f"the checkpoint's resume state does not fit the run: {msg}") from None


def _checked_rngs(rng: Any) -> tuple[Any, Any, np.ndarray, np.random.Generator | None]:
    """The generators' states, each tried on a scratch generator (nothing is set here)."""
    import torch

    check_keys(rng, ("python", "numpy", "torch", "action_space"), "the RNG state")
    version, py_state, gauss = rng["python"]
    if not (isinstance(py_state, list) and all(isinstance(v, int) for v in py_state)):
        raise ValueError("Python's RNG state must list ints")
    py = (int(version), tuple(py_state), gauss if gauss is None else float(gauss))
    random.Random().setstate(py)
    np.random.RandomState().set_state(rng["numpy"])
    torch_state = _from_array(rng["torch"], "torch's RNG state")
    if torch_state is None or torch_state.dtype != np.uint8:
        raise ValueError("torch's RNG state must be uint8 bytes")
    torch.Generator().set_state(torch.from_numpy(torch_state))
    space = None if rng["action_space"] is None else generator_from_state(rng["action_space"])
    return py, rng["numpy"], torch_state, space


def _checked_last(model: Any, st: dict[str, Any]) -> dict[str, np.ndarray | None]:
    """The last observation (also unnormalised) and episode starts, of the envs' shapes."""
    n_envs, obs_shape = model.get_env().num_envs, tuple(model.observation_space.shape)
    shapes = {"last_obs": (n_envs, *obs_shape), "last_original_obs": (n_envs, *obs_shape),
              "last_episode_starts": (n_envs,)}  # fmt: skip
    last = {k: _from_array(st[k], k) for k in shapes}
    for k, shape in shapes.items():
        a = last[k]
        if a is not None and a.shape != shape:
            raise ValueError(f"{k} must have shape {shape}, got {a.shape}")
    if last["last_obs"] is None:
        raise ValueError("last_obs is missing")
    return last


def _checked_buffers(st: dict[str, Any]) -> tuple[list[Any], list[bool]]:
    infos, successes = st["ep_info_buffer"], st["ep_success_buffer"]
    if not (
        isinstance(infos, list)
        and all(isinstance(e, dict) and is_finite_number(e.get("r")) and is_finite_number(e.get("l"))
                for e in infos)
        and isinstance(successes, list)
        and all(isinstance(v, bool) for v in successes)
    ):  # fmt: skip
        raise ValueError("the episode buffers must be Monitor episodes (r, l) and success flags")
    return infos, successes


def _apply(model: Any, eval_env: Any, st: dict[str, Any]) -> None:
    import torch

    keys = ("format", "num_timesteps", "train_env", "eval_env", "last_obs", "last_original_obs",
            "last_episode_starts", "rng", "action_noise", "sde", "ep_info_buffer",
            "ep_success_buffer")  # fmt: skip
    check_keys(st, keys, "the resume state")
    if st["format"] != RESUME_FORMAT or st["num_timesteps"] != int(model.num_timesteps):
        raise ValueError(
            f"a {RESUME_FORMAT} state at step {int(model.num_timesteps)}, got "
            f"{st['format']!r} at {st['num_timesteps']!r}"
        )
    py, np_state, torch_state, space_rng = _checked_rngs(st["rng"])
    infos, successes = _checked_buffers(st)
    last = _checked_last(model, st)
    dists = _sde_dists(model)
    if not isinstance(st["sde"], list) or len(st["sde"]) != len(dists):
        raise ValueError(f"gSDE: {len(dists)} distributions' matrices")
    mats = [[_from_array(m, "a gSDE matrix") for m in pair] for pair in st["sde"]]
    n_envs = model.get_env().num_envs
    for dist, pair in zip(dists, mats, strict=True):
        for name, m in zip(("exploration_mat", "exploration_matrices"), pair, strict=True):
            old = getattr(dist, name, None)
            if m is None or old is None:
                continue
            # the matrices are drawn per env at each rollout (SB3 draws one batch at its start)
            want = tuple(old.shape) if name == "exploration_mat" else (n_envs, *old.shape[1:])
            if m.dtype.name != "float32" or m.shape != want:
                raise ValueError(f"gSDE's {name} must be float32 of shape {want}, got {m.shape}")
    _restore_vec(model.get_env(), st["train_env"], "the training envs")
    _restore_vec(eval_env, st["eval_env"], "the evaluation env")
    _check_steppable(model.get_env(), "the training envs")
    _check_steppable(eval_env, "the evaluation env")
    _restore_noise(getattr(model, "action_noise", None), st["action_noise"])
    model._last_obs = last["last_obs"]
    if last["last_original_obs"] is not None:
        model._last_original_obs = last["last_original_obs"]
    if last["last_episode_starts"] is not None:
        model._last_episode_starts = last["last_episode_starts"]
    for dist, pair in zip(dists, mats, strict=True):
        for name, m in zip(("exploration_mat", "exploration_matrices"), pair, strict=True):
            if m is not None:
                setattr(dist, name, torch.as_tensor(m))
    for buffer, entries in ((model.ep_info_buffer, infos), (model.ep_success_buffer, successes)):
        if buffer is not None:  # None until SB3's learn() creates it
            buffer.clear()
            buffer.extend(entries)
    random.setstate(py)
    np.random.set_state(np_state)
    torch.set_rng_state(torch.from_numpy(torch_state))
    if space_rng is not None:
        model.action_space._np_random = space_rng
