"""SAC-CLF: Soft Actor-Critic whose every action passes a CLF quadratic-program safety filter.

The public names other tools rely on::

    from sacclf_core import make_system, design_clf, CLFQPFilter, FilterParams
    import gymnasium; env = gymnasium.make("sacclf/NCT-v0")   # or "sacclf/Satellite-v0"
"""

from sacclf_core.clf import QuadraticCLF, design_clf
from sacclf_core.config import ClfConfig, EnvConfig, FilterParams
from sacclf_core.envs import ControlEnv, register_envs
from sacclf_core.errors import ClfDesignError, ConfigError, FilterError, SacClfError, SolverError
from sacclf_core.safety import CLFQPFilter, FilterResult, ObserveResult
from sacclf_core.safety.wrapper import CLFFilterWrapper
from sacclf_core.systems import ControlAffineSystem, make_system

register_envs()

__version__ = "0.1.0"

__all__ = [
    "CLFFilterWrapper",
    "CLFQPFilter",
    "ClfConfig",
    "ClfDesignError",
    "ConfigError",
    "ControlAffineSystem",
    "ControlEnv",
    "EnvConfig",
    "FilterError",
    "FilterParams",
    "FilterResult",
    "ObserveResult",
    "QuadraticCLF",
    "SacClfError",
    "SolverError",
    "design_clf",
    "make_system",
    "register_envs",
]
