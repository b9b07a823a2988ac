"""Training speed: env steps per second of SAC-CLF versus plain SAC, side by side in one run.

For each environment (nominal NCT and satellite) the benchmark trains the two variants with the
same network, seed and SAC settings through the project's runner
(:class:`sacclf_core.training.Runner`, the code path ``sacclf train`` uses, run record and
telemetry included), alternating their order over ``--repeats`` rounds so that a slow spell on
the shared machine hits both. It reports the median steps/s of each and their ratio (the median
of the per-round ratios). A second table times the environment alone (random actions, no
learning): the CLF-QP filter wrapper against the monitoring wrapper plain SAC runs with, to show
what the filter itself costs per step.

Usage::

    python benchmarks/train_bench.py                 # ~6 min on 2 cores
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


def train_speed(env: str, use_filter: bool, *, steps: int, learning_starts: int, seed: int, root: Path,
                tag: str) -> float:
    """Env steps per second of one short training run through the Runner."""
    from sacclf_core.config import RunConfig
    from sacclf_core.training import Runner

    cfg = RunConfig.for_env(env).with_overrides([
        f"total_steps={steps}", f"sac.learning_starts={learning_starts}", f"seed={seed}",
        f"use_filter={str(use_filter).lower()}", "final_eval=false", "checkpoint_interval=0",
    ])
    runner = Runner(cfg, root / tag)
    t0 = time.perf_counter()
    summary = runner.run()
    wall = time.perf_counter() - t0
    assert summary.steps == steps
    return steps / wall


def env_speed(env: str, use_filter: bool, *, steps: int, seed: int) -> float:
    """Env steps per second of the wrapped environment alone, random actions, no learning."""
    from sacclf_core.config import RunConfig
    from sacclf_core.training import build_clf, build_env, build_system

    cfg = RunConfig.for_env(env)
    system = build_system(cfg.env)
    wrapped = build_env(system, build_clf(system, cfg.clf), cfg.env, cfg.filter, use_filter=use_filter)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, size=(steps, system.m)).astype(np.float32)
    wrapped.reset(seed=seed)
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = wrapped.step(a)
        if term or trunc:
            wrapped.reset()
    return steps / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000, help="training steps per run (default 3000)")
    ap.add_argument("--learning-starts", type=int, default=500, help="warm-up steps before updates (default 500)")
    ap.add_argument("--repeats", type=int, default=3, help="rounds per env, order alternated (default 3)")
    ap.add_argument("--env-steps", type=int, default=20_000, help="steps of the env-only timing (default 20000)")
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
        for env in ("nct", "satellite"):
            speeds: dict[bool, list[float]] = {True: [], False: []}
            ratios = []
            for r in range(args.repeats):
                order = (True, False) if r % 2 == 0 else (False, True)
                got = {}
                for uf in order:
                    got[uf] = train_speed(env, uf, steps=args.steps, learning_starts=args.learning_starts,
                                          seed=args.seed, root=root, tag=f"{env}-{r}-{uf}")
                    speeds[uf].append(got[uf])
                ratios.append(got[True] / got[False])
                print(f"{env} round {r}: SAC-CLF {got[True]:.0f} steps/s, SAC {got[False]:.0f} steps/s, "
                      f"ratio {ratios[-1]:.3f}", file=sys.stderr)
            train_rows.append({"env": env, "clf": statistics.median(speeds[True]),
                               "sac": statistics.median(speeds[False]), "ratio": statistics.median(ratios),
                               "ratios": ratios})
            e = {uf: [] for uf in (True, False)}
            for r in range(max(args.repeats, 2)):
                for uf in ((True, False) if r % 2 == 0 else (False, True)):
                    e[uf].append(env_speed(env, uf, steps=args.env_steps, seed=args.seed))
            env_rows.append({"env": env, "clf": statistics.median(e[True]), "sac": statistics.median(e[False])})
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
        f"seed {args.seed}; {args.repeats} round(s) per env with the order alternated; medians.",
        "",
        "| env | SAC-CLF steps/s | plain SAC steps/s | SAC-CLF / SAC | per-round ratios |",
        "| --- | ---: | ---: | ---: | --- |",
    ]
    for row in train_rows:
        lines.append(f"| {row['env']} | {row['clf']:.0f} | {row['sac']:.0f} | {row['ratio']:.3f} | "
                     + ", ".join(f"{x:.3f}" for x in row["ratios"]) + " |")
    lines += [
        "",
        f"Environment alone ({args.env_steps} random-action steps, no learning): the CLF-QP filter wrapper "
        "against the monitoring wrapper plain SAC trains with (it computes V and the CLF condition but "
        "changes nothing).",
        "",
        "| env | with filter steps/s | monitor only steps/s | filter cost per step (us) |",
        "| --- | ---: | ---: | ---: |",
    ]
    for row in env_rows:
        cost = (1 / row["clf"] - 1 / row["sac"]) * 1e6
        lines.append(f"| {row['env']} | {row['clf']:.0f} | {row['sac']:.0f} | {cost:.1f} |")
    lines.append("")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
