"""Diagnose what a trained NCT run's actor and critic do relative to the CLF-QP filter.

Loads a run directory's latest model, rolls its deterministic policy out through the run's
filter on the evaluation initial states, and reports per step (averaged over the rollout):

* the intervention rate and the mean |a_applied - a_rl| (normalised units);
* the actor's saturation (|a_rl| > 0.95) and how often the proposal lies outside the feasible
  interval of the sampled condition (nominal RK4 step, on a grid of 201 actions);
* every 50th step of the first episode: state, feasible interval, a*, a_rl, a_applied;
* the critic: Q(s, a_rl) - Q(s, a_applied) (how much the critic prefers the proposal the filter
  rejects), Q(s, a*) - Q(s, a_applied) with a* the known optimal control of NCT, and where the
  critic's argmax over a grid of actions lies (inside / outside the feasible interval);
* from the run's ``episodes.csv``: intervention rate and cost J over training, in quarters.

Usage::

    python benchmarks/sacclf_learning_diag.py RUN_DIR [RUN_DIR ...]
"""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

import numpy as np
import torch

from sacclf_core.config import RunConfig
from sacclf_core.safety.adaptive import eta_of
from sacclf_core.systems.nct import NCT
from sacclf_core.training.build import build_clf, build_env, build_system
from sacclf_core.training.evaluate import EVAL_SEED_OFFSET
from sacclf_core.training.record import latest_checkpoint, load_config_dict
from sacclf_core.training.sacclf import SACCLF

GRID = np.linspace(-1.0, 1.0, 201)


def _q(model: SACCLF, obs: np.ndarray, acts: np.ndarray) -> np.ndarray:
    """min(Q1, Q2) of one observation and a batch of normalised actions, shape (len(acts),)."""
    with torch.no_grad():
        o = torch.as_tensor(np.repeat(obs[None, :], len(acts), axis=0), dtype=torch.float32)
        a = torch.as_tensor(acts.reshape(-1, 1), dtype=torch.float32)
        q1, q2 = model.critic(o, a)
    return torch.minimum(q1, q2).numpy().ravel()


def diagnose(run_dir: Path, episodes: int = 3) -> dict[str, float]:
    cfg = RunConfig.from_dict(load_config_dict(run_dir))
    model = SACCLF.load(latest_checkpoint(run_dir) / "model.zip", device="cpu")
    system = build_system(cfg.env)
    clf = build_clf(system, cfg.clf)
    env = build_env(system, clf, cfg.env, cfg.filter, use_filter=True)
    flt, base = env.filter, env.base
    rows: dict[str, list[float]] = {k: [] for k in (
        "intervened", "da", "sat", "outside", "star_outside", "q_rl_minus_app", "q_star_minus_app", "argmax_outside",
        "abs_app_minus_star", "abs_rl_minus_star")}
    for i in range(episodes):
        obs, _ = env.reset(seed=cfg.seed + EVAL_SEED_OFFSET + i)
        done = False
        while not done:
            x = base.state.copy()
            a_rl = model.predict(obs, deterministic=True)[0].astype(np.float64)
            # feasible interval of the sampled condition on the action grid (nominal RK4 step)
            eta = eta_of(flt.k_eta, flt.params.eta0)
            V = flt.value(x)
            v_next = np.array([flt.value(system.step(x, base.physical_action(np.array([g])), base.dt, nominal=True))
                               for g in GRID])
            feas = v_next <= math.exp(-eta * base.dt) * V + 1e-12
            a_star = float(np.clip(base.normalized_action(NCT.optimal_control(x))[0], -1, 1))
            q_grid = _q(model, obs, GRID)
            obs_before = obs
            obs, _, term, trunc, info = env.step(a_rl)
            done = term or trunc
            a_app = float(info["filter"].action_applied[0])
            q_rl, q_app, q_star = _q(model, obs_before, np.array([np.clip(a_rl[0], -1, 1), a_app, a_star]))
            k = int(np.argmin(np.abs(GRID - np.clip(a_rl[0], -1, 1))))
            if i == 0 and base.steps % 50 == 1:
                ok = GRID[feas]
                lo, hi = (ok.min(), ok.max()) if ok.size else (math.nan, math.nan)
                print(f"  t={(base.steps - 1) * base.dt:4.2f} s x=({x[0]:+.3f}, {x[1]:+.3f}) feasible a in "
                      f"[{lo:+.3f}, {hi:+.3f}] a*={a_star:+.3f} a_rl={a_rl[0]:+.3f} a_applied={a_app:+.3f}")
            rows["intervened"].append(float(info["filter"].intervened))
            rows["da"].append(abs(a_app - float(a_rl[0])))
            rows["sat"].append(float(abs(a_rl[0]) > 0.95))
            rows["outside"].append(float(not feas[k]))
            rows["star_outside"].append(float(not feas[int(np.argmin(np.abs(GRID - a_star)))]))
            rows["argmax_outside"].append(float(not feas[int(np.argmax(q_grid))]))
            rows["q_rl_minus_app"].append(float(q_rl - q_app))
            rows["q_star_minus_app"].append(float(q_star - q_app))
            rows["abs_app_minus_star"].append(abs(a_app - a_star))
            rows["abs_rl_minus_star"].append(abs(float(np.clip(a_rl[0], -1, 1)) - a_star))
    return {k: float(np.mean(v)) for k, v in rows.items() if v}


def training_quarters(run_dir: Path) -> list[tuple[int, float, float]]:
    """(last step, mean intervention rate, mean cost J) per quarter of the run's episodes."""
    with open(run_dir / "episodes.csv") as fh:
        eps = list(csv.DictReader(fh))
    n = len(eps)
    out = []
    for q in range(4):
        part = eps[q * n // 4:(q + 1) * n // 4]
        if part:
            out.append((int(part[-1]["step"]), float(np.mean([float(e["intervention_rate"]) for e in part])),
                        float(np.mean([float(e["cost_J"]) for e in part]))))
    return out


def main(argv: list[str]) -> int:
    for d in argv:
        run_dir = Path(d)
        print(f"== {run_dir}")
        for step, irate, cost in training_quarters(run_dir):
            print(f"  training up to step {step}: intervention rate {irate:.3f}, cost J {cost:.3f}")
        for k, v in diagnose(run_dir).items():
            print(f"  eval {k}: {v:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
