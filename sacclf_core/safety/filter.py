r"""The CLF-QP safety filter: CLF + QP + eta(t) adaptation + vibration dampening.

Two CLF conditions (``FilterParams.condition``); slack, actuator box, beta smoothing and the
eta(t) adaptation are the same for both.

``"continuous"`` (the paper's QP) constrains the derivative at the start of the step,

.. math::  L_f V(x) + L_g V(x)\, u + \eta V(e(x)) \le \varepsilon .

``"sampled"`` (the default) constrains what the held command does over the step,

.. math::  q(u) = \frac{V(e(\hat x_{k+1}(u))) - e^{-\eta \Delta t} V(e(x_k))}{\Delta t} \le \varepsilon ,

divided by :math:`\Delta t` so that the slack keeps the units (V/s) and the meaning of
:math:`K_\varepsilon`, and so that :math:`q \to L_fV + L_gV u + \eta V` as
:math:`\Delta t \to 0`. With an affine prediction :math:`e(\hat x_{k+1}) = e_0 + G u`,
:math:`q` is the convex quadratic :math:`u^\top H u + 2 h^\top u + c` with
:math:`H = G^\top P G / \Delta t \succeq 0`, solved exactly on its one-dimensional dual by
:func:`~sacclf_core.safety.qp.solve_sampled_exact`. The error on the predicted state is taken
on the current state's branch (:meth:`CLFQPFilter.error_near`; for the satellite the sign of
q3 now), so that the prediction stays smooth in u.

Which prediction. ``predictor="euler"``, :math:`\hat x = x + \Delta t (f + g u)`, makes e
affine in u at once, but it misses the O(dt^2) effect of u on the states u does not drive
directly (x1 of NCT, the satellite's quaternion), and that is exactly where the continuous
condition leaks. Measured at dt = 0.05 s with random proposals on the nominal plants (3
episodes, ``benchmarks/results/sampled.md`` has the full table): the measured V broke the
discrete rate on 36% (NCT) and 61% (satellite) of feasible steps under the continuous
condition, 45% and 51% under the Euler prediction, and on none under ``predictor="rk4"``. The
RK4 predictor is the nominal one-step RK4 map the adaptation law and the violation test use:
it is linearised in u at the clipped proposal (forward differences, ``G``), the quadratic is
solved, and the offset is re-evaluated at the solution with the same ``G`` (a chord iteration)
until the command moves by less than ``SAMPLED_UTOL`` of the box width, at most
``SAMPLED_MAX_ITER`` times. At that fixed point the prediction is exact at u whatever the error
in ``G``, so the constraint holds for the model the plant is measured against; a model bias
remains the adaptation law's job, as for the continuous condition. The iteration also ends as
soon as the exact prediction at the last solution lies within that tolerance of the constraint
(:meth:`CLFQPFilter._settle`; on its unsafe side the command is first moved onto the
constraint by a Newton step checked with one more prediction): on 1,500 random cases per
system the command then lay at most 1.03 tolerances farther from the proposal than the
converged fixed point's, and the solves per intervening step fell from 2.8 to 2.1 (NCT) and
1.4 (satellite). No extra margin is needed on the nominal plants: the remaining gap is the
iteration's tolerance, far below the violation test's ``VIOLATION_RTOL``.

Why the default is ``"sampled"``: the product promises that V decreases during learning, and
only the sampled condition keeps that promise for the measured V at the envs' control period
(0 violations at dt = 0.05, 0.01 and 0.002 s, where the continuous one breaks it on 20-60% of
the steps with random proposals and on up to 6% with a trained SAC policy). The price is filter
time: with the nominal step integrated on floats and the list-based solver of
:mod:`sacclf_core.safety.qp`, the sampled condition costs 0.16-0.20 ms a step with the
environment alone (0.02-0.04 ms for the continuous one) and about 0.3 ms inside training, where
its code runs cold after each network update: SAC-CLF trains at 0.94-0.97x of plain SAC with it
and at 0.98-1.03x with the continuous condition (``benchmarks/results/train.md``, two runs). The cost J of
one trained policy changes by at most 7% (ratios in ``benchmarks/results/sampled.md``).
``condition="continuous"`` reproduces the paper.

Example:
    >>> import numpy as np
    >>> from sacclf_core import make_system, design_clf, CLFQPFilter, FilterParams
    >>> sys = make_system("nct")
    >>> flt = CLFQPFilter(sys, design_clf(sys), FilterParams(eta0=0.1, condition="continuous"))
    >>> res = flt.filter(np.array([1.0, -0.5]), np.array([10.0]))
    >>> bool(res.vdot_pred <= -res.eta * res.V + 1e-9)
    True
    >>> flt.params = FilterParams(eta0=0.1, condition="sampled")
    >>> res = flt.filter(np.array([1.0, -0.5]), np.array([10.0]))
    >>> bool(res.v_next_pred <= np.exp(-res.eta * flt.dt) * res.V + 1e-9)
    True
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sacclf_core.clf import QuadraticCLF
from sacclf_core.config import FilterParams
from sacclf_core.errors import FilterError, SolverError
from sacclf_core.safety.adaptive import adapt_k_eta, eta_of
from sacclf_core.safety.guard import (
    FallbackCounter,
    NonFiniteError,
    box_margins,
    check_solution,
    safe_command,
    sanitize_proposal,
)
from sacclf_core.safety.qp import SAMPLED_SOLVERS, SOLVERS, QPSolution, QuadraticConstraint
from sacclf_core.systems.base import ControlAffineSystem

#: Tolerances of the measured CLF-violation test (docs/ARCHITECTURE.md, decision 7): a step violates
#: when V(e_{k+1}) > V(e_k) exp(-eta dt) + VIOLATION_RTOL V(e_k) + VIOLATION_ATOL.
VIOLATION_RTOL = 1e-3
VIOLATION_ATOL = 1e-8

#: The sampled condition with the ``"rk4"`` predictor re-linearises the nominal step at the last
#: solution until the command moves by less than SAMPLED_UTOL times the box width, at most
#: SAMPLED_MAX_ITER times.
SAMPLED_MAX_ITER = 8
SAMPLED_UTOL = 1e-6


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


@dataclass(frozen=True)
class ObserveResult:
    """What :meth:`CLFQPFilter.observe` measured over the step just taken.

    Attributes:
        V: V at the start of the step.
        V_next: V measured at the new state.
        V_pred: V at the nominal model's prediction of the new state.
        mismatch: (V_next - V_pred) / dt.
        violated: the measured V broke the discrete rate (see ``VIOLATION_RTOL``).
        rose: V_next > V.
        k_eta: the gain after the update.
        eta: eta0 (1 + k_eta) after the update.
    """

    V: float
    V_next: float
    V_pred: float
    mismatch: float
    violated: bool
    rose: bool
    k_eta: float
    eta: float


class CLFQPFilter:
    """Minimally modify a proposed command so that the CLF decreases at rate eta(t).

    Args:
        system: the nominal model (f, g, error state, actuator box).
        clf: a quadratic CLF on the system's error state.
        params: filter parameters; replace :attr:`params` at any time, from any thread.
        dt: control period in s, used by the adaptation law and the violation test.

    The filter is used once per control step: :meth:`filter` with the state and the proposed
    command, then :meth:`observe` with the state the plant reached. :meth:`reset` starts an
    episode (``u_prev`` and ``k_eta`` back to zero).
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        clf: QuadraticCLF,
        params: FilterParams | None = None,
        *,
        dt: float | None = None,
        nonfinite_proposal: str = "raise",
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
        self._lo_l, self._hi_l = self._lo.tolist(), self._hi.tolist()
        #: forward-difference steps of the sensitivity, and the chord tolerance, in the box's units
        self._fd_steps = [1e-7 * max(float(w), 1e-12) for w in (self._hi - self._lo).tolist()]
        self._utol = SAMPLED_UTOL * float(np.max(self._hi - self._lo))
        self.k_eta = 0.0
        self.u_prev = np.clip(np.zeros(system.m), self._lo, self._hi)
        # (x, u, V, eta, nominal prediction of the next state under u or None) of the last filter()
        self._last: tuple[np.ndarray, np.ndarray, float, float, np.ndarray | None] | None = None
        #: how many times each fallback of :mod:`sacclf_core.safety.guard` was taken.
        self.fallbacks = FallbackCounter()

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
        """Start a new episode: u_prev = 0 (clipped into the box), k_eta = 0."""
        with self._lock:
            self.k_eta = 0.0
            self.u_prev = np.clip(np.zeros(self.system.m), self._lo, self._hi)
            self._last = None

    def state_dict(self) -> dict[str, object]:
        """The filter's episode state, for checkpoints."""
        return {"k_eta": self.k_eta, "u_prev": self.u_prev.tolist(), "params": self._params.to_dict()}

    def load_state_dict(self, state: dict[str, object]) -> None:
        """Restore what :meth:`state_dict` saved."""
        u_prev = np.asarray(state["u_prev"], dtype=np.float64)
        if u_prev.shape != (self.system.m,) or not np.all(np.isfinite(u_prev)):
            raise FilterError(f"u_prev must be a finite vector of shape ({self.system.m},), got {u_prev.tolist()}")
        k_eta = float(state["k_eta"])  # type: ignore[arg-type]
        if not math.isfinite(k_eta):
            raise FilterError(f"k_eta must be finite, got {k_eta}")
        params = FilterParams.from_dict(state["params"]) if "params" in state else self._params  # type: ignore[arg-type]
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
        V, Lf, Lg, _, _ = self._lie(x)
        return V, Lf, Lg

    def _lie(self, x: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray, np.ndarray]:
        """(V, L_fV, L_gV, e(x), de/dx(x))."""
        sys = self.system
        e, Je = sys.error(x), sys.error_jacobian(x)
        grad_e = self._P2 @ e
        V = 0.5 * float(grad_e @ e)
        grad_x = grad_e @ Je
        return V, float(grad_x @ sys.f(x)), grad_x @ sys.g(x), e, Je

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
        x = self._vector("x", x, self.system.n)
        u_rl = self._vector("u_rl", u_rl, self.system.m, finite=self.nonfinite_proposal == "raise")
        u_rl, replaced = sanitize_proposal(u_rl, self.u_prev)
        V, Lf, Lg, e_x, Je = self._lie(x)
        if not (math.isfinite(V) and math.isfinite(Lf) and np.all(np.isfinite(Lg))):
            raise NonFiniteError(f"the CLF Lie derivatives are not finite at x={x.tolist()}")
        k_eta = self.k_eta
        eta = eta_of(k_eta, p.eta0)
        weight = 1.0 + p.beta
        u_bar = (u_rl + p.beta * self.u_prev) / weight if p.beta > 0.0 else u_rl
        sol, v_next_pred, x_pred, iterations, fallback, reason = self._solve(x, V, Lf, Lg, eta, u_bar, weight, p,
                                                                             e_x, Je)
        if replaced:
            self.fallbacks.add("nonfinite_proposal")
            if fallback is None:
                fallback, reason = "nonfinite_proposal", "the proposed command had NaN or inf entries (u_prev used)"
        if fallback is not None and fallback != "nonfinite_proposal":
            self.fallbacks.add(fallback)
        u = sol.u
        with self._lock:
            self.u_prev = u
            self._last = (x, u, V, eta, x_pred)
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
            v_next_pred=v_next_pred,
            iterations=iterations,
            fallback=fallback,
            fallback_reason=reason,
        )

    def _solve(
        self, x: np.ndarray, V: float, Lf: float, Lg: np.ndarray, eta: float, u_bar: np.ndarray, weight: float,
        p: FilterParams, e_x: np.ndarray, Je: np.ndarray,
    ) -> tuple[QPSolution, float, np.ndarray | None, int, str | None, str]:
        """The QP with the fallbacks of :mod:`sacclf_core.safety.guard`.

        Returns:
            (solution inside the box, V at the prediction or NaN, the nominal prediction of the
            next state under the solution's u or None, solves, fallback or None, reason).
        """
        lo, hi, reason = self._lo, self._hi, ""
        kind: str | None = None
        backends = [p.backend] if p.backend == "exact" else [p.backend, "exact"]
        if p.condition == "sampled":
            for backend in backends:
                try:
                    sol, v_next_pred, x_pred, iterations = self._solve_sampled(
                        x, V, eta, u_bar, weight, p if backend == p.backend else p.replace(backend=backend), e_x, Je)
                    checked = check_solution(sol, lo, hi, self._margins)
                    if checked.u is not sol.u:  # moved into the box by rounding: predict again in observe()
                        x_pred = None
                    return checked, v_next_pred, x_pred, iterations, kind, reason
                except (SolverError, np.linalg.LinAlgError, OverflowError, ValueError) as e:
                    reason += f"{backend} (sampled): {type(e).__name__}: {e}; "
                    kind = "backend_failed"
            kind, backends = "sampled_failed", ["exact"]
        b = Lf + eta * V
        for backend in backends:
            try:
                sol = SOLVERS[backend](u_bar, Lg, b, lo, hi, weight=weight, k_eps=p.k_eps)
                return check_solution(sol, lo, hi, self._margins), math.nan, None, 1, kind, reason
            except (SolverError, OverflowError, ValueError, ZeroDivisionError) as e:
                reason += f"{backend}: {type(e).__name__}: {e}; "
                kind = "backend_failed"
        return safe_command(Lg, b, u_bar, lo, hi), math.nan, None, 1, "safe_command", reason

    # ----------------------------------------------------------------- the feasible set
    def meets_condition(self, x: np.ndarray, u: np.ndarray) -> bool:
        """Whether command ``u`` (in the box) meets the CLF condition at ``x`` without slack.

        The condition is the one the parameters select, at the current eta(t): for
        ``"sampled"`` the exact nominal RK4 prediction, V(e(x_pred(u))) <= exp(-eta dt) V(e(x));
        for ``"continuous"`` L_fV + L_gV u + eta V <= 0. Such a command passes :meth:`filter`
        unchanged when beta = 0.
        """
        return bool(self.feasible_mask(x, np.asarray(u, dtype=np.float64)[None, :])[0])

    def feasible_mask(self, x: np.ndarray, U: np.ndarray) -> np.ndarray:
        """:meth:`meets_condition` for each row of ``U`` (N, m) at one state ``x``; (N,) bool."""
        p = self._params
        x = self._vector("x", x, self.system.n)
        V, Lf, Lg, e_x, Je = self._lie(x)
        eta = eta_of(self.k_eta, p.eta0)
        U = np.asarray(U, dtype=np.float64)
        if p.condition == "continuous":
            return Lf + U @ Lg + eta * V <= 0.0
        sys, dt, P = self.system, self.dt, self.clf.P
        target = math.exp(-eta * dt) * V
        xl = x.tolist()
        X = np.array([sys.nominal_step_floats(xl, u, dt) for u in U.tolist()])
        E = e_x + (X - x) @ Je.T
        return np.einsum("ij,jk,ik->i", E, P, E) <= target

    def condition_model(self, x: np.ndarray, u0: np.ndarray) -> QuadraticConstraint:
        """The CLF condition at ``x`` as a quadratic in u, q(u) = u'Hu + 2h'u + c <= 0, built at ``u0``.

        ``q`` is the condition the parameters select, at the current eta(t), in V/s as in the QP.
        For ``"continuous"`` it is ``L_fV + L_gV u + eta V`` (H = 0, exact). For ``"sampled"`` it
        is ``(V(e(x_pred(u))) - exp(-eta dt) V) / dt`` with the nominal RK4 prediction
        linearised at ``u0`` (the filter's own first linearisation: exact at ``u0``, and its
        quadratic part is the filter's H).
        """
        p = self._params
        x = self._vector("x", x, self.system.n)
        u0 = self._vector("u0", u0, self.system.m)
        V, Lf, Lg, e_x, Je = self._lie(x)
        eta = eta_of(self.k_eta, p.eta0)
        m = self.system.m
        if p.condition == "continuous":
            return QuadraticConstraint(H=np.zeros((m, m)), h=0.5 * Lg, c=Lf + eta * V)
        x_pred = self.system.step(x, u0, self.dt, nominal=True)
        e_pred = e_x + Je @ (x_pred - x)
        G = self._predict_jacobian(x, u0, Je, x_pred)
        return self.sampled_constraint(e_pred - G @ u0, G, V, eta)

    def sample_feasible(self, x: np.ndarray, rng: np.random.Generator, tries: int = 64) -> np.ndarray | None:
        """A command drawn uniformly from the commands in the box that meet the CLF condition at ``x``.

        Rejection sampling against the condition's quadratic model q(u) = u'Hu + 2h'u + c
        (:meth:`condition_model` at the box centre, cheap to evaluate on many draws): ``tries``
        uniform draws on the box, and where none of them passes and H is positive definite (the
        set is then an ellipsoid, which near the target can be a tiny part of the box), ``tries``
        uniform draws on that ellipsoid that fall in the box. The draws the model accepts are
        checked with the exact condition (:meth:`feasible_mask`) in their random order; the first
        that meets it is returned, or None when none does.
        """
        m, tries = self.system.m, int(tries)
        con = self.condition_model(x, 0.5 * (self._lo + self._hi))

        def accepted(U: np.ndarray) -> np.ndarray:
            with np.errstate(over="ignore", invalid="ignore"):
                q = np.einsum("ij,jk,ik->i", U, con.H, U) + 2.0 * (U @ con.h) + con.c
            return U[q <= 0.0]

        U = accepted(rng.uniform(self._lo, self._hi, size=(tries, m)))
        if not len(U):
            U = self._ellipsoid_draws(con, rng, tries)
            U = accepted(U[np.all((self._lo <= U) & (self._hi >= U), axis=1)]) if U is not None else U
        for start in range(0, 0 if U is None else len(U), 4):
            ok = np.flatnonzero(self.feasible_mask(x, U[start:start + 4]))
            if ok.size:
                return U[start + ok[0]].copy()
        return None

    @staticmethod
    def _ellipsoid_draws(con: QuadraticConstraint, rng: np.random.Generator, n: int) -> np.ndarray | None:
        """n uniform draws on {u'Hu + 2h'u + c <= 0} when H is positive definite, else None."""
        try:
            L = np.linalg.cholesky(con.H)
        except np.linalg.LinAlgError:
            return None
        center = -np.linalg.solve(con.H, con.h)
        r2 = float(con.h @ -center) - con.c  # u'Hu + 2h'u + c = (u - center)'H(u - center) - r2
        if not (r2 > 0.0 and math.isfinite(r2)):
            return None
        m = len(center)
        z = rng.normal(size=(n, m))
        z *= (rng.uniform(size=(n, 1)) ** (1.0 / m)) / np.linalg.norm(z, axis=1, keepdims=True)
        # (u - center)'H(u - center) = r2 |z|^2 with u - center = sqrt(r2) L^-T z
        return center + math.sqrt(r2) * np.linalg.solve(L.T, z.T).T

    # ----------------------------------------------------------------- sampled condition
    def error_near(self, x: np.ndarray, x_new: np.ndarray) -> np.ndarray:
        """e(x_new) on the branch of x: e(x) + (de/dx)(x) (x_new - x), (k,).

        Exact for both systems, whose error is affine in x on each branch (the satellite's sign
        s = sign(q3) is taken from ``x``), so that the prediction stays smooth in u.
        """
        return self.system.error(x) + self.system.error_jacobian(x) @ (x_new - x)

    def sampled_constraint(
        self, e0: np.ndarray, G: np.ndarray, V: float, eta: float, *, like: QuadraticConstraint | None = None,
        PG: np.ndarray | None = None,
    ) -> QuadraticConstraint:
        r"""The sampled condition for the affine prediction e_pred(u) = e0 + G u.

        .. math::  q(u) = \frac{(e_0 + G u)^\top P (e_0 + G u) - e^{-\eta \Delta t} V}{\Delta t}

        Args:
            e0: (k,) the prediction's offset.
            G: (k, m) its sensitivity to u.
            V: V(e(x)) now.
            eta: the decay rate in 1/s.
            like: a constraint built by this method with the same ``G``: its H (and what the
                solver derived from it) is reused, only h and c are computed.
            PG: ``P @ G``, if known.
        """
        P, dt = self.clf.P, self.dt
        if PG is None:
            PG = P @ G
        h = (e0 @ PG) / dt
        c = (float(e0 @ P @ e0) - math.exp(-eta * dt) * V) / dt
        if like is not None:
            return like.with_linear(h, c)
        return QuadraticConstraint(H=(G.T @ PG) / dt, h=h, c=c)

    def _predict_jacobian(self, x: np.ndarray, u: np.ndarray, Je: np.ndarray | None = None,
                          x_u: np.ndarray | None = None) -> np.ndarray:
        """d e_pred / d u of the nominal RK4 step at u by forward differences, (k, m).

        ``Je`` is the error's Jacobian at x (the error is affine in the state on x's branch) and
        ``x_u`` the step at u, if known. Forward differences on the float RK4 cost m steps; they
        were measured cheaper than differentiating the RK4 stages (a pass with three Jacobians
        of f on arrays) for both systems, and their ~1e-7 relative error only slows the chord
        iteration below, whose fixed point does not depend on G.
        """
        sys, dt = self.system, self.dt
        Je = sys.error_jacobian(x) if Je is None else Je
        xl, ul = x.tolist(), u.tolist()
        base = (sys.step(x, u, dt, nominal=True) if x_u is None else x_u).tolist()
        cols = []
        for j, du in enumerate(self._fd_steps):
            u_j = list(ul)
            u_j[j] += du
            cols.append([(a - b) / du for a, b in zip(sys.nominal_step_floats(xl, u_j, dt), base, strict=True)])
        return Je @ np.array(cols).T

    def _solve_sampled(
        self, x: np.ndarray, V: float, eta: float, u_bar: np.ndarray, weight: float, p: FilterParams,
        e_x: np.ndarray, Je: np.ndarray,
    ) -> tuple[QPSolution, float, np.ndarray, int]:
        """Solve the sampled condition (``e_x``, ``Je``: the error and its Jacobian at x).

        Returns:
            (solution, V at the nominal prediction, that prediction of the next state, solves).
        """
        t0 = time.perf_counter()
        solve = SAMPLED_SOLVERS[p.backend]
        sys, dt, P = self.system, self.dt, self.clf.P

        def err(x_new: np.ndarray) -> np.ndarray:  # error_near(x, x_new), with e(x) and de/dx(x) known
            return e_x + Je @ (x_new - x)

        if p.predictor == "euler":
            G = dt * (Je @ sys.g(x))
            sol = solve(u_bar, self.sampled_constraint(e_x + dt * (Je @ sys.f(x)), G, V, eta),
                        self._lo, self._hi, weight=weight, k_eps=p.k_eps)
            iterations = 1
            x_pred = sys.step(x, sol.u, dt, nominal=True)
            e_pred = err(x_pred)
        else:
            target = math.exp(-eta * dt) * V
            u_ref = np.array([min(max(v, a), b)
                              for v, a, b in zip(u_bar.tolist(), self._lo_l, self._hi_l, strict=True)])
            x_pred = sys.step(x, u_ref, dt, nominal=True)
            e_pred = err(x_pred)
            v_ref = float(e_pred @ P @ e_pred)
            if v_ref <= target:
                # The clipped proposal already meets the condition: it is the solution (lambda = 0),
                # whatever the sensitivity, so skip the linearisation.
                sol = QPSolution(u_ref, 0.0, 0.0, "exact" if p.backend == "exact" else "proxsuite",
                                 time.perf_counter() - t0)
                return sol, v_ref, x_pred, 1
            tol = self._utol
            G = self._predict_jacobian(x, u_ref, Je, x_pred)
            PG = P @ G
            hint: dict[str, float] = {}
            con: QuadraticConstraint | None = None
            for iterations in range(1, SAMPLED_MAX_ITER + 1):  # noqa: B007 (reported)
                con = self.sampled_constraint(e_pred - G @ u_ref, G, V, eta, like=con, PG=PG)
                sol = solve(u_bar, con, self._lo, self._hi, weight=weight, k_eps=p.k_eps, **hint)
                # Chord step: new offset at the new command, same sensitivity G. At a fixed point
                # the prediction is exact at u, whatever the error in G. (Re-linearising G at each
                # command, a Newton step, was measured: no fewer solves, more time.)
                x_pred = sys.step(x, sol.u, dt, nominal=True)
                e_pred = err(x_pred)
                u_l = sol.u.tolist()
                if max(abs(a - b) for a, b in zip(u_l, u_ref.tolist(), strict=True)) <= tol:
                    break
                if 0.0 < sol.multiplier < p.k_eps:
                    settled = self._settle(x, sol.u, u_l, x_pred, e_pred, PG, target, tol, err)
                    if settled is not None:
                        u_s, x_pred, e_pred = settled
                        if u_s is not sol.u:
                            sol = QPSolution(u_s, sol.slack, sol.multiplier, sol.backend, sol.solve_time)
                        break
                if p.backend == "exact" and sol.multiplier > 0.0:
                    hint = {"lam0": sol.multiplier}  # the next problem's multiplier is close
                u_ref = sol.u
        v_next_pred = float(e_pred @ P @ e_pred)
        sol = QPSolution(sol.u, sol.slack, sol.multiplier, sol.backend, time.perf_counter() - t0)
        return sol, v_next_pred, x_pred, iterations

    def _settle(
        self, x: np.ndarray, u: np.ndarray, u_l: list[float], x_pred: np.ndarray, e_pred: np.ndarray, PG: np.ndarray,
        target: float, tol: float, err: Callable[[np.ndarray], np.ndarray],
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """End the chord iteration at ``u`` if the next solve would move it by less than ``tol``.

        At a solution on the constraint, the exact prediction's V(e_pred) tells how far the next
        solve would move: (V - target) over the gradient of V in the free coordinates, to first
        order. On the safe side (V <= target) the command is kept. On the unsafe side the command
        is moved onto the constraint along that gradient (a Newton step on the constraint alone,
        aimed 0.1 % past it; its length is below ``tol``, the iteration's own resolution), and
        kept if the exact prediction there meets the condition.

        Returns:
            (command, its nominal prediction, the prediction's error), or None to iterate on.
        """
        excess = float(e_pred @ self.clf.P @ e_pred) - target
        # dV(e_pred)/du in the chord's linearisation, on the coordinates off the box bounds
        grad = [2.0 * g if a < v < b else 0.0
                for g, v, a, b in zip((e_pred @ PG).tolist(), u_l, self._lo_l, self._hi_l, strict=True)]
        g2 = sum(g * g for g in grad)
        if not g2 > 0.0 or abs(excess) > tol * math.sqrt(g2):
            return None
        if excess <= 0.0:
            return u, x_pred, e_pred
        step = (1.0 + 1e-3) * excess / g2
        u_s = np.array([min(max(v - step * g, a), b) for v, g, a, b in zip(u_l, grad, self._lo_l, self._hi_l,
                                                                            strict=True)])
        x_s = self.system.step(x, u_s, self.dt, nominal=True)
        e_s = err(x_s)
        if float(e_s @ self.clf.P @ e_s) > target:
            return None
        return u_s, x_s, e_s

    def observe(self, x_next: np.ndarray) -> ObserveResult:
        """Feed the state the plant reached after the last :meth:`filter`; updates k_eta.

        Raises:
            FilterError: no :meth:`filter` call since the last reset, or ``x_next`` not finite.
        """
        if self._last is None:
            raise FilterError("observe() needs a filter() call first in this episode")
        x_next = self._vector("x_next", x_next, self.system.n)
        x, u, V, eta, x_pred = self._last
        p = self._params
        if x_pred is None:
            x_pred = self.system.step(x, u, self.dt, nominal=True)
        V_next = self.value(x_next)
        V_pred = self.value(x_pred)
        mismatch = (V_next - V_pred) / self.dt
        k_new = adapt_k_eta(
            self.k_eta, mismatch, V, eta0=p.eta0, omega_eta=p.omega_eta, eps=p.eps, dt=self.dt,
            k_min=p.k_eta_min, k_max=p.k_eta_max,
        )
        with self._lock:
            self.k_eta = k_new
            self._last = None
        bound = V * math.exp(-eta * self.dt) + VIOLATION_RTOL * V + VIOLATION_ATOL
        return ObserveResult(
            V=V, V_next=V_next, V_pred=V_pred, mismatch=mismatch, violated=V_next > bound,
            rose=V_next > V, k_eta=k_new, eta=eta_of(k_new, p.eta0),
        )

    @staticmethod
    def _vector(name: str, value: np.ndarray, size: int, *, finite: bool = True) -> np.ndarray:
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise FilterError(f"{name} must be a real vector of shape ({size},), got {value!r}") from e
        if arr.shape != (size,):
            raise FilterError(f"{name} must have shape ({size},), got shape {arr.shape}")
        if finite and not math.isfinite(sum(arr.tolist())) and not np.all(np.isfinite(arr)):
            raise NonFiniteError(f"{name} must be finite (no NaN or inf), got {arr.tolist()}")
        return arr
