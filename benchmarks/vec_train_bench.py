"""Training with several environments at once: env steps per CPU second of SAC-CLF at sac.n_envs = 1, 4 and 8.

For each system (nominal NCT and satellite) the benchmark trains SAC-CLF (the default sampled
condition) through the project's runner (:class:`sacclf_core.training.Runner`, what ``sacclf
train`` runs, run record and telemetry on) with ``sac.n_envs`` = 1, 4 and 8, and once more with 4
environments and ``sac.gradient_steps=4`` (as many gradient steps per environment step as with one
environment). With N environments SB3 takes N environment steps per vector step and, at the
default ``train_freq=1, gradient_steps=1``, one gradient step per vector step: most of the gain
per environment step is the N-fold fewer updates, the rest the batched filter call
(:mod:`sacclf_core.training.vec_env`) and the batched policy forward pass. The ``gradient_steps=4``
row shows what is left when the updates are not thinned.

The runs are interleaved in one process as in ``benchmarks/train_bench.py``: each in its own
thread, paused, trained ``--chunk`` steps at a time in rotating order, each chunk timed with its
thread's CPU clock; chunks that start in the warm-up are left out. A second table times the
environments alone (random actions, no learning): N plants through :class:`FilteredVecEnv` (one
``filter_batch`` call a step) against SB3's ``DummyVecEnv`` of N ``CLFFilterWrapper``
environments (N ``filter()`` calls a step).

Usage::

    python benchmarks/vec_train_bench.py            # ~4 min on 2 idle cores
    python benchmarks/vec_train_bench.py --quick    # smoke run
    sacclf bench train_vec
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

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import publish
from train_bench import interleaved_speeds

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "train_vec.md"
#: variant -> overrides on top of the defaults (SAC-CLF, sampled condition)
VARIANTS: dict[str, list[str]] = {
    "n_envs=1": [],
    "n_envs=4": ["sac.n_envs=4"],
    "n_envs=8": ["sac.n_envs=8"],
    "n_envs=4, gradient_steps=4": ["sac.n_envs=4", "sac.gradient_steps=4"],
}
ENV_ONLY_N = (1, 4, 8, 64)


def env_only(env: str, n: int, batched: bool, *, steps: int, seed: int) -> float:
    """Env steps per CPU second of N filtered plants, random actions, no learning."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sacclf_core.config import RunConfig
    from sacclf_core.training import build_clf, build_env, build_system
    from sacclf_core.training.vec_env import FilteredVecEnv

    cfg = RunConfig.for_env(env)
    system = build_system(cfg.env)
    clf = build_clf(system, cfg.clf)
    envs = [build_env(system, clf, cfg.env, cfg.filter, use_filter=True) for _ in range(n)]
    vec = FilteredVecEnv(envs) if batched else DummyVecEnv([lambda e=e: e for e in envs])
    vec.seed(seed)
    vec.reset()
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, size=(max(steps // n, 1), n, system.m)).astype(np.float32)
    t0 = time.process_time()
    for a in actions:
        vec.step(a)
    return actions.shape[0] * n / (time.process_time() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=4000, help="training steps per variant (default 4000)")
    ap.add_argument("--learning-starts", type=int, default=200, help="warm-up steps (default 200)")
    ap.add_argument("--chunk", type=int, default=200, help="steps a variant trains before the next (default 200)")
    ap.add_argument("--env-steps", type=int, default=4096, help="steps of each env-only timing (default 4096)")
    ap.add_argument("--env-repeats", type=int, default=3, help="env-only repeats, best kept (default 3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="smoke run")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.learning_starts, args.chunk, args.env_steps, args.env_repeats = 800, 200, 200, 512, 1
    if args.chunk % 8 or args.steps % 8:
        ap.error("--steps and --chunk must be multiples of 8 (the largest n_envs)")
    logging.basicConfig(level=logging.WARNING)
    import torch

    from sacclf_core.config import SacConfig

    t_start = time.perf_counter()
    names = list(VARIANTS)
    load = " ".join(Path("/proc/loadavg").read_text().split()[:3]) if Path("/proc/loadavg").exists() else "?"
    lines = [
        "# Training with several environments: SAC-CLF at sac.n_envs = 1, 4, 8",
        "",
        "Written by `benchmarks/vec_train_bench.py`; every number below was measured in this one run.",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {SacConfig().torch_threads} torch thread(s) per run "
        f"(`sac.torch_threads`), Python "
        f"{platform.python_version()}, torch {torch.__version__}; load average at the start {load}. Each variant: "
        f"SAC-CLF (sampled condition, defaults otherwise) through `Runner`, {args.steps} env steps, "
        f"learning_starts={args.learning_starts}, seed {args.seed}, interleaved in chunks of {args.chunk} env "
        "steps in rotating order (chunks that start in the warm-up left out). Speed: env steps (all "
        "environments) per CPU second of the run's training thread; ratio: median over rounds of the "
        "per-round ratio to n_envs=1.",
        "",
        "| env | rounds | variant | env steps/CPU-s | / n_envs=1, median of rounds | gradient steps per env step |",
        "| --- | ---: | --- | ---: | ---: | ---: |",
    ]
    env_rows = []
    with tempfile.TemporaryDirectory(prefix="sacclf-vec-bench-") as tmp:
        for env in ("nct", "satellite"):
            rounds = interleaved_speeds(env, steps=args.steps, learning_starts=args.learning_starts,
                                        chunk=args.chunk, seed=args.seed, root=Path(tmp), variants=VARIANTS)
            n = min(len(rounds[v]) for v in names)
            cpu = {v: sum(s for s, _, _ in rounds[v][:n]) / sum(c for _, c, _ in rounds[v][:n]) for v in names}
            for v in names:
                ratio = statistics.median((rounds[v][i][0] / rounds[v][i][1])
                                          / (rounds["n_envs=1"][i][0] / rounds["n_envs=1"][i][1]) for i in range(n))
                envs = 1 if v == "n_envs=1" else int(v.split("=")[1].split(",")[0])
                grad = (4 if "gradient_steps=4" in v else 1) / envs
                lines.append(f"| {env} | {n} | {v} | {cpu[v]:.0f} | {ratio:.2f}x | {grad:.3g} |")
            print(f"{env}: " + ", ".join(f"{v} {cpu[v]:.0f}" for v in names), file=sys.stderr)
            speeds: dict[tuple[int, bool], float] = {}
            for _ in range(args.env_repeats):
                for N in ENV_ONLY_N:
                    for batched in (True, False):
                        s = env_only(env, N, batched, steps=args.env_steps, seed=args.seed)
                        speeds[N, batched] = max(speeds.get((N, batched), 0.0), s)
            env_rows.append((env, speeds))
    lines += [
        "",
        f"Environments alone ({args.env_steps} random-action env steps, no learning, per CPU second, best of "
        f"{args.env_repeats}): N plants through `FilteredVecEnv` (one `filter_batch` call a step) and through "
        "SB3's `DummyVecEnv` of N `CLFFilterWrapper` (N `filter()` calls a step).",
        "",
        "| env | N | FilteredVecEnv steps/CPU-s | DummyVecEnv steps/CPU-s | batched / one by one |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for env, speeds in env_rows:
        for N in ENV_ONLY_N:
            b, d = speeds[N, True], speeds[N, False]
            lines.append(f"| {env} | {N} | {b:.0f} | {d:.0f} | {b / d:.2f}x |")
    lines += ["", f"Wall time {time.perf_counter() - t_start:.0f} s.", ""]
    publish(args.out, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
