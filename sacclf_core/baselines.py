"""Baseline controllers: LQR, the CLF-QP on a zero reference, random proposals through the filter, and
a system's known optimal controller through the filter.

Every controller maps the physical state to a physical command and can be reset between
episodes (:class:`Controller`); those that run the filter also take the state the plant reached
(``observe``) and keep the filter's last result in ``last``.

Example:
    >>> from sacclf_core import make_system, design_clf
    >>> from sacclf_core.baselines import make_controller
    >>> sys = make_system("nct")
    >>> make_controller("lqr", sys, design_clf(sys))([1.0, 0.0]).shape
    (1,)
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from sacclf_core.clf import QuadraticCLF
from sacclf_core.config import FilterParams
from sacclf_core.errors import ConfigError
from sacclf_core.safety.filter import CLFQPFilter, FilterResult
from sacclf_core.systems.base import ControlAffineSystem
from sacclf_core.validation import check_choice

CONTROLLERS = ("lqr", "clf-qp", "random-filtered", "optimal")


@runtime_checkable
class Controller(Protocol):
    """A state-feedback controller in physical units."""

    name: str

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """The command u, (m,), physical units, for the physical state x, (n,)."""
        ...

    def reset(self) -> None:
        """Start a new episode."""
        ...


class LQRController:
    """u = sat(u_eq - K e(x)): the LQR gain of the CLF design about the equilibrium command,
    saturated to the actuator box (and, for a system with input limits beyond it, moved to the
    closest command that meets them: :meth:`~sacclf_core.systems.base.ControlAffineSystem.saturate`).

    Args:
        system: the plant's nominal model (error state and actuator box).
        clf: the CLF design whose gain K, (m, k), is used.
    """

    name = "lqr"

    def __init__(self, system: ControlAffineSystem, clf: QuadraticCLF) -> None:
        if clf.K.shape != (system.m, system.k):
            raise ConfigError(f"clf.K must have shape ({system.m}, {system.k}) for {system.name}, got {clf.K.shape}")
        self.system = system
        self.K = np.asarray(clf.K, dtype=np.float64)
        self._lo = np.asarray(system.action_low, dtype=np.float64)
        self._hi = np.asarray(system.action_high, dtype=np.float64)
        self._u_eq = system.equilibrium_input() if system.has_trim() else None
        self._limited = system.has_input_constraints()

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        e = self.system.error(x)
        u = -self.K @ e if self._u_eq is None else self._u_eq - self.K @ e
        return self.system.saturate(x, u) if self._limited else np.clip(u, self._lo, self._hi)

    def reset(self) -> None:
        """Stateless: nothing to reset."""


class ZeroController:
    """u = u_eq: the zero reference the CLF-QP baseline filters, the equilibrium command (0 unless
    the system declares a trim input: no deviation from it)."""

    name = "zero"

    def __init__(self, system: ControlAffineSystem) -> None:
        self._u = np.array(system.equilibrium_input(), dtype=np.float64)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self._u.copy()

    def reset(self) -> None:
        """Stateless: nothing to reset."""


class RandomController:
    """Uniformly random commands in the actuator box, reproducible from ``seed``.

    ``reset()`` restarts the random stream, so every episode sees the same proposals.
    """

    name = "random"

    def __init__(self, system: ControlAffineSystem, seed: int = 0) -> None:
        self._lo = np.asarray(system.action_low, dtype=np.float64)
        self._hi = np.asarray(system.action_high, dtype=np.float64)
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self._rng.uniform(self._lo, self._hi)

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)


class OptimalController:
    """u = sat(u*(x)): a system's known optimal controller (``system.optimal_control``), saturated to
    the actuator box. NCT has one: u* = -(cos(2 x1) + 2) x2, the minimiser of its total cost.

    Raises:
        ConfigError: the system has no ``optimal_control``.
    """

    name = "optimal"

    def __init__(self, system: ControlAffineSystem) -> None:
        law = getattr(system, "optimal_control", None)
        if not callable(law):
            others = ", ".join(repr(c) for c in CONTROLLERS if c != "optimal")
            raise ConfigError(f"controller 'optimal' needs a system with a known optimal controller "
                              f"(optimal_control(x)); {system.name} has none: use one of {others}")
        self._law = law
        self._lo = np.asarray(system.action_low, dtype=np.float64)
        self._hi = np.asarray(system.action_high, dtype=np.float64)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.clip(self._law(np.asarray(x, dtype=np.float64)), self._lo, self._hi)

    def reset(self) -> None:
        """Stateless: nothing to reset."""


class FilteredController:
    """A proposing controller whose every command passes a :class:`CLFQPFilter`.

    Args:
        proposer: the controller whose command is the filter's u_rl.
        filter: the CLF-QP filter.
        name: reported name; default ``"<proposer>-filtered"``.

    Attributes:
        last: the filter's result for the last command (``None`` before the first).
    """

    def __init__(self, proposer: Controller, filter: CLFQPFilter, *, name: str | None = None) -> None:
        self.proposer = proposer
        self.filter = filter
        self.name = name or f"{proposer.name}-filtered"
        self.last: FilterResult | None = None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        self.last = self.filter.filter(x, self.proposer(x))
        return self.last.u

    def observe(self, x_next: np.ndarray) -> None:
        """Feed the state the plant reached to the filter's eta(t) adaptation."""
        self.filter.observe(x_next)

    def reset(self) -> None:
        self.proposer.reset()
        self.filter.reset()
        self.last = None


def make_controller(
    name: str,
    system: ControlAffineSystem,
    clf: QuadraticCLF,
    params: FilterParams | None = None,
    *,
    dt: float | None = None,
    seed: int = 0,
) -> Controller:
    """Build a baseline by name.

    Args:
        name: ``"lqr"``, ``"clf-qp"`` (the filter on a zero reference: the equilibrium command
            u_eq, zero for the built-in systems), ``"random-filtered"``
            (uniform random proposals through the filter) or ``"optimal"`` (the system's known optimal
            controller through the filter; NCT only among the built-in systems).
        system: the nominal model.
        clf: the CLF (its K for LQR, its P for the filter).
        params: filter parameters (filtered controllers only); default :class:`FilterParams`.
        dt: control period the filter's adaptation assumes; default the system's.
        seed: seed of the random proposals.

    Raises:
        ConfigError: unknown name, or ``"optimal"`` for a system without a known optimal controller.
    """
    check_choice("controller", name, CONTROLLERS)
    if name == "lqr":
        return LQRController(system, clf)
    proposers = {"clf-qp": ZeroController, "optimal": OptimalController,
                 "random-filtered": lambda s: RandomController(s, seed)}
    proposer = proposers[name](system)  # before the filter: an unknown optimum is refused at once
    return FilteredController(proposer, CLFQPFilter(system, clf, params, dt=dt), name=name)


__all__ = [
    "CONTROLLERS",
    "Controller",
    "FilteredController",
    "LQRController",
    "OptimalController",
    "RandomController",
    "ZeroController",
    "make_controller",
]
