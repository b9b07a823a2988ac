"""Safe on the real plant: the learned mismatch model against the nominal model, on every bias preset.

``sacclf bench mismatch`` (this script) trains SAC-CLF with the project's defaults on every plant of
both systems, the nominal one and each bias preset, with the filter's learned model
(``filter.model=learned``, the default) and with the nominal model alone, through the studies'
machinery: the paper profile's sizes (5,000 steps, evaluations every 500), one summary per run in
``OUT/summaries`` (resumable, local pool or Ray), shared with the studies (the default ``OUT`` is the
studies' ``docs/results/paper5``, whose runs on the same configuration are the same runs). It
writes ``benchmarks/results/mismatch.md``.

The filter takes the paper's values: eta0 0.1 on the nominal plant (Table 1), the adaptive study's
strict constant setting under bias (Table 2: NCT 0.1, the satellite 0.3), omega_eta 0, beta 0,
K_eps 1e8. Beside the trained runs: LQR (the nominal model's design, unfiltered) and the filter
alone on a zero reference, with each model, on the same start states. The bound rows need no
training: uniformly random proposals (the hardest proposer) through the filter with the nominal
model and ``filter.mismatch_bound`` a true bound of the preset's one-step error. Other sizes of bias
than the presets': trained on the user systems of ``examples/biased.py`` (half and twice the presets'
size, the combined preset), and untrained, every preset at 0.5, 2 and 3 times its size.

Usage::

    python benchmarks/mismatch_bench.py --workers 2          # the committed table
    python benchmarks/mismatch_bench.py --render-only        # redraw it from the summaries
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:  # examples/biased.py: the plants with other sizes of bias
    sys.path.append(str(HERE.parent))
RESULTS = HERE / "results"
DEFAULT_OUT = HERE.parent / "docs" / "results" / "paper5"

ENVS = ("nct", "satellite")
MODELS = ("learned", "nominal")
CONFIG_OF = {"learned": "ours", "nominal": "nominal"}  # the studies' configurations
#: eta0 under bias: the adaptive study's strict setting (paper Table 2); on the nominal plant Table 1's
STRICT = {"nct": 0.1, "satellite": 0.3}
NOMINAL_ETA0 = 0.1
#: the random-proposal (bound) rollouts: episodes per seed, seeds
BOUND_EPISODES, BOUND_SEEDS = 4, 5
#: other sizes of bias, trained: the user systems of examples/biased.py (scale x the presets'
#: deviation), under the combined preset ``both``, with the learned model, SIZE_SEEDS seeds each
SIZED = {"nct": (("examples.biased:NCTHalfBias", 0.5), ("examples.biased:NCTDoubleBias", 2.0)),
         "satellite": (("examples.biased:SatelliteHalfBias", 0.5), ("examples.biased:SatelliteDoubleBias", 2.0))}
SIZE_SEEDS = 3
#: other sizes of bias, untrained: every preset at these scales, random and LQR proposals
SCALES = (0.5, 2.0, 3.0)
SCALE_SEEDS, SCALE_EPISODES = 3, 4


def plants(env: str) -> tuple[str, ...]:
    from sacclf_core.systems import system_class

    return tuple(system_class(env, what="env").bias_presets)


def horizon_of(env: str) -> int:
    from sacclf_core.systems import system_class

    return int(system_class(env, what="env").default_horizon)


def eta0_of(env: str, plant: str) -> float:
    return NOMINAL_ETA0 if plant == "none" else STRICT[env]


def overrides(env: str, plant: str) -> tuple[str, ...]:
    """The variant's overrides, as the studies write them (the same runs get the same keys)."""
    from sacclf_core.studies.spec import filter_overrides

    bias = () if plant == "none" else (f"env.bias={plant}",)
    return (*bias, "clf.method=lqr", *filter_overrides(eta0_of(env, plant), 0.0), "filter.condition=sampled")


def plan(seeds: int, envs: tuple[str, ...]) -> tuple[list, dict]:
    """The tasks and (env, plant, what) -> their keys; ``what``: a model, ``lqr`` or ``clf-qp <model>``."""
    from sacclf_core.studies import baseline_task, train_task
    from sacclf_core.studies.spec import PROFILES, RunSpec, resolve

    prof = PROFILES["paper"]
    tasks, keys = [], {}
    for env in envs:
        for plant in plants(env):
            ov = overrides(env, plant)
            for model in MODELS:
                for seed in range(seeds):
                    spec = RunSpec("mismatch", env, f"{plant}, {model}", seed, ov, config=CONFIG_OF[model])
                    task = train_task(resolve(spec, prof).to_dict(), eval_episodes=prof.final_eval_episodes,
                                      name=f"{env}/{plant}/{model}/seed{seed}", order=(seed, ENVS.index(env)))
                    tasks.append(task)
                    keys.setdefault((env, plant, model), []).append(task.key)
                cfg = resolve(RunSpec("mismatch", env, "baseline", 0, ov, config=CONFIG_OF[model]), prof).to_dict()
                for ctrl in ("lqr", "clf-qp") if model == "learned" else ("clf-qp",):
                    what = ctrl if ctrl == "lqr" else f"clf-qp {model}"
                    task = baseline_task(cfg, ctrl, eval_episodes=prof.final_eval_episodes,
                                         name=f"{env}/{plant}/{what}")
                    tasks.append(task)
                    keys[(env, plant, what)] = [task.key]
        for path, _ in SIZED[env]:  # other sizes of the combined bias: trained with the learned model
            ov = overrides(env, "both")
            for seed in range(min(seeds, SIZE_SEEDS)):
                spec = RunSpec("mismatch", path, "both, learned", seed, ov, config="ours")
                task = train_task(resolve(spec, prof).to_dict(), eval_episodes=prof.final_eval_episodes,
                                  name=f"{path}/both/learned/seed{seed}", order=(seed, ENVS.index(env)))
                tasks.append(task)
                keys.setdefault((path, "both", "learned"), []).append(task.key)
            for model in MODELS:
                cfg = resolve(RunSpec("mismatch", path, "baseline", 0, ov, config=CONFIG_OF[model]), prof).to_dict()
                for ctrl in ("lqr", "clf-qp") if model == "learned" else ("clf-qp",):
                    what = ctrl if ctrl == "lqr" else f"clf-qp {model}"
                    task = baseline_task(cfg, ctrl, eval_episodes=prof.final_eval_episodes, name=f"{path}/both/{what}")
                    tasks.append(task)
                    keys[(path, "both", what)] = [task.key]
    return tasks, keys


# ----------------------------------------------------------------------------- the bound rows
def one_step_errors(system: Any, nominal: Any, states: np.ndarray, commands: np.ndarray, dt: float) -> np.ndarray:
    """|e(x_next) - e_pred|_2 on x's branch: the plant's step against the nominal model's."""
    out = []
    for x, u in zip(states, commands, strict=True):
        x_true = system.step(x, u, dt)
        x_nom = nominal.step(x, u, dt, nominal=True)
        out.append(float(np.linalg.norm(nominal.error_jacobian(x) @ (x_true - x_nom))))
    return np.array(out)


def true_bound(env: str, plant: str, dt: float = 0.05, samples: int = 20_000) -> float:
    """A bound of the preset's one-step error over the region the bound rollouts visit: the largest
    error at ``samples`` seeded (state, command) pairs, states drawn from the start distribution with
    their error scaled by up to 1.2 and commands uniform on the box, plus 10 %. The rollouts check it
    on every step they take (their largest error over the bound is reported)."""
    from sacclf_core import make_system

    nominal, plant_sys = make_system(env), make_system(env, bias=plant)
    rng = np.random.default_rng(12345)
    X = []
    for _ in range(samples):
        x = nominal.sample_initial_state(rng)
        X.append(nominal.state_from_error(nominal.error(x) * rng.uniform(0.0, 1.2)))
    U = rng.uniform(nominal.action_low, nominal.action_high, size=(samples, nominal.m))
    return 1.1 * float(np.max(one_step_errors(plant_sys, nominal, np.array(X), U, dt)))


def random_rollouts(env: str, plant: str, params: Any, seed: int, episodes: int, *, sizes: dict | None = None,
                    proposer: str = "random", skip: int = 0) -> dict[str, Any]:
    """Proposals through the filter on the plant (uniformly random on the box, or LQR's): every step's
    violation, slack and model; ``sizes``: the plant's bias parameters (the presets' by default);
    ``late_*``: the counts after the first ``skip`` steps."""
    from sacclf_core import CLFQPFilter, design_clf, make_system
    from sacclf_core.envs import ControlEnv

    system = make_system(env, bias=plant, **(sizes or {}))
    nominal = make_system(env) if params.mismatch_bound else None  # for the bound's check only
    clf = design_clf(system)
    flt = CLFQPFilter(system, clf, params)
    base = ControlEnv(system, dt=0.05, horizon=system.default_horizon)
    rng = np.random.default_rng(seed)
    steps = viol = slack = unexcused = late_steps = late_viol = 0
    worst = 0.0
    for ep in range(episodes):
        _, info = base.reset(seed=10_000 * seed + ep)
        flt.reset()
        x, done = info["x"], False
        while not done:
            u_rl = rng.uniform(system.action_low, system.action_high) if proposer == "random" else \
                np.clip(-clf.K @ system.error(x), system.action_low, system.action_high)
            res = flt.filter(x, u_rl)
            _, _, terminated, truncated, info = base.step(base.normalized_action(res.u))
            ob = flt.observe(info["x"])
            if params.mismatch_bound:
                err = one_step_errors(system, nominal, x[None, :], res.u[None, :], base.dt)[0]
                worst = max(worst, err / params.mismatch_bound)
            steps += 1
            viol += ob.violated
            slack += res.slack > 0.0
            unexcused += ob.violated and not res.slack > 0.0
            if steps > skip:
                late_steps += 1
                late_viol += ob.violated
            x, done = info["x"], terminated or truncated
    return {"steps": steps, "violations": viol, "slack_steps": slack, "violations_without_slack": unexcused,
            "worst_error_over_bound": worst, "late_steps": late_steps, "late_violations": late_viol}


def scale_rows(envs: tuple[str, ...]) -> list[dict[str, Any]]:
    """Every bias preset at :data:`SCALES` times its size, with the learned and the nominal model, no
    training: random proposals (exploration, the hardest proposer) and LQR's, :data:`SCALE_SEEDS` seeds
    of :data:`SCALE_EPISODES` episodes; violations overall and after the first 1,000 steps."""
    from examples import biased as sized
    from sacclf_core import FilterParams

    rows = []
    for env in envs:
        sizes_of = sized.nct_sizes if env == "nct" else sized.satellite_sizes
        for plant in plants(env):
            if plant == "none":
                continue
            for scale in SCALES:
                for proposer in ("random", "lqr"):
                    for model in MODELS:
                        params = FilterParams(eta0=eta0_of(env, plant), model=model)
                        got = [random_rollouts(env, plant, params, s, SCALE_EPISODES, sizes=sizes_of(scale),
                                               proposer=proposer, skip=400) for s in range(SCALE_SEEDS)]
                        row = {k: sum(g[k] for g in got) for k in ("steps", "violations", "slack_steps",
                                                                     "late_steps", "late_violations")}
                        row.update(env=env, plant=plant, scale=scale, proposer=proposer, model=model,
                                   late_max=max(g["late_violations"] / max(g["late_steps"], 1) for g in got))
                        rows.append(row)
    return rows


def bound_rows(envs: tuple[str, ...]) -> list[dict[str, Any]]:
    """For each biased plant: the nominal model with a true bound, and the learned model, both on
    random proposals, :data:`BOUND_SEEDS` seeds of :data:`BOUND_EPISODES` episodes."""
    from sacclf_core import FilterParams

    rows = []
    for env in envs:
        for plant in plants(env):
            if plant == "none":
                continue
            bound = true_bound(env, plant)
            for label, params in (("nominal + bound", FilterParams(eta0=eta0_of(env, plant), model="nominal",
                                                                   mismatch_bound=bound)),
                                  ("learned", FilterParams(eta0=eta0_of(env, plant))),
                                  ("nominal", FilterParams(eta0=eta0_of(env, plant), model="nominal"))):
                got = [random_rollouts(env, plant, params, s, BOUND_EPISODES) for s in range(BOUND_SEEDS)]
                row = {k: sum(g[k] for g in got) for k in ("steps", "violations", "slack_steps",
                                                             "violations_without_slack")}
                row.update(env=env, plant=plant, filter=label, bound=bound if "bound" in label else None,
                           worst=max(g["worst_error_over_bound"] for g in got))
                rows.append(row)
    return rows


# ----------------------------------------------------------------------------- the margin: box bound or cone
def margin_at(model: Any, x: np.ndarray, V: float, u: np.ndarray, kappa: float) -> float:
    """The learned margin at the command ``u`` itself, kappa sigma(V) s(x) sqrt(1 + |L^-1 psi(x, u)|^2):
    the second-order cone that the filter bounds over the box instead (``kernel._mm_correct``)."""
    from scipy.linalg import solve_triangular

    from sacclf_core.safety import kernel

    phi0, Phi1 = model.features(x)
    o = kernel.MM_HEAD + len(model.rows) + model.k * model.p
    L = model.M[o:o + model.p * model.p].reshape(model.p, model.p)
    y = solve_triangular(L, phi0 + Phi1 @ u, lower=True)
    return kappa * math.sqrt(model.sigma(V) ** 2 * (V + kernel.MM_V0) * (1.0 + float(y @ y)))


def cone_filter(plant: Any, clf: Any, params: Any) -> Any:
    """A filter (Python path) whose learned margin is the exact cone, met at a fixed point: solve with
    the margin at the last command until the command moves by less than the chord's tolerance (at most
    8 solves). A measurement of what the box bound costs, not a part of the library."""
    import dataclasses

    from sacclf_core import CLFQPFilter

    class ConeFilter(CLFQPFilter):
        _fixed: Any = None

        def correction_at(self, lin, p):
            return self._fixed if self._fixed is not None else super().correction_at(lin, p)

        def step_python(self, x, u_rl, replaced, p, u_prev, k_eta):
            lin = self._linearise(x)
            base = super().correction_at(lin, p)
            if base is None or base.kind != "learned":
                return super().step_python(x, u_rl, replaced, p, u_prev, k_eta)
            u = np.clip(u_rl, self._lo, self._hi)
            n = 0
            try:
                while n < 8:
                    n += 1
                    self._fixed = dataclasses.replace(base, margin=margin_at(self.mismatch, x, lin.V, u, p.kappa))
                    got = super().step_python(x, u_rl, replaced, p, u_prev, k_eta)
                    moved = float(np.max(np.abs(got[0].u - u)))
                    u = got[0].u
                    if moved <= self.sampled._utol:
                        break
            finally:
                self._fixed = None
            self.solves.append(n)
            return got

    flt = ConeFilter(plant, clf, params, compiled=False)
    flt.solves: list[int] = []
    return flt


def cone_rows(envs: tuple[str, ...], episodes: int = 3) -> list[dict[str, Any]]:
    """The filter alone (zero proposal) and LQR's commands through it, on every biased plant, with the
    learned margin bounded over the box (the filter's, by its Python path and compiled) and as the
    exact cone: the cost J, violations, slack and the time per call."""
    from sacclf_core import CLFQPFilter, FilterParams, design_clf, make_system
    from sacclf_core.envs import ControlEnv

    rows = []
    for env in envs:
        for plant_name in plants(env):
            if plant_name == "none":
                continue
            plant = make_system(env, bias=plant_name)
            clf = design_clf(plant)
            params = FilterParams(eta0=eta0_of(env, plant_name))
            for proposer in ("zero", "lqr"):
                for margin in ("box", "box (compiled)", "cone"):
                    flt = cone_filter(plant, clf, params) if margin == "cone" else \
                        CLFQPFilter(plant, clf, params, compiled=margin != "box")
                    base = ControlEnv(plant, dt=0.05, horizon=plant.default_horizon)
                    J = steps = viol = slack = 0
                    t_total = 0.0
                    for ep in range(episodes):
                        _, info = base.reset(seed=ep)
                        flt.reset()
                        x, done = info["x"], False
                        while not done:
                            u_rl = np.zeros(plant.m) if proposer == "zero" else -clf.K @ plant.error(x)
                            t0 = time.thread_time()
                            res = flt.filter(x, np.clip(u_rl, plant.action_low, plant.action_high))
                            t_total += time.thread_time() - t0
                            _, _, terminated, truncated, info = base.step(base.normalized_action(res.u))
                            ob = flt.observe(info["x"])
                            J += info["state_cost"]
                            steps += 1
                            viol += ob.violated
                            slack += res.slack > 0.0
                            x, done = info["x"], terminated or truncated
                    rows.append({"env": env, "plant": plant_name, "proposer": proposer, "margin": margin,
                                 "J": J / episodes, "steps": steps, "violations": viol, "slack_steps": slack,
                                 "us": 1e6 * t_total / steps,
                                 "solves": float(np.mean(flt.solves)) if margin == "cone" else 1.0})
    return rows


# ----------------------------------------------------------------------------- reduction
def _final_j(s: dict[str, Any]) -> float:
    return float(s["final"]["mean"]["cost_J"])


def _ms(values: list[float], digits: int = 3) -> str:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    return "–" if not v.size else f"{v.mean():.{digits}g} ± {v.std():.2g}"


def reduce(out: Path, keys: dict, envs: tuple[str, ...]) -> list[dict[str, Any]]:
    """One row per system, plant and model that has summaries."""
    return [r for env in envs for plant in plants(env) for model in MODELS
            if (r := _row(out, keys, env, plant, model)) is not None]


def sized_rows(out: Path, keys: dict, envs: tuple[str, ...]) -> list[dict[str, Any]]:
    """The trained rows of the other sizes of bias (:data:`SIZED`), each with its scale."""
    rows = []
    for env in envs:
        for path, scale in SIZED[env]:
            if (r := _row(out, keys, path, "both", "learned")) is not None:
                rows.append({**r, "system": env, "scale": scale})
    return rows


def _row(out: Path, keys: dict, env: str, plant: str, model: str) -> dict[str, Any] | None:
    from sacclf_core.studies.executor import load_summary

    sums = [s for k in keys.get((env, plant, model), ()) if (s := load_summary(out, k)) is not None]
    if not sums:
        return None
    base = {w: load_summary(out, keys[(env, plant, w)][0]) if (env, plant, w) in keys else None
            for w in ("lqr", f"clf-qp {model}")}  # the baselines this row shows
    c = [s["counts"] for s in sums]
    late_steps = [x["steps"] - x["early_steps"] for x in c]
    return {
        "env": env, "plant": plant, "model": model, "seeds": len(sums),
        "early": [x["early_violations"] / max(x["early_steps"], 1) for x in c],
        "late": [(x["violations"] - x["early_violations"]) / max(n, 1) for x, n in zip(c, late_steps, strict=True)],
        "slack": [x["slack_steps"] / max(x["steps"], 1) for x in c],
        "learned_share": [x.get("learned_steps", 0) / max(x["steps"], 1) for x in c],
        "J": [_final_j(s) for s in sums],
        "J_lqr": _final_j(base["lqr"]) if base["lqr"] else math.nan,
        "J_alone": _final_j(b) if (b := base[f"clf-qp {model}"]) else math.nan,
        "alone_viol": (float(b["final"]["mean"]["violation_rate"]) if b else math.nan),
        "eta0": sums[0]["config"]["filter"]["eta0"],
        "prediction": [s["counts"].get("prediction") for s in sums],
    }


def _pct(values: list[float]) -> str:
    v = np.asarray(values, dtype=float)
    return f"{100 * v.mean():.2f} % (max {100 * v.max():.2f})"


def render(rows: list[dict[str, Any]], bounds: list[dict[str, Any]], out_md: Path, argv: list[str],
           out: Path, log: list[dict[str, Any]], cones: list[dict[str, Any]] = (),
           sized: list[dict[str, Any]] = (), scales: list[dict[str, Any]] = ()) -> None:
    cmd = f"python benchmarks/mismatch_bench.py {shlex.join(a for a in argv if a != '--render-only')}".rstrip()
    lines = [
        "# Safe on the real plant: the learned mismatch model",
        "",
        f"`{cmd}` (`sacclf bench mismatch` runs the same script; `--render-only` redraws from the summaries in "
        f"`{out.relative_to(HERE.parent) if out.is_relative_to(HERE.parent) else out}/summaries/`, shared with the "
        "studies).",
        "",
        "SAC-CLF with the project's defaults, 5,000 training steps (the paper profile), 5 seeds a row; the filter "
        "at the paper's values: eta0 0.1 on the nominal plant (Table 1) and the adaptive study's strict constant "
        "rate under bias (Table 2: NCT 0.1, satellite 0.3), omega_eta 0, beta 0, K_eps 1e8. *learned*: "
        "`filter.model=learned` (the default: the nominal model plus the online correction, the condition "
        "tightened by kappa 4 times its predictive spread); *nominal*: `filter.model=nominal`, the filter before "
        "the learned model. A violation is a training step with V(e_k+1) > V(e_k) exp(-eta dt) + 1e-3 V(e_k) + "
        "1e-8 (docs/ARCHITECTURE.md, decision 7), counted from `steps.jsonl` on every step; rates are the mean "
        "over seeds (max over seeds in brackets). J: the state cost of the final policy through its filter, 10 "
        "shared start states, mean ± std over seeds; LQR and the filter alone (zero reference) on the same starts.",
        "",
        "## Violations and cost on every plant",
        "",
        "| system | plant | eta0 | filter model | violations, steps 1-1,000 | violations, steps 1,001-5,000 | slack "
        "steps | steps with the learned model acting | final J | LQR J | filter alone: J, violations |",
        "|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['env']} | {r['plant']} | {r['eta0']:g} | {r['model']} | {_pct(r['early'])} | "
                     f"{_pct(r['late'])} | {_pct(r['slack'])} | {100 * np.mean(r['learned_share']):.1f} % | "
                     f"{_ms(r['J'])} | {r['J_lqr']:.3g} | {r['J_alone']:.3g}, {100 * r['alone_viol']:.1f} % |")
    lines += ["", *verdict_lines(rows), "",
              "## The one-step prediction of V, held out", "",
              "Every training step predicts V at the next state before the model sees that step (so each "
              "prediction is on a held-out transition): the nominal model's prediction and, with the learned "
              "model, the corrected one. |V_next - V_pred| / V over the steps after the first 1,000, percentiles "
              "pooled per seed and averaged over seeds; *inside the margin*: the share of the steps where the "
              "learned model acted on which the measured V_next stayed within its margin, "
              "sqrt(V_next) <= sqrt(V_pred) + margin.", "",
              "| system | plant | nominal model p50 / p95 / p99 | learned model p50 / p95 / p99 | inside the margin |",
              "|---|---|---:|---:|---:|"]
    for r in rows:
        preds = [p for p in r["prediction"] if p]
        if r["model"] != "learned" or not preds:
            continue
        nom = np.mean([p["nominal"] for p in preds], axis=0)
        own = np.mean([p["model"] for p in preds], axis=0)
        inside = sum(p["margin_covered"] for p in preds) / max(sum(p["margin_checked"] for p in preds), 1)
        lines.append(f"| {r['env']} | {r['plant']} | {' / '.join(f'{v:.2g}' for v in nom)} | "
                     f"{' / '.join(f'{v:.2g}' for v in own)} | {100 * inside:.2f} % |")
    lines += ["", "## A known bound, from the first step", "",
              f"No training: uniformly random proposals on the box through the filter, {BOUND_SEEDS} seeds of "
              f"{BOUND_EPISODES} episodes per plant. *nominal + bound*: the nominal model with `filter.mismatch_bound` "
              "a true bound of the plant's one-step error |e(x_next) - e_pred| (the largest over 20,000 seeded "
              "states and commands of the region, plus 10 %; *largest error / bound* is over every step taken, "
              "so <= 1 means the bound held). The condition then holds for every mismatch within the bound, so "
              "a step can break the rate only where no command meets the tightened condition, where the QP "
              "reports slack.", "",
              "| system | plant | filter | bound | steps | violations | violations without slack | slack steps | "
              "largest error / bound |",
              "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for b in bounds:
        bound, worst = ("", "") if b["bound"] is None else (f"{b['bound']:.3g}", f"{b['worst']:.3f}")
        lines.append(f"| {b['env']} | {b['plant']} | {b['filter']} | {bound} | {b['steps']} | {b['violations']} | "
                     f"{b['violations_without_slack']} | {b['slack_steps']} | {worst} |")
    if cones:
        lines += ["", "## The margin: bounded over the box, or the exact cone", "",
                  "The learned margin depends on the command through the parameter uncertainty w(x, u), which "
                  "makes the exact condition a second-order cone. The filter bounds w over the box (the condition "
                  "stays in the exact solver's family, compiled); *cone* meets the exact margin at a fixed point "
                  "instead (the solve repeated with the margin at its last command until the command moves by less "
                  "than the chord's tolerance, at most 8 solves; `cone_filter` in this script, on the Python path, "
                  "not a part of the library). No training: the filter alone (a zero proposal, which explores "
                  "nothing) and LQR's commands through it, 3 episodes per plant, the model learning from no data as "
                  "it goes. J: the state cost per episode. Time: the calling thread's CPU time per filter() call. "
                  "For the filter alone a lower J means a more conservative filter (it pushes harder than the "
                  "condition needs), not a better one.", "",
                  "| system | plant | proposer | margin | J | violations | slack steps | us per call | solves per "
                  "call |", "|---|---|---|---|---:|---:|---:|---:|---:|"]
        for c in cones:
            lines.append(f"| {c['env']} | {c['plant']} | {c['proposer']} | {c['margin']} | {c['J']:.4g} | "
                         f"{c['violations']} of {c['steps']} | {c['slack_steps']} | {c['us']:.0f} | "
                         f"{c['solves']:.2f} |")
    if sized or scales:
        lines += ["", "## Other sizes of bias", "",
                  "The presets fix one size of mismatch each. *Trained*: SAC-CLF with the defaults on the plants of "
                  "`examples/biased.py` (user systems reached by their import path: the built-in plant with "
                  "*scale* times the presets' deviation from the model, under the combined preset `both`; NCT "
                  "0.5: actuator gain 0.85, drift 0.25; 2: gain 0.4, drift 1.0; the satellite 0.5: inertia x (1.15, "
                  "0.95, 1.1), torque (0.01, -0.01, 0.005) N m; 2: x (1.6, 0.8, 1.4), (0.04, -0.04, 0.02) N m), "
                  f"{SIZE_SEEDS} seeds a row, as above.", "",
                  "| system | scale | seeds | violations, steps 1-1,000 | violations, steps 1,001-5,000 | "
                  "slack steps | final J | LQR J | filter alone: J, violations |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for r in sized:
            lines.append(f"| {r['system']} | {r['scale']:g} | {r['seeds']} | {_pct(r['early'])} | {_pct(r['late'])} | "
                         f"{_pct(r['slack'])} | {_ms(r['J'])} | {r['J_lqr']:.3g} | {r['J_alone']:.3g}, "
                         f"{100 * r['alone_viol']:.1f} % |")
        lines += ["", f"*Untrained*: every preset at {', '.join(f'{s:g}' for s in SCALES)} times its size, no "
                  f"training: uniformly random proposals on the box (exploration, the hardest proposer) and LQR's "
                  f"commands through the filter, {SCALE_SEEDS} seeds of {SCALE_EPISODES} episodes, the model learning "
                  "from no data as it goes; *late*: the steps after each seed's first 400.", "",
                  "| system | plant | scale | proposer | learned: steps | learned: violations | learned: late (max "
                  "over seeds) | learned: slack steps | nominal: steps | nominal: violations | nominal: late |",
                  "|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
        by = {(c["env"], c["plant"], c["scale"], c["proposer"], c["model"]): c for c in scales}

        def late(c: dict[str, Any]) -> str:
            return "–" if not c["late_steps"] else f"{100 * c['late_violations'] / c['late_steps']:.2f} %"

        for (env, plant, scale, proposer, model), c in by.items():
            if model != "learned":
                continue
            n = by.get((env, plant, scale, proposer, "nominal"))
            nom = ("", "", "") if n is None else (f"{n['steps']}", f"{100 * n['violations'] / n['steps']:.2f} %",
                                                  late(n))
            lines.append(f"| {env} | {plant} | {scale:g} | {proposer} | {c['steps']} | "
                         f"{100 * c['violations'] / c['steps']:.2f} % | {late(c)} ({100 * c['late_max']:.2f}) | "
                         f"{100 * c['slack_steps'] / c['steps']:.2f} % | {nom[0]} | {nom[1]} | {nom[2]} |")
        full = {env: SCALE_SEEDS * SCALE_EPISODES * horizon_of(env)
                for env in dict.fromkeys(c["env"] for c in scales)}
        lines += ["", "*Steps*: of " + ", ".join(f"{v:,} ({k})" for k, v in full.items()) + "; fewer where episodes "
                  "diverged (left the system's region). *–*: no step after the first 400 (every episode diverged "
                  "before)."]
    if log:
        lines += ["", "## Runs", ""]
        lines += [f"- {e['start']}-{e['end']} UTC: {e['ran']} runs ({e['skipped']} found done), {e['workers']} "
                  f"workers, {e['wall_s'] / 60:.0f} min, load average {e['load'][0]:.1f} -> {e['load'][1]:.1f}"
                  for e in log]
    out_md.write_text("\n".join(lines) + "\n")


def verdict_lines(rows: list[dict[str, Any]]) -> list[str]:
    """The issue's targets, judged from the rows: the rate after step 1,000 under bias, the nominal plant
    unchanged, and the cost under bias against the nominal model's."""
    out = ["| claim | system | verdict | numbers |", "|---|---|---|---|"]
    by = {(r["env"], r["plant"], r["model"]): r for r in rows}
    for env in dict.fromkeys(r["env"] for r in rows):
        biased = [r for r in rows if r["env"] == env and r["plant"] != "none" and r["model"] == "learned"]
        if biased:
            worst = max(max(r["late"]) for r in biased)
            out.append(f"| violations after step 1,000 at most 1 % on every seed of every bias preset | {env} | "
                       f"{'met' if worst <= 0.01 else 'not met'} | largest {100 * worst:.2f} % |")
        a, b = by.get((env, "none", "learned")), by.get((env, "none", "nominal"))
        if a and b:
            (ma, sa), (mb, sb) = (np.mean(a["J"]), np.std(a["J"])), (np.mean(b["J"]), np.std(b["J"]))
            v = max(max(a["early"]), max(a["late"]))
            ok = abs(ma - mb) <= max(sa, sb) and v == 0.0
            out.append(f"| the nominal plant unchanged: 0 violations, J within the seeds' spread | {env} | "
                       f"{'met' if ok else 'not met'} | violations {100 * v:.2f} %; J {ma:.3g} ± {sa:.2g} (learned) vs "
                       f"{mb:.3g} ± {sb:.2g} (nominal) |")
        for r in biased:
            n = by.get((env, r["plant"], "nominal"))
            if n:
                ma, mb, sb = np.mean(r["J"]), np.mean(n["J"]), np.std(n["J"])
                out.append(f"| J under bias no worse than the nominal model's | {env}, {r['plant']} | "
                           f"{'met' if ma <= mb + sb else 'not met'} | {ma:.3g} (learned) vs {mb:.3g} ± {sb:.2g} |")
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--envs", default=",".join(ENVS), help="comma list of the systems")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="summaries and run records (shared with the studies)")
    p.add_argument("--results", type=Path, default=RESULTS / "mismatch.md", help="the table to write")
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--render-only", action="store_true")
    a = p.parse_args(argv)
    envs = tuple(e for e in a.envs.split(",") if e)
    if bad := [e for e in envs if e not in ENVS]:
        p.error(f"unknown system(s) {bad} in --envs; known: {list(ENVS)}")
    tasks, keys = plan(a.seeds, envs)
    log_path = a.out / "mismatch_invocations.jsonl"
    if not a.render_only:
        import datetime
        import os

        from sacclf_core.studies.backends import make_backend
        from sacclf_core.studies.executor import execute

        t0, load0 = time.perf_counter(), os.getloadavg()[0]
        start = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M")

        def progress(done: int, total: int, task: Any, outcome: Any) -> None:
            print(f"[{done}/{total}] {task.name}: {outcome.status} ({outcome.wall_time:.0f} s)", flush=True)

        outcomes = execute(tasks, a.out, workers=a.workers, progress=progress,
                           backend=make_backend(a.backend, workers=a.workers), retries=1)
        skipped = sum(o.status == "skipped" for o in outcomes)
        if len(outcomes) > skipped:
            entry = {"start": start, "end": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M"),
                     "wall_s": time.perf_counter() - t0, "ran": len(outcomes) - skipped, "skipped": skipped,
                     "workers": a.workers, "load": [load0, os.getloadavg()[0]]}
            with log_path.open("a") as f:
                f.write(json.dumps(entry) + "\n")
    extra = {}
    for name, fn in (("bounds", bound_rows), ("cones", cone_rows), ("scales", scale_rows)):  # no training
        path = a.out / f"mismatch_{name}.json"
        if a.render_only and path.is_file():
            extra[name] = json.loads(path.read_text())
        else:
            extra[name] = fn(envs)
            path.write_text(json.dumps(extra[name], indent=1))
    log = [json.loads(line) for line in log_path.read_text().splitlines()] if log_path.exists() else []
    a.results.parent.mkdir(parents=True, exist_ok=True)
    render(reduce(a.out, keys, envs), extra["bounds"], a.results, argv, a.out, log, extra["cones"],
           sized_rows(a.out, keys, envs), extra["scales"])
    print(a.results.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
