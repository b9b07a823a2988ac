"""The filter's side of the compiled kernel: one filter's constants, its calls and the warm-up.

:class:`FilterKernel` packs what a :class:`~sacclf_core.safety.filter.CLFQPFilter` holds fixed
(the model and its parameters, P, dt, the box and its rounding margins, the chord's tolerance and
difference steps) into the constants array of :mod:`sacclf_core.safety.kernel` once, and calls
the kernel for one step (:meth:`FilterKernel.one`), a batch (:meth:`FilterKernel.rows`), the
condition as a quadratic in u (:meth:`FilterKernel.condition_model`, what the constraint features
of the observation are made of), or an unfiltered measurement (:meth:`FilterKernel.measure`, the
monitor's). :func:`kernel_for` builds one when the system has a compiled model and numba is
present, else returns None (the Python path).

Warm-up: numba compiles the kernel on its first call, which takes tens of seconds, and writes it
to its on-disk cache next to ``kernel.py`` (``__pycache__``, keyed by that file's modification
time and size, so a fresh checkout or an edit of the file compiles once more); a later process
loads it from there in under a second. :func:`kernel_for` makes every entry point's first call
with a dummy step at the system's desired state (:meth:`FilterKernel.warm_up`), so the cost
lands when the first filter of a process is built, never in a first training step
(``benchmarks/results/filter.md`` gives the measured build time).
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
        #: entries of an output row: the scalars of ``kernel.OUT_FIELDS``, u (m), x_pred (n)
        self.width = _k.N_OUT + m + n

    def one(self, x: np.ndarray, u_rl: np.ndarray, u_prev: np.ndarray, k_eta: float, eta0: float, beta: float,
            k_eps: float, sampled: bool) -> np.ndarray:
        """One step; the output row (:data:`sacclf_core.safety.kernel.OUT_FIELDS`, u, x_pred).

        ``x``, ``u_rl`` and ``u_prev`` must be C-contiguous float64 vectors (:func:`plain`)."""
        out = np.empty(self.width)
        _k.filter_one(self.C, x, u_rl, u_prev, float(k_eta), float(eta0), float(beta), float(k_eps), bool(sampled),
                      out)
        return out

    def rows(self, X: np.ndarray, U_rl: np.ndarray, U_prev: np.ndarray, K_eta: np.ndarray, eta0: float, beta: float,
             k_eps: float, sampled: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """A step for each row: X (N, n), U_rl and U_prev (N, m), K_eta (N,) (C-contiguous float64,
        :func:`plain`) -> (the scalars (N_OUT, N), one row per field of ``kernel.OUT_FIELDS``, the
        commands u (N, m), the predictions x_pred (N, n), how many rows were handed back)."""
        N = X.shape[0]
        cols, u, x_pred = np.empty((_k.N_OUT, N)), np.empty((N, self.m)), np.empty((N, self.n))
        back = _k.filter_rows(self.C, X, U_rl, U_prev, K_eta, float(eta0), float(beta), float(k_eps), bool(sampled),
                              cols, u, x_pred)
        return cols, u, x_pred, int(back)

    def condition_model(self, x: np.ndarray, u0: np.ndarray, k_eta: float, eta0: float,
                        sampled: bool) -> QuadraticConstraint | None:
        """``CLFQPFilter.condition_model`` compiled, or None for the Python path to build it."""
        m = self.m
        out = np.empty(2 + m + m * m)
        _k.condition_model(self.C, x, u0, float(k_eta), float(eta0), bool(sampled), out)
        if out[0] != _k.OK:
            return None
        return QuadraticConstraint(H=out[2 + m:].reshape(m, m).copy(), h=out[2:2 + m].copy(), c=float(out[1]))

    def measure(self, x: np.ndarray, u: np.ndarray, k_eta: float, eta0: float,
                sampled: bool) -> tuple[float, float, float, float] | None:
        """``CLFQPFilter.measure``'s (V, vdot at u, q(u), v_next_pred) compiled (RK4 predictor), or None."""
        out = np.empty(5)
        _k.measure(self.C, x, u, float(k_eta), float(eta0), bool(sampled), out)
        if out[0] != _k.OK:
            return None
        _, V, vdot, q, v_next = out.tolist()
        return V, vdot, q, v_next

    def warm_up(self, x: np.ndarray) -> None:
        """Compile (or load from numba's cache) every entry point now, with one step at ``x``; and
        set :attr:`step`."""
        m = self.m
        u, X = np.zeros(m), x[None, :].copy()
        for sampled in (False, True):
            self.one(x, u, u, 0.0, 0.1, 0.0, 1e8, sampled)
            self.rows(X, u[None, :].copy(), u[None, :].copy(), np.zeros(1), 0.1, 0.0, 1e8, sampled)
            self.condition_model(x, u, 0.0, 0.1, sampled)
            self.measure(x, u, 0.0, 0.1, sampled)
        self.step = _entry_point(_k.filter_one, (self.C, x, u, u, 0.0, 0.1, 0.0, 1e8, True, np.empty(self.width)))

    #: ``kernel.filter_one`` for ``CLFQPFilter.filter``'s call: C-contiguous writeable float64
    #: vectors, four floats and a bool, exactly. It is the compiled specialisation for those types
    #: called directly, which skips numba's dispatch on the argument types (about 1 us of the
    #: call's 3); any other types must go through ``kernel.filter_one`` (or :meth:`one`).
    step = staticmethod(_k.filter_one)


def _entry_point(fn: object, args: tuple[object, ...]) -> object:
    """numba dispatcher ``fn``'s compiled specialisation for the types of ``args``, called without
    the dispatch on them; ``fn`` itself when there is no such specialisation (or no numba)."""
    try:
        import numba

        return fn.overloads[tuple(numba.typeof(a) for a in args)].entry_point  # type: ignore[attr-defined]
    except (ImportError, AttributeError, KeyError):  # pragma: no cover - numba is a dependency
        return fn


def kernel_for(system: ControlAffineSystem, P: np.ndarray, dt: float, lo: np.ndarray, hi: np.ndarray,
               fd_steps: list[float], utol: float) -> FilterKernel | None:
    """The warmed-up kernel for a filter on ``system``, or None (no compiled model, or no numba)."""
    model = system.compiled_model()
    if model is None or not _k.AVAILABLE:
        return None
    if model.kind not in _k.MODELS:
        raise ValueError(f"compiled_model().kind must be one of {sorted(_k.MODELS)}, got {model.kind!r}")
    params = tuple(float(v) for v in model.params)
    if not all(map(math.isfinite, params)):
        raise ValueError(f"compiled_model().params must be finite, got {params}")
    kern = FilterKernel(_k.MODELS[model.kind], params, system.n, system.m, system.k, P, dt, lo, hi, fd_steps, utol)
    kern.warm_up(np.asarray(system.x_desired, dtype=np.float64))
    return kern


__all__ = ["FilterKernel", "kernel_for", "plain"]
