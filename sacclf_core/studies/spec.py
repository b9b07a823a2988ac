"""What each study runs: profiles, variants and the run specifications built from them.

A *study* is a list of :class:`RunSpec` (one per variant, environment and seed). A run spec
resolves, with a :class:`Profile`, to a :class:`~sacclf_core.config.RunConfig`; runs whose
resolved configurations are equal share one key (:func:`run_key`) and are run once, however many
studies list them.

The paper's hyper-parameter tables, with docs/ARCHITECTURE.md decision 4 applied (in Table 2's
satellite rows and in Table 3 the labels are swapped in the paper: *adaptive* means
``omega_eta > 0`` and *dampened* means ``beta > 0``):

=========  ==========================  ========  ===========  =====
study      variant                     eta0      omega_eta    beta
=========  ==========================  ========  ===========  =====
clf-design LQR CLF / unit CLF          0.1       0            0
adaptive   NCT strict / slight         0.1/0.01  0 or 0.01    0
adaptive   satellite strict / slight   0.3/0.03  0 or 0.01    0
smoothing  without / with dampening    0.1       0            0 / 1
=========  ==========================  ========  ===========  =====

``K_eps = 1e8`` everywhere. The three paper studies use the paper's QP, the *continuous* CLF
condition ``Vdot(x, u) <= -eta V`` at the start of each step (``filter.condition=continuous``);
the safety study runs SAC-CLF with it and, where :class:`~sacclf_core.config.FilterParams` has
the field, with the *sampled* condition (V decreases over the whole step), the project default.

The paper does not say which model bias the adaptive study uses; we use :data:`ADAPTIVE_BIAS`
(NCT ``"drift"``, satellite ``"both"``; see :mod:`sacclf_core.systems.nct` and
:mod:`sacclf_core.systems.satellite`). The adaptive and safety
studies also evaluate untrained baselines (LQR, and the CLF-QP filter on a zero reference, which
shows what the filter alone does under each setting).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

from sacclf_core.errors import ConfigError
from sacclf_core.validation import check_choice, check_int

STUDY_NAMES = ("clf-design", "adaptive", "smoothing", "safety")
PROFILE_NAMES = ("quick", "paper")
ENVS = ("nct", "satellite")

#: Model-bias preset of the adaptive study, per system: NCT an unmodelled destabilising drift,
#: the satellite a wrong inertia plus a constant disturbance torque.
ADAPTIVE_BIAS = {"nct": "drift", "satellite": "both"}
#: A fast adaptation (omega_eta in 1/s) evaluated, besides the paper's 0.01, on the untrained
#: CLF-QP baseline of the adaptive study: 0.01 1/s is a 100 s time constant against 10-20 s episodes.
FAST_OMEGA = 1.0


@dataclass(frozen=True)
class Profile:
    """How long and how big the runs of a study are.

    Attributes:
        name: ``"quick"`` or ``"paper"``.
        total_steps: environment steps of training per system.
        horizon: episode length in steps per system (``None``: the environment's default).
        net_arch: hidden layer sizes of actor and critics.
        learning_starts: random-action steps before the first gradient update.
        eval_interval: training steps between evaluations of the deterministic policy.
        eval_episodes: episodes per evaluation during training.
        final_eval_episodes: episodes of the final evaluation (fixed start states per system).
        seeds: default number of seeds.
        sac: further ``sac.*`` overrides (``"sac.learning_rate=0.001"``).
    """

    name: str
    total_steps: dict[str, int]
    horizon: dict[str, int | None]
    net_arch: tuple[int, ...]
    learning_starts: int
    eval_interval: dict[str, int]
    eval_episodes: int
    final_eval_episodes: int
    seeds: int
    sac: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        check_choice("profile", self.name, PROFILE_NAMES)
        for env in ENVS:
            check_int(f"total_steps[{env}]", self.total_steps[env], low=1)
            check_int(f"eval_interval[{env}]", self.eval_interval[env], low=1)
        check_int("learning_starts", self.learning_starts, low=0)
        check_int("eval_episodes", self.eval_episodes, low=1)
        check_int("final_eval_episodes", self.final_eval_episodes, low=1)
        check_int("seeds", self.seeds, low=1, high=100)


PROFILES: dict[str, Profile] = {
    # End to end in a few CPU minutes: tiny nets, a few hundred steps, short episodes.
    "quick": Profile(
        name="quick",
        total_steps={"nct": 300, "satellite": 300},
        horizon={"nct": 100, "satellite": 100},
        net_arch=(16, 16),
        learning_starts=100,
        eval_interval={"nct": 150, "satellite": 150},
        eval_episodes=1,
        final_eval_episodes=2,
        seeds=1,
    ),
    # Sized to finish on a shared 2-core machine with 2 workers; see docs/RESULTS.md for the
    # learning curves that chose these numbers.
    "paper": Profile(
        name="paper",
        total_steps={"nct": 8_000, "satellite": 4_000},
        horizon={"nct": None, "satellite": None},
        net_arch=(64, 64),
        learning_starts=500,
        eval_interval={"nct": 1_000, "satellite": 1_000},
        eval_episodes=2,
        final_eval_episodes=5,
        seeds=3,
        sac=("sac.learning_rate=0.001", "sac.batch_size=256"),
    ),
}


def get_profile(name: str) -> Profile:
    """The profile called ``name``.

    Raises:
        ConfigError: unknown name.
    """
    check_choice("profile", name, PROFILE_NAMES)
    return PROFILES[name]


@dataclass(frozen=True)
class RunSpec:
    """One training run of a study, before the profile resolves it.

    Attributes:
        study: the study that lists it.
        env: ``"nct"``, ``"satellite"`` or a user's system (registered name or import path).
        variant: the label of its row in tables and its line in figures.
        seed: training seed.
        overrides: dotted ``key=value`` overrides on top of the profile's base configuration.
        use_filter: train through the CLF-QP filter (``False``: plain SAC).
    """

    study: str
    env: str
    variant: str
    seed: int
    overrides: tuple[str, ...] = ()
    use_filter: bool = True


@dataclass(frozen=True)
class BaselineSpec:
    """A controller evaluated without training (LQR, CLF-QP on a zero reference)."""

    study: str
    env: str
    variant: str
    controller: str  # "lqr" | "clf-qp"
    overrides: tuple[str, ...] = ()


@dataclass(frozen=True)
class Study:
    """A study: its runs, its baselines and the variants in display order."""

    name: str
    title: str
    runs: tuple[RunSpec, ...]
    baselines: tuple[BaselineSpec, ...] = ()
    variants: dict[str, tuple[str, ...]] = field(default_factory=dict)  # env -> labels in order


def _filter(eta0: float, omega: float = 0.0, beta: float = 0.0, condition: str = "continuous") -> tuple[str, ...]:
    """Filter overrides; ``condition`` (continuous = the paper's QP) only where FilterParams has it."""
    out = (f"filter.eta0={eta0}", f"filter.omega_eta={omega}", "filter.k_eps=100000000.0", f"filter.beta={beta}")
    return (*out, f"filter.condition={condition}") if filter_has_condition() else out


def _variants_clf_design(env: str) -> list[tuple[str, tuple[str, ...], bool]]:
    return [
        ("LQR CLF", ("clf.method=lqr", *_filter(0.1)), True),
        ("unit CLF", ("clf.method=unit", *_filter(0.1)), True),
    ]


def adaptive_bias(env: str) -> str:
    """The model-bias preset of the adaptive study on ``env``: :data:`ADAPTIVE_BIAS` for the
    built-in systems, a user's system's first preset other than ``"none"``.

    Raises:
        ConfigError: the system has no bias preset (the adaptive study is about model bias).
    """
    if env in ADAPTIVE_BIAS:
        return ADAPTIVE_BIAS[env]
    from sacclf_core.systems import system_class

    presets = [b for b in system_class(env, what="env").bias_presets if b != "none"]
    if not presets:
        raise ConfigError(f"the adaptive study needs a model-bias preset, and system {env!r} has only 'none'; "
                          f"give the system bias_presets and a bias(x, u), or leave the adaptive study out")
    return presets[0]


def _variants_adaptive(env: str) -> list[tuple[str, tuple[str, ...], bool]]:
    strict, slight = (0.1, 0.01) if env == "nct" else (0.3, 0.03)
    bias = f"env.bias={adaptive_bias(env)}"
    out = []
    for level, eta0 in (("strict", strict), ("slight", slight)):
        for kind, omega in (("constant", 0.0), ("adaptive", 0.01)):
            out.append((f"{level}, {kind}", (bias, "clf.method=lqr", *_filter(eta0, omega)), True))
    return out


def _baselines_adaptive(env: str) -> list[tuple[str, str, tuple[str, ...]]]:
    """The CLF-QP on a zero reference under each adaptive-study setting, and with fast adaptation."""
    strict, slight = (0.1, 0.01) if env == "nct" else (0.3, 0.03)
    bias = f"env.bias={adaptive_bias(env)}"
    out = []
    for level, eta0 in (("strict", strict), ("slight", slight)):
        for kind, omega in (("constant", 0.0), ("adaptive", 0.01), (f"omega_eta={FAST_OMEGA:g}", FAST_OMEGA)):
            out.append((f"CLF-QP (zero ref.), {level}, {kind}", "clf-qp",
                        (bias, "clf.method=lqr", *_filter(eta0, omega))))
    out.append(("LQR", "lqr", (bias, "clf.method=lqr", *_filter(strict))))
    return out


def _baselines_safety(env: str) -> list[tuple[str, str, tuple[str, ...]]]:
    base = ("clf.method=lqr", *_filter(0.1))
    out = [("LQR", "lqr", base), ("CLF-QP (zero ref.)", "clf-qp", base)]
    if filter_has_condition():
        out.append(("CLF-QP (zero ref., sampled)", "clf-qp", ("clf.method=lqr", *_filter(0.1, condition="sampled"))))
    return out


def _variants_smoothing(env: str) -> list[tuple[str, tuple[str, ...], bool]]:
    return [
        ("without dampening", ("clf.method=lqr", *_filter(0.1, beta=0.0)), True),
        ("with dampening", ("clf.method=lqr", *_filter(0.1, beta=1.0)), True),
    ]


def filter_has_condition() -> bool:
    """Whether :class:`FilterParams` has the ``condition`` field (continuous / sampled CLF test)."""
    from sacclf_core.config import FilterParams

    return "condition" in {f.name for f in dataclasses.fields(FilterParams)}


def _variants_safety(env: str) -> list[tuple[str, tuple[str, ...], bool]]:
    base = ("clf.method=lqr", *_filter(0.1))
    out = [("SAC-CLF (continuous)", base, True)]
    if filter_has_condition():
        out.append(("SAC-CLF (sampled)", ("clf.method=lqr", *_filter(0.1, condition="sampled")), True))
    out.append(("plain SAC", base, False))
    return out


_BUILDERS = {
    "clf-design": ("LQR-designed CLF vs unit-matrix CLF (Table 1)", _variants_clf_design, None),
    "adaptive": ("Constant vs adaptive constraint rate under model bias (Table 2)", _variants_adaptive,
                 _baselines_adaptive),
    "smoothing": ("With vs without the vibration-dampening term (Table 3)", _variants_smoothing, None),
    "safety": ("Safety during learning: SAC-CLF vs plain SAC vs LQR and CLF-QP", _variants_safety,
               _baselines_safety),
}


def build_study(name: str, seeds: int, envs: tuple[str, ...] = ENVS) -> Study:
    """The run specifications of study ``name`` for ``seeds`` seeds (0 .. seeds-1) on ``envs``
    (default both built-in systems; a user's system by its name or import path).

    Raises:
        ConfigError: unknown study or system, bad seed count.
    """
    check_choice("study", name, STUDY_NAMES)
    check_int("seeds", seeds, low=1, high=100)
    envs = check_envs(envs)
    title, builder, base_builder = _BUILDERS[name]
    runs: list[RunSpec] = []
    variants: dict[str, tuple[str, ...]] = {}
    baselines: list[BaselineSpec] = []
    for env in envs:
        vs = builder(env)
        labels = [v[0] for v in vs]
        for label, overrides, use_filter in vs:
            runs += [RunSpec(name, env, label, s, overrides, use_filter) for s in range(seeds)]
        for label, ctrl, overrides in base_builder(env) if base_builder else ():
            baselines.append(BaselineSpec(name, env, label, ctrl, overrides))
            labels.append(label)
        variants[env] = tuple(labels)
    return Study(name=name, title=title, runs=tuple(runs), baselines=tuple(baselines), variants=variants)


# ------------------------------------------------------------------------- resolution
#: Run-record settings every study run uses: one checkpoint at the end, no replay buffer on disk,
#: every step in ``steps.jsonl`` (exact violation counts), and no runner-side final evaluation (the
#: study evaluates every run and baseline from the same start states itself).
STUDY_RUN_SETTINGS = ("checkpoint_interval=0", "save_replay_buffer=false", "trace_decimate=1", "final_eval=false")


def check_envs(envs: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """``envs`` as a tuple of distinct known systems (built-in, registered or import paths).

    Raises:
        ConfigError: empty, repeated or unknown.
    """
    from sacclf_core.systems import system_class

    envs = tuple(envs)
    if not envs:
        raise ConfigError("a study needs at least one system (env)")
    if len(set(envs)) != len(envs):
        raise ConfigError(f"each system may be listed once, got {list(envs)}")
    for env in envs:
        system_class(env, what="env")
    return envs


def profile_overrides(profile: Profile, env: str) -> list[str]:
    """The profile's overrides for system ``env`` (steps, horizon, nets, evaluation); a user's
    system runs the NCT sizes (steps, evaluation interval) with its own horizon."""
    sized = env if env in profile.total_steps else "nct"
    out = [
        f"total_steps={profile.total_steps[sized]}",
        f"eval_interval={profile.eval_interval[sized]}",
        f"eval_episodes={profile.eval_episodes}",
        f"sac.net_arch={list(profile.net_arch)}",
        f"sac.learning_starts={profile.learning_starts}",
        *profile.sac,
    ]
    h = profile.horizon.get(env)
    if h is not None:
        out.append(f"env.horizon={h}")
    return out


def resolve(spec: RunSpec, profile: Profile) -> Any:
    """The :class:`~sacclf_core.config.RunConfig` of ``spec`` under ``profile``."""
    from sacclf_core.config import RunConfig

    return RunConfig.for_env(spec.env).with_overrides([
        *profile_overrides(profile, spec.env), *spec.overrides, *STUDY_RUN_SETTINGS,
        f"seed={spec.seed}", f"use_filter={json.dumps(spec.use_filter)}",
    ])


def config_key(config_dict: dict[str, Any]) -> str:
    """A short, stable hash of a resolved configuration (its sorted JSON)."""
    blob = json.dumps(config_dict, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def run_key(spec: RunSpec, profile: Profile) -> str:
    """The dedup key of ``spec`` under ``profile``: runs with equal keys are run once."""
    from sacclf_core.config import key_view

    return config_key(key_view(resolve(spec, profile).to_dict()))


def check_study_name(name: str) -> tuple[str, ...]:
    """``"all"`` or one study name -> the tuple of study names to run."""
    if name == "all":
        return STUDY_NAMES
    if name not in STUDY_NAMES:
        raise ConfigError(f"study must be one of {', '.join(map(repr, (*STUDY_NAMES, 'all')))}, got {name!r}")
    return (name,)
