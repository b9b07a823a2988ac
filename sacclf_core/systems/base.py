"""Control-affine systems: the one source of truth for the physics.

A system describes the nominal model the controller knows, :math:`\\dot x = f(x) + g(x) u`, and
the true plant the environment integrates,

.. math::  \\dot x = f(x) + g(x) u + d(x, u),

where the bias :math:`d` is unknown to the filter (zero unless a bias preset is switched on).
The controller works on an error state :math:`e(x)` of dimension ``k`` (``k = n`` for NCT; the
vector part of the quaternion and the rates for the satellite), with Jacobian
:math:`\\partial e / \\partial x` used for the Lie derivatives of the CLF. The equilibrium command
:math:`u_{eq}` holds x_d (zero for the built-in systems); the commands lie in the actuator box and
in the input limits :math:`A(x) u \\le b(x)` a system may declare (:mod:`sacclf_core.systems.inputs`).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from sacclf_core.errors import ClfDesignError, ConfigError
from sacclf_core.systems.inputs import InputLimits


@dataclass(frozen=True)
class Linearization:
    """The linear error dynamics :math:`\\dot e = A e + B u` at the desired state.

    Attributes:
        A: (k, k) state matrix in error coordinates.
        B: (k, m) input matrix in error coordinates.
    """

    A: np.ndarray
    B: np.ndarray


def check_stabilisable(A: np.ndarray, B: np.ndarray) -> None:
    """Refuse a linearisation ``(A, B)`` that no feedback can stabilise (no CLF can be designed for it).

    The PBH test: every eigenvalue of ``A`` with a real part >= 0 must be controllable. Used by
    the CLF design (:func:`sacclf_core.clf.design_clf`) and by the check of a user's system
    (:func:`sacclf_core.systems.check_system`).

    Raises:
        ClfDesignError: a mode with a real part >= 0 that no input reaches.
    """
    k = A.shape[0]
    for lam in np.linalg.eigvals(A):
        if lam.real >= -1e-9:
            M = np.hstack([lam * np.eye(k) - A, B])
            if np.linalg.matrix_rank(M, tol=1e-9) < k:
                raise ClfDesignError(
                    f"(A, B) is not stabilisable: the mode at eigenvalue {lam:.4g} is not controllable"
                )


@dataclass(frozen=True)
class CompiledModel:
    """A system's nominal model as the filter's compiled kernel knows it (:meth:`ControlAffineSystem.compiled_model`).

    The kernel (:mod:`sacclf_core.safety.kernel`) compiles the nominal vector field, the error
    and its Jacobian, the state normalisation and the input matrix of each model it names; a
    system points to one of them and gives its parameters.

    Attributes:
        kind: the model's name in ``sacclf_core.safety.kernel.MODELS`` (``"nct"``, ``"satellite"``).
        params: the model's parameters as floats (the satellite's inertia J; none for NCT).
    """

    kind: str
    params: tuple[float, ...] = ()


#: the methods a compiled model stands in for: a subclass that overrides one of them is not the model (nor
#: one that declares a trim input or input limits, which the compiled kernel does not take)
COMPILED_METHODS = ("f", "g", "nominal_floats", "nominal_dynamics", "error", "error_jacobian", "normalize_floats",
                    "nominal_step_floats", "step", "mismatch_features", "u_eq", "input_constraints")


class ControlAffineSystem(ABC):
    """A control-affine system with a known nominal model and an optional true-model bias.

    Subclasses set the class attributes and implement :meth:`f`, :meth:`g`, :meth:`error`,
    :meth:`error_jacobian`, :meth:`bias` and :meth:`sample_initial_state`.

    Attributes:
        name: registry name (``"nct"``, ``"satellite"``).
        n, m, k: state, input and error dimensions.
        action_low, action_high: (m,) actuator limits in physical units.
        x_desired: (n,) the state to stabilise.
        bias_presets: names accepted by ``bias=``; ``"none"`` is always one.
        lqr_Q, lqr_R: the paper's LQR weights for this system.
        cost_R: (m, m) control weight of the running cost r = r_e(x) + (u - u_eq)' R (u - u_eq).
        kick_states: indices of the state entries a kick (:meth:`kick_state`) jumps; ``None``
            jumps every entry.
        kick_max: largest kick norm the dashboard and the runner accept, in ``kick_unit``.
        mismatch_features: None, or a method ``mismatch_features(x) -> (r,)`` of state features
            that the learned mismatch model (:mod:`sacclf_core.safety.mismatch`) fits beside its
            own (a constant, the error, the command's nominal effect): what the plant's mismatch
            is known to depend on.
        u_eq: the equilibrium (trim) command that holds x_d, f(x_d) + g(x_d) u_eq = 0: None (the
            default: 0), m numbers, or a method ``u_eq(x_d) -> (m,)``; read through
            :meth:`equilibrium_input`.
        cost_about_trim: the running cost's control term is (u - u_eq)' R (u - u_eq) (True, the
            default) or u' R u (False).
    """

    mismatch_features: Callable[[np.ndarray], np.ndarray] | None = None
    u_eq: Any = None
    cost_about_trim: bool = True
    name: str
    n: int
    m: int
    k: int
    bias_presets: tuple[str, ...]
    default_dt: float
    default_horizon: int
    kick_states: tuple[int, ...] | None = None
    kick_max: float = 1.0
    kick_unit: str = "state units"

    def __init__(self, *, bias: str = "none") -> None:
        if bias not in self.bias_presets:
            raise ConfigError(
                f"bias must be one of {', '.join(map(repr, self.bias_presets))} for {self.name}, got {bias!r}"
            )
        self.bias_name = bias

    # ----------------------------------------------------------------- nominal model
    @abstractmethod
    def f(self, x: np.ndarray) -> np.ndarray:
        """Drift of the nominal model, (n,)."""

    @abstractmethod
    def g(self, x: np.ndarray) -> np.ndarray:
        """Input matrix of the nominal model, (n, m)."""

    @abstractmethod
    def bias(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """True-model bias d(x, u), (n,): what the plant does beyond the nominal model."""

    def nominal_dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:math:`f(x) + g(x) u`, (n,)."""
        return self.f(x) + self.g(x) @ u

    def nominal_floats(self, x: list[float], u: list[float]) -> list[float]:
        """:math:`f(x) + g(x) u` on lists of floats, what the nominal :meth:`step` integrates.

        The sampled CLF condition predicts the nominal step several times per control step, on
        vectors of 2-7 entries where numpy's per-call overhead outweighs the arithmetic; the
        systems therefore write their nominal vector field once, here, on floats, and
        :meth:`f` and :meth:`nominal_dynamics` wrap it. This default goes through the arrays.
        """
        return self.nominal_dynamics(np.array(x), np.array(u)).tolist()

    def true_dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:math:`f(x) + g(x) u + d(x, u)`, (n,): what the environment integrates."""
        xdot = self.nominal_dynamics(x, u)
        if self.bias_name != "none":
            xdot = xdot + self.bias(x, u)
        return xdot

    # ----------------------------------------------------------------- trim input and input limits
    def equilibrium_input(self) -> np.ndarray:
        """u_eq, (m,) float64, read-only: the command that holds x_d (zero unless :attr:`u_eq` is set).

        Raises:
            ConfigError: :attr:`u_eq` (or what the method ``u_eq(x_d)`` returns) is not m finite numbers.
        """
        cached = self.__dict__.get("_u_eq")
        if cached is not None:
            return cached
        value = self.u_eq
        if value is None:
            u = np.zeros(self.m)
        else:
            if callable(value):
                try:
                    value = value(self.x_desired)
                except Exception as e:
                    raise ConfigError(f"system {self.name!r}: u_eq(x_d) raised {type(e).__name__}: {e}") from e
            try:
                u = np.array(value, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                raise ConfigError(f"system {self.name!r}: u_eq must be {self.m} real numbers, got {value!r}") from None
            if u.shape != (self.m,) or not np.all(np.isfinite(u)):
                raise ConfigError(f"system {self.name!r}: u_eq must be finite and have one entry per input "
                                  f"(m = {self.m}), got {u.tolist()}")
        u.flags.writeable = False
        self.__dict__["_u_eq"] = u
        return u

    def has_trim(self) -> bool:
        """Whether the equilibrium command is not zero."""
        return bool(np.any(self.equilibrium_input()))

    def control_reference(self) -> np.ndarray | None:
        """What the running cost's control term is measured from: u_eq (:attr:`cost_about_trim`
        and a nonzero u_eq), else None (the cost is u' R u)."""
        return self.equilibrium_input() if self.cost_about_trim and self.has_trim() else None

    def input_constraints(self, x: np.ndarray) -> tuple[Any, Any] | None:
        """Linear input limits beyond the box at state x, ``(A, b)`` with A (r, m) and b (r,):
        the admissible commands are those of the box with A u <= b. None (the default): the box only.

        A system that overrides this is filtered by the polytope solver of
        :mod:`sacclf_core.safety.polytope` instead of the exact box solvers (docs/safety-filter.md).
        """
        return None

    def has_input_constraints(self) -> bool:
        """Whether this system declares input limits beyond the box (overrides :meth:`input_constraints`)."""
        return type(self).input_constraints is not ControlAffineSystem.input_constraints

    def input_limits(self, x: np.ndarray) -> InputLimits | None:
        """The admissible commands at x as :class:`~sacclf_core.systems.inputs.InputLimits`, or None
        for a system with the box only.

        Raises:
            ConfigError: ``input_constraints(x)`` is not an (r, m) matrix and r finite bounds.
        """
        got = self.input_constraints(x) if self.has_input_constraints() else None
        if got is None:
            return None
        try:
            A, b = got
            A = np.array(A, dtype=np.float64, ndmin=2)
            b = np.array(b, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ConfigError(f"system {self.name!r}: input_constraints(x) must return (A, b) of real numbers, "
                              f"got {got!r}") from None
        if A.ndim != 2 or A.shape[1] != self.m or b.shape != (A.shape[0],):
            raise ConfigError(f"system {self.name!r}: input_constraints(x) must return A of shape (r, {self.m}) and "
                              f"b of shape (r,), got shapes {A.shape} and {b.shape}")
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
            raise ConfigError(f"system {self.name!r}: input_constraints(x) is not finite at x = "
                              f"{np.round(np.asarray(x, dtype=np.float64), 6).tolist()}")
        lo = np.asarray(self.action_low, dtype=np.float64)
        hi = np.asarray(self.action_high, dtype=np.float64)
        return InputLimits(lo, hi, A, b)

    def saturate(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The admissible command an actuator applies for ``u`` at x: clipped to the box, and for a
        system with input limits the closest command of box and rows (:meth:`InputLimits.project`)."""
        lo = np.asarray(self.action_low, dtype=np.float64)
        hi = np.asarray(self.action_high, dtype=np.float64)
        u = np.clip(np.asarray(u, dtype=np.float64), lo, hi)
        limits = self.input_limits(x) if self.has_input_constraints() else None
        return u if limits is None else limits.project(u)

    def compiled_model(self) -> CompiledModel | None:
        """The compiled form of this system's nominal model, or None (the default) for none.

        With a model, the safety filter runs its whole step in a compiled kernel
        (:mod:`sacclf_core.safety.kernel`); without one it runs the Python path, which stays the
        reference. NCT and the satellite return theirs; a subclass of either that overrides one
        of :data:`COMPILED_METHODS` gets None, since the compiled model would no longer be its
        model (see :meth:`_is_model_of`).
        """
        return None

    def _is_model_of(self, cls: type) -> bool:
        """Whether this object's :data:`COMPILED_METHODS` are those of ``cls`` (no override in a subclass)."""
        own = type(self)
        return all(getattr(own, name) is getattr(cls, name) for name in COMPILED_METHODS)

    # ----------------------------------------------------------------- error state
    @abstractmethod
    def error(self, x: np.ndarray) -> np.ndarray:
        """Error state e(x), (k,); zero at the desired state."""

    @abstractmethod
    def error_jacobian(self, x: np.ndarray) -> np.ndarray:
        """:math:`\\partial e / \\partial x`, (k, n)."""

    def normalize_state(self, x: np.ndarray) -> np.ndarray:
        """Project a state back onto the state manifold (identity unless overridden)."""
        return x

    def normalize_floats(self, x: list[float]) -> list[float]:
        """:meth:`normalize_state` on a list of floats (identity unless overridden)."""
        return x

    def canonical_state(self, x: np.ndarray) -> np.ndarray:
        """The one representative of x's physical state that a policy observes (identity unless
        overridden: a state space with two coordinates for one state picks one of them)."""
        return x

    def kick_indices(self) -> tuple[int, ...]:
        """The state entries a kick jumps (:attr:`kick_states`, or all ``n``)."""
        return tuple(range(self.n)) if self.kick_states is None else tuple(self.kick_states)

    def kick_state(self, x: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """x with ``delta`` added to the :meth:`kick_indices` entries, back on the state manifold."""
        x = np.array(x, dtype=np.float64)
        x[list(self.kick_indices())] += np.asarray(delta, dtype=np.float64)
        return self.normalize_state(x)

    def linearize(self, *, h: float = 1e-6) -> Linearization:
        """Linearise the nominal error dynamics at the desired state and the trim input by central differences.

        The error dynamics are :math:`\\dot e = (\\partial e/\\partial x)(f + g u)`; ``A`` is
        their derivative with respect to ``e`` at :math:`u = u_{eq}` (taken through
        :meth:`state_from_error`) and :math:`B = (\\partial e/\\partial x)\\, g(x_d)`.
        """
        xd = self.x_desired
        k = self.k
        u_eq = self.equilibrium_input()
        drift = (lambda x: self.f(x) + self.g(x) @ u_eq) if self.has_trim() else self.f
        A = np.zeros((k, k))
        for j in range(k):
            de = np.zeros(k)
            de[j] = h
            xp, xm = self.state_from_error(de), self.state_from_error(-de)
            edot_p = self.error_jacobian(xp) @ drift(xp)
            edot_m = self.error_jacobian(xm) @ drift(xm)
            A[:, j] = (edot_p - edot_m) / (2 * h)
        B = self.error_jacobian(xd) @ self.g(xd)
        return Linearization(A=A, B=B)

    @abstractmethod
    def state_from_error(self, e: np.ndarray) -> np.ndarray:
        """A state whose error is ``e`` (the inverse of :meth:`error` near the desired state)."""

    # ----------------------------------------------------------------- task
    @property
    @abstractmethod
    def x_desired(self) -> np.ndarray:
        """The desired state, (n,)."""

    @abstractmethod
    def state_cost(self, x: np.ndarray) -> float:
        """The paper's cost integrand r_e(x) (without the control term)."""

    @abstractmethod
    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """A random initial state for an episode, (n,)."""

    @abstractmethod
    def is_diverged(self, x: np.ndarray) -> bool:
        """Whether the state has left the region the environment simulates."""

    def step(self, x: np.ndarray, u: np.ndarray, dt: float, *, substeps: int = 1, nominal: bool = False) -> np.ndarray:
        """Integrate one zero-order-hold period with RK4 and project onto the state manifold."""
        if nominal:
            return np.array(self.nominal_step_floats(np.asarray(x, dtype=np.float64).tolist(),
                                                     np.asarray(u, dtype=np.float64).tolist(), dt, substeps))
        return self.normalize_state(rk4(self.true_dynamics, x, u, dt, substeps))

    def nominal_step_floats(self, x: list[float], u: list[float], dt: float, substeps: int = 1) -> list[float]:
        """The nominal :meth:`step` on lists of floats."""
        return self.normalize_floats(rk4_floats(self.nominal_floats, x, u, dt, substeps))


def rk4(
    fun: Callable[[np.ndarray, np.ndarray], np.ndarray],
    x: np.ndarray,
    u: np.ndarray,
    dt: float,
    substeps: int = 1,
) -> np.ndarray:
    """Classical fourth-order Runge-Kutta over ``dt`` with ``u`` held, in ``substeps`` steps."""
    h = dt / substeps
    for _ in range(substeps):
        k1 = fun(x, u)
        k2 = fun(x + 0.5 * h * k1, u)
        k3 = fun(x + 0.5 * h * k2, u)
        k4 = fun(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def rk4_floats(
    fun: Callable[[list[float], list[float]], list[float]],
    x: list[float],
    u: list[float],
    dt: float,
    substeps: int = 1,
) -> list[float]:
    """:func:`rk4` on lists of floats (the same stages, in the same order)."""
    h = dt / substeps
    h2, h6 = 0.5 * h, h / 6.0
    for _ in range(substeps):
        k1 = fun(x, u)
        k2 = fun([a + h2 * b for a, b in zip(x, k1, strict=True)], u)
        k3 = fun([a + h2 * b for a, b in zip(x, k2, strict=True)], u)
        k4 = fun([a + h * b for a, b in zip(x, k3, strict=True)], u)
        x = [a + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)]
    return x


def finite(x: np.ndarray) -> bool:
    """True when every entry is finite (fast path for small vectors)."""
    return math.isfinite(float(np.sum(x)))
