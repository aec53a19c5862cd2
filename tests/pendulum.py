"""A small test dynamics shared by the solver tests: a damped pendulum with torque input."""

from __future__ import annotations

import numpy as np


class Pendulum:
    """θ̈ = −(g/l) sin θ − b θ̇ + u (unit inertia); a batched :class:`agents.control.types.Dynamics`."""

    n_x, n_u = 2, 1

    def __init__(self, g: float = 9.81, b: float = 0.1) -> None:
        self.g, self.b = g, b

    def f(self, x, u):
        return np.stack([x[:, 1], -self.g * np.sin(x[:, 0]) - self.b * x[:, 1] + u[:, 0]], axis=1)

    def linearize(self, x, u):
        n = x.shape[0]
        fx = np.zeros((n, 2, 2))
        fx[:, 0, 1] = 1.0
        fx[:, 1, 0] = -self.g * np.cos(x[:, 0])
        fx[:, 1, 1] = -self.b
        fu = np.zeros((n, 2, 1))
        fu[:, 1, 0] = 1.0
        return self.f(x, u), fx, fu

    def f_x(self, x, u):
        return self.linearize(x, u)[1]

    def f_u(self, x, u):
        return self.linearize(x, u)[2]
