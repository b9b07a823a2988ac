"""Continuous versus sampled-data CLF condition: measured decrease of V, solve time and cost J.

For each system (nominal NCT and satellite), each condition and each control period dt, runs
filtered episodes of the env's default duration (10 s NCT, 20 s satellite) with three proposal
sources, and counts per step what the measured V did:

* ``random``: proposals uniform in the actuator box (seeded);
* ``sac (X-trained)``: a small SB3 SAC policy trained through the project's runner
  (:class:`sacclf_core.training.runner.Runner`) for ``--train-steps`` steps at the default dt
  with the filter of condition X, then applied deterministically at every dt under both
  conditions.

A step "rose" when V(e_{k+1}) > V(e_k); it "violated" when V(e_{k+1}) > V(e_k) exp(-eta dt)
+ VIOLATION_RTOL V(e_k) + VIOLATION_ATOL (docs/ARCHITECTURE.md, decision 7), counted over feasible
steps (the QP needed no slack). The result is a markdown file (default
``benchmarks/results/sampled.md``); every number in it is measured in this one run.

Usage::

    python benchmarks/sampled_bench.py                 # full table (~40 min on 2 busy cores)
    python benchmarks/sampled_bench.py --quick         # smoke run, 1 episode, dt = 0.05 only
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sacclf_core.clf import design_clf
from sacclf_core.config import EnvConfig, FilterParams, RunConfig, SacConfig
from sacclf_core.envs import ControlEnv
from sacclf_core.safety.filter import VIOLATION_ATOL, VIOLATION_RTOL, CLFQPFilter
from sacclf_core.safety.wrapper import CLFFilterWrapper
from sacclf_core.systems import make_system

log = logging.getLogger("sampled_bench")

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "sampled.md"
CONDITIONS = (("continuous", "rk4"), ("sampled", "rk4"))


@dataclass
class Tally:
    """Counts over all steps of one (system, condition, policy, dt) cell."""

    steps: int = 0
    feasible: int = 0
    rose: int = 0
    violated: int = 0
    slack_steps: int = 0
    solve_time: float = 0.0
    solve_times: list[float] | None = None
    costs: list[float] | None = None
    diverged: int = 0

    def row(self) -> dict[str, float]:
        st = self.solve_times or [math.nan]
        return {
            "steps": self.steps,
            "rose_pct": 100.0 * self.rose / max(self.steps, 1),
            "viol_pct": 100.0 * self.violated / max(self.feasible, 1),
            "slack_pct": 100.0 * self.slack_steps / max(self.steps, 1),
            "solve_us_mean": 1e6 * self.solve_time / max(self.steps, 1),
            "solve_us_median": 1e6 * statistics.median(st),
            "J_mean": statistics.fmean(self.costs) if self.costs else math.nan,
            "diverged": self.diverged,
        }


def run_cell(
    system_name: str,
    params: FilterParams,
    dt: float,
    episodes: int,
    *,
    policy: Any | None,
    seed: int,
) -> Tally:
    """Run ``episodes`` filtered episodes and tally what the measured V did."""
    system = make_system(system_name)
    duration = system.default_horizon * system.default_dt
    horizon = round(duration / dt)
    # a trained policy acts on the observation it was trained on (canonical state, and the CLF
    # condition's features when its run was filter-aware)
    constraint_obs, canonical = (False, False) if policy is None else (policy.constraint_obs, policy.canonical_obs)
    env = CLFFilterWrapper(ControlEnv(system, dt=dt, horizon=horizon, canonical_obs=canonical),
                           clf=design_clf(system), params=params, constraint_obs=constraint_obs)
    env.action_space.seed(seed)
    tally = Tally(solve_times=[], costs=[])
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        J, done = 0.0, False
        while not done:
            action = env.action_space.sample() if policy is None else policy.predict(obs, deterministic=True)[0]
            obs, _, terminated, truncated, info = env.step(action)
            f = info["filter"]
            J += info["cost"]
            tally.steps += 1
            tally.solve_time += f.solve_time
            tally.solve_times.append(f.solve_time)
            tally.rose += bool(f.rose)
            if f.slack > 0.0:
                tally.slack_steps += 1
            else:
                tally.feasible += 1
                tally.violated += bool(f["violated"])
            done = terminated or truncated
            tally.diverged += bool(terminated)
        tally.costs.append(J)
    return tally


def interleaved_solve_times(system_name: str, n: int, seed: int) -> dict[str, float]:
    """Filter wall time per call, both conditions called alternately on the same (x, u_rl).

    Alternating the two on each sample keeps the ratio fair on a machine whose load changes.
    """
    system = make_system(system_name)
    clf = design_clf(system)
    filters = {c: CLFQPFilter(system, clf, FilterParams(condition=c)) for c in ("continuous", "sampled")}
    rng = np.random.default_rng(seed)
    times: dict[str, list[float]] = {c: [] for c in filters}
    for _ in range(n):
        x = system.sample_initial_state(rng)
        u_rl = rng.uniform(system.action_low, system.action_high)
        for c, flt in filters.items():
            t0 = time.perf_counter()
            flt.filter(x, u_rl)
            times[c].append(time.perf_counter() - t0)
    out = {f"{c}_us": 1e6 * statistics.median(t) for c, t in times.items()}
    out["ratio"] = out["sampled_us"] / out["continuous_us"]
    return out


def train_policy(system_name: str, params: FilterParams, steps: int, seed: int) -> Any:
    """Train SB3 SAC through the project's runner with the filter ``params``; returns the model, with
    ``constraint_obs`` and ``canonical_obs`` set to what its observation was."""
    from sacclf_core.training.build import observes_constraint
    from sacclf_core.training.runner import Runner

    sac = SacConfig(learning_starts=min(500, steps // 2), batch_size=128, net_arch=(64, 64))
    env_cfg = EnvConfig(name=system_name, horizon=make_system(system_name).default_horizon)
    cfg = RunConfig(env=env_cfg, filter=params, sac=sac, seed=seed, total_steps=steps, checkpoint_interval=0,
                    final_eval=False, save_replay_buffer=False)
    with tempfile.TemporaryDirectory() as tmp:
        runner = Runner(cfg, Path(tmp) / "run")
        t0 = time.perf_counter()
        runner.run()
        log.info("trained %s / %s for %d steps in %.0f s", system_name, params.condition, steps,
                 time.perf_counter() - t0)
        model = runner.model
        model.constraint_obs, model.canonical_obs = observes_constraint(cfg), cfg.env.canonical_obs
        return model


def fmt(v: float, digits: int = 2) -> str:
    return "nan" if not math.isfinite(v) else f"{v:.{digits}f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", default="nct,satellite")
    ap.add_argument("--dts", default="0.05,0.01,0.002", help="control periods in s, comma separated")
    ap.add_argument("--episodes", type=int, default=3, help="episodes per cell")
    ap.add_argument("--train-steps", type=int, default=3000, help="SAC training steps per system and condition")
    ap.add_argument("--no-sac", action="store_true", help="random proposals only")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="1 episode, dt = 0.05 only, 1000 training steps")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    if args.quick:
        args.episodes, args.dts, args.train_steps = 1, "0.05", 1000
    systems = [s.strip() for s in args.systems.split(",") if s.strip()]
    dts = [float(v) for v in args.dts.split(",")]
    t_start = time.perf_counter()
    rows: list[dict[str, Any]] = []
    for name in systems:
        sources: list[tuple[str, Any]] = [("random", None)]
        if not args.no_sac:
            for condition, predictor in CONDITIONS:
                params = FilterParams(condition=condition, predictor=predictor)
                sources.append((f"sac ({condition}-trained)", train_policy(name, params, args.train_steps, args.seed)))
        for condition, predictor in CONDITIONS:
            params = FilterParams(condition=condition, predictor=predictor)
            for source, policy in sources:
                for dt in dts:
                    t0 = time.perf_counter()
                    tally = run_cell(name, params, dt, args.episodes, policy=policy, seed=args.seed + 1000)
                    row = {"system": name, "condition": condition, "policy": source, "dt": dt, **tally.row()}
                    rows.append(row)
                    log.info("%s %s %s dt=%g: %s (%.0f s)", name, condition, source, dt,
                             {k: round(v, 3) for k, v in tally.row().items()}, time.perf_counter() - t0)
        # The Euler predictor, for the record of why the default predictor is RK4.
        params = FilterParams(condition="sampled", predictor="euler")
        tally = run_cell(name, params, dts[0], args.episodes, policy=None, seed=args.seed + 1000)
        rows.append({"system": name, "condition": "sampled (euler)", "policy": "random", "dt": dts[0], **tally.row()})
    timing = {name: interleaved_solve_times(name, 300, args.seed) for name in systems}
    write_markdown(args, rows, timing, time.perf_counter() - t_start)
    print(f"wrote {args.out}")
    return 0


def write_markdown(
    args: argparse.Namespace, rows: list[dict[str, Any]], timing: dict[str, dict[str, float]], elapsed: float
) -> None:
    cmd = "python benchmarks/sampled_bench.py " + " ".join(sys.argv[1:])
    lines = [
        "# Continuous versus sampled-data CLF condition",
        "",
        f"Command: `{cmd.strip()}` ({elapsed / 60:.1f} min, {platform.processor() or platform.machine()}, "
        f"python {platform.python_version()}). Nominal plants (no bias), eta0 = 0.1, omega_eta = 0, "
        f"beta = 0, K_eps = 1e8, exact solvers (the compiled filter step for both systems). {args.episodes} "
        "episode(s) per cell of the env's default duration (NCT 10 s, satellite 20 s). Load average at the "
        f"end: {' '.join(f'{v:.2f}' for v in os.getloadavg())}.",
        "",
        "* rose: share of steps with V(e_{k+1}) > V(e_k).",
        f"* violated: share of feasible steps (no slack) with V(e_{{k+1}}) > V(e_k) exp(-eta dt) + "
        f"{VIOLATION_RTOL:g} V(e_k) + {VIOLATION_ATOL:g}.",
        "* slack: share of steps where the QP needed slack.",
        "* solve: `FilterResult.solve_time` per step: for the continuous condition the QP solve alone, for the",
        "  sampled one the RK4 predictions, the finite-difference sensitivity and every QP solve. Cells run one",
        "  after another on a shared machine; the interleaved table at the end times whole `filter()` calls of",
        "  both conditions alternately on the same inputs and is the fair speed comparison.",
        "* J: mean episode cost (integral of x'x + u'Ru, or the satellite's e'e + u'u).",
        f"* sac (X-trained): SB3 SAC trained through `sacclf_core.training.runner.Runner` for {args.train_steps} "
        "steps at dt = 0.05 s (seed 0, nets 64x64, batch 128, 500 warm-up steps) with the filter of condition X; "
        "applied deterministically at every dt under both conditions, so that the J of one policy under the two "
        "filters can be compared.",
        "",
        "| system | condition | policy | dt (s) | steps | rose % | violated % | slack % | solve mean (us) "
        "| solve median (us) | J | diverged |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['system']} | {r['condition']} | {r['policy']} | {r['dt']:g} | {r['steps']} | "
            f"{fmt(r['rose_pct'])} | {fmt(r['viol_pct'], 3)} | {fmt(r['slack_pct'])} | {fmt(r['solve_us_mean'], 0)} "
            f"| {fmt(r['solve_us_median'], 0)} | {fmt(r['J_mean'], 3)} | {r['diverged']} |"
        )
    lines += ["", "## Ratios (sampled / continuous, same system, policy and dt)", "",
              "| system | policy | dt (s) | solve time ratio (median) | J ratio |", "| --- | --- | --- | --- | --- |"]
    index = {(r["system"], r["condition"], r["policy"], r["dt"]): r for r in rows}
    for (s, c, p, dt), r in index.items():
        if c != "sampled":
            continue
        base = index.get((s, "continuous", p, dt))
        if base is None:
            continue
        lines.append(f"| {s} | {p} | {dt:g} | {fmt(r['solve_us_median'] / base['solve_us_median'], 1)} | "
                     f"{fmt(r['J_mean'] / base['J_mean'], 3)} |")
    lines += ["", "## Solve time, interleaved (median of 300 random states and proposals, dt = 0.05 s)", "",
              "| system | continuous (us) | sampled (us) | ratio |", "| --- | --- | --- | --- |"]
    for s, t in timing.items():
        lines.append(f"| {s} | {fmt(t['continuous_us'], 1)} | {fmt(t['sampled_us'], 0)} | {fmt(t['ratio'], 0)} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
