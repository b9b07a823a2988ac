"""Environments of a run: the plant, wrapped by the CLF-QP filter (SAC-CLF) or by a monitor (plain SAC).

Both wrappers report the same ``info["filter"]`` keys (see
:class:`~sacclf_core.safety.wrapper.CLFFilterWrapper`), so that SAC-CLF and plain SAC go through
the same training, telemetry and metrics code. :class:`CLFMonitorWrapper` applies the proposed
action unchanged and only measures what the CLF says about it: ``slack`` is then the amount by
which the applied command misses the CLF condition the filter's parameters select, i.e. the slack
the QP would have had to grant it: ``max(0, L_fV + L_gV u + eta V)`` for
``condition="continuous"``, ``max(0, (V(e(x_pred(u))) - exp(-eta dt) V) / dt)`` with the nominal
one-step prediction for ``condition="sampled"``.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from sacclf_core.clf import QuadraticCLF, design_clf
from sacclf_core.config import ClfConfig, EnvConfig, FilterParams
from sacclf_core.envs import ControlEnv
from sacclf_core.safety.adaptive import eta_of
from sacclf_core.safety.filter import VIOLATION_ATOL, VIOLATION_RTOL, CLFQPFilter
from sacclf_core.safety.wrapper import CLFFilterWrapper, ConstraintObservation
from sacclf_core.systems import ControlAffineSystem, make_system


class CLFMonitorWrapper(ConstraintObservation):
    """Apply the proposed action unchanged and report the CLF quantities of the step.

    Args:
        env: an environment whose ``unwrapped`` is a :class:`ControlEnv`.
        filter: the filter whose CLF, parameters (eta0) and Lie derivatives are used; it never
            changes an action here.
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
        V, Lf, Lg = self.filter.lie_derivatives(x)
        params = self.filter.params
        eta = eta_of(self.filter.k_eta, params.eta0)
        vdot = Lf + float(Lg @ u)
        if params.condition == "sampled":
            q, v_next_pred = self._sampled_q(x, u, V, eta, params.predictor)
        else:
            q, v_next_pred = vdot + eta * V, math.nan
        obs, reward, terminated, truncated, info = self.env.step(a)
        obs = self._observe(obs)
        if terminated:
            V_next, violated = math.nan, True
        else:
            V_next = self.filter.value(info["x"])
            violated = V_next > V * math.exp(-eta * self.base.dt) + VIOLATION_RTOL * V + VIOLATION_ATOL
        info["filter"] = {
            "action_proposed": a.astype(np.float32),
            "action_applied": a.astype(np.float32),
            "u_rl": u,
            "u": u,
            "slack": max(0.0, q),
            "eta": eta,
            "k_eta": self.filter.k_eta,
            "V": V,
            "V_next": V_next,
            "vdot_pred": vdot,
            "intervened": False,
            "violated": bool(violated),
            "rose": bool(not V_next <= V),
            "solve_time": 0.0,
            "condition": params.condition,
            "v_next_pred": v_next_pred,
        }
        return obs, reward, terminated, truncated, info

    def _sampled_q(self, x: np.ndarray, u: np.ndarray, V: float, eta: float, predictor: str) -> tuple[float, float]:
        """The sampled condition's q(u) = (V(e(x_pred(u))) - exp(-eta dt) V) / dt, and V(e(x_pred))."""
        sys, dt = self.filter.system, self.base.dt
        euler = predictor == "euler"
        x_pred = x + dt * sys.nominal_dynamics(x, u) if euler else sys.step(x, u, dt, nominal=True)
        e = self.filter.error_near(x, x_pred)
        v_pred = float(e @ self.filter.clf.P @ e)
        return (v_pred - math.exp(-eta * dt) * V) / dt, v_pred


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
) -> CLFFilterWrapper | CLFMonitorWrapper:
    """The environment a run trains or evaluates on: plant plus filter (or plus monitor).

    The returned wrapper's ``filter`` attribute is the live :class:`CLFQPFilter`. With
    ``constraint_obs`` the observation ends with the CLF condition as a quadratic in the normalised
    action (:func:`~sacclf_core.safety.wrapper.constraint_features`); see
    :func:`observes_constraint` for which runs use it.
    """
    base = ControlEnv(system, dt=env.dt, horizon=env.horizon, substeps=env.substeps, canonical_obs=env.canonical_obs)
    flt = CLFQPFilter(system, clf, params, dt=env.dt, nonfinite_proposal="fallback")
    if use_filter:
        return CLFFilterWrapper(base, flt, constraint_obs=constraint_obs)
    return CLFMonitorWrapper(base, flt, constraint_obs=constraint_obs)


def observes_constraint(config: Any) -> bool:
    """Whether the policy of run ``config`` observes the CLF condition: a filter-aware SAC-CLF run
    (``learn.filter_aware`` with the filter). Its evaluations, with the filter or without it, then
    build their environments with ``constraint_obs=True`` too, so that the policy can act."""
    return bool(config.learn.filter_aware and config.use_filter)


__all__ = ["CLFMonitorWrapper", "build_clf", "build_env", "build_system", "observes_constraint"]
