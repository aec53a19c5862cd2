"""Shared fixtures: the one seeded ``rng`` and the parameter sets of both subsystems.

Helpers (central differences, random states, the test pendulum) live in ``helpers.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from brachiation_env.params import nominal_params, true_params

#: Seed of the ``rng`` fixture (a date, 2026-12-13; any fixed value works — no test result
#: depends on this particular draw beyond the tolerances each test states).
RNG_SEED = 20261213


@pytest.fixture
def rng() -> np.random.Generator:
    """A fresh generator seeded with :data:`RNG_SEED` per test: every random test input comes
    from here (or from an explicit ``np.random.default_rng(seed)`` next to a measured number)."""
    return np.random.default_rng(RNG_SEED)


@pytest.fixture(params=["nominal-1", "nominal-2", "true-1", "true-2"])
def any_params(request):
    """Nominal and true-plant parameters in both subsystems."""
    model, sub = request.param.split("-")
    base = nominal_params() if model == "nominal" else true_params()
    return base.subsystem(int(sub))
