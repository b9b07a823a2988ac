r"""What the safety filter does with bad input and failing solvers: the input checks and the
fallbacks, applied by :mod:`sacclf_core.safety.filter` in a fixed order. The promise: ``filter()``
returns a finite command inside the box and a finite, non-negative slack for every finite state,
or raises a named error; a fallback (``"nonfinite_proposal"``, ``"backend_failed"``,
``"sampled_failed"``, ``"safe_command"``) is reported in ``FilterResult.fallback``, counted, and
written to the run's ``events.jsonl``. With input limits beyond the box every command is checked
against the rows too. The table of every case and what the filter does:
docs/design-notes.md#sacclf_core.safety.guard and the manual's reliability page.
"""

from __future__ import annotations

import math
import sys
import threading
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

from sacclf_core.errors import FilterError, SolverError
from sacclf_core.safety.affine import QPSolution
from sacclf_core.safety.polytope import safe_command_limited
from sacclf_core.systems.inputs import InputLimits

#: fallback kinds, in the order the filter may take them.
FALLBACKS = ("nonfinite_proposal", "backend_failed", "sampled_failed", "safe_command")
#: a solution may leave the box by this fraction of its width (rounding) before it is refused.
BOX_RTOL = 1e-9
#: events.jsonl gets the first RECORD_FIRST fallbacks of a kind, then every RECORD_EVERY-th.
RECORD_FIRST = 100
RECORD_EVERY = 1000


class NonFiniteError(FilterError):
    """The state, or V and its Lie derivatives there, are not finite: no command can be certified."""


def as_vector(name: str, value: np.ndarray, size: int, *, finite: bool = True) -> np.ndarray:
    """``value`` as a float64 vector of shape (size,), finite unless ``finite=False``.

    Raises:
        FilterError: not a real vector of that shape.
        NonFiniteError: NaN or inf entries (when ``finite``).
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise FilterError(f"{name} must be a real vector of shape ({size},), got {value!r}") from e
    if arr.shape != (size,):
        raise FilterError(f"{name} must have shape ({size},), got shape {arr.shape}")
    if finite and not math.isfinite(sum(arr.tolist())) and not np.all(np.isfinite(arr)):
        raise NonFiniteError(f"{name} must be finite (no NaN or inf), got {arr.tolist()}")
    return arr


def sanitize_proposal(u_rl: np.ndarray, u_safe: np.ndarray) -> tuple[np.ndarray, bool]:
    """``u_rl`` with its NaN / inf entries replaced by ``u_safe``'s; and whether any was.

    Args:
        u_rl: (m,) proposed command, physical units.
        u_safe: (m,) a finite command inside the box (the last applied one).
    """
    if all(map(math.isfinite, u_rl.tolist())):  # the common case, without numpy temporaries
        return u_rl, False
    return np.where(np.isfinite(u_rl), u_rl, u_safe), True


def box_margins(lo: np.ndarray, hi: np.ndarray) -> tuple[list[float], list[float], list[float], list[float]]:
    """(lo - tol, hi + tol, lo, hi) as lists, tol = ``BOX_RTOL`` of the width: for :func:`check_solution`."""
    tol = BOX_RTOL * np.maximum(hi - lo, 1e-300)
    return (lo - tol).tolist(), (hi + tol).tolist(), lo.tolist(), hi.tolist()


@dataclass(frozen=True)
class BoxCheck:
    """What :func:`check_into_box` found.

    Attributes:
        solution: the solver's answer, with ``u`` exactly inside the box.
        clipped: ``u`` lay outside the box by rounding and was clipped into it.
    """

    solution: QPSolution
    clipped: bool


def check_into_box(sol: QPSolution, lo: np.ndarray, hi: np.ndarray,
                   margins: tuple[list[float], list[float], list[float], list[float]] | None = None,
                   limits: InputLimits | None = None) -> BoxCheck:
    """``sol``, clipped exactly into the box if it lay within rounding of it, if it is usable.

    Args:
        sol: a solver's answer.
        lo, hi: (m,) box.
        margins: :func:`box_margins` of the box (computed here when omitted).
        limits: the input limits beyond the box at the state, which ``u`` must meet too (None: the box only).

    Raises:
        SolverError: ``u``, the slack or the multiplier is not finite, the slack is negative,
            ``u`` lies outside the box by more than ``BOX_RTOL`` of its width, or (clipped into
            the box) it breaks an input limit by more than ``ROW_RTOL`` of its scale.
    """
    checked = _check_into_box(sol, lo, hi, margins)
    if limits is not None and not limits.admits(checked.solution.u):
        raise SolverError(f"{sol.backend} returned a command that breaks the input limits by "
                          f"{float(np.max(limits.excess(checked.solution.u))):.3g}: {checked.solution.u.tolist()}")
    return checked


def _check_into_box(sol: QPSolution, lo: np.ndarray, hi: np.ndarray,
                    margins: tuple[list[float], list[float], list[float], list[float]] | None) -> BoxCheck:
    """:func:`check_into_box` for the box alone."""
    lo_ok, hi_ok, lo_l, hi_l = margins if margins is not None else box_margins(lo, hi)
    u = sol.u
    ul = u.tolist() if isinstance(u, np.ndarray) and u.ndim == 1 else None
    if ul is None or len(ul) != len(lo_l):
        raise SolverError(f"{sol.backend} returned a command of the wrong shape: {u!r}")
    # NaN fails every comparison, inf the bounds: one pass checks finiteness and the box
    if not all(a <= v <= b for v, a, b in zip(ul, lo_ok, hi_ok, strict=True)):
        raise SolverError(f"{sol.backend} returned a command that is not finite or outside the box: {ul}")
    if not (0.0 <= sol.slack < math.inf and math.isfinite(sol.multiplier)):
        raise SolverError(f"{sol.backend} returned slack {sol.slack!r}, multiplier {sol.multiplier!r}")
    if all(a <= v <= b for v, a, b in zip(ul, lo_l, hi_l, strict=True)):
        return BoxCheck(sol, clipped=False)
    clipped = QPSolution(np.minimum(np.maximum(u, lo), hi), float(sol.slack), float(sol.multiplier), sol.backend,
                         sol.solve_time)
    return BoxCheck(clipped, clipped=True)


def check_solution(sol: QPSolution, lo: np.ndarray, hi: np.ndarray,
                   margins: tuple[list[float], list[float], list[float], list[float]] | None = None) -> QPSolution:
    """The solution of :func:`check_into_box` (raises what it raises)."""
    return check_into_box(sol, lo, hi, margins).solution


def safe_command(a: np.ndarray, b: float, u_bar: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 limits: InputLimits | None = None) -> QPSolution:
    """The box corner that minimises a'u (coordinates with a_i = 0 stay at clip(u_bar)); with input
    limits, the admissible command that minimises a'u (a vertex of box and rows:
    :func:`~sacclf_core.safety.polytope.safe_command_limited`).

    Args:
        a: (m,) finite L_gV.
        b: finite L_fV + eta V.
        u_bar: (m,) finite point to stay near where a_i = 0.
        lo, hi: (m,) box.
        limits: the input limits beyond the box at the state, or None.

    Returns:
        A solution with backend ``"safe_command"``; its slack is ``max(0, a'u + b)``, capped at
        the largest float so that it stays finite.

    Raises:
        SolverError: (with input limits) no command meets them at this state.
    """
    if limits is not None:
        return safe_command_limited(a, b, u_bar, limits)
    u = np.where(a > 0, lo, np.where(a < 0, hi, np.clip(u_bar, lo, hi)))
    with np.errstate(all="ignore"):
        c = float(b + np.sum(a * u))
    slack = 0.0 if c <= 0.0 else (c if math.isfinite(c) else sys.float_info.max)
    return QPSolution(u.astype(np.float64), slack, 0.0, "safe_command", 0.0)


class FallbackCounter:
    """Thread-safe counts of fallbacks by kind."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()

    def add(self, kind: str) -> int:
        """Count one ``kind``; returns its new count."""
        with self._lock:
            self._counts[kind] += 1
            return self._counts[kind]

    def __getitem__(self, kind: str) -> int:
        with self._lock:
            return self._counts[kind]

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def restore(self, counts: dict[str, int]) -> None:
        """Replace the counts with ``counts`` (what :meth:`as_dict` returned; a resumed run's)."""
        with self._lock:
            self._counts = Counter({str(k): int(v) for k, v in counts.items()})

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


def record_fallback(record: Any, step: int, report: Any, counts: FallbackCounter) -> bool:
    """Write a ``filter_fallback`` event for the step's filter report, rate-limited.

    Args:
        record: has ``event(kind, step, **data)`` (the run's :class:`RunRecord`).
        step: environment step.
        report: ``info["filter"]`` of the step, a :class:`~sacclf_core.safety.report.StepReport` or a
            mapping with ``fallback`` and ``fallback_reason``.
        counts: the filter's counter (its count for this kind decides whether to write).

    Returns:
        Whether an event was written (the first ``RECORD_FIRST`` of a kind, then every
        ``RECORD_EVERY``-th; each event carries the running count).
    """
    kind = report.get("fallback")
    if not kind:
        return False
    n = counts[kind]
    if n > RECORD_FIRST and n % RECORD_EVERY:
        return False
    record.event("filter_fallback", step, fallback=kind, reason=str(report.get("fallback_reason", ""))[:500], count=n)
    return True


__all__ = [
    "BOX_RTOL",
    "FALLBACKS",
    "BoxCheck",
    "FallbackCounter",
    "NonFiniteError",
    "as_vector",
    "box_margins",
    "check_into_box",
    "check_solution",
    "record_fallback",
    "safe_command",
    "sanitize_proposal",
]
