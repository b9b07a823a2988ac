"""Frozen, validated configuration for each stage of a run.

Every dataclass here checks its fields in ``__post_init__`` and raises
:class:`~sacclf_core.errors.ConfigError` naming the field, the allowed range and the value found.
``to_dict`` / ``from_dict`` round-trip through JSON-compatible dictionaries; ``from_dict`` refuses
unknown keys so that a typo in a config file is an error, not a silently ignored setting.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

from sacclf_core.errors import ConfigError
from sacclf_core.validation import check_choice, check_int, check_real

T = TypeVar("T")

BACKENDS = ("exact", "proxsuite")
CONDITIONS = ("continuous", "sampled")
PREDICTORS = ("rk4", "euler")
MODELS = ("nominal", "learned")
ENV_NAMES = ("nct", "satellite")
CLF_METHODS = ("lqr", "unit")


class _Config:
    """Mixin: dictionary round-trip and ``replace`` with validation."""

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            out[f.name] = v.to_dict() if isinstance(v, _Config) else (list(v) if isinstance(v, tuple) else v)
        return out

    @classmethod
    def from_dict(cls: type[T], data: dict[str, Any], *, prefix: str = "") -> T:
        if not isinstance(data, dict):
            raise ConfigError(f"{prefix or cls.__name__} must be a mapping, got {type(data).__name__}")
        names = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ConfigError(
                f"unknown key(s) {', '.join(prefix + k for k in unknown)}; "
                f"allowed: {', '.join(prefix + k for k in names)}"
            )
        kwargs: dict[str, Any] = {}
        for k, v in data.items():
            sub = _nested_type(cls, k)
            if sub is not None:
                kwargs[k] = sub.from_dict(v, prefix=f"{prefix}{k}.")
            elif isinstance(v, list):
                kwargs[k] = tuple(v)
            else:
                kwargs[k] = v
        return cls(**kwargs)

    def replace(self: T, **changes: Any) -> T:
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]


def _nested_type(cls: type, name: str) -> type[_Config] | None:
    default = next(f for f in dataclasses.fields(cls) if f.name == name)
    if default.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        probe = default.default_factory()  # type: ignore[misc]
        if isinstance(probe, _Config):
            return type(probe)
    return None


@dataclass(frozen=True)
class FilterParams(_Config):
    """Parameters of the CLF-QP safety filter; all may be changed while a run is going.

    Attributes:
        eta0: baseline CLF decay rate eta_0 in 1/s; the constraint is Vdot <= -eta(t) V. (0, 100].
        omega_eta: adaptation speed omega_eta of k_eta in 1/s; 0 keeps eta = eta0. [0, 100].
        k_eps: penalty K_eps on the CLF slack. (0, inf).
        beta: vibration-dampening weight on ||u - u_prev||^2. [0, 1000].
        eps: epsilon in the adaptation law's denominator eta0 V + eps. (0, inf).
        k_eta_min: lower clamp of k_eta, so eta >= eta0 (1 + k_eta_min) > 0. (-1, 0].
        k_eta_max: upper clamp of k_eta, so eta <= eta0 (1 + k_eta_max). [0, 1000].
        backend: QP solver, ``"exact"`` (closed form) or ``"proxsuite"`` (through qpsolvers).
        condition: the CLF condition the QP enforces. ``"sampled"`` (default) requires the
            decrease over the held step, V(e(x_pred(u))) <= exp(-eta dt) V(e(x)); ``"continuous"``
            is the paper's Vdot <= -eta V at the start of the step, which the measured V breaks on
            20-60 % of the steps with random proposals (see
            :mod:`sacclf_core.safety.filter` for the measurements behind the default).
        predictor: the sampled condition's one-step prediction x_pred(u): ``"rk4"`` (the nominal
            RK4 step, linearised in u and re-linearised at the solution) or ``"euler"``
            (x + dt (f + g u), one solve). Ignored by the continuous condition.
        model: the model the condition predicts with. ``"learned"`` (default): the nominal model
            plus a correction fitted online to the plant's transitions, affine in the command, with
            the condition tightened by ``kappa`` times the correction's predictive spread
            (:mod:`sacclf_core.safety.mismatch`); nominal-only until it has data. ``"nominal"``:
            the nominal model alone (the paper's filter).
        kappa: the margin's multiple of the learned correction's predictive standard deviation;
            0 applies the correction without a margin. [0, 100].
        memory: the learned model's memory in steps: each transition's weight decays by
            1 - 1/memory a step. [10, 1e9].
        mismatch_bound: a bound the user knows on the nominal model's one-step error of the error
            state, |e(x_next) - e_pred|_2 in error units (for a vector-field mismatch |de/dx d| <= D,
            about D dt), or null for none. With a bound the condition holds for every mismatch within
            it from the first step (slack is reported where no command can); with ``"learned"`` the
            learned margin replaces it where it is smaller. [0, 1e6] or null.
    """

    eta0: float = 0.1
    omega_eta: float = 0.0
    k_eps: float = 1e8
    beta: float = 0.0
    eps: float = 1e-3
    k_eta_min: float = -0.9
    k_eta_max: float = 10.0
    backend: str = "exact"
    condition: str = "sampled"
    predictor: str = "rk4"
    model: str = "learned"
    kappa: float = 4.0
    memory: float = 2000.0
    mismatch_bound: float | None = None

    def __post_init__(self) -> None:
        _set(self, "eta0", check_real("eta0", self.eta0, low=0.0, high=100.0, low_open=True))
        _set(self, "omega_eta", check_real("omega_eta", self.omega_eta, low=0.0, high=100.0))
        _set(self, "k_eps", check_real("k_eps", self.k_eps, low=0.0, low_open=True))
        _set(self, "beta", check_real("beta", self.beta, low=0.0, high=1000.0))
        _set(self, "eps", check_real("eps", self.eps, low=0.0, low_open=True))
        _set(self, "k_eta_min", check_real("k_eta_min", self.k_eta_min, low=-1.0, high=0.0, low_open=True))
        _set(self, "k_eta_max", check_real("k_eta_max", self.k_eta_max, low=0.0, high=1000.0))
        check_choice("backend", self.backend, BACKENDS)
        check_choice("condition", self.condition, CONDITIONS)
        check_choice("predictor", self.predictor, PREDICTORS)
        check_choice("model", self.model, MODELS)
        _set(self, "kappa", check_real("kappa", self.kappa, low=0.0, high=100.0))
        _set(self, "memory", check_real("memory", self.memory, low=10.0, high=1e9))
        if self.mismatch_bound is not None:
            _set(self, "mismatch_bound", check_real("mismatch_bound", self.mismatch_bound, low=0.0, high=1e6))


@dataclass(frozen=True)
class EnvConfig(_Config):
    """Which environment to build and how.

    Attributes:
        name: ``"nct"`` or ``"satellite"``.
        bias: model-bias preset of the true plant (``"none"`` or a preset of the system).
        dt: control period in s (zero-order hold, RK4 integration). (0, 1].
        horizon: steps before truncation. [1, 1_000_000].
        substeps: RK4 substeps per control period. [1, 100].
        canonical_obs: observe the state in the system's canonical form (the satellite's
            quaternion with a non-negative scalar part: q and -q are one attitude); ``False``
            observes the raw state. No effect on NCT.
    """

    name: str = "nct"
    bias: str = "none"
    dt: float = 0.05
    horizon: int = 200
    substeps: int = 1
    canonical_obs: bool = True

    def __post_init__(self) -> None:
        from sacclf_core.systems import system_class  # local: the systems import this module

        presets = system_class(self.name, what="env.name").bias_presets  # built-in, registered or module:Class
        if not isinstance(self.canonical_obs, bool):
            raise ConfigError(f"env.canonical_obs must be true or false, got {self.canonical_obs!r}")
        if not isinstance(self.bias, str):
            raise ConfigError(f"env.bias must be a preset name, got {self.bias!r}")
        if self.bias not in presets:
            raise ConfigError(f"env.bias must be one of {', '.join(map(repr, presets))} for {self.name}, "
                              f"got {self.bias!r}")
        _set(self, "dt", check_real("env.dt", self.dt, low=0.0, high=1.0, low_open=True))
        _set(self, "horizon", check_int("env.horizon", self.horizon, low=1, high=1_000_000))
        _set(self, "substeps", check_int("env.substeps", self.substeps, low=1, high=100))


@dataclass(frozen=True)
class ClfConfig(_Config):
    """How the CLF is designed.

    Attributes:
        method: ``"lqr"`` (P from the Riccati equation) or ``"unit"`` (P = I).
        q_scale: Q = q_scale * I for the LQR design; ``None`` takes the system's paper preset.
        r_scale: R = r_scale * I for the LQR design; ``None`` takes the system's paper preset.
    """

    method: str = "lqr"
    q_scale: float | None = None
    r_scale: float | None = None

    def __post_init__(self) -> None:
        check_choice("clf.method", self.method, CLF_METHODS)
        if self.q_scale is not None:
            _set(self, "q_scale", check_real("clf.q_scale", self.q_scale, low=0.0, low_open=True))
        if self.r_scale is not None:
            _set(self, "r_scale", check_real("clf.r_scale", self.r_scale, low=0.0, low_open=True))


STORE_ACTIONS = ("applied", "proposed", "both")
WARMUPS = ("uniform", "feasible")
PRESETS = ("default", "paper")


@dataclass(frozen=True)
class LearnConfig(_Config):
    """How SAC learns through the filter: what it stores, how it explores, how rewards are scaled.

    Each field is one mechanism, so that it can be switched off on its own (``sacclf bench
    learning`` measures each); ``RunConfig.preset("paper")`` switches them all off.

    Attributes:
        reward_scale: factor on the rewards SAC stores (the run's records keep the plant's
            units; the per-step cost is 1e-3 to 1e-2 on both systems). (0, 1e6].
        proposal_penalty: c, in scaled reward per unit of normalised action, of the penalty on
            the distance between the proposed and the applied action: in the filter-aware
            critics (``filter_aware``), and in the second transition that
            ``store_action="both"`` stores, ``(s, a_proposed, r_scaled - c ||a_proposed -
            a_applied||_2)``. [0, 1e6].
        warmup: the ``sac.learning_starts`` random actions: ``"uniform"`` on the action box
            (SB3's), or ``"feasible"``, uniform on the part of the box that already meets the
            filter's CLF condition (:meth:`CLFQPFilter.sample_feasible`: draws screened by the
            condition's quadratic model, checked against the exact condition; a state where
            ``warmup_tries`` draws all miss falls back to a uniform draw, which the filter moves).
            Plain SAC (no filter) always warms up uniformly.
        warmup_tries: draws per warm-up step before that fallback. [1, 10_000].
        filter_aware: SAC's update sees the filter: the observation carries the CLF condition as
            a quadratic in the normalised action, and the critics are evaluated at the action
            projected on it, minus ``proposal_penalty`` times the projection's length (actor loss
            and critic target; :mod:`sacclf_core.training.projection`). SAC-CLF runs only.
            :meth:`RunConfig.for_env` turns it off for single-input systems.
        constraint_input: with ``filter_aware``, the networks (actor and critics) take the
            condition's entries as inputs too. False: they take the plant's observation only
            (:class:`~sacclf_core.training.projection.PlantObservation`), and the condition in
            the stored observation serves the projection alone.
        lr_decay: the learning rate of actor, critics and entropy coefficient falls linearly over
            the run, from ``sac.learning_rate`` at the first step to ``(1 - lr_decay)`` times it
            at ``total_steps`` (SB3's progress through ``learn``; a resumed run continues the same
            line). 0 keeps it constant, 1 ends at zero, so that the final policy settles instead
            of moving with the last minibatches. [0, 1].
        select_every: steps between the evaluations of policy selection
            (:mod:`sacclf_core.training.selection`): the deterministic policy runs
            ``select_episodes`` episodes from start states of its own, as the run is configured
            (through the filter for SAC-CLF), and the run's final policy is the one with the highest
            mean return. Training itself is unchanged. Default 500 (measured on both systems,
            ``benchmarks/results/learning.md``: on the satellite the last policy drifts away from
            the best one); 0 turns it off (the final policy is the last). [0, inf).
        select_episodes: episodes per selection evaluation. Default 20 (measured on NCT with a
            5,000-step budget, ``benchmarks/results/learning_nct5k.md``: with 5 the choice among
            the evaluated policies was noisy enough to pick worse ones than the last). [1, 1000].
    """

    reward_scale: float = 1.0
    proposal_penalty: float = 10.0
    warmup: str = "feasible"
    warmup_tries: int = 512
    filter_aware: bool = True
    constraint_input: bool = True
    lr_decay: float = 0.0
    select_every: int = 500
    select_episodes: int = 20

    def __post_init__(self) -> None:
        _set(self, "select_every", check_int("learn.select_every", self.select_every, low=0))
        _set(self, "select_episodes", check_int("learn.select_episodes", self.select_episodes, low=1, high=1000))
        _set(self, "lr_decay", check_real("learn.lr_decay", self.lr_decay, low=0.0, high=1.0))
        _set(self, "reward_scale", check_real("learn.reward_scale", self.reward_scale, low=0.0, high=1e6,
                                              low_open=True))
        _set(self, "proposal_penalty", check_real("learn.proposal_penalty", self.proposal_penalty, low=0.0,
                                                  high=1e6))
        check_choice("learn.warmup", self.warmup, WARMUPS)
        _set(self, "warmup_tries", check_int("learn.warmup_tries", self.warmup_tries, low=1, high=10_000))
        for name in ("filter_aware", "constraint_input"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"learn.{name} must be true or false, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class SacConfig(_Config):
    """Hyper-parameters of SAC (stable-baselines3) and of the torch it runs on.

    Attributes:
        learning_rate: Adam step size of actor, critics and entropy coefficient (default 1e-3,
            measured faster than SB3's 3e-4 here; ``benchmarks/results/learning.md``). (0, 1].
        buffer_size: replay buffer capacity in transitions. [1, 10_000_000].
        learning_starts: uniformly random warm-up steps before gradient updates begin. [0, inf).
        batch_size: minibatch size of each gradient step. [1, 100_000].
        tau: soft target-update coefficient. (0, 1].
        gamma: discount factor per step. (0, 1).
        train_freq: environment steps between updates. [1, 100_000].
        gradient_steps: gradient steps per update. [1, 1000].
        ent_coef: entropy coefficient alpha; ``"auto"`` learns it (SB3's default), a number fixes it.
        target_entropy: ``"auto"`` (SB3's -m) or a number; default -3 nats (for one input a
            narrower exploration than SB3's -1, which at 0.05 s steps mostly adds chattering; for
            the satellite's three the same as ``"auto"``).
        net_arch: hidden layer widths of actor and critics, e.g. ``(64, 64)``.
        torch_threads: ``torch.set_num_threads`` for the run (process-wide). [1, 64].
        device: torch device, ``"cpu"`` or ``"cuda"``/``"auto"``.
        n_envs: environments stepping together, their proposals filtered in one batched call
            (:mod:`sacclf_core.training.vec_env`); ``train_freq`` then counts steps of all of
            them at once, so each update follows ``n_envs`` new transitions. [1, 64]; above 1
            it needs the filter, a new run (no resume yet), no kick, and ``total_steps`` a
            multiple of it.
        fast_update: each gradient step by the fused update
            (:mod:`sacclf_core.training.fast_update`: batched twin critics, fused Adam and Polyak
            steps, no per-step logging), the same mathematics as SB3's ``SAC.train`` to float
            rounding, for SAC-CLF and plain SAC alike (the default); false: SB3's own ``train``,
            with which the committed studies were produced (they keep it). A run configuration
            written before the default changed, without the field, keeps false. true/false.
    """

    learning_rate: float = 1e-3
    buffer_size: int = 200_000
    learning_starts: int = 1000
    batch_size: int = 256
    tau: float = 0.005
    gamma: float = 0.99
    train_freq: int = 1
    gradient_steps: int = 1
    ent_coef: str | float = "auto"
    target_entropy: str | float = -3.0
    net_arch: tuple[int, ...] = (64, 64)
    torch_threads: int = 1
    device: str = "cpu"
    n_envs: int = 1
    fast_update: bool = True

    def __post_init__(self) -> None:
        _set(self, "learning_rate", check_real("sac.learning_rate", self.learning_rate, low=0.0, high=1.0,
                                               low_open=True))
        _set(self, "buffer_size", check_int("sac.buffer_size", self.buffer_size, low=1, high=10_000_000))
        _set(self, "learning_starts", check_int("sac.learning_starts", self.learning_starts, low=0))
        _set(self, "batch_size", check_int("sac.batch_size", self.batch_size, low=1, high=100_000))
        _set(self, "tau", check_real("sac.tau", self.tau, low=0.0, high=1.0, low_open=True))
        _set(self, "gamma", check_real("sac.gamma", self.gamma, low=0.0, high=1.0, low_open=True, high_open=True))
        _set(self, "train_freq", check_int("sac.train_freq", self.train_freq, low=1, high=100_000))
        _set(self, "gradient_steps", check_int("sac.gradient_steps", self.gradient_steps, low=1, high=1000))
        for name in ("ent_coef", "target_entropy"):
            v = getattr(self, name)
            if isinstance(v, str):
                ok = v == "auto" or (name == "ent_coef" and v.startswith("auto_") and _is_positive(v[5:]))
                if not ok:
                    raise ConfigError(f"sac.{name} must be 'auto' or a number, got {v!r}")
            elif name == "ent_coef":
                _set(self, name, check_real(f"sac.{name}", v, low=0.0, low_open=True))
            else:
                _set(self, name, check_real(f"sac.{name}", v))
        arch = self.net_arch
        if isinstance(arch, (list, tuple)) and arch:
            arch = tuple(check_int(f"sac.net_arch[{i}]", w, low=1, high=4096) for i, w in enumerate(arch))
        else:
            raise ConfigError(f"sac.net_arch must be a non-empty list of layer widths in [1, 4096], got {arch!r}")
        _set(self, "net_arch", arch)
        _set(self, "torch_threads", check_int("sac.torch_threads", self.torch_threads, low=1, high=64))
        if not isinstance(self.device, str) or not re.fullmatch(r"cpu|auto|mps|cuda(:\d+)?", self.device):
            raise ConfigError(f"sac.device must be 'cpu', 'cuda', 'cuda:<n>', 'mps' or 'auto', got {self.device!r}")
        _set(self, "n_envs", check_int("sac.n_envs", self.n_envs, low=1, high=64))
        if not isinstance(self.fast_update, bool):
            raise ConfigError(f"sac.fast_update must be true or false, got {self.fast_update!r}")


def _is_positive(text: str) -> bool:
    try:
        return float(text) > 0
    except ValueError:
        return False


@dataclass(frozen=True)
class RunConfig(_Config):
    """Everything that defines one training run; ``config.json`` of a run directory.

    Attributes:
        env: the environment (system, bias, dt, horizon).
        clf: the CLF design.
        filter: initial CLF-QP filter parameters (they may be changed during the run).
        sac: SAC hyper-parameters.
        learn: how SAC learns through the filter (reward scale, stored transitions, warm-up).
        use_filter: train through the CLF-QP filter (SAC-CLF); ``False`` is plain SAC.
        store_action: what the replay buffer holds, ``"applied"`` (the filter's output, the
            paper's Algorithm 1), ``"proposed"`` (the policy's sample, SB3's default), or
            ``"both"``: the applied transition, and when the filter changed the action also the
            proposed one with the reward lowered by ``learn.proposal_penalty`` times the change.
        seed: seed of torch, numpy and the environment. [0, 2**31 - 1].
        total_steps: environment steps of the run. [1, 10**10].
        eval_interval: environment steps between evaluations during training; 0 turns them off.
        eval_episodes: episodes per evaluation (also the final evaluation). [1, 10_000].
        checkpoint_interval: environment steps between checkpoints; 0 checkpoints only at the end.
        telemetry_decimate: keep every n-th step in the telemetry stream. [1, 1_000_000].
        trace_decimate: write every n-th step to ``steps.jsonl``. [1, 1_000_000].
        save_replay_buffer: put the replay buffer in checkpoints (exact resume; large files).
        final_eval: evaluate the policy (with and without the filter) and LQR at the end.
    """

    env: EnvConfig = field(default_factory=EnvConfig)
    clf: ClfConfig = field(default_factory=ClfConfig)
    filter: FilterParams = field(default_factory=FilterParams)
    sac: SacConfig = field(default_factory=SacConfig)
    learn: LearnConfig = field(default_factory=LearnConfig)
    use_filter: bool = True
    store_action: str = "both"
    seed: int = 0
    total_steps: int = 20_000
    eval_interval: int = 0
    eval_episodes: int = 5
    checkpoint_interval: int = 10_000
    telemetry_decimate: int = 1
    trace_decimate: int = 10
    save_replay_buffer: bool = True
    final_eval: bool = True

    def __post_init__(self) -> None:
        for name, cls in (("env", EnvConfig), ("clf", ClfConfig), ("filter", FilterParams), ("sac", SacConfig),
                          ("learn", LearnConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}")
        for name in ("use_filter", "save_replay_buffer", "final_eval"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")
        check_choice("store_action", self.store_action, STORE_ACTIONS)
        _set(self, "seed", check_int("seed", self.seed, low=0, high=2**31 - 1))
        _set(self, "total_steps", check_int("total_steps", self.total_steps, low=1, high=10**10))
        _set(self, "eval_interval", check_int("eval_interval", self.eval_interval, low=0))
        _set(self, "eval_episodes", check_int("eval_episodes", self.eval_episodes, low=1, high=10_000))
        _set(self, "checkpoint_interval", check_int("checkpoint_interval", self.checkpoint_interval, low=0))
        _set(self, "telemetry_decimate", check_int("telemetry_decimate", self.telemetry_decimate, low=1,
                                                   high=1_000_000))
        _set(self, "trace_decimate", check_int("trace_decimate", self.trace_decimate, low=1, high=1_000_000))

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, prefix: str = "") -> RunConfig:
        """As :meth:`_Config.from_dict`; a complete configuration written before ``learn`` existed
        (a run's ``config.json``: ``sac`` and ``store_action`` but no ``learn``) gets
        :data:`LEGACY_LEARN` and the raw observation, the mechanisms of the time, so that it
        resumes as it ran, and one without ``sac.fast_update`` keeps SB3's update, the only one then.
        A partial configuration gets its system's value (:meth:`for_env`) of
        each of :data:`SYSTEM_LEARN_FIELDS` it leaves out."""
        written_before = isinstance(data, dict) and "learn" not in data and "store_action" in data and "sac" in data
        if isinstance(data, dict) and not prefix and "store_action" in data and isinstance(data.get("sac"), dict) \
                and "fast_update" not in data["sac"]:  # a run's configuration from before the field: SB3's update
            data = {**data, "sac": {**data["sac"], "fast_update": False}}
        if written_before and not prefix:
            data = {**data, "learn": LEGACY_LEARN.to_dict()}
            if isinstance(data.get("env"), dict) and "canonical_obs" not in data["env"]:
                data["env"] = {**data["env"], "canonical_obs": False}
        elif isinstance(data, dict) and not prefix and isinstance(learn := data.get("learn") or {}, dict) \
                and not set(SYSTEM_LEARN_FIELDS) <= set(learn):
            env = data.get("env") if isinstance(data.get("env"), dict) else {}
            try:
                system = cls.for_env(env.get("name", EnvConfig.name)).learn
            except ConfigError:
                system = None  # an unknown system: super() reports it
            if system is not None:
                data = {**data, "learn": {**{k: getattr(system, k) for k in SYSTEM_LEARN_FIELDS}, **learn}}
        return super().from_dict(data, prefix=prefix)

    @classmethod
    def for_env(cls, name: str, **changes: Any) -> RunConfig:
        """A default run on ``name`` with the system's own horizon (200 NCT, 400 satellite steps).

        ``learn.filter_aware`` is on for systems with more than one input only: with one input
        the projected action has no gradient wherever the constraint is active (it sits on the
        boundary whatever the proposal), so the filter-aware critics add no direction to the
        actor's update, and on NCT they learned worse (``benchmarks/results/learning.md``).
        For the same systems ``learn.proposal_penalty`` is 5 instead of 10: there it only prices the
        second stored transition, and on NCT a 5,000-step budget ended at J_total / J* 1.06 with
        c = 5 against 1.15 with c = 10 (5 seeds, ``benchmarks/results/learning_nct5k.md``)."""
        from sacclf_core.systems import system_class

        system = system_class(name, what="env.name")
        env = EnvConfig(name=name, horizon=system.default_horizon, dt=system.default_dt)
        one_input = getattr(system, "m", None) == 1
        penalty = 5.0 if one_input else 10.0
        changes.setdefault("learn", LearnConfig(filter_aware=not one_input, proposal_penalty=penalty))
        return cls(env=env, **changes)

    @classmethod
    def preset(cls, name: str, env: str, **changes: Any) -> RunConfig:
        """A run on ``env`` under a named preset.

        ``"default"`` is :meth:`for_env`. ``"paper"`` is the paper's setup: its QP (the
        continuous CLF condition) and SAC as the paper trained it, with every mechanism of
        :class:`LearnConfig` off (rewards unscaled, the applied action stored, uniform warm-up)
        and the raw quaternion observed, and SB3's SAC hyper-parameters.

        Raises:
            ConfigError: unknown preset or environment.
        """
        check_choice("preset", name, PRESETS)
        base = cls.for_env(env, **changes)
        return base.with_overrides(PAPER_OVERRIDES) if name == "paper" else base

    def with_overrides(self, assignments: Sequence[str]) -> RunConfig:
        """A copy with dotted ``key=value`` assignments applied and validated.

        Values are read as JSON where they parse (``0.3``, ``true``, ``[64, 64]``, ``null``), a
        comma list of numbers as a list (``64,64``), and as a plain string otherwise (``nct``).

        Example:
            >>> RunConfig().with_overrides(["filter.eta0=0.3", "sac.net_arch=32,32"]).filter.eta0
            0.3

        Raises:
            ConfigError: malformed assignment, unknown key, or a value outside its range.
        """
        data = self.to_dict()
        for item in assignments:
            if not isinstance(item, str) or "=" not in item:
                raise ConfigError(f"override must look like key=value (e.g. filter.eta0=0.3), got {item!r}")
            key, _, text = item.partition("=")
            key = key.strip()
            node = data
            parts = key.split(".")
            for depth, part in enumerate(parts):
                if not isinstance(node, dict) or part not in node:
                    where = ".".join(parts[:depth])
                    allowed = ", ".join((f"{where}." if where else "") + k for k in node) if isinstance(node, dict) \
                        else "(none: it is a value)"
                    raise ConfigError(f"unknown config key {key!r}; allowed at this level: {allowed}")
                if depth < len(parts) - 1:
                    node = node[part]
            if isinstance(node[parts[-1]], dict):
                raise ConfigError(f"config key {key!r} is a section; set one of its fields, e.g. {key}.<name>=...")
            node[parts[-1]] = _parse_value(text.strip())
            try:
                type(self).from_dict(data)
            except ConfigError as e:
                raise ConfigError(f"{item}: {e}") from None
        return type(self).from_dict(data)


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        pass
    if "," in text:
        try:
            return [json.loads(p) for p in text.split(",")]
        except json.JSONDecodeError:
            pass
    return text


def _set(obj: object, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


#: The learning mechanisms of a configuration file written before :class:`LearnConfig` existed: all off.
LEGACY_LEARN = LearnConfig(reward_scale=1.0, warmup="uniform", filter_aware=False, select_every=0)

#: Fields added after run keys were first written, with the value at which they change nothing:
#: :func:`key_view` leaves them out there, so that a run's key (and its committed summary) stays
#: valid across the addition.
NEUTRAL_LATE_FIELDS: dict[tuple[str, str], Any] = {
    ("learn", "lr_decay"): 0.0,
    ("learn", "constraint_input"): True,
    ("learn", "select_every"): 0,
    ("learn", "select_episodes"): 5,
    ("sac", "n_envs"): 1,  # one environment, the only setting before the field existed
    ("sac", "fast_update"): False,  # SB3's own update, the only one before the field existed
    ("filter", "model"): "nominal",  # the nominal model, the only one before the learned model existed
    ("filter", "mismatch_bound"): None,
}

#: The learned model's settings, which act on nothing with the nominal model.
MODEL_FIELDS = ("kappa", "memory")


#: The fields of ``learn`` that :meth:`RunConfig.for_env` sets per system.
SYSTEM_LEARN_FIELDS = ("filter_aware", "proposal_penalty")

#: The proposal penalty every run was keyed at before it became a per-system default: where the
#: penalty acts on nothing, :func:`key_view` keys it at this value.
_INERT_PENALTY = 10.0


def inert_fields_keyed(config: dict[str, Any]) -> dict[str, Any]:
    """``config`` (a :meth:`RunConfig.to_dict`) with the ``learn`` fields that change nothing at the
    value runs are keyed at: ``proposal_penalty`` at 10 without a filter that can correct the
    action, or without a proposal transition to price and filter-aware critics to weigh;
    ``constraint_input`` at its neutral true without the filter-aware update (no network sees the
    condition); ``filter.model`` as nominal, without its settings, where no model learns (the
    nominal model, or plain SAC). Runs that differ only there are one run."""
    learn = config.get("learn")
    if not isinstance(learn, dict):
        return config
    use_filter, aware = bool(config.get("use_filter", True)), bool(learn.get("filter_aware", False))
    keyed = dict(learn)
    if "proposal_penalty" in keyed and not (use_filter and (config.get("store_action") == "both" or aware)):
        keyed["proposal_penalty"] = _INERT_PENALTY
    if "constraint_input" in keyed and not (use_filter and aware):
        keyed["constraint_input"] = NEUTRAL_LATE_FIELDS[("learn", "constraint_input")]
    out = config if keyed == learn else {**config, "learn": keyed}
    flt = out.get("filter")
    if isinstance(flt, dict) and "model" in flt and (flt.get("model") == "nominal" or not use_filter):
        # no model learns: the nominal model, or plain SAC's monitor (which never observes a step)
        nominal = {k: v for k, v in flt.items() if k not in MODEL_FIELDS}
        nominal["model"] = NEUTRAL_LATE_FIELDS[("filter", "model")]
        out = {**out, "filter": nominal}
    return out


def key_view(config: dict[str, Any]) -> dict[str, Any]:
    """``config`` (a :meth:`RunConfig.to_dict`) as run keys hash it: its inert fields at their keyed
    value (:func:`inert_fields_keyed`: ``learn.proposal_penalty`` at 10 where it acts on nothing,
    ``learn.constraint_input`` true without the filter-aware update), then without the
    :data:`NEUTRAL_LATE_FIELDS` at their neutral value and without ``learn.select_episodes`` where
    policy selection is off: fields that change nothing there do not re-key a run."""
    out = dict(inert_fields_keyed(config))
    learn = out.get("learn")
    inert = {("learn", "select_episodes")} if isinstance(learn, dict) and learn.get("select_every", 0) == 0 else set()
    for (section, name), neutral in NEUTRAL_LATE_FIELDS.items():
        part = out.get(section)
        if isinstance(part, dict) and name in part and (part[name] == neutral or (section, name) in inert):
            out[section] = {k: v for k, v in part.items() if k != name}
    return out


#: What ``RunConfig.preset("paper")`` sets on top of the defaults.
PAPER_OVERRIDES = (
    "filter.condition=continuous",
    "filter.model=nominal",
    "store_action=applied",
    "learn.reward_scale=1",
    "learn.warmup=uniform",
    "learn.filter_aware=false",
    "learn.lr_decay=0",
    "learn.select_every=0",
    "env.canonical_obs=false",
    "sac.learning_rate=0.0003",
    "sac.learning_starts=1000",
    "sac.gamma=0.99",
    "sac.batch_size=256",
    "sac.tau=0.005",
    "sac.ent_coef=auto",
    "sac.target_entropy=auto",
    "sac.net_arch=[64,64]",
    "sac.gradient_steps=1",
)


__all__ = [
    "BACKENDS",
    "CLF_METHODS",
    "CONDITIONS",
    "ENV_NAMES",
    "MODELS",
    "MODEL_FIELDS",
    "NEUTRAL_LATE_FIELDS",
    "PAPER_OVERRIDES",
    "PREDICTORS",
    "PRESETS",
    "STORE_ACTIONS",
    "SYSTEM_LEARN_FIELDS",
    "WARMUPS",
    "ClfConfig",
    "EnvConfig",
    "FilterParams",
    "LearnConfig",
    "RunConfig",
    "SacConfig",
    "field",
    "inert_fields_keyed",
    "key_view",
]
