"""Shared fixtures: a seeded rng and the parameter sets of both subsystems."""

from __future__ import annotations

import numpy as np
import pytest

from brachiation_env.params import nominal_params, true_params


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator: every random test input comes from here."""
    return np.random.default_rng(20261213)


@pytest.fixture(params=["nominal-1", "nominal-2", "true-1", "true-2"])
def any_params(request):
    """Nominal and true-plant parameters in both subsystems."""
    model, sub = request.param.split("-")
    base = nominal_params() if model == "nominal" else true_params()
    return base.subsystem(int(sub))


def random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """States spread over the task's range (SPEC §10 input ranges)."""
    scale = np.array([1.5, 2.5, 6.0, 10.0, 1.6, 0.8, 20.0, 20.0])
    x = rng.uniform(-1, 1, size=(n, 8)) * scale
    x[:, 5] = np.abs(x[:, 5])
    return x


def random_commands(rng: np.random.Generator, n: int) -> np.ndarray:
    """Commands inside the box."""
    return np.column_stack([rng.uniform(-np.pi / 2, np.pi / 2, n), rng.uniform(0, np.pi / 2, n)])
