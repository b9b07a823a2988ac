"""How the default SAC network size and torch thread count were chosen, measured in one run.

1. **torch threads.** For each network, fill a replay buffer with random NCT transitions and time
   SAC gradient steps (batch 256) with ``torch.set_num_threads(1)`` and ``(2)``, alternated.
2. **network size.** Train SAC-CLF and plain SAC on nominal NCT through the runner for
   ``--steps`` steps with each network and each seed, then evaluate the deterministic policy
   (with the filter, and without it) from the same initial states; LQR is the reference (NCT's
   optimum is about LQR's cost for these initial states). Reports steps/s and cost J.

Usage::

    python benchmarks/train_defaults.py            # ~5 min on 2 idle cores
    python benchmarks/train_defaults.py --quick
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import publish

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "train_defaults.md"


def grad_step_ms(net: list[int], threads: int, *, steps: int, seed: int = 0) -> float:
    """Milliseconds per SAC gradient step (batch 256) with ``threads`` torch threads."""
    import torch

    from sacclf_core.config import RunConfig
    from sacclf_core.training import SACCLF, build_clf, build_env, build_system

    torch.set_num_threads(threads)
    cfg = RunConfig.for_env("nct")
    system = build_system(cfg.env)
    env = build_env(system, build_clf(system, cfg.clf), cfg.env, cfg.filter, use_filter=True)
    model = SACCLF("MlpPolicy", env, learning_starts=1000, batch_size=256, seed=seed,
                   policy_kwargs={"net_arch": net}, device="cpu")
    model.learn(1000)  # warm-up only: fills the buffer with 1000 random transitions, no updates
    model.train(gradient_steps=20, batch_size=256)
    t0 = time.perf_counter()
    model.train(gradient_steps=steps, batch_size=256)
    return (time.perf_counter() - t0) / steps * 1e3


def learn(net: list[int], seed: int, use_filter: bool, *, steps: int, episodes: int, root: Path) -> dict[str, Any]:
    from sacclf_core.config import RunConfig
    from sacclf_core.training import Runner

    cfg = RunConfig.for_env("nct").with_overrides([
        f"total_steps={steps}", f"seed={seed}", "sac.net_arch=" + ",".join(map(str, net)),
        f"eval_episodes={episodes}", "checkpoint_interval=0", f"use_filter={str(use_filter).lower()}",
    ])
    runner = Runner(cfg, root / f"{'x'.join(map(str, net))}-{seed}-{use_filter}")
    t0, c0 = time.perf_counter(), time.process_time()
    s = runner.run()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ev = s.evaluation
    return {"net": net, "seed": seed, "algo": "SAC-CLF" if use_filter else "SAC", "steps_per_s": steps / wall,
            "steps_per_cpu_s": steps / cpu,
            "J_filtered": ev["policy_filtered"]["cost_J"], "J_unfiltered": ev["policy_unfiltered"]["cost_J"],
            "len_unfiltered": ev["policy_unfiltered"]["length"], "J_lqr": ev["lqr"]["cost_J"],
            "return_filtered": ev["policy_filtered"]["return_"], "return_lqr": ev["lqr"]["return_"],
            "train_slack_rate": s.slack_rate}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--grad-steps", type=int, default=300)
    ap.add_argument("--nets", default="64x64,256x256")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.seeds, args.episodes, args.grad_steps = 1500, 1, 2, 50
    nets = [[int(w) for w in n.split("x")] for n in args.nets.split(",")]
    logging.basicConfig(level=logging.WARNING)
    import torch

    t_start = time.perf_counter()
    thread_rows = []
    for net in nets:
        ms: dict[int, list[float]] = {1: [], 2: []}
        for r in range(2):
            for th in ((1, 2) if r % 2 == 0 else (2, 1)):
                ms[th].append(grad_step_ms(net, th, steps=args.grad_steps))
        thread_rows.append((net, statistics.median(ms[1]), statistics.median(ms[2])))
        print(f"threads {net}: 1 -> {thread_rows[-1][1]:.2f} ms, 2 -> {thread_rows[-1][2]:.2f} ms", file=sys.stderr)
    torch.set_num_threads(1)
    learn_rows = []
    with tempfile.TemporaryDirectory(prefix="sacclf-defaults-") as tmp:
        for seed in range(args.seeds):
            for use_filter in (True, False):
                for net in nets:
                    row = learn(net, seed, use_filter, steps=args.steps, episodes=args.episodes, root=Path(tmp))
                    learn_rows.append(row)
                    print(row, file=sys.stderr)
    elapsed = time.perf_counter() - t_start
    lines = [
        "# Default SAC network size and torch threads",
        "",
        "Written by `benchmarks/train_defaults.py`; every number below was measured in this one run "
        f"(wall time {elapsed:.0f} s, {platform.machine()}, torch {torch.__version__}, a machine shared with "
        "other jobs).",
        "",
        f"## torch threads: wall ms per SAC gradient step (batch 256, median of 2, {args.grad_steps} steps each)",
        "",
        "| net | 1 thread | 2 threads | 2 / 1 |",
        "| --- | ---: | ---: | ---: |",
    ]
    for net, m1, m2 in thread_rows:
        lines.append(f"| {net} | {m1:.2f} | {m2:.2f} | {m2 / m1:.2f} |")
    lines += [
        "",
        f"## network size: SAC-CLF and plain SAC on nominal NCT, {args.steps} steps, then {args.episodes} "
        "deterministic evaluation episodes",
        "",
        "cost J = the paper's state cost over the 10 s episode; 'unfiltered' runs the same policy without the "
        "filter (length < 200 means it diverged).",
        "",
        "| trained as | net | seed | steps per CPU s (wall steps/s) | J with filter | J without filter | "
        "episode length without filter | J of LQR |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in learn_rows:
        lines.append(f"| {r['algo']} | {r['net']} | {r['seed']} | "
                     f"{r['steps_per_cpu_s']:.1f} ({r['steps_per_s']:.1f}) | {r['J_filtered']:.3f} | "
                     f"{r['J_unfiltered']:.3f} | {r['len_unfiltered']:.0f} | {r['J_lqr']:.3f} |")
    lines += ["", "| trained as | net | median steps per CPU s | median J with filter | median J without filter |",
              "| --- | --- | ---: | ---: | ---: |"]
    for algo in ("SAC-CLF", "SAC"):
        for net in nets:
            rs = [r for r in learn_rows if r["net"] == net and r["algo"] == algo]
            lines.append(f"| {algo} | {net} | {statistics.median(r['steps_per_cpu_s'] for r in rs):.1f} | "
                         f"{statistics.median(r['J_filtered'] for r in rs):.3f} | "
                         f"{statistics.median(r['J_unfiltered'] for r in rs):.3f} |")
    lines.append("")
    publish(args.out, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
