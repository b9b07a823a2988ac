"""SAC-CLF training on stable-baselines3: the SACCLF algorithm, the runner, its run record.

This package is the only part of :mod:`sacclf_core` that imports torch and stable-baselines3. Its
public contract (the dashboard and the studies rely on these names; extend, do not rename):
:class:`Runner` (``run``, ``start``, ``join``, ``pause``, ``resume``, ``stop``,
``set_filter_params``, ``save_checkpoint``, ``status``, ``telemetry``, ``system``, ``clf``,
``filter``, ``summary``; ``Runner.from_checkpoint``), :class:`RunStatus`, :class:`RunSummary` and
:class:`SACCLF`, with :class:`~sacclf_core.config.RunConfig` and
:class:`~sacclf_core.telemetry.Telemetry`. The contract written out, and the run directory:
docs/design-notes.md#sacclf_core.training.
"""

from sacclf_core.safety.monitor import CLFMonitorWrapper
from sacclf_core.training.build import build_clf, build_env, build_system
from sacclf_core.training.runner import STATES, Runner, RunStatus, RunSummary
from sacclf_core.training.sacclf import SACCLF

__all__ = [
    "SACCLF",
    "STATES",
    "CLFMonitorWrapper",
    "RunStatus",
    "RunSummary",
    "Runner",
    "build_clf",
    "build_env",
    "build_system",
]
