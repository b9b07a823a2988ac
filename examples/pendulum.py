r"""A torque-limited inverted pendulum, balanced upright.

A point mass ``mass`` on a massless rod of length ``length`` with viscous friction ``friction``
at the pivot; ``theta`` is the angle from upright (rad), ``omega`` its rate (rad/s), the input a
pivot torque in [-u_max, u_max] N m: :math:`m l^2 \ddot\theta = m g l \sin\theta - b \dot\theta + u`.
The limit, 5 N m against a gravity torque of up to 9.81 N m, holds the pendulum still only within
30 degrees of upright; from the outer start states (17 degrees, falling at 0.5 rad/s) LQR's
command saturates. The manual's tutorial (docs/tutorial-own-plant.md) takes it end to end.

Train it (from the repository root)::

    sacclf train --env examples.pendulum:Pendulum --steps 5000 --out runs/pendulum
"""

from __future__ import annotations

import math

import numpy as np

from sacclf_core.systems import System


class Pendulum(System):
    """Inverted pendulum: x = (theta, omega), x_d = upright at rest, u = pivot torque."""

    name = "pendulum"
    state_labels = ("theta [rad]", "omega [rad/s]")
    action_labels = ("torque [N m]",)
    desired_state = (0.0, 0.0)
    action_low, action_high = (-5.0,), (5.0,)
    divergence_bound = 10.0
    kick_max = 1.0

    mass, length, friction, gravity = 1.0, 1.0, 0.1, 9.81

    def f(self, x: np.ndarray) -> list[float]:
        theta, omega = x
        inertia = self.mass * self.length**2
        return [omega, (self.mass * self.gravity * self.length * math.sin(theta) - self.friction * omega) / inertia]

    def g(self, x: np.ndarray) -> list[list[float]]:
        return [[0.0], [1.0 / (self.mass * self.length**2)]]

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.5, 0.5)])
