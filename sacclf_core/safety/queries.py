"""What the filter answers about the CLF condition without filtering: whether commands meet it, the
condition as a quadratic in u (the observation's constraint features), a measurement of one
command (the monitor's view) and a draw from the commands that meet it (the feasible warm-up).

:class:`ConditionQueries` is a part of :class:`~sacclf_core.safety.filter.CLFQPFilter`; each
query uses the filter's current parameters, eta(t) and learned model, as its step does.
"""

from __future__ import annotations

import numpy as np

from sacclf_core.safety.adaptive import eta_of
from sacclf_core.safety.compiled import plain as _plain
from sacclf_core.safety.guard import as_vector
from sacclf_core.safety.results import Measurement
from sacclf_core.safety.sampled import QuadraticConstraint


class ConditionQueries:
    """The condition queries of :class:`~sacclf_core.safety.filter.CLFQPFilter` (a mixin: the
    attributes it reads are the filter's)."""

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
        lin = self._linearise(as_vector("x", x, self.system.n))
        eta = eta_of(self.k_eta, p.eta0)
        return self._condition(p).feasible_mask(lin, eta, np.asarray(U, dtype=np.float64), self.correction_at(lin, p))

    def condition_model(self, x: np.ndarray, u0: np.ndarray) -> QuadraticConstraint:
        """The CLF condition at ``x`` as a quadratic in u, q(u) = u'Hu + 2h'u + c <= 0, built at ``u0``.

        ``q`` is the condition the parameters select, at the current eta(t), in V/s as in the QP.
        For ``"continuous"`` it is ``L_fV + L_gV u + eta V`` (H = 0, exact). For ``"sampled"`` it
        is ``(V(e(x_pred(u))) - exp(-eta dt) V) / dt`` with the nominal RK4 prediction
        linearised at ``u0`` (the filter's own first linearisation: exact at ``u0``, and its
        quadratic part is the filter's H).
        """
        p = self._params
        x = as_vector("x", x, self.system.n)
        u0 = as_vector("u0", u0, self.system.m)
        if self.kernel is not None and (con := self.kernel.condition_model(_plain(x), _plain(u0), self.k_eta, p.eta0,
                                                                           p.condition == "sampled",
                                                                           *self.model_args(p))) is not None:
            return con
        lin = self._linearise(x)
        eta = eta_of(self.k_eta, p.eta0)
        corr = self.correction_at(lin, p)
        if p.condition == "continuous":
            return self.continuous.constraint(lin, eta, corr)
        return self.sampled.constraint(lin, eta, u0, corr)

    def measure(self, x: np.ndarray, u: np.ndarray) -> Measurement:
        """What the CLF says about command ``u`` at ``x`` without filtering it (the monitor's view)."""
        p, k_eta = self._params, self.k_eta
        eta = eta_of(k_eta, p.eta0)
        if self.kernel is not None and (p.condition == "continuous" or p.predictor == "rk4"):
            xa, ua = np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64)
            if xa.shape == self._shape_x and ua.shape == self._shape_u and (got := self.kernel.measure(
                    _plain(xa), _plain(ua), k_eta, p.eta0, p.condition == "sampled", *self.model_args(p))) is not None:
                return Measurement(V=got[0], vdot_pred=got[1], eta=eta, k_eta=k_eta, q=got[2], v_next_pred=got[3],
                                   condition=p.condition)
        lin = self._linearise(x)
        corr = self.correction_at(lin, p)
        q, v_next_pred = self._condition(p).measure(lin, eta, u, p.predictor, corr)
        Lf, Lg, _ = lin.corrected(corr, self._P2, self.dt)
        return Measurement(V=lin.V, vdot_pred=Lf + float(Lg @ u), eta=eta, k_eta=k_eta, q=q,
                           v_next_pred=v_next_pred, condition=p.condition)

    def sample_feasible(self, x: np.ndarray, rng: np.random.Generator, tries: int = 64) -> np.ndarray | None:
        """A command drawn uniformly from the commands in the box that meet the CLF condition at ``x``.

        Rejection sampling against the condition's quadratic model q(u) = u'Hu + 2h'u + c
        (:meth:`condition_model` at the box centre, cheap to evaluate on many draws): ``tries``
        uniform draws on the box, and where none of them passes and H is positive definite (the
        set is then an ellipsoid, which near the target can be a tiny part of the box), ``tries``
        uniform draws on that ellipsoid that fall in the box. The draws the model accepts are
        checked with the exact condition (:meth:`feasible_mask`) in their random order; the first
        that meets it is returned, or None when none does. For a system with input limits beyond
        the box only the draws that meet them count (:meth:`InputLimits.admits_rows`).
        """
        m, tries = self.system.m, int(tries)
        con = self.condition_model(x, 0.5 * (self._lo + self._hi))
        limits = self.system.input_limits(np.asarray(x, dtype=np.float64)) if self.system.has_input_constraints() \
            else None

        def accepted(U: np.ndarray) -> np.ndarray:
            with np.errstate(over="ignore", invalid="ignore"):
                q = np.einsum("ij,jk,ik->i", U, con.H, U) + 2.0 * (U @ con.h) + con.c
            keep = q <= 0.0
            return U[keep if limits is None else keep & limits.admits_rows(U)]

        U = accepted(rng.uniform(self._lo, self._hi, size=(tries, m)))
        if not len(U):
            U = con.ellipsoid_draws(rng, tries)
            U = accepted(U[np.all((self._lo <= U) & (self._hi >= U), axis=1)]) if U is not None else U
        for start in range(0, 0 if U is None else len(U), 4):
            ok = np.flatnonzero(self.feasible_mask(x, U[start:start + 4]))
            if ok.size:
                return U[start + ok[0]].copy()
        return None

    # ----------------------------------------------------------------- sampled condition
    def error_near(self, x: np.ndarray, x_new: np.ndarray) -> np.ndarray:
        """e(x_new) on the branch of x (:meth:`SampledCondition.error_near`)."""
        return self.sampled.error_near(x, x_new)

    def sampled_constraint(
        self, e0: np.ndarray, G: np.ndarray, V: float, eta: float, *, like: QuadraticConstraint | None = None,
        PG: np.ndarray | None = None,
    ) -> QuadraticConstraint:
        """The sampled condition for the affine prediction e0 + G u (:meth:`SampledCondition.affine_constraint`)."""
        return self.sampled.affine_constraint(e0, G, V, eta, like=like, PG=PG)


__all__ = ["ConditionQueries"]
