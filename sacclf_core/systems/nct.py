r"""The nonlinear control test (NCT) system of Vamvoudakis and Lewis (2010).

.. math::  \dot x_1 = -x_1 + x_2, \quad
           \dot x_2 = -\tfrac12 x_1 - \tfrac12 x_2 (1 - (\cos 2x_1 + 2)^2) + (\cos 2x_1 + 2)\,u

with :math:`u \in [-10, 10]`; for the cost :math:`\int x^\top x + u^2\,dt` the optimum is known:
:math:`V^*(x) = \tfrac12 x_1^2 + x_2^2`, :math:`u^*(x) = -(\cos 2x_1 + 2)\, x_2`. Bias presets of
the true plant: ``"weak-actuator"``, ``"drift"``, ``"both"``
(docs/design-notes.md#sacclf_core.systems.nct).
"""

from __future__ import annotations

import math

import numpy as np

from sacclf_core.systems.base import CompiledModel, ControlAffineSystem
from sacclf_core.validation import check_real


class NCT(ControlAffineSystem):
    """The 2-state, 1-input NCT system; x_d = 0 and e = x."""

    name = "nct"
    n = 2
    m = 1
    k = 2
    bias_presets = ("none", "weak-actuator", "drift", "both")
    default_dt = 0.05
    default_horizon = 200
    kick_states = (0, 1)
    kick_max = 4.0

    def __init__(
        self,
        *,
        bias: str = "none",
        u_max: float = 10.0,
        actuator_gain: float = 0.7,
        drift: float = 0.5,
        init_range: float = 2.0,
    ) -> None:
        super().__init__(bias=bias)
        u_max = check_real("u_max", u_max, low=0.0, low_open=True)
        self.actuator_gain = check_real("actuator_gain", actuator_gain, low=0.0, high=2.0)
        self.drift = check_real("drift", drift, low=-10.0, high=10.0)
        self.init_range = check_real("init_range", init_range, low=0.0, low_open=True)
        self.action_low = np.array([-u_max])
        self.action_high = np.array([u_max])
        self.lqr_Q = np.eye(2)
        self.lqr_R = np.eye(1)
        self.cost_R = np.eye(1)
        self._xd = np.zeros(2)
        self._eye = np.eye(2)
        self._eye.flags.writeable = False

    def f(self, x: np.ndarray) -> np.ndarray:
        return np.array(self.nominal_floats([float(x[0]), float(x[1])], [0.0]))

    def g(self, x: np.ndarray) -> np.ndarray:
        return np.array([[0.0], [math.cos(2.0 * float(x[0])) + 2.0]])

    def nominal_dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array(self.nominal_floats([float(x[0]), float(x[1])], [float(u[0])]))

    def nominal_floats(self, x: list[float], u: list[float]) -> list[float]:
        x1, x2 = x
        c = math.cos(2.0 * x1) + 2.0
        return [-x1 + x2, -0.5 * x1 - 0.5 * x2 * (1.0 - c * c) + c * u[0]]

    def bias(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        d = np.zeros(2)
        if self.bias_name in ("weak-actuator", "both"):
            d += (self.actuator_gain - 1.0) * (self.g(x) @ u)
        if self.bias_name in ("drift", "both"):
            d[1] += self.drift * float(x[1])
        return d

    def compiled_model(self) -> CompiledModel | None:
        """The kernel's ``"nct"`` model (it has no parameters: u_max is the filter's box)."""
        return CompiledModel("nct") if self._is_model_of(NCT) else None

    def error(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=np.float64)

    def error_jacobian(self, x: np.ndarray) -> np.ndarray:
        return self._eye

    def state_from_error(self, e: np.ndarray) -> np.ndarray:
        return np.asarray(e, dtype=np.float64).copy()

    @property
    def x_desired(self) -> np.ndarray:
        return self._xd.copy()

    def state_cost(self, x: np.ndarray) -> float:
        return float(x[0] * x[0] + x[1] * x[1])

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-self.init_range, self.init_range, size=2)

    def is_diverged(self, x: np.ndarray) -> bool:
        return not bool(np.all(np.isfinite(x))) or float(np.max(np.abs(x))) > 20.0

    # -------------------------------------------------------------- known optimum
    @staticmethod
    def optimal_value(x: np.ndarray) -> float:
        """V*(x) = x1^2 / 2 + x2^2 for the cost integral(x'x + u^2)."""
        return 0.5 * float(x[0]) ** 2 + float(x[1]) ** 2

    @staticmethod
    def optimal_control(x: np.ndarray) -> np.ndarray:
        """u*(x) = -(cos(2 x1) + 2) x2, unsaturated, (1,)."""
        return np.array([-(math.cos(2.0 * float(x[0])) + 2.0) * float(x[1])])
