"""The filter over a batch: N states and N proposals at once, each row as one ``filter()`` call.

:func:`filter_batch` (``CLFQPFilter.filter_batch``) is stateless. Each row brings its own
episode state, ``u_prev`` (the last command applied in that row's episode, for the beta
smoothing) and ``k_eta`` (that episode's eta(t) gain); the filter's own ``u_prev``, ``k_eta`` and
pending ``observe()`` are neither read nor changed. Row i's result is what ``filter()`` returns
on a filter whose ``u_prev`` and ``k_eta`` are row i's, number for number: the rows run the same
compiled step (:func:`sacclf_core.safety.kernel.filter_rows`, one call for the batch), and a row
the kernel hands back runs the same Python step (``CLFQPFilter.step_python``). A vectorised
environment keeps one ``u_prev`` row and one ``k_eta`` per environment: after the step it takes
``result.u`` as the next ``u_prev``, and updates ``k_eta`` from ``result.x_pred`` and the state
reached (:func:`sacclf_core.safety.adaptive.adapt_k_eta`, as ``observe()`` does).
"""

from __future__ import annotations

import time
from typing import Any, Protocol

import numpy as np

from sacclf_core.config import FilterParams
from sacclf_core.errors import FilterError
from sacclf_core.safety.compiled import plain
from sacclf_core.safety.guard import NonFiniteError, sanitize_proposal
from sacclf_core.safety.kernel import N_OUT, OK, OUT_FIELDS, PYTHON
from sacclf_core.safety.mismatch import KINDS
from sacclf_core.safety.results import BatchResult, FilterResult
from sacclf_core.systems.base import ControlAffineSystem


class CLFQPFilter(Protocol):
    """What :func:`filter_batch` uses of a :class:`~sacclf_core.safety.filter.CLFQPFilter` (a protocol
    here, so that this module, which the filter imports, does not import it back)."""

    system: ControlAffineSystem
    params: FilterParams
    kernel: Any
    nonfinite_proposal: str
    _lo: np.ndarray
    _hi: np.ndarray

    def kernel_takes(self, p: FilterParams) -> bool: ...

    def model_args(self, p: FilterParams) -> tuple[np.ndarray, bool, float, float]: ...

    def step_python(self, x: np.ndarray, u_rl: np.ndarray, replaced: bool, p: FilterParams, u_prev: np.ndarray,
                    k_eta: float) -> tuple[FilterResult, np.ndarray | None, np.ndarray | None]: ...

_COL = {name: i for i, name in enumerate(OUT_FIELDS)}


def _matrix(name: str, value: object, rows: int | None, cols: int) -> np.ndarray:
    """``value`` as a C-contiguous float64 (rows, cols) array, the caller's own when it is one
    already (rows None: any number)."""
    try:
        arr = plain(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError) as e:
        raise FilterError(f"{name} must be a real array of shape (N, {cols}), got {value!r}") from e
    if arr.ndim != 2 or arr.shape[1] != cols or (rows is not None and arr.shape[0] != rows):
        want = f"({'N' if rows is None else rows}, {cols})"
        raise FilterError(f"{name} must have shape {want}, got shape {arr.shape}")
    return arr


def _rows_in(flt: CLFQPFilter, X: object, U_rl: object, u_prev: object | None,
             k_eta: object | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The inputs in shape: X (N, n), U_rl (N, m), u_prev (N, m), k_eta (N,); their values are
    checked by :func:`_check_values`."""
    n, m = flt.system.n, flt.system.m
    X = _matrix("X", X, None, n)
    N = X.shape[0]
    U = _matrix("U_rl", U_rl, N, m)
    if u_prev is None:
        U_prev = np.tile(np.clip(flt.system.equilibrium_input(), flt._lo, flt._hi), (N, 1))
    else:
        U_prev = _matrix("u_prev", u_prev, N, m)
    if k_eta is None:
        K = np.zeros(N)
    elif np.ndim(k_eta) == 0:
        K = np.full(N, k_eta, dtype=np.float64)
    else:
        K = np.asarray(k_eta, dtype=np.float64)
        K = K.copy() if K.shape == (N,) else np.array(np.broadcast_to(K, (N,)))  # its own C-contiguous copy
    return X, U, U_prev, K


def _check_values(flt: CLFQPFilter, X: np.ndarray, U: np.ndarray, U_prev: np.ndarray, K: np.ndarray) -> None:
    """Raise for X not finite, u_prev or k_eta not finite, U not finite under ``nonfinite_proposal="raise"``."""
    bad = ~np.isfinite(X).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise NonFiniteError(f"X must be finite (no NaN or inf), got row {i}: {X[i].tolist()}")
    if not (np.isfinite(U_prev).all() and np.isfinite(K).all()):
        raise FilterError("u_prev and k_eta must be finite")
    if flt.nonfinite_proposal == "raise" and not np.isfinite(U).all():
        i = int(np.flatnonzero(~np.isfinite(U).all(axis=1))[0])
        raise NonFiniteError(f"u_rl must be finite (no NaN or inf), got row {i}: {U[i].tolist()}")


def filter_batch(flt: CLFQPFilter, X: object, U_rl: object, *, u_prev: object | None = None,
                 k_eta: object | None = None) -> BatchResult:
    """Filter N proposals at N states with the filter's current parameters (see the module's doc).

    Args:
        flt: the filter (its system, CLF, box, parameters and fallback counts).
        X: (N, n) states.
        U_rl: (N, m) proposed commands, physical units.
        u_prev: (N, m) each row's last applied command; default the value ``reset()`` gives,
            the equilibrium command u_eq (zero for the built-in systems) clipped into the box.
        k_eta: (N,) each row's adaptation gain, or one value for all; default 0.

    Raises:
        FilterError: a shape is wrong, or u_prev or k_eta is not finite.
        NonFiniteError: a state is not finite, or a proposal is not and the filter was built with
            ``nonfinite_proposal="raise"`` (as ``filter()`` raises).

    The result's arrays are its own (none is an input array). The values are checked only when
    the kernel hands a row back (it hands back every row with a value that is not finite, see
    ``kernel.LARGE``) or does not take the batch, so a batch the kernel does whole pays for no scan
    of its inputs; what raises, and with which message, is the same either way.
    """
    X, U, U_prev, K = _rows_in(flt, X, U_rl, u_prev, k_eta)
    N, n, m = X.shape[0], flt.system.n, flt.system.m
    p = flt.params
    t0 = time.perf_counter()
    if flt.kernel is not None and flt.kernel_takes(p):
        COLS, U_app, X_pred, Offset, n_back = flt.kernel.rows(X, U, U_prev, K, p.eta0, p.beta, p.k_eps,
                                                              p.condition == "sampled", *flt.model_args(p))
        back = np.flatnonzero(COLS[0] != OK).tolist() if n_back else []
    else:
        COLS, U_app, X_pred = np.zeros((N_OUT, N)), np.empty((N, m)), np.empty((N, n))
        Offset = np.full((N, flt.system.k), np.nan)
        COLS[0] = PYTHON  # every row in Python
        back = list(range(N))
    U_out = U.copy()
    backend, fallback, reason = _plain_rows(N)
    if back:
        _check_values(flt, X, U, U_prev, K)
        rows = [list(backend), list(fallback), list(reason)]
        for i in back:
            rows[0][i], rows[1][i], rows[2][i] = _python_row(flt, p, i, X[i], U[i], U_prev[i], float(K[i]), COLS,
                                                             U_app, X_pred, Offset, U_out)
        backend, fallback, reason = tuple(rows[0]), tuple(rows[1]), tuple(rows[2])
    solve_time = time.perf_counter() - t0
    lam = COLS[_COL["multiplier"]]
    return BatchResult(
        u=U_app, u_rl=U_out, slack=COLS[_COL["slack"]], multiplier=lam, eta=COLS[_COL["eta"]], k_eta=K,
        V=COLS[_COL["V"]], vdot_pred=COLS[_COL["vdot_pred"]], vdot_rl=COLS[_COL["vdot_rl"]], intervened=lam > 0.0,
        v_next_pred=COLS[_COL["v_next_pred"]], iterations=COLS[_COL["iterations"]].astype(np.int64), x_pred=X_pred,
        backend=backend, fallback=fallback, fallback_reason=reason, condition=p.condition, solve_time=solve_time,
        margin=COLS[_COL["margin"]], correction=COLS[_COL["correction"]],
        model=COLS[_COL["model"]].astype(np.int64), offset=Offset,
    )


_PLAIN: dict[int, tuple[tuple[str, ...], tuple[None, ...], tuple[str, ...]]] = {}


def _plain_rows(N: int) -> tuple[tuple[str, ...], tuple[None, ...], tuple[str, ...]]:
    """(backend, fallback, fallback_reason) of N rows the kernel did: built once per N (immutable, so shared)."""
    got = _PLAIN.get(N)
    if got is None:
        got = _PLAIN[N] = (("exact",) * N, (None,) * N, ("",) * N)
        if len(_PLAIN) > 64:  # a caller with ever-changing batch sizes: keep the cache small
            _PLAIN.clear()
            _PLAIN[N] = got
    return got


def _python_row(flt: CLFQPFilter, p: FilterParams, i: int, x: np.ndarray, u_rl: np.ndarray, u_prev: np.ndarray,
                k_eta: float, COLS: np.ndarray, U_app: np.ndarray, X_pred: np.ndarray, Offset: np.ndarray,
                U_out: np.ndarray) -> tuple[str, str | None, str]:
    """Row i by ``CLFQPFilter.step_python`` into column i of COLS (the kernel's scalars), row i of
    U_app, X_pred, Offset and U_out; returns its backend, fallback and the fallback's reason."""
    u_rl, replaced = sanitize_proposal(u_rl, u_prev)
    res, x_pred, offset = flt.step_python(x, u_rl, replaced, p, u_prev, k_eta)
    COLS[:, i] = [OK, res.iterations, 0.0, res.slack, res.multiplier, res.V, 0.0, res.vdot_pred, res.vdot_rl,
                  res.v_next_pred, res.eta, res.margin, KINDS.index(res.model), res.correction]
    U_app[i] = res.u
    X_pred[i] = np.nan if x_pred is None else x_pred
    Offset[i] = np.nan if offset is None else offset
    U_out[i] = res.u_rl
    return res.backend, res.fallback, res.fallback_reason


__all__ = ["filter_batch"]
