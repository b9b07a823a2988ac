"""Small dense linear algebra on Python lists, for the sampled solver's problems (m <= 3).

Cholesky factor and solves, a cyclic Jacobi eigendecomposition and an active-set QP on a box.
Lists rather than numpy because the matrices are at most 3 x 3 and the solver runs several small
solves per control step, where numpy's per-call overhead costs more than the arithmetic
(decision 1 of docs/ARCHITECTURE.md; timings in ``benchmarks/results/sampled.md``).
"""

from __future__ import annotations

import math

import numpy as np

from sacclf_core.errors import SolverError

#: a small matrix as rows of floats
Matrix = list[list[float]]


def cholesky(A: Matrix) -> Matrix:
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


def forward(L: Matrix, b: list[float]) -> list[float]:
    """Solve L y = b for lower triangular L."""
    y = list(b)
    for i, Li in enumerate(L):
        s = y[i]
        for k in range(i):
            s -= Li[k] * y[k]
        y[i] = s / Li[i]
    return y


def cho_solve(L: Matrix, b: list[float]) -> list[float]:
    """Solve (L L') x = b."""
    x = forward(L, b)
    for i in range(len(x) - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, len(x)):
            s -= L[k][i] * x[k]
        x[i] = s / L[i][i]
    return x


def matvec(A: Matrix, x: list[float]) -> list[float]:
    out = []
    for row in A:
        s = 0.0
        for a, v in zip(row, x, strict=True):
            s += a * v
        out.append(s)
    return out


def jacobi_eigh(A: Matrix) -> tuple[list[float], Matrix]:
    """Eigenvalues and eigenvectors (columns) of a small symmetric matrix by cyclic Jacobi rotations.

    Each rotation zeroes one off-diagonal pair (Rutishauser's stable form of the angle); sweeps
    repeat until the off-diagonal part is below 1e-15 of the matrix's size, which takes 2-3 sweeps
    for the nearly diagonal H of the sampled condition. Pure Python on purpose: inside a training
    step LAPACK's eigh, run cold after each network update, costs more than these rotations.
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



def box_qp_lists(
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
            L = cholesky([[Q[i][j] for j in free] for i in free])
            alpha, block, lower = 1.0, -1, False
            step = []
            for t, i in zip(cho_solve(L, rhs), free, strict=True):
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
    u, _, _ = box_qp_lists(Q.tolist(), r.tolist(), lo.tolist(), hi.tolist(), u_start.tolist(), max_iter)
    return np.array(u)


__all__ = ["Matrix", "box_qp", "box_qp_lists", "cho_solve", "cholesky", "forward", "jacobi_eigh", "matvec"]
