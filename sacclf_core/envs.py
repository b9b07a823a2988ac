"""Gymnasium environments on the control-affine systems.

``sacclf/NCT-v0`` and ``sacclf/Satellite-v0`` (registered on ``import sacclf_core``) integrate the
true plant (nominal model plus the chosen bias) with RK4 under a zero-order hold of ``dt``; the
reward is minus the running cost integrated over the step, so the episode's ``-reward`` sums to
the cost J (its control term on u - u_eq for a system with a trim input). Actions are
``[-1, 1]^m``, mapped linearly onto the physical box, observations ``[x, e]``. Spaces, ``reset`` options and
``info``: docs/design-notes.md#sacclf_core.envs.

Example:
    >>> import gymnasium, sacclf_core
    >>> obs, info = gymnasium.make("sacclf/NCT-v0").reset(seed=0)
    >>> obs.shape
    (4,)
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sacclf_core.errors import ConfigError
from sacclf_core.systems import ControlAffineSystem, make_system
from sacclf_core.systems.user import ENV_IDS as ENV_IDS  # re-exported: the gymnasium ids
from sacclf_core.validation import check_int, check_real, check_vector

OBS_LIMIT = 100.0


def scale_action(a: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map a normalised action in [-1, 1]^m to physical units (float64)."""
    return low + (np.asarray(a, dtype=np.float64) + 1.0) * 0.5 * (high - low)


def unscale_action(u: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map a physical command to [-1, 1]^m (float64, clipped)."""
    return np.clip(2.0 * (np.asarray(u, dtype=np.float64) - low) / (high - low) - 1.0, -1.0, 1.0)


class ControlEnv(gym.Env):
    """A gymnasium environment on a :class:`ControlAffineSystem`.

    Args:
        system: a system instance, or its registry name.
        bias: bias preset when ``system`` is a name (default ``"none"``).
        dt: control period in s; default the system's (0.05 s).
        horizon: steps before truncation; default the system's.
        substeps: RK4 substeps per period.
        canonical_obs: observe :meth:`ControlAffineSystem.canonical_state` of x (the satellite's
            quaternion with q3 >= 0) instead of the raw state.
        system_kwargs: further overrides for :func:`make_system`.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self,
        system: ControlAffineSystem | str = "nct",
        *,
        bias: str = "none",
        dt: float | None = None,
        horizon: int | None = None,
        substeps: int = 1,
        canonical_obs: bool = False,
        system_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        if isinstance(system, str):
            system = make_system(system, bias=bias, **(system_kwargs or {}))
        elif not isinstance(system, ControlAffineSystem):
            raise ConfigError(f"system must be a name or a ControlAffineSystem, got {type(system).__name__}")
        self.system = system
        self.dt = check_real("dt", system.default_dt if dt is None else dt, low=0.0, high=1.0, low_open=True)
        self.horizon = check_int("horizon", system.default_horizon if horizon is None else horizon, low=1)
        self.substeps = check_int("substeps", substeps, low=1, high=100)
        self.canonical_obs = bool(canonical_obs)
        m, n, k = system.m, system.n, system.k
        self.action_space = spaces.Box(-1.0, 1.0, shape=(m,), dtype=np.float32)
        self.observation_space = spaces.Box(-OBS_LIMIT, OBS_LIMIT, shape=(n + k,), dtype=np.float32)
        self._low = np.asarray(system.action_low, dtype=np.float64)
        self._high = np.asarray(system.action_high, dtype=np.float64)
        self._R = np.asarray(system.cost_R, dtype=np.float64)
        #: what the control cost is measured from (u_eq), or None: the cost is u' R u
        self._u_ref = system.control_reference()
        self._limited = system.has_input_constraints()
        self.state = system.x_desired
        self.steps = 0

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"x0"}
        if unknown:
            raise ConfigError(f"unknown reset option(s) {sorted(unknown)}; allowed: ['x0']")
        if "x0" in options and options["x0"] is not None:
            x0 = check_vector("options['x0']", options["x0"], self.system.n)
            x0 = self.system.normalize_state(x0)
        else:
            x0 = self.system.sample_initial_state(self.np_random)
        self.state = x0
        self.steps = 0
        return self._obs(), {"x": x0.copy(), "e": self.system.error(x0), "t": 0.0}

    def step(self, action: np.ndarray):
        u = scale_action(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0), self._low, self._high)
        return self.step_physical(u)

    def step_physical(self, u: np.ndarray):
        """Step with a command in physical units: clipped to the actuator box and, for a system with
        input limits beyond it, moved to the closest command that meets them (what the actuator
        applies, :meth:`~sacclf_core.systems.base.ControlAffineSystem.saturate`)."""
        u = np.clip(np.asarray(u, dtype=np.float64), self._low, self._high)
        if self._limited:
            u = self.system.saturate(self.state, u)
        x_next, state_cost = self._integrate(self.state, u)
        du = u if self._u_ref is None else u - self._u_ref
        control_cost = float(du @ self._R @ du) * self.dt
        self.state = x_next
        self.steps += 1
        terminated = self.system.is_diverged(x_next)
        truncated = self.steps >= self.horizon
        cost = state_cost + control_cost
        info = {
            "x": x_next.copy(),
            "e": self.system.error(x_next) if not terminated else np.full(self.system.k, np.nan),
            "u": u,
            "state_cost": state_cost,
            "control_cost": control_cost,
            "cost": cost,
            "t": self.steps * self.dt,
        }
        reward = -cost if np.isfinite(cost) else -1e6
        return self._obs(), float(reward), bool(terminated), bool(truncated), info

    # ------------------------------------------------------------------ internals
    def _integrate(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, float]:
        """RK4 on the state augmented with the state-cost integral."""
        sys = self.system
        h = self.dt / self.substeps
        c = 0.0
        for _ in range(self.substeps):
            k1 = sys.true_dynamics(x, u)
            r1 = sys.state_cost(x)
            x2 = x + 0.5 * h * k1
            k2 = sys.true_dynamics(x2, u)
            r2 = sys.state_cost(x2)
            x3 = x + 0.5 * h * k2
            k3 = sys.true_dynamics(x3, u)
            r3 = sys.state_cost(x3)
            x4 = x + h * k3
            k4 = sys.true_dynamics(x4, u)
            r4 = sys.state_cost(x4)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            c += (h / 6.0) * (r1 + 2.0 * r2 + 2.0 * r3 + r4)
            x = sys.normalize_state(x)
        return x, float(c)

    def _obs(self) -> np.ndarray:
        x = self.state
        finite = bool(np.all(np.isfinite(x)))
        e = self.system.error(x) if finite else np.zeros(self.system.k)
        if self.canonical_obs and finite:
            x = self.system.canonical_state(x)
        obs = np.concatenate([x, e])
        return np.clip(np.nan_to_num(obs, nan=0.0), -OBS_LIMIT, OBS_LIMIT).astype(np.float32)

    def physical_action(self, action: np.ndarray) -> np.ndarray:
        """Physical command of a normalised action."""
        return scale_action(action, self._low, self._high)

    def normalized_action(self, u: np.ndarray) -> np.ndarray:
        """Normalised action of a physical command."""
        return unscale_action(u, self._low, self._high)


class NCTEnv(ControlEnv):
    """``sacclf/NCT-v0``: the NCT system, u in [-10, 10]."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("nct", **kwargs)


class SatelliteEnv(ControlEnv):
    """``sacclf/Satellite-v0``: satellite attitude, torques in [-0.5, 0.5]^3 N m."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("satellite", **kwargs)


def register_envs() -> None:
    """Register the environments with gymnasium (idempotent)."""
    for env_id, entry in (("sacclf/NCT-v0", "sacclf_core.envs:NCTEnv"),
                          ("sacclf/Satellite-v0", "sacclf_core.envs:SatelliteEnv")):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry, disable_env_checker=False)
