r"""The CLF condition the certified region bounds (:mod:`sacclf_core.region`): its value divided by V
at a state under a command, for the sampled or the continuous condition, on the nominal model, the
best command at a state, and the states' linearisations it needs. More:
docs/safety-filter.md#the-certified-region.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sacclf_core.clf import QuadraticCLF
from sacclf_core.errors import SacClfError
from sacclf_core.safety._linalg import box_qp
from sacclf_core.safety.condition import Linearisation, SampledCondition
from sacclf_core.systems.base import ControlAffineSystem


@dataclass
class Point:
    """The CLF at one state of a cell: x, e(x), its Jacobian, V, and the Lie derivatives (continuous)."""

    x: np.ndarray
    e: np.ndarray
    Je: np.ndarray
    V: float
    Lf: float = math.nan
    Lg: np.ndarray | None = None
    limits: object | None = None


@dataclass
class Points:
    """:class:`Point` s stacked: x (N, n), e (N, k), V (N,), L_fV (N,), L_gV (N, m), the Jacobians
    and input limits as lists."""

    x: np.ndarray
    e: np.ndarray
    V: np.ndarray
    Lf: np.ndarray
    Lg: np.ndarray
    Je: list[np.ndarray]
    limits: list[object | None]

    @classmethod
    def of(cls, pts: list[Point]) -> Points:
        return cls(np.array([p.x for p in pts]), np.array([p.e for p in pts]), np.array([p.V for p in pts]),
                   np.array([p.Lf for p in pts]), np.array([p.Lg for p in pts]), [p.Je for p in pts],
                   [p.limits for p in pts])


class ScaledCondition:
    r"""The CLF condition of one kind at one eta0, divided by V.

    ``"continuous"``: :math:`\phi(x, u) = (L_fV + L_gV u) / V`, met when :math:`\phi \le -\eta_0`.
    ``"sampled"``: :math:`\phi(x, u) = V(e(\hat x_{k+1}(u))) / V` with the nominal RK4 step over
    ``dt`` (the filter's exact prediction), met when :math:`\phi \le e^{-\eta_0 \Delta t}`.
    """

    def __init__(self, system: ControlAffineSystem, clf: QuadraticCLF, dt: float, condition: str, eta0: float) -> None:
        P = np.asarray(clf.P, dtype=np.float64)
        self.system, self.P, self.dt, self.condition, self.eta0 = system, P, dt, condition, eta0
        #: the linearisation at x_d and u_eq, in error coordinates
        self.A, self.B = np.asarray(clf.A, dtype=np.float64), np.asarray(clf.B, dtype=np.float64)
        self.lo = np.asarray(system.action_low, dtype=np.float64)
        self.hi = np.asarray(system.action_high, dtype=np.float64)
        trim = getattr(system, "equilibrium_input", None)
        u_eq = np.array(trim(), dtype=np.float64) if trim is not None else np.zeros(system.m)
        self.u_eq = np.clip(u_eq, self.lo, self.hi)
        self.K = np.asarray(clf.K, dtype=np.float64)
        self._P2 = 2.0 * P
        self._rows = bool(getattr(system, "has_input_constraints", lambda: False)())
        self._sampled = SampledCondition(system, P, dt, self.lo, self.hi)
        self.tau = self.threshold(eta0)

    def threshold(self, eta: float) -> float:
        """The largest phi that meets the condition at decay rate ``eta``."""
        return -eta if self.condition == "continuous" else math.exp(-eta * self.dt)

    def eta_of(self, phi: float) -> float:
        """The largest eta0 at which a command with scaled value ``phi`` meets the condition."""
        if self.condition == "continuous":
            return -phi
        return math.inf if phi <= 0.0 else -math.log(phi) / self.dt

    def margin(self, point: Point, phi: float) -> float:
        """The condition's value in V/s at the configured eta0 (<= 0: met), as the filter's q."""
        if self.condition == "continuous":
            return (phi + self.eta0) * point.V
        return (phi - self.tau) * point.V / self.dt

    def at(self, x: np.ndarray) -> Point:
        """The CLF at state ``x``."""
        sys = self.system
        if self.condition == "continuous":
            lin = Linearisation.at(sys, self._P2, x)
            pt = Point(x, lin.e, lin.Je, lin.V, lin.Lf, lin.Lg)
        else:
            e, Je = sys.error(x), sys.error_jacobian(x)
            Pe = self.P @ e
            pt = Point(x, e, Je, float(e @ Pe), Lg=2.0 * ((Pe @ Je) @ sys.g(x)))
        if self._rows:
            pt.limits = sys.input_limits(x)
        return pt

    def value(self, pt: Point, u: np.ndarray) -> float:
        """phi(x, u)."""
        if self.condition == "continuous":
            return (pt.Lf + float(pt.Lg @ u)) / pt.V
        sys, x = self.system, pt.x
        x_pred = np.array(sys.nominal_step_floats(x.tolist(), u.tolist(), self.dt))
        e = pt.e + pt.Je @ (x_pred - x)
        return float(e @ self.P @ e) / pt.V

    def values(self, pts: Points, U: np.ndarray) -> np.ndarray:
        """phi at each point under the command of the same row of ``U`` (N, m); (N,)."""
        if self.condition == "continuous":
            return (pts.Lf + np.einsum("ij,ij->i", pts.Lg, U)) / pts.V
        sys, dt = self.system, self.dt
        X_pred = np.array([sys.nominal_step_floats(x, u, dt) for x, u in zip(pts.x.tolist(), U.tolist(), strict=True)])
        E = pts.e + np.einsum("ikn,in->ik", np.array(pts.Je), X_pred - pts.x)
        return np.einsum("ij,jk,ik->i", E, self.P, E) / pts.V

    def admits_all(self, pts: Points, U: np.ndarray) -> bool:
        """Whether every row of ``U``, commands of the box, meets the system's input limits at its point."""
        return all(lim is None or lim.admits(u) for lim, u in zip(pts.limits, U, strict=True))  # type: ignore

    def admits(self, pt: Point, u: np.ndarray) -> bool:
        """Whether ``u``, a command of the box, meets the system's input limits at the point."""
        return pt.limits is None or pt.limits.admits(u)  # type: ignore[attr-defined]

    def best(self, pt: Point) -> tuple[np.ndarray, float]:
        """The command of least phi at the point and its phi: exact for the continuous condition
        (a vertex of the box, or of the box and the input limits), for the sampled one the minimiser
        of V at the prediction linearised in u, re-linearised once at its answer (the best of the
        commands tried is kept)."""
        if self.condition == "continuous":
            if pt.limits is not None:
                u = pt.limits.minimise(pt.Lg, self.u_eq)  # type: ignore[attr-defined]
            else:
                u = np.where(pt.Lg > 0.0, self.lo, self.hi)
            return u, self.value(pt, u)
        u = np.clip(self.u_eq, self.lo, self.hi)
        if pt.limits is not None:
            u = pt.limits.project(u)  # type: ignore[attr-defined]
        best = (u, self.value(pt, u))
        for _ in range(2):
            u = self._quadratic_minimiser(pt, u)
            phi = self.value(pt, u)
            if phi < best[1]:
                best = (u, phi)
        return best

    def _quadratic_minimiser(self, pt: Point, u0: np.ndarray) -> np.ndarray:
        """argmin over the admissible commands of V(e0 + G u), the RK4 prediction linearised at u0."""
        sys, x = self.system, pt.x
        x_pred = np.array(sys.nominal_step_floats(x.tolist(), u0.tolist(), self.dt))
        e_pred = pt.e + pt.Je @ (x_pred - x)
        G = self._sampled.predict_jacobian(x, u0, pt.Je, x_pred)
        e0 = e_pred - G @ u0
        PG = self.P @ G
        Q = G.T @ PG
        Q = 0.5 * (Q + Q.T) + 1e-12 * (float(np.trace(Q)) + 1e-300) * np.eye(len(u0))
        r = -(e0 @ PG)
        try:
            if pt.limits is not None:
                from sacclf_core.systems.inputs import solve_qp

                return solve_qp(pt.limits, 2.0 * Q, -2.0 * r)  # type: ignore[arg-type]
            return box_qp(Q, r, self.lo, self.hi, np.clip(u0, self.lo, self.hi))
        except (SacClfError, np.linalg.LinAlgError, ValueError):
            return u0


__all__ = ["Point", "Points", "ScaledCondition"]
