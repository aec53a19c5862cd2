"""Shared fixtures: the one seeded ``rng``, the parameter sets of both subsystems, ``ray_lock``.

Helpers (central differences, random states, the test pendulum) live in ``helpers.py``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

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


@pytest.fixture
def ray_lock():
    """Hold a machine-wide lock for a test that starts Ray: one such test at a time.

    ``ray stop --force`` (the cluster test's cleanup) ends every Ray process of the machine,
    so a local Ray instance of a test running beside it in another pytest-xdist worker (or
    another checkout's run) died with it (a ``NodeDiedError`` under ``-n 2``).
    """
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock (run the Ray tests in one process there)
        yield
        return
    with open(Path(tempfile.gettempdir()) / "brachiation-ilqgld-ray-tests.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
