"""Control-affine systems and their registry.

The package's own systems are ``"nct"`` and ``"satellite"``; a user's system is named by its
import path (``"mypkg.plants:Pendulum"``) or registered with :func:`register_system` (see
:mod:`sacclf_core.systems.user` for :class:`System`, the short way to write one).

Example:
    >>> from sacclf_core import make_system
    >>> sys = make_system("nct")
    >>> sys.f([0.0, 0.0]).tolist()
    [0.0, 0.0]
"""

from __future__ import annotations

from typing import Any

from sacclf_core.errors import ConfigError
from sacclf_core.systems import user as _user
from sacclf_core.systems.base import ControlAffineSystem, Linearization, rk4
from sacclf_core.systems.nct import NCT
from sacclf_core.systems.satellite import Satellite
from sacclf_core.systems.user import (
    REGISTRY,
    System,
    SystemCheck,
    check_system,
    gym_id,
    is_import_path,
    register_system,
    system_class,
)

#: Every system known by name in this process (the built-in ones first); see :func:`system_class`.
SYSTEMS: dict[str, type[ControlAffineSystem]] = REGISTRY
SYSTEMS.update({"nct": NCT, "satellite": Satellite})
_user.BUILTIN = ("nct", "satellite")


def make_system(name: str, **overrides: Any) -> ControlAffineSystem:
    """Build a system by name (``"nct"``, ``"satellite"``, a registered name or an import path
    ``module:Class``) with keyword overrides.

    A system from outside the package is checked (:func:`check_system`) on every build with
    overrides, so that a parameter that breaks it is refused here, before anything runs on it.

    Args:
        name: registry name or import path.
        **overrides: constructor arguments of the system class, e.g. ``bias="both"``.

    Raises:
        ConfigError: unknown name, unusable system or unknown override.
    """
    cls = system_class(name)
    try:
        system = cls(**overrides)
    except TypeError as e:
        raise ConfigError(f"invalid override for system {name!r}: {e}") from e
    if name not in _user.BUILTIN and any(k != "bias" for k in overrides):
        check_system(system, label=name)
    return system


__all__ = ["NCT", "SYSTEMS", "ControlAffineSystem", "Linearization", "Satellite", "System", "SystemCheck",
           "check_system", "gym_id", "is_import_path", "make_system", "register_system", "rk4", "system_class"]
