"""Generic optimal control; knows no robot.

* :mod:`~agents.control.types` — the ``Dynamics``/``Cost``/``Transition`` protocols and aliases;
* :mod:`~agents.control.ocp` — hybrid problems: phases, switches (guard + reset map);
* :mod:`~agents.control.costs` — named, weighted quadratic cost terms;
* :mod:`~agents.control.models` — linear and finite-difference dynamics;
* :mod:`~agents.control.discretisation` — Euler/RK4 steps and their Jacobians (eq. 12);
* :mod:`~agents.control.boxqp` — the projected-Newton box QP of the backward pass;
* :mod:`~agents.control.ilqr` — the hybrid iLQR: rollout, linearize, backward pass, line search, solve;
* :mod:`~agents.control.temporal` — temporal optimisation of the phase durations (eq. 20);
* :mod:`~agents.control.feedback` — the feedback law of a plan.
"""

from .boxqp import BoxQPResult, BoxQPSettings, box_qp
from .feedback import FeedbackPlan
from .ilqr import ILQRResult, ILQRSettings, solve
from .ocp import HybridProblem, Phase, Switch
from .temporal import TemporalResult, TemporalSettings, optimise_durations

__all__ = [
    "BoxQPResult",
    "BoxQPSettings",
    "FeedbackPlan",
    "HybridProblem",
    "ILQRResult",
    "ILQRSettings",
    "Phase",
    "Switch",
    "TemporalResult",
    "TemporalSettings",
    "box_qp",
    "optimise_durations",
    "solve",
]
