"""Checks for restoring snapshots: plain data back into arrays and random number generators.

An env's :meth:`~brachiation_env.env.BrachiationEnv.snapshot` is plain data (lists, floats,
ints, a generator's ``bit_generator.state``) so that a checkpoint can store it as JSON and
never unpickle anything; these helpers turn it back, refusing what does not fit with a
``ValueError`` that names the entry.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

__all__ = [
    "check_keys", "finite_float", "generator_from_state", "is_finite_number", "snapshot_array",
    "snapshot_float",
]  # fmt: skip

#: numpy bit generators a snapshot may name.
BIT_GENERATORS = ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64")


def check_keys(snap: Any, keys: Iterable[str], what: str) -> None:
    """``ValueError`` unless ``snap`` is a dict with exactly ``keys``."""
    keys = list(keys)
    if not isinstance(snap, dict) or set(snap) != set(keys):
        got = sorted(map(str, snap)) if isinstance(snap, dict) else type(snap).__name__
        raise ValueError(f"{what} has the keys {keys}, got {got}")


def snapshot_float(snap: dict[str, Any], key: str) -> float:
    """``snap[key]`` as a float: a finite int or float (not a bool)."""
    return finite_float(snap[key], f"snapshot[{key!r}]")


def finite_float(v: Any, what: str) -> float:
    """``v`` as a float if it is a finite int or float (not a bool), else ``ValueError``."""
    if not is_finite_number(v):
        raise ValueError(f"{what} must be a finite number, got {v!r}")
    return float(v)


def is_finite_number(v: Any) -> bool:
    """A finite int or float (not a bool; an int beyond float's range is not)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def snapshot_array(snap: dict[str, Any], key: str, shape: tuple[int, ...]) -> np.ndarray:
    """``snap[key]`` (nested lists of finite numbers) as a float64 array of ``shape``."""
    v = snap[key]
    try:
        a = np.array(v, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"snapshot[{key!r}] must be numbers of shape {shape}") from None
    if a.size == 0 and math.prod(shape) == 0:
        return np.zeros(shape)
    if a.shape != shape or not np.isfinite(a).all():
        raise ValueError(
            f"snapshot[{key!r}] must be finite numbers of shape {shape}, got shape {a.shape}"
        )
    return a


def generator_from_state(state: Any) -> np.random.Generator:
    """A ``numpy.random.Generator`` in the ``bit_generator.state`` ``state``."""
    name = state.get("bit_generator") if isinstance(state, dict) else None
    if name not in BIT_GENERATORS:
        raise ValueError(
            f"a generator state names one of {list(BIT_GENERATORS)} as 'bit_generator', got "
            f"{name!r}"
        )
    bg = getattr(np.random, name)()
    try:
        bg.state = state
    except (TypeError, ValueError, KeyError, OverflowError) as e:
        raise ValueError(f"not a valid {name} state: {e}") from None
    return np.random.Generator(bg)
