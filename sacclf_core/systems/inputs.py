r"""Input limits beyond the actuator box: the rows :math:`A(x) u \le b(x)` a system may declare.

A system's commands lie in its box :math:`[u_{lo}, u_{hi}]`; a system may add linear limits that
couple its inputs or depend on the state (the PVTOL's :math:`|F_1| \le 0.1 F_2`) through
``input_constraints(x) -> (A, b)`` (:meth:`~sacclf_core.systems.base.ControlAffineSystem.input_constraints`).
:class:`InputLimits` is that set at one state, with what the plant, the baselines and the filter
ask of it: whether a command lies in it, the closest command that does (:meth:`InputLimits.project`),
the command that minimises a linear function over it (:meth:`InputLimits.minimise`, the filter's
last fallback), and a strictly convex QP over it (:func:`solve_qp`: exact, by enumerating its active sets).

Rounding: a command counts as admitted when it exceeds no bound by more than ``ROW_RTOL`` of
the row's scale (:meth:`InputLimits.scale`); the solvers work on the rows tightened by that much
(:meth:`InputLimits.tightened`), so that what they return is admitted although they stop at a
tolerance.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np

from sacclf_core.errors import SolverError

#: a command may exceed a row by this fraction of the row's scale and still count as admitted;
#: the solvers aim this far inside every row
ROW_RTOL = 1e-9
#: :func:`solve_qp` and :meth:`InputLimits.minimise` enumerate the active sets while there are at most
#: this many candidate sets of constraints, else they ask proxsuite
MAX_VERTEX_SETS = 20_000


@dataclass(frozen=True)
class InputLimits:
    """The admissible commands at one state: the box and the rows A u <= b.

    Attributes:
        lo, hi: (m,) the actuator box.
        A: (r, m) the rows' coefficients.
        b: (r,) their bounds.
    """

    lo: np.ndarray
    hi: np.ndarray
    A: np.ndarray
    b: np.ndarray

    @property
    def rows(self) -> int:
        return int(self.A.shape[0])

    @functools.cached_property
    def scale(self) -> np.ndarray:
        """(r,) each row's size on the box: |b_i| + sum_j |A_ij| max(|lo_j|, |hi_j|) (the unit of ``ROW_RTOL``)."""
        span = np.maximum(np.abs(self.lo), np.abs(self.hi))
        return np.abs(self.b) + np.abs(self.A) @ span + 1e-300

    @functools.cached_property
    def tightened(self) -> np.ndarray:
        """(r,) the bounds the solvers aim at: b less ``ROW_RTOL`` of each row's scale."""
        return self.b - ROW_RTOL * self.scale

    @functools.cached_property
    def _lists(self) -> tuple[list[float], list[float], list[list[float]], list[float]]:
        """(lo, hi, A, b + ROW_RTOL scale) as lists: what :meth:`admits` compares against."""
        return self.lo.tolist(), self.hi.tolist(), self.A.tolist(), (self.b + ROW_RTOL * self.scale).tolist()

    @functools.cached_property
    def constraints(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(C (r + 2m, m), d, tol): the tightened rows and the box's bounds as C u <= d, and 1e-12 of
        each one's scale (the feasibility tolerance of :func:`solve_qp`'s enumeration)."""
        m = self.lo.shape[0]
        eye = np.eye(m)
        C = np.ascontiguousarray(np.vstack([self.A, eye, -eye]), dtype=np.float64)
        d = np.concatenate([self.tightened, self.hi, -self.lo])
        span = np.maximum(np.abs(self.lo), np.abs(self.hi))
        return C, d, 1e-12 * (np.abs(d) + np.abs(C) @ span + 1e-300)

    def excess(self, u: np.ndarray) -> np.ndarray:
        """(r,) A u - b: positive where ``u`` breaks a row."""
        return self.A @ np.asarray(u, dtype=np.float64) - self.b

    def admits(self, u: np.ndarray) -> bool:
        """Whether ``u`` is finite, in the box and meets every row to ``ROW_RTOL`` of its scale."""
        ul = np.asarray(u, dtype=np.float64).tolist()
        lo, hi, A, bound = self._lists
        # NaN fails every comparison
        if not all(a <= v <= b for v, a, b in zip(ul, lo, hi, strict=True)):
            return False
        return all(sum(c * v for c, v in zip(row, ul, strict=True)) <= bd for row, bd in zip(A, bound, strict=True))

    def admits_rows(self, U: np.ndarray) -> np.ndarray:
        """(N,) bool: whether each row of ``U`` (N, m) meets every row of A u <= b (to ``ROW_RTOL``)."""
        U = np.asarray(U, dtype=np.float64)
        return np.all(U @ self.A.T - self.b <= ROW_RTOL * self.scale, axis=1)

    def project(self, u: np.ndarray) -> np.ndarray:
        """The admitted command closest to ``u`` (Euclidean): ``u`` itself when it is admitted, else a QP.

        Raises:
            SolverError: the set is empty at this state.
        """
        u = np.asarray(u, dtype=np.float64)
        if self.admits(u):
            return u
        m = u.shape[0]
        return solve_qp(self, 2.0 * np.eye(m), -2.0 * u)

    def minimise(self, a: np.ndarray, u_bar: np.ndarray) -> np.ndarray:
        """A command of the set that minimises a'u, the closest to ``u_bar`` among the vertices that do.

        The minimum of a linear function over a bounded polytope is attained at a vertex: the
        vertices (every m independent constraints met with equality, inside the others) are
        enumerated while there are at most ``MAX_VERTEX_SETS`` candidate sets, exactly; beyond
        that proxsuite solves the LP (as a QP with a small proximal term towards ``u_bar``).

        Raises:
            SolverError: no admitted vertex (the set is empty) or proxsuite failed.
        """
        a = np.asarray(a, dtype=np.float64)
        u_bar = np.asarray(u_bar, dtype=np.float64)
        m = a.shape[0]
        C, d, _ = self.constraints
        if math.comb(C.shape[0], m) <= MAX_VERTEX_SETS:
            best, best_key = None, (math.inf, math.inf)
            for rows in itertools.combinations(range(C.shape[0]), m):
                Cs = C[list(rows)]
                if abs(np.linalg.det(Cs)) < 1e-12 * max(1.0, float(np.max(np.abs(Cs)))) ** m:
                    continue
                v = np.linalg.solve(Cs, d[list(rows)])
                v = np.minimum(np.maximum(v, self.lo), self.hi)
                if not self.admits(v):
                    continue
                key = (float(a @ v), float(np.sum((v - u_bar) ** 2)))
                tie = 1e-12 * (abs(key[0]) + 1.0)
                if key[0] < best_key[0] - tie or (abs(key[0] - best_key[0]) <= tie and key[1] < best_key[1]):
                    best, best_key = v, key
            if best is None:
                raise SolverError("the admissible commands are empty at this state (no vertex meets every limit)")
            return best
        scale = float(np.max(np.abs(a))) or 1.0
        return solve_qp(self, 2e-6 * np.eye(m), a / scale - 2e-6 * u_bar)


def solve_qp(limits: InputLimits, P: np.ndarray, q: np.ndarray) -> np.ndarray:
    """argmin 1/2 u'Pu + q'u over the box and the tightened rows (:meth:`InputLimits.tightened`),
    P positive definite, checked: the point returned lies in the box and meets every row to ``ROW_RTOL``.

    Exact while there are at most ``MAX_VERTEX_SETS`` sets of at most m constraints
    (:func:`_enumerated_qp`), else by proxsuite (:func:`_proxsuite_qp`).

    Raises:
        SolverError: no admitted point (the set is empty), or proxsuite found none.
    """
    m, R = q.shape[0], limits.rows + 2 * q.shape[0]
    if sum(math.comb(R, k) for k in range(m + 1)) <= MAX_VERTEX_SETS:
        x = _enumerated_qp(limits, np.asarray(P, dtype=np.float64), np.asarray(q, dtype=np.float64))
    else:
        x = _proxsuite_qp(limits, P, q)
    x = np.minimum(np.maximum(x, limits.lo), limits.hi)
    if not limits.admits(x):
        raise SolverError(f"the input limits' QP gave a point that breaks them by "
                          f"{float(np.max(limits.excess(x))):.3g}")
    return x


def _enumerated_qp(limits: InputLimits, P: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The strictly convex QP over a polytope, exactly: its minimiser is the minimiser on the affine
    hull of its active constraints, so among the minimisers on {C_S u = d_S} for every set S of at
    most m independent constraints, the feasible one of least objective is it (the KKT point).

    The constraints C u <= d are the tightened rows and the box's 2m bounds; a candidate counts as
    feasible within 1e-12 of each constraint's scale. Compiled by numba (:func:`_enumerate_rows`).

    Raises:
        SolverError: no candidate is feasible (the set is empty).
    """
    C, d, tol = limits.constraints
    out = np.empty(q.shape[0])
    if not _enumerate(np.ascontiguousarray(P, dtype=np.float64), np.ascontiguousarray(q, dtype=np.float64), C, d,
                      tol, out):
        raise SolverError("the admissible commands are empty at this state (no point meets every input limit)")
    return out


def _kkt_rows(P, q, C, d, idx, k, K):  # pragma: no cover - numba
    """Write the KKT system [P C_S'; C_S 0 | -q; d_S] of the constraints ``idx[:k]`` into ``K``;
    return its largest entry (the scale of :func:`_eliminate_rows`' pivot test)."""
    m = q.shape[0]
    n = m + k
    scale = 0.0
    for i in range(n):
        for j in range(n + 1):
            K[i, j] = 0.0
    for i in range(m):
        for j in range(m):
            K[i, j] = P[i, j]
            scale = max(scale, abs(P[i, j]))
        K[i, n] = -q[i]
    for a in range(k):
        for j in range(m):
            K[m + a, j] = C[idx[a], j]
            K[j, m + a] = C[idx[a], j]
            scale = max(scale, abs(C[idx[a], j]))
        K[m + a, n] = d[idx[a]]
    return scale


def _eliminate_rows(K, n, scale):  # pragma: no cover - numba
    """Solve the n x n system in ``K`` (its last column the right-hand side, overwritten by the
    solution) by Gaussian elimination with partial pivoting; False when a pivot is below 1e-12 of
    ``scale`` (dependent constraints: no unique point)."""
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(K[r, c]) > abs(K[p, c]):
                p = r
        if abs(K[p, c]) <= 1e-12 * scale:
            return False
        if p != c:
            for j in range(n + 1):
                K[c, j], K[p, j] = K[p, j], K[c, j]
        for r in range(c + 1, n):
            f = K[r, c] / K[c, c]
            for j in range(c, n + 1):
                K[r, j] -= f * K[c, j]
    for c in range(n - 1, -1, -1):
        s = K[c, n]
        for j in range(c + 1, n):
            s -= K[c, j] * K[j, n]
        K[c, n] = s / K[c, c]
    return True


def _enumerate_rows(P, q, C, d, tol, out):  # pragma: no cover - numba
    """:func:`_enumerated_qp`'s search in plain loops: every set of k <= m of the R constraints (in
    lexicographic order), its KKT system solved (:func:`_kkt_rows`, :func:`_eliminate_rows`; sets
    of dependent constraints skipped), the feasible candidate of least objective into ``out``.
    Returns whether there was one."""
    m, R = q.shape[0], C.shape[0]
    K = np.empty((2 * m, 2 * m + 1))
    idx = np.empty(m, dtype=np.int64)
    best = np.inf
    found = False
    for k in range(m + 1):
        for i in range(k):
            idx[i] = i
        while True:
            n = m + k
            if _eliminate(K, n, _kkt(P, q, C, d, idx, k, K)):
                feasible = True
                for r in range(R):
                    s = -d[r]
                    for j in range(m):
                        s += C[r, j] * K[j, n]
                    if s > tol[r]:
                        feasible = False
                        break
                if feasible:
                    obj = 0.0
                    for i in range(m):
                        s = q[i]
                        for j in range(m):
                            s += 0.5 * P[i, j] * K[j, n]
                        obj += K[i, n] * s
                    if obj < best:
                        best = obj
                        found = True
                        for i in range(m):
                            out[i] = K[i, n]
            if k == 0:  # the next set of k indices, or the next k
                break
            i = k - 1
            while i >= 0 and idx[i] == R - k + i:
                i -= 1
            if i < 0:
                break
            idx[i] += 1
            for j in range(i + 1, k):
                idx[j] = idx[j - 1] + 1
    return found


try:
    import numba

    _kkt = numba.njit(cache=True, nogil=True)(_kkt_rows)
    _eliminate = numba.njit(cache=True, nogil=True)(_eliminate_rows)
    _enumerate = numba.njit(cache=True, nogil=True)(_enumerate_rows)
except ImportError:  # pragma: no cover - numba is a dependency; plain Python keeps a broken install usable
    _kkt, _eliminate, _enumerate = _kkt_rows, _eliminate_rows, _enumerate_rows


def _proxsuite_qp(limits: InputLimits, P: np.ndarray, q: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """:func:`solve_qp` by proxsuite's dense ProxQP (the many-constraint case).

    Raises:
        SolverError: proxsuite reported no solution or a point that is not finite.
    """
    import proxsuite  # local: only systems with many rows pay for the import

    m, r = q.shape[0], limits.rows
    qp = proxsuite.proxqp.dense.QP(m, 0, r, True)
    st = qp.settings
    st.eps_abs, st.eps_rel, st.max_iter = tol, 0.0, 10_000
    st.check_duality_gap, st.eps_duality_gap_abs, st.eps_duality_gap_rel = True, tol, 0.0
    st.verbose = False
    try:
        qp.init(np.ascontiguousarray(P, dtype=np.float64), np.ascontiguousarray(q, dtype=np.float64), None, None,
                np.ascontiguousarray(limits.A, dtype=np.float64), np.full(r, -np.inf), limits.tightened,
                np.ascontiguousarray(limits.lo, dtype=np.float64), np.ascontiguousarray(limits.hi, dtype=np.float64))
        qp.solve()
    except Exception as e:  # proxsuite raises several types
        raise SolverError(f"proxsuite failed on the input limits' QP: {e}") from e
    out = proxsuite.proxqp.QPSolverOutput
    status = qp.results.info.status
    x = np.array(qp.results.x, dtype=np.float64)
    if status not in (out.PROXQP_SOLVED, out.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE) or not np.all(np.isfinite(x)):
        raise SolverError(f"proxsuite found no point of the input limits' QP (status {status})")
    return x


__all__ = ["MAX_VERTEX_SETS", "ROW_RTOL", "InputLimits", "solve_qp"]
