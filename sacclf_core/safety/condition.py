r"""The two CLF conditions of the filter as objects that build and solve their constraint:
:class:`ContinuousCondition` (the paper's, Vdot <= -eta V at the start of the step, affine in u)
and :class:`SampledCondition` (the default: V's decrease over the held step at the nominal RK4
prediction, linearised in u and solved by a chord iteration whose fixed point is exact). With the
learned model both take a :class:`~sacclf_core.safety.mismatch.Correction` and stay in their QP
family. The maths: the manual's page on the safety filter; the reasons for the default (decision
7 of docs/ARCHITECTURE.md) and the rest: docs/design-notes.md#sacclf_core.safety.condition.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sacclf_core.safety.affine import QPSolution
from sacclf_core.safety.mismatch import Correction, robust_target
from sacclf_core.safety.polytope import BACKEND as POLYTOPE
from sacclf_core.safety.polytope import solve_polytope, solve_polytope_affine
from sacclf_core.safety.qp import SAMPLED_SOLVERS, SOLVERS
from sacclf_core.safety.sampled import QuadraticConstraint
from sacclf_core.systems.base import ControlAffineSystem
from sacclf_core.systems.inputs import InputLimits

#: The sampled condition with the ``"rk4"`` predictor re-linearises the nominal step at the last
#: solution until the command moves by less than SAMPLED_UTOL times the box width, at most
#: SAMPLED_MAX_ITER times.
SAMPLED_MAX_ITER = 8
SAMPLED_UTOL = 1e-6


@dataclass(frozen=True)
class Linearisation:
    """The CLF at one state: what both conditions build their constraint from.

    Attributes:
        x: (n,) the state.
        V: V(e(x)).
        Lf: L_fV(x).
        Lg: (m,) L_gV(x).
        e: (k,) the error e(x).
        Je: (k, n) its Jacobian de/dx(x).
        limits: the input limits beyond the box at x, or None (the box only): with limits both
            conditions are solved by :func:`~sacclf_core.safety.polytope.solve_polytope`.
    """

    x: np.ndarray
    V: float
    Lf: float
    Lg: np.ndarray
    e: np.ndarray
    Je: np.ndarray
    limits: InputLimits | None = None

    @classmethod
    def at(cls, system: ControlAffineSystem, P2: np.ndarray, x: np.ndarray) -> Linearisation:
        """The linearisation at ``x`` for the CLF V(e) = e'Pe (``P2`` = 2 P)."""
        e, Je = system.error(x), system.error_jacobian(x)
        grad_e = P2 @ e
        V = 0.5 * float(grad_e @ e)
        grad_x = grad_e @ Je
        limits = system.input_limits(x) if system.has_input_constraints() else None
        return cls(x=x, V=V, Lf=float(grad_x @ system.f(x)), Lg=grad_x @ system.g(x), e=e, Je=Je, limits=limits)

    def corrected(self, corr: Correction | None, P2: np.ndarray, dt: float) -> tuple[float, np.ndarray, float]:
        """(L_fV, L_gV, tightening) of the continuous condition under ``corr``: the correction's
        rates (a + B u) / dt added to the derivatives along grad V = 2 P e, and 2 sqrt(V) margin / dt
        (the margin's bound on the change of V over the step, as a rate); the nominal ones for None."""
        if corr is None or corr.kind == "nominal":
            return self.Lf, self.Lg, 0.0
        grad_e = P2 @ self.e
        return (self.Lf + float(grad_e @ corr.a) / dt, self.Lg + (grad_e @ corr.B) / dt,
                2.0 * math.sqrt(max(self.V, 0.0)) * corr.margin / dt)


@dataclass(frozen=True)
class ConditionSolve:
    """What solving a condition's QP gave.

    Attributes:
        solution: the solver's answer (checked into the box by the filter).
        v_next_pred: V at the nominal prediction of the next state under the solution's u
            (sampled condition; NaN for the continuous one, which does not predict).
        x_pred: that prediction of the next state, or None when the filter's ``observe`` must
            predict it (continuous condition, or a command moved after the prediction).
        iterations: QP solves the step took (re-linearisations of the sampled condition).
    """

    solution: QPSolution
    v_next_pred: float = math.nan
    x_pred: np.ndarray | None = None
    iterations: int = 1


@dataclass(frozen=True)
class _Settled:
    """Where :meth:`SampledCondition._settle` ended the chord iteration."""

    u: np.ndarray
    x_pred: np.ndarray
    e_pred: np.ndarray
    moved: bool


class ContinuousCondition:
    """L_fV + L_gV u + eta V <= eps, at the start of the step (the paper's QP)."""

    name = "continuous"

    def __init__(self, lo: np.ndarray, hi: np.ndarray, P: np.ndarray | None = None, dt: float = 1.0) -> None:
        self.lo, self.hi = lo, hi
        self._P2 = None if P is None else 2.0 * np.asarray(P, dtype=np.float64)
        self.dt = dt

    def _terms(self, lin: Linearisation, corr: Correction | None) -> tuple[float, np.ndarray, float]:
        if corr is None or self._P2 is None:
            return lin.Lf, lin.Lg, 0.0
        return lin.corrected(corr, self._P2, self.dt)

    def constraint(self, lin: Linearisation, eta: float, corr: Correction | None = None) -> QuadraticConstraint:
        """The condition as q(u) = 2 (L_gV / 2)'u + (L_fV + eta V), H = 0 (exact)."""
        Lf, Lg, tight = self._terms(lin, corr)
        m = Lg.shape[0]
        return QuadraticConstraint(H=np.zeros((m, m)), h=0.5 * Lg, c=Lf + eta * lin.V + tight)

    def solve(self, lin: Linearisation, eta: float, u_bar: np.ndarray, weight: float, *, backend: str,
              k_eps: float, corr: Correction | None = None) -> ConditionSolve:
        """The QP on ``backend`` (the polytope solver for a state with input limits); raises what the solver raises."""
        Lf, Lg, tight = self._terms(lin, corr)
        if lin.limits is not None:
            sol = solve_polytope_affine(u_bar, Lg, Lf + eta * lin.V + tight, self.lo, self.hi, limits=lin.limits,
                                        weight=weight, k_eps=k_eps)
        else:
            sol = SOLVERS[backend](u_bar, Lg, Lf + eta * lin.V + tight, self.lo, self.hi, weight=weight, k_eps=k_eps)
        return ConditionSolve(sol)

    def feasible_mask(self, lin: Linearisation, eta: float, U: np.ndarray,
                      corr: Correction | None = None) -> np.ndarray:
        """Whether each row of ``U`` (N, m) meets the condition without slack; (N,) bool."""
        Lf, Lg, tight = self._terms(lin, corr)
        return Lf + U @ Lg + eta * lin.V + tight <= 0.0

    def measure(self, lin: Linearisation, eta: float, u: np.ndarray, predictor: str,
                corr: Correction | None = None) -> tuple[float, float]:
        """(q(u), NaN): the condition's value at ``u`` (``predictor`` is not used)."""
        Lf, Lg, tight = self._terms(lin, corr)
        return Lf + float(Lg @ u) + eta * lin.V + tight, math.nan


class SampledCondition:
    """The decrease of V over the held step, at the nominal prediction of the next state.

    Args:
        system: the nominal model.
        P: the CLF's matrix, V(e) = e'Pe.
        dt: the control period in s.
        lo, hi: (m,) the actuator box.
    """

    name = "sampled"

    def __init__(self, system: ControlAffineSystem, P: np.ndarray, dt: float, lo: np.ndarray,
                 hi: np.ndarray) -> None:
        self.system, self.P, self.dt, self.lo, self.hi = system, P, dt, lo, hi
        self._lo_l, self._hi_l = lo.tolist(), hi.tolist()
        #: forward-difference steps of the sensitivity, and the chord tolerance, in the box's units
        self._fd_steps = [1e-7 * max(float(w), 1e-12) for w in (hi - lo).tolist()]
        self._utol = SAMPLED_UTOL * float(np.max(hi - lo))

    # ----------------------------------------------------------------- the prediction
    def error_near(self, x: np.ndarray, x_new: np.ndarray) -> np.ndarray:
        """e(x_new) on the branch of x: e(x) + (de/dx)(x) (x_new - x), (k,).

        Exact for both systems, whose error is affine in x on each branch (the satellite's sign
        s = sign(q3) is taken from ``x``), so that the prediction stays smooth in u.
        """
        return self.system.error(x) + self.system.error_jacobian(x) @ (x_new - x)

    def target(self, eta: float, V: float, corr: Correction | None) -> float:
        """exp(-eta dt) V, tightened by the correction's margin (:func:`robust_target`)."""
        target = math.exp(-eta * self.dt) * V
        return target if corr is None else robust_target(target, corr.margin)

    def predict_jacobian(self, x: np.ndarray, u: np.ndarray, Je: np.ndarray | None = None,
                         x_u: np.ndarray | None = None) -> np.ndarray:
        """d e_pred / d u of the nominal RK4 step at u by forward differences, (k, m).

        ``Je`` is the error's Jacobian at x (the error is affine in the state on x's branch) and
        ``x_u`` the step at u, if known. Forward differences cost m float RK4 steps; their ~1e-7
        relative error only slows the chord iteration, whose fixed point does not depend on G.
        """
        sys, dt = self.system, self.dt
        Je = sys.error_jacobian(x) if Je is None else Je
        xl, ul = x.tolist(), u.tolist()
        base = (sys.step(x, u, dt, nominal=True) if x_u is None else x_u).tolist()
        cols = []
        for j, du in enumerate(self._fd_steps):
            u_j = list(ul)
            u_j[j] += du
            cols.append([(a - b) / du for a, b in zip(sys.nominal_step_floats(xl, u_j, dt), base, strict=True)])
        return Je @ np.array(cols).T

    # ----------------------------------------------------------------- the constraint
    def affine_constraint(
        self, e0: np.ndarray, G: np.ndarray, V: float, eta: float, *, like: QuadraticConstraint | None = None,
        PG: np.ndarray | None = None, target: float | None = None,
    ) -> QuadraticConstraint:
        r"""The condition for the affine prediction e_pred(u) = e0 + G u.

        .. math::  q(u) = \frac{(e_0 + G u)^\top P (e_0 + G u) - e^{-\eta \Delta t} V}{\Delta t}

        Args:
            e0: (k,) the prediction's offset.
            G: (k, m) its sensitivity to u.
            V: V(e(x)) now.
            eta: the decay rate in 1/s.
            like: a constraint built by this method with the same ``G``: its H (and what the
                solver derived from it) is reused, only h and c are computed.
            PG: ``P @ G``, if known.
            target: the right-hand side in place of exp(-eta dt) V (the tightened one).
        """
        P, dt = self.P, self.dt
        if PG is None:
            PG = P @ G
        h = (e0 @ PG) / dt
        c = (float(e0 @ P @ e0) - (math.exp(-eta * dt) * V if target is None else target)) / dt
        if like is not None:
            return like.with_linear(h, c)
        return QuadraticConstraint(H=(G.T @ PG) / dt, h=h, c=c)

    def constraint(self, lin: Linearisation, eta: float, u0: np.ndarray,
                   corr: Correction | None = None) -> QuadraticConstraint:
        """The condition with the RK4 prediction (corrected by ``corr``) linearised at ``u0`` (exact at ``u0``)."""
        x = lin.x
        x_pred = self.system.step(x, u0, self.dt, nominal=True)
        e_pred = lin.e + lin.Je @ (x_pred - x)
        G = self.predict_jacobian(x, u0, lin.Je, x_pred)
        if corr is not None:
            e_pred, G = e_pred + corr.offset(u0), G + corr.B
        return self.affine_constraint(e_pred - G @ u0, G, lin.V, eta, target=self.target(eta, lin.V, corr))

    def feasible_mask(self, lin: Linearisation, eta: float, U: np.ndarray,
                      corr: Correction | None = None) -> np.ndarray:
        """Whether each row of ``U`` (N, m) meets the condition at the exact RK4 prediction; (N,) bool."""
        sys, dt, x = self.system, self.dt, lin.x
        target = self.target(eta, lin.V, corr)
        xl = x.tolist()
        X = np.array([sys.nominal_step_floats(xl, u, dt) for u in U.tolist()])
        E = lin.e + (X - x) @ lin.Je.T
        if corr is not None:
            E = E + corr.a + U @ corr.B.T
        return np.einsum("ij,jk,ik->i", E, self.P, E) <= target

    def measure(self, lin: Linearisation, eta: float, u: np.ndarray, predictor: str,
                corr: Correction | None = None) -> tuple[float, float]:
        """(q(u), V(e(x_pred(u)))) with ``predictor``'s prediction of the next state (corrected by ``corr``)."""
        sys, dt, x = self.system, self.dt, lin.x
        x_pred = x + dt * sys.nominal_dynamics(x, u) if predictor == "euler" else sys.step(x, u, dt, nominal=True)
        e = self.error_near(x, x_pred)
        if corr is not None:
            e = e + corr.offset(u)
        v_pred = float(e @ self.P @ e)
        return (v_pred - self.target(eta, lin.V, corr)) / dt, v_pred

    # ----------------------------------------------------------------- the solve
    def solve(self, lin: Linearisation, eta: float, u_bar: np.ndarray, weight: float, *, backend: str,
              predictor: str, k_eps: float, corr: Correction | None = None) -> ConditionSolve:
        """The QP on ``backend`` with ``predictor`` (corrected by ``corr``); raises what the solver raises.

        The solution's ``solve_time`` covers every linearisation and solve of the step.
        """
        t0 = time.perf_counter()
        if corr is not None and corr.kind == "nominal":
            corr = None
        if predictor == "euler":
            res = self._solve_euler(lin, eta, u_bar, weight, backend, k_eps, corr)
        else:
            res = self._solve_rk4(lin, eta, u_bar, weight, backend, k_eps, corr)
        sol = res.solution
        sol = QPSolution(sol.u, sol.slack, sol.multiplier, sol.backend, time.perf_counter() - t0)
        return ConditionSolve(sol, res.v_next_pred, res.x_pred, res.iterations)

    def _solve_euler(self, lin: Linearisation, eta: float, u_bar: np.ndarray, weight: float, backend: str,
                     k_eps: float, corr: Correction | None = None) -> ConditionSolve:
        """One solve with the Euler prediction e + dt de/dx (f + g u); the RK4 prediction at its u."""
        sys, dt, x, Je = self.system, self.dt, lin.x, lin.Je
        G = dt * (Je @ sys.g(x))
        e0 = lin.e + dt * (Je @ sys.f(x))
        if corr is not None:
            e0, G = e0 + corr.a, G + corr.B
        con = self.affine_constraint(e0, G, lin.V, eta, target=self.target(eta, lin.V, corr))
        sol = _solver(backend, lin.limits)(u_bar, con, self.lo, self.hi, weight=weight, k_eps=k_eps)
        x_pred = sys.step(x, sol.u, dt, nominal=True)
        e_pred = lin.e + Je @ (x_pred - x)
        if corr is not None:
            e_pred = e_pred + corr.offset(sol.u)
        return ConditionSolve(sol, float(e_pred @ self.P @ e_pred), x_pred, 1)

    def _solve_rk4(self, lin: Linearisation, eta: float, u_bar: np.ndarray, weight: float, backend: str,
                   k_eps: float, corr: Correction | None = None) -> ConditionSolve:
        """The chord iteration on the RK4 prediction, linearised first at the clipped proposal."""
        sys, dt, P, x, V = self.system, self.dt, self.P, lin.x, lin.V
        e_x, Je = lin.e, lin.Je

        if corr is None:
            def err(x_new: np.ndarray, u: np.ndarray) -> np.ndarray:  # error_near(x, x_new), e(x) and de/dx known
                return e_x + Je @ (x_new - x)
        else:
            a_c, B_c = corr.a, corr.B

            def err(x_new: np.ndarray, u: np.ndarray) -> np.ndarray:  # ... plus the correction at u
                return e_x + Je @ (x_new - x) + (a_c + B_c @ u)

        limits = lin.limits
        solve = _solver(backend, limits)
        target = self.target(eta, V, corr)
        u_ref = np.array([min(max(v, a), b) for v, a, b in zip(u_bar.tolist(), self._lo_l, self._hi_l, strict=True)])
        if limits is not None:  # the proposal's projection on the admissible commands (the solution at lambda = 0)
            u_ref = limits.project(u_ref if limits.admits(u_ref) else u_bar)
        x_pred = sys.step(x, u_ref, dt, nominal=True)
        e_pred = err(x_pred, u_ref)
        v_ref = float(e_pred @ P @ e_pred)
        if v_ref <= target:
            # The clipped proposal already meets the condition: it is the solution (lambda = 0),
            # whatever the sensitivity, so skip the linearisation.
            name = POLYTOPE if limits is not None else "exact" if backend == "exact" else "proxsuite"
            return ConditionSolve(QPSolution(u_ref, 0.0, 0.0, name, 0.0), v_ref, x_pred, 1)
        tol = self._utol
        G = self.predict_jacobian(x, u_ref, Je, x_pred)
        if corr is not None:
            G = G + corr.B
        PG = P @ G
        hint: dict[str, float] = {}
        con: QuadraticConstraint | None = None
        for iterations in range(1, SAMPLED_MAX_ITER + 1):  # noqa: B007 (reported)
            con = self.affine_constraint(e_pred - G @ u_ref, G, V, eta, like=con, PG=PG, target=target)
            sol = solve(u_bar, con, self.lo, self.hi, weight=weight, k_eps=k_eps, **hint)
            # Chord step: new offset at the new command, same sensitivity G. At a fixed point the
            # prediction is exact at u, whatever the error in G.
            x_pred = sys.step(x, sol.u, dt, nominal=True)
            e_pred = err(x_pred, sol.u)
            u_l = sol.u.tolist()
            if max(abs(a - b) for a, b in zip(u_l, u_ref.tolist(), strict=True)) <= tol:
                break
            if 0.0 < sol.multiplier < k_eps:
                settled = self._settle(x, sol.u, u_l, x_pred, e_pred, PG, target, tol, err, limits)
                if settled is not None:
                    x_pred, e_pred = settled.x_pred, settled.e_pred
                    if settled.moved:
                        sol = QPSolution(settled.u, sol.slack, sol.multiplier, sol.backend, sol.solve_time)
                    break
            if (backend == "exact" or limits is not None) and sol.multiplier > 0.0:
                hint = {"lam0": sol.multiplier}  # the next problem's multiplier is close
            u_ref = sol.u
        return ConditionSolve(sol, float(e_pred @ P @ e_pred), x_pred, iterations)

    def _settle(
        self, x: np.ndarray, u: np.ndarray, u_l: list[float], x_pred: np.ndarray, e_pred: np.ndarray, PG: np.ndarray,
        target: float, tol: float, err: Callable[[np.ndarray, np.ndarray], np.ndarray],
        limits: InputLimits | None = None,
    ) -> _Settled | None:
        """End the chord iteration at ``u`` if the next solve would move it by less than ``tol``.

        At a solution on the constraint, the exact prediction's V(e_pred) tells how far the next
        solve would move: (V - target) over the gradient of V in the free coordinates, to first
        order. On the safe side (V <= target) the command is kept. On the unsafe side the command
        is moved onto the constraint along that gradient (a Newton step on the constraint alone,
        aimed 0.1 % past it; its length is below ``tol``, the iteration's own resolution), and
        kept if the exact prediction there meets the condition.

        Returns:
            Where to end, or None to iterate on.
        """
        excess = float(e_pred @ self.P @ e_pred) - target
        # dV(e_pred)/du in the chord's linearisation, on the coordinates off the box bounds
        grad = [2.0 * g if a < v < b else 0.0
                for g, v, a, b in zip((e_pred @ PG).tolist(), u_l, self._lo_l, self._hi_l, strict=True)]
        g2 = sum(g * g for g in grad)
        if not g2 > 0.0 or abs(excess) > tol * math.sqrt(g2):
            return None
        if excess <= 0.0:
            return _Settled(u, x_pred, e_pred, moved=False)
        step = (1.0 + 1e-3) * excess / g2
        u_s = np.array([min(max(v - step * g, a), b) for v, g, a, b in zip(u_l, grad, self._lo_l, self._hi_l,
                                                                            strict=True)])
        if limits is not None and not limits.admits(u_s):  # the step left the input limits: iterate on
            return None
        x_s = self.system.step(x, u_s, self.dt, nominal=True)
        e_s = err(x_s, u_s)
        if float(e_s @ self.P @ e_s) > target:
            return None
        return _Settled(u_s, x_s, e_s, moved=True)


def _solver(backend: str, limits: InputLimits | None) -> Callable[..., QPSolution]:
    """The sampled condition's solver: ``backend``'s, or the polytope solver for a state with input limits."""
    if limits is None:
        return SAMPLED_SOLVERS[backend]
    return functools.partial(solve_polytope, limits=limits)


__all__ = [
    "SAMPLED_MAX_ITER",
    "SAMPLED_UTOL",
    "ConditionSolve",
    "ContinuousCondition",
    "Linearisation",
    "SampledCondition",
]
