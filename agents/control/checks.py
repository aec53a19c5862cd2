"""Argument checks shared by the solvers, the robot's recipes and the CLI (one source each)."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["positive_int"]


def positive_int(name: str, value: Any, optional: bool = False) -> int | None:
    """``value`` as an ``int`` >= 1 (``None`` passes when ``optional``).

    Raises:
        ValueError: naming ``name`` and the value, for a bool, a non-integer or a value < 1.
    """
    if optional and value is None:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 1:
        none = "None or " if optional else ""
        raise ValueError(f"{name} must be {none}an int >= 1, got {value!r}")
    return int(value)
