"""The exception hierarchy of :mod:`sacclf_core`.

Every error the package raises on purpose derives from :class:`SacClfError`, so a caller can
catch the package's own failures without also catching programming errors.
"""

from __future__ import annotations


class SacClfError(Exception):
    """Base class of every error raised by sacclf_core."""


class ConfigError(SacClfError, ValueError):
    """A configuration value is outside its allowed range or of the wrong type or shape."""


class ClfDesignError(SacClfError):
    """A control Lyapunov function cannot be designed for the given system and weights."""


class FilterError(SacClfError):
    """The CLF-QP safety filter was given input it cannot act on, or its solver failed."""


class SolverError(FilterError):
    """A QP backend returned no usable solution."""
