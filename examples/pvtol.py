r"""The planar vertical take-off and landing aircraft (PVTOL), hovering, with its real thrust limits.

The model, its parameters and its input limits are those of python-control's PVTOL example
(``examples/pvtol.py`` of the python-control project, after Astrom and Murray, *Feedback
Systems*); this module is written here from its equations. With x = (x, y, theta, xdot, ydot,
thetadot) and u = (F1, F2) in N, the thrust across and along the body axis applied r below the
centre of mass:  m xddot = F1 cos(theta) - F2 sin(theta) - c xdot,  m yddot = F1 sin(theta) +
F2 cos(theta) - m g - c ydot,  J thetaddot = r F1. Hover needs the trim input u_eq = (0, m g),
declared here, so that the commands, the box and the cost are the physical thrusts. The limits:
0 <= F2 <= 1.5 m g, and the cone |F1| <= 0.1 F2 as input limits A u <= b beyond the box, which
route the filter's QPs to the polytope solver (docs/tutorial-own-plant.md). Train it::

    sacclf train --env examples.pvtol:PVTOL --steps 10000 --out runs/pvtol
"""

from __future__ import annotations

import math

import numpy as np

from sacclf_core.systems import System

#: python-control's parameters: mass [kg], pitch inertia [kg m^2], arm [m], gravity [m/s^2], damping [N s/m]
MASS, INERTIA, ARM, GRAVITY, DAMPING = 4.0, 0.0475, 0.25, 9.8, 0.05
#: the largest thrust along the body axis, 1.5 m g, and the cone |F1| <= CONE F2
F2_MAX = 1.5 * MASS * GRAVITY
CONE = 0.1


class PVTOL(System):
    """The PVTOL at hover: x = (x, y, theta, xdot, ydot, thetadot), u = (F1, F2) in N."""

    name = "pvtol"
    state_labels = ("x [m]", "y [m]", "theta [rad]", "xdot [m/s]", "ydot [m/s]", "thetadot [rad/s]")
    action_labels = ("F1 [N]", "F2 [N]")
    desired_state = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    # the box: F2 in [0, 1.5 m g], and F1 within the widest the cone allows; the cone is a row below
    action_low, action_high = (-CONE * F2_MAX, 0.0), (CONE * F2_MAX, F2_MAX)
    #: hover: no lateral thrust, the weight carried by F2
    u_eq = (0.0, MASS * GRAVITY)
    divergence_bound = 10.0
    kick_max = 0.5

    mass, inertia, arm, gravity, damping = MASS, INERTIA, ARM, GRAVITY, DAMPING

    def f(self, x: np.ndarray) -> list[float]:
        c = self.damping / self.mass
        return [x[3], x[4], x[5], -c * x[3], -self.gravity - c * x[4], 0.0]

    def g(self, x: np.ndarray) -> list[list[float]]:
        s, co = math.sin(x[2]), math.cos(x[2])
        m = self.mass
        return [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [co / m, -s / m], [s / m, co / m], [self.arm / self.inertia, 0.0]]

    def input_constraints(self, x: np.ndarray) -> tuple[list[list[float]], list[float]]:
        """The thrust cone |F1| <= 0.1 F2 as two rows: F1 - 0.1 F2 <= 0 and -F1 - 0.1 F2 <= 0."""
        return [[1.0, -CONE], [-1.0, -CONE]], [0.0, 0.0]

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """Up to 1 m off the hover point, 0.1 rad of pitch, slow."""
        return rng.uniform([-1.0, -1.0, -0.1, -0.2, -0.2, -0.2], [1.0, 1.0, 0.1, 0.2, 0.2, 0.2])


class PVTOLControlWeights(PVTOL):
    """The PVTOL with python-control's own LQR weights for its CLF, Q = diag(100, 10, 2 pi / 5, 0, 0, 0)
    and R = diag(0.1, 1): a CLF whose decrease at eta0 needs more thrust than the limits give at
    some start states (``sacclf check --env examples.pvtol:PVTOLControlWeights`` says which share)."""

    name = "pvtol-control-weights"
    lqr_Q = np.diag([100.0, 10.0, 2.0 * math.pi / 5.0, 0.0, 0.0, 0.0])
    lqr_R = np.diag([0.1, 1.0])
