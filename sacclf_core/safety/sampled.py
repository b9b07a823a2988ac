r"""The sampled CLF condition's QP, a convex quadratic in u, and its solvers.

.. math::  \min_{u \in [u_{lo}, u_{hi}]} w \|u - \bar u\|^2 + K_\varepsilon \max(0, q(u)),
    \qquad q(u) = u^\top H u + 2 h^\top u + c,\ H \succeq 0 .

:func:`solve_sampled_exact` searches the one-dimensional dual: for a multiplier
:math:`\lambda` the Lagrangian's minimiser :math:`u(\lambda)` over the box is a clip per
coordinate (H diagonal), a secular equation (off the bounds) or a small active-set QP, and
:math:`q(u(\lambda))` is non-increasing, so a safeguarded Newton iteration brackets its root. It
works on Python lists (:mod:`sacclf_core.safety._linalg`) because its problems are tiny.
:func:`solve_sampled_qpsolvers` solves the same dual through qpsolvers (the ``"proxsuite"``
backend), and :func:`sacclf_core.safety.sampled_reference.solve_sampled_reference` is the plain
numpy oracle the tests hold both against.
"""

from __future__ import annotations

import functools
import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from sacclf_core.errors import SolverError
from sacclf_core.safety._linalg import Matrix, box_qp, box_qp_lists, cho_solve, cholesky, forward, jacobi_eigh, matvec
from sacclf_core.safety.affine import QPSolution

EPS = sys.float_info.epsilon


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

    def ellipsoid_draws(self, rng: np.random.Generator, n: int) -> np.ndarray | None:
        """n uniform draws on {u'Hu + 2h'u + c <= 0} when H is positive definite, else None."""
        try:
            L = np.linalg.cholesky(self.H)
        except np.linalg.LinAlgError:
            return None
        center = -np.linalg.solve(self.H, self.h)
        r2 = float(self.h @ -center) - self.c  # u'Hu + 2h'u + c = (u - center)'H(u - center) - r2
        if not (r2 > 0.0 and math.isfinite(r2)):
            return None
        m = len(center)
        z = rng.normal(size=(n, m))
        z *= (rng.uniform(size=(n, 1)) ** (1.0 / m)) / np.linalg.norm(z, axis=1, keepdims=True)
        # (u - center)'H(u - center) = r2 |z|^2 with u - center = sqrt(r2) L^-T z
        return center + math.sqrt(r2) * np.linalg.solve(L.T, z.T).T

    def with_linear(self, h: np.ndarray, c: float) -> QuadraticConstraint:
        """The constraint with the same H and new h, c (the filter's re-linearisations)."""
        new = QuadraticConstraint(self.H, h, c)
        if "curvature" in self.__dict__:
            new.__dict__["curvature"] = self.__dict__["curvature"]
        return new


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
            d, self.V = jacobi_eigh(self.H)
            self.d = [max(v, 0.0) for v in d]
            self.VT = [list(col) for col in zip(*self.V, strict=True)]
        top = max(self.d)
        self.positive_definite = top > 0.0 and min(self.d) > 1e-12 * top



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
            self.ub_e, self.h_e = matvec(curv.VT, u_bar), matvec(curv.VT, self.h)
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
                u, free, L_free = box_qp_lists(M, r, lo, hi, self.last, 100)
                dq = 0.0
                if L_free is not None:
                    Hu = matvec(H, u)
                    y = forward(L_free, [Hu[i] + h[i] for i in free])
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
        L = cholesky(M)
        u = cho_solve(L, r)
        Hu = matvec(H, u)
        y = forward(L, [a + b for a, b in zip(Hu, h, strict=True)])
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
        u = z if self.V is None else matvec(self.V, z)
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
    off the bounds). The common case, a root where :math:`u(\lambda)` is off the box bounds, is
    solved first (:meth:`_Inner.interior_root`); otherwise :func:`_bracketed_root` finds it.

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
    u, slack, lam = list(inner.last), 0.0, 0.0  # clip(u_bar): lambda = 0
    if inner.value(u) > 0.0:
        tol = _q_tolerance(con, lo_l, hi_l, h_list)
        if not math.isfinite(tol):
            raise SolverError("the sampled CLF constraint overflows on the box")
        start = float(lam0) if lam0 is not None and 0.0 < lam0 < k_eps else None
        root = inner.interior_root(0.0 if start is None else start, k_eps, tol)
        if root is not None:
            u, lam = root[0], root[1]
        else:
            u, slack, lam = _bracketed_root(inner, start, k_eps, tol)
    return QPSolution(np.array(u), slack, float(lam), "exact", time.perf_counter() - t0)


def _at_penalty(inner: _Inner, k_eps: float) -> tuple[list[float], float]:
    """u(k_eps) and phi(k_eps): a positive phi means no box point meets the condition at this penalty."""
    u_k, q_k, _ = inner(k_eps)
    if math.isnan(q_k):
        raise SolverError("the sampled CLF constraint overflowed (q is NaN)")
    return u_k, q_k


def _bracketed_root(inner: _Inner, start: float | None, k_eps: float, tol: float) -> tuple[list[float], float, float]:
    r"""The root of :math:`\phi(\lambda) = q(u(\lambda))` in :math:`(0, K_\varepsilon]`, or the least violation.

    A safeguarded Newton iteration (on the secular form of :meth:`_Inner.newton`; bisection inside
    the bracket when a step leaves it) to :math:`|\phi| \le` ``tol``, or to the feasible side of a
    bracket one ulp wide. The bracket's upper end :math:`K_\varepsilon` is evaluated only when
    the iteration needs it: if :math:`\phi(K_\varepsilon) > 0` the multiplier is
    :math:`K_\varepsilon` and that value is the slack.

    Returns:
        (u, slack, lambda).
    """
    lam = 0.0 if start is None else start
    u, q, dq = inner(lam)
    # Bracket [a, b] of the root: phi(a) > 0 >= phi(b). b = k_eps is assumed until it is needed.
    a, b, u_b, lam_b, b_known = 0.0, k_eps, u, k_eps, False
    for _ in range(200):
        if math.isnan(q):
            raise SolverError("the sampled CLF constraint overflowed (q is NaN)")
        if abs(q) <= tol:
            return u, 0.0, lam
        if q > 0.0:
            a = lam
        else:
            b, u_b, lam_b, b_known = lam, u, lam, True
        if b - a <= 4.0 * EPS * b:
            break
        cand = inner.newton(lam, q, dq)  # safeguarded by the bracket
        if not a < cand < b:
            if not b_known:
                u_b, q_k = _at_penalty(inner, k_eps)
                if q_k > 0.0:
                    return u_b, q_k, k_eps
                b_known = True
            # bisection, geometric while the bracket spans decades
            cand = math.sqrt(max(a, 1e-9 * b) * b) if b > 4.0 * a else 0.5 * (a + b)
        lam = cand
        u, q, dq = inner(lam)
    if not b_known:
        u_b, q_k = _at_penalty(inner, k_eps)
        if q_k > 0.0:
            return u_b, q_k, k_eps
    return u_b, 0.0, lam_b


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




__all__ = ["Curvature", "QuadraticConstraint", "box_qp", "solve_sampled_exact", "solve_sampled_qpsolvers"]
