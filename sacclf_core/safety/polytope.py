r"""The filter's QP for a system with input limits beyond the box: the polytope solver.

With input limits the admissible commands are the polytope :math:`U = \{u \in [u_{lo}, u_{hi}] :
A u \le b\}` (:class:`~sacclf_core.systems.inputs.InputLimits`), and both conditions' QPs are
:math:`\min_{u \in U} w \|u - \bar u\|^2 + K_\varepsilon \max(0, q(u))` with q convex quadratic
(affine for the continuous condition). :func:`solve_polytope` keeps the exact solvers' search of
the one-dimensional dual: the Lagrangian's minimiser :math:`u(\lambda)` over U is a strictly convex
QP, solved exactly by enumerating its active sets (:func:`~sacclf_core.systems.inputs.solve_qp`),
and the root of the non-increasing :math:`q(u(\lambda))` is bracketed by the exact solver's
safeguarded Newton iteration. Its command meets the box and the rows (to ``ROW_RTOL``); the
condition holds to ``POLYTOPE_QTOL`` of its terms wherever some admissible command meets it, and
elsewhere the slack is the least violation, measured at the command. Derivation, guarantee and
measured cost: docs/safety-filter.md#input-limits-beyond-the-box.
"""

from __future__ import annotations

import time

import numpy as np

from sacclf_core.errors import SolverError
from sacclf_core.safety.affine import QPSolution
from sacclf_core.safety.sampled import QuadraticConstraint, _bracketed_root, _Inner, _q_tolerance
from sacclf_core.systems.inputs import InputLimits, solve_qp

#: the root tolerance on q, relative to the size of q's terms on the box (the exact box solver's is 1e-13;
#: the inner QPs are exact to rounding too, but their slope is taken on an active set read to ACTIVE_RTOL)
POLYTOPE_QTOL = 1e-12
#: a constraint counts as active in the slope of q(u(lambda)) within this fraction of its scale
ACTIVE_RTOL = 1e-8
#: the backend name of the polytope solver's results
BACKEND = "polytope"


class _PolytopeInner(_Inner):
    """The dual's inner problem over the polytope: u(lambda) by proxsuite, q there and dq/dlambda
    (the interface :func:`_bracketed_root` uses; the secular Newton step of :class:`_Inner`)."""

    def __init__(self, u_bar: np.ndarray, con: QuadraticConstraint, limits: InputLimits, w: float) -> None:
        super().__init__(u_bar.tolist(), con, limits.lo.tolist(), limits.hi.tolist(), w)
        self.limits, self.u_bar_a = limits, u_bar
        self.Hm, self.hv = np.asarray(con.H, dtype=np.float64), np.asarray(con.h, dtype=np.float64)
        self.C, self.d, tol = limits.constraints
        self.d_tol = (ACTIVE_RTOL / 1e-12) * tol  # the constraints' tol is 1e-12 of their scale
        self.eye = np.eye(u_bar.shape[0])
        self.solves = 0
        self._at_zero: tuple[list[float], float, float] | None = None  # the search starts there twice

    def __call__(self, lam: float) -> tuple[list[float], float, float]:
        if lam == 0.0 and self._at_zero is not None:
            self.last = list(self._at_zero[0])
            return list(self._at_zero[0]), self._at_zero[1], self._at_zero[2]
        w, eye = self.w, self.eye
        if lam == 0.0:
            u = self.limits.project(self.u_bar_a)
            self.solves += 0 if u is self.u_bar_a else 1
        else:
            # the Lagrangian divided by (w + lam), so that large multipliers stay well scaled
            a, b = w / (w + lam), lam / (w + lam)
            u = solve_qp(self.limits, 2.0 * (a * eye + b * self.Hm), -2.0 * (a * self.u_bar_a - b * self.hv))
            self.solves += 1
        ul = u.tolist()
        g = self.Hm @ u + self.hv
        active = self.C @ u >= self.d - self.d_tol
        Z = eye
        if active.any():
            _, s, vt = np.linalg.svd(self.C[active])
            rank = int(np.sum(s > 1e-10 * s[0])) if s.size else 0
            Z = vt[rank:].T
        dq = 0.0
        if Z.shape[1]:
            M = w * eye + lam * self.Hm
            zg = Z.T @ g
            dq = -2.0 * float(zg @ np.linalg.solve(Z.T @ M @ Z, zg))
        self.last = ul
        out = ul, self.value(ul), dq
        if lam == 0.0:
            self._at_zero = (list(ul), out[1], dq)
        return out


def solve_polytope(
    u_bar: np.ndarray,
    con: QuadraticConstraint,
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    limits: InputLimits,
    weight: float = 1.0,
    k_eps: float = 1e8,
    lam0: float | None = None,
) -> QPSolution:
    """min weight ||u - u_bar||^2 + k_eps max(0, q(u)) over the box and the rows (see the module's doc).

    Args:
        u_bar: (m,) the point to stay near.
        con: the condition q(u) <= eps (H = 0 for the continuous one).
        lo, hi: (m,) the box (``limits.lo``, ``limits.hi``; taken for the solvers' common signature).
        limits: the admissible commands at the state.
        weight: ``1 + beta``.
        k_eps: slack penalty.
        lam0: a guess of the multiplier to start the search at.

    Raises:
        SolverError: the data are not finite, the admissible set is empty, or proxsuite failed.
    """
    t0 = time.perf_counter()
    if not (np.all(np.isfinite(con.H)) and np.all(np.isfinite(con.h)) and np.isfinite(con.c)):
        raise SolverError("the CLF constraint has non-finite data")
    u_bar = np.asarray(u_bar, dtype=np.float64)
    inner = _PolytopeInner(u_bar, con, limits, float(weight))
    u, q, _ = inner(0.0)
    if q <= 0.0:
        return QPSolution(np.array(u), 0.0, 0.0, BACKEND, time.perf_counter() - t0)
    tol = (POLYTOPE_QTOL / 1e-13) * _q_tolerance(con, limits.lo, limits.hi)  # _q_tolerance: 1e-13 of the terms
    start = float(lam0) if lam0 is not None and 0.0 < lam0 < k_eps else None
    u, slack, lam = _bracketed_root(inner, start, k_eps, tol)
    return QPSolution(np.array(u), slack, float(lam), BACKEND, time.perf_counter() - t0)


def continuous_constraint(Lg: np.ndarray, b: float) -> QuadraticConstraint:
    """The continuous condition L_gV u + b <= eps as a :class:`QuadraticConstraint` (H = 0)."""
    m = Lg.shape[0]
    return QuadraticConstraint(H=np.zeros((m, m)), h=0.5 * np.asarray(Lg, dtype=np.float64), c=float(b))


def solve_polytope_affine(u_bar: np.ndarray, a: np.ndarray, b: float, lo: np.ndarray, hi: np.ndarray, *,
                          limits: InputLimits, weight: float = 1.0, k_eps: float = 1e8) -> QPSolution:
    """The continuous condition's QP (a'u + b <= eps) over the box and the rows: :func:`solve_polytope` with H = 0."""
    return solve_polytope(u_bar, continuous_constraint(a, b), lo, hi, limits=limits, weight=weight, k_eps=k_eps)


def safe_command_limited(a: np.ndarray, b: float, u_bar: np.ndarray, limits: InputLimits) -> QPSolution:
    """The admissible command that decreases the linearised V fastest (min a'u over the polytope,
    :meth:`InputLimits.minimise`): the last fallback, with its slack max(0, a'u + b).

    Raises:
        SolverError: no command meets the limits at this state.
    """
    u = limits.minimise(a, u_bar)
    c = float(b + a @ u)
    return QPSolution(u, max(0.0, c) if np.isfinite(c) else float(np.finfo(float).max), 0.0, "safe_command", 0.0)


__all__ = ["ACTIVE_RTOL", "BACKEND", "POLYTOPE_QTOL", "continuous_constraint", "safe_command_limited",
           "solve_polytope", "solve_polytope_affine"]
