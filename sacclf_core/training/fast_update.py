"""SAC's gradient step with stable-baselines3's mathematics and less of its overhead (``sac.fast_update``).

:class:`FusedUpdate` takes SB3's ``SAC.train`` steps in SB3's order, random draws included, with
the twin critics as one batched network, the temperature's gradient written down, the actor's
gradient for the actor alone, the three Adam steps by the fused CPU kernel on SB3's optimiser
state, a ``torch._foreach`` Polyak update and the losses logged once per call. The numbers agree
with SB3's to float rounding (``tests/test_fast_update.py``). Why it stays equivalent:
docs/design-notes.md#sacclf_core.training.fast_update.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Any

import torch as th
from torch import nn

#: SB3's bounds on the actor's log standard deviation (stable_baselines3.sac.policies)
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
#: SB3's epsilon in the tanh correction of the log-probability (SquashedDiagGaussianDistribution)
SQUASH_EPS = 1e-6
#: the constant of torch's Normal.log_prob, as it computes it
_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


class UnsupportedModelError(ValueError):
    """The model has a part the fused update does not reproduce (the message names it)."""


class TwinCritic:
    """A :class:`~stable_baselines3.common.policies.ContinuousCritic`'s Q-networks evaluated as one
    batched network: (n_critics, B, 1) in one pass per layer.

    Each Q-network is SB3's ``nn.Sequential`` of ``nn.Linear`` layers and parameter-free
    activations; layer k of every network is one ``baddbmm`` on the stacked weights. The stack is
    made in the graph, so the gradients land on the networks' own parameters."""

    def __init__(self, critic: nn.Module, where: str) -> None:
        nets = list(critic.q_networks)
        if not nets:
            raise UnsupportedModelError(f"{where} has no Q-networks")
        layers: list[tuple[str, Any]] = []
        for i, first in enumerate(nets[0]):
            mods = [net[i] if len(net) > i else None for net in nets]
            if any(type(m) is not type(first) for m in mods) or any(len(n) != len(nets[0]) for n in nets):
                raise UnsupportedModelError(f"{where}'s Q-networks differ in layer {i}")
            if isinstance(first, nn.Linear):
                if first.bias is None:
                    raise UnsupportedModelError(f"{where}'s layer {i} is a Linear without bias")
                layers.append(("linear", [(m.weight, m.bias) for m in mods]))
            elif next(first.parameters(), None) is None and next(first.buffers(), None) is None \
                    and isinstance(first, _ELEMENTWISE):
                layers.append(("act", first))
            else:
                allowed = ", ".join(t.__name__ for t in _ELEMENTWISE)
                raise UnsupportedModelError(f"{where}'s layer {i} is a {type(first).__name__}, which the fused "
                                            f"update does not batch (Linear layers and {allowed})")
        self.critic = critic
        self.layers = layers
        self.n = len(nets)
        self.q_input = getattr(critic, "q_input", None)  # a filter-aware critic's projection and penalty

    def __call__(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q of every network, stacked (n, B, 1): what ``th.stack(critic(obs, actions))`` gives."""
        critic = self.critic
        penalty = None
        if self.q_input is not None:
            actions, penalty = self.q_input(obs, actions)
        with th.set_grad_enabled(th.is_grad_enabled() and not critic.share_features_extractor):
            features = critic.extract_features(obs, critic.features_extractor)
        h = th.cat([features, actions], dim=1)
        first = True
        for kind, item in self.layers:
            if kind == "act":
                h = item(h)
                continue
            w = th.stack([p[0] for p in item]).transpose(1, 2)
            b = th.stack([p[1] for p in item]).unsqueeze(1)
            h = th.baddbmm(b, h.expand(self.n, *h.shape) if first else h, w)
            first = False
        return h if penalty is None else h - penalty


#: activations applied elementwise, which act on the stacked networks as on each one
_ELEMENTWISE = (nn.ReLU, nn.Tanh, nn.ELU, nn.LeakyReLU, nn.SiLU, nn.GELU, nn.Sigmoid, nn.Softplus, nn.Identity)


@contextlib.contextmanager
def _fused(optimizer: th.optim.Optimizer) -> Iterator[None]:
    """``optimizer`` (SB3's Adam) stepping with the fused kernel; its saved settings unchanged."""
    old = [(g.get("fused"), g.get("foreach")) for g in optimizer.param_groups]
    for g in optimizer.param_groups:
        g["fused"], g["foreach"] = True, False
    try:
        yield
    finally:
        for g, (fused, foreach) in zip(optimizer.param_groups, old, strict=True):
            g["fused"], g["foreach"] = fused, foreach


class FusedAdam:
    """An SB3 Adam optimiser's step by ``torch._fused_adam_`` on the optimiser's own state.

    What ``optimizer.step()`` with ``fused=True`` does (the step counters, then one kernel per
    parameter group), without its per-call bookkeeping. The first step, before Adam has state,
    and any step while hooks are registered go through ``optimizer.step()`` itself (fused). The
    state's tensors are looked up again whenever the optimiser's state is replaced (a load)."""

    def __init__(self, optimizer: th.optim.Optimizer) -> None:
        self.optimizer = optimizer
        self._state: Any = None
        self._groups: list[tuple[dict[str, Any], list[th.Tensor], list[th.Tensor], list[th.Tensor],
                                 list[th.Tensor]]] = []

    def _lookup(self) -> bool:
        opt = self.optimizer
        groups = []
        for g in opt.param_groups:
            params = [p for p in g["params"] if p.grad is not None]
            states = [opt.state.get(p) for p in params]
            if any(not st for st in states):
                return False
            groups.append((g, params, [st["exp_avg"] for st in states], [st["exp_avg_sq"] for st in states],
                           [st["step"] for st in states]))
        self._state, self._groups = opt.state, groups
        return True

    def step(self) -> None:
        opt = self.optimizer
        if opt._optimizer_step_pre_hooks or opt._optimizer_step_post_hooks or \
                (self._state is not opt.state and not self._lookup()):
            self._state = None
            with _fused(opt):
                opt.step()
            return
        for g, params, exp_avgs, exp_avg_sqs, steps in self._groups:
            beta1, beta2 = g["betas"]
            th._foreach_add_(steps, 1)
            th._fused_adam_(params, [p.grad for p in params], exp_avgs, exp_avg_sqs, [], steps, amsgrad=False,
                            lr=g["lr"], beta1=beta1, beta2=beta2, weight_decay=g["weight_decay"], eps=g["eps"],
                            maximize=False, grad_scale=None, found_inf=None)


def _set_grads(params: list[th.Tensor], grads: tuple[th.Tensor, ...]) -> None:
    """``p.grad = g``, contiguous: the gradient of a stacked, transposed weight can be a strided
    view, which the fused Adam kernel on CPU would read in the wrong order."""
    for p, g in zip(params, grads, strict=True):
        p.grad = g if g.is_contiguous() else g.contiguous()


def _check_adam(optimizer: Any, name: str) -> None:
    if type(optimizer) is not th.optim.Adam:
        raise UnsupportedModelError(f"the fused update steps Adam; {name} is a {type(optimizer).__name__}")
    for g in optimizer.param_groups:
        if g.get("amsgrad") or g.get("differentiable") or g.get("maximize") or g.get("capturable") \
                or g.get("decoupled_weight_decay") or isinstance(g.get("lr"), th.Tensor):
            raise UnsupportedModelError(f"{name}: the fused update steps plain Adam (no amsgrad, maximize, "
                                   f"capturable, differentiable or tensor learning rate)")


class FusedUpdate:
    """SB3's SAC gradient steps for ``model``, fused (see the module docstring).

    Args:
        model: a :class:`stable_baselines3.SAC` (or subclass) set up with SB3's MLP actor and
            critics, Adam optimisers and no gSDE.

    Raises:
        UnsupportedModelError: a part of ``model`` the fused update does not reproduce, named.
    """

    def __init__(self, model: Any) -> None:
        if model.use_sde:
            raise UnsupportedModelError("the fused update does not support gSDE (use_sde=True)")
        actor = model.actor
        if not hasattr(actor, "latent_pi") or not isinstance(actor.log_std, nn.Linear):
            raise UnsupportedModelError(f"the fused update needs SB3's SAC actor, got {type(actor).__name__}")
        _check_adam(actor.optimizer, "the actor's optimiser")
        _check_adam(model.critic.optimizer, "the critic's optimiser")
        if model.ent_coef_optimizer is not None:
            _check_adam(model.ent_coef_optimizer, "the entropy coefficient's optimiser")
        self.model = model
        self.actor = actor
        self.critic = TwinCritic(model.critic, "the critic")
        self.critic_target = TwinCritic(model.critic_target, "the target critic")
        self.actor_params = [p for p in actor.parameters() if p.requires_grad]
        self.critic_params = [p for p in model.critic.parameters() if p.requires_grad]
        # SB3's polyak_update pairs critic.parameters() with critic_target.parameters(), in order
        self.polyak_src = list(model.critic.parameters())
        self.polyak_dst = list(model.critic_target.parameters())
        if len(self.polyak_src) != len(self.polyak_dst):
            raise UnsupportedModelError("the critic and the target critic have different parameters")
        self.stats_src, self.stats_dst = list(model.batch_norm_stats), list(model.batch_norm_stats_target)
        self.adam_actor, self.adam_critic = FusedAdam(actor.optimizer), FusedAdam(model.critic.optimizer)
        self.adam_alpha = FusedAdam(model.ent_coef_optimizer) if model.ent_coef_optimizer is not None else None
        #: the policy's modules and their modes after ``set_training_mode(True)`` (the target critics
        #: stay in eval mode): the call, which walks every module, is made only when a mode differs
        self.modules = list(model.policy.modules())
        self.training_flags: list[bool] | None = None

    def matches(self, model: Any) -> bool:
        """Whether this update still drives ``model``'s current networks and optimisers."""
        return (self.model is model and self.actor is model.actor and self.critic.critic is model.critic
                and self.critic_target.critic is model.critic_target
                and self.adam_actor.optimizer is model.actor.optimizer
                and self.adam_critic.optimizer is model.critic.optimizer
                and getattr(self.adam_alpha, "optimizer", None) is model.ent_coef_optimizer)

    def sample_action(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """``actor.action_log_prob(obs)``: a squashed Gaussian draw and its log-probability (B, 1),
        the same operations (and the same random draw) as SB3's distribution classes."""
        actor = self.actor
        features = actor.extract_features(obs, actor.features_extractor)
        latent = actor.latent_pi(features)
        mean = actor.mu(latent)
        log_std = th.clamp(actor.log_std(latent), LOG_STD_MIN, LOG_STD_MAX)
        std = th.ones_like(mean) * log_std.exp()
        gaussian = mean + th.empty(mean.shape, dtype=mean.dtype, device=mean.device).normal_() * std
        log_prob = (-((gaussian - mean) ** 2) / (2 * std**2) - std.log() - _LOG_SQRT_2PI).sum(dim=1)
        action = th.tanh(gaussian)
        log_prob = log_prob - th.sum(th.log(1 - action**2 + SQUASH_EPS), dim=1)
        return action, log_prob.reshape(-1, 1)

    def train(self, gradient_steps: int, batch_size: int) -> None:
        """``gradient_steps`` SAC updates on minibatches of ``batch_size``, as ``SAC.train`` does them."""
        m = self.model
        if [mod.training for mod in self.modules] != self.training_flags:
            m.policy.set_training_mode(True)
            self.training_flags = [mod.training for mod in self.modules]
        optimizers = [self.actor.optimizer, m.critic.optimizer]
        if m.ent_coef_optimizer is not None:
            optimizers.append(m.ent_coef_optimizer)
        m._update_learning_rate(optimizers)
        learn_alpha = m.ent_coef_optimizer is not None and m.log_ent_coef is not None
        logs: list[th.Tensor] = []
        for gradient_step in range(gradient_steps):
            logs.append(self.step(m.replay_buffer.sample(batch_size, env=m._vec_normalize_env), learn_alpha,
                                  gradient_step % m.target_update_interval == 0))
        m._n_updates += gradient_steps
        # one conversion per call: ent_coef, actor loss, critic loss, ent_coef loss (means over the steps)
        means = th.stack(logs).double().mean(0).tolist()
        m.logger.record("train/n_updates", m._n_updates, exclude="tensorboard")
        m.logger.record("train/ent_coef", means[0])
        m.logger.record("train/actor_loss", means[1])
        m.logger.record("train/critic_loss", means[2])
        if learn_alpha:
            m.logger.record("train/ent_coef_loss", means[3])

    def step(self, data: Any, learn_alpha: bool, update_target: bool) -> th.Tensor:
        """One gradient step on the minibatch ``data``; returns (ent_coef, actor loss, critic loss,
        ent_coef loss) as one tensor, for the log."""
        m = self.model
        discounts = data.discounts if getattr(data, "discounts", None) is not None else m.gamma
        actions_pi, log_prob = self.sample_action(data.observations)
        if learn_alpha:
            log_alpha = m.log_ent_coef
            ent_coef = th.exp(log_alpha.detach())
            shifted = log_prob.detach() + m.target_entropy
            ent_coef_loss = -(log_alpha.detach() * shifted).mean()
            # d/d(log alpha) of SB3's -(log_alpha * (log_prob + H).detach()).mean()
            log_alpha.grad = -shifted.mean().reshape(log_alpha.shape)
            self.adam_alpha.step()
        else:
            ent_coef = m.ent_coef_tensor
            ent_coef_loss = th.zeros((), dtype=log_prob.dtype)

        with th.no_grad():
            next_actions, next_log_prob = self.sample_action(data.next_observations)
            next_q = th.min(self.critic_target(data.next_observations, next_actions), dim=0).values
            next_q = next_q - ent_coef * next_log_prob
            target_q = data.rewards + (1 - data.dones) * discounts * next_q

        current_q = self.critic(data.observations, data.actions)
        critic_loss = 0.5 * ((current_q - target_q) ** 2).mean(dim=(1, 2)).sum()
        grads = th.autograd.grad(critic_loss, self.critic_params)
        _set_grads(self.critic_params, grads)
        self.adam_critic.step()

        min_q_pi = th.min(self.critic(data.observations, actions_pi), dim=0).values
        actor_loss = (ent_coef * log_prob - min_q_pi).mean()
        grads = th.autograd.grad(actor_loss, self.actor_params)
        _set_grads(self.actor_params, grads)
        self.adam_actor.step()

        if update_target:
            with th.no_grad():
                th._foreach_mul_(self.polyak_dst, 1.0 - m.tau)
                th._foreach_add_(self.polyak_dst, self.polyak_src, alpha=m.tau)
                if self.stats_dst:  # SB3's polyak_update(..., 1.0): running statistics copied
                    th._foreach_mul_(self.stats_dst, 0.0)
                    th._foreach_add_(self.stats_dst, self.stats_src, alpha=1.0)
        return th.stack([ent_coef.detach().reshape(()), actor_loss.detach(), critic_loss.detach(),
                         ent_coef_loss.detach().reshape(())])


__all__ = ["FusedUpdate", "TwinCritic", "UnsupportedModelError"]
