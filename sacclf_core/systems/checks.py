"""The check of a system before anything runs on it (:func:`check_system`), and what it reports.

A system the CLF, the filter and training cannot use is refused with a message that names the
system, the function and the fault; one they can use gets a :class:`SystemCheck` whose notes say
what the lab does with what it declares (its trim input, its input limits and the solver that
handles them). ``sacclf_core.systems.check_system`` is :func:`check_system`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sacclf_core.errors import ClfDesignError, ConfigError
from sacclf_core.systems.base import ControlAffineSystem, check_stabilisable

#: largest |f(x_d) + g(x_d) u_eq| (entrywise) accepted as an equilibrium, relative to 1 + |f| at the start states.
EQUILIBRIUM_TOL = 1e-6

#: what check_system says of a system with input limits beyond the box (the solver, and its measured cost)
POLYTOPE_NOTE = (
    "input limits beyond the box ({rows} rows A(x) u <= b(x)): the filter solves its QPs with the polytope solver "
    "(sacclf_core.safety.polytope: the exact solvers' root search on the CLF multiplier, each inner QP over the "
    "box and the rows solved exactly by enumerating its active sets), in Python, not with the exact box solvers or "
    "the compiled kernel; every command it returns meets the box and the rows (to 1e-9 of their scale). Measured "
    "on examples/pvtol.py: {cost} (docs/safety-filter.md#input-limits-beyond-the-box)")
#: the measured cost per filter step that :data:`POLYTOPE_NOTE` quotes
POLYTOPE_COST = ("1.8 ms per sampled filter step with random proposals, 2x the box-only Python path's 0.9 ms; "
                 "0.5 ms with LQR's, 1.35x")


@dataclass(frozen=True)
class SystemCheck:
    """What :func:`check_system` found in a system it accepts.

    Attributes:
        system: the label of the system checked.
        u_eq: (m,) its equilibrium command.
        rows: the number of input limits beyond the box at x_d (0: the box only).
        notes: one sentence per thing the lab does differently for this system (empty for a plain one).
    """

    system: str
    u_eq: tuple[float, ...]
    rows: int
    notes: tuple[str, ...]

    def __str__(self) -> str:
        return "\n".join((f"{self.system}: accepted", *(f"  - {n}" for n in self.notes)))


def _qualified(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def check_system(system: ControlAffineSystem, *, label: str | None = None) -> SystemCheck:
    """Refuse a system the CLF, the filter and training cannot use, before anything runs on it.

    Checks, in order: the shapes of ``f``, ``g``, ``error`` and ``error_jacobian`` at x_d and at
    a sampled initial state; finite values there; ``x_d`` an equilibrium under the system's
    equilibrium command (``f(x_d) + g(x_d) u_eq = 0``, u_eq = 0 unless the system declares
    ``u_eq``) with ``e(x_d) = 0``; u_eq inside the box and the input limits; the input limits'
    shapes and a command that meets them at the start state; the initial state's shape; a
    stabilisable linearisation ``(A, B)`` at (x_d, u_eq).

    Returns:
        The notes on what the system declares (:class:`SystemCheck`).

    Raises:
        ConfigError: the message names the system, the function and the fault.
    """
    who = f"system {label or system.name!r} ({_qualified(type(system))})"
    n, m, k = system.n, system.m, system.k

    def call(fun: str, *args: Any) -> np.ndarray:
        try:
            out = getattr(system, fun)(*args)
        except Exception as e:
            raise ConfigError(f"{who}: {fun}() raised {type(e).__name__}: {e}") from e
        try:
            return np.asarray(out, dtype=np.float64)
        except (TypeError, ValueError):
            raise ConfigError(f"{who}: {fun}() must return real numbers, got {out!r}") from None

    def expect(fun: str, arr: np.ndarray, shape: tuple[int, ...], where: str) -> None:
        if arr.shape != shape:
            raise ConfigError(f"{who}: {fun}(x) must have shape {shape} (n = {n} states, m = {m} inputs), got "
                              f"shape {arr.shape} at {where}")
        if not np.all(np.isfinite(arr)):
            raise ConfigError(f"{who}: {fun}(x) is not finite at {where}: {np.round(arr, 6).tolist()}")

    xd = np.asarray(system.x_desired, dtype=np.float64)
    if xd.shape != (n,) or not np.all(np.isfinite(xd)):
        raise ConfigError(f"{who}: x_desired must be {n} finite numbers, got {xd.tolist()}")
    x0 = call("sample_initial_state", np.random.default_rng(0))
    if x0.shape != (n,) or not np.all(np.isfinite(x0)):
        raise ConfigError(f"{who}: sample_initial_state(rng) must return {n} finite numbers, got shape "
                          f"{x0.shape}: {np.round(x0, 6).tolist()}")
    for where, x in ((f"x_d = {np.round(xd, 6).tolist()}", xd), (f"a sampled initial state {np.round(x0, 4).tolist()}",
                                                                  x0)):
        expect("f", call("f", x), (n,), where)
        expect("g", call("g", x), (n, m), where)
        expect("error", call("error", x), (k,), where)
        expect("error_jacobian", call("error_jacobian", x), (k, n), where)
    try:
        u_eq = system.equilibrium_input()
    except ConfigError as e:
        raise ConfigError(f"{who}: {e}") from None
    _check_equilibrium(system, who, xd, x0, u_eq, call)
    e_d = call("error", xd)
    if float(np.max(np.abs(e_d))) > 1e-9:
        raise ConfigError(f"{who}: error(x_d) must be 0, got {np.round(e_d, 9).tolist()}")
    rows = _check_limits(system, who, xd, x0, u_eq)
    _check_linearisation(system, who)
    notes = []
    if system.has_trim():
        about = "u - u_eq" if system.cost_about_trim else "u (cost_about_trim = False)"
        notes.append(f"trim input u_eq = {np.round(u_eq, 6).tolist()}: the CLF is designed at (x_d, u_eq), the "
                     f"baselines propose u_eq (LQR: u = u_eq - K e), the filter starts each episode from u_eq, and "
                     f"the running cost's control term is on {about}")
    if rows:
        notes.append(POLYTOPE_NOTE.format(rows=rows, cost=POLYTOPE_COST))
    return SystemCheck(system=label or system.name, u_eq=tuple(u_eq.tolist()), rows=rows, notes=tuple(notes))


def _check_equilibrium(system: ControlAffineSystem, who: str, xd: np.ndarray, x0: np.ndarray, u_eq: np.ndarray,
                       call: Any) -> None:
    """Refuse x_d that is not an equilibrium under u_eq, naming the u_eq that would make it one."""
    f_d, g_d = call("f", xd), call("g", xd)
    residual = f_d + g_d @ u_eq
    scale = 1.0 + float(np.max(np.abs(call("f", x0))))
    if float(np.max(np.abs(residual))) <= EQUILIBRIUM_TOL * scale:
        return
    trim = np.linalg.lstsq(g_d, -f_d, rcond=None)[0]
    holds = float(np.max(np.abs(f_d + g_d @ trim))) <= EQUILIBRIUM_TOL * scale
    if system.has_trim():
        what = (f"x_d = {np.round(xd, 6).tolist()} is not an equilibrium under u_eq = {np.round(u_eq, 6).tolist()}: "
                f"f(x_d) + g(x_d) u_eq = {np.round(residual, 6).tolist()}, must be 0")
    else:
        what = (f"x_d = {np.round(xd, 6).tolist()} is not an equilibrium of f: f(x_d) = {np.round(f_d, 6).tolist()}, "
                f"must be 0 unless the system declares its equilibrium command u_eq")
    hint = (f"; declare u_eq = {np.round(trim, 9).tolist()} (the command that holds x_d: g(x_d) u_eq = -f(x_d))"
            if holds else "; no command holds x_d (g(x_d) u = -f(x_d) has no solution): choose another x_d")
    raise ConfigError(f"{who}: {what}{hint}")


def _check_limits(system: ControlAffineSystem, who: str, xd: np.ndarray, x0: np.ndarray, u_eq: np.ndarray) -> int:
    """u_eq in the box and the input limits at x_d, and a command that meets the limits at x0; the rows at x_d."""
    lo = np.asarray(system.action_low, dtype=np.float64)
    hi = np.asarray(system.action_high, dtype=np.float64)
    if not np.all((lo <= u_eq) & (u_eq <= hi)):
        raise ConfigError(f"{who}: the actuator box [{lo.tolist()}, {hi.tolist()}] must contain the equilibrium "
                          f"command u_eq = {np.round(u_eq, 6).tolist()} (the command at x_d)")
    if not system.has_input_constraints():
        return 0
    try:
        at_d, at_0 = system.input_limits(xd), system.input_limits(x0)
    except ConfigError as e:
        raise ConfigError(f"{who}: {e}") from None
    except Exception as e:
        raise ConfigError(f"{who}: input_constraints(x) raised {type(e).__name__}: {e}") from e
    if at_d is None or at_0 is None:
        return 0
    if not at_d.admits(u_eq):
        raise ConfigError(f"{who}: the equilibrium command u_eq = {np.round(u_eq, 6).tolist()} breaks the input "
                          f"limits A(x_d) u <= b(x_d) by {np.round(at_d.excess(u_eq), 6).tolist()}")
    try:
        at_0.project(0.5 * (lo + hi))
    except Exception as e:
        raise ConfigError(f"{who}: no command meets the box and the input limits at the sampled initial state "
                          f"{np.round(x0, 4).tolist()}: {e}") from None
    return at_d.rows


def _check_linearisation(system: ControlAffineSystem, who: str) -> None:
    """A finite, stabilisable linearisation at (x_d, u_eq)."""
    try:
        lin = system.linearize()
    except Exception as e:
        raise ConfigError(f"{who}: linearize() at x_d failed: {type(e).__name__}: {e}") from e
    if not (np.all(np.isfinite(lin.A)) and np.all(np.isfinite(lin.B))):
        raise ConfigError(f"{who}: linearize() at x_d is not finite: A = {lin.A.tolist()}, B = {lin.B.tolist()}")
    try:
        check_stabilisable(lin.A, lin.B)
    except ClfDesignError as e:
        raise ConfigError(f"{who}: linearize() at x_d is not stabilisable, no CLF can be designed: {e} "
                          f"(A = {np.round(lin.A, 4).tolist()}, B = {np.round(lin.B, 4).tolist()})") from None


__all__ = ["EQUILIBRIUM_TOL", "SystemCheck", "check_system"]
