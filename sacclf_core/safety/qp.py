r"""The CLF-QP of the safety filter and its two solvers.

At each step the filter solves the paper's final QP (its equation QP_final)

.. math::

    (u^\star, \varepsilon^\star) = \arg\min_{u \in [u_{lo}, u_{hi}],\ \varepsilon \ge 0}
        \|u - u^{RL}\|_2^2 + \beta \|u - u_{prev}\|_2^2 + K_\varepsilon \varepsilon
    \quad \text{s.t.} \quad a^\top u + b \le \varepsilon,

with :math:`a = L_g V(x) = \nabla V(e)^\top \frac{\partial e}{\partial x} g(x)` and
:math:`b = L_f V(x) + \eta V(e)`. Completing the square, the objective is
:math:`(1+\beta)\|u - \bar u\|^2 + K_\varepsilon \max(0, a^\top u + b)` up to a constant, with
:math:`\bar u = (u^{RL} + \beta u_{prev}) / (1 + \beta)`.

**Exact solver.** With multiplier :math:`\lambda \in [0, K_\varepsilon]` on the CLF constraint,
the KKT conditions give :math:`u(\lambda) = \mathrm{clip}(\bar u - \lambda a / (2(1+\beta)))`,
and :math:`c(\lambda) = a^\top u(\lambda) + b` is piecewise linear and non-increasing in
:math:`\lambda`. If :math:`c(0) \le 0` the RL proposal (smoothed) is already safe. Otherwise the
solver walks the breakpoints of :math:`c` (where a coordinate reaches a bound) to the root
:math:`c(\lambda^\star) = 0`; if none lies below :math:`K_\varepsilon`, then
:math:`\lambda^\star = K_\varepsilon` and the slack is :math:`c(K_\varepsilon)`. For the
paper's :math:`K_\varepsilon = 10^8` this is the lexicographic solution: the box point nearest
:math:`\bar u` that satisfies the CLF inequality, or, when none does, the point that violates it
least. It costs O(m log m) and never fails.

**proxsuite solver** (through qpsolvers), posed so that it converges: the large linear penalty
is never handed to the solver. Feasibility of the CLF inequality on the box is decided in closed
form (the minimum of :math:`a^\top u` over a box is at a corner); the solver then projects
:math:`\bar u` onto ``{box, a'u + b <= 0}`` if that set is not empty, and otherwise onto the face
of the box where the violation is least (see :func:`solve_proxsuite` for the details of the
pose). It agrees with the exact solver whenever the penalty is exact
(:math:`\lambda^\star \le K_\varepsilon`, which at :math:`10^8` fails only for
:math:`|a_i| \lesssim 10^{-7}`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from sacclf_core.errors import SolverError


@dataclass(frozen=True)
class QPSolution:
    """Result of one CLF-QP solve.

    Attributes:
        u: (m,) the filtered command in physical units.
        slack: the CLF slack epsilon >= 0 (zero when the CLF inequality holds).
        multiplier: lambda, the multiplier of the CLF constraint, in [0, k_eps].
        backend: ``"exact"`` or ``"proxsuite"``.
        solve_time: wall time of the solve in s.
    """

    u: np.ndarray
    slack: float
    multiplier: float
    backend: str
    solve_time: float


def solve_exact(
    u_bar: np.ndarray,
    a: np.ndarray,
    b: float,
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    weight: float = 1.0,
    k_eps: float = 1e8,
) -> QPSolution:
    """Exact solution of min weight ||u - u_bar||^2 + k_eps max(0, a'u + b) on the box.

    Args:
        u_bar: (m,) the point to stay near, ``(u_rl + beta u_prev) / (1 + beta)``.
        a: (m,) L_gV(x).
        b: L_fV(x) + eta V(e).
        lo, hi: (m,) box.
        weight: ``1 + beta``.
        k_eps: slack penalty.

    Returns:
        The solution; ``u`` is inside the box.
    """
    t0 = time.perf_counter()
    ub = u_bar.tolist()
    al = a.tolist()
    lol = lo.tolist()
    hil = hi.tolist()
    m = len(ub)
    s = 2.0 * weight
    u0 = [min(max(ub[i], lol[i]), hil[i]) for i in range(m)]
    c0 = b + sum(al[i] * u0[i] for i in range(m))
    if c0 <= 0.0:
        return QPSolution(np.array(u0), 0.0, 0.0, "exact", time.perf_counter() - t0)
    # Breakpoints of c(lambda): where a coordinate starts or stops moving.
    bps = []
    for i in range(m):
        ai = al[i]
        if ai != 0.0:
            t_lo = s * (ub[i] - lol[i]) / ai
            t_hi = s * (ub[i] - hil[i]) / ai
            if 0.0 < t_lo < k_eps:
                bps.append(t_lo)
            if 0.0 < t_hi < k_eps:
                bps.append(t_hi)
    bps.sort()
    bps.append(k_eps)
    lam_prev, c_prev = 0.0, c0
    lam = k_eps
    found = False
    for t in bps:
        c_t = b
        for i in range(m):
            c_t += al[i] * min(max(ub[i] - t * al[i] / s, lol[i]), hil[i])
        if c_t <= 0.0:
            lam = lam_prev + c_prev * (t - lam_prev) / (c_prev - c_t)
            found = True
            break
        lam_prev, c_prev = t, c_t
    u = [min(max(ub[i] - lam * al[i] / s, lol[i]), hil[i]) for i in range(m)]
    slack = 0.0 if found else max(0.0, b + sum(al[i] * u[i] for i in range(m)))
    return QPSolution(np.array(u), slack, lam, "exact", time.perf_counter() - t0)


def min_violation(a: np.ndarray, b: float, lo: np.ndarray, hi: np.ndarray) -> float:
    """min over the box of a'u + b (at a corner)."""
    return float(b + np.sum(np.minimum(a * lo, a * hi)))


def solve_proxsuite(
    u_bar: np.ndarray,
    a: np.ndarray,
    b: float,
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    weight: float = 1.0,
    k_eps: float = 1e8,
    tol: float = 1e-12,
) -> QPSolution:
    """The same QP solved by proxsuite through qpsolvers, posed so that it converges.

    The pose (each choice fixes a failure seen on random instances):

    * the CLF row is scaled to unit infinity norm (with |a| ~ 1e-3 ProxQP does not close the
      duality gap within ``max_iter``);
    * the duality gap is part of the stopping test (primal and dual residuals alone stop with u
      off by up to 1e-3 when ``u_bar`` lies outside the box);
    * the solver is warm-started at the box corner that minimises a'u, a point every pose below
      admits (from ProxQP's own initial guess it reports some feasible instances as infeasible);
    * when no box point satisfies the CLF inequality, the set of least violation is a face of the
      box (a_i != 0 at the minimising bound): it is passed as equal bounds rather than as the
      degenerate inequality a'u + b <= min_violation.

    Raises:
        SolverError: proxsuite returned no solution.
    """
    import proxsuite  # local: the exact path must not pay for the imports
    import qpsolvers

    t0 = time.perf_counter()
    m = u_bar.shape[0]
    P = np.eye(m)  # the objective divided by 2 weight: same minimiser, multipliers / (2 weight)
    q = -np.asarray(u_bar, dtype=np.float64)
    lo_f = np.array(lo, dtype=np.float64)
    hi_f = np.array(hi, dtype=np.float64)
    corner = np.where(a > 0, lo_f, np.where(a < 0, hi_f, np.clip(u_bar, lo_f, hi_f)))
    infeasible = float(a @ corner + b) > 0.0
    a_scale = float(np.max(np.abs(a))) or 1.0
    if infeasible or not np.any(a):  # a = 0: the CLF row is void (0 <= -b), ProxQP stalls on it
        G = h = None
        pin = a != 0.0
        lo_f[pin] = hi_f[pin] = corner[pin]
    else:
        G, h = (a / a_scale).reshape(1, m), np.array([-b / a_scale])
    try:
        sol = qpsolvers.solve_problem(
            qpsolvers.Problem(P, q, G, h, None, None, lo_f, hi_f),
            solver="proxqp",
            initvals=corner,
            initial_guess=proxsuite.proxqp.InitialGuess.WARM_START,
            eps_abs=tol,
            eps_rel=0.0,
            max_iter=1000,
            check_duality_gap=True,
            eps_duality_gap_abs=tol,
            eps_duality_gap_rel=tol,
            primal_infeasibility_solving=True,
        )
    except Exception as e:  # proxsuite and qpsolvers raise several types
        raise SolverError(f"proxsuite failed: {e}") from e
    # The problem handed over is feasible by construction, so ProxQP's "closest primal feasible"
    # answer (given when its infeasibility test misfires) is the solution once its point checks out.
    status = sol.extras["info"].status
    out = proxsuite.proxqp.QPSolverOutput
    ok = status in (out.PROXQP_SOLVED, out.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE)
    if not ok or sol.x is None or not np.all(np.isfinite(sol.x)):
        raise SolverError(f"proxsuite returned no solution (status {status})")
    if G is not None and float(G[0] @ sol.x - h[0]) > 1e-8:
        gap = float(G[0] @ sol.x - h[0])
        raise SolverError(f"proxsuite's point violates the CLF row by {gap:.3g} (status {status})")
    u = np.clip(sol.x, lo, hi)
    if infeasible:
        slack, lam = max(0.0, float(a @ u + b)), k_eps
    else:
        lam = 2.0 * weight * float(sol.z[0]) / a_scale if sol.z is not None and sol.z.size else 0.0
        slack, lam = 0.0, (max(0.0, lam) if math.isfinite(lam) else 0.0)
    return QPSolution(u, slack, lam, "proxsuite", time.perf_counter() - t0)


# --------------------------------------------------------------------------- sampled condition
@dataclass(frozen=True)
class QuadraticConstraint:
    r"""The sampled-data CLF condition as a convex quadratic in u: q(u) = u'Hu + 2h'u + c <= eps.

    Attributes:
        H: (m, m) symmetric positive semidefinite.
        h: (m,).
        c: the constant term.
    """

    H: np.ndarray
    h: np.ndarray
    c: float

    def value(self, u: np.ndarray) -> float:
        """q(u)."""
        return float(u @ self.H @ u + 2.0 * self.h @ u + self.c)


def _is_diagonal(H: np.ndarray) -> bool:
    return not np.any(H - np.diag(np.diag(H)))


def box_qp(
    Q: np.ndarray,
    r: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    u_start: np.ndarray,
    *,
    max_iter: int = 100,
) -> np.ndarray:
    """Exact minimiser of u'Qu - 2r'u over the box, Q symmetric positive definite.

    A primal active-set method (bounds only) started from the feasible point ``u_start``; it
    ends after finitely many steps for a strictly convex objective (at most a few for m <= 3).

    Args:
        Q: (m, m) symmetric positive definite.
        r: (m,).
        lo, hi: (m,) box.
        u_start: (m,) a point inside the box (a good guess saves iterations).

    Returns:
        (m,) the minimiser.
    """
    m = r.shape[0]
    u = np.clip(u_start, lo, hi)
    # Working set: -1 at the lower bound, +1 at the upper bound, 0 free.
    ws = np.zeros(m, dtype=np.int8)
    ws[u <= lo] = -1
    ws[u >= hi] = 1
    ws[lo >= hi] = -1
    gscale = 1e-13 * (1.0 + float(np.max(np.abs(r))) + float(np.max(np.abs(Q))) * float(np.max(np.abs(u))))
    for _ in range(max_iter):
        free = ws == 0
        if np.any(free):
            # Minimise over the free coordinates with the others held at their bounds.
            target = np.linalg.solve(Q[np.ix_(free, free)], r[free] - Q[np.ix_(free, ~free)] @ u[~free])
            p = np.zeros(m)
            p[free] = target - u[free]
            alpha, block = 1.0, -1
            for i in np.flatnonzero(free):
                if p[i] < 0.0 and u[i] + p[i] < lo[i]:
                    t = (lo[i] - u[i]) / p[i]
                    if t < alpha:
                        alpha, block = t, i
                elif p[i] > 0.0 and u[i] + p[i] > hi[i]:
                    t = (hi[i] - u[i]) / p[i]
                    if t < alpha:
                        alpha, block = t, i
            if block >= 0:
                u = np.clip(u + alpha * p, lo, hi)
                ws[block] = -1 if p[block] < 0.0 else 1
                u[block] = lo[block] if p[block] < 0.0 else hi[block]
                continue
            u = np.clip(u + p, lo, hi)
        # u minimises over the working set's face: check the bound multipliers.
        grad = Q @ u - r  # half the gradient
        mult = np.where(ws == -1, grad, np.where(ws == 1, -grad, 0.0))
        mult[lo >= hi] = 0.0
        j = int(np.argmin(mult))
        if mult[j] >= -gscale:
            return u
        ws[j] = 0
    raise SolverError(f"box QP active-set method did not finish in {max_iter} iterations")


class _Inner:
    """u(lambda) = argmin over the box of w ||u - u_bar||^2 + lambda (u'Hu + 2h'u), q and dq/dlambda."""

    def __init__(self, u_bar: np.ndarray, con: QuadraticConstraint, lo: np.ndarray, hi: np.ndarray, w: float):
        self.u_bar, self.con, self.lo, self.hi, self.w = u_bar, con, lo, hi, w
        self.diag = np.diag(con.H).copy() if _is_diagonal(con.H) else None
        self.wI = w * np.eye(u_bar.shape[0])
        self.last = np.clip(u_bar, lo, hi)

    def __call__(self, lam: float) -> tuple[np.ndarray, float, float]:
        """(u(lambda), q(u(lambda)), dq/dlambda <= 0)."""
        w, con = self.w, self.con
        r = w * self.u_bar - lam * con.h
        if self.diag is not None:
            den = w + lam * self.diag
            u_free = r / den
            u = np.clip(u_free, self.lo, self.hi)
            free = (u_free > self.lo) & (u_free < self.hi)
            grad = self.diag * u + con.h  # half the gradient of q
            dq = -2.0 * float(np.sum(grad[free] ** 2 / den[free]))
        else:
            M = self.wI + lam * con.H
            u = box_qp(M, r, self.lo, self.hi, self.last)
            free = (u > self.lo) & (u < self.hi)
            grad = con.H @ u + con.h
            dq = -2.0 * float(grad[free] @ np.linalg.solve(M[np.ix_(free, free)], grad[free])) if np.any(free) else 0.0
        self.last = u
        return u, con.value(u), dq


def _q_tolerance(con: QuadraticConstraint, lo: np.ndarray, hi: np.ndarray) -> float:
    """Accept |q| below this as the root: 1e-13 of the size of q's terms on the box."""
    span = float(np.max(np.maximum(np.abs(lo), np.abs(hi))))
    return 1e-13 * (abs(con.c) + 2.0 * float(np.sum(np.abs(con.h))) * span
                    + float(np.sum(np.abs(con.H))) * span * span + 1e-300)


def solve_sampled_exact(
    u_bar: np.ndarray,
    con: QuadraticConstraint,
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    weight: float = 1.0,
    k_eps: float = 1e8,
    lam0: float | None = None,
) -> QPSolution:
    r"""Exact solution of min weight ||u - u_bar||^2 + k_eps max(0, q(u)) on the box.

    One-dimensional dual: :math:`u(\lambda)` minimises the Lagrangian over the box (a
    per-coordinate clip when H is diagonal, else :func:`box_qp`); :math:`\phi(\lambda) =
    q(u(\lambda))` is continuous and non-increasing, with derivative
    :math:`-2 g_F^\top M_{FF}^{-1} g_F` (g = Hu + h, M = weight I + lambda H, F the coordinates
    off the bounds). A safeguarded Newton iteration (bisection inside the bracket when a step
    leaves it) finds the root in :math:`(0, K_\varepsilon]` to :math:`|\phi| \le` 1e-13 of the
    size of q's terms on the box (or ends on the feasible side of a bracket one ulp wide). If
    :math:`\phi(K_\varepsilon) > 0` (checked first) the multiplier is :math:`K_\varepsilon` and
    that value is the slack.

    Args:
        u_bar: (m,) the point to stay near, ``(u_rl + beta u_prev) / (1 + beta)``.
        con: the quadratic constraint q(u) <= eps.
        lo, hi: (m,) box.
        weight: ``1 + beta``.
        k_eps: slack penalty.
        lam0: a guess of the multiplier (e.g. from a nearby problem) to start the search at.

    Returns:
        The solution; ``u`` is finite and inside the box.

    Raises:
        SolverError: the constraint data are not finite.
    """
    t0 = time.perf_counter()
    if not (np.all(np.isfinite(con.H)) and np.all(np.isfinite(con.h)) and math.isfinite(con.c)):
        raise SolverError("the sampled CLF constraint has non-finite data")
    inner = _Inner(np.asarray(u_bar, dtype=np.float64), con, lo, hi, weight)
    u, q, dq = inner(0.0)
    if q <= 0.0:
        return QPSolution(u, 0.0, 0.0, "exact", time.perf_counter() - t0)
    lam = 0.0
    if lam0 is not None and 0.0 < lam0 < k_eps:
        lam = float(lam0)
        u, q, dq = inner(lam)
    if q > 0.0:
        u_k, q_k, _ = inner(k_eps)
        if q_k > 0.0:  # no box point meets the condition (at this penalty): least violation
            return QPSolution(u_k, q_k, k_eps, "exact", time.perf_counter() - t0)
        a, b, u_b, lam_b = lam, k_eps, u_k, k_eps  # phi(a) > 0 >= phi(b)
    else:
        a, b, u_b, lam_b = 0.0, lam, u, lam
    tol = _q_tolerance(con, lo, hi)
    for _ in range(200):
        if abs(q) <= tol:
            return QPSolution(u, 0.0, float(lam), "exact", time.perf_counter() - t0)
        if q > 0.0:
            a = lam
        else:
            b, u_b, lam_b = lam, u, lam
        if b - a <= 4.0 * np.finfo(float).eps * b:
            break
        cand = lam - q / dq if dq < 0.0 else math.nan  # Newton, safeguarded by the bracket
        if not a < cand < b:  # bisection, geometric while the bracket spans decades
            cand = math.sqrt(max(a, 1e-9 * b) * b) if b > 4.0 * a else 0.5 * (a + b)
        lam = cand
        u, q, dq = inner(lam)
    return QPSolution(u_b, 0.0, float(lam_b), "exact", time.perf_counter() - t0)


def solve_sampled_qpsolvers(
    u_bar: np.ndarray,
    con: QuadraticConstraint,
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    weight: float = 1.0,
    k_eps: float = 1e8,
    solver: str = "proxqp",
    tol: float = 1e-12,
) -> QPSolution:
    r"""Cross-check of :func:`solve_sampled_exact`: the same dual, solved another way.

    Each Lagrangian minimisation over the box is a QP handed to ``solver`` through qpsolvers
    (``"proxqp"`` or ``"clarabel"``), and the root of :math:`q(u(\lambda))` is found by plain
    bisection (on a logarithmic then a linear scale), sharing no code with the exact solver.

    Raises:
        SolverError: the QP solver returned no solution.
    """
    import qpsolvers

    t0 = time.perf_counter()
    m = u_bar.shape[0]
    lo_f = np.asarray(lo, dtype=np.float64)
    hi_f = np.asarray(hi, dtype=np.float64)
    if solver == "proxqp":
        # Without the duality-gap test ProxQP stops with u off by ~1e-6 at active bounds.
        opts = {"eps_abs": tol, "eps_rel": 0.0, "max_iter": 10_000, "check_duality_gap": True,
                "eps_duality_gap_abs": tol, "eps_duality_gap_rel": 0.0}
    else:
        opts = {"tol_gap_abs": tol, "tol_gap_rel": tol, "tol_feas": tol, "max_iter": 200}

    def u_of(lam: float) -> np.ndarray:
        # The Lagrangian divided by (weight + lam), so that large multipliers stay well scaled.
        a, b = weight / (weight + lam), lam / (weight + lam)
        P = 2.0 * (a * np.eye(m) + b * con.H)
        q = -2.0 * (a * u_bar - b * con.h)
        try:
            sol = qpsolvers.solve_problem(qpsolvers.Problem(P, q, None, None, None, None, lo_f, hi_f),
                                          solver=solver, **opts)
        except Exception as e:  # the backends raise several types
            raise SolverError(f"{solver} failed: {e}") from e
        if not sol.found or sol.x is None or not np.all(np.isfinite(sol.x)):
            raise SolverError(f"{solver} returned no solution")
        return np.clip(sol.x, lo_f, hi_f)

    backend = "proxsuite" if solver == "proxqp" else solver
    u = u_of(0.0)
    if con.value(u) <= 0.0:
        return QPSolution(u, 0.0, 0.0, backend, time.perf_counter() - t0)
    u_k = u_of(k_eps)
    if con.value(u_k) > 0.0:
        return QPSolution(u_k, con.value(u_k), k_eps, backend, time.perf_counter() - t0)
    a, b = 0.0, k_eps
    while b > 1e-3 and con.value(u_of(b * 1e-3)) <= 0.0:
        b *= 1e-3
    a = b * 1e-3 if b > 1e-3 else 0.0
    for _ in range(200):
        mid = 0.5 * (a + b)
        if not a < mid < b or (b - a) <= 1e-13 * b:
            break
        if con.value(u_of(mid)) > 0.0:
            a = mid
        else:
            b = mid
    return QPSolution(u_of(b), 0.0, b, backend, time.perf_counter() - t0)


SOLVERS = {"exact": solve_exact, "proxsuite": solve_proxsuite}
SAMPLED_SOLVERS = {"exact": solve_sampled_exact, "proxsuite": solve_sampled_qpsolvers}
