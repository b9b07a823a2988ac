"""SACCLF: stable-baselines3's SAC trained through the CLF-QP filter.

The only difference from SAC is what goes into the replay buffer (ARCHITECTURE decision 2).
SB3 stores ``buffer_action``, the policy's sample scaled to [-1, 1]. Our environments already
act on [-1, 1] (scaled affinely to the actuator box inside the env), so the filter's applied
action in the same normalised units, ``info["filter"]["action_applied"]``, can replace it one
for one. With ``store_action="proposed"`` the buffer holds SB3's usual proposal.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer

from sacclf_core.config import STORE_ACTIONS
from sacclf_core.validation import check_choice


class SACCLF(SAC):
    """SAC whose replay buffer holds the applied (filtered) action.

    Args:
        *args: as for :class:`stable_baselines3.SAC`.
        store_action: ``"applied"`` (the paper's Algorithm 1) or ``"proposed"``.
        **kwargs: as for :class:`stable_baselines3.SAC`.

    The environment must report ``info["filter"]["action_applied"]`` in [-1, 1]^m, as
    :class:`~sacclf_core.safety.wrapper.CLFFilterWrapper` does; a step without it is stored
    as SB3 would store it.
    """

    def __init__(self, *args: Any, store_action: str = "applied", **kwargs: Any) -> None:
        self.store_action = check_choice("store_action", store_action, STORE_ACTIONS)
        super().__init__(*args, **kwargs)

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        if self.store_action == "applied":
            buffer_action = np.array(buffer_action, copy=True)
            for i, info in enumerate(infos):
                flt = info.get("filter")
                if flt is not None:
                    buffer_action[i] = flt["action_applied"]
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)


__all__ = ["SACCLF"]
