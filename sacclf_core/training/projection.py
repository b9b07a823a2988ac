r"""The filter inside SAC's update: a batched, differentiable projection on the CLF condition.

With ``learn.filter_aware`` the observation ends with the filter's CLF condition at the state as
a quadratic in the normalised action, :math:`q(a) = a^\top H a + 2 h^\top a + c \le 0`
(:func:`~sacclf_core.safety.wrapper.constraint_features`; H = 0 for the continuous condition).
The critics of :class:`FilterAwarePolicy` evaluate

.. math::  Q'(s, a) = Q(s, \Pi_s(a)) - c_p \, \lVert a - \Pi_s(a) \rVert,

where :math:`\Pi_s(a)` is the closest point of :math:`\{q \le 0\}` to a, clipped to the box
(:func:`project`: Newton's method on the multiplier in H's eigenbasis, :data:`PROJECTION_STEPS`
steps; for H = 0 the first step is exact).
So SAC's actor loss and its critic target see the action the filter would apply, not the
proposal, and Q is only asked about actions inside the feasible set, where the replay buffer's
applied actions lie. The environment's float64 filter, which stays the safety guarantee, solves
the exact QP; ``tests/test_projection.py`` measures how close the two are. The penalty
:math:`c_p` (``learn.proposal_penalty``) keeps a gradient where the projection has none: for a
single input the projected action does not move while the proposal stays outside.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.sac.policies import SACPolicy

from sacclf_core.safety.wrapper import constraint_size

#: Newton steps on the projection's multiplier (exact in one for the continuous condition).
PROJECTION_STEPS = 8


def unpack(features: th.Tensor, m: int) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """(B, m(m+1)/2 + m + 1) features -> H (B, m, m) symmetric, h (B, m), c (B, 1)."""
    k = m * (m + 1) // 2
    rows, cols = np.triu_indices(m)
    H = features.new_zeros((*features.shape[:-1], m, m))
    H[..., rows, cols] = features[..., :k]
    H[..., cols, rows] = features[..., :k]
    return H, features[..., k:k + m], features[..., k + m:]


def _secular(w: th.Tensor, at: th.Tensor, ht: th.Tensor, c: th.Tensor, lam: th.Tensor):
    """In H's eigenbasis: the minimiser b(lambda) of ||b - a||^2 + lambda q(b), phi = q(b), dphi/dlambda."""
    d = 1.0 + lam * w
    r = at - lam * ht
    bt = r / d
    phi = (w * bt * bt).sum(-1, keepdim=True) + 2.0 * (ht * bt).sum(-1, keepdim=True) + c
    dbt = -(ht * d + r * w) / (d * d)
    dphi = 2.0 * ((w * bt + ht) * dbt).sum(-1, keepdim=True)
    return bt, phi, dphi


def project(H: th.Tensor, h: th.Tensor, c: th.Tensor, actions: th.Tensor, steps: int = PROJECTION_STEPS) -> th.Tensor:
    """:math:`\\Pi_s(a)` for a batch: H (B, m, m), h (B, m), c (B, 1), actions (B, m) -> (B, m).

    The closest point of {q <= 0} is b(lambda) = (I + lambda H)^-1 (a - lambda h) at the root of
    phi(lambda) = q(b(lambda)); lambda is found by Newton's method in H's eigenbasis without
    gradients, then one more Newton step is taken with them, which gives lambda's implicit
    derivative with respect to a (the value does not move at the root). The result is clipped
    to the box.
    """
    with th.no_grad():
        w, U = th.linalg.eigh(H)
        ht = (U.transpose(-1, -2) @ h.unsqueeze(-1)).squeeze(-1)
    at = (U.transpose(-1, -2) @ actions.unsqueeze(-1)).squeeze(-1)
    with th.no_grad():
        lam = th.zeros_like(c)
        for _ in range(steps):
            _, phi, dphi = _secular(w, at, ht, c, lam)
            lam = th.where(phi > 0, lam - phi / dphi.clamp_max(-1e-12), lam)
    _, phi, dphi = _secular(w, at, ht, c, lam)
    lam = th.where(lam > 0, lam - phi / dphi.detach().clamp_max(-1e-12), lam)
    bt = (at - lam * ht) / (1.0 + lam * w)
    return th.clamp((U @ bt.unsqueeze(-1)).squeeze(-1), -1.0, 1.0)


def project_np(features: np.ndarray, action: np.ndarray, steps: int = PROJECTION_STEPS) -> np.ndarray:
    """:func:`project` for one state from its features, in numpy float64 (the tests' reference)."""
    m = len(action)
    k = m * (m + 1) // 2
    H = np.zeros((m, m))
    H[np.triu_indices(m)] = features[:k]
    H = H + np.triu(H, 1).T
    h, c = np.asarray(features[k:k + m], dtype=np.float64), float(features[k + m])
    a = np.asarray(action, dtype=np.float64)
    w, U = np.linalg.eigh(H)
    at, ht, lam = U.T @ a, U.T @ h, 0.0
    for _ in range(steps + 1):  # as project(): its steps, then the step that carries the gradient
        d = 1.0 + lam * w
        bt = (at - lam * ht) / d
        phi = float(w @ bt**2 + 2.0 * ht @ bt + c)
        if phi <= 0.0:
            break
        dphi = float(2.0 * (w * bt + ht) @ (-(ht * d + (at - lam * ht) * w) / d**2))
        lam -= phi / min(dphi, -1e-12)
    return np.clip(U @ ((at - lam * ht) / (1.0 + lam * w)), -1.0, 1.0)


class ProjectedCritic(ContinuousCritic):
    """SB3's twin critic evaluated at the projected action, minus the proposal penalty.

    The last m(m+1)/2 + m + 1 observation entries are the condition's quadratic model; the
    networks see the whole observation.
    """

    def __init__(self, *args: Any, penalty: float = 1.0, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.penalty = float(penalty)
        self.m = int(self.action_space.shape[0])
        #: the replay buffer holds only applied actions (``store_action="applied"``): the critic
        #: loss's call on them (actions without gradient while gradients are on) skips the
        #: projection, which leaves an applied action where it is up to the model's error.
        self.replay_feasible = False

    def project(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        H, h, c = unpack(obs[..., -constraint_size(self.m):], self.m)
        return project(H, h, c, actions)

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        if self.replay_feasible and th.is_grad_enabled() and not actions.requires_grad:
            return super().forward(obs, actions)
        applied = self.project(obs, actions)
        qs = super().forward(obs, applied)
        if self.penalty == 0.0:
            return qs
        gap = th.linalg.vector_norm(actions - applied, dim=-1, keepdim=True)
        return tuple(q - self.penalty * gap for q in qs)

    def q1_forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return self.forward(obs, actions)[0]


class FilterAwarePolicy(SACPolicy):
    """SB3's SAC policy whose critics (and target critics) are :class:`ProjectedCritic`.

    Args:
        *args: as for :class:`stable_baselines3.sac.policies.SACPolicy`.
        proposal_penalty: c of :class:`ProjectedCritic`. [0, inf).
        **kwargs: as for :class:`~stable_baselines3.sac.policies.SACPolicy`.
    """

    def __init__(self, *args: Any, proposal_penalty: float = 1.0, **kwargs: Any) -> None:
        self.proposal_penalty = float(proposal_penalty)
        super().__init__(*args, **kwargs)

    def make_critic(self, features_extractor: Any = None) -> ProjectedCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return ProjectedCritic(penalty=self.proposal_penalty, **critic_kwargs).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "proposal_penalty": self.proposal_penalty}


__all__ = ["PROJECTION_STEPS", "FilterAwarePolicy", "ProjectedCritic", "project", "project_np", "unpack"]
