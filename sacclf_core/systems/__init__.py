"""Control-affine systems and their registry.

Example:
    >>> from sacclf_core import make_system
    >>> sys = make_system("nct")
    >>> sys.f([0.0, 0.0]).tolist()
    [0.0, 0.0]
"""

from __future__ import annotations

from typing import Any

from sacclf_core.errors import ConfigError
from sacclf_core.systems.base import ControlAffineSystem, Linearization, rk4
from sacclf_core.systems.nct import NCT
from sacclf_core.systems.satellite import Satellite

SYSTEMS: dict[str, type[ControlAffineSystem]] = {"nct": NCT, "satellite": Satellite}


def make_system(name: str, **overrides: Any) -> ControlAffineSystem:
    """Build a system by name (``"nct"`` or ``"satellite"``) with keyword overrides.

    Args:
        name: registry name.
        **overrides: constructor arguments of the system class, e.g. ``bias="both"``.

    Raises:
        ConfigError: unknown name or override.
    """
    try:
        cls = SYSTEMS[name]
    except KeyError:
        raise ConfigError(f"system must be one of {', '.join(map(repr, SYSTEMS))}, got {name!r}") from None
    try:
        return cls(**overrides)
    except TypeError as e:
        raise ConfigError(f"invalid override for system {name!r}: {e}") from e


__all__ = ["NCT", "SYSTEMS", "ControlAffineSystem", "Linearization", "Satellite", "make_system", "rk4"]
