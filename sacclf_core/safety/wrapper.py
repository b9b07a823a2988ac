"""A gym wrapper that puts the CLF-QP filter between an agent and an environment.

Example:
    >>> import gymnasium, sacclf_core
    >>> from sacclf_core.safety.wrapper import CLFFilterWrapper
    >>> env = CLFFilterWrapper(gymnasium.make("sacclf/NCT-v0"))
    >>> _ = env.reset(seed=0)
    >>> _, _, _, _, info = env.step(env.action_space.sample())
    >>> sorted(info["filter"])[:3]
    ['V', 'V_next', 'action_applied']
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from sacclf_core.clf import QuadraticCLF, design_clf
from sacclf_core.config import FilterParams
from sacclf_core.envs import ControlEnv
from sacclf_core.safety.filter import CLFQPFilter


class CLFFilterWrapper(gym.Wrapper):
    """Filter every action through a :class:`CLFQPFilter` before it reaches the plant.

    The proposed action (normalised) is scaled to physical units, filtered, and the filtered
    command is applied exactly (as a float64 normalised action). ``info["filter"]`` reports:
    ``action_proposed`` / ``action_applied`` (normalised, float32), ``u_rl`` / ``u`` (physical),
    ``slack``, ``eta``, ``k_eta``, ``V``, ``V_next``, ``vdot_pred``, ``intervened``,
    ``violated`` (measured, ARCHITECTURE decision 7), ``rose``, ``solve_time``, ``condition``
    (``"continuous"`` or ``"sampled"``, the CLF condition the filter enforced), ``fallback`` and
    ``fallback_reason`` (``None`` and ``""`` unless the step took a fallback of
    :mod:`sacclf_core.safety.guard`).

    Args:
        env: an environment whose ``unwrapped`` is a :class:`ControlEnv`.
        filter: the filter to use; built from ``clf`` and ``params`` when omitted.
        clf: CLF for a filter built here; default the LQR design of the env's system.
        params: filter parameters for a filter built here.
    """

    def __init__(
        self,
        env: gym.Env,
        filter: CLFQPFilter | None = None,
        *,
        clf: QuadraticCLF | None = None,
        params: FilterParams | None = None,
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

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self.filter.reset()
        return self.env.reset(seed=seed, options=options)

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
        info["filter"] = {
            "action_proposed": a_rl.astype(np.float32),
            "action_applied": a_applied.astype(np.float32),
            "u_rl": res.u_rl,
            "u": res.u,
            "slack": res.slack,
            "eta": res.eta,
            "k_eta": res.k_eta,
            "V": res.V,
            "V_next": obs_res.V_next if obs_res else float("nan"),
            "vdot_pred": res.vdot_pred,
            "intervened": res.intervened,
            "violated": bool(obs_res.violated) if obs_res else True,
            "rose": bool(obs_res.rose) if obs_res else True,
            "solve_time": res.solve_time,
            "condition": res.condition,
            "fallback": res.fallback,
            "fallback_reason": res.fallback_reason,
        }
        return obs, reward, terminated, truncated, info
