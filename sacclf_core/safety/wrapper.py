"""A gym wrapper that puts the CLF-QP filter between an agent and an environment, and the condition features.

Example:
    >>> import gymnasium, sacclf_core
    >>> from sacclf_core.safety.wrapper import CLFFilterWrapper
    >>> env = CLFFilterWrapper(gymnasium.make("sacclf/NCT-v0"))
    >>> _ = env.reset(seed=0)
    >>> _, _, _, _, info = env.step(env.action_space.sample())
    >>> report = info["filter"]  # a StepReport
    >>> bool(report.violated), report.condition
    (False, 'sampled')
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from sacclf_core.clf import QuadraticCLF, design_clf
from sacclf_core.config import FilterParams
from sacclf_core.envs import ControlEnv
from sacclf_core.safety.filter import CLFQPFilter
from sacclf_core.safety.report import StepReport
from sacclf_core.safety.results import FilterResult

#: bound of every entry of :func:`constraint_features` (its coefficients have unit length)
FEATURE_BOUND = 1.0


def constraint_size(m: int) -> int:
    """Entries of :func:`constraint_features` for m inputs: H's upper triangle, h, c."""
    return m * (m + 1) // 2 + m + 1


FeatureTerms = tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]


def feature_terms(base: ControlEnv) -> FeatureTerms:
    """What :func:`constraint_features` needs of the action box: du/da, the box centre, H's upper triangle."""
    m = base.system.m
    return 0.5 * (base._high - base._low), base.physical_action(np.zeros(m)), np.triu_indices(m)


def constraint_features(filter: CLFQPFilter, base: ControlEnv, terms: FeatureTerms | None = None) -> np.ndarray:
    """The filter's CLF condition at the plant's state as a quadratic in the normalised action.

    :meth:`CLFQPFilter.condition_model` at the box centre, written in the normalised action
    a in [-1, 1]^m, is ``q(a) = a' H a + 2 h' a + c <= 0``. It is divided by the length of its
    coefficients, sqrt(|H|_F^2 + |2h|^2 + c^2), which does not change the set and keeps every
    entry in [-1, 1] and continuous in the state. (Dividing by |2h| alone, the gradient at a = 0,
    made H/|2h| grow without bound near the target, where h vanishes and H does not: the policy
    network then saw large, fast-changing inputs at small errors, and its command chattered.)
    Returns H's upper triangle (row by row), h and c, (m(m+1)/2 + m + 1,) float32, like the
    observation. Where the condition has no coefficients to describe (a diverged plant, non-finite
    or all-zero coefficients), H = h = 0 and c = +1 (a = 0 breaks it) or -1.
    """
    m = base.system.m
    out = np.zeros(constraint_size(m), dtype=np.float32)
    if not np.all(np.isfinite(base.state)):  # a diverged plant: no condition to describe
        out[-1] = 1.0
        return out
    D, center, upper = feature_terms(base) if terms is None else terms  # du/da, the box centre
    with np.errstate(over="ignore", invalid="ignore"):
        con = filter.condition_model(base.state, center)
        Hc = con.H @ center
        H = con.H * np.outer(D, D)
        h = D * (Hc + con.h)
        c = float(center @ (Hc + 2.0 * con.h) + con.c)
        scale = float(np.sqrt(np.vdot(H, H) + 4.0 * (h @ h) + c * c))
    if not (scale > 1e-300 and np.isfinite(scale)):
        out[-1] = 1.0 if c > 0 else -1.0
        return out
    out[:-(m + 1)] = H[upper]
    out[-(m + 1):-1] = h
    out[-1] = c
    out /= scale
    return out


def with_constraint_space(space: gym.spaces.Box, m: int) -> gym.spaces.Box:
    """``space`` extended by the entries of :func:`constraint_features`."""
    k = constraint_size(m)
    low = np.concatenate([space.low, np.full(k, -FEATURE_BOUND)]).astype(np.float32)
    high = np.concatenate([space.high, np.full(k, FEATURE_BOUND)]).astype(np.float32)
    return gym.spaces.Box(low, high, dtype=np.float32)


class ConstraintObservation(gym.Wrapper):
    """What both run wrappers share: the plant (``base``), the live ``filter``, and the optional
    :func:`constraint_features` appended to every observation (``constraint_obs``)."""

    base: ControlEnv
    filter: CLFQPFilter

    def _setup_observation(self, constraint_obs: bool) -> None:
        self.constraint_obs = bool(constraint_obs)
        if self.constraint_obs:
            self.observation_space = with_constraint_space(self.env.observation_space, self.base.system.m)
            self._feature_terms = feature_terms(self.base)

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        if not self.constraint_obs:
            return obs
        return np.concatenate([obs, constraint_features(self.filter, self.base, self._feature_terms)])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self.filter.reset()
        obs, info = self.env.reset(seed=seed, options=options)
        return self._observe(obs), info


class CLFFilterWrapper(ConstraintObservation):
    """Filter every action through a :class:`CLFQPFilter` before it reaches the plant.

    The proposed action (normalised) is scaled to physical units, filtered, and the filtered
    command is applied exactly (as a float64 normalised action). ``info["filter"]`` is the step's
    :class:`~sacclf_core.safety.report.StepReport`.

    Args:
        env: an environment whose ``unwrapped`` is a :class:`ControlEnv`.
        filter: the filter to use; built from ``clf`` and ``params`` when omitted.
        clf: CLF for a filter built here; default the LQR design of the env's system.
        params: filter parameters for a filter built here.
        constraint_obs: append :func:`constraint_features` (the CLF condition as a quadratic in
            the normalised action) to every observation.
    """

    def __init__(
        self,
        env: gym.Env,
        filter: CLFQPFilter | None = None,
        *,
        clf: QuadraticCLF | None = None,
        params: FilterParams | None = None,
        constraint_obs: bool = False,
    ) -> None:
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, ControlEnv):
            raise TypeError(f"CLFFilterWrapper requires a ControlEnv underneath, got {type(base).__name__}")
        if not isinstance(env.action_space, gym.spaces.Box):
            raise TypeError(f"CLFFilterWrapper requires a Box action space, got {type(env.action_space)}")
        self.base: ControlEnv = base
        if filter is None:
            filter = CLFQPFilter(
                base.system, clf or design_clf(base.system), params, dt=base.dt, nonfinite_proposal="fallback"
            )
        self.filter = filter
        self._setup_observation(constraint_obs)

    def sample_feasible_action(self, rng: np.random.Generator, tries: int = 64) -> np.ndarray | None:
        """A normalised action drawn uniformly from those the filter would pass unchanged now.

        See :meth:`CLFQPFilter.sample_feasible`; None when ``tries`` draws all miss.
        """
        u = self.filter.sample_feasible(self.base.state, rng, tries)
        return None if u is None else self.base.normalized_action(u)

    def step(self, action: np.ndarray):
        a_rl = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        x = self.base.state
        res = self.filter.filter(x, self.base.physical_action(a_rl))
        a_applied = self.base.normalized_action(res.u)
        obs, reward, terminated, truncated, info = self.env.step(a_applied)
        obs_res = self.filter.observe(info["x"]) if not terminated else None
        obs = self._observe(obs)
        info["filter"] = step_report(res, a_rl, a_applied, V_next=obs_res.V_next if obs_res else math.nan,
                                     violated=bool(obs_res.violated) if obs_res else True,
                                     rose=bool(obs_res.rose) if obs_res else True,
                                     v_next_nominal=obs_res.V_pred if obs_res else math.nan)
        return obs, reward, terminated, truncated, info


def step_report(res: FilterResult, a_rl: np.ndarray, a_applied: np.ndarray, *, V_next: float, violated: bool,
                rose: bool, v_next_nominal: float = math.nan) -> StepReport:
    """The :class:`StepReport` of a filtered step: the filter's result, the proposed and applied
    normalised actions, and what the plant did (``V_next``, ``violated``, ``rose``; NaN, True,
    True when the step ended the episode; ``v_next_nominal`` V at the nominal prediction)."""
    return StepReport(
        action_proposed=a_rl.astype(np.float32), action_applied=a_applied.astype(np.float32), u_rl=res.u_rl,
        u=res.u, slack=res.slack, eta=res.eta, k_eta=res.k_eta, V=res.V, V_next=V_next, vdot_pred=res.vdot_pred,
        intervened=res.intervened, violated=violated, rose=rose, solve_time=res.solve_time, condition=res.condition,
        v_next_pred=res.v_next_pred, fallback=res.fallback, fallback_reason=res.fallback_reason,
        v_next_nominal=v_next_nominal, margin=res.margin, model=res.model, correction=res.correction,
    )
