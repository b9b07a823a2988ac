"""Bring your own system: a short base class, and the registry of systems from outside the package,
each checked (:func:`~sacclf_core.systems.checks.check_system`) before anything is trained on it.

A user's plant is a subclass of :class:`System` that gives ``f(x)``, ``g(x)``, the actuator box, the
desired state and an initial-state distribution; everything else has a default. It is named by its
import path (``--env mypkg.plants:Pendulum``, ``env.name``) or registered with
:func:`register_system`, and checked by :func:`check_system`. The defaults and an example:
docs/design-notes.md#sacclf_core.systems.user; a whole walk-through: docs/tutorial-own-plant.md.
"""

from __future__ import annotations

import functools
import importlib
import os
import re
import sys
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import numpy as np

from sacclf_core.errors import ConfigError
from sacclf_core.systems.base import ControlAffineSystem
from sacclf_core.systems.checks import SystemCheck, check_system


class System(ControlAffineSystem):
    """A control-affine system :math:`\\dot x = f(x) + g(x) u` on a flat state space.

    Subclasses set :attr:`desired_state`, :attr:`action_low` and :attr:`action_high` and write
    :meth:`f`, :meth:`g` and :meth:`sample_initial_state`; ``n`` and ``m`` follow from the first
    two attributes. ``f`` and ``g`` may return any array-like (a list is fine); they are read as
    float64 arrays of shapes (n,) and (n, m).

    Optional class attributes (defaults in brackets): ``name`` [the class name, lower case],
    ``state_labels`` [``x1 .. xn``], ``action_labels`` [``u1 .. um``], ``lqr_Q``, ``lqr_R``,
    ``cost_Q``, ``cost_R`` [identity matrices], ``divergence_bound`` [20.0, on ``|x - x_d|``],
    ``default_dt`` [0.05 s], ``default_horizon`` [200 steps], ``kick_max`` [1.0, state units],
    ``bias_presets`` [``("none",)``; a system with presets overrides :meth:`bias`], ``u_eq``
    [zero: the equilibrium command, m numbers or a method ``u_eq(self, x_d)``], ``cost_about_trim``
    [True: the control cost is on u - u_eq]. Input limits beyond the box: a method
    ``input_constraints(self, x)`` returning ``(A, b)``, the commands with A u <= b
    (:mod:`sacclf_core.systems.inputs`).
    """

    desired_state: ClassVar[Sequence[float]]
    action_low: Any
    action_high: Any
    state_labels: ClassVar[Sequence[str] | None] = None
    action_labels: ClassVar[Sequence[str] | None] = None
    lqr_Q: Any = None
    lqr_R: Any = None
    cost_Q: Any = None
    cost_R: Any = None
    divergence_bound: ClassVar[float] = 20.0
    bias_presets: tuple[str, ...] = ("none",)
    default_dt = 0.05
    default_horizon = 200

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "name" not in cls.__dict__:
            cls.name = cls.__name__.lower()
        for attr in ("f", "g"):
            fun = cls.__dict__.get(attr)
            if fun is not None and not getattr(fun, "_sacclf_wrapped", False):
                setattr(cls, attr, _as_array(fun, attr))
        if hasattr(cls, "desired_state"):
            cls.n = cls.k = len(cls.desired_state)
        if hasattr(cls, "action_low"):
            cls.m = len(np.atleast_1d(cls.action_low))

    def __init__(self, *, bias: str = "none") -> None:
        cls_name = type(self).__name__
        for attr in ("desired_state", "action_low", "action_high"):
            if not hasattr(type(self), attr):
                raise ConfigError(f"system {cls_name}: the class attribute {attr} is missing; "
                                  f"a System sets desired_state, action_low and action_high")
        super().__init__(bias=bias)
        n, m = self.n, self.m
        self._xd = _vector(self, "desired_state", self.desired_state, n)
        self.action_low = _vector(self, "action_low", self.action_low, m)
        self.action_high = _vector(self, "action_high", self.action_high, m)
        if not np.all(self.action_low < self.action_high):
            raise ConfigError(f"system {self.name!r}: action_low must be below action_high on every input, got "
                              f"{self.action_low.tolist()} and {self.action_high.tolist()}")
        u_eq = self.equilibrium_input()
        if not np.all((self.action_low <= u_eq) & (self.action_high >= u_eq)):
            raise ConfigError(f"system {self.name!r}: the actuator box [{self.action_low.tolist()}, "
                              f"{self.action_high.tolist()}] must contain the equilibrium command u_eq = "
                              f"{u_eq.tolist()} (the command at x_d)")
        self.lqr_Q = _matrix(self, "lqr_Q", self.lqr_Q, n)
        self.lqr_R = _matrix(self, "lqr_R", self.lqr_R, m)
        self.cost_Q = _matrix(self, "cost_Q", self.cost_Q, n)
        self.cost_R = _matrix(self, "cost_R", self.cost_R, m)
        self._eye = np.eye(n)
        self._eye.flags.writeable = False
        self.divergence_bound = float(self.divergence_bound)
        labels = self.state_labels or [f"x{i + 1}" for i in range(n)]
        if len(labels) != n:
            raise ConfigError(f"system {self.name!r}: state_labels needs {n} names, got {len(labels)}")
        self.state_labels = tuple(str(s) for s in labels)
        ulabels = self.action_labels or (["u"] if m == 1 else [f"u{i + 1}" for i in range(m)])
        if len(ulabels) != m:
            raise ConfigError(f"system {self.name!r}: action_labels needs {m} names, got {len(ulabels)}")
        self.action_labels = tuple(str(s) for s in ulabels)

    # ----------------------------------------------------------------- what a user writes
    def f(self, x: np.ndarray) -> np.ndarray:  # pragma: no cover - a subclass writes it
        raise NotImplementedError(f"system {self.name!r} must define f(x), the drift of its model")

    def g(self, x: np.ndarray) -> np.ndarray:  # pragma: no cover - a subclass writes it
        raise NotImplementedError(f"system {self.name!r} must define g(x), the input matrix of its model")

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError(f"system {self.name!r} must define sample_initial_state(rng)")

    # ----------------------------------------------------------------- defaults
    def bias(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """No model bias (override together with ``bias_presets``)."""
        return np.zeros(self.n)

    def nominal_dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.f(x) + self.g(x) @ np.asarray(u, dtype=np.float64)

    @property
    def x_desired(self) -> np.ndarray:
        return self._xd.copy()

    def error(self, x: np.ndarray) -> np.ndarray:
        """e = x - x_d."""
        return np.asarray(x, dtype=np.float64) - self._xd

    def error_jacobian(self, x: np.ndarray) -> np.ndarray:
        return self._eye

    def state_from_error(self, e: np.ndarray) -> np.ndarray:
        return self._xd + np.asarray(e, dtype=np.float64)

    def state_cost(self, x: np.ndarray) -> float:
        """r_e(x) = e' cost_Q e."""
        e = np.asarray(x, dtype=np.float64) - self._xd
        return float(e @ self.cost_Q @ e)

    def is_diverged(self, x: np.ndarray) -> bool:
        """Not finite, or farther than ``divergence_bound`` from x_d (Euclidean norm of e)."""
        e = np.asarray(x, dtype=np.float64) - self._xd
        return not bool(np.all(np.isfinite(e))) or float(np.linalg.norm(e)) > self.divergence_bound


def _as_array(fun: Callable[..., Any], attr: str) -> Callable[..., np.ndarray]:
    """Wrap a user's f or g so that it returns a float64 array whatever array-like it builds."""

    @functools.wraps(fun)
    def wrapped(self: Any, x: np.ndarray) -> np.ndarray:
        return np.asarray(fun(self, x), dtype=np.float64)

    wrapped._sacclf_wrapped = True  # type: ignore[attr-defined]
    return wrapped


def _vector(system: System, attr: str, value: Any, size: int) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(f"system {system.name!r}: {attr} must be {size} real numbers, got {value!r}") from None
    if arr.shape != (size,):
        raise ConfigError(f"system {system.name!r}: {attr} must have {size} entries, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"system {system.name!r}: {attr} must be finite, got {arr.tolist()}")
    arr.flags.writeable = False
    return arr


def _matrix(system: System, attr: str, value: Any, size: int) -> np.ndarray:
    if value is None:
        return np.eye(size)
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = float(arr) * np.eye(size)
    elif arr.ndim == 1 and arr.shape == (size,):
        arr = np.diag(arr)
    if arr.shape != (size, size):
        raise ConfigError(f"system {system.name!r}: {attr} must be a scalar, a diagonal of {size} or a "
                          f"({size}, {size}) matrix, got shape {arr.shape}")
    return arr


# ===================================================================== registry
#: Systems known by name: the package's own and those added by :func:`register_system` or found
#: by import path. ``sacclf_core.systems.SYSTEMS`` is this dictionary.
REGISTRY: dict[str, type[ControlAffineSystem]] = {}
#: The names of the package's own systems (set by ``sacclf_core.systems``).
BUILTIN: tuple[str, ...] = ()

_IMPORT_PATH = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")
_NAME = re.compile(r"^[A-Za-z][\w.-]*$")


def is_import_path(name: str) -> bool:
    """Whether ``name`` looks like ``package.module:Class``."""
    return bool(_IMPORT_PATH.match(name))


def register_system(name: str, cls: type[ControlAffineSystem], *, check: bool = True) -> type[ControlAffineSystem]:
    """Make ``cls`` known as ``name`` (for ``--env NAME``, ``env.name``, ``make_system``) and
    register its gymnasium id ``sacclf/<name>-v0``.

    The registration lives in this process: a run resumed in a new process, or a sweep's worker
    process, needs it made again (register in the module that defines the class and import it),
    or the system's import path as its name.

    Args:
        name: letters, digits, ``_``, ``.``, ``-``, starting with a letter; not a built-in name.
        cls: a :class:`System` or :class:`ControlAffineSystem` subclass.
        check: build the system once and run :func:`check_system` on it.

    Raises:
        ConfigError: a bad name, a built-in name, a name registered to another class, a class
            that is not a system, or a system that :func:`check_system` refuses.
    """
    if not isinstance(name, str) or not (_NAME.match(name) or is_import_path(name)):
        raise ConfigError(f"register_system: name must be letters, digits, '_', '.' or '-' starting with a letter, "
                          f"got {name!r}")
    if not (isinstance(cls, type) and issubclass(cls, ControlAffineSystem)):
        raise ConfigError(f"register_system({name!r}, ...): cls must be a System or ControlAffineSystem subclass, "
                          f"got {cls!r}")
    if name in BUILTIN:
        raise ConfigError(f"register_system: {name!r} is a built-in system; choose another name")
    old = REGISTRY.get(name)
    if old is not None and old is not cls and _qualified(old) != _qualified(cls):
        raise ConfigError(f"register_system: {name!r} is already registered to {_qualified(old)}")
    if check:
        try:
            instance = cls()
        except ConfigError:
            raise
        except Exception as e:
            raise ConfigError(f"system {name!r} ({_qualified(cls)}): building it with no arguments failed: "
                              f"{type(e).__name__}: {e}") from e
        check_system(instance, label=name)
    REGISTRY[name] = cls
    _register_gym_id(name)
    return cls


def system_class(name: str, *, what: str = "system") -> type[ControlAffineSystem]:
    """The class of system ``name``: a registered name, or an import path ``module:Class``.

    ``what`` names the parameter in the error message (``"env.name"``, ``"--env"``). An import
    path is imported (the current directory is tried as well when the module is not
    found on ``sys.path``), checked and registered under that path.

    Raises:
        ConfigError: unknown name, module not importable, no such class, not a system class,
            or a system :func:`check_system` refuses.
    """
    if not isinstance(name, str):
        raise ConfigError(f"{what} must be a string, got {name!r}")
    cls = REGISTRY.get(name)
    if cls is not None:
        return cls
    if not is_import_path(name):
        raise ConfigError(
            f"{what} must be one of {', '.join(map(repr, REGISTRY))} or an import path 'package.module:Class' "
            f"of a System subclass, got {name!r}")
    module_name, _, qualname = name.partition(":")
    module = _import(name, module_name)
    obj: Any = module
    for part in qualname.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise ConfigError(f"env {name!r}: module {module_name!r} has no attribute {qualname!r}")
    if not (isinstance(obj, type) and issubclass(obj, ControlAffineSystem)):
        raise ConfigError(f"env {name!r}: {qualname} is not a System (sacclf_core.systems.System) subclass, "
                          f"got {obj!r}")
    return register_system(name, obj)


def _import(name: str, module_name: str) -> Any:
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        cwd = os.getcwd()
        if e.name is not None and module_name.split(".")[0] == e.name.split(".")[0] and cwd not in sys.path:
            sys.path.append(cwd)  # `sacclf` as a console script does not put the working directory on sys.path
            try:
                return importlib.import_module(module_name)
            except ModuleNotFoundError:
                sys.path.remove(cwd)
        raise ConfigError(f"env {name!r}: cannot import module {module_name!r} ({e}); put its directory on "
                          f"PYTHONPATH or run from the directory that contains it") from None
    except Exception as e:  # an error inside the user's module
        raise ConfigError(f"env {name!r}: importing module {module_name!r} failed: {type(e).__name__}: {e}") from e


def _qualified(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


#: system name -> its gymnasium id (the built-in systems, then every system registered this session)
ENV_IDS = {"nct": "sacclf/NCT-v0", "satellite": "sacclf/Satellite-v0"}


def gym_id(name: str) -> str:
    """The gymnasium id of system ``name``: ``sacclf/NCT-v0`` and ``sacclf/Satellite-v0`` for the
    built-in systems, ``sacclf/<name>-v0`` for a registered name, ``sacclf/<Class>-v0`` for an
    import path (``sacclf/<module>.<Class>-v0`` when that class name is taken)."""
    if name in ENV_IDS:
        return ENV_IDS[name]
    if is_import_path(name):
        module_name, _, qualname = name.partition(":")
        short = f"sacclf/{qualname}-v0"
        taken = any(v == short for k, v in ENV_IDS.items() if k != name)
        return f"sacclf/{module_name}.{qualname}-v0" if taken else short
    return f"sacclf/{name}-v0"


def _register_gym_id(name: str) -> None:
    import gymnasium as gym

    env_id = gym_id(name)
    ENV_IDS[name] = env_id
    if env_id not in gym.registry:
        # by name, so that the systems need not import the environment that stands above them
        gym.register(id=env_id, entry_point="sacclf_core.envs:ControlEnv", kwargs={"system": name},
                     disable_env_checker=False)


__all__ = ["ENV_IDS", "REGISTRY", "System", "SystemCheck", "check_system", "gym_id", "is_import_path",
           "register_system", "system_class"]
