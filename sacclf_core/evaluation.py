"""Closed-loop rollouts of a controller on an environment, and their cost.

:func:`rollout` (any physical controller, a fixed time) and :func:`rollout_env` (one episode on a
run's environment) return the trajectory (:class:`Rollout`), with J and J_total (:mod:`sacclf_core.costs`).

Example:
    >>> from sacclf_core import make_system, design_clf
    >>> from sacclf_core.baselines import LQRController
    >>> from sacclf_core.evaluation import rollout
    >>> sys = make_system("nct")
    >>> ro = rollout("nct", LQRController(sys, design_clf(sys)), seconds=5.0, seed=0)
    >>> ro.u.shape, bool(ro.V[-1] < ro.V[0])
    ((100, 1), True)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from sacclf_core.baselines import Controller, FilteredController
from sacclf_core.clf import QuadraticCLF, design_clf
from sacclf_core.envs import ControlEnv
from sacclf_core.errors import ConfigError
from sacclf_core.safety.filter import CLFQPFilter
from sacclf_core.telemetry import EpisodeAccumulator, EpisodeRecord
from sacclf_core.validation import check_int, check_real


@dataclass(frozen=True)
class Rollout:
    """One closed-loop trajectory of N steps.

    Attributes:
        env: the system's name.
        controller: the controller's name.
        dt: control period in s.
        t: (N+1,) times in s.
        x: (N+1, n) physical states.
        e: (N+1, k) error states.
        u: (N, m) applied commands, physical units.
        u_rl: (N, m) proposed commands (equal to ``u`` without a filter).
        V: (N+1,) V(e) of the CLF.
        eta: (N,) the filter's decay rate eta(t) in 1/s (NaN without a filter).
        slack: (N,) the filter's CLF slack (NaN without a filter).
        state_cost: (N,) integral of r_e(x) over each step.
        control_cost: (N,) u'Ru dt of each step.
        terminated: the plant diverged before the end.
        eta0: the filter's eta0 (NaN without a filter), for the decay reference V0 exp(-eta0 t).
    """

    env: str
    controller: str
    dt: float
    t: np.ndarray
    x: np.ndarray
    e: np.ndarray
    u: np.ndarray
    u_rl: np.ndarray
    V: np.ndarray
    eta: np.ndarray
    slack: np.ndarray
    state_cost: np.ndarray
    control_cost: np.ndarray
    terminated: bool
    eta0: float = math.nan

    @property
    def J(self) -> float:
        """The state cost J, integral of r_e(x) dt (:mod:`sacclf_core.costs`)."""
        return float(np.sum(self.state_cost))

    @property
    def J_total(self) -> float:
        """The total cost J_total, integral of r_e(x) + u'Ru dt: state plus control cost."""
        return float(np.sum(self.state_cost) + np.sum(self.control_cost))

    @property
    def steps(self) -> int:
        return int(self.u.shape[0])


def rollout(
    env: str | gym.Env,
    controller: Controller,
    *,
    seconds: float | None = None,
    seed: int | None = 0,
    filter: CLFQPFilter | None = None,
    clf: QuadraticCLF | None = None,
    x0: np.ndarray | None = None,
    bias: str = "none",
) -> Rollout:
    """Run ``controller`` in closed loop for ``seconds`` (the env's horizon is not a limit here).

    Args:
        env: ``"nct"`` / ``"satellite"`` (built with ``bias``) or an env whose ``unwrapped`` is a
            :class:`ControlEnv`.
        controller: maps the physical state to a physical command.
        seconds: simulated time; default the env's horizon times dt.
        seed: seed of the initial state (ignored when ``x0`` is given).
        filter: if given, the controller's command is the proposal this filter corrects.
        clf: the CLF whose V is recorded; default the filter's, else the LQR design.
        x0: initial physical state, (n,).
        bias: bias preset when ``env`` is a name.

    Raises:
        ConfigError: unknown env, bad ``seconds``, or a filter whose dt differs from the env's.
    """
    base = _control_env(env, bias)
    sys = base.system
    if filter is not None:
        if not math.isclose(filter.dt, base.dt):
            raise ConfigError(f"filter.dt must equal the env's dt = {base.dt} s, got {filter.dt}")
        controller = FilteredController(controller, filter, name=f"{controller.name}-filtered")
    if clf is None:
        clf = controller.filter.clf if isinstance(controller, FilteredController) else design_clf(sys)
    total = base.horizon * base.dt if seconds is None else check_real("seconds", seconds, low=0.0, low_open=True)
    steps = check_int("steps", max(1, round(total / base.dt)), low=1, high=10_000_000)

    controller.reset()
    options = None if x0 is None else {"x0": np.asarray(x0, dtype=np.float64)}
    base.reset(seed=seed, options=options)
    n, m, k = sys.n, sys.m, sys.k
    xs, es = np.full((steps + 1, n), np.nan), np.full((steps + 1, k), np.nan)
    us, urls = np.full((steps, m), np.nan), np.full((steps, m), np.nan)
    eta, slack = np.full(steps, np.nan), np.full(steps, np.nan)
    sc, cc = np.zeros(steps), np.zeros(steps)
    xs[0], es[0] = base.state, sys.error(base.state)
    terminated, done = False, steps
    for i in range(steps):
        x = base.state
        u = controller(x)
        last = getattr(controller, "last", None)
        _, _, terminated, _, info = base.step_physical(u)
        us[i], sc[i], cc[i] = info["u"], info["state_cost"], info["control_cost"]
        urls[i] = last.u_rl if last is not None else info["u"]
        if last is not None:
            eta[i], slack[i] = last.eta, last.slack
        if terminated:
            done = i + 1
            break
        xs[i + 1], es[i + 1] = info["x"], info["e"]
        if isinstance(controller, FilteredController):
            controller.observe(info["x"])
    V = np.array([float(ei @ clf.P @ ei) if np.all(np.isfinite(ei)) else np.nan for ei in es[: done + 1]])
    flt = controller.filter if isinstance(controller, FilteredController) else None
    return Rollout(
        env=sys.name, controller=controller.name, dt=base.dt, t=base.dt * np.arange(done + 1), x=xs[: done + 1],
        e=es[: done + 1], u=us[:done], u_rl=urls[:done], V=V, eta=eta[:done], slack=slack[:done],
        state_cost=sc[:done], control_cost=cc[:done], terminated=bool(terminated),
        eta0=flt.params.eta0 if flt is not None else math.nan,
    )


def _control_env(env: str | gym.Env, bias: str) -> ControlEnv:
    if isinstance(env, str):
        return ControlEnv(env, bias=bias)
    base = getattr(env, "unwrapped", env)
    if not isinstance(base, ControlEnv):
        raise ConfigError(f"env must be 'nct', 'satellite' or wrap a ControlEnv, got {type(base).__name__}")
    return base


# ---------------------------------------------------------------------------------------------
# Episode metrics on the filter wrapper's reports (the same numbers training logs per episode)
# ---------------------------------------------------------------------------------------------

#: ``action = controller(obs, env)``: a normalised action in [-1, 1]^m from the observation; ``env``
#: is the wrapper (``env.unwrapped.state`` is the physical state) for state-feedback baselines.
EnvController = Callable[[np.ndarray, gym.Env], np.ndarray]


def _report(info: dict[str, Any]) -> Any:
    f = info.get("filter")
    if f is None:
        raise ConfigError("an evaluation needs an env that reports info['filter'] "
                          "(CLFFilterWrapper or CLFMonitorWrapper)")
    return f


def rollout_episodes(controller: EnvController, env: gym.Env, *, episodes: int, seed: int,
                     on_step: Callable[[], None] | None = None) -> list[EpisodeRecord]:
    """Run ``episodes`` episodes of ``controller`` on ``env``, one after the other, and return their metrics.

    Args:
        controller: see :data:`EnvController`.
        env: an environment reporting ``info["filter"]`` every step, i.e.
            :class:`~sacclf_core.safety.wrapper.CLFFilterWrapper` (filtered) or
            :class:`~sacclf_core.safety.monitor.CLFMonitorWrapper` (unfiltered, measured only).
        episodes: number of episodes. [1, 1_000_000].
        seed: episode i starts from ``env.reset(seed=seed + i)``, so controllers evaluated with the
            same seed see the same initial states.
        on_step: called after every environment step, on the calling thread. A running training
            evaluates its policy on its own thread and passes its step-boundary work here (a filter
            parameter sent from the dashboard reaches the training filter during a long
            evaluation, not after it).

    Returns:
        One :class:`~sacclf_core.telemetry.EpisodeRecord` per episode (``step`` counts steps over
        the whole evaluation). Each episode starts from the learned model the env's filter had
        when the evaluation began (the episodes are independent).
    """
    check_int("episodes", episodes, low=1, high=1_000_000)
    acc = EpisodeAccumulator()
    out: list[EpisodeRecord] = []
    step = 0
    start = _model_state(env)
    for i in range(episodes):
        _restore_model(env, start)
        obs, _ = env.reset(seed=seed + i)
        acc.reset()
        terminated = truncated = False
        while not (terminated or truncated):
            obs, reward, terminated, truncated, info = env.step(controller(obs, env))
            step += 1
            acc.add_report(_report(info), state_cost=info["state_cost"], reward=reward)
            if on_step is not None:
                on_step()
        out.append(acc.finish(episode=i, step=step, terminated=terminated))
    return out


def _model_state(env: gym.Env) -> np.ndarray | None:
    """A copy of the learned mismatch model the env's filter starts an evaluation with (None: no filter)."""
    flt = getattr(env, "filter", None)
    model = getattr(flt, "mismatch", None)
    return None if model is None else model.M.copy()


def _restore_model(env: gym.Env, state: np.ndarray | None) -> None:
    """Every evaluation episode starts from the evaluation's starting model (its filter learns on within
    the episode), so that the episodes are independent and side-by-side rollouts give the same records."""
    if state is not None:
        env.filter.mismatch.M[:] = state  # type: ignore[attr-defined]


def rollout_env(controller: EnvController, env: gym.Env, *, seed: int | None, clf: QuadraticCLF,
                name: str, x0: np.ndarray | None = None) -> Rollout:
    """One episode of ``controller`` on ``env``, recorded whole as a :class:`Rollout`.

    ``env`` is the run's environment as the evaluations build it
    (:func:`sacclf_core.training.build.build_env`: the filter wrapper or the monitor), so the
    episode's J and J_total are those of :func:`rollout_episodes` on the same start state,
    ``env.reset(seed=seed)`` (or ``x0``). The episode ends when the plant diverges or the
    environment's horizon is reached. ``eta`` and ``slack`` are NaN without the filter.
    """
    from sacclf_core.safety.wrapper import CLFFilterWrapper

    options = None if x0 is None else {"x0": np.asarray(x0, dtype=np.float64)}
    obs, info = env.reset(seed=seed, options=options)
    filtered = isinstance(env, CLFFilterWrapper)
    xs, es = [np.asarray(info["x"], dtype=np.float64)], [np.asarray(info["e"], dtype=np.float64)]
    us, urls, eta, slack, sc, cc = [], [], [], [], [], []
    terminated = truncated = False
    while not (terminated or truncated):
        obs, _, terminated, truncated, info = env.step(controller(obs, env))
        report = _report(info)
        us.append(np.asarray(info["u"], dtype=np.float64))
        urls.append(np.asarray(report.u_rl, dtype=np.float64))
        eta.append(float(report.eta) if filtered else math.nan)
        slack.append(float(report.slack) if filtered else math.nan)
        sc.append(float(info["state_cost"]))
        cc.append(float(info["control_cost"]))
        xs.append(np.asarray(info["x"], dtype=np.float64) if not terminated else np.full(len(xs[0]), np.nan))
        es.append(np.asarray(info["e"], dtype=np.float64))  # NaN after a divergence (ControlEnv)
    base = env.unwrapped
    V = np.array([float(e @ clf.P @ e) if np.all(np.isfinite(e)) else math.nan for e in es])
    return Rollout(env=base.system.name, controller=name, dt=base.dt, t=base.dt * np.arange(len(xs)),
                   x=np.asarray(xs), e=np.asarray(es), u=np.asarray(us), u_rl=np.asarray(urls), V=V,
                   eta=np.asarray(eta), slack=np.asarray(slack), state_cost=np.asarray(sc),
                   control_cost=np.asarray(cc), terminated=bool(terminated),
                   eta0=float(env.filter.params.eta0) if filtered else math.nan)


#: The most episodes :func:`rollout_lockstep` steps together (more run in groups of this size).
LOCKSTEP_WIDTH = 64


def rollout_lockstep(controller: PolicyController, make_env: Callable[[], gym.Env], *, episodes: int,
                     seed: int, on_step: Callable[[], None] | None = None) -> list[EpisodeRecord]:
    """:func:`rollout_episodes` with the episodes stepped together: one policy forward per step for all.

    Up to :data:`LOCKSTEP_WIDTH` environments from ``make_env()`` run side by side, episode i on
    its own environment from ``reset(seed=seed + i)``. Each step, the policy acts on the
    observations of the episodes still running in one call (:meth:`PolicyController.rows`), and
    each environment then takes its own step, filter included. Each row of the policy's answer is
    computed as that row alone would be (for an MLP actor, see :class:`PolicyController`), so the
    records are those of :func:`rollout_episodes` number for number (timing fields aside), at the
    cost of one forward per step instead of one per episode and step. A run evaluates its policy
    with this (curves, selection, final evaluation). ``on_step`` is called once per lockstep step,
    after every running episode has taken it (see :func:`rollout_episodes`).
    """
    check_int("episodes", episodes, low=1, high=1_000_000)
    envs = [make_env() for _ in range(min(episodes, LOCKSTEP_WIDTH))]
    accs = [EpisodeAccumulator() for _ in envs]
    out: list[EpisodeRecord] = []
    step = 0
    start = _model_state(envs[0])
    for first in range(0, episodes, len(envs)):
        group = list(range(min(len(envs), episodes - first)))
        for j in group:
            _restore_model(envs[j], start)
        obs = [envs[j].reset(seed=seed + first + j)[0] for j in group]
        ended = [False] * len(group)
        for acc in accs:
            acc.reset()
        running = group
        while running:
            actions = controller.rows(np.stack([obs[j] for j in running]))
            still = []
            for j, action in zip(running, actions, strict=True):
                obs[j], reward, terminated, truncated, info = envs[j].step(action)
                accs[j].add_report(_report(info), state_cost=info["state_cost"], reward=reward)
                if terminated or truncated:
                    ended[j] = bool(terminated)
                else:
                    still.append(j)
            running = still
            if on_step is not None:
                on_step()
        for j in group:
            step += accs[j].length
            out.append(accs[j].finish(episode=first + j, step=step, terminated=ended[j]))
    return out


#: Modules of an actor's MLP that act elementwise: a batch gives each row what it gives the row alone.
_ELEMENTWISE = ("ReLU", "Tanh", "ELU", "LeakyReLU", "SiLU", "GELU", "Sigmoid", "Softplus", "Identity", "Flatten")


class PolicyController:
    """The deterministic action of an SB3 policy with a Box action space, for one observation or rows of them.

    ``controller(obs, env)`` is an :data:`EnvController`; :meth:`rows` acts on (E, obs) rows at once.
    Both compute the action as ``policy.predict(obs, deterministic=True)`` computes it for one
    observation (the same operations, so the same numbers), without predict's per-call switch of
    every module to evaluation mode: that switch walks the whole module tree and took about half of
    an evaluation's time. The switch is made here when the policy is in training mode, which a
    gradient step between two calls puts it in. A SAC actor's deterministic action, tanh of its
    Gaussian's mean, is taken without building the distribution.

    For a batch of rows, a matrix product over the batch rounds differently from a product per row
    (float32, by up to about 1e-7; so does ``torch.baddbmm`` of one-row slices, for some layer
    shapes). For a SAC actor that is an MLP on a flattened observation, or on a row-wise slice of
    it (an extractor marked ``rowwise``; every actor this project trains), each linear layer is
    therefore applied row by row, the product ``predict`` computes for one observation, and the
    elementwise activations are applied to the whole batch, which is exact at any batch size; so
    :meth:`rows` gives each row what ``predict`` gives it alone. Any other actor takes one batched
    forward, whose rows agree with ``predict`` to float32 rounding only.
    """

    def __init__(self, model: Any) -> None:
        import torch
        from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
        from stable_baselines3.common.torch_layers import FlattenExtractor

        self._torch = torch
        self.policy = policy = model.policy
        self.space = policy.action_space
        actor = getattr(policy, "actor", None)
        # SAC's deterministic action is tanh of the Gaussian's mean: taken directly, without building
        # the distribution object whose mode it is
        self._squashed_mean = (isinstance(getattr(actor, "action_dist", None), SquashedDiagGaussianDistribution)
                               and not getattr(actor, "use_sde", True))
        self._actor = actor
        layers = [*getattr(actor, "latent_pi", ()), getattr(actor, "mu", None)] if self._squashed_mean else []
        extractor = getattr(actor, "features_extractor", None)
        self._extract = extractor
        mlp = ((isinstance(extractor, FlattenExtractor) or getattr(extractor, "rowwise", False) is True)
               and layers and all(isinstance(m, torch.nn.Linear) or type(m).__name__ in _ELEMENTWISE for m in layers))
        self._layers = layers if mlp else None

    def _eval_mode(self) -> None:
        if self.policy.training:
            self.policy.set_training_mode(False)

    def _mean_rows(self, obs: Any) -> Any:
        """tanh of the actor's mean, each row as alone (see the class doc)."""
        torch = self._torch
        linear = torch.nn.functional.linear
        x = self._extract(obs.float())  # a flattening, or a row-wise slice of it
        for layer in self._layers:
            if isinstance(layer, torch.nn.Linear):
                w, b = layer.weight, layer.bias
                x = torch.cat([linear(x[i:i + 1], w, b) for i in range(x.shape[0])])
            else:
                x = layer(x)
        return torch.tanh(x)

    def _act(self, obs: np.ndarray, rows: bool) -> np.ndarray:
        self._eval_mode()
        obs_tensor, vectorized = self.policy.obs_to_tensor(obs)
        with self._torch.no_grad():
            if rows and self._layers is not None:
                actions = self._mean_rows(obs_tensor)
            elif self._squashed_mean:
                actions = self._torch.tanh(self._actor.get_action_dist_params(obs_tensor)[0])
            else:
                actions = self.policy._predict(obs_tensor, deterministic=True)
        space = self.space
        actions = actions.cpu().numpy().reshape((-1, *space.shape))
        if self.policy.squash_output:
            actions = self.policy.unscale_action(actions)
        else:
            actions = np.clip(actions, space.low, space.high)
        return np.asarray(actions if vectorized else actions.squeeze(axis=0), dtype=np.float64)

    def __call__(self, obs: np.ndarray, env: gym.Env | None = None) -> np.ndarray:
        return self._act(obs, rows=False)

    def rows(self, obs: np.ndarray) -> np.ndarray:
        """(E, m) actions for (E, obs) observations, row i the action of observation i alone."""
        return self._act(np.asarray(obs), rows=True)


def policy_controller(model: Any) -> EnvController:
    """The deterministic action of a policy with an SB3-style ``predict(obs, deterministic=True)``.

    An SB3 model with a Box action space gets a :class:`PolicyController` (predict's numbers,
    cheaper, and rows at once for :func:`rollout_lockstep`); another model its ``predict``.
    """
    policy = getattr(model, "policy", None)
    if hasattr(policy, "_predict") and isinstance(getattr(policy, "action_space", None), gym.spaces.Box):
        return PolicyController(model)

    def predict(obs: np.ndarray, env: gym.Env) -> np.ndarray:
        action, _ = model.predict(obs, deterministic=True)
        return np.asarray(action, dtype=np.float64)
    return predict


def state_feedback_controller(controller: Controller) -> EnvController:
    """A physical state-feedback :class:`~sacclf_core.baselines.Controller` (e.g. LQR) as an env
    controller; its ``controller`` attribute is ``controller`` (the compiled evaluation reads LQR's gain)."""
    def act(obs: np.ndarray, env: gym.Env) -> np.ndarray:
        base = env.unwrapped
        return base.normalized_action(controller(base.state))
    act.controller = controller  # type: ignore[attr-defined]
    return act


def summarize(records: list[EpisodeRecord]) -> dict[str, float]:
    """Mean of every metric over ``records`` (NaN-aware), plus ``episodes``, ``cost_J_std`` and the
    total cost ``J_total`` = -``return_`` (:mod:`sacclf_core.costs`)."""
    if not records:
        return {"episodes": 0}
    out: dict[str, float] = {"episodes": len(records)}
    for name in EpisodeRecord.fields():
        if name in ("episode", "step"):
            continue
        vals = np.array([float(getattr(r, name)) for r in records])
        out[name] = float(np.nanmean(vals)) if np.any(np.isfinite(vals)) else math.nan
    out["cost_J_std"] = float(np.std([r.cost_J for r in records]))
    total = np.array([-float(r.return_) for r in records])  # J_total = -return (sacclf_core.costs)
    out["J_total"] = float(np.nanmean(total)) if np.any(np.isfinite(total)) else math.nan
    return out


__all__ = ["LOCKSTEP_WIDTH", "EnvController", "PolicyController", "Rollout", "policy_controller", "rollout",
           "rollout_episodes", "rollout_lockstep", "state_feedback_controller", "summarize"]
