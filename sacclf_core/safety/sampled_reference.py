r"""A plain numpy solution of the sampled condition's QP, written to be read: the tests' oracle.

.. math::  \min_{u \in [lo, hi]} w \|u - \bar u\|^2 + K_\varepsilon \max(0, q(u)),
    \qquad q(u) = u^\top H u + 2 h^\top u + c .

The same one-dimensional dual as :func:`sacclf_core.safety.sampled.solve_sampled_exact`, by the
simplest means: the Lagrangian's minimiser :math:`u(\lambda)` over the box is found by trying
every active set (3^m of them, m <= 3), and the root of the non-increasing
:math:`q(u(\lambda))` by bisection. It is slow and shares no code with the fast solver; use it
to check that one, not in the filter.
"""

from __future__ import annotations

import itertools

import numpy as np

from sacclf_core.safety.sampled import QuadraticConstraint


def box_minimiser(M: np.ndarray, r: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """argmin of u'Mu - 2r'u over the box, M symmetric positive definite, by trying every active set.

    For each coordinate at its lower bound, its upper bound or free, the free coordinates solve
    the linear system of the face; the best candidate inside the box is the minimiser.
    """
    m = len(r)
    best, best_value = np.clip(np.zeros(m), lo, hi), np.inf
    for pattern in itertools.product((-1, 0, 1), repeat=m):
        kind = np.array(pattern)
        u = np.where(kind < 0, lo, hi).astype(np.float64)
        free = kind == 0
        if free.any():
            fixed = ~free
            u[free] = np.linalg.solve(M[np.ix_(free, free)], r[free] - M[np.ix_(free, fixed)] @ u[fixed])
        if np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12):
            u = np.clip(u, lo, hi)
            value = float(u @ M @ u - 2.0 * r @ u)
            if value < best_value:
                best, best_value = u, value
    return best


def solve_sampled_reference(
    u_bar: np.ndarray,
    con: QuadraticConstraint,
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    weight: float = 1.0,
    k_eps: float = 1e8,
    rtol: float = 1e-15,
) -> tuple[np.ndarray, float, float]:
    r"""(u, slack, multiplier) of the sampled QP.

    For a multiplier :math:`\lambda` the Lagrangian :math:`w\|u - \bar u\|^2 + \lambda q(u)` is
    minimised over the box by :func:`box_minimiser` with :math:`M = wI + \lambda H` and
    :math:`r = w \bar u - \lambda h`. If the clipped proposal meets the condition it is the
    solution; if :math:`u(K_\varepsilon)` does not, it is the least violation and its q is the
    slack; otherwise :math:`\lambda` is bisected (geometrically while the bracket spans decades)
    until the bracket is ``rtol`` wide, and the feasible end is returned.
    """
    u_bar, lo, hi = (np.asarray(v, dtype=np.float64) for v in (u_bar, lo, hi))
    m = len(u_bar)

    def u_of(lam: float) -> np.ndarray:
        return box_minimiser(weight * np.eye(m) + lam * con.H, weight * u_bar - lam * con.h, lo, hi)

    u = np.clip(u_bar, lo, hi)
    if con.value(u) <= 0.0:
        return u, 0.0, 0.0
    u = u_of(k_eps)
    if con.value(u) > 0.0:
        return u, con.value(u), k_eps
    a, b = 0.0, k_eps  # q(u(a)) > 0 >= q(u(b))
    while b - a > rtol * b:
        mid = np.sqrt(max(a, 1e-12 * b) * b) if b > 4.0 * a else 0.5 * (a + b)
        if not a < mid < b:
            break
        if con.value(u_of(mid)) > 0.0:
            a = mid
        else:
            b = mid
    return u_of(b), 0.0, b


__all__ = ["box_minimiser", "solve_sampled_reference"]
