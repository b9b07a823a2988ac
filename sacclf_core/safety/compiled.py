"""The filter's side of the compiled kernel: :class:`FilterKernel` packs one filter's fixed constants
(the model and its parameters, P, dt, the box and its margins, the chord's tolerance and
difference steps) into the array :mod:`sacclf_core.safety.kernel` reads, and calls the kernel for
one step, a batch, the condition as a quadratic in u, a measurement and the learned model's fit;
:func:`kernel_for` builds and warms one up (compiled, or loaded from numba's cache) when a system
has a compiled model. Layout and warm-up: docs/design-notes.md#sacclf_core.safety.compiled.
"""

from __future__ import annotations

import math

import numpy as np

from sacclf_core.safety import kernel as _k
from sacclf_core.safety.guard import box_margins
from sacclf_core.safety.sampled import QuadraticConstraint
from sacclf_core.systems.base import ControlAffineSystem

_F64 = np.dtype(np.float64)


def plain(a: np.ndarray) -> np.ndarray:
    """``a`` if it is a C-contiguous, writeable float64 array, else such a copy: what the kernel is
    compiled for (another layout or dtype would compile another specialisation in the middle of a run)."""
    if a.flags.carray and a.dtype == _F64:  # carray: C-contiguous, aligned and writeable
        return a
    return np.array(a, dtype=np.float64)


class FilterKernel:
    """The compiled step for one filter's constants.

    Args:
        kind: the compiled model's code (``sacclf_core.safety.kernel.MODELS``).
        params: the model's parameters.
        n, m, k: state, input and error dimensions.
        P: (k, k) the CLF's matrix.
        dt: the control period in s.
        lo, hi: (m,) the actuator box.
        fd_steps: (m,) the sampled condition's forward-difference steps.
        utol: the chord iteration's tolerance on the command.
    """

    def __init__(self, kind: int, params: tuple[float, ...], n: int, m: int, k: int, P: np.ndarray, dt: float,
                 lo: np.ndarray, hi: np.ndarray, fd_steps: list[float], utol: float) -> None:
        lo_ok, hi_ok, _, _ = box_margins(lo, hi)
        head = [float(kind), n, m, k, dt, utol, len(params), 0.0]
        self.C = np.array(head + lo.tolist() + hi.tolist() + lo_ok + hi_ok + list(fd_steps)
                          + np.asarray(P, dtype=np.float64).ravel().tolist() + list(params), dtype=np.float64)
        self.n, self.m, self.k = n, m, k
        #: entries of an output row: the scalars of ``kernel.OUT_FIELDS``, u (m), x_pred (n), the
        #: learned correction's offset (k)
        self.width = _k.N_OUT + m + n + k

    def one(self, x: np.ndarray, u_rl: np.ndarray, u_prev: np.ndarray, k_eta: float, eta0: float, beta: float,
            k_eps: float, sampled: bool, M: np.ndarray, learn: bool, kappa: float, bound_p: float) -> np.ndarray:
        """One step; the output row (:data:`sacclf_core.safety.kernel.OUT_FIELDS`, u, x_pred, offset).

        ``x``, ``u_rl`` and ``u_prev`` must be C-contiguous float64 vectors (:func:`plain`); ``M`` the
        learned model's state, ``learn``, ``kappa`` and ``bound_p`` its use (``CLFQPFilter.model_args``)."""
        out = np.empty(self.width)
        _k.filter_one(self.C, x, u_rl, u_prev, float(k_eta), float(eta0), float(beta), float(k_eps), bool(sampled),
                      M, bool(learn), float(kappa), float(bound_p), out)
        return out

    def rows(self, X: np.ndarray, U_rl: np.ndarray, U_prev: np.ndarray, K_eta: np.ndarray, eta0: float, beta: float,
             k_eps: float, sampled: bool, M: np.ndarray, learn: bool, kappa: float,
             bound_p: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """A step for each row: X (N, n), U_rl and U_prev (N, m), K_eta (N,) (C-contiguous float64,
        :func:`plain`) -> (the scalars (N_OUT, N), one row per field of ``kernel.OUT_FIELDS``, the
        commands u (N, m), the predictions x_pred (N, n), the corrections' offsets (N, k), how many
        rows were handed back)."""
        N = X.shape[0]
        cols, u, x_pred = np.empty((_k.N_OUT, N)), np.empty((N, self.m)), np.empty((N, self.n))
        off = np.empty((N, self.k))
        back = _k.filter_rows(self.C, X, U_rl, U_prev, K_eta, float(eta0), float(beta), float(k_eps), bool(sampled),
                              M, bool(learn), float(kappa), float(bound_p), cols, u, x_pred, off)
        return cols, u, x_pred, off, int(back)

    def condition_model(self, x: np.ndarray, u0: np.ndarray, k_eta: float, eta0: float, sampled: bool,
                        M: np.ndarray, learn: bool, kappa: float, bound_p: float) -> QuadraticConstraint | None:
        """``CLFQPFilter.condition_model`` compiled, or None for the Python path to build it."""
        m = self.m
        out = np.empty(2 + m + m * m)
        _k.condition_model(self.C, x, u0, float(k_eta), float(eta0), bool(sampled), M, bool(learn), float(kappa),
                           float(bound_p), out)
        if out[0] != _k.OK:
            return None
        return QuadraticConstraint(H=out[2 + m:].reshape(m, m).copy(), h=out[2:2 + m].copy(), c=float(out[1]))

    def measure(self, x: np.ndarray, u: np.ndarray, k_eta: float, eta0: float, sampled: bool, M: np.ndarray,
                learn: bool, kappa: float, bound_p: float) -> tuple[float, float, float, float] | None:
        """``CLFQPFilter.measure``'s (V, vdot at u, q(u), v_next_pred) compiled (RK4 predictor), or None."""
        out = np.empty(5)
        _k.measure(self.C, x, u, float(k_eta), float(eta0), bool(sampled), M, bool(learn), float(kappa),
                   float(bound_p), out)
        if out[0] != _k.OK:
            return None
        _, V, vdot, q, v_next = out.tolist()
        return V, vdot, q, v_next

    def observe(self, M: np.ndarray, x: np.ndarray, u: np.ndarray, x_next: np.ndarray, x_pred: np.ndarray | None,
                lam: float, prior: float) -> float:
        """``MismatchModel.update`` compiled: the transition into M (``x_pred`` None: predicted);
        returns the innovation's |nu|_P^2 / s^2 (NaN: not fitted)."""
        xp = self._nan_n if x_pred is None else x_pred
        return float(self.fit(self.C, M, x, u, x_next, xp, float(lam), float(prior)))

    def warm_up(self, x: np.ndarray, M: np.ndarray) -> None:
        """Compile (or load from numba's cache) every entry point now, with one step at ``x`` (``M``:
        a learned model of this filter's family); and set :attr:`step` and :attr:`fit`."""
        m = self.m
        u, X = np.zeros(m), x[None, :].copy()
        probe = M.copy()
        self._nan_n = np.full(self.n, np.nan)
        for sampled in (False, True):
            for learn, bound_p in ((False, -1.0), (True, 0.0)):
                self.one(x, u, u, 0.0, 0.1, 0.0, 1e8, sampled, probe, learn, 3.0, bound_p)
                self.rows(X, u[None, :].copy(), u[None, :].copy(), np.zeros(1), 0.1, 0.0, 1e8, sampled, probe, learn,
                          3.0, bound_p)
                self.condition_model(x, u, 0.0, 0.1, sampled, probe, learn, 3.0, bound_p)
                self.measure(x, u, 0.0, 0.1, sampled, probe, learn, 3.0, bound_p)
        _k.mismatch_observe(self.C, probe, x, u, x.copy(), self._nan_n, 0.999, 1e-3)
        self.step = _entry_point(_k.filter_one, (self.C, x, u, u, 0.0, 0.1, 0.0, 1e8, True, probe, True, 3.0, -1.0,
                                                 np.empty(self.width)))
        self.fit = _entry_point(_k.mismatch_observe, (self.C, probe, x, u, x.copy(), self._nan_n, 0.999, 1e-3))

    #: ``kernel.filter_one`` for ``CLFQPFilter.filter``'s call: C-contiguous writeable float64
    #: vectors, four floats, a bool, the model's array, a bool and two floats, exactly. It is the
    #: compiled specialisation for those types called directly, which skips numba's dispatch on the
    #: argument types (about 1 us of the call's 3); any other types must go through
    #: ``kernel.filter_one`` (or :meth:`one`).
    step = staticmethod(_k.filter_one)
    #: ``kernel.mismatch_observe`` likewise (:meth:`observe`)
    fit = staticmethod(_k.mismatch_observe)


def _entry_point(fn: object, args: tuple[object, ...]) -> object:
    """numba dispatcher ``fn``'s compiled specialisation for the types of ``args``, called without
    the dispatch on them; ``fn`` itself when there is no such specialisation (or no numba)."""
    try:
        import numba

        return fn.overloads[tuple(numba.typeof(a) for a in args)].entry_point  # type: ignore[attr-defined]
    except (ImportError, AttributeError, KeyError):  # pragma: no cover - numba is a dependency
        return fn


def kernel_for(system: ControlAffineSystem, P: np.ndarray, dt: float, lo: np.ndarray, hi: np.ndarray,
               fd_steps: list[float], utol: float, M: np.ndarray) -> FilterKernel | None:
    """The warmed-up kernel for a filter on ``system`` (``M``: its learned model's state), or None
    (no compiled model, or no numba)."""
    model = system.compiled_model()
    if model is None or not _k.AVAILABLE:
        return None
    if model.kind not in _k.MODELS:
        raise ValueError(f"compiled_model().kind must be one of {sorted(_k.MODELS)}, got {model.kind!r}")
    params = tuple(float(v) for v in model.params)
    if not all(map(math.isfinite, params)):
        raise ValueError(f"compiled_model().params must be finite, got {params}")
    kern = FilterKernel(_k.MODELS[model.kind], params, system.n, system.m, system.k, P, dt, lo, hi, fd_steps, utol)
    kern.warm_up(np.asarray(system.x_desired, dtype=np.float64), M)
    return kern


__all__ = ["FilterKernel", "kernel_for", "plain"]
