"""The brachiating robot's recipes on top of the generic packages.

* :mod:`~agents.brachiation.problem` — builds the hybrid problems (dynamics, costs, grasp
  transitions) of the swing-up, the brachiations and the multi-phase movement;
* :mod:`~agents.brachiation.planning` — the planning recipe (initial guesses, temporal
  optimisation, regridding);
* :mod:`~agents.brachiation.executor` — runs a feedback law on the Gymnasium env.
"""
