"""The filter in measure-only mode: a gym wrapper for plain SAC that reports what the CLF says.

:class:`CLFMonitorWrapper` applies the proposed action unchanged and puts the same
:class:`~sacclf_core.safety.report.StepReport` in ``info["filter"]`` as
:class:`~sacclf_core.safety.wrapper.CLFFilterWrapper`, so that SAC-CLF and plain SAC go through
the same training, telemetry and metrics code. ``slack`` is the amount by which the applied
command misses the condition the filter's parameters select, i.e. the slack the QP would have had
to grant it (:meth:`~sacclf_core.safety.filter.CLFQPFilter.measure`).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from sacclf_core.envs import ControlEnv
from sacclf_core.safety.filter import CLFQPFilter
from sacclf_core.safety.report import StepReport, violates
from sacclf_core.safety.wrapper import ConstraintObservation


class CLFMonitorWrapper(ConstraintObservation):
    """Apply the proposed action unchanged and report the CLF quantities of the step.

    Args:
        env: an environment whose ``unwrapped`` is a :class:`ControlEnv`.
        filter: the filter whose CLF, parameters (eta0) and Lie derivatives are used; it never
            changes an action here.
        constraint_obs: append the condition features to every observation (see
            :func:`~sacclf_core.safety.wrapper.constraint_features`).
    """

    def __init__(self, env: gym.Env, filter: CLFQPFilter, *, constraint_obs: bool = False) -> None:
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, ControlEnv):
            raise TypeError(f"CLFMonitorWrapper requires a ControlEnv underneath, got {type(base).__name__}")
        self.base: ControlEnv = base
        self.filter = filter
        self._setup_observation(constraint_obs)

    def step(self, action: np.ndarray):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        x = self.base.state
        u = self.base.physical_action(a)
        m = self.filter.measure(x, u)
        obs, reward, terminated, truncated, info = self.env.step(a)
        obs = self._observe(obs)
        if terminated:
            V_next, violated = math.nan, True
        else:
            V_next = self.filter.value(info["x"])
            violated = violates(m.V, V_next, m.eta, self.base.dt)
        info["filter"] = StepReport(
            action_proposed=a.astype(np.float32), action_applied=a.astype(np.float32), u_rl=u, u=u,
            slack=max(0.0, m.q), eta=m.eta, k_eta=m.k_eta, V=m.V, V_next=V_next, vdot_pred=m.vdot_pred,
            intervened=False, violated=bool(violated), rose=bool(not V_next <= m.V), solve_time=0.0,
            condition=m.condition, v_next_pred=m.v_next_pred,
        )
        return obs, reward, terminated, truncated, info


__all__ = ["CLFMonitorWrapper"]
