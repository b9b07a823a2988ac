"""What the safety filter's calls return: one step (:class:`FilterResult`), a batch
(:class:`BatchResult`), the observation of a step (:class:`ObserveResult`) and an unfiltered
measurement (:class:`Measurement`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FilterResult:
    """What one call of :meth:`CLFQPFilter.filter` decided.

    Attributes:
        u: (m,) applied command, physical units, inside the actuator box.
        u_rl: (m,) proposed command, physical units.
        slack: CLF slack epsilon >= 0.
        eta: the decay rate eta(t) the constraint used, 1/s.
        k_eta: the adaptation gain at this step.
        V: V(e(x)).
        vdot_pred: predicted Vdot = L_fV + L_gV u at the applied command.
        vdot_rl: predicted Vdot at the proposed command.
        intervened: the CLF constraint was active (the QP moved the command beyond smoothing).
        multiplier: the CLF constraint's multiplier lambda.
        backend: the QP solver used.
        solve_time: QP wall time in s (for the sampled condition: all linearisations and solves).
        condition: ``"continuous"`` or ``"sampled"``, the CLF condition the QP enforced.
        v_next_pred: V at the nominal RK4 prediction of the next state under ``u`` (sampled
            condition; NaN for the continuous one, which does not predict over the step).
        iterations: QP solves this step took (re-linearisations of the sampled condition).
        fallback: ``None``, or the fallback this step took (``"nonfinite_proposal"``,
            ``"backend_failed"``, ``"sampled_failed"``, ``"safe_command"``; see
            :mod:`sacclf_core.safety.guard`).
        fallback_reason: what failed, when ``fallback`` is set.
        margin: the tightening of the condition in sqrt(V) units (0: none; see
            :func:`~sacclf_core.safety.mismatch.robust_target`).
        model: the model the condition used, ``"nominal"``, ``"learned"`` (the nominal model plus
            the learned correction) or ``"bound"`` (the nominal model with the bound's margin).
        correction: |a + B u|_P, the size of the learned correction at the applied command (sqrt(V) units).
    """

    u: np.ndarray
    u_rl: np.ndarray
    slack: float
    eta: float
    k_eta: float
    V: float
    vdot_pred: float
    vdot_rl: float
    intervened: bool
    multiplier: float
    backend: str
    solve_time: float
    condition: str = "continuous"
    v_next_pred: float = math.nan
    iterations: int = 1
    fallback: str | None = None
    fallback_reason: str = ""
    margin: float = 0.0
    model: str = "nominal"
    correction: float = 0.0

    @classmethod
    def of(cls, u: np.ndarray, u_rl: np.ndarray, slack: float, eta: float, k_eta: float, V: float, vdot_pred: float,
           vdot_rl: float, intervened: bool, multiplier: float, backend: str, solve_time: float, condition: str,
           v_next_pred: float, iterations: int, fallback: str | None, fallback_reason: str, margin: float = 0.0,
           model: str = "nominal", correction: float = 0.0) -> FilterResult:
        """The result with these fields, in their order: the same object as the constructor's, built
        without the frozen dataclass's per-field ``object.__setattr__`` (a few us, the compiled
        filter step's budget)."""
        res = object.__new__(cls)
        object.__setattr__(res, "__dict__", {
            "u": u, "u_rl": u_rl, "slack": slack, "eta": eta, "k_eta": k_eta, "V": V, "vdot_pred": vdot_pred,
            "vdot_rl": vdot_rl, "intervened": intervened, "multiplier": multiplier, "backend": backend,
            "solve_time": solve_time, "condition": condition, "v_next_pred": v_next_pred, "iterations": iterations,
            "fallback": fallback, "fallback_reason": fallback_reason, "margin": margin, "model": model,
            "correction": correction})
        return res


@dataclass(frozen=True)
class ObserveResult:
    """What :meth:`CLFQPFilter.observe` measured over the step just taken.

    Attributes:
        V: V at the start of the step.
        V_next: V measured at the new state.
        V_pred: V at the nominal model's prediction of the new state.
        mismatch: (V_next - V_model) / dt, what eta(t)'s adaptation sees.
        violated: the measured V broke the discrete rate (see ``VIOLATION_RTOL``).
        rose: V_next > V.
        k_eta: the gain after the update.
        eta: eta0 (1 + k_eta) after the update.
        V_model: V at the prediction the filter used (the corrected one with the learned model;
            ``V_pred`` otherwise).
        innovation: the learned model's one-step error before it fitted this step, |nu|_P / s(x)
            (NaN: the model did not fit the step).
    """

    V: float
    V_next: float
    V_pred: float
    mismatch: float
    violated: bool
    rose: bool
    k_eta: float
    eta: float
    V_model: float = math.nan
    innovation: float = math.nan



@dataclass(frozen=True)
class Measurement:
    """What :meth:`CLFQPFilter.measure` found for one command, unfiltered.

    Attributes:
        V: V(e(x)).
        vdot_pred: L_fV + L_gV u.
        eta: eta(t) now, 1/s.
        k_eta: the adaptation gain now.
        q: the selected condition's value at u (V/s; positive: the slack the QP would grant).
        v_next_pred: V at the condition's prediction of the next state (NaN for ``"continuous"``).
        condition: the condition the parameters select.
    """

    V: float
    vdot_pred: float
    eta: float
    k_eta: float
    q: float
    v_next_pred: float
    condition: str


@dataclass(frozen=True)
class BatchResult:
    """What :meth:`CLFQPFilter.filter_batch` decided for N states, row i as ``filter()`` at row i.

    Attributes:
        u: (N, m) applied commands, each inside the box.
        u_rl: (N, m) proposed commands (non-finite entries replaced, as ``filter()`` does).
        slack, multiplier: (N,) the CLF slack and the constraint's multiplier of each row.
        eta, k_eta: (N,) the decay rate each row's constraint used and the gain it came from.
        V, vdot_pred, vdot_rl: (N,) V(e(x)) and the predicted Vdot at u and at u_rl.
        intervened: (N,) bool, the CLF constraint was active.
        v_next_pred: (N,) V at the nominal prediction (sampled condition; NaN for continuous).
        iterations: (N,) int, QP solves per row.
        x_pred: (N, n) the nominal prediction of each next state, NaN where ``filter()`` would
            leave it to ``observe()`` (continuous condition, or a command moved into the box).
        backend: the solver of each row, as ``FilterResult.backend``.
        fallback, fallback_reason: each row's fallback (None) and why, as in ``FilterResult``.
        condition: the condition the batch enforced.
        solve_time: wall time of the whole batch's solves in s.
        margin, correction: (N,) as ``FilterResult.margin`` and ``FilterResult.correction``.
        model: (N,) int, the index in ``mismatch.KINDS`` of ``FilterResult.model``.
        offset: (N, k) the learned correction's a + B u at each row's command (NaN: none).
    """

    u: np.ndarray
    u_rl: np.ndarray
    slack: np.ndarray
    multiplier: np.ndarray
    eta: np.ndarray
    k_eta: np.ndarray
    V: np.ndarray
    vdot_pred: np.ndarray
    vdot_rl: np.ndarray
    intervened: np.ndarray
    v_next_pred: np.ndarray
    iterations: np.ndarray
    x_pred: np.ndarray
    backend: tuple[str, ...]
    fallback: tuple[str | None, ...]
    fallback_reason: tuple[str, ...]
    condition: str
    solve_time: float
    margin: np.ndarray | None = None
    correction: np.ndarray | None = None
    model: np.ndarray | None = None
    offset: np.ndarray | None = None

    def __len__(self) -> int:
        return self.u.shape[0]

    def row(self, i: int) -> FilterResult:
        """Row i as a :class:`FilterResult` (its ``solve_time`` is the batch's share per row)."""
        return FilterResult(
            u=self.u[i].copy(), u_rl=self.u_rl[i].copy(), slack=float(self.slack[i]), eta=float(self.eta[i]),
            k_eta=float(self.k_eta[i]), V=float(self.V[i]), vdot_pred=float(self.vdot_pred[i]),
            vdot_rl=float(self.vdot_rl[i]), intervened=bool(self.intervened[i]), multiplier=float(self.multiplier[i]),
            backend=self.backend[i], solve_time=self.solve_time / max(len(self), 1), condition=self.condition,
            v_next_pred=float(self.v_next_pred[i]), iterations=int(self.iterations[i]), fallback=self.fallback[i],
            fallback_reason=self.fallback_reason[i],
            margin=0.0 if self.margin is None else float(self.margin[i]),
            model="nominal" if self.model is None else _KINDS[int(self.model[i])],
            correction=0.0 if self.correction is None else float(self.correction[i]),
        )


_KINDS = ("nominal", "learned", "bound")  # as sacclf_core.safety.mismatch.KINDS (a test holds them together)


__all__ = ["BatchResult", "FilterResult", "Measurement", "ObserveResult"]
