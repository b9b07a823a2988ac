"""What each study runs: profiles, configurations, variants and the run specifications built from them.

A *study* is a list of :class:`RunSpec` (one per variant, configuration, environment and seed); a
run spec resolves with a :class:`Profile` to a :class:`~sacclf_core.config.RunConfig`, and runs with
equal resolved configurations share one key (:func:`run_key`) and run once. Every trained variant
exists in the configurations ``paper`` (``RunConfig.preset("paper")``) and ``ours``
(``RunConfig.for_env``: the learned mismatch model), the adaptive study's in ``nominal`` too (ours
with the nominal model), all with the paper's filter tables (decision 4 of docs/ARCHITECTURE.md
applied). The tables, the biases and the adaptation rates: docs/design-notes.md#sacclf_core.studies.spec.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

from sacclf_core.errors import ConfigError
from sacclf_core.validation import check_choice, check_int

STUDY_NAMES = ("clf-design", "adaptive", "smoothing", "safety")
PROFILE_NAMES = ("quick", "paper")
ENVS = ("nct", "satellite")
#: The configurations of the studies (see the module's docstring): every trained variant runs in
#: the MAIN_CONFIGS; the adaptive study's, about model bias, in ``nominal`` too.
CONFIGS = ("paper", "ours", "nominal")
MAIN_CONFIGS = ("paper", "ours")
#: The CLF condition each configuration's filter enforces.
CONDITION = {"paper": "continuous", "ours": "sampled", "nominal": "sampled"}
#: What each configuration sets on top of its base (``RunConfig.preset("paper")`` for ``paper``,
#: ``RunConfig.for_env`` for the others), before the profile and the variant.
CONFIG_OVERRIDES: dict[str, tuple[str, ...]] = {"paper": (), "ours": (), "nominal": ("filter.model=nominal",)}

#: Model-bias preset of the adaptive study, per system: NCT an unmodelled destabilising drift,
#: the satellite a wrong inertia plus a constant disturbance torque.
ADAPTIVE_BIAS = {"nct": "drift", "satellite": "both"}
#: The paper's adaptation rate omega_eta (1/s): a 100 s time constant against 10-20 s episodes.
PAPER_OMEGA = 0.01
#: A fast adaptation rate (1/s), a 1 s time constant, run beside the paper's in the adaptive study
#: (trained variants and the untrained CLF-QP baseline).
FAST_OMEGA = 1.0


@dataclass(frozen=True)
class Profile:
    """How long and how big the runs of a study are.

    Attributes:
        name: ``"quick"`` or ``"paper"``.
        total_steps: environment steps of training per system.
        horizon: episode length in steps per system (``None``: the environment's default).
        net_arch: hidden layer sizes of actor and critics (``None``: the configuration's own).
        learning_starts: random-action steps before the first gradient update (``None``: the
            configuration's own).
        eval_interval: training steps between evaluations of the deterministic policy.
        eval_episodes: episodes per evaluation during training (the first shared start states).
        final_eval_episodes: episodes of the final evaluation (fixed start states per system).
        seeds: default number of seeds.
        sac: further ``sac.*`` overrides (``"sac.learning_rate=0.001"``), in both configurations.
    """

    name: str
    total_steps: dict[str, int]
    horizon: dict[str, int | None]
    net_arch: tuple[int, ...] | None
    learning_starts: int | None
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
        if self.learning_starts is not None:
            check_int("learning_starts", self.learning_starts, low=0)
        check_int("eval_episodes", self.eval_episodes, low=1)
        check_int("final_eval_episodes", self.final_eval_episodes, low=self.eval_episodes)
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
    # 5 seeds of every trained variant in both configurations, sized to finish in about 2 hours on
    # 2 quiet workers: the estimate and the learning curves behind these budgets are in
    # sacclf_core/studies/budget.py and on the page (docs/RESULTS.md, "How these results were made").
    # Evaluation as in benchmarks/learning_bench.py (5 shared starts every 500 steps), so that
    # "steps to 1.2 J_LQR" has its resolution.
    "paper": Profile(
        name="paper",
        total_steps={"nct": 5_000, "satellite": 5_000},
        horizon={"nct": None, "satellite": None},
        net_arch=None,
        learning_starts=None,
        eval_interval={"nct": 500, "satellite": 500},
        eval_episodes=5,
        final_eval_episodes=10,
        seeds=5,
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
        variant: the label of its row in tables and its line in figures (configuration included).
        seed: training seed.
        overrides: dotted ``key=value`` overrides on top of the configuration and the profile.
        use_filter: train through the CLF-QP filter (``False``: plain SAC).
        config: one of :data:`CONFIGS`: ``"ours"`` (:meth:`RunConfig.for_env`), ``"nominal"`` (the
            same with the nominal model) or ``"paper"`` (``RunConfig.preset("paper")``).
        role: the variant without its configuration (``"LQR CLF"``), what the verdicts compare.
    """

    study: str
    env: str
    variant: str
    seed: int
    overrides: tuple[str, ...] = ()
    use_filter: bool = True
    config: str = "ours"
    role: str = ""


@dataclass(frozen=True)
class BaselineSpec:
    """A controller evaluated without training (LQR, CLF-QP on a zero reference)."""

    study: str
    env: str
    variant: str
    controller: str  # "lqr" | "clf-qp"
    overrides: tuple[str, ...] = ()
    config: str = "ours"
    role: str = ""


@dataclass(frozen=True)
class Study:
    """A study: its runs, its baselines and the variants in display order.

    ``roles`` maps each variant label to its (configuration, role) pair.
    """

    name: str
    title: str
    runs: tuple[RunSpec, ...]
    baselines: tuple[BaselineSpec, ...] = ()
    variants: dict[str, tuple[str, ...]] = field(default_factory=dict)  # env -> labels in order
    roles: dict[str, tuple[str, str]] = field(default_factory=dict)  # label -> (config, role)


def variant_label(role: str, config: str | None) -> str:
    """A table row's label: ``"LQR CLF (paper)"``; ``config=None`` for controllers of no configuration."""
    return role if config is None else f"{role} ({config})"


#: A variant of a study: (role, overrides, use_filter, configurations it runs in).
Variant = tuple[str, tuple[str, ...], bool, tuple[str, ...]]
#: A baseline of a study: (role, controller, overrides, configurations; ``()``: one, unlabelled).
Baseline = tuple[str, str, tuple[str, ...], tuple[str, ...]]


def filter_overrides(eta0: float, omega: float = 0.0, beta: float = 0.0) -> tuple[str, ...]:
    """Filter overrides of the paper's tables (the condition comes from the configuration)."""
    return (f"filter.eta0={eta0}", f"filter.omega_eta={omega}", "filter.k_eps=100000000.0", f"filter.beta={beta}")


def _variants_clf_design(env: str) -> list[Variant]:
    return [
        ("LQR CLF", ("clf.method=lqr", *filter_overrides(0.1)), True, MAIN_CONFIGS),
        ("unit CLF", ("clf.method=unit", *filter_overrides(0.1)), True, MAIN_CONFIGS),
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


def adaptive_role(level: str, omega: float) -> str:
    """The adaptive study's role label: ``"strict, constant"``, ``"slight, omega_eta=0.01"``."""
    return f"{level}, constant" if omega == 0 else f"{level}, omega_eta={omega:g}"


def adaptive_settings(env: str) -> list[tuple[str, float, float]]:
    """(level, eta0, omega_eta) of every adaptive-study setting on ``env``, in display order."""
    strict, slight = (0.1, 0.01) if env == "nct" else (0.3, 0.03)
    return [(level, eta0, omega) for level, eta0 in (("strict", strict), ("slight", slight))
            for omega in (0.0, PAPER_OMEGA, FAST_OMEGA)]


def _variants_adaptive(env: str) -> list[Variant]:
    bias = f"env.bias={adaptive_bias(env)}"
    return [(adaptive_role(level, omega), (bias, "clf.method=lqr", *filter_overrides(eta0, omega)), True, CONFIGS)
            for level, eta0, omega in adaptive_settings(env)]


def _baselines_adaptive(env: str) -> list[Baseline]:
    """The CLF-QP on a zero reference under each adaptive-study setting and configuration, and LQR."""
    bias = f"env.bias={adaptive_bias(env)}"
    out: list[Baseline] = [(f"CLF-QP (zero ref.), {adaptive_role(level, omega)}", "clf-qp",
                            (bias, "clf.method=lqr", *filter_overrides(eta0, omega)), CONFIGS)
                           for level, eta0, omega in adaptive_settings(env)]
    strict = adaptive_settings(env)[0][1]
    out.append(("LQR", "lqr", (bias, "clf.method=lqr", *filter_overrides(strict)), ()))
    return out


def _baselines_safety(env: str) -> list[Baseline]:
    base = ("clf.method=lqr", *filter_overrides(0.1))
    return [("LQR", "lqr", base, ()), ("CLF-QP (zero ref.)", "clf-qp", base, MAIN_CONFIGS)]


def _variants_smoothing(env: str) -> list[Variant]:
    return [
        ("without dampening", ("clf.method=lqr", *filter_overrides(0.1, beta=0.0)), True, MAIN_CONFIGS),
        ("with dampening", ("clf.method=lqr", *filter_overrides(0.1, beta=1.0)), True, MAIN_CONFIGS),
    ]


def _variants_safety(env: str) -> list[Variant]:
    base = ("clf.method=lqr", *filter_overrides(0.1))
    return [("SAC-CLF", base, True, MAIN_CONFIGS), ("plain SAC", base, False, ("ours",))]  # plain SAC learns no model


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
    (default both built-in systems; a user's system by its name or import path), every trained
    variant in each of its configurations.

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
    roles: dict[str, tuple[str, str]] = {}
    for env in envs:
        labels: list[str] = []
        for config in CONFIGS:
            for role, overrides, use_filter, configs in builder(env):
                if config in configs:
                    label = variant_label(role, config)
                    runs += [RunSpec(name, env, label, s, (*overrides, f"filter.condition={CONDITION[config]}"),
                                     use_filter, config, role) for s in range(seeds)]
                    labels.append(label)
                    roles[label] = (config, role)
        for role, ctrl, overrides, configs in base_builder(env) if base_builder else ():
            for config in configs or ("ours",):
                label = variant_label(role, config if configs else None)
                baselines.append(BaselineSpec(name, env, label, ctrl,
                                              (*overrides, f"filter.condition={CONDITION[config]}"), config, role))
                labels.append(label)
                roles[label] = (config if configs else "", role)
        variants[env] = tuple(labels)
    return Study(name=name, title=title, runs=tuple(runs), baselines=tuple(baselines), variants=variants,
                 roles=roles)


# ------------------------------------------------------------------------- resolution
#: Run-record settings every study run uses: one checkpoint at the end, no replay buffer on disk,
#: every step in ``steps.jsonl`` (exact violation counts), and no runner-side final evaluation (the
#: study evaluates every run and baseline from the same start states itself); and SB3's own update,
#: with which the committed results were produced (the fused update, the default elsewhere, is the
#: same mathematics to float rounding, so a different run).
STUDY_RUN_SETTINGS = ("checkpoint_interval=0", "save_replay_buffer=false", "trace_decimate=1", "final_eval=false",
                      "sac.fast_update=false")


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
        *([] if profile.net_arch is None else [f"sac.net_arch={list(profile.net_arch)}"]),
        *([] if profile.learning_starts is None else [f"sac.learning_starts={profile.learning_starts}"]),
        *profile.sac,
    ]
    h = profile.horizon.get(env)
    if h is not None:
        out.append(f"env.horizon={h}")
    return out


def resolve(spec: RunSpec, profile: Profile) -> Any:
    """The :class:`~sacclf_core.config.RunConfig` of ``spec`` under ``profile``: its configuration
    (``RunConfig.for_env`` for ``"ours"``, the same with the nominal model for ``"nominal"``,
    ``RunConfig.preset("paper")`` for ``"paper"``), then the profile's sizes, the spec's overrides and
    the study run settings.

    Raises:
        ConfigError: unknown configuration, or an override the configuration refuses.
    """
    from sacclf_core.config import RunConfig

    check_choice("config", spec.config, CONFIGS)
    base = RunConfig.preset("paper", spec.env) if spec.config == "paper" else RunConfig.for_env(spec.env)
    return base.with_overrides([
        *CONFIG_OVERRIDES[spec.config], *profile_overrides(profile, spec.env), *spec.overrides, *STUDY_RUN_SETTINGS,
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
