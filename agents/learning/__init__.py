"""Generic learning; knows no robot.

* :mod:`~agents.learning.lwpr` — Locally Weighted Projection Regression (incremental, analytic
  Jacobians, npz format; see ``docs/lwpr.md``);
* :mod:`~agents.learning.composite` — the composite model of eq. (8): nominal dynamics plus a
  learned residual, as one more ``Dynamics`` for the planner.
"""

from .composite import ResidualDynamics
from .lwpr import LWPR

__all__ = ["LWPR", "ResidualDynamics"]
