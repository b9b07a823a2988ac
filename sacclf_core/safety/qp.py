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
:math:`\bar u` onto ``{box, a'u + b <= eps*}`` with ``eps* = 0`` if feasible and the least
violation otherwise. It agrees with the exact solver whenever the penalty is exact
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
    if found:
        slack = 0.0
    else:
        slack = max(0.0, b + sum(al[i] * u[i] for i in range(m)))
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
    tol: float = 1e-10,
) -> QPSolution:
    """The same QP solved by proxsuite through qpsolvers, posed so that it converges.

    Raises:
        SolverError: proxsuite returned no solution.
    """
    import qpsolvers  # local: the exact path must not pay for the import

    t0 = time.perf_counter()
    m = u_bar.shape[0]
    P = 2.0 * weight * np.eye(m)
    q = -2.0 * weight * u_bar
    lo_f = np.asarray(lo, dtype=np.float64)
    hi_f = np.asarray(hi, dtype=np.float64)
    c_min = min_violation(a, b, lo_f, hi_f)
    eps_star = max(0.0, c_min)
    h = np.array([eps_star - b + (1e-12 if eps_star > 0 else 0.0)])
    try:
        sol = qpsolvers.solve_problem(
            qpsolvers.Problem(P, q, a.reshape(1, m), h, None, None, lo_f, hi_f),
            solver="proxqp",
            eps_abs=tol,
            eps_rel=0.0,
            max_iter=1000,
        )
    except Exception as e:  # proxsuite and qpsolvers raise several types
        raise SolverError(f"proxsuite failed: {e}") from e
    if not sol.found or sol.x is None or not np.all(np.isfinite(sol.x)):
        raise SolverError("proxsuite returned no solution")
    u = np.clip(sol.x, lo_f, hi_f)
    slack = max(0.0, float(a @ u + b)) if eps_star > 0 else 0.0
    lam = float(sol.z[0]) if sol.z is not None and sol.z.size else float("nan")
    if eps_star > 0:
        lam = k_eps
    if not math.isfinite(lam):
        lam = 0.0
    return QPSolution(u, slack, lam, "proxsuite", time.perf_counter() - t0)


SOLVERS = {"exact": solve_exact, "proxsuite": solve_proxsuite}
