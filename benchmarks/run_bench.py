"""A whole training run against stock stable-baselines3: training time of the same steps, back to back.

Each variant trains ``--steps`` steps (default: the satellite, 3,000) in a fresh process, one
variant after the other, ``--rounds`` times with the order rotated each round:

- SAC-CLF with the defaults (policy selection on);
- the defaults with the other SAC update (``sac.fast_update`` flipped);
- the defaults without policy selection (``learn.select_every=0``);
- plain SAC through the lab (``--no-filter``, no selection);
- stock stable-baselines3 SAC on the lab's gymnasium environment (``sacclf/Satellite-v0``) with
  the same networks, batch, warm-up, buffer, learning rate, discount, Polyak rate, torch threads
  and seed, and nothing else.

The training time is the wall time of ``model.learn`` for stock SB3 and of the run's training for
the lab (``summary.json``'s ``wall_time``: from the first training step to the run's end, its
checkpoints and selection included; the final table is off). The ratio to stock SB3 is per round,
then the median over rounds. Afterwards, outside the timed part, each final policy is evaluated
on the shared start states (20 episodes): its J (the state cost), through the filter for SAC-CLF,
without it for plain and stock SAC, beside LQR's on the same starts.

Usage::

    python benchmarks/run_bench.py                 # ~8 min on 2 idle cores
    python benchmarks/run_bench.py --env nct --steps 5000
    python benchmarks/run_bench.py --quick
    sacclf bench run
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import publish

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "run_time.md"
STOCK = "stock SB3 SAC"


def variants(env: str) -> dict[str, list[str]]:
    """Variant name -> overrides of the lab's defaults (None: stock SB3)."""
    from sacclf_core.config import RunConfig

    fused = RunConfig.for_env(env).sac.fast_update
    other = "SB3's update (sac.fast_update=false)" if fused else "fused update (sac.fast_update=true)"
    return {"SAC-CLF, defaults": [], f"SAC-CLF, {other}": [f"sac.fast_update={str(not fused).lower()}"],
            "SAC-CLF, no selection": ["learn.select_every=0"],
            "plain SAC (lab), no selection": ["use_filter=false", "learn.select_every=0"], STOCK: []}


def _evaluate(model: Any, runner: Any, *, use_filter: bool, episodes: int) -> tuple[float, float]:
    """(J of the policy, J of LQR) on the shared start states."""
    from sacclf_core.baselines import LQRController
    from sacclf_core.evaluation import state_feedback_controller, summarize
    from sacclf_core.training.evaluate import SHARED_EVAL_SEED, evaluate_controller, evaluate_policy

    cfg = runner.config
    pol = summarize(evaluate_policy(model, runner.system, runner.clf, cfg, episodes=episodes, use_filter=use_filter,
                                    mismatch=runner.filter.mismatch if use_filter else None))
    lqr = summarize(evaluate_controller(state_feedback_controller(LQRController(runner.system, runner.clf)),
                                        runner.system, runner.clf, cfg.env, cfg.filter, use_filter=False,
                                        episodes=episodes, seed=SHARED_EVAL_SEED))
    return pol["cost_J"], lqr["cost_J"]


def child(variant: str, env: str, steps: int, seed: int, episodes: int) -> dict[str, Any]:
    """Train one variant in this process; its times and the final policy's J."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC

    from sacclf_core.config import RunConfig
    from sacclf_core.training import Runner

    overrides = [f"total_steps={steps}", f"seed={seed}", "final_eval=false", *variants(env)[variant]]
    config = RunConfig.for_env(env).with_overrides(overrides)
    with tempfile.TemporaryDirectory() as tmp:
        runner = Runner(config if variant != STOCK else config.with_overrides(["use_filter=false"]), Path(tmp))
        if variant == STOCK:
            s = config.sac
            torch.set_num_threads(s.torch_threads)
            model = SAC("MlpPolicy", gym.make(f"sacclf/{'NCT' if env == 'nct' else 'Satellite'}-v0"),
                        learning_rate=s.learning_rate, buffer_size=s.buffer_size, learning_starts=s.learning_starts,
                        batch_size=s.batch_size, tau=s.tau, gamma=s.gamma, train_freq=s.train_freq,
                        gradient_steps=s.gradient_steps, policy_kwargs={"net_arch": list(s.net_arch)}, seed=seed,
                        device="cpu")
            t0, c0 = time.perf_counter(), time.process_time()
            model.learn(total_timesteps=steps)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            J, J_lqr = _evaluate(model, runner, use_filter=False, episodes=episodes)
        else:
            c0 = time.process_time()
            summary = runner.run()
            wall, cpu = summary.wall_time, time.process_time() - c0
            J, J_lqr = _evaluate(runner.model, runner, use_filter=config.use_filter, episodes=episodes)
    return {"variant": variant, "wall": wall, "cpu": cpu, "J": J, "J_lqr": J_lqr}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="satellite", choices=["nct", "satellite"])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=20, help="evaluation episodes of each final policy")
    ap.add_argument("--quick", action="store_true", help="smoke run: 300 steps, 1 round")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.rounds, args.episodes = 300, 1, 2
    if args.child:
        print(json.dumps(child(args.child, args.env, args.steps, args.seed, args.episodes)))
        return 0
    names = list(variants(args.env))
    load0, t_start = os.getloadavg(), time.perf_counter()
    rounds: list[dict[str, dict[str, Any]]] = []
    for r in range(args.rounds):
        got = {}
        for name in names[r % len(names):] + names[:r % len(names)]:
            cmd = [sys.executable, __file__, "--child", name, "--env", args.env, "--steps", str(args.steps),
                   "--seed", str(args.seed), "--episodes", str(args.episodes)]
            proc = subprocess.run(cmd, capture_output=True, text=True, check=True)
            got[name] = json.loads(proc.stdout.strip().splitlines()[-1])
            print(f"round {r}: {name}: {got[name]['wall']:.1f} s", file=sys.stderr, flush=True)
        rounds.append(got)
    publish(args.out, _table(args, names, rounds, load0, os.getloadavg(), time.perf_counter() - t_start))
    return 0


def _table(args: argparse.Namespace, names: list[str], rounds: list[dict[str, dict[str, Any]]],
           load0: tuple[float, ...], load1: tuple[float, ...], total: float) -> list[str]:
    import torch

    def med(name: str, key: str) -> float:
        return statistics.median(r[name][key] for r in rounds)

    lines = [
        f"# A whole run against stock stable-baselines3: {args.env}, {args.steps:,} steps",
        "",
        "Written by `benchmarks/run_bench.py` (`sacclf bench run`); every number below was measured in this one run.",
        "",
        f"Command: `python benchmarks/run_bench.py --env {args.env} --steps {args.steps} --rounds {args.rounds} "
        f"--seed {args.seed}`. Machine: {platform.machine()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}, torch {torch.__version__}; load average (1, 5, 15 min) at the start "
        f"{', '.join(f'{v:.1f}' for v in load0)}, at the end {', '.join(f'{v:.1f}' for v in load1)}; "
        f"wall time {total:.0f} s. Each variant ran in a fresh process, one after the other, {args.rounds} rounds "
        "with the order rotated. Training time: see the script's docstring (the lab's run from its first "
        "training step to its end, stock SB3's `learn`); CPU: the process's CPU seconds over the same span "
        "(the lab's includes the run-start certificate). J: the final policy's state cost on the shared "
        f"start states ({args.episodes} episodes), J_LQR: LQR's on the same starts.",
        "",
        "| variant | training time, s (median) | rounds | / stock SB3 (median of rounds) | CPU s | J | J / J_LQR |",
        "| --- | ---: | --- | ---: | ---: | ---: | ---: |",
    ]
    for name in names:
        ratio = statistics.median(r[name]["wall"] / r[STOCK]["wall"] for r in rounds)
        walls = ", ".join(f"{r[name]['wall']:.1f}" for r in rounds)
        Js = [r[name]["J"] for r in rounds]
        lines.append(f"| {name} | {med(name, 'wall'):.1f} | {walls} | {ratio:.2f}x | {med(name, 'cpu'):.1f} | "
                     f"{statistics.median(Js):.3f} | {statistics.median(Js) / med(name, 'J_lqr'):.2f} |")
    sel = statistics.median(r["SAC-CLF, defaults"]["wall"] / r["SAC-CLF, no selection"]["wall"] for r in rounds)
    lines += ["", f"Policy selection adds {100 * (sel - 1):+.1f} % to the training time (defaults against no "
              "selection, median of the per-round ratios). Every round trains the same seed; J is the median over "
              "rounds.", ""]
    return lines


if __name__ == "__main__":
    raise SystemExit(main())
