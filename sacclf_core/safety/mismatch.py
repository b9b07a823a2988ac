r"""The learned mismatch model: what the nominal model gets wrong, fitted online, with its uncertainty.

The filter predicts the next error state with the nominal model; the plant lands elsewhere. The
one-step error :math:`\rho = e(x_{k+1}) - \hat e_{k+1}` (on the branch of :math:`x_k`) is fitted
by a Bayesian linear model that is affine in the command, :math:`\hat\rho(x, u) = W \psi(x, u)`
with :math:`\psi = \phi_0(x) + \Phi_1(x) u`, so that the corrected prediction keeps the CLF
condition in the same family of QPs. Its predictive spread gives the margin by which the condition
is tightened. The manual's page on the safety filter derives both; :func:`robust_target` is the
tightened condition.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sacclf_core.errors import FilterError
from sacclf_core.safety import kernel as _k
from sacclf_core.systems.base import ControlAffineSystem

#: the information matrix's prior, towards which forgetting pulls it (per unit feature)
PRIOR = 1e-3
#: probes of the feature rows: states where de/dx g is evaluated to find its rows that are never zero
PROBES = 16


@dataclass(frozen=True)
class Correction:
    """What the filter adds to the nominal prediction at one state.

    Attributes:
        a: (k,) the predicted error of e(x_next) at u = 0.
        B: (k, m) its change per unit of command: the corrected prediction is nominal + a + B u.
        margin: the tightening of the condition in sqrt(V) units (see :func:`robust_target`).
        kind: ``"nominal"`` (no correction, no margin), ``"learned"`` (the learned model and its
            margin) or ``"bound"`` (the nominal model with the margin of ``filter.mismatch_bound``).
    """

    a: np.ndarray
    B: np.ndarray
    margin: float
    kind: str

    def offset(self, u: np.ndarray) -> np.ndarray:
        """a + B u, (k,)."""
        return self.a + self.B @ u


KINDS = ("nominal", "learned", "bound")


def robust_target(target: float, margin: float) -> float:
    r"""The tightened target of the sampled condition.

    With the prediction error bounded by ``margin`` in the P-norm, V(e_pred + delta) <= target for
    every such delta exactly when sqrt(V(e_pred)) <= sqrt(target) - margin. Where that is positive
    its square is returned; where it is not, no command can meet the condition and the negative
    square keeps the QP's least-violation point (the slack) continuous.
    """
    if not margin > 0.0:
        return target
    r = math.sqrt(max(target, 0.0)) - margin
    return r * r if r > 0.0 else -(r * r)


def step_sensitivity(system: ControlAffineSystem, x: np.ndarray, dt: float, fd_steps: list[float]) -> np.ndarray:
    """G0(x) = de/dx dF(x, 0)/du, the nominal RK4 step's sensitivity to the command at u = 0, by
    forward differences with steps ``fd_steps`` (as the sampled condition's), (k, m)."""
    xl = np.asarray(x, dtype=np.float64).tolist()
    m = system.m
    base = system.nominal_step_floats(xl, [0.0] * m, dt)
    cols = []
    for j, du in enumerate(fd_steps):
        u = [0.0] * m
        u[j] = du
        cols.append([(a - b) / du for a, b in zip(system.nominal_step_floats(xl, u, dt), base, strict=True)])
    return system.error_jacobian(x) @ np.array(cols).T


def feature_rows(system: ControlAffineSystem, dt: float, fd_steps: list[float]) -> list[int]:
    """The rows of G0(x) (:func:`step_sensitivity`) that are not zero at the desired state or at
    :data:`PROBES` seeded start states: the input features of the built-in family (zero rows would
    add nothing)."""
    rng = np.random.default_rng(0)
    states = [np.asarray(system.x_desired, dtype=np.float64)]
    states += [np.asarray(system.sample_initial_state(rng), dtype=np.float64) for _ in range(PROBES)]
    live = np.zeros(system.k, dtype=bool)
    for x in states:
        live |= np.any(np.abs(step_sensitivity(system, x, dt, fd_steps)) > 0.0, axis=1)
    return np.flatnonzero(live).tolist()


class MismatchModel:
    """The online fit of the nominal model's one-step error, for one filter.

    Args:
        system: the nominal model.
        P: (k, k) the CLF's matrix (the P-norm of the errors and the margin).
        dt: the control period.
        lo, hi: (m,) the actuator box (the margin is bounded over it).
        fd_steps: (m,) the forward-difference steps of the command sensitivity.

    The features are ``[1, e(x), (G0(x) u)[rows], extra(x)]``: the constant captures a steady
    disturbance, e(x) a drift linear in the error, the command's nominal effect over the step
    (:func:`step_sensitivity`) a wrong actuator gain or inertia, and ``extra`` what a system adds
    through ``mismatch_features(x)``.
    The state is one float64 array (:attr:`M`, layout in ``kernel.MM_HEAD``), which the compiled
    kernel reads and updates in place and :meth:`state_dict` saves.
    """

    def __init__(self, system: ControlAffineSystem, P: np.ndarray, dt: float, lo: np.ndarray,
                 hi: np.ndarray, fd_steps: list[float]) -> None:
        self.system, self.dt = system, float(dt)
        self.P = np.ascontiguousarray(P, dtype=np.float64)
        self.k, self.m = system.k, system.m
        self.fd_steps = list(fd_steps)
        self.rows = feature_rows(system, dt, self.fd_steps)
        self._extra = getattr(system, "mismatch_features", None)
        self.r = 0 if self._extra is None else self._extra_features(np.asarray(system.x_desired)).shape[0]
        self.p = 1 + self.k + len(self.rows) + self.r
        self.umax = np.maximum(np.abs(lo), np.abs(hi)).astype(np.float64)
        self._sqrt_pmax = math.sqrt(float(np.max(np.linalg.eigvalsh(self.P))))
        self.M = self._fresh()

    # ----------------------------------------------------------------- state
    def _fresh(self) -> np.ndarray:
        p, k = self.p, self.k
        head = [p, k, self.m, len(self.rows), self.r] + [0.0] * (_k.MM_HEAD - 5)
        eye = np.eye(p)
        return np.concatenate([np.array(head, dtype=np.float64), np.array(self.rows, dtype=np.float64),
                               np.zeros(k * p), math.sqrt(PRIOR) * eye.ravel(), PRIOR * eye.ravel(),
                               np.zeros(p * k)])

    def reset(self) -> None:
        """Forget every transition (the prior again; the filter is nominal-only until it has data)."""
        self.M[:] = self._fresh()

    @property
    def samples(self) -> float:
        """The effective number of transitions fitted (with forgetting)."""
        return float(self.M[5])

    @property
    def active(self) -> bool:
        """Whether the model has the data to act (its noise estimate has ``MM_MIN_SIGMA`` samples)."""
        return bool(self.M[6] >= _k.MM_MIN_SIGMA)

    @property
    def updates(self) -> int:
        """Transitions fitted since the last :meth:`reset`."""
        return int(self.M[7])

    def sigma(self, V: float) -> float:
        """The normalised spread of its one-step errors at V(e(x)) = V, the noise estimate of V's
        decade (|nu|_P / s(x) per unit of sqrt(1 + w^2); ``kernel._mm_sigma2``)."""
        return math.sqrt(float(_k.mm_sigma2(self.M, float(V))))

    @property
    def W(self) -> np.ndarray:
        """(k, p) the fitted coefficients (a copy)."""
        o = _k.MM_HEAD + len(self.rows)
        return self.M[o:o + self.k * self.p].reshape(self.k, self.p).copy()

    def state_dict(self) -> dict[str, object]:
        """The model's state, for checkpoints (exact: floats round-trip through JSON)."""
        return {"p": self.p, "M": self.M.tolist()}

    def load_state_dict(self, state: dict[str, object]) -> None:
        """Restore what :meth:`state_dict` saved.

        Raises:
            FilterError: the state is of another feature family, or not finite.
        """
        M = np.asarray(state.get("M"), dtype=np.float64)
        if M.shape != self.M.shape or int(state.get("p", -1)) != self.p or not np.all(np.isfinite(M)) \
                or not np.array_equal(M[:5], self.M[:5]):
            raise FilterError(f"the mismatch model's state does not fit this filter's ({self.p} features, "
                              f"{self.M.shape[0]} entries)")
        self.M[:] = M

    def copy_from(self, other: MismatchModel) -> None:
        """Take ``other``'s state (an evaluation's filter starts from the training filter's model)."""
        if other.M.shape != self.M.shape:
            raise FilterError("the mismatch models have different feature families")
        self.M[:] = other.M

    # ----------------------------------------------------------------- features
    def _extra_features(self, x: np.ndarray) -> np.ndarray:
        f = np.asarray(self._extra(x), dtype=np.float64).ravel()  # type: ignore[misc]
        if (self.r and f.shape != (self.r,)) or not np.all(np.isfinite(f)):
            raise FilterError(f"{type(self.system).__name__}.mismatch_features(x) must return {self.r or 'some'} "
                              f"finite values at every state, got {f.tolist()}")
        return f

    def features(self, x: np.ndarray, e: np.ndarray | None = None,
                 Je: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(phi0 (p,), Phi1 (p, m)) at x: psi(x, u) = phi0 + Phi1 u."""
        sys, k = self.system, self.k
        e = sys.error(x) if e is None else e
        Je = sys.error_jacobian(x) if Je is None else Je
        phi0 = np.zeros(self.p)
        Phi1 = np.zeros((self.p, self.m))
        phi0[0] = 1.0
        phi0[1:1 + k] = e
        if self.rows:
            Phi1[1 + k:1 + k + len(self.rows)] = step_sensitivity(sys, x, self.dt, self.fd_steps)[self.rows]
        if self.r:
            phi0[1 + k + len(self.rows):] = self._extra_features(x)
        return phi0, Phi1

    def bound_p(self, bound: float | None) -> float:
        """``filter.mismatch_bound`` (Euclidean, error units) as a bound in the P-norm; -1 for none."""
        return -1.0 if bound is None else self._sqrt_pmax * float(bound)

    # ----------------------------------------------------------------- use
    def correction(self, x: np.ndarray, V: float, *, learn: bool, kappa: float, bound: float | None,
                   e: np.ndarray | None = None, Je: np.ndarray | None = None) -> Correction:
        """The correction and margin at ``x`` (where V = V(e(x))); ``learn``: the learned model may
        act (else only the bound's margin); see ``kernel._mm_correct``."""
        phi0, Phi1 = self.features(x, e, Je)
        k, m = self.k, self.m
        out = np.empty(2 + k + k * m)
        _k.mismatch_correction(self.M, phi0, np.ascontiguousarray(Phi1), float(V), self.umax, bool(learn),
                               float(kappa), self.bound_p(bound), out)
        return Correction(out[2:2 + k].copy(), out[2 + k:].reshape(k, m).copy(), float(out[0]), KINDS[int(out[1])])

    def residual(self, x: np.ndarray, x_next: np.ndarray, x_pred: np.ndarray) -> np.ndarray:
        """rho = e(x_next) - e(x_pred) on x's branch, (k,)."""
        return self.system.error_jacobian(x) @ (np.asarray(x_next, dtype=np.float64) - x_pred)

    def update(self, x: np.ndarray, u: np.ndarray, x_next: np.ndarray, x_pred: np.ndarray, V: float,
               memory: float) -> float:
        """Fit one transition (x, u) -> x_next, ``x_pred`` the nominal prediction; returns the
        innovation's |nu|_P^2 / s(x)^2 (NaN: not fitted, a value was not finite)."""
        rho = self.residual(x, x_next, x_pred)
        if not (np.all(np.isfinite(rho)) and math.isfinite(V) and np.all(np.abs(rho) < _k.LARGE)):
            return math.nan
        phi0, Phi1 = self.features(x)
        psi = phi0 + Phi1 @ np.asarray(u, dtype=np.float64)
        return float(_k.mismatch_update(self.M, psi, rho, float(V), 1.0 - 1.0 / float(memory), PRIOR, self.P))


__all__ = ["KINDS", "PRIOR", "Correction", "MismatchModel", "feature_rows", "robust_target", "step_sensitivity"]
