r"""The continuous CLF condition's QP, affine in u, and its two solvers: :func:`solve_exact`, the
closed form of the lexicographic solution at the paper's K_eps (decision 1 of
docs/ARCHITECTURE.md), and :func:`solve_proxsuite`, the same QP posed for proxsuite (the
cross-check backend). The QP and how the exact solve walks its breakpoints:
docs/design-notes.md#sacclf_core.safety.affine.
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



__all__ = ["QPSolution", "min_violation", "solve_exact", "solve_proxsuite"]
