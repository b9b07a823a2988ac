r"""Quadratic control Lyapunov functions designed from the linearised nominal model.

For the error dynamics :math:`\dot e = A e + B (u - u_{eq})` at the desired state and its
equilibrium command (:meth:`~sacclf_core.systems.base.ControlAffineSystem.linearize`; u_eq = 0
unless the system declares one) the LQR design solves the
Riccati equation :math:`A^\top P + P A - P B R^{-1} B^\top P + Q = 0`; the CLF is :math:`V(e) =
e^\top P e`. The ``"unit"`` design takes :math:`P = I` (the paper's baseline). A linearisation no
CLF can be designed for is refused (:func:`~sacclf_core.systems.base.check_stabilisable`).

Example:
    >>> from sacclf_core import make_system, design_clf
    >>> (design_clf(make_system("nct")).P.round(6) + 0.0).tolist()  # + 0.0: no negative zeros
    [[0.5, 0.0], [0.0, 1.0]]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sacclf_core.errors import ClfDesignError
from sacclf_core.systems.base import ControlAffineSystem, check_stabilisable


@dataclass(frozen=True)
class QuadraticCLF:
    """:math:`V(e) = e^\\top P e` on the error state.

    Attributes:
        P: (k, k) symmetric positive definite matrix.
        K: (m, k) LQR gain (u = u_eq - K e); for the unit design the LQR gain of the same (A, B, Q, R).
        method: ``"lqr"`` or ``"unit"``.
        Q: (k, k) state weight used for the design.
        R: (m, m) input weight used for the design.
        A, B: the linearisation the design used.
    """

    P: np.ndarray
    K: np.ndarray
    method: str
    Q: np.ndarray
    R: np.ndarray
    A: np.ndarray
    B: np.ndarray

    def V(self, e: np.ndarray) -> float:
        """V(e) = e' P e."""
        e = np.asarray(e, dtype=np.float64)
        return float(e @ self.P @ e)

    def grad(self, e: np.ndarray) -> np.ndarray:
        """dV/de = 2 P e, (k,)."""
        return 2.0 * (self.P @ np.asarray(e, dtype=np.float64))

    def riccati_residual(self) -> float:
        """Largest absolute entry of A'P + PA - P B R^-1 B' P + Q (zero for the LQR design)."""
        P, A, B = self.P, self.A, self.B
        res = A.T @ P + P @ A - P @ B @ np.linalg.solve(self.R, B.T @ P) + self.Q
        return float(np.max(np.abs(res)))

    def to_dict(self) -> dict[str, object]:
        return {"method": self.method, "P": self.P.tolist(), "K": self.K.tolist(),
                "Q": self.Q.tolist(), "R": self.R.tolist()}


def design_clf(
    system: ControlAffineSystem,
    method: str = "lqr",
    *,
    Q: np.ndarray | float | None = None,
    R: np.ndarray | float | None = None,
) -> QuadraticCLF:
    """Design a quadratic CLF for ``system``.

    Args:
        system: the nominal model; it is linearised at its desired state and equilibrium command
            (x_d, u_eq), so that the LQR law is u = u_eq - K e.
        method: ``"lqr"`` (P solves the Riccati equation) or ``"unit"`` (P = I).
        Q: (k, k) state weight, or a scalar meaning ``Q * I``; default the system's paper preset.
        R: (m, m) input weight, or a scalar meaning ``R * I``; default the system's paper preset.

    Raises:
        ClfDesignError: unknown method, Q not symmetric positive semi-definite, R not symmetric
            positive definite, (A, B) not stabilisable, or P not positive definite.
    """
    if method not in ("lqr", "unit"):
        raise ClfDesignError(f"method must be 'lqr' or 'unit', got {method!r}")
    lin = system.linearize()
    A, B = lin.A, lin.B
    Qm = _weight("Q", system.lqr_Q if Q is None else Q, system.k, definite=False)
    Rm = _weight("R", system.lqr_R if R is None else R, system.m, definite=True)
    check_stabilisable(A, B)
    K, S = _lqr(A, B, Qm, Rm)
    S = 0.5 * (S + S.T)
    P = S if method == "lqr" else np.eye(system.k)
    eig = np.linalg.eigvalsh(P)
    if eig.min() <= 0:
        raise ClfDesignError(f"P must be positive definite; its smallest eigenvalue is {eig.min():.3g}")
    P.flags.writeable = False
    return QuadraticCLF(P=P, K=K, method=method, Q=Qm, R=Rm, A=A, B=B)


def _lqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, S) of the continuous-time LQR: S solves the Riccati equation, K = R^-1 B' S.

    What python-control's ``lqr(A, B, Q, R)`` computes without slycot (the same scipy calls and
    its symmetry check on Q and R), without importing python-control: that brings scipy.signal and
    matplotlib, over a second of a run's start. scipy.linalg is imported here, on the first design.
    """
    from scipy.linalg import solve_continuous_are

    for name, M in (("Q", Q), ("R", R)):
        eps = np.finfo(M.dtype).eps
        if not np.all(eps > M - M.T):  # python-control's check: one-sided, to machine precision
            raise ClfDesignError(f"the Riccati equation has no stabilising solution: {name} must be a symmetric "
                                 f"matrix")
    try:
        S = solve_continuous_are(A, B, Q, R)
        K = np.linalg.solve(R, B.T @ S)
    except Exception as e:  # scipy raises several types for a failed Riccati solve
        raise ClfDesignError(f"the Riccati equation has no stabilising solution: {e}") from e
    return np.asarray(K, dtype=np.float64), np.asarray(S, dtype=np.float64)


def _weight(name: str, value: np.ndarray | float, size: int, *, definite: bool) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = float(arr) * np.eye(size)
    if arr.shape != (size, size):
        raise ClfDesignError(f"{name} must be a scalar or have shape ({size}, {size}), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ClfDesignError(f"{name} must be finite, got {arr.tolist()}")
    if not np.allclose(arr, arr.T, atol=1e-12):
        raise ClfDesignError(f"{name} must be symmetric, got {arr.tolist()}")
    low = float(np.linalg.eigvalsh(arr).min())
    if (definite and low <= 0) or (not definite and low < -1e-12):
        kind = "positive definite" if definite else "positive semi-definite"
        raise ClfDesignError(f"{name} must be {kind}; its smallest eigenvalue is {low:.3g}")
    return arr
