"""Environments of a run: the plant, wrapped by the CLF-QP filter (SAC-CLF) or by the monitor (plain SAC).

Both wrappers report the same :class:`~sacclf_core.safety.report.StepReport` in ``info["filter"]``
(:class:`~sacclf_core.safety.wrapper.CLFFilterWrapper`, :class:`~sacclf_core.safety.monitor.CLFMonitorWrapper`),
so that SAC-CLF and plain SAC go through the same training, telemetry and metrics code.
"""

from __future__ import annotations

from typing import Any

from sacclf_core.clf import QuadraticCLF, design_clf
from sacclf_core.config import ClfConfig, EnvConfig, FilterParams
from sacclf_core.envs import ControlEnv
from sacclf_core.safety.filter import CLFQPFilter
from sacclf_core.safety.mismatch import MismatchModel
from sacclf_core.safety.monitor import CLFMonitorWrapper
from sacclf_core.safety.wrapper import CLFFilterWrapper
from sacclf_core.systems import ControlAffineSystem, make_system


def build_system(env: EnvConfig) -> ControlAffineSystem:
    """The true plant of ``env`` (nominal model plus the chosen bias)."""
    return make_system(env.name, bias=env.bias)


def build_clf(system: ControlAffineSystem, clf: ClfConfig) -> QuadraticCLF:
    """The CLF of ``clf`` designed on the system's nominal model."""
    return design_clf(system, clf.method, Q=clf.q_scale, R=clf.r_scale)


def build_env(
    system: ControlAffineSystem,
    clf: QuadraticCLF,
    env: EnvConfig,
    params: FilterParams,
    *,
    use_filter: bool,
    constraint_obs: bool = False,
    mismatch: MismatchModel | None = None,
) -> CLFFilterWrapper | CLFMonitorWrapper:
    """The environment a run trains or evaluates on: plant plus filter (or plus monitor).

    The returned wrapper's ``filter`` attribute is the live :class:`CLFQPFilter`; its learned model
    starts as a copy of ``mismatch`` when given (an evaluation starts from the training filter's). With
    ``constraint_obs`` the observation ends with the CLF condition as a quadratic in the normalised
    action (:func:`~sacclf_core.safety.wrapper.constraint_features`); see
    :func:`observes_constraint` for which runs use it.
    """
    base = ControlEnv(system, dt=env.dt, horizon=env.horizon, substeps=env.substeps, canonical_obs=env.canonical_obs)
    flt = CLFQPFilter(system, clf, params, dt=env.dt, nonfinite_proposal="fallback")
    if mismatch is not None:
        flt.mismatch.copy_from(mismatch)
    if use_filter:
        return CLFFilterWrapper(base, flt, constraint_obs=constraint_obs)
    return CLFMonitorWrapper(base, flt, constraint_obs=constraint_obs)


def observes_constraint(config: Any) -> bool:
    """Whether the policy of run ``config`` observes the CLF condition: a filter-aware SAC-CLF run
    (``learn.filter_aware`` with the filter). Its evaluations, with the filter or without it, then
    build their environments with ``constraint_obs=True`` too, so that the policy can act."""
    return bool(config.learn.filter_aware and config.use_filter)


__all__ = ["CLFMonitorWrapper", "build_clf", "build_env", "build_system", "observes_constraint"]
