"""Solvers and learners for multi-phase optimal control with learned dynamics.

The package is layered; imports only run downwards (a test holds this):

* :mod:`agents.control` — generic optimal control that knows no robot: the ``Dynamics`` and
  ``Cost`` protocols, hybrid problems (phases and switches), named costs, models,
  discretisation, the box-QP, the hybrid iLQR and temporal optimisation, the feedback law.
* :mod:`agents.learning` — generic learning that knows no robot: LWPR and the composite model
  of eq. (8) (nominal dynamics plus a learned residual).
* :mod:`agents.brachiation` — the robot's recipes: problem builder, planning recipe and the
  executor that runs a feedback law on the Gymnasium env.

The most used names are re-exported here.
"""

from .brachiation.executor import Execution, execute_plan
from .control.feedback import FeedbackPlan
from .control.ilqr import ILQRResult, ILQRSettings, solve
from .control.ocp import HybridProblem, Phase, Switch
from .control.temporal import TemporalResult, TemporalSettings, optimise_durations
from .learning.composite import ResidualDynamics
from .learning.lwpr import LWPR

__all__ = [
    "Execution",
    "FeedbackPlan",
    "HybridProblem",
    "ILQRResult",
    "ILQRSettings",
    "LWPR",
    "Phase",
    "ResidualDynamics",
    "Switch",
    "TemporalResult",
    "TemporalSettings",
    "execute_plan",
    "optimise_durations",
    "solve",
]
