"""Evaluation of a run: its deterministic policy with and without the filter, and LQR.

The rollouts and metrics are :func:`sacclf_core.evaluation.rollout_episodes` and
:func:`sacclf_core.evaluation.summarize` (the same per-episode metrics training logs).

Every controller sees the same initial states: by default the shared ones,
``reset(seed=SHARED_EVAL_SEED + i)``, which the periodic evaluations during training, the final
evaluation, ``sacclf evaluate``, ``sacclf simulate``, the dashboard's reference lines and the
studies all use, so their metrics compare episode by episode (the costs' names:
:mod:`sacclf_core.costs`).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sacclf_core.baselines import LQRController, ZeroController
from sacclf_core.clf import QuadraticCLF
from sacclf_core.config import EnvConfig, FilterParams, RunConfig
from sacclf_core.errors import ConfigError
from sacclf_core.evaluation import (
    EnvController,
    PolicyController,
    policy_controller,
    rollout_episodes,
    rollout_lockstep,
    state_feedback_controller,
    summarize,
)
from sacclf_core.safety.filter import CLFQPFilter
from sacclf_core.safety.mismatch import MismatchModel
from sacclf_core.systems import ControlAffineSystem
from sacclf_core.telemetry import EpisodeRecord
from sacclf_core.training.build import build_env, observes_constraint
from sacclf_core.training.fast_eval import compiled_rollout
from sacclf_core.validation import check_int

#: Offset from the run seed of the start states that runs' final evaluations used before they took
#: the shared ones (``reset(seed=seed + EVAL_SEED_OFFSET + i)``); kept apart from training episodes.
EVAL_SEED_OFFSET = 1_000_000
#: Seed of the start states every run shares: the periodic evaluations during training, the final
#: evaluation, ``sacclf evaluate`` and ``simulate``, the dashboard's reference lines and the
#: studies start episode i from ``reset(seed=SHARED_EVAL_SEED + i)``, so that runs of different
#: seeds and variants, and the baselines, are compared on the same states.
SHARED_EVAL_SEED = 7_000_000


def evaluate_controller(
    controller: EnvController,
    system: ControlAffineSystem,
    clf: QuadraticCLF,
    env_cfg: EnvConfig,
    params: FilterParams,
    *,
    use_filter: bool,
    episodes: int,
    seed: int,
    constraint_obs: bool = False,
    on_step: Callable[[], None] | None = None,
    mismatch: MismatchModel | None = None,
    compiled: bool = True,
) -> list[EpisodeRecord]:
    """Build the run's environment (filtered or monitored) and roll ``controller`` out on it.

    See :func:`sacclf_core.evaluation.rollout_episodes` for ``controller`` and the records. A
    policy (:class:`~sacclf_core.evaluation.PolicyController`) runs its episodes side by side on
    environments of their own (:func:`~sacclf_core.evaluation.rollout_lockstep`: the same records,
    one policy forward per step). ``on_step``: called after every step, on this thread (see
    :func:`~sacclf_core.evaluation.rollout_episodes`). Each environment's learned model starts as a
    copy of ``mismatch`` (None: with no data). With ``compiled`` (default), an evaluation the kernel
    can run (:mod:`sacclf_core.training.fast_eval`: a built-in plant, an MLP actor or LQR) runs there
    in one call, its records those of the Python path up to the actor's float32 rounding.
    """
    def make_env() -> Any:
        return build_env(system, clf, env_cfg, params, use_filter=use_filter, constraint_obs=constraint_obs,
                         mismatch=mismatch)
    if compiled and (records := compiled_rollout(controller, make_env, episodes=episodes, seed=seed,
                                                 on_step=on_step)) is not None:
        return records
    if isinstance(controller, PolicyController) and episodes > 1:
        return rollout_lockstep(controller, make_env, episodes=episodes, seed=seed, on_step=on_step)
    return rollout_episodes(controller, make_env(), episodes=episodes, seed=seed, on_step=on_step)


def lqr_controller(clf: QuadraticCLF) -> EnvController:
    """u = sat(-K e(x)) of the CLF design, as a normalised-action controller on the env's state."""
    cache: dict[int, LQRController] = {}

    def act(obs: Any, env: Any) -> Any:
        base = env.unwrapped
        ctrl = cache.get(id(base.system))
        if ctrl is None:
            ctrl = cache[id(base.system)] = LQRController(base.system, clf)
        return base.normalized_action(ctrl(base.state))
    return act


def evaluate_policy(
    model: Any,
    system: ControlAffineSystem,
    clf: QuadraticCLF,
    config: RunConfig,
    *,
    episodes: int,
    use_filter: bool,
    params: FilterParams | None = None,
    seed: int | None = None,
    on_step: Callable[[], None] | None = None,
    mismatch: MismatchModel | None = None,
    compiled: bool = True,
) -> list[EpisodeRecord]:
    """Deterministic rollouts of ``model`` on the run's environment, with or without the filter.

    Episode i starts from ``reset(seed=seed + i)``; default ``seed``: :data:`SHARED_EVAL_SEED`
    (the shared start states). The rollouts use a filter of their own with ``params`` (default: the
    run's configured ones) whose learned model starts from ``mismatch`` (the training filter's);
    ``on_step`` and ``compiled``: see :func:`evaluate_controller`.
    """
    seed = SHARED_EVAL_SEED if seed is None else seed
    return evaluate_controller(policy_controller(model), system, clf, config.env, params or config.filter,
                            use_filter=use_filter, episodes=episodes, seed=seed,
                            constraint_obs=observes_constraint(config), on_step=on_step, mismatch=mismatch,
                            compiled=compiled)


def evaluate_run(
    model: Any,
    system: ControlAffineSystem,
    clf: QuadraticCLF,
    config: RunConfig,
    *,
    episodes: int,
    params: FilterParams | None = None,
    mismatch: MismatchModel | None = None,
) -> dict[str, dict[str, float]]:
    """The final evaluation: the policy with the filter, without it, and the baselines (the filtered
    policy's learned model starts from ``mismatch``, the zero-reference filter's from no data).

    Returns:
        ``{"policy_filtered": ..., "policy_unfiltered": ..., "lqr": ..., "clf_qp": ...}``, each
        the :func:`summarize` of ``episodes`` episodes from the shared start states
        (:data:`SHARED_EVAL_SEED`); ``clf_qp`` is the filter on a zero proposal.
    """
    params = params or config.filter
    seed = SHARED_EVAL_SEED
    return {
        "policy_filtered": summarize(evaluate_policy(model, system, clf, config, episodes=episodes,
                                                     use_filter=True, params=params, mismatch=mismatch)),
        "policy_unfiltered": summarize(evaluate_policy(model, system, clf, config, episodes=episodes,
                                                       use_filter=False, params=params)),
        "lqr": summarize(evaluate_controller(state_feedback_controller(LQRController(system, clf)), system, clf,
                                          config.env, params, use_filter=False, episodes=episodes, seed=seed)),
        "clf_qp": summarize(evaluate_controller(state_feedback_controller(ZeroController(system)), system, clf,
                                             config.env, params, use_filter=True, episodes=episodes, seed=seed)),
    }


@dataclass(frozen=True)
class LoadedRun:
    """A run directory's checkpoint, ready to evaluate: what :func:`load_run` returns.

    Attributes:
        run_dir, checkpoint: the run directory and the checkpoint directory loaded.
        config: the run's :class:`RunConfig`.
        model: the SAC(-CLF) model, its actor the selected policy where the run selected one.
        selection: the selected policy's step and score, or None.
        system, clf: the run's plant and CLF.
        params: the filter parameters the checkpoint's filter held (else the configured ones).
        mismatch: the checkpoint filter's learned model, or None.
    """

    run_dir: Path
    checkpoint: Path
    config: RunConfig
    model: Any
    selection: dict[str, Any] | None
    system: ControlAffineSystem
    clf: QuadraticCLF
    params: FilterParams
    mismatch: MismatchModel | None


def load_run(run_dir: str | Path, checkpoint: str | Path | None = None) -> LoadedRun:
    """Load a run directory's latest (or the given) checkpoint, with its selected policy and filter state.

    A checkpoint with a policy selection (:mod:`sacclf_core.training.selection`) gives its selected
    policy, as the run's own final evaluation uses.

    Raises:
        ConfigError: not a run directory, or no checkpoint.
    """
    from sacclf_core.training.build import build_clf, build_system
    from sacclf_core.training.record import latest_checkpoint, load_config_dict
    from sacclf_core.training.sacclf import SACCLF
    from sacclf_core.training.selection import apply_checkpoint_selection

    run_dir = Path(run_dir)
    config = RunConfig.from_dict(load_config_dict(run_dir))
    ckpt = Path(checkpoint) if checkpoint is not None else latest_checkpoint(run_dir)
    if ckpt is None or not (ckpt / "model.zip").is_file():
        where = ckpt or "checkpoints/latest.json"
        raise ConfigError(f"no checkpoint with a model.zip in {run_dir} (looked for {where})")
    model = SACCLF.load(ckpt / "model.zip", device=config.sac.device)
    selected = apply_checkpoint_selection(model.actor, ckpt)
    system = build_system(config.env)
    clf = build_clf(system, config.clf)
    params = config.filter
    fstate = ckpt / "filter.json"
    mismatch = None
    if fstate.is_file():
        state = json.loads(fstate.read_text())
        if state.get("params"):
            params = FilterParams.from_dict(state["params"])
        if state.get("mismatch"):
            holder = CLFQPFilter(system, clf, params, dt=config.env.dt, compiled=False)
            holder.mismatch.load_state_dict(state["mismatch"])
            mismatch = holder.mismatch
    return LoadedRun(run_dir=run_dir, checkpoint=ckpt, config=config, model=model, selection=selected,
                     system=system, clf=clf, params=params, mismatch=mismatch)


def evaluate_run_dir(run_dir: str | Path, *, episodes: int | None = None,
                     checkpoint: str | Path | None = None) -> dict[str, Any]:
    """Load a run directory's latest (or the given) checkpoint (:func:`load_run`) and run
    :func:`evaluate_run` on it, on ``episodes`` of the shared start states (default: the run's
    ``eval_episodes``, as many as its own final evaluation).

    Returns:
        ``{"run_dir", "checkpoint", "step", "episodes", "seed", "params", "selection",
        "results": {controller: metrics}}``; ``seed``: episode i started from
        ``reset(seed=seed + i)``; ``selection`` is the selected policy's step and score, or None.

    Raises:
        ConfigError: not a run directory, or no checkpoint.
    """
    run = load_run(run_dir, checkpoint)
    episodes = run.config.eval_episodes if episodes is None else episodes
    check_int("episodes", episodes, low=1, high=100_000)
    results = evaluate_run(run.model, run.system, run.clf, run.config, episodes=episodes, params=run.params,
                           mismatch=run.mismatch)
    return {"run_dir": str(run.run_dir), "checkpoint": str(run.checkpoint), "step": int(run.model.num_timesteps),
            "episodes": episodes, "seed": SHARED_EVAL_SEED, "params": run.params.to_dict(),
            "selection": run.selection, "results": results}


__all__ = ["EVAL_SEED_OFFSET", "SHARED_EVAL_SEED", "LoadedRun", "evaluate_controller", "evaluate_policy",
           "evaluate_run", "evaluate_run_dir", "load_run", "lqr_controller", "policy_controller", "summarize"]
