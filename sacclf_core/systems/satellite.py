r"""Rigid-body satellite attitude: unit quaternion kinematics and Euler's equations.

State ``x = [q0, q1, q2, q3, wx, wy, wz]``: the attitude quaternion **scalar last** relative to the
target frame and the body rates in rad/s; target ``q = [0, 0, 0, 1]``, ``w = 0``; torques in
``[-0.5, 0.5]^3`` N m, :math:`J \dot\omega = -\omega \times (J \omega) + u`. The error
``e = [sign(q3) q_v, w]`` goes the short way round, and the quaternion is renormalised after every
step. Bias presets of the true plant: ``"inertia"``, ``"torque"``, ``"both"``. The equations and the
presets' values: docs/design-notes.md#sacclf_core.systems.satellite.
"""

from __future__ import annotations

import math

import numpy as np

from sacclf_core.errors import ConfigError
from sacclf_core.systems.base import CompiledModel, ControlAffineSystem
from sacclf_core.validation import check_real, check_vector

PAPER_INERTIA = (1.233, 0.163, 1.127)


class Satellite(ControlAffineSystem):
    """Attitude regulation of a rigid satellite with a diagonal inertia matrix."""

    name = "satellite"
    n = 7
    m = 3
    k = 6
    bias_presets = ("none", "inertia", "torque", "both")
    default_dt = 0.05
    default_horizon = 400
    kick_states = (4, 5, 6)  # an angular-velocity impulse
    kick_max = 2.0
    kick_unit = "rad/s"

    def __init__(
        self,
        *,
        bias: str = "none",
        inertia: tuple[float, float, float] = PAPER_INERTIA,
        u_max: float = 0.5,
        inertia_scale: tuple[float, float, float] = (1.3, 0.9, 1.2),
        disturbance: tuple[float, float, float] = (0.02, -0.02, 0.01),
        max_angle: float = math.pi / 2,
        max_rate: float = 0.1,
    ) -> None:
        super().__init__(bias=bias)
        J = check_vector("inertia", inertia, 3)
        if np.any(J <= 0):
            raise ConfigError(f"inertia must be positive, in (0, inf) kg m^2 on each axis, got {J.tolist()}")
        scale = check_vector("inertia_scale", inertia_scale, 3)
        if np.any(scale <= 0):
            raise ConfigError(f"inertia_scale must be in (0, inf) on each axis, got {scale.tolist()}")
        u_max = check_real("u_max", u_max, low=0.0, low_open=True)
        self.J = J
        self._J = tuple(J.tolist())
        self.J_inv = 1.0 / J
        self.J_true = J * scale
        self.disturbance = check_vector("disturbance", disturbance, 3)
        self.max_angle = check_real("max_angle", max_angle, low=0.0, high=math.pi)
        self.max_rate = check_real("max_rate", max_rate, low=0.0)
        self.action_low = np.full(3, -u_max)
        self.action_high = np.full(3, u_max)
        self.lqr_Q = 0.5 * np.eye(6)
        self.lqr_R = np.eye(3)
        self.cost_R = np.eye(3)
        g = np.zeros((7, 3))
        g[4:, :] = np.diag(self.J_inv)
        g.flags.writeable = False
        self._g = g
        self._xd = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])

    # ----------------------------------------------------------------- dynamics
    def f(self, x: np.ndarray) -> np.ndarray:
        return np.array(self.nominal_floats(np.asarray(x, dtype=np.float64).tolist(), [0.0, 0.0, 0.0]))

    def nominal_dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array(self.nominal_floats(np.asarray(x, dtype=np.float64).tolist(),
                                            np.asarray(u, dtype=np.float64).tolist()))

    def nominal_floats(self, x: list[float], u: list[float]) -> list[float]:
        q0, q1, q2, q3, wx, wy, wz = x
        ux, uy, uz = u
        J0, J1, J2 = self._J
        # w x (J w), written out: np.cross costs more than the rest of this function.
        h0, h1, h2 = J0 * wx, J1 * wy, J2 * wz
        return [
            0.5 * (q3 * wx + q1 * wz - q2 * wy),
            0.5 * (q3 * wy + q2 * wx - q0 * wz),
            0.5 * (q3 * wz + q0 * wy - q1 * wx),
            -0.5 * (q0 * wx + q1 * wy + q2 * wz),
            (ux - (wy * h2 - wz * h1)) / J0,
            (uy - (wz * h0 - wx * h2)) / J1,
            (uz - (wx * h1 - wy * h0)) / J2,
        ]

    def g(self, x: np.ndarray) -> np.ndarray:
        return self._g

    def bias(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        w = np.asarray(x[4:], dtype=np.float64)
        torque = np.asarray(u, dtype=np.float64)
        if self.bias_name in ("torque", "both"):
            torque = torque + self.disturbance
        J_true = self.J_true if self.bias_name in ("inertia", "both") else self.J
        wdot_true = (torque - np.cross(w, J_true * w)) / J_true
        wdot_nominal = (np.asarray(u, dtype=np.float64) - np.cross(w, self.J * w)) * self.J_inv
        d = np.zeros(7)
        d[4:] = wdot_true - wdot_nominal
        return d

    def normalize_state(self, x: np.ndarray) -> np.ndarray:
        return np.array(self.normalize_floats(np.asarray(x, dtype=np.float64).tolist()))

    def normalize_floats(self, x: list[float]) -> list[float]:
        q0, q1, q2, q3 = x[:4]
        norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        if norm > 0.0 and math.isfinite(norm):
            return [q0 / norm, q1 / norm, q2 / norm, q3 / norm, *x[4:]]
        return list(x)

    # ----------------------------------------------------------------- error state
    def compiled_model(self) -> CompiledModel | None:
        """The kernel's ``"satellite"`` model with this nominal inertia J."""
        return CompiledModel("satellite", self._J) if self._is_model_of(Satellite) else None

    def canonical_state(self, x: np.ndarray) -> np.ndarray:
        """x with the quaternion of non-negative scalar part (q and -q are one attitude)."""
        if float(x[3]) >= 0.0:
            return x
        return np.concatenate([-x[:4], x[4:]])

    def error(self, x: np.ndarray) -> np.ndarray:
        s = 1.0 if float(x[3]) >= 0.0 else -1.0
        return np.array([s * float(x[0]), s * float(x[1]), s * float(x[2]),
                         float(x[4]), float(x[5]), float(x[6])])

    def error_jacobian(self, x: np.ndarray) -> np.ndarray:
        s = 1.0 if float(x[3]) >= 0.0 else -1.0
        Je = np.zeros((6, 7))
        Je[0, 0] = Je[1, 1] = Je[2, 2] = s
        Je[3, 4] = Je[4, 5] = Je[5, 6] = 1.0
        return Je

    def state_from_error(self, e: np.ndarray) -> np.ndarray:
        qv = np.asarray(e[:3], dtype=np.float64)
        s2 = float(qv @ qv)
        if s2 > 1.0:
            raise ConfigError(f"error quaternion vector part must have norm <= 1, got {math.sqrt(s2):.3g}")
        return np.concatenate([qv, [math.sqrt(1.0 - s2)], np.asarray(e[3:], dtype=np.float64)])

    # ----------------------------------------------------------------- task
    @property
    def x_desired(self) -> np.ndarray:
        return self._xd.copy()

    def state_cost(self, x: np.ndarray) -> float:
        return float(x[0] ** 2 + x[1] ** 2 + x[2] ** 2 + x[4] ** 2 + x[5] ** 2 + x[6] ** 2)

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0.0, self.max_angle)
        q = np.concatenate([axis * math.sin(angle / 2), [math.cos(angle / 2)]])
        w = rng.uniform(-self.max_rate, self.max_rate, size=3)
        return np.concatenate([q, w])

    def is_diverged(self, x: np.ndarray) -> bool:
        return not bool(np.all(np.isfinite(x))) or float(np.max(np.abs(x[4:]))) > 20.0

    def kinetic_energy(self, x: np.ndarray) -> float:
        """Rotational kinetic energy w' J w / 2 in J (nominal inertia)."""
        w = np.asarray(x[4:], dtype=np.float64)
        return 0.5 * float(w @ (self.J * w))
