"""Training speed: env steps per second of SAC-CLF versus plain SAC, side by side in one run.

For each environment (nominal NCT and satellite) the benchmark trains three variants with the
same network, seed and SAC settings through the project's runner
(:class:`sacclf_core.training.Runner`, the code path ``sacclf train`` uses, run record and
telemetry included): plain SAC, SAC-CLF with the default (sampled-data) CLF condition, and
SAC-CLF with the paper's continuous condition. Their order rotates over ``--repeats`` rounds so
that a slow spell on the shared machine hits all of them. It reports the median steps/s of each
and the ratios to plain SAC (median of the per-round ratios). A second table times the
environment alone (random actions, no learning): each filter wrapper against the monitoring
wrapper plain SAC runs with, to show what the filter itself costs per step.

Usage::

    python benchmarks/train_bench.py                 # ~5 min on 2 idle cores
    python benchmarks/train_bench.py --quick         # smoke run
    sacclf bench train
"""

from __future__ import annotations

import argparse
import logging
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "train.md"


#: variant name -> (use_filter, filter.condition)
VARIANTS: dict[str, tuple[bool, str | None]] = {
    "SAC": (False, None),
    "SAC-CLF sampled": (True, "sampled"),
    "SAC-CLF continuous": (True, "continuous"),
}


def _overrides(variant: str) -> list[str]:
    use_filter, condition = VARIANTS[variant]
    return [f"use_filter={str(use_filter).lower()}"] + ([f"filter.condition={condition}"] if condition else [])


def train_speed(env: str, variant: str, *, steps: int, learning_starts: int, seed: int, root: Path,
                tag: str) -> tuple[float, float]:
    """(env steps per wall second, env steps per CPU second of this process) of one short run."""
    from sacclf_core.config import RunConfig
    from sacclf_core.training import Runner

    cfg = RunConfig.for_env(env).with_overrides([
        f"total_steps={steps}", f"sac.learning_starts={learning_starts}", f"seed={seed}",
        "final_eval=false", "checkpoint_interval=0", *_overrides(variant),
    ])
    runner = Runner(cfg, root / tag)
    t0, c0 = time.perf_counter(), time.process_time()
    summary = runner.run()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    assert summary.steps == steps
    return steps / wall, steps / cpu


def env_speed(env: str, variant: str, *, steps: int, seed: int) -> float:
    """Env steps per CPU second of the wrapped environment alone, random actions, no learning."""
    from sacclf_core.config import RunConfig
    from sacclf_core.training import build_clf, build_env, build_system

    cfg = RunConfig.for_env(env).with_overrides(_overrides(variant))
    system = build_system(cfg.env)
    wrapped = build_env(system, build_clf(system, cfg.clf), cfg.env, cfg.filter, use_filter=cfg.use_filter)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, size=(steps, system.m)).astype(np.float32)
    wrapped.reset(seed=seed)
    t0 = time.process_time()
    for a in actions:
        _, _, term, trunc, _ = wrapped.step(a)
        if term or trunc:
            wrapped.reset()
    return steps / (time.process_time() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=800, help="training steps per run (default 800)")
    ap.add_argument("--learning-starts", type=int, default=200, help="warm-up steps before updates (default 200)")
    ap.add_argument("--repeats", type=int, default=2, help="rounds per env, order rotated (default 2)")
    ap.add_argument("--env-steps", type=int, default=2000, help="steps of the env-only timing (default 2000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="smoke run: 400 steps, 1 round")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.learning_starts, args.repeats, args.env_steps = 400, 100, 1, 2000
    logging.basicConfig(level=logging.WARNING)

    import torch

    from sacclf_core.config import SacConfig

    t_start = time.perf_counter()
    train_rows: list[dict[str, Any]] = []
    env_rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="sacclf-train-bench-") as tmp:
        root = Path(tmp)
        names = list(VARIANTS)
        for env in ("nct", "satellite"):
            wall: dict[str, list[float]] = {v: [] for v in names}
            cpu: dict[str, list[float]] = {v: [] for v in names}
            ratios: dict[str, list[float]] = {v: [] for v in names}
            wall_ratios: dict[str, list[float]] = {v: [] for v in names}
            for r in range(args.repeats):
                order = names[r % len(names):] + names[:r % len(names)]
                got = {v: train_speed(env, v, steps=args.steps, learning_starts=args.learning_starts,
                                      seed=args.seed, root=root, tag=f"{env}-{r}-{i}") for i, v in enumerate(order)}
                for v in names:
                    wall[v].append(got[v][0])
                    cpu[v].append(got[v][1])
                    ratios[v].append(got[v][1] / got["SAC"][1])
                    wall_ratios[v].append(got[v][0] / got["SAC"][0])
                print(f"{env} round {r}: " + ", ".join(f"{v} {got[v][0]:.1f} steps/s wall, {got[v][1]:.1f} per CPU s"
                                                       for v in names), file=sys.stderr)
            train_rows.append({"env": env, "cpu": {v: statistics.median(cpu[v]) for v in names},
                               "wall": {v: statistics.median(wall[v]) for v in names},
                               "ratio": {v: statistics.median(ratios[v]) for v in names},
                               "wall_ratio": {v: statistics.median(wall_ratios[v]) for v in names},
                               "ratios": ratios})
            e: dict[str, list[float]] = {v: [] for v in names}
            for r in range(max(args.repeats, 2)):
                for v in names[r % len(names):] + names[:r % len(names)]:
                    e[v].append(env_speed(env, v, steps=args.env_steps, seed=args.seed))
            env_rows.append({"env": env, "speed": {v: statistics.median(e[v]) for v in names}})
    elapsed = time.perf_counter() - t_start
    sac = SacConfig()
    lines = [
        "# Training speed: SAC-CLF vs plain SAC",
        "",
        "Written by `benchmarks/train_bench.py` (`sacclf bench train`); every number below was measured in "
        "this one run.",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread(s), "
        f"Python {platform.python_version()}, torch {torch.__version__}. Wall time {elapsed:.0f} s.",
        f"Each run: {args.steps} env steps through `Runner` (run record and telemetry on), "
        f"learning_starts={args.learning_starts}, net {list(sac.net_arch)}, batch {sac.batch_size}, "
        f"seed {args.seed}; {args.repeats} round(s) per env with the order rotated; medians.",
        "",
        "Speed is env steps per CPU second of the training process (`time.process_time`, one torch thread): on "
        "a machine shared with other jobs the wall-clock rate mostly measures the neighbours, the CPU rate "
        "measures the work. The wall-clock rates of the same runs are in the last columns.",
        "",
        "| env | plain SAC steps/CPU-s | SAC-CLF sampled | SAC-CLF continuous | sampled / SAC | continuous / SAC | "
        "per-round ratios (sampled; continuous) | wall steps/s (SAC, sampled, continuous) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | --- | --- |",
    ]
    for row in train_rows:
        sp, ra, w = row["cpu"], row["ratio"], row["wall"]
        per = "; ".join(", ".join(f"{x:.3f}" for x in row["ratios"][v]) for v in ("SAC-CLF sampled",
                                                                                  "SAC-CLF continuous"))
        lines.append(f"| {row['env']} | {sp['SAC']:.1f} | {sp['SAC-CLF sampled']:.1f} | "
                     f"{sp['SAC-CLF continuous']:.1f} | {ra['SAC-CLF sampled']:.3f} | "
                     f"{ra['SAC-CLF continuous']:.3f} | {per} | "
                     f"{w['SAC']:.1f}, {w['SAC-CLF sampled']:.1f}, {w['SAC-CLF continuous']:.1f} |")
    lines += [
        "",
        f"Environment alone ({args.env_steps} random-action steps, no learning, per CPU second): each filter "
        "wrapper against the monitoring wrapper plain SAC trains with (it computes V and the CLF condition but "
        "changes nothing).",
        "",
        "| env | monitor only steps/CPU-s | sampled filter | continuous filter | "
        "sampled cost per step (ms) | continuous cost per step (ms) |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in env_rows:
        sp = row["speed"]
        c_s = (1 / sp["SAC-CLF sampled"] - 1 / sp["SAC"]) * 1e3
        c_c = (1 / sp["SAC-CLF continuous"] - 1 / sp["SAC"]) * 1e3
        lines.append(f"| {row['env']} | {sp['SAC']:.0f} | {sp['SAC-CLF sampled']:.0f} | "
                     f"{sp['SAC-CLF continuous']:.0f} | {c_s:.3f} | {c_c:.3f} |")
    lines.append("")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
