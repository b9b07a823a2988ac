"""Small checks shared by the configuration dataclasses and the numerics.

Each check raises :class:`~sacclf_core.errors.ConfigError` (or the error class passed in) with a
message that names the parameter, the allowed range and the value found.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sacclf_core.errors import ConfigError


def check_real(
    name: str,
    value: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    error: type[Exception] = ConfigError,
) -> float:
    """Return ``value`` as a float after checking it is finite and inside the given interval.

    Args:
        name: the parameter's name, as the user knows it (``"eta0"``, ``"filter.beta"``).
        value: the value found.
        low, high: interval bounds; ``None`` means unbounded on that side.
        low_open, high_open: whether the bound itself is excluded.
        error: the exception class to raise.

    Example:
        >>> check_real("eta0", 0.1, low=0.0, low_open=True)
        0.1
    """
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise error(f"{name} must be a real number in {_interval(low, high, low_open, high_open)}, "
                    f"got {value!r} of type {type(value).__name__}")
    v = float(value)
    bad = not math.isfinite(v)
    if low is not None:
        bad = bad or (v <= low if low_open else v < low)
    if high is not None:
        bad = bad or (v >= high if high_open else v > high)
    if bad:
        raise error(f"{name} must be in {_interval(low, high, low_open, high_open)}, got {value!r}")
    return v


def check_int(name: str, value: Any, *, low: int | None = None, high: int | None = None) -> int:
    """Return ``value`` as an int after checking its type and range (bounds inclusive)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(f"{name} must be an integer in {_interval(low, high, False, False)}, "
                          f"got {value!r} of type {type(value).__name__}")
    v = int(value)
    if (low is not None and v < low) or (high is not None and v > high):
        raise ConfigError(f"{name} must be an integer in {_interval(low, high, False, False)}, got {v}")
    return v


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    """Return ``value`` after checking it is one of ``choices``."""
    if value not in choices:
        raise ConfigError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")
    return value


def check_vector(
    name: str, value: Any, size: int, *, error: type[Exception] = ConfigError
) -> np.ndarray:
    """Return ``value`` as a finite float64 vector of shape ``(size,)``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise error(f"{name} must be a real vector of shape ({size},), got {value!r}") from e
    if arr.shape != (size,):
        raise error(f"{name} must have shape ({size},), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise error(f"{name} must be finite (no NaN or inf), got {arr.tolist()}")
    return arr


def _interval(low: float | None, high: float | None, low_open: bool, high_open: bool) -> str:
    left = "(-inf" if low is None else ("(" if low_open else "[") + f"{low:g}"
    right = "inf)" if high is None else f"{high:g}" + (")" if high_open else "]")
    return f"{left}, {right}"
