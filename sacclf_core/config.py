"""Frozen, validated configuration for each stage of a run.

Every dataclass here checks its fields in ``__post_init__`` and raises
:class:`~sacclf_core.errors.ConfigError` naming the field, the allowed range and the value found.
``to_dict`` / ``from_dict`` round-trip through JSON-compatible dictionaries; ``from_dict`` refuses
unknown keys so that a typo in a config file is an error, not a silently ignored setting.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, TypeVar

from sacclf_core.errors import ConfigError
from sacclf_core.validation import check_choice, check_int, check_real

T = TypeVar("T")

BACKENDS = ("exact", "proxsuite")
ENV_NAMES = ("nct", "satellite")
CLF_METHODS = ("lqr", "unit")


class _Config:
    """Mixin: dictionary round-trip and ``replace`` with validation."""

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            out[f.name] = v.to_dict() if isinstance(v, _Config) else (list(v) if isinstance(v, tuple) else v)
        return out

    @classmethod
    def from_dict(cls: type[T], data: dict[str, Any], *, prefix: str = "") -> T:
        if not isinstance(data, dict):
            raise ConfigError(f"{prefix or cls.__name__} must be a mapping, got {type(data).__name__}")
        names = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ConfigError(
                f"unknown key(s) {', '.join(prefix + k for k in unknown)}; "
                f"allowed: {', '.join(prefix + k for k in names)}"
            )
        kwargs: dict[str, Any] = {}
        for k, v in data.items():
            sub = _nested_type(cls, k)
            if sub is not None:
                kwargs[k] = sub.from_dict(v, prefix=f"{prefix}{k}.")
            elif isinstance(v, list):
                kwargs[k] = tuple(v)
            else:
                kwargs[k] = v
        return cls(**kwargs)

    def replace(self: T, **changes: Any) -> T:
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]


def _nested_type(cls: type, name: str) -> type[_Config] | None:
    default = next(f for f in dataclasses.fields(cls) if f.name == name)
    if default.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        probe = default.default_factory()  # type: ignore[misc]
        if isinstance(probe, _Config):
            return type(probe)
    return None


@dataclass(frozen=True)
class FilterParams(_Config):
    """Parameters of the CLF-QP safety filter; all may be changed while a run is going.

    Attributes:
        eta0: baseline CLF decay rate eta_0 in 1/s; the constraint is Vdot <= -eta(t) V. (0, 100].
        omega_eta: adaptation speed omega_eta of k_eta in 1/s; 0 keeps eta = eta0. [0, 100].
        k_eps: penalty K_eps on the CLF slack. (0, inf).
        beta: vibration-dampening weight on ||u - u_prev||^2. [0, 1000].
        eps: epsilon in the adaptation law's denominator eta0 V + eps. (0, inf).
        k_eta_min: lower clamp of k_eta, so eta >= eta0 (1 + k_eta_min) > 0. (-1, 0].
        k_eta_max: upper clamp of k_eta, so eta <= eta0 (1 + k_eta_max). [0, 1000].
        backend: QP solver, ``"exact"`` (closed form) or ``"proxsuite"`` (through qpsolvers).
    """

    eta0: float = 0.1
    omega_eta: float = 0.0
    k_eps: float = 1e8
    beta: float = 0.0
    eps: float = 1e-3
    k_eta_min: float = -0.9
    k_eta_max: float = 10.0
    backend: str = "exact"

    def __post_init__(self) -> None:
        _set(self, "eta0", check_real("eta0", self.eta0, low=0.0, high=100.0, low_open=True))
        _set(self, "omega_eta", check_real("omega_eta", self.omega_eta, low=0.0, high=100.0))
        _set(self, "k_eps", check_real("k_eps", self.k_eps, low=0.0, low_open=True))
        _set(self, "beta", check_real("beta", self.beta, low=0.0, high=1000.0))
        _set(self, "eps", check_real("eps", self.eps, low=0.0, low_open=True))
        _set(self, "k_eta_min", check_real("k_eta_min", self.k_eta_min, low=-1.0, high=0.0, low_open=True))
        _set(self, "k_eta_max", check_real("k_eta_max", self.k_eta_max, low=0.0, high=1000.0))
        check_choice("backend", self.backend, BACKENDS)


@dataclass(frozen=True)
class EnvConfig(_Config):
    """Which environment to build and how.

    Attributes:
        name: ``"nct"`` or ``"satellite"``.
        bias: model-bias preset of the true plant (``"none"`` or a preset of the system).
        dt: control period in s (zero-order hold, RK4 integration). (0, 1].
        horizon: steps before truncation. [1, 1_000_000].
        substeps: RK4 substeps per control period. [1, 100].
    """

    name: str = "nct"
    bias: str = "none"
    dt: float = 0.05
    horizon: int = 200
    substeps: int = 1

    def __post_init__(self) -> None:
        check_choice("env.name", self.name, ENV_NAMES)
        if not isinstance(self.bias, str):
            raise ConfigError(f"env.bias must be a preset name, got {self.bias!r}")
        _set(self, "dt", check_real("env.dt", self.dt, low=0.0, high=1.0, low_open=True))
        _set(self, "horizon", check_int("env.horizon", self.horizon, low=1, high=1_000_000))
        _set(self, "substeps", check_int("env.substeps", self.substeps, low=1, high=100))


@dataclass(frozen=True)
class ClfConfig(_Config):
    """How the CLF is designed.

    Attributes:
        method: ``"lqr"`` (P from the Riccati equation) or ``"unit"`` (P = I).
        q_scale: Q = q_scale * I for the LQR design; ``None`` takes the system's paper preset.
        r_scale: R = r_scale * I for the LQR design; ``None`` takes the system's paper preset.
    """

    method: str = "lqr"
    q_scale: float | None = None
    r_scale: float | None = None

    def __post_init__(self) -> None:
        check_choice("clf.method", self.method, CLF_METHODS)
        if self.q_scale is not None:
            _set(self, "q_scale", check_real("clf.q_scale", self.q_scale, low=0.0, low_open=True))
        if self.r_scale is not None:
            _set(self, "r_scale", check_real("clf.r_scale", self.r_scale, low=0.0, low_open=True))


def _set(obj: object, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


__all__ = ["BACKENDS", "CLF_METHODS", "ENV_NAMES", "ClfConfig", "EnvConfig", "FilterParams", "field"]
