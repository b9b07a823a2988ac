"""SACCLF: stable-baselines3's SAC trained through the CLF-QP filter.

SAC itself is unchanged; what differs is what goes into the replay buffer and how the warm-up
explores. ``store_action`` chooses the filter's applied action (``"applied"``, the paper's
Algorithm 1), the policy's proposal (``"proposed"``, SB3's) or both, the proposal priced by
``c ||a_proposed - a_applied||`` (``"both"``); rewards are stored times ``reward_scale``, and a
``warmup_sampler`` draws the warm-up actions on the feasible set. Why each choice:
docs/design-notes.md#sacclf_core.training.sacclf. With ``fast_update`` the gradient steps run
through :class:`~sacclf_core.training.fast_update.FusedUpdate` (SB3's mathematics, less overhead).
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer

from sacclf_core.config import STORE_ACTIONS
from sacclf_core.validation import check_choice, check_real

#: ``sampler(env_index, rng)`` -> a normalised warm-up action for that environment, or None for
#: a uniform draw.
WarmupSampler = Callable[[int, np.random.Generator], "np.ndarray | None"]


@contextlib.contextmanager
def dynamo_imported_later() -> Iterator[None]:
    """Within: torch's ``Optimizer.add_param_group`` runs without importing ``torch._dynamo``.

    torch wraps the method so that its first call imports ``torch._dynamo`` (about a second of a
    run's start, three on a loaded machine) to mark it as not traced by ``torch.compile``; nothing
    is compiled here, so the method is called as it is written, the same code on the same
    arguments. The first gradient step imports ``torch._dynamo`` instead (``Optimizer.step`` does),
    after SB3's warm-up: the import is moved past the first training step, not saved. Outside the
    block, and once ``torch._dynamo`` is imported, torch's wrapper is back as it was; a torch whose
    wrapper differs is left alone.
    """
    import torch

    fn = getattr(torch.optim.Optimizer.add_param_group, "__wrapped__", None)
    if "torch._dynamo" in sys.modules or fn is None or hasattr(fn, _DYNAMO_DISABLE):
        yield
        return
    setattr(fn, _DYNAMO_DISABLE, fn)  # torch's wrapper calls this attribute instead of importing dynamo
    try:
        yield
    finally:
        if getattr(fn, _DYNAMO_DISABLE, None) is fn:
            delattr(fn, _DYNAMO_DISABLE)


#: the attribute torch's ``_disable_dynamo`` wrapper keeps the wrapped function's disabled form in
_DYNAMO_DISABLE = "__dynamo_disable"


class SACCLF(SAC):
    """SAC whose replay buffer holds the applied (filtered) action, and optionally the proposal too.

    Args:
        *args: as for :class:`stable_baselines3.SAC`.
        store_action: ``"applied"``, ``"proposed"`` or ``"both"`` (see the module docstring).
        reward_scale: factor on every stored reward. (0, 1e6].
        proposal_penalty: c of the second transition of ``store_action="both"``. [0, 1e6].
        warmup_sampler: draws the warm-up actions; None keeps SB3's uniform draws.
        fast_update: train with :class:`~sacclf_core.training.fast_update.FusedUpdate` (the same
            update as SB3's ``SAC.train``, fused); False: SB3's ``train``. Saved with the model.
        **kwargs: as for :class:`stable_baselines3.SAC`; ``seed`` also seeds :attr:`warmup_rng`.

    The environment must report ``info["filter"]["action_applied"]`` in [-1, 1]^m, as
    :class:`~sacclf_core.safety.wrapper.CLFFilterWrapper` does; a step without it is stored
    as SB3 would store it.
    """

    def __init__(
        self,
        *args: Any,
        store_action: str = "applied",
        reward_scale: float = 1.0,
        proposal_penalty: float = 0.0,
        warmup_sampler: WarmupSampler | None = None,
        fast_update: bool = False,
        **kwargs: Any,
    ) -> None:
        if not isinstance(fast_update, bool):
            raise TypeError(f"fast_update must be True or False, got {fast_update!r}")
        self.fast_update = fast_update
        self._fused: Any = None
        self.store_action = check_choice("store_action", store_action, STORE_ACTIONS)
        self.reward_scale = check_real("reward_scale", reward_scale, low=0.0, high=1e6, low_open=True)
        self.proposal_penalty = check_real("proposal_penalty", proposal_penalty, low=0.0, high=1e6)
        self.warmup_sampler = warmup_sampler
        seed = kwargs.get("seed")
        #: the warm-up sampler's random stream (seeded from ``seed``; saved with the model)
        self.warmup_rng = np.random.default_rng(None if seed is None else [int(seed), 0x5AC])
        #: warm-up steps whose sampler found no feasible draw (a uniform draw was used)
        self.warmup_misses = 0
        super().__init__(*args, **kwargs)

    def _setup_model(self) -> None:
        from sacclf_core.training.projection import FilterAwarePolicy
        from sacclf_core.training.replay import ProjectedReplayBuffer

        if self.replay_buffer_class is None and isinstance(self.policy_class, type) \
                and issubclass(self.policy_class, FilterAwarePolicy) and self.store_action != "applied":
            self.replay_buffer_class = ProjectedReplayBuffer  # its critic loss projects replay actions
        with dynamo_imported_later():
            super()._setup_model()
        for critic in (self.critic, self.critic_target):
            if hasattr(critic, "replay_feasible"):  # a filter-aware critic (sacclf_core.training.projection)
                critic.replay_feasible = self.store_action == "applied"
        self._link_replay()

    def _link_replay(self) -> None:
        """Let the filter-aware critic take the projections the replay buffer keeps."""
        from sacclf_core.training.replay import ProjectedReplayBuffer

        if self.replay_buffer_class is ProjectedReplayBuffer and hasattr(self.critic, "replay"):
            self.replay_buffer = ProjectedReplayBuffer.upgrade(self.replay_buffer)
            self.critic.replay = self.replay_buffer

    def load_replay_buffer(self, *args: Any, **kwargs: Any) -> None:
        """SB3's; a buffer saved without kept projections gets them (:meth:`ProjectedReplayBuffer.upgrade`)."""
        super().load_replay_buffer(*args, **kwargs)
        self._link_replay()

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "warmup_sampler", "_fused"]

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """SB3's ``SAC.train``; with :attr:`fast_update` the same steps by
        :class:`~sacclf_core.training.fast_update.FusedUpdate` (built on first use, rebuilt when the
        networks are replaced, e.g. by a load)."""
        if not getattr(self, "fast_update", False):
            super().train(gradient_steps, batch_size)
            return
        from sacclf_core.training.fast_update import FusedUpdate

        fused = getattr(self, "_fused", None)
        if fused is None or not fused.matches(self):
            fused = self._fused = FusedUpdate(self)
        fused.train(gradient_steps, batch_size)

    def _sample_action(self, learning_starts: int, action_noise: Any = None, n_envs: int = 1):
        action, buffer_action = super()._sample_action(learning_starts, action_noise, n_envs)
        if self.warmup_sampler is not None and self.num_timesteps < learning_starts:
            for i in range(n_envs):
                a = self.warmup_sampler(i, self.warmup_rng)
                if a is None:
                    self.warmup_misses += 1
                else:
                    action[i] = buffer_action[i] = a
        return action, buffer_action

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        reward = np.asarray(reward, dtype=np.float32) * np.float32(self.reward_scale)
        if self.store_action == "proposed":
            super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
            return
        applied = np.array(buffer_action, copy=True)
        for i, info in enumerate(infos):
            flt = info.get("filter")
            if flt is not None:
                applied[i] = flt["action_applied"]
        last_obs, last_original = self._last_obs, self._last_original_obs
        super()._store_transition(replay_buffer, applied, new_obs, reward, dones, infos)
        if self.store_action == "both":
            gap = np.linalg.norm(np.asarray(buffer_action, dtype=np.float64) - applied, axis=1)
            if np.any(gap > 1e-6):
                # The same step again, from the same observation, with the proposal and its penalty
                # (environments the filter left alone get the applied transition twice).
                self._last_obs, self._last_original_obs = last_obs, last_original
                penalised = (reward - self.proposal_penalty * gap).astype(np.float32)
                super()._store_transition(replay_buffer, buffer_action, new_obs, penalised, dones, infos)


__all__ = ["SACCLF", "WarmupSampler"]
