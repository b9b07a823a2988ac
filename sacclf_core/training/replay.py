"""A replay buffer that keeps the projection of every stored action (filter-aware SAC-CLF).

:class:`~sacclf_core.training.projection.ProjectedCritic` evaluates Q at an action's projection on
the CLF condition of its observation. In the critic loss those actions are the replay buffer's,
and each stored transition is sampled many times; :class:`ProjectedReplayBuffer` solves its
projection once, when it is stored.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sacclf_core.safety.wrapper import constraint_size
from sacclf_core.training import projection


class ProjectedReplayBuffer(ReplayBuffer):
    """SB3's replay buffer that also keeps, with each stored action, its projection on the CLF
    condition of its observation and the projection's gap (:func:`project_with_gap`'s numbers).

    The critic loss evaluates :class:`ProjectedCritic` on sampled transitions at every gradient
    step, so a transition's projection would be solved each time it is sampled (batch size times
    gradient steps per stored transition, on average: 256 times at the defaults). Here it is
    solved once, when the transition is stored. The kernel solves each row on its own, so the kept
    numbers are those of the batched solve, bit for bit; :meth:`projection_of` hands them to the
    critic for the actions of the last :meth:`sample`.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if self.optimize_memory_usage:
            raise ValueError("ProjectedReplayBuffer does not support optimize_memory_usage=True")
        self._allocate_projections()

    def _allocate_projections(self) -> None:
        #: per stored action, its projection (the first m entries) and the gap (the last), in one
        #: array so that a sample gathers them at once
        self.kept = np.zeros((self.buffer_size, self.n_envs, self.action_dim + 1), dtype=self.actions.dtype)
        self._sampled: tuple[th.Tensor, th.Tensor] | None = None
        self._project(slice(0, self.buffer_size if self.full else self.pos))

    def _project(self, rows: int | slice) -> None:
        """Solve and keep the projections of the stored ``rows`` (positions, every environment)."""
        obs, actions = self.observations[rows], self.actions[rows]
        if actions.size == 0:
            return
        m, k = self.action_dim, constraint_size(self.action_dim)
        steps = projection.PROJECTION_STEPS + 1  # as project_with_gap solves
        out, gap, *_ = projection._solve(obs[..., -k:].reshape(-1, k), actions.reshape(-1, m), steps)
        self.kept[rows] = np.concatenate([out, gap], axis=-1).reshape(self.kept[rows].shape)

    @classmethod
    def upgrade(cls, buffer: ReplayBuffer) -> ProjectedReplayBuffer:
        """``buffer`` (a plain :class:`ReplayBuffer`, e.g. from a checkpoint written before this
        class existed) made one of this class, its stored transitions projected."""
        if not isinstance(buffer, cls):
            if type(buffer) is not ReplayBuffer or buffer.optimize_memory_usage:
                raise TypeError(f"cannot keep projections in a {type(buffer).__name__}")
            buffer.__class__ = cls
            buffer._allocate_projections()
        return buffer  # type: ignore[return-value]

    def add(self, obs: np.ndarray, next_obs: np.ndarray, action: np.ndarray, reward: np.ndarray,
            done: np.ndarray, infos: list[dict[str, Any]]) -> None:
        pos = self.pos
        super().add(obs, next_obs, action, reward, done, infos)
        self._project(pos)

    def _get_samples(self, batch_inds: np.ndarray, env: Any = None) -> ReplayBufferSamples:
        # one environment index per sample, drawn from numpy's global stream as SB3's buffer draws it
        # (the same call, so a run samples the same minibatches with either buffer)
        envs = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        at = (batch_inds, envs)
        done = self.dones[at] * (1 - self.timeouts[at])
        samples = ReplayBufferSamples(*map(self.to_torch, (
            self._normalize_obs(self.observations[at], env), self.actions[at],
            self._normalize_obs(self.next_observations[at], env), done.reshape(-1, 1),
            self._normalize_reward(self.rewards[at].reshape(-1, 1), env))))
        self._sampled = (samples.actions, self.to_torch(self.kept[at]))
        return samples

    def projection_of(self, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor] | None:
        """The kept projection and gap of ``actions`` if they are the last sample's actions (the
        very tensor), else None."""
        if self._sampled is None or actions is not self._sampled[0]:
            return None
        kept = self._sampled[1]
        return kept[:, :-1], kept[:, -1:]

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_sampled": None}


__all__ = ["ProjectedReplayBuffer"]
