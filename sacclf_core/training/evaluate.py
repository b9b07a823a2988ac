"""Evaluation rollouts of a learned policy (deterministic), with and without the filter, and of LQR.

Every controller sees the same initial states (``reset(seed=base_seed + i)``), so their metrics
compare episode by episode.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from sacclf_core.clf import QuadraticCLF
from sacclf_core.config import EnvConfig, FilterParams, RunConfig
from sacclf_core.errors import ConfigError
from sacclf_core.systems import ControlAffineSystem
from sacclf_core.telemetry import EpisodeAccumulator, EpisodeRecord
from sacclf_core.training.envs import build_env
from sacclf_core.validation import check_int

#: Offset of evaluation seeds from the run seed (keeps them apart from training episodes).
EVAL_SEED_OFFSET = 1_000_000

Controller = Callable[[np.ndarray, Any], np.ndarray]


def rollout_episodes(
    controller: Controller,
    system: ControlAffineSystem,
    clf: QuadraticCLF,
    env_cfg: EnvConfig,
    params: FilterParams,
    *,
    use_filter: bool,
    episodes: int,
    seed: int,
) -> list[EpisodeRecord]:
    """Run ``episodes`` episodes of ``controller`` and return their metrics.

    Args:
        controller: ``controller(obs, env) -> action`` in [-1, 1]^m (normalised); ``env`` is the
            wrapper, whose ``base.state`` is the physical state.
        system, clf, env_cfg, params: the plant, CLF, environment and filter settings.
        use_filter: pass each action through the CLF-QP filter.
        episodes: number of episodes.
        seed: episode i starts from ``reset(seed=seed + i)``.
    """
    env = build_env(system, clf, env_cfg, params, use_filter=use_filter)
    acc = EpisodeAccumulator()
    out: list[EpisodeRecord] = []
    step = 0
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        acc.reset()
        terminated = truncated = False
        while not (terminated or truncated):
            action = controller(obs, env)
            obs, reward, terminated, truncated, info = env.step(action)
            f = info["filter"]
            step += 1
            acc.add(state_cost=info["state_cost"], reward=reward, u=f["u"], slack=f["slack"],
                    intervened=f["intervened"], violated=f["violated"], eta=f["eta"], solve_time=f["solve_time"],
                    V_next=f["V_next"])
        out.append(acc.finish(episode=i, step=step, terminated=terminated))
    return out


def policy_controller(model: Any) -> Controller:
    """The deterministic action of an SB3 model as a controller."""
    def act(obs: np.ndarray, env: Any) -> np.ndarray:
        action, _ = model.predict(obs, deterministic=True)
        return np.asarray(action, dtype=np.float64)
    return act


def lqr_controller(clf: QuadraticCLF) -> Controller:
    """u = -K e(x), clipped to the actuator box, as a normalised action."""
    K = np.asarray(clf.K, dtype=np.float64)

    def act(obs: np.ndarray, env: Any) -> np.ndarray:
        base = env.base
        u = -K @ base.system.error(base.state)
        return base.normalized_action(u)
    return act


def summarize(records: list[EpisodeRecord]) -> dict[str, float]:
    """Mean of every numeric metric over ``records``, plus ``episodes`` and ``cost_J_std``."""
    if not records:
        return {"episodes": 0}
    out: dict[str, float] = {"episodes": len(records)}
    for name in EpisodeRecord.fields():
        if name in ("episode", "step"):
            continue
        vals = np.array([float(getattr(r, name)) for r in records])
        out[name] = float(np.nanmean(vals)) if np.any(np.isfinite(vals)) else float("nan")
    out["cost_J_std"] = float(np.std([r.cost_J for r in records]))
    return out


def evaluate_policy(
    model: Any,
    system: ControlAffineSystem,
    clf: QuadraticCLF,
    config: RunConfig,
    *,
    episodes: int,
    use_filter: bool,
    params: FilterParams | None = None,
) -> list[EpisodeRecord]:
    """Deterministic rollouts of ``model`` on the run's environment."""
    return rollout_episodes(policy_controller(model), system, clf, config.env, params or config.filter,
                            use_filter=use_filter, episodes=episodes, seed=config.seed + EVAL_SEED_OFFSET)


def evaluate_run(
    model: Any,
    system: ControlAffineSystem,
    clf: QuadraticCLF,
    config: RunConfig,
    *,
    episodes: int,
    params: FilterParams | None = None,
) -> dict[str, dict[str, float]]:
    """The final evaluation: the policy with the filter, without it, and the LQR baseline.

    Returns:
        ``{"policy_filtered": ..., "policy_unfiltered": ..., "lqr": ...}``, each the
        :func:`summarize` of ``episodes`` episodes from the same initial states.
    """
    params = params or config.filter
    seed = config.seed + EVAL_SEED_OFFSET
    return {
        "policy_filtered": summarize(evaluate_policy(model, system, clf, config, episodes=episodes,
                                                     use_filter=True, params=params)),
        "policy_unfiltered": summarize(evaluate_policy(model, system, clf, config, episodes=episodes,
                                                       use_filter=False, params=params)),
        "lqr": summarize(rollout_episodes(lqr_controller(clf), system, clf, config.env, params,
                                          use_filter=False, episodes=episodes, seed=seed)),
    }




def evaluate_run_dir(run_dir: str | Path, *, episodes: int, checkpoint: str | Path | None = None) -> dict[str, Any]:
    """Load a run directory's latest (or the given) checkpoint and run :func:`evaluate_run` on it.

    Returns:
        ``{"run_dir", "checkpoint", "step", "episodes", "results": {controller: metrics}}``.

    Raises:
        ConfigError: not a run directory, or no checkpoint.
    """
    from sacclf_core.training.envs import build_clf, build_system
    from sacclf_core.training.record import latest_checkpoint, load_config_dict
    from sacclf_core.training.sacclf import SACCLF

    run_dir = Path(run_dir)
    config = RunConfig.from_dict(load_config_dict(run_dir))
    ckpt = Path(checkpoint) if checkpoint is not None else latest_checkpoint(run_dir)
    if ckpt is None or not (ckpt / "model.zip").is_file():
        where = ckpt or "checkpoints/latest.json"
        raise ConfigError(f"no checkpoint with a model.zip in {run_dir} (looked for {where})")
    check_int("episodes", episodes, low=1, high=100_000)
    model = SACCLF.load(ckpt / "model.zip", device=config.sac.device)
    system = build_system(config.env)
    clf = build_clf(system, config.clf)
    params = config.filter
    fstate = ckpt / "filter.json"
    if fstate.is_file():
        stored = json.loads(fstate.read_text()).get("params")
        if stored:
            params = FilterParams.from_dict(stored)
    results = evaluate_run(model, system, clf, config, episodes=episodes, params=params)
    return {"run_dir": str(run_dir), "checkpoint": str(ckpt), "step": int(model.num_timesteps),
            "episodes": episodes, "params": params.to_dict(), "results": results}


__all__ = ["EVAL_SEED_OFFSET", "evaluate_policy", "evaluate_run", "evaluate_run_dir", "lqr_controller",
           "policy_controller", "rollout_episodes", "summarize"]
