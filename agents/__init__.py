"""Solvers and learners: hybrid iLQR with temporal optimisation, LWPR, plan execution.

The solver modules (``ocp``, ``ilqr``, ``temporal``, ``costs``, ``models``, ``lwpr``,
``executor``) know nothing about the brachiator; ``problem`` and ``planning`` build and solve
the brachiation problems. Import what you need from the submodules, e.g.
``from agents.ilqr import solve``; the most used names are re-exported here.
"""

from .executor import Execution, FeedbackPlan, execute_plan
from .ilqr import ILQRResult, ILQRSettings, solve
from .lwpr import LWPR
from .ocp import HybridProblem, Phase, Switch
from .temporal import TemporalResult, TemporalSettings, optimise_durations

__all__ = [
    "Execution",
    "FeedbackPlan",
    "HybridProblem",
    "ILQRResult",
    "ILQRSettings",
    "LWPR",
    "Phase",
    "Switch",
    "TemporalResult",
    "TemporalSettings",
    "execute_plan",
    "optimise_durations",
    "solve",
]
