"""The fused SAC update (``sac.fast_update``) is SB3's update: one update on a fixed minibatch, and
thirty in a row, give SB3's losses, gradients and new weights (actor, critics, target critics, log
alpha) to float rounding, for plain SAC and for SAC-CLF's filter-aware critics, from the same
state and random streams. A control with a changed setting shows that the comparison catches a
different update; bad settings are refused by name."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th

from sacclf_core.config import RunConfig
from sacclf_core.errors import ConfigError
from sacclf_core.training import SACCLF, Runner
from sacclf_core.training.fast_update import FusedAdam, FusedUpdate, UnsupportedModelError
from sacclf_core.training.projection import FilterAwarePolicy, ProjectedCritic
from sacclf_core.training.replay import ProjectedReplayBuffer

FILL = 300  # transitions in the replay buffer before the updates (learning_starts is past them)
BATCH = 64
#: (env, use_filter, extra): plain SAC; SAC-CLF with filter-aware critics and kept projections
#: (store_action=both; a uniform warm-up, so that the filter corrects actions and the replay holds
#: proposals off the feasible set, with their penalties); filter-aware critics on a replay of
#: applied actions only (the defaults' feasible warm-up)
CASES = {
    "plain-sac": ("nct", False, ()),
    "sacclf-aware": ("satellite", True, ("learn.warmup=uniform",)),
    "sacclf-aware-applied": ("satellite", True, ("store_action=applied",)),
}
#: the agreement measured (float32 rounding: other summation orders in baddbmm and fused Adam)
LOSS_RTOL = 1e-6
GRAD_TOL = 1e-6  # relative to the largest gradient entry of the network
WEIGHT_TOL = 1e-6


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, SACCLF]:
    """A model per case, its buffer filled by a real (filtered) run, no update taken yet."""
    out = {}
    for name, (env, use_filter, extra) in CASES.items():
        cfg = RunConfig.for_env(env).with_overrides([
            f"use_filter={json.dumps(use_filter)}", f"total_steps={FILL}", f"sac.learning_starts={FILL + 1}",
            f"sac.batch_size={BATCH}", "final_eval=false", "checkpoint_interval=0", "eval_interval=0",
            "learn.select_every=0", "env.horizon=100", *extra])
        runner = Runner(cfg, tmp_path_factory.mktemp(name))
        assert runner.run().state == "finished"
        out[name] = runner.model
    aware = out["sacclf-aware"]
    assert isinstance(aware.policy, FilterAwarePolicy) and isinstance(aware.critic, ProjectedCritic)
    assert isinstance(aware.replay_buffer, ProjectedReplayBuffer) and not aware.critic.replay_feasible
    gaps = aware.replay_buffer.kept[:aware.replay_buffer.pos, :, -1]
    assert (gaps > 1e-3).mean() > 0.1  # the critic loss projects replayed proposals, not only feasible actions
    assert out["sacclf-aware-applied"].critic.replay_feasible
    assert type(out["plain-sac"].critic) is not ProjectedCritic
    return out


def _optimizers(model: SACCLF) -> dict[str, th.optim.Optimizer]:
    return {"actor": model.actor.optimizer, "critic": model.critic.optimizer, "ent_coef": model.ent_coef_optimizer}


def _state(model: SACCLF) -> tuple[Any, ...]:
    return (copy.deepcopy(model.policy.state_dict()), {k: copy.deepcopy(o.state_dict()) for k, o in
                                                       _optimizers(model).items()},
            model.log_ent_coef.detach().clone(), th.get_rng_state(), np.random.get_state(), model._n_updates,
            model.target_entropy, model.tau)


def _restore(model: SACCLF, state: tuple[Any, ...]) -> None:
    model.policy.load_state_dict(state[0])
    for k, o in _optimizers(model).items():
        o.load_state_dict(state[1][k])
    with th.no_grad():
        model.log_ent_coef.copy_(state[2])
    th.set_rng_state(state[3])
    np.random.set_state(state[4])
    model._n_updates, model.target_entropy, model.tau = state[5:8]


def updates(model: SACCLF, fast: bool, n: int) -> dict[str, Any]:
    """``n`` single-step ``train`` calls from the model's current state; what each step's optimisers
    stepped with (gradients), the losses logged, and the weights after the last."""
    model.fast_update = fast
    grads: list[dict[str, list[th.Tensor]]] = []
    losses: list[dict[str, float]] = []

    def record(opt: th.optim.Optimizer, step: dict[str, list[th.Tensor]], key: str) -> None:
        step[key] = [p.grad.detach().clone() for g in opt.param_groups for p in g["params"]]

    for _ in range(n):
        step: dict[str, list[th.Tensor]] = {}
        # SB3: each optimiser's gradient as it steps (afterwards the critics' gradient also holds the
        # actor loss's); the fused update leaves each one's own gradient in place
        hooks = [] if fast else [o.register_step_pre_hook(lambda opt, a, kw, k=k, s=step: record(opt, s, k))
                                 for k, o in _optimizers(model).items()]
        model.train(1, BATCH)
        for h in hooks:
            h.remove()
        if fast:
            for k, o in _optimizers(model).items():
                record(o, step, k)
        grads.append(step)
        losses.append({k: float(v) for k, v in model.logger.name_to_value.items()
                       if k in ("train/actor_loss", "train/critic_loss", "train/ent_coef", "train/ent_coef_loss")})
    return {"grads": grads, "losses": losses, "weights": copy.deepcopy(model.policy.state_dict()),
            "log_alpha": model.log_ent_coef.detach().clone(), "n_updates": model._n_updates,
            "adam": {k: copy.deepcopy(o.state_dict()["state"]) for k, o in _optimizers(model).items()}}


def compare(a: dict[str, Any], b: dict[str, Any]) -> dict[str, float]:
    """The worst disagreements of two :func:`updates` results: losses (relative), gradients (relative to
    each network's largest entry), weights and log alpha (absolute)."""
    loss = max(abs(x[k] - y[k]) / max(abs(x[k]), 1e-12) for x, y in zip(a["losses"], b["losses"], strict=True)
               for k in x)
    grad = max((ga - gb).abs().max().item() / max(max(g.abs().max().item() for g in sa[k]), 1e-12)
               for sa, sb in zip(a["grads"], b["grads"], strict=True) for k in sa
               for ga, gb in zip(sa[k], sb[k], strict=True))
    assert a["weights"].keys() == b["weights"].keys()
    weight = max((a["weights"][k] - b["weights"][k]).abs().max().item() for k in a["weights"])
    alpha = (a["log_alpha"] - b["log_alpha"]).abs().max().item()
    return {"loss": loss, "grad": grad, "weight": weight, "log_alpha": alpha}


def both(model: SACCLF, n: int, change: Any = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """SB3's ``n`` updates, then the fused update's ``n`` from the same state and random streams."""
    start = _state(model)
    try:
        ref = updates(model, False, n)
        _restore(model, start)
        if change is not None:
            change(model)
        fused = updates(model, True, n)
    finally:
        _restore(model, start)
        model.fast_update = False
    return ref, fused


@pytest.mark.parametrize("case", list(CASES))
def test_one_fused_update_is_sb3s_update(models: dict[str, SACCLF], case: str) -> None:
    model = models[case]
    ref, fused = both(model, 1)
    assert ref["losses"][0].keys() == {"train/actor_loss", "train/critic_loss", "train/ent_coef", "train/ent_coef_loss"}
    assert len(ref["grads"][0]) == len(fused["grads"][0]) == 3
    d = compare(ref, fused)
    assert d["loss"] <= LOSS_RTOL and d["grad"] <= GRAD_TOL and d["weight"] <= WEIGHT_TOL, d
    assert d["log_alpha"] <= WEIGHT_TOL, d
    assert fused["n_updates"] == ref["n_updates"]
    # the update moved the weights (by about the learning rate), so the agreement is not a no-op's
    before = model.policy.state_dict()
    assert max((before[k] - ref["weights"][k]).abs().max().item() for k in before) > 100 * WEIGHT_TOL
    # the optimisers' state is SB3's: the same entries, dtypes and numbers
    for k in ref["adam"]:
        for i, st in ref["adam"][k].items():
            for name, v in st.items():
                w = fused["adam"][k][i][name]
                assert v.dtype == w.dtype and v.shape == w.shape and th.allclose(v, w, rtol=1e-5, atol=1e-9), (k, name)


@pytest.mark.parametrize("case", ["plain-sac", "sacclf-aware"])
def test_thirty_fused_updates_stay_with_sb3s(models: dict[str, SACCLF], case: str) -> None:
    ref, fused = both(models[case], 30)
    d = compare(ref, fused)
    assert d["weight"] <= WEIGHT_TOL and d["log_alpha"] <= WEIGHT_TOL, d
    assert d["loss"] <= 1e-5, d  # each step's losses, on the minibatches both drew alike


def test_the_comparison_sees_a_different_update(models: dict[str, SACCLF]) -> None:
    """The control: a fused update with another target entropy (or another tau) is not SB3's."""
    model = models["plain-sac"]
    _, other = both(model, 1, change=lambda m: setattr(m, "target_entropy", m.target_entropy + 0.5))
    ref, _ = both(model, 1)
    assert compare(ref, other)["grad"] > 100 * GRAD_TOL  # the temperature's gradient, -mean(log pi + H)
    _, other = both(model, 1, change=lambda m: setattr(m, "tau", 2 * m.tau))
    d = compare(ref, other)  # one step of tau moves the targets by tau times a step of the critics
    assert d["weight"] > 2 * WEIGHT_TOL and d["grad"] <= GRAD_TOL, d


def test_fused_adam_is_adam_on_the_flat_gradients(models: dict[str, SACCLF]) -> None:
    """The kernel reads tensors as contiguous (a strided gradient, like a stacked weight's
    transpose, paired the wrong elements): the update's gradients are contiguous views of one flat
    tensor per network, and on such a gradient FusedAdam steps as Adam does."""
    th.manual_seed(0)
    p = th.nn.Parameter(th.randn(8, 5))
    q = th.nn.Parameter(p.detach().clone())
    ref, opt = th.optim.Adam([p], lr=1e-2), th.optim.Adam([q], lr=1e-2)
    fused = FusedAdam(opt)
    for _ in range(4):
        g = th.randn(5, 8).t()
        p.grad, q.grad = g.clone(), g.contiguous()
        ref.step()
        fused.step()
        assert th.allclose(p, q, rtol=0, atol=1e-7)
    assert fused._state is opt.state  # after the first step, the kernel runs on Adam's own state
    assert opt.state[q]["step"].item() == 4.0 and "fused" not in {k for k, v in opt.param_groups[0].items() if v}
    model = models["plain-sac"]
    start = _state(model)
    try:
        updates(model, True, 1)
        for net in (model._fused.actor_net, model._fused.critic_net):
            for param, grad in zip(net.flat.params, net.flat.grads, strict=True):
                assert param.grad is grad and grad.is_contiguous()
                assert grad.untyped_storage().data_ptr() == net.flat.grad.untyped_storage().data_ptr()
    finally:
        _restore(model, start)
        model.fast_update = False


def test_the_fused_update_puts_the_policy_in_training_mode(models: dict[str, SACCLF]) -> None:
    model = models["plain-sac"]
    start = _state(model)
    try:
        model.policy.set_training_mode(True)
        sb3_modes = [mod.training for mod in model.policy.modules()]
        assert not all(sb3_modes)  # SB3 keeps the target critics in eval mode
        for _ in range(2):  # once from SB3's modes, once after the prediction mode of an evaluation
            updates(model, True, 1)
            assert [mod.training for mod in model.policy.modules()] == sb3_modes
            model.policy.set_training_mode(False)
        assert isinstance(model._fused, FusedUpdate) and model._fused.matches(model)
    finally:
        _restore(model, start)
        model.fast_update = False


def test_what_the_fused_update_does_not_reproduce_is_refused_by_name(models: dict[str, SACCLF]) -> None:
    model = models["plain-sac"]
    opt = model.critic.optimizer
    try:
        model.critic.optimizer = th.optim.SGD(model.critic.parameters(), lr=0.1)
        with pytest.raises(UnsupportedModelError, match="the critic's optimiser is a SGD"):
            FusedUpdate(model)
    finally:
        model.critic.optimizer = opt
    model.use_sde = True
    try:
        with pytest.raises(UnsupportedModelError, match="gSDE"):
            FusedUpdate(model)
    finally:
        model.use_sde = False


def test_an_activation_without_a_written_backward_is_refused_before_anything_moves() -> None:
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"activation_fn": th.nn.ELU, "net_arch": [8, 8]})
    ptrs = [p.data_ptr() for p in model.policy.parameters()]
    with pytest.raises(UnsupportedModelError, match="the actor's layer 1 is a ELU"):
        FusedUpdate(model)
    assert [p.data_ptr() for p in model.policy.parameters()] == ptrs  # no parameter moved into a flat tensor


def test_bad_settings_are_refused_by_name() -> None:
    with pytest.raises(ConfigError, match=re.escape("sac.fast_update must be true or false, got 'yes'")):
        RunConfig().with_overrides(["sac.fast_update=yes"])
    with pytest.raises(TypeError, match="fast_update must be True or False, got 1"):
        SACCLF("MlpPolicy", "Pendulum-v1", fast_update=1)


def test_the_field_is_neutral_in_run_keys_where_it_is_sb3s_update() -> None:
    """On by default; SB3's update (false, the only one before the field) leaves the run key as it
    was, so the studies, which keep it, keep their keys; a run configuration from before the field
    resumes with SB3's update."""
    from sacclf_core.config import key_view
    from sacclf_core.studies.spec import STUDY_RUN_SETTINGS

    on, off = RunConfig(), RunConfig().with_overrides(["sac.fast_update=false"])
    assert on.sac.fast_update is True and off.sac.fast_update is False
    assert "fast_update" not in key_view(off.to_dict())["sac"]
    assert key_view(on.to_dict())["sac"]["fast_update"] is True
    assert "sac.fast_update=false" in STUDY_RUN_SETTINGS
    old = on.to_dict()
    del old["sac"]["fast_update"]
    assert RunConfig.from_dict(old).sac.fast_update is False
    partial = {"sac": {"batch_size": 128}}  # a user's partial configuration gets the default
    assert RunConfig.from_dict(partial).sac.fast_update is True


def test_a_run_with_the_fused_update_uses_it(tmp_path: Path) -> None:
    cfg = RunConfig.for_env("nct").with_overrides([
        "use_filter=false", "total_steps=80", "sac.learning_starts=40", "sac.batch_size=16", "sac.net_arch=8,8",
        "final_eval=false", "checkpoint_interval=0", "sac.fast_update=true"])
    runner = Runner(cfg, tmp_path / "run")
    assert runner.run().state == "finished"
    assert runner.model.fast_update and isinstance(runner.model._fused, FusedUpdate)
    assert runner.model._n_updates == 40
