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

import functools
import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from sacclf_core.errors import SolverError

EPS = sys.float_info.epsilon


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

    @functools.cached_property
    def curvature(self) -> Curvature:
        """What the exact solver needs of H, computed once and shared by :meth:`with_linear`."""
        return Curvature(self.H)

    def with_linear(self, h: np.ndarray, c: float) -> QuadraticConstraint:
        """The constraint with the same H and new h, c (the filter's re-linearisations)."""
        new = QuadraticConstraint(self.H, h, c)
        if "curvature" in self.__dict__:
            new.__dict__["curvature"] = self.__dict__["curvature"]
        return new


# The sampled solver below works on Python lists of floats: its matrices are at most 3 x 3 and
# it runs ~10 small solves per control step, where numpy's per-call overhead (about 1 us per
# operation on a 3-vector) would cost more than the arithmetic.
Matrix = list[list[float]]


def _cholesky(A: Matrix) -> Matrix:
    """Lower Cholesky factor of a small symmetric positive definite matrix.

    Raises:
        SolverError: ``A`` is not numerically positive definite.
    """
    m = len(A)
    L = [[0.0] * m for _ in range(m)]
    for i in range(m):
        Li, Ai = L[i], A[i]
        for j in range(i + 1):
            Lj = L[j]
            s = Ai[j]
            for k in range(j):
                s -= Li[k] * Lj[k]
            if i == j:
                if not s > 0.0:  # also catches NaN
                    raise SolverError(f"matrix is not positive definite (pivot {s!r})")
                Li[i] = math.sqrt(s)
            else:
                Li[j] = s / Lj[j]
    return L


def _forward(L: Matrix, b: list[float]) -> list[float]:
    """Solve L y = b for lower triangular L."""
    y = list(b)
    for i, Li in enumerate(L):
        s = y[i]
        for k in range(i):
            s -= Li[k] * y[k]
        y[i] = s / Li[i]
    return y


def _cho_solve(L: Matrix, b: list[float]) -> list[float]:
    """Solve (L L') x = b."""
    x = _forward(L, b)
    for i in range(len(x) - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, len(x)):
            s -= L[k][i] * x[k]
        x[i] = s / L[i][i]
    return x


def _matvec(A: Matrix, x: list[float]) -> list[float]:
    out = []
    for row in A:
        s = 0.0
        for a, v in zip(row, x, strict=True):
            s += a * v
        out.append(s)
    return out


def _jacobi_eigh(A: Matrix) -> tuple[list[float], Matrix]:
    """Eigenvalues and eigenvectors (columns) of a small symmetric matrix by cyclic Jacobi rotations.

    Each rotation zeroes one off-diagonal pair (Rutishauser's stable form of the angle); sweeps
    repeat until the off-diagonal part is below 1e-15 of the matrix's size, which takes 2-3 sweeps
    for the nearly diagonal H of the sampled condition. Pure Python on purpose: inside a training
    step LAPACK's eigh costs ~50 us (its code is cold after the network update), these rotations
    a fraction of that.
    """
    n = len(A)
    A = [list(row) for row in A]
    V = [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]
    size2 = sum(v * v for row in A for v in row)
    for _ in range(50):
        off2 = sum(A[p][q] * A[p][q] for p in range(n) for q in range(p + 1, n))
        if off2 <= 1e-30 * size2:
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = A[p][q]
                if apq == 0.0:
                    continue
                theta = (A[q][q] - A[p][p]) / (2.0 * apq)
                t = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                sn = t * c
                for row in A:  # A <- A R
                    akp, akq = row[p], row[q]
                    row[p], row[q] = c * akp - sn * akq, sn * akp + c * akq
                Ap, Aq = A[p], A[q]  # A <- R' A
                for k in range(n):
                    apk, aqk = Ap[k], Aq[k]
                    Ap[k], Aq[k] = c * apk - sn * aqk, sn * apk + c * aqk
                Ap[q] = Aq[p] = 0.0
                for row in V:  # V <- V R
                    vkp, vkq = row[p], row[q]
                    row[p], row[q] = c * vkp - sn * vkq, sn * vkp + c * vkq
    return [A[i][i] for i in range(n)], V


class Curvature:
    """H of a :class:`QuadraticConstraint` as the exact solver uses it.

    Attributes:
        H: H as lists.
        diag: its diagonal when H is diagonal, else None.
        d, V, VT: the eigenvalues (clamped at 0) of H and, when H is not diagonal, its
            eigenvectors (columns of V; VT the transpose), as lists: in that basis the Lagrangian's
            minimiser off the box bounds is a division per coordinate.
        positive_definite: every eigenvalue above 1e-12 of the largest.
        abs_sum: the sum of |H_ij| (for the root tolerance).
    """

    __slots__ = ("H", "V", "VT", "abs_sum", "d", "diag", "positive_definite")

    def __init__(self, H: np.ndarray) -> None:
        self.H: Matrix = np.asarray(H, dtype=np.float64).tolist()
        m = len(self.H)
        diagonal = all(self.H[i][j] == 0.0 for i in range(m) for j in range(m) if i != j)
        self.diag = [self.H[i][i] for i in range(m)] if diagonal else None
        self.abs_sum = sum(abs(v) for row in self.H for v in row)
        self.d, self.V, self.VT = [self.H[i][i] for i in range(m)], None, None
        if not math.isfinite(self.abs_sum):  # refused by the solver
            self.positive_definite = False
            return
        if not diagonal:
            d, self.V = _jacobi_eigh(self.H)
            self.d = [max(v, 0.0) for v in d]
            self.VT = [list(col) for col in zip(*self.V, strict=True)]
        top = max(self.d)
        self.positive_definite = top > 0.0 and min(self.d) > 1e-12 * top


def _box_qp(
    Q: Matrix, r: list[float], lo: list[float], hi: list[float], u_start: list[float], max_iter: int
) -> tuple[list[float], list[int], Matrix | None]:
    """:func:`box_qp` on lists; also returns the free coordinates and the Cholesky factor of Q_FF."""
    m = len(r)
    u = [min(max(u_start[i], lo[i]), hi[i]) for i in range(m)]
    # Working set: -1 at the lower bound, +1 at the upper bound, 0 free.
    ws = [-1 if (lo[i] >= hi[i] or u[i] <= lo[i]) else (1 if u[i] >= hi[i] else 0) for i in range(m)]
    gscale = 1e-13 * (1.0 + max(map(abs, r)) + max(abs(v) for row in Q for v in row) * max(map(abs, u)))
    for _ in range(max_iter):
        free = [i for i in range(m) if ws[i] == 0]
        L: Matrix | None = None
        if free:
            # Minimise over the free coordinates with the others held at their bounds.
            rhs = []
            for i in free:
                s, Qi = r[i], Q[i]
                for j in range(m):
                    if ws[j]:
                        s -= Qi[j] * u[j]
                rhs.append(s)
            L = _cholesky([[Q[i][j] for j in free] for i in free])
            alpha, block, lower = 1.0, -1, False
            step = []
            for t, i in zip(_cho_solve(L, rhs), free, strict=True):
                p = t - u[i]
                step.append(p)
                if p < 0.0 and u[i] + p < lo[i]:
                    t = (lo[i] - u[i]) / p
                    if t < alpha:
                        alpha, block, lower = t, i, True
                elif p > 0.0 and u[i] + p > hi[i]:
                    t = (hi[i] - u[i]) / p
                    if t < alpha:
                        alpha, block, lower = t, i, False
            for p, i in zip(step, free, strict=True):
                u[i] = min(max(u[i] + alpha * p, lo[i]), hi[i])
            if block >= 0:
                ws[block] = -1 if lower else 1
                u[block] = lo[block] if lower else hi[block]
                continue
        # u minimises over the working set's face: check the bound multipliers.
        j_min, mult_min = -1, 0.0
        for i in range(m):
            if ws[i] and lo[i] < hi[i]:
                grad = -r[i]  # half the gradient
                for a, v in zip(Q[i], u, strict=True):
                    grad += a * v
                mult = grad if ws[i] < 0 else -grad
                if mult < mult_min:
                    j_min, mult_min = i, mult
        if j_min < 0 or mult_min >= -gscale:
            return u, free, L
        ws[j_min] = 0
    raise SolverError(f"box QP active-set method did not finish in {max_iter} iterations")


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

    Raises:
        SolverError: Q is not positive definite, or the method did not finish in ``max_iter``.
    """
    u, _, _ = _box_qp(Q.tolist(), r.tolist(), lo.tolist(), hi.tolist(), u_start.tolist(), max_iter)
    return np.array(u)


class _Inner:
    r"""The inner problem of the dual, on lists.

    ``inner(lam)`` returns :math:`u(\lambda) = \arg\min_{box} w\|u - \bar u\|^2 + \lambda(u^\top H u + 2h^\top u)`,
    :math:`q(u(\lambda))` and :math:`dq/d\lambda \le 0`. With H diagonal the minimiser is a clip
    per coordinate; otherwise it is the minimiser off the bounds (a Cholesky solve) if that lies
    inside the box, else the active-set method :func:`box_qp` decides.
    """

    def __init__(self, u_bar: list[float], con: QuadraticConstraint, lo: list[float], hi: list[float], w: float,
                 h: list[float] | None = None):
        self.u_bar, self.lo, self.hi, self.w = u_bar, lo, hi, w
        curv = con.curvature
        self.H, self.diag, self.V, self.d = curv.H, curv.diag, curv.V, curv.d
        self.h, self.c = (con.h.tolist() if h is None else h), float(con.c)
        self.last = [min(max(v, a), b) for v, a, b in zip(u_bar, lo, hi, strict=True)]
        if self.V is None:
            self.ub_e, self.h_e = u_bar, self.h
        else:  # u_bar and h in the eigenbasis: V'x
            self.ub_e, self.h_e = _matvec(curv.VT, u_bar), _matvec(curv.VT, self.h)
        # q(u) = ||u - u_c||_H^2 - rho^2 with u_c = -H^{-1} h, rho^2 = h'H^{-1}h - c (H positive definite)
        self.rho2 = sum(v * v / d for v, d in zip(self.h_e, self.d, strict=True)) - self.c \
            if curv.positive_definite else None

    def value(self, u: list[float]) -> float:
        """q(u)."""
        q = self.c
        for ui, Hi, hi_ in zip(u, self.H, self.h, strict=True):
            s = 2.0 * hi_
            for a, v in zip(Hi, u, strict=True):
                s += a * v
            q += ui * s
        return q

    def __call__(self, lam: float) -> tuple[list[float], float, float]:
        """(u(lambda), q(u(lambda)), dq/dlambda <= 0)."""
        w, lo, hi = self.w, self.lo, self.hi
        dq = 0.0
        if lam == 0.0:  # the clipped proposal, exactly; M = w I
            u = [min(max(v, a), b) for v, a, b in zip(self.u_bar, lo, hi, strict=True)]
            for ui, ub, Hi, hi_ in zip(u, self.u_bar, self.H, self.h, strict=True):
                if ui == ub:
                    grad = hi_
                    for a, v in zip(Hi, u, strict=True):
                        grad += a * v
                    dq -= 2.0 * grad * grad / w
        elif self.diag is not None:  # H diagonal: clip per coordinate
            u = []
            for ub, hi_, d, a, b in zip(self.u_bar, self.h, self.diag, lo, hi, strict=True):
                den = w + lam * d
                u_free = (w * ub - lam * hi_) / den
                ui = min(max(u_free, a), b)
                u.append(ui)
                if a < u_free < b:
                    grad = d * ui + hi_  # half the gradient of q
                    dq -= 2.0 * grad * grad / den
        else:
            u, dq, _ = self._free(lam)
            if not all(a < v < b for v, a, b in zip(u, lo, hi, strict=True)):  # a bound is active
                H, h, m = self.H, self.h, len(self.h)
                M = [[lam * a for a in row] for row in H]
                for i in range(m):
                    M[i][i] += w
                r = [w * ub - lam * hi_ for ub, hi_ in zip(self.u_bar, h, strict=True)]
                u, free, L_free = _box_qp(M, r, lo, hi, self.last, 100)
                dq = 0.0
                if L_free is not None:
                    Hu = _matvec(H, u)
                    y = _forward(L_free, [Hu[i] + h[i] for i in free])
                    dq = -2.0 * sum(v * v for v in y)
        self.last = u
        return u, self.value(u), dq

    def _free(self, lam: float) -> tuple[list[float], float, Matrix | None]:
        """The Lagrangian's minimiser ignoring the box, dq/dlambda there, and the Cholesky factor of M."""
        w, H, h = self.w, self.H, self.h
        r = [w * ub - lam * hi_ for ub, hi_ in zip(self.u_bar, h, strict=True)]
        if self.diag is not None:
            u, dq = [], 0.0
            for ri, hi_, d in zip(r, h, self.diag, strict=True):
                den = w + lam * d
                ui = ri / den
                u.append(ui)
                grad = d * ui + hi_
                dq -= 2.0 * grad * grad / den
            return u, dq, None
        M = [[lam * a for a in row] for row in H]
        for i in range(len(r)):
            M[i][i] += w
        L = _cholesky(M)
        u = _cho_solve(L, r)
        Hu = _matvec(H, u)
        y = _forward(L, [a + b for a, b in zip(Hu, h, strict=True)])
        return u, -2.0 * sum(v * v for v in y), L

    def interior_root(self, lam: float, k_eps: float, tol: float) -> tuple[list[float], float, float] | None:
        r"""The root of q(u(lambda)) if it lies where u(lambda) is off the box bounds.

        In H's eigenbasis, with :math:`t = V^\top \bar u - z_c` the proposal's offset from the
        ellipsoid's centre :math:`z_c = -D^{-1} V^\top h`, the minimiser off the bounds is
        :math:`z(\lambda) = z_c + w t / (w + \lambda d)` per coordinate and
        :math:`q + \rho^2 = s^2(\lambda) = \sum_i d_i w^2 t_i^2 / (w + \lambda d_i)^2`: a secular
        equation in scalars, solved by Newton on :math:`1/s - 1/\rho` (concave and increasing, so
        that the iterates approach the root from the left, one ulp at a time at the end) without
        forming u. The root is accepted when :math:`u = V z` lies strictly inside the box and
        :math:`|q(u)| \le` ``tol`` in the original coordinates.

        Args:
            lam: where to start (a guess of the multiplier, or 0).
            k_eps: the bound of the multiplier.
            tol: the root tolerance on q.

        Returns:
            (u, lambda, q(u)), or None when H is not positive definite, there is no such root
            below ``k_eps``, or ``u`` touches the box (then the active-set path decides).
        """
        rho2 = self.rho2
        if rho2 is None or not rho2 > 0.0:
            return None
        w, d = self.w, self.d
        zc = [-he / di for he, di in zip(self.h_e, d, strict=True)]
        t2 = [di * w * w * (ub - z) ** 2 for ub, z, di in zip(self.ub_e, zc, d, strict=True)]  # d_i w^2 t_i^2
        inv_rho = 1.0 / math.sqrt(rho2)
        for _ in range(60):
            s2 = ds2 = 0.0
            for ti, di in zip(t2, d, strict=True):
                r = 1.0 / (w + lam * di)
                s2 += ti * r * r
                ds2 -= 2.0 * di * ti * r * r * r
            if abs(s2 - rho2) <= tol:
                break
            if not ds2 < 0.0:
                return None
            s = math.sqrt(s2)
            # psi = 1/s - 1/rho, dpsi/dlam = -ds2 / (2 s^3); a step from the right of the root lands left of it
            lam_new = max(0.0, lam + (1.0 / s - inv_rho) * 2.0 * s2 * s / ds2)
            if lam_new >= k_eps:
                return None
            if lam_new == lam:
                break
            lam = lam_new
        else:
            return None
        z = [c + w * (ub - c) / (w + lam * di) for ub, c, di in zip(self.ub_e, zc, d, strict=True)]
        u = z if self.V is None else _matvec(self.V, z)
        if not all(a < v < b for v, a, b in zip(u, self.lo, self.hi, strict=True)):
            return None
        q = self.value(u)
        return (u, lam, q) if abs(q) <= tol else None

    def newton(self, lam: float, q: float, dq: float) -> float:
        r"""The Newton step for the root of q(u(lambda)), or NaN when there is none.

        When H is positive definite the step is taken on :math:`\psi(\lambda) = 1/s - 1/\rho`
        with :math:`s^2 = q + \rho^2 = \|u(\lambda) - u_c\|_H^2`, the secular-equation form of
        trust-region methods: off the box bounds :math:`\psi` is exactly linear in
        :math:`\lambda` when H is a multiple of the identity (so always for m = 1) and nearly
        linear otherwise, where q itself is a rational function that Newton approaches slowly.
        """
        if not dq < 0.0:
            return math.nan
        rho2 = self.rho2
        if rho2 is not None and rho2 > 0.0 and q + rho2 > 0.0:
            s2 = q + rho2
            s = math.sqrt(s2)
            # psi = 1/s - 1/rho, dpsi/dlam = -dq / (2 s^3)
            return lam + (1.0 / s - 1.0 / math.sqrt(rho2)) * 2.0 * s2 * s / dq
        return lam - q / dq


def _q_tolerance(con: QuadraticConstraint, lo: np.ndarray | list[float], hi: np.ndarray | list[float],
                 h: list[float] | None = None) -> float:
    """Accept |q| below this as the root: 1e-13 of the size of q's terms on the box (``h``: con.h as a list)."""
    lo_l = lo if isinstance(lo, list) else np.asarray(lo).tolist()
    hi_l = hi if isinstance(hi, list) else np.asarray(hi).tolist()
    span = max(max(abs(a), abs(b)) for a, b in zip(lo_l, hi_l, strict=True))
    return 1e-13 * (abs(float(con.c)) + 2.0 * sum(map(abs, con.h.tolist() if h is None else h)) * span
                    + con.curvature.abs_sum * span * span + 1e-300)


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
    off the bounds). A safeguarded Newton iteration (on the secular form of
    :meth:`_Inner.newton`; bisection inside the bracket when a step leaves it) finds the root
    in :math:`(0, K_\varepsilon]` to :math:`|\phi| \le` 1e-13 of the size of q's terms on the box
    (or ends on the feasible side of a bracket one ulp wide). If :math:`\phi(K_\varepsilon) > 0`
    the multiplier is :math:`K_\varepsilon` and that value is the slack; this is checked only
    when the iteration needs the bracket's upper end, so that a problem with a root pays for
    no evaluation at :math:`K_\varepsilon`.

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
    h_list = con.h.tolist()
    # a sum of finite entries may overflow: then the exact test decides
    if not (math.isfinite(sum(h_list)) and math.isfinite(con.c) and math.isfinite(con.curvature.abs_sum)) and not (
            np.all(np.isfinite(con.H)) and np.all(np.isfinite(con.h)) and math.isfinite(con.c)):
        raise SolverError("the sampled CLF constraint has non-finite data")
    lo_l, hi_l = np.asarray(lo, dtype=np.float64).tolist(), np.asarray(hi, dtype=np.float64).tolist()
    inner = _Inner(np.asarray(u_bar, dtype=np.float64).tolist(), con, lo_l, hi_l, float(weight), h_list)

    def done(u: list[float], slack: float, lam: float) -> QPSolution:
        return QPSolution(np.array(u), slack, float(lam), "exact", time.perf_counter() - t0)

    u = list(inner.last)  # clip(u_bar): lambda = 0
    if inner.value(u) <= 0.0:
        return done(u, 0.0, 0.0)
    tol = _q_tolerance(con, lo_l, hi_l, h_list)
    if not math.isfinite(tol):
        raise SolverError("the sampled CLF constraint overflows on the box")
    hinted = lam0 is not None and 0.0 < lam0 < k_eps
    root = inner.interior_root(float(lam0) if hinted else 0.0, k_eps, tol)  # type: ignore[arg-type]
    if root is not None:  # the common case: the solution lies inside the box
        return done(root[0], 0.0, root[1])
    u, q, dq = inner(0.0)
    lam = 0.0
    if hinted:
        lam = float(lam0)
        u, q, dq = inner(lam)
    # Bracket [a, b] of the root: phi(a) > 0 >= phi(b). b = k_eps is assumed until it is needed.
    a, b, u_b, lam_b, b_known = 0.0, k_eps, u, k_eps, False

    def upper_end() -> QPSolution | None:
        """Evaluate phi(k_eps): the least-violation solution if it is positive, else None."""
        nonlocal u_b, b_known
        u_k, q_k, _ = inner(k_eps)
        if math.isnan(q_k):
            raise SolverError("the sampled CLF constraint overflowed (q is NaN)")
        if q_k > 0.0:  # no box point meets the condition (at this penalty): least violation
            return done(u_k, q_k, k_eps)
        u_b, b_known = u_k, True
        return None

    for _ in range(200):
        if math.isnan(q):
            raise SolverError("the sampled CLF constraint overflowed (q is NaN)")
        if abs(q) <= tol:
            return done(u, 0.0, lam)
        if q > 0.0:
            a = lam
        else:
            b, u_b, lam_b, b_known = lam, u, lam, True
        if b - a <= 4.0 * EPS * b:
            break
        cand = inner.newton(lam, q, dq)  # safeguarded by the bracket
        if not a < cand < b:
            if not b_known and (slack := upper_end()) is not None:
                return slack
            # bisection, geometric while the bracket spans decades
            cand = math.sqrt(max(a, 1e-9 * b) * b) if b > 4.0 * a else 0.5 * (a + b)
        lam = cand
        u, q, dq = inner(lam)
    if not b_known and (slack := upper_end()) is not None:
        return slack
    return done(u_b, 0.0, lam_b)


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
