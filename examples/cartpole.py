r"""A cart-pole balancing near upright (the classical benchmark of Barto, Sutton and Anderson, 1983).

A cart of mass ``cart_mass`` on a track, pushed by a horizontal force in [-10, 10] N, carries a
pole of mass ``pole_mass`` whose centre of mass is ``half_length`` from the pivot (a uniform rod);
x = (position [m], velocity [m/s], angle from upright [rad], angular rate [rad/s]). With
:math:`M = m_c + m_p`, :math:`s = \sin\theta`, :math:`c = \cos\theta` and
:math:`D = l (4/3 - m_p c^2 / M)` the dynamics are affine in the force F:
:math:`\ddot\theta = (g s - c (F + m_p l \dot\theta^2 s) / M) / D`,
:math:`\ddot p = (F + m_p l (\dot\theta^2 s - \ddot\theta c)) / M`. The task: bring the pole
upright and the cart back to the origin, at rest. Train it (from the repository root)::

    sacclf train --env examples.cartpole:CartPole --steps 6000 --out runs/cartpole
"""

from __future__ import annotations

import math

import numpy as np

from sacclf_core.systems import System


class CartPole(System):
    """Cart-pole near upright: x = (p, v, theta, omega), u = force on the cart in N."""

    name = "cartpole"
    state_labels = ("p [m]", "v [m/s]", "theta [rad]", "omega [rad/s]")
    action_labels = ("force [N]",)
    desired_state = (0.0, 0.0, 0.0, 0.0)
    action_low, action_high = (-10.0,), (10.0,)
    divergence_bound = 5.0
    kick_max = 0.5

    cart_mass, pole_mass, half_length, gravity = 1.0, 0.1, 0.5, 9.81

    def _terms(self, x: np.ndarray) -> tuple[float, float, float, float]:
        """theta'' and p'' at F = 0, and their derivatives with respect to F."""
        _, _, theta, omega = x
        s, c = math.sin(theta), math.cos(theta)
        mp, ell, total = self.pole_mass, self.half_length, self.cart_mass + self.pole_mass
        den = ell * (4.0 / 3.0 - mp * c * c / total)
        th0 = (self.gravity * s - c * mp * ell * omega * omega * s / total) / den
        th_f = -c / (total * den)
        p0 = mp * ell * (omega * omega * s - th0 * c) / total
        p_f = (1.0 - mp * ell * th_f * c) / total
        return th0, th_f, p0, p_f

    def f(self, x: np.ndarray) -> list[float]:
        th0, _, p0, _ = self._terms(x)
        return [x[1], p0, x[3], th0]

    def g(self, x: np.ndarray) -> list[list[float]]:
        _, th_f, _, p_f = self._terms(x)
        return [[0.0], [p_f], [0.0], [th_f]]

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform([-0.5, -0.3, -0.15, -0.3], [0.5, 0.3, 0.15, 0.3])
