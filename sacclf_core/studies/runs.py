"""Run one study task and reduce its record to a compact, self-describing summary (a dict).

A summary holds what the tables and figures need, so that they can be drawn again from the
committed ``summaries/*.json`` alone: the resolved ``config``, the training curves (``train``,
``evals``), exact step ``counts`` of violations and slack, the ``final`` evaluation from the shared
start states (and ``final_unfiltered``), the first final episode's command ``trace`` and the
machine's ``loadavg``. Every field: docs/design-notes.md#sacclf_core.studies.runs.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from sacclf_core.telemetry import EpisodeAccumulator, EpisodeRecord
from sacclf_core.training.evaluate import SHARED_EVAL_SEED

#: The "first steps of learning" window of the safety study.
EARLY_STEPS = 1000
#: Seed of the final-evaluation start states (episode i starts from reset(seed=EVAL_SEED + i)).
EVAL_SEED = SHARED_EVAL_SEED
#: Spacing in steps of the cumulative violation count after the first EARLY_STEPS (every 10 before).
CUMULATIVE_EVERY = 100

_TRAIN_COLUMNS = ("step", "length", "cost_J", "return_", "violation_rate", "slack_sum", "slack_rate",
                  "intervention_rate", "smoothness", "total_variation", "eta_min", "eta_max", "terminated")


def _num(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


# --------------------------------------------------------------------------- rollouts
def traced_rollouts(controller: Any, config: Any, *, episodes: int, use_filter: bool,
                    mismatch: Any = None) -> dict[str, Any]:
    """Deterministic episodes of ``controller`` from the shared start states, with metrics and a trace.

    Args:
        controller: ``controller(obs, env) -> action`` in [-1, 1]^m, as in
            :mod:`sacclf_core.training.evaluate`.
        config: the RunConfig (plant, CLF, filter).
        episodes: number of episodes.
        use_filter: pass each action through the CLF-QP filter (else only measure the CLF).
        mismatch: the learned model the filter starts from (a trained run's filter's); None: no data.

    Returns:
        ``{"per_episode": {...columns...}, "mean": {...}, "trace": {...}}``.
    """
    from sacclf_core.systems.nct import NCT
    from sacclf_core.training.build import build_clf, build_env, build_system, observes_constraint

    system = build_system(config.env)
    clf = build_clf(system, config.clf)
    env = build_env(system, clf, config.env, config.filter, use_filter=use_filter,
                    constraint_obs=observes_constraint(config), mismatch=mismatch)
    acc = EpisodeAccumulator()
    rows: list[dict[str, Any]] = []
    trace: dict[str, list[Any]] = {"t": [], "u_rl": [], "u": [], "V": [], "eta": []}
    for i in range(episodes):
        obs, info = env.reset(seed=EVAL_SEED + i)
        x0 = np.asarray(info["x"], dtype=np.float64)
        acc.reset()
        j_total = 0.0
        terminated = truncated = False
        while not (terminated or truncated):
            obs, reward, terminated, truncated, info = env.step(controller(obs, env))
            f = info["filter"]
            acc.add_report(f, state_cost=info["state_cost"], reward=reward)
            j_total += float(info["cost"])
            if i == 0:
                trace["t"].append(round(float(info["t"]), 6))
                trace["u_rl"].append(np.round(np.asarray(f.u_rl, dtype=np.float64), 6).tolist())
                trace["u"].append(np.round(np.asarray(f.u, dtype=np.float64), 6).tolist())
                trace["V"].append(_num(f.V))
                trace["eta"].append(_num(f.eta))
        rec = acc.finish(episode=i, step=0, terminated=terminated)
        row = _episode_row(rec)
        row["J_total"] = _num(j_total)
        row["J_star"] = NCT.optimal_value(x0) if config.env.name == "nct" else None
        row["x0"] = x0.tolist()
        rows.append(row)
    per = {k: [r[k] for r in rows] for k in rows[0]}
    return {"per_episode": per, "mean": _means(per), "trace": trace}


def _episode_row(rec: EpisodeRecord) -> dict[str, Any]:
    d = rec.to_dict()
    return {k: (bool(d[k]) if k == "terminated" else _num(d[k])) for k in _TRAIN_COLUMNS if k != "step"}


def _means(per: dict[str, list[Any]]) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for k, vals in per.items():
        if k == "x0":
            continue
        arr = np.array([np.nan if v is None else float(v) for v in vals])
        out[k] = float(np.nanmean(arr)) if np.any(np.isfinite(arr)) else None
    return out


# --------------------------------------------------------------------------- run records
def read_run_record(run_dir: Path) -> dict[str, Any]:
    """Training columns, evaluations and exact violation counts from a run directory."""
    from sacclf_core.training.record import read_episodes_csv

    eps = read_episodes_csv(run_dir / "episodes.csv")
    train = {k: [(bool(getattr(e, k)) if k == "terminated" else _num(getattr(e, k))) for e in eps]
             for k in _TRAIN_COLUMNS}
    evals: dict[str, list[Any]] = {"step": [], "cost_J": [], "J_total": [], "violation_rate": [], "slack_rate": []}
    path = run_dir / "evaluations.jsonl"
    if path.is_file():
        for line in path.read_text().splitlines():
            if line.strip():
                d = json.loads(line)
                d["J_total"] = None if d.get("return_") is None else -float(d["return_"])  # state + control
                for k in evals:
                    evals[k].append(_num(d.get(k)))
    return {"train": train, "evals": evals, "counts": step_counts(run_dir / "steps.jsonl")}


def step_counts(steps_jsonl: Path, early: int = EARLY_STEPS) -> dict[str, Any]:
    """Exact counts of violating and slack steps, over the first ``early`` steps and in total.

    ``steps.jsonl`` must hold every step (``trace_decimate=1``, as study runs use); if it is
    decimated the counts are of the recorded steps only and ``decimated`` says so.
    """
    n = n_early = viol = viol_early = slack = slack_early = rose = rose_early = learned = learned_early = 0
    last = 0
    decimated = False
    cum_step: list[int] = []
    cum_viol: list[int] = []
    pred = _Predictions(early)
    with open(steps_jsonl) as f:
        for line in f:
            if not line.strip():
                continue
            d = json.loads(line)
            step = int(d["step"])
            decimated = decimated or step != last + 1
            last = step
            v = bool(d["violated"])
            s = (d.get("slack") or 0.0) > 0.0
            V, V_next = d.get("V"), d.get("V_next")
            r = V_next is None or (V is not None and V_next > V)  # a diverged step counts as a rise
            lm = d.get("model") == "learned"
            n += 1
            viol += v
            slack += s
            rose += r
            learned += lm
            if step <= early:
                n_early += 1
                viol_early += v
                slack_early += s
                rose_early += r
                learned_early += lm
            if step % (10 if step <= early else CUMULATIVE_EVERY) == 0:
                cum_step.append(step)
                cum_viol.append(viol)
            pred.add(step, d)
    return {"steps": n, "violations": viol, "slack_steps": slack, "early_window": early, "early_steps": n_early,
            "early_violations": viol_early, "early_slack_steps": slack_early, "decimated": decimated,
            "rose": rose, "early_rose": rose_early, "learned_steps": learned, "early_learned_steps": learned_early,
            "cumulative": {"step": cum_step, "violations": cum_viol}, **pred.summary()}


class _Predictions:
    """How well the filter predicted V at each training step, nominal model against its own (the
    corrected one with the learned model): |V_next - V_pred| / V on the steps after the first
    ``early`` (each prediction made before the model saw its step: held out), and how often the
    measured V_next stayed within the margin, sqrt(V_next) <= sqrt(v_next_pred) + margin."""

    def __init__(self, early: int) -> None:
        self.early = early
        self.nominal: list[float] = []
        self.model: list[float] = []
        self.inside = self.checked = 0

    def add(self, step: int, d: dict[str, Any]) -> None:
        V, V_next, nom, own = (d.get(k) for k in ("V", "V_next", "v_next_nominal", "v_next_pred"))
        if step <= self.early or not V or V_next is None or nom is None or own is None:
            return
        self.nominal.append(abs(V_next - nom) / V)
        self.model.append(abs(V_next - own) / V)
        if d.get("model") == "learned":
            self.checked += 1
            self.inside += math.sqrt(max(V_next, 0.0)) <= math.sqrt(max(own, 0.0)) + float(d.get("margin") or 0.0)

    def summary(self) -> dict[str, Any]:
        if not self.nominal:
            return {}
        q = (50, 95, 99)
        return {"prediction": {
            "steps": len(self.nominal), "quantiles": list(q),
            "nominal": [float(v) for v in np.percentile(self.nominal, q)],
            "model": [float(v) for v in np.percentile(self.model, q)],
            "margin_checked": self.checked, "margin_covered": self.inside}}


def training_trace(steps_jsonl: Path, at_step: int) -> dict[str, Any]:
    """The commands of the training episode that contains step ``at_step`` (stochastic policy).

    Returns ``{"episode", "t", "u_rl", "u"}`` from ``steps.jsonl`` (every step recorded).
    """
    current: list[dict[str, Any]] = []  # the rows of the episode being read
    found = False
    with open(steps_jsonl) as f:
        for line in f:
            if not line.strip():
                continue
            d = json.loads(line)
            if current and int(d["episode"]) != int(current[-1]["episode"]):
                if found:
                    break
                current = []
            current.append(d)
            found = found or int(d["step"]) >= at_step
    return {"episode": int(current[0]["episode"]) if current else None,
            "t": [round(float(r["t"]), 6) for r in current],
            "u_rl": [r["u_rl"] for r in current], "u": [r["u"] for r in current]}


# --------------------------------------------------------------------------- tasks
def train_and_summarize(task: Any, run_dir: Path) -> dict[str, Any]:
    """Train the task's run in ``run_dir``, evaluate it, and return its summary."""
    from sacclf_core.config import RunConfig
    from sacclf_core.evaluation import policy_controller
    from sacclf_core.training import Runner

    config = RunConfig.from_dict(task.config)
    load_before = _loadavg()
    runner = Runner(config, run_dir, overwrite=True)
    result = runner.run()
    if result.state != "finished" or result.stopped:
        raise RuntimeError(f"training run ended as {result.state!r} (stopped={result.stopped})")
    out = read_run_record(run_dir)
    learned = runner.filter.mismatch  # the trained filter's model: the final evaluations start from it
    final = traced_rollouts(policy_controller(runner.model), config, episodes=task.eval_episodes,
                            use_filter=config.use_filter, mismatch=learned)
    out.update(config=config.to_dict(), wall_time_s=result.wall_time, steps_per_s=result.steps_per_s,
               final=final, trace=final.pop("trace"), loadavg={"start": load_before, "end": _loadavg()})
    if config.use_filter:  # the learned policy on its own: is the filter still doing work at the end?
        alone = traced_rollouts(policy_controller(runner.model), config, episodes=task.eval_episodes,
                                use_filter=False)
        alone.pop("trace")
        out["final_unfiltered"] = alone
    if result.selection is not None:  # final is the selected policy; the last one, on the same starts
        out["selection"] = result.selection
        runner.restore_last_policy()
        last = traced_rollouts(policy_controller(runner.model), config, episodes=task.eval_episodes,
                               use_filter=config.use_filter, mismatch=learned)
        last.pop("trace")
        out["final_last"] = last
    return out


def _loadavg() -> float | None:
    """The machine's 1-minute load average (shared machines: explains wall times), if known."""
    try:
        return round(os.getloadavg()[0], 2)
    except (AttributeError, OSError):
        return None


def baseline_summary(task: Any) -> dict[str, Any]:
    """Evaluate an untrained baseline of :mod:`sacclf_core.baselines` from the shared start states.

    ``"lqr"`` runs u = sat(-K e) unfiltered (the CLF only measured); ``"clf-qp"`` proposes u = 0
    and lets the run's CLF-QP filter (same parameters as the trained runs) decide the command;
    ``"optimal"`` proposes the system's known optimal controller (NCT's u*) to that filter.
    """
    from sacclf_core.baselines import LQRController, OptimalController, ZeroController
    from sacclf_core.config import RunConfig
    from sacclf_core.evaluation import state_feedback_controller
    from sacclf_core.training.build import build_clf, build_system

    config = RunConfig.from_dict(task.config)
    system = build_system(config.env)
    if task.controller == "lqr":
        ctrl = state_feedback_controller(LQRController(system, build_clf(system, config.clf)))
        final = traced_rollouts(ctrl, config, episodes=task.eval_episodes, use_filter=False)
    elif task.controller in ("clf-qp", "optimal"):
        proposer = ZeroController(system) if task.controller == "clf-qp" else OptimalController(system)
        final = traced_rollouts(state_feedback_controller(proposer), config, episodes=task.eval_episodes,
                                use_filter=True)
    else:
        raise ValueError(f"controller must be 'lqr', 'clf-qp' or 'optimal', got {task.controller!r}")
    return {"config": config.to_dict(), "controller": task.controller, "final": final, "trace": final.pop("trace"),
            "wall_time_s": 0.0}
