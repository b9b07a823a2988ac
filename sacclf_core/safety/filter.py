r"""The CLF-QP safety filter: :class:`CLFQPFilter`, the stateful shell around the two CLF conditions.
It holds what changes during a run (the live :class:`FilterParams`, eta(t)'s gain, u_prev, the
learned mismatch model, the fallback counts), forms each step's QP, applies the fallbacks, and in
:meth:`~CLFQPFilter.observe` fits the learned model, adapts eta(t) and measures the violation.
The compiled kernel does the step for the built-in systems; this Python path is its reference
(more: docs/design-notes.md#sacclf_core.safety.filter). Example:
    >>> import numpy as np
    >>> from sacclf_core import make_system, design_clf, CLFQPFilter, FilterParams
    >>> sys = make_system("nct")
    >>> flt = CLFQPFilter(sys, design_clf(sys), FilterParams(eta0=0.1, condition="continuous"))
    >>> res = flt.filter(np.array([1.0, -0.5]), np.array([10.0]))
    >>> bool(res.vdot_pred <= -res.eta * res.V + 1e-9)
    True
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from sacclf_core.clf import QuadraticCLF
from sacclf_core.config import FilterParams
from sacclf_core.errors import FilterError, SolverError
from sacclf_core.safety.adaptive import adapt_k_eta, eta_of
from sacclf_core.safety.batch import filter_batch
from sacclf_core.safety.compiled import kernel_for
from sacclf_core.safety.compiled import plain as _plain
from sacclf_core.safety.condition import (
    SAMPLED_MAX_ITER,
    SAMPLED_UTOL,
    ConditionSolve,
    ContinuousCondition,
    Linearisation,
    SampledCondition,
)
from sacclf_core.safety.guard import (
    FallbackCounter,
    NonFiniteError,
    as_vector,
    box_margins,
    check_into_box,
    safe_command,
    sanitize_proposal,
)
from sacclf_core.safety.kernel import N_OUT, OK
from sacclf_core.safety.mismatch import KINDS as _KINDS
from sacclf_core.safety.mismatch import PRIOR, Correction, MismatchModel
from sacclf_core.safety.queries import ConditionQueries
from sacclf_core.safety.report import VIOLATION_ATOL, VIOLATION_RTOL, violates
from sacclf_core.safety.results import BatchResult, FilterResult, Measurement, ObserveResult
from sacclf_core.systems.base import ControlAffineSystem

_clock = time.perf_counter


class _Adapted(NamedTuple):
    """What :meth:`CLFQPFilter.adapt_after` found: the new gain, V measured, V at the nominal and
    at the filter's own prediction, the adaptation's mismatch, the learned model's innovation."""

    k_eta: float
    V_next: float
    V_pred: float
    mismatch: float
    V_model: float
    innovation: float


@dataclass(frozen=True)
class _Guarded:
    """A condition's solve after the fallbacks: the solve, and the fallback taken (None) and why."""

    solve: ConditionSolve
    fallback: str | None = None
    reason: str = ""


class CLFQPFilter(ConditionQueries):
    """Minimally modify a proposed command so that the CLF decreases at rate eta(t).

    Args:
        system: the nominal model (f, g, error state, actuator box).
        clf: a quadratic CLF on the system's error state.
        params: filter parameters; replace :attr:`params` at any time, from any thread.
        dt: control period in s, used by the adaptation law and the violation test.

    The filter is used once per control step: :meth:`filter` with the state and the proposed
    command, then :meth:`observe` with the state the plant reached. :meth:`reset` starts an
    episode (``u_prev`` back to u_eq, ``k_eta`` to zero). :attr:`continuous` and :attr:`sampled` are
    the two conditions (:mod:`sacclf_core.safety.condition`); ``params.condition`` picks one.

    With ``compiled=True`` (the default) and a system that has a compiled model
    (:meth:`~sacclf_core.systems.base.ControlAffineSystem.compiled_model`: NCT and the satellite),
    the exact backend's step runs in the compiled kernel of :mod:`sacclf_core.safety.kernel`
    (built, and compiled or loaded from numba's cache, here); the Python path below it is the
    reference, takes every other case (the ``"proxsuite"`` backend, the Euler predictor, user
    systems) and redoes any step the kernel hands back, so the fallbacks are those of the Python
    path. ``compiled=False`` runs the Python path only. :meth:`filter_batch` filters many states
    at once.
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        clf: QuadraticCLF,
        params: FilterParams | None = None,
        *,
        dt: float | None = None,
        nonfinite_proposal: str = "raise",
        compiled: bool = True,
    ) -> None:
        if nonfinite_proposal not in ("raise", "fallback"):
            raise FilterError(f"nonfinite_proposal must be 'raise' or 'fallback', got {nonfinite_proposal!r}")
        #: what a proposal with NaN or inf entries does: ``"raise"`` a :class:`NonFiniteError`
        #: (the library default), or ``"fallback"`` to the last applied command's entries (what
        #: the training wrappers use, so that a diverging policy cannot stop a run).
        self.nonfinite_proposal = nonfinite_proposal
        if clf.P.shape != (system.k, system.k):
            raise FilterError(f"clf.P must have shape ({system.k}, {system.k}) for {system.name}, got {clf.P.shape}")
        self.system = system
        self.clf = clf
        self.dt = float(system.default_dt if dt is None else dt)
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise FilterError(f"dt must be in (0, inf) s, got {dt!r}")
        self._lock = threading.Lock()
        self._params = FilterParams() if params is None else self._check_params(params)
        self._P2 = 2.0 * clf.P
        self._lo = np.asarray(system.action_low, dtype=np.float64)
        self._hi = np.asarray(system.action_high, dtype=np.float64)
        self._margins = box_margins(self._lo, self._hi)
        #: the two CLF conditions; :attr:`params` selects which one a step enforces
        self.continuous = ContinuousCondition(self._lo, self._hi, clf.P, self.dt)
        self.sampled = SampledCondition(system, clf.P, self.dt, self._lo, self._hi)
        #: the learned correction of the nominal model (:mod:`sacclf_core.safety.mismatch`); it learns
        #: while ``params.model == "learned"``, across episodes (:meth:`reset` keeps it)
        self.mismatch = MismatchModel(system, clf.P, self.dt, self._lo, self._hi, self.sampled._fd_steps)
        self.k_eta = 0.0
        self.u_prev = np.clip(system.equilibrium_input(), self._lo, self._hi)
        # (x, u, V, eta, nominal prediction of the next state under u or None, V at the filter's own
        # prediction or NaN, the correction's offset a + B u or None) of the last filter()
        self._last: tuple[np.ndarray, np.ndarray, float, float, np.ndarray | None, float,
                          np.ndarray | None] | None = None
        #: how many times each fallback of :mod:`sacclf_core.safety.guard` was taken.
        self.fallbacks = FallbackCounter()
        self._shape_x, self._shape_u = (system.n,), (system.m,)
        self._kernel_params: tuple[object, ...] | None = None  # see filter()
        #: the compiled step (:mod:`sacclf_core.safety.compiled`), or None: the Python path only
        self.kernel = kernel_for(system, clf.P, self.dt, self._lo, self._hi, self.sampled._fd_steps,
                                 self.sampled._utol, self.mismatch.M) if compiled else None

    # ----------------------------------------------------------------- parameters
    @property
    def params(self) -> FilterParams:
        """The parameters the next :meth:`filter` call will use."""
        return self._params

    @params.setter
    def params(self, value: FilterParams) -> None:
        value = self._check_params(value)
        with self._lock:
            self._params = value

    @staticmethod
    def _check_params(value: object) -> FilterParams:
        if not isinstance(value, FilterParams):
            raise FilterError(f"params must be a FilterParams, got {type(value).__name__}")
        return value

    # ----------------------------------------------------------------- episode state
    def reset(self) -> None:
        """Start a new episode: u_prev = u_eq (the equilibrium command, 0 unless declared), k_eta = 0."""
        with self._lock:
            self.k_eta = 0.0
            self.u_prev = np.clip(self.system.equilibrium_input(), self._lo, self._hi)
            self._last = None

    def state_dict(self) -> dict[str, object]:
        """The filter's episode state and its learned model, for checkpoints."""
        return {"k_eta": self.k_eta, "u_prev": self.u_prev.tolist(), "params": self._params.to_dict(),
                "mismatch": self.mismatch.state_dict()}

    def load_state_dict(self, state: dict[str, object]) -> None:
        """Restore what :meth:`state_dict` saved."""
        u_prev = np.asarray(state["u_prev"], dtype=np.float64)
        if u_prev.shape != (self.system.m,) or not np.all(np.isfinite(u_prev)):
            raise FilterError(f"u_prev must be a finite vector of shape ({self.system.m},), got {u_prev.tolist()}")
        k_eta = float(state["k_eta"])  # type: ignore[arg-type]
        if not math.isfinite(k_eta):
            raise FilterError(f"k_eta must be finite, got {k_eta}")
        params = FilterParams.from_dict(state["params"]) if "params" in state else self._params  # type: ignore[arg-type]
        if "mismatch" in state:
            self.mismatch.load_state_dict(state["mismatch"])  # type: ignore[arg-type]
        with self._lock:
            self.k_eta = k_eta
            self.u_prev = np.clip(u_prev, self._lo, self._hi)
            self._params = params
            self._last = None

    # ----------------------------------------------------------------- the step
    def value(self, x: np.ndarray) -> float:
        """V(e(x))."""
        e = self.system.error(np.asarray(x, dtype=np.float64))
        return float(e @ self.clf.P @ e)

    def lie_derivatives(self, x: np.ndarray) -> tuple[float, float, np.ndarray]:
        """(V, L_fV, L_gV) at x; L_gV is (m,)."""
        lin = self._linearise(x)
        return lin.V, lin.Lf, lin.Lg

    def _linearise(self, x: np.ndarray) -> Linearisation:
        return Linearisation.at(self.system, self._P2, x)

    def _condition(self, p: FilterParams) -> ContinuousCondition | SampledCondition:
        return self.continuous if p.condition == "continuous" else self.sampled

    def filter(self, x: np.ndarray, u_rl: np.ndarray) -> FilterResult:
        """Filter the proposed command ``u_rl`` at state ``x`` (both physical units).

        A failing backend or a failing sampled solve take the fallbacks of
        :mod:`sacclf_core.safety.guard` (reported in ``fallback``, counted in :attr:`fallbacks`),
        and so does a proposal with NaN or inf entries when the filter was built with
        ``nonfinite_proposal="fallback"``; the command returned is always finite and inside the box.

        Raises:
            FilterError: ``x`` or ``u_rl`` has the wrong shape.
            NonFiniteError: ``x`` is not finite, V and its Lie derivatives are not finite there,
                or ``u_rl`` is not finite and ``nonfinite_proposal="raise"``.
        """
        p = self._params
        kp = self._kernel_params  # (p, whether the kernel takes p, eta0, beta, k_eps, sampled, model), once per p
        if kp is None or kp[0] is not p:
            kp = self._kernel_params = (p, self.kernel is not None and self.kernel_takes(p), float(p.eta0),
                                        float(p.beta), float(p.k_eps), p.condition == "sampled", *self.model_args(p))
        if kp[1] and self.kernel is not None and (res := self._filter_compiled(x, u_rl, kp)) is not None:
            return res
        x = as_vector("x", x, self.system.n)
        u_rl = as_vector("u_rl", u_rl, self.system.m, finite=self.nonfinite_proposal == "raise")
        u_rl, replaced = sanitize_proposal(u_rl, self.u_prev)
        return self._filter_python(x, u_rl, replaced, p)

    def model_in_use(self) -> str:
        """What the next step predicts with: ``"learned"`` (the learned model has the data to act),
        ``"bound"`` (the nominal model with ``mismatch_bound``'s margin), ``"nominal-only"`` (the
        learned model is chosen but has no data yet: the filter is the nominal one) or ``"nominal"``."""
        p = self._params
        if p.model == "learned" and self.mismatch.active:
            return "learned"
        if p.mismatch_bound is not None:
            return "bound"
        return "nominal-only" if p.model == "learned" else "nominal"

    def model_args(self, p: FilterParams) -> tuple[np.ndarray, bool, float, float]:
        """The learned model's arguments of the kernel's calls under ``p``: (its state array, whether it
        may act, kappa, the bound in the P-norm or -1)."""
        return self.mismatch.M, p.model == "learned", float(p.kappa), self.mismatch.bound_p(p.mismatch_bound)

    @staticmethod
    def kernel_takes(p: FilterParams) -> bool:
        """Whether the compiled kernel does the step for ``p``: the exact backend, and the RK4
        predictor for the sampled condition."""
        return p.backend == "exact" and (p.condition == "continuous" or p.predictor == "rk4")

    def filter_batch(self, X: np.ndarray, U_rl: np.ndarray, *, u_prev: np.ndarray | None = None,
                     k_eta: np.ndarray | float | None = None) -> BatchResult:
        """Filter N proposals ``U_rl`` (N, m) at N states ``X`` (N, n), row i as :meth:`filter` would
        with ``u_prev[i]`` and ``k_eta[i]`` as this filter's episode state.

        Stateless: each row's ``u_prev`` (default: the reset value) and ``k_eta`` (default 0) are
        given, and the filter's own episode state is not read or changed; see
        :mod:`sacclf_core.safety.batch`. Raises as :func:`~sacclf_core.safety.batch.filter_batch`.
        """
        return filter_batch(self, X, U_rl, u_prev=u_prev, k_eta=k_eta)

    def _filter_compiled(self, x: np.ndarray, u_rl: np.ndarray, kp: tuple[object, ...]) -> FilterResult | None:
        """:meth:`_filter_python`'s result from the kernel, or None for the Python path to do the step.

        The checks here are only those the kernel needs (float64 vectors of the right shapes); the
        kernel hands back any step with a value that is not finite or beyond ``kernel.LARGE`` (in
        x, u_rl or u_prev too), so that the Python path's checks raise or sanitise as before."""
        try:
            x, u_rl = np.asarray(x, dtype=np.float64), np.asarray(u_rl, dtype=np.float64)
        except (TypeError, ValueError):
            return None
        if x.shape != self._shape_x or u_rl.shape != self._shape_u:
            return None
        # C-contiguous, aligned, writeable (the dtype is float64 already): what the kernel was compiled for
        x = x if x.flags.carray else np.array(x)
        u_rl = u_rl if u_rl.flags.carray else np.array(u_rl)
        u_prev = _plain(self.u_prev)
        p, _, eta0, beta, k_eps, sampled, M, learn, kappa, bound_p = kp
        k_eta, kern = self.k_eta, self.kernel
        out = np.empty(kern.width)  # type: ignore[union-attr]  # per call: the kernel runs without the GIL
        t0 = _clock()
        kern.step(kern.C, x, u_rl, u_prev, float(k_eta), eta0, beta, k_eps, sampled, M, learn, kappa,  # type: ignore
                  bound_p, out)
        solve_time = _clock() - t0
        status, iterations, clipped, slack, lam, V, _lf, vdot, vdot_rl, v_next, eta, margin, model, size = \
            out[:N_OUT].tolist()
        if status != OK:
            return None
        m, n = self._shape_u[0], self._shape_x[0]
        u = out[N_OUT:N_OUT + m]  # views of this call's own output row
        x_pred = out[N_OUT + m:N_OUT + m + n] if sampled and not clipped else None
        offset = out[N_OUT + m + n:] if model == 1.0 else None
        with self._lock:
            self.u_prev = u
            self._last = (x, u, V, eta, x_pred, v_next if x_pred is not None else math.nan, offset)
        return FilterResult.of(u, u_rl, slack, eta, k_eta, V, vdot, vdot_rl, lam > 0.0, lam, "exact", solve_time,
                               p.condition, v_next, int(iterations), None, "", margin, _KINDS[int(model)], size)

    def _filter_python(self, x: np.ndarray, u_rl: np.ndarray, replaced: bool, p: FilterParams) -> FilterResult:
        """The step in Python: the reference, and the path of every case the kernel does not take."""
        res, x_pred, offset = self.step_python(x, u_rl, replaced, p, self.u_prev, self.k_eta)
        with self._lock:
            self.u_prev = res.u
            self._last = (x, res.u, res.V, res.eta, x_pred, res.v_next_pred if x_pred is not None else math.nan,
                          offset)
        return res

    def step_python(self, x: np.ndarray, u_rl: np.ndarray, replaced: bool, p: FilterParams, u_prev: np.ndarray,
                    k_eta: float) -> tuple[FilterResult, np.ndarray | None, np.ndarray | None]:
        """The Python step from ``u_prev`` and ``k_eta``, changing no episode state (fallbacks are
        counted); the result, the nominal prediction ``observe()`` would use (None: predict again)
        and the learned correction's offset a + B u at the command (None: no learned correction).

        ``x`` and ``u_rl`` are checked vectors (``u_rl`` sanitised, ``replaced`` saying whether it was)."""
        lin = self._linearise(x)
        V, Lf, Lg = lin.V, lin.Lf, lin.Lg
        if not (math.isfinite(V) and math.isfinite(Lf) and np.all(np.isfinite(Lg))):
            raise NonFiniteError(f"the CLF Lie derivatives are not finite at x={x.tolist()}")
        eta = eta_of(k_eta, p.eta0)
        weight = 1.0 + p.beta
        u_bar = (u_rl + p.beta * u_prev) / weight if p.beta > 0.0 else u_rl
        corr = self.correction_at(lin, p)
        guarded = self._solve(lin, eta, u_bar, weight, p, corr)
        res, fallback, reason = guarded.solve, guarded.fallback, guarded.reason
        sol = res.solution
        if replaced:
            self.fallbacks.add("nonfinite_proposal")
            if fallback is None:
                fallback, reason = "nonfinite_proposal", "the proposed command had NaN or inf entries (u_prev used)"
        if fallback is not None and fallback != "nonfinite_proposal":
            self.fallbacks.add(fallback)
        u = sol.u
        Lf, Lg, _ = lin.corrected(corr, self._P2, self.dt)
        offset = None if corr is None or corr.kind != "learned" else corr.offset(u)
        return FilterResult(
            u=u,
            u_rl=u_rl,
            slack=sol.slack,
            eta=eta,
            k_eta=k_eta,
            V=V,
            vdot_pred=Lf + float(Lg @ u),
            vdot_rl=Lf + float(Lg @ u_rl),
            intervened=sol.multiplier > 0.0,
            multiplier=sol.multiplier,
            backend=sol.backend,
            solve_time=sol.solve_time,
            condition=p.condition,
            v_next_pred=res.v_next_pred,
            iterations=res.iterations,
            fallback=fallback,
            fallback_reason=reason,
            margin=0.0 if corr is None else corr.margin,
            model="nominal" if corr is None else corr.kind,
            correction=0.0 if offset is None else math.sqrt(float(offset @ self.clf.P @ offset)),
        ), res.x_pred, offset

    def correction_at(self, lin: Linearisation, p: FilterParams) -> Correction | None:
        """What the learned model (``p.model == "learned"``) and the bound (``p.mismatch_bound``) add
        to the nominal prediction at ``lin.x``, or None: the nominal model alone."""
        learn = p.model == "learned"
        if not learn and p.mismatch_bound is None:
            return None
        corr = self.mismatch.correction(lin.x, lin.V, learn=learn, kappa=p.kappa, bound=p.mismatch_bound, e=lin.e,
                                        Je=lin.Je)
        return None if corr.kind == "nominal" else corr

    def _solve(self, lin: Linearisation, eta: float, u_bar: np.ndarray, weight: float, p: FilterParams,
               corr: Correction | None = None) -> _Guarded:
        """The QP with the fallbacks of :mod:`sacclf_core.safety.guard`; the command is inside the box."""
        lo, hi, reason, limits = self._lo, self._hi, "", lin.limits
        kind: str | None = None
        # with input limits the polytope solver takes either backend's place (safety/polytope.py)
        backends = [p.backend] if p.backend == "exact" or limits is not None else [p.backend, "exact"]
        if p.condition == "sampled":
            for backend in backends:
                try:
                    res = self.sampled.solve(lin, eta, u_bar, weight, backend=backend, predictor=p.predictor,
                                             k_eps=p.k_eps, corr=corr)
                    checked = check_into_box(res.solution, lo, hi, self._margins, limits)
                    # a command moved into the box by rounding: observe() predicts again
                    x_pred = None if checked.clipped else res.x_pred
                    return _Guarded(ConditionSolve(checked.solution, res.v_next_pred, x_pred, res.iterations),
                                    kind, reason)
                except (SolverError, np.linalg.LinAlgError, OverflowError, ValueError) as e:
                    reason += f"{backend} (sampled): {type(e).__name__}: {e}; "
                    kind = "backend_failed"
            kind, backends = "sampled_failed", ["exact"]
        for backend in backends:
            try:
                res = self.continuous.solve(lin, eta, u_bar, weight, backend=backend, k_eps=p.k_eps, corr=corr)
                checked = check_into_box(res.solution, lo, hi, self._margins, limits)
                return _Guarded(ConditionSolve(checked.solution), kind, reason)
            except (SolverError, OverflowError, ValueError, ZeroDivisionError) as e:
                reason += f"{backend}: {type(e).__name__}: {e}; "
                kind = "backend_failed"
        Lf, Lg, tight = lin.corrected(corr, self._P2, self.dt)
        return _Guarded(ConditionSolve(safe_command(Lg, Lf + eta * lin.V + tight, u_bar, lo, hi, limits)),
                        "safe_command", reason)

    def _fit(self, x: np.ndarray, u: np.ndarray, x_next: np.ndarray, x_pred: np.ndarray, V: float,
             memory: float) -> float:
        """The learned model's fit of one transition, compiled where the filter's step is."""
        if self.kernel is not None:
            try:
                xs, us, xn, xp = (_plain(np.asarray(a, dtype=np.float64)) for a in (x, u, x_next, x_pred))
            except (TypeError, ValueError):
                return math.nan
            if xs.shape == xn.shape == xp.shape == self._shape_x and us.shape == self._shape_u:
                return self.kernel.observe(self.mismatch.M, xs, us, xn, xp, 1.0 - 1.0 / memory, PRIOR)
        return self.mismatch.update(x, u, x_next, x_pred, V, memory)

    def observe(self, x_next: np.ndarray) -> ObserveResult:
        """Feed the state the plant reached after the last :meth:`filter`; updates k_eta.

        Raises:
            FilterError: no :meth:`filter` call since the last reset, or ``x_next`` not finite.
        """
        if self._last is None:
            raise FilterError("observe() needs a filter() call first in this episode")
        x_next = as_vector("x_next", x_next, self.system.n)
        x, u, V, eta, x_pred, v_model, offset = self._last
        got = self.adapt_after(x, u, V, x_pred, self.k_eta, x_next, v_model=v_model, offset=offset)
        with self._lock:
            self.k_eta = got.k_eta
            self._last = None
        return ObserveResult(
            V=V, V_next=got.V_next, V_pred=got.V_pred, mismatch=got.mismatch,
            violated=violates(V, got.V_next, eta, self.dt), rose=got.V_next > V, k_eta=got.k_eta,
            eta=eta_of(got.k_eta, self._params.eta0), V_model=got.V_model, innovation=got.innovation,
        )

    def adapt_after(self, x: np.ndarray, u: np.ndarray, V: float, x_pred: np.ndarray | None, k_eta: float,
                    x_next: np.ndarray, *, v_model: float = math.nan,
                    offset: np.ndarray | None = None) -> _Adapted:
        """What ``observe()`` does once the plant went from x (V) to ``x_next`` under u: the learned
        model fits the step (``params.model == "learned"``), and k_eta moves by the mismatch between
        the measured V and the filter's own prediction (``v_model``, or the nominal prediction
        ``x_pred`` plus ``offset``, the learned correction's a + B u; None: predicted here). No
        episode state changes."""
        p = self._params
        x_pred = self.system.step(x, u, self.dt, nominal=True) if x_pred is None else x_pred
        V_next, V_pred = self.value(x_next), self.value(x_pred)
        if offset is None:
            V_model = V_pred
        elif not math.isfinite(v_model):
            e = self.sampled.error_near(x, x_pred) + offset
            V_model = float(e @ self.clf.P @ e)
        else:
            V_model = v_model
        innovation = math.nan
        if p.model == "learned":
            innovation = math.sqrt(self._fit(x, u, x_next, x_pred, V, p.memory))
        mismatch = (V_next - V_model) / self.dt
        k_new = adapt_k_eta(k_eta, mismatch, V, eta0=p.eta0, omega_eta=p.omega_eta, eps=p.eps, dt=self.dt,
                            k_min=p.k_eta_min, k_max=p.k_eta_max)
        return _Adapted(k_new, V_next, V_pred, mismatch, V_model, innovation)


__all__ = [
    "SAMPLED_MAX_ITER",
    "SAMPLED_UTOL",
    "VIOLATION_ATOL",
    "VIOLATION_RTOL",
    "BatchResult",
    "CLFQPFilter",
    "FilterResult",
    "Measurement",
    "ObserveResult",
]
