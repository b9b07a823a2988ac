"""SAC's gradient step with stable-baselines3's mathematics and less of its overhead (``sac.fast_update``).

:class:`FusedUpdate` takes SB3's ``SAC.train`` steps in SB3's order, random draws included, with
the networks' backward passes written out (:mod:`sacclf_core.training.fused_nets`: no autograd
graph; the twin critics as one batched network, the actor on both minibatches in one pass), the
temperature's and the squashed Gaussian's gradients written down, the filter-aware critic's
projections in one call with their backward pass, Adam as one fused kernel per network on SB3's
optimiser state laid out flat, a two-operation Polyak update and the losses logged once per call.
The numbers agree with SB3's to float rounding (``tests/test_fast_update.py``). Why it stays
equivalent: docs/design-notes.md#sacclf_core.training.fast_update.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from sacclf_core.training.fused_nets import FlatParameters, StackedMLP, UnsupportedModelError

#: SB3's bounds on the actor's log standard deviation (stable_baselines3.sac.policies)
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
#: SB3's epsilon in the tanh correction of the log-probability (SquashedDiagGaussianDistribution)
SQUASH_EPS = 1e-6
#: the constant of torch's Normal.log_prob, as it computes it
_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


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
    parameter group), without its per-call bookkeeping. With ``flat``, the parameters' flat
    tensor (:class:`~sacclf_core.training.fused_nets.FlatParameters`), the state is laid out
    alike: each parameter's ``exp_avg`` and ``exp_avg_sq`` become views of one tensor each and its
    ``step`` a view of one counter per parameter (the same entries, dtypes and numbers, so SB3's
    own step and the saved state are unchanged), and the step is two operations: the counters,
    then one kernel over the flat tensors. The first step, before Adam has state, and any step
    while hooks are registered go through ``optimizer.step()`` itself (fused). The state's
    tensors are looked up again whenever the optimiser's state is replaced (a load)."""

    def __init__(self, optimizer: th.optim.Optimizer, flat: FlatParameters | None = None) -> None:
        self.optimizer = optimizer
        self.flat = flat
        self._state: Any = None
        #: per parameter group: the group, its parameters, their gradients (None: read each step),
        #: exp_avg, exp_avg_sq, the counters to advance (a list, or one tensor) and the kernel's steps
        self._groups: list[tuple[Any, ...]] = []

    def _lookup(self) -> bool:
        opt = self.optimizer
        groups = []
        for g in opt.param_groups:
            params = [p for p in g["params"] if p.grad is not None]
            states = [opt.state.get(p) for p in params]
            if any(not st for st in states):
                return False
            steps = [st["step"] for st in states]
            groups.append((g, params, None, [st["exp_avg"] for st in states], [st["exp_avg_sq"] for st in states],
                           steps, steps))
        self._state, self._groups = opt.state, groups
        if self.flat is not None:
            self._flatten_state()
        return True

    def _flatten_state(self) -> None:
        """The state of a one-group optimiser over exactly :attr:`flat`'s parameters, whose steps
        agree, moved into flat tensors (otherwise left as it is)."""
        opt, flat = self.optimizer, self.flat
        assert flat is not None
        group = self._groups[0]
        states = [opt.state[p] for p in flat.params]
        if len(self._groups) != 1 or {id(p) for p in group[1]} != {id(p) for p in flat.params} \
                or len({st["step"].item() for st in states}) != 1 \
                or any(st["exp_avg"].dtype != flat.data.dtype for st in states):
            return
        avg, avg_sq = th.empty_like(flat.data), th.empty_like(flat.data)
        counters = th.stack([st["step"] for st in states])
        for st, view, view_sq, counter in zip(states, flat.views(avg), flat.views(avg_sq), counters.unbind(),
                                              strict=True):
            st["exp_avg"], st["exp_avg_sq"] = view.copy_(st["exp_avg"]), view_sq.copy_(st["exp_avg_sq"])
            st["step"] = counter
        self._groups = [(group[0], [flat.data], [flat.grad], [avg], [avg_sq], counters, [counters[0]])]

    def step(self) -> None:
        opt = self.optimizer
        if opt._optimizer_step_pre_hooks or opt._optimizer_step_post_hooks or \
                (self._state is not opt.state and not self._lookup()):
            self._state = None
            with _fused(opt):
                opt.step()
            return
        for g, params, grads, exp_avgs, exp_avg_sqs, counters, steps in self._groups:
            beta1, beta2 = g["betas"]
            if isinstance(counters, th.Tensor):
                counters.add_(1)
            elif len(counters) == 1:
                counters[0].add_(1)
            else:
                th._foreach_add_(counters, 1)
            th._fused_adam_(params, [p.grad for p in params] if grads is None else grads, exp_avgs, exp_avg_sqs, [],
                            steps, amsgrad=False, lr=g["lr"], beta1=beta1, beta2=beta2,
                            weight_decay=g["weight_decay"], eps=g["eps"], maximize=False, grad_scale=None,
                            found_inf=None)


def _features(module: Any, obs: th.Tensor) -> th.Tensor:
    """``module.extract_features(obs, module.features_extractor)``: for SB3's flattening of a
    float32 Box observation batch, which leaves it as it is, the batch itself."""
    if type(module.features_extractor) is FlattenExtractor and obs.dim() == 2 and obs.dtype == th.float32 \
            and isinstance(module.observation_space, spaces.Box):
        return obs
    return module.extract_features(obs, module.features_extractor)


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
            critics (ReLU, Tanh or no activations; feature extractors without parameters), Adam
            optimisers and no gSDE. Its networks' parameters are moved into flat tensors
            (:class:`~sacclf_core.training.fused_nets.FlatParameters`; the same objects and numbers).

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
        nets = {"the actor": (actor, [actor.latent_pi, actor.mu, actor.log_std]),
                "the critic": (model.critic, list(model.critic.q_networks)),
                "the target critic": (model.critic_target, list(model.critic_target.q_networks))}
        for name, (module, parts) in nets.items():  # checked before any parameter is moved
            if {id(p) for p in module.parameters()} != {id(p) for part in parts for p in part.parameters()}:
                raise UnsupportedModelError(f"{name} has parameters outside its MLPs (a feature extractor's?)")
            for part in parts[:1] if name == "the actor" else parts:
                StackedMLP.check(part, name)
        self.actor_net = StackedMLP([actor.latent_pi], "the actor", heads=(actor.mu, actor.log_std))
        self.critic_net = StackedMLP(list(model.critic.q_networks), "the critic")
        self.target_net = StackedMLP(list(model.critic_target.q_networks), "the target critic", grads=False)
        # SB3's polyak_update pairs critic.parameters() with critic_target.parameters(), in order:
        # the same places in the two flat tensors
        src, dst = self.critic_net.flat, self.target_net.flat
        if [p.data_ptr() - src.data.data_ptr() for p in model.critic.parameters()] != \
                [p.data_ptr() - dst.data.data_ptr() for p in model.critic_target.parameters()]:
            raise UnsupportedModelError("the critic and the target critic have different parameters")
        self.m = int(actor.mu.out_features)
        self.critic, self.critic_target = model.critic, model.critic_target
        self.q_input = getattr(model.critic, "q_input", None)  # a filter-aware critic's projection and penalty
        if self.q_input is not None and not hasattr(model.critic, "q_input_vjp"):
            raise UnsupportedModelError(f"the critic {type(model.critic).__name__} has q_input without q_input_vjp")
        #: the target critic projects as the critic does (its q_input without gradients is the
        #: projection): the actor loss's and the target's actions are projected in one call
        self.joint_projection = self.q_input is not None and type(model.critic_target) is type(model.critic) \
            and (model.critic_target.penalty, model.critic_target.m) == (model.critic.penalty, model.critic.m)
        self.stats_src, self.stats_dst = list(model.batch_norm_stats), list(model.batch_norm_stats_target)
        #: SB3's constants of the log-density as 0-dim tensors (a Python number is wrapped per use)
        self.constants = [th.tensor(x, dtype=self.actor_net.flat.data.dtype)
                          for x in (2.0, _LOG_SQRT_2PI, 1.0, SQUASH_EPS)]
        self.adam_actor = FusedAdam(actor.optimizer, self.actor_net.flat)
        self.adam_critic = FusedAdam(model.critic.optimizer, self.critic_net.flat)
        self.adam_alpha = FusedAdam(model.ent_coef_optimizer) if model.ent_coef_optimizer is not None else None
        #: the policy's top modules and their modes after ``set_training_mode(True)`` (the target
        #: critics stay in eval mode): the call, which walks every module, is made only when a mode
        #: differs (SB3 and the evaluations switch the whole policy)
        self.modules = [model.policy, actor, model.critic, model.critic_target]
        self.training_flags: list[bool] | None = None

    def matches(self, model: Any) -> bool:
        """Whether this update still drives ``model``'s current networks and optimisers."""
        return (self.model is model and self.actor is model.actor
                and self.adam_actor.optimizer is model.actor.optimizer
                and self.adam_critic.optimizer is model.critic.optimizer
                and getattr(self.adam_alpha, "optimizer", None) is model.ent_coef_optimizer
                and self.critic is model.critic and self.critic_target is model.critic_target
                and all(net.flat.intact() for net in (self.actor_net, self.critic_net, self.target_net)))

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
        self.actor_net.flat.attach_grads()
        self.critic_net.flat.attach_grads()
        logs: list[th.Tensor] = []
        with th.no_grad():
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

    def sample_actions(self, both: th.Tensor, half: int) -> dict[str, th.Tensor]:
        """``actor.action_log_prob`` at the observations and at the next observations, the rows of
        ``both`` before and after ``half``, in one pass of the actor (it does not change between
        SB3's two calls): the squashed Gaussian draws, in SB3's order and shapes, and the
        log-probabilities (2B, 1), by SB3's operations (some in place, on 0-dim constants: the
        same numbers); what the actor's backward pass needs."""
        two, log_sqrt_2pi, one, eps = self.constants
        hs = self.actor_net.forward(_features(self.actor, both))
        mean, log_std_raw = hs[-2:]
        log_std = th.clamp(log_std_raw, LOG_STD_MIN, LOG_STD_MAX)
        std = log_std.exp()
        noise = th.empty(mean.shape, dtype=mean.dtype, device=mean.device)
        noise[:half].normal_()  # SB3's first draw, at the observations, then its second
        noise[half:].normal_()
        gaussian = mean + noise * std
        log_prob = (gaussian - mean).pow_(2).neg_().div_(std.pow(2).mul_(two)).sub_(std.log()).sub_(log_sqrt_2pi)
        action = th.tanh(gaussian)
        one_minus = th.rsub(action.pow(2), one).add_(eps)  # 1 - tanh^2 + eps
        log_prob = log_prob.sum(dim=1).sub_(th.log(one_minus).sum(dim=1))
        return {"hs": hs, "action": action, "log_prob": log_prob.reshape(-1, 1), "noise": noise, "std": std,
                "clamped": log_std != log_std_raw, "one_minus": one_minus, "both": both}

    def step(self, data: Any, learn_alpha: bool, update_target: bool) -> th.Tensor:
        """One gradient step on the minibatch ``data``; returns (ent_coef, actor loss, critic loss,
        ent_coef loss) as one tensor, for the log."""
        m = self.model
        discounts = data.discounts if getattr(data, "discounts", None) is not None else m.gamma
        obs = data.observations
        b = obs.shape[0]
        both = th.cat([obs, data.next_observations],
                      out=self.actor_net.buffer(("both", b, obs.dtype), (2 * b, *obs.shape[1:]), obs.dtype))
        pi = self.sample_actions(both, b)
        log_prob, next_log_prob = pi["log_prob"][:b], pi["log_prob"][b:]
        if learn_alpha:
            log_alpha = m.log_ent_coef
            ent_coef = log_alpha.detach().exp()
            shifted = log_prob + m.target_entropy
            ent_coef_loss = -(log_alpha.detach() * shifted).mean()
            # d/d(log alpha) of SB3's -(log_alpha * (log_prob + H).detach()).mean()
            log_alpha.grad = -shifted.mean().reshape(log_alpha.shape)
            self.adam_alpha.step()
        else:
            ent_coef = m.ent_coef_tensor
            ent_coef_loss = th.zeros((), dtype=log_prob.dtype)

        proj = None
        if self.joint_projection:  # (the projection draws nothing and reads no weights: done once here)
            proj = self.critic.q_input_vjp(pi["both"], pi["action"])
            applied, penalty = proj[0][b:], None if proj[1] is None else proj[1][b:]
            q_next = self._q(self.target_net, self.critic_target, data.next_observations, applied, penalty, True)[0]
        else:
            q_next = self._q(self.target_net, self.critic_target, data.next_observations, pi["action"][b:])[0]
        next_q = th.min(q_next, dim=0).values
        target_q = data.rewards + th.rsub(data.dones, self.constants[2]).mul_(discounts).mul_(
            next_q - ent_coef * next_log_prob)  # r + (1 - done) * gamma * (min Q' - alpha log pi')

        applied, penalty = data.actions, None
        if self.q_input is not None:
            with th.enable_grad():  # the filter-aware critic's q_input tells the critic loss's call by it
                applied, penalty = self.q_input(data.observations, data.actions)
        q, hs = self._q(self.critic_net, self.critic, data.observations, applied, penalty, projected=True)
        diff = q - target_q
        critic_loss = 0.5 * (diff**2).mean(dim=(1, 2)).sum()
        self.critic_net.backward(diff * (1.0 / b), hs)  # d/dq of 0.5 * sum of the critics' MSE
        self.adam_critic.step()

        actor_loss = self._actor_step(data.observations, pi, log_prob, ent_coef, proj)
        self.adam_actor.step()

        if update_target:
            src, dst = self.critic_net.flat.data, self.target_net.flat.data
            dst.mul_(1.0 - m.tau)  # SB3's polyak_update, on the flat tensors
            dst.add_(src, alpha=m.tau)
            if self.stats_dst:  # SB3's polyak_update(..., 1.0): running statistics copied
                th._foreach_mul_(self.stats_dst, 0.0)
                th._foreach_add_(self.stats_dst, self.stats_src, alpha=1.0)
        return th.stack([ent_coef.reshape(()), actor_loss, critic_loss, ent_coef_loss.reshape(())])

    @staticmethod
    def _q(net: StackedMLP, critic: nn.Module, obs: th.Tensor, actions: th.Tensor,
           penalty: th.Tensor | None = None, projected: bool = False) -> tuple[th.Tensor, list[th.Tensor]]:
        """``critic``'s Q at (obs, actions) by ``net``, stacked (n, B, 1) as ``th.stack(critic(obs,
        actions))``, and the layers' outputs. A filter-aware critic's ``q_input`` gives the actions
        the networks take and the penalty subtracted, unless they are given (``projected``)."""
        if not projected and hasattr(critic, "q_input"):
            actions, penalty = critic.q_input(obs, actions)
        x = th.cat([_features(critic, obs), actions], dim=1,
                   out=net.buffer(("input", obs.shape[0]), (obs.shape[0], net.weights[0].shape[-1])))
        hs = net.forward(x)
        return (hs[-1] if penalty is None else hs[-1] - penalty), hs

    def _actor_step(self, obs: th.Tensor, pi: dict[str, th.Tensor], log_prob: th.Tensor, ent_coef: th.Tensor,
                    proj: tuple[th.Tensor, th.Tensor | None, Any] | None) -> th.Tensor:
        """The actor loss against the updated critics, its gradient written to the actor's
        (``proj``: the critic's ``q_input_vjp`` of the actions, if made already)."""
        b, m = obs.shape[0], self.m
        action = pi["action"][:b]
        applied, penalty, vjp = action, None, None
        if proj is not None:
            applied, penalty, vjp = proj[0][:b], None if proj[1] is None else proj[1][:b], proj[2]
        elif self.q_input is not None:  # the projection, and its backward pass without autograd
            applied, penalty, vjp = self.critic.q_input_vjp(obs, action)
        q, hs = self._q(self.critic_net, self.critic, obs, applied, penalty, projected=True)
        min_q = th.min(q, dim=0)
        actor_loss = (ent_coef * log_prob - min_q.values).mean()
        # d(actor loss)/dQ: -1/B at the critic that gave each row's minimum (torch.min's backward)
        grad_q = th.zeros_like(q).scatter_(0, min_q.indices.unsqueeze(0), -1.0 / b)
        grad_action = self.critic_net.backward(grad_q, hs, params=False, inputs=slice(hs[0].shape[1] - m, None))
        if vjp is not None:  # back through the projection and the penalty (1/B per row: -sum of dQ)
            grad_action = vjp(grad_action, None if penalty is None else th.full_like(penalty, 1.0 / b))
        # the squashed Gaussian's backward, for the draws at the observations (rows :B):
        # d(actor loss)/d(log pi) = alpha/B; the reparametrised Gaussian term does not depend on
        # the parameters; -log std and the tanh correction -sum log(1 - tanh^2 + eps) do
        alpha_b = ent_coef * (1.0 / b)
        grad_u = th.ops.aten.tanh_backward((alpha_b * 2 * action).div_(pi["one_minus"][:b]).add_(grad_action), action)
        grad_log_std = (grad_u * pi["noise"][:b]).mul_(pi["std"][:b]).sub_(alpha_b).masked_fill_(pi["clamped"][:b], 0.0)
        self.actor_net.backward(th.cat([grad_u, grad_log_std], dim=1), pi["hs"], rows=b)
        return actor_loss


__all__ = ["FusedAdam", "FusedUpdate", "UnsupportedModelError"]
