"""Evaluating a policy three ways: episodes one after the other, side by side, and in one compiled call.

A run evaluates its deterministic policy for the learning curve (``eval_episodes``, every
``eval_interval`` steps), for policy selection (``learn.select_episodes`` = 20, every 500 steps)
and at the end. :func:`sacclf_core.evaluation.rollout_episodes` runs the episodes one after the
other, one forward per episode and step; :func:`sacclf_core.evaluation.rollout_lockstep` steps
them together, one forward per step for all (the same records: checked on every repeat);
:func:`sacclf_core.training.fast_eval.compiled_rollout` runs the whole evaluation in the kernel
(what a run uses for the built-in plants; its records agree to the actor's float32 rounding: the
largest relative difference over every record's metrics is reported).

For each system the benchmark trains a default SAC-CLF run briefly (so that the actor is a
trained one of the default size and the filter's learned model has data), then times a
20-episode evaluation, through the filter and without it, the three ways, interleaved
(``--repeats`` times), with the process's CPU clock. The ratios are medians over repeats of the
per-repeat ratios to one by one.

Usage::

    python benchmarks/eval_bench.py            # ~2 min on 2 idle cores
    python benchmarks/eval_bench.py --quick    # smoke run
    sacclf bench eval
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import publish

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "eval.md"


def _numbers(records: list) -> list[dict]:
    return [{k: v for k, v in r.to_dict().items() if k != "solve_time_mean"} for r in records]


def _largest_difference(a: list, b: list, fields: tuple[str, ...] | None = None) -> float:
    """The largest relative difference between two evaluations' records (timing aside; ``fields``:
    those only)."""
    worst = 0.0
    for x, y in zip(_numbers(a), _numbers(b), strict=True):
        for k, v in x.items():
            w = y[k]
            if fields is not None and k not in fields:
                continue
            if isinstance(v, float) and isinstance(w, float):
                worst = max(worst, abs(v - w) / max(abs(v), 1e-12))
            elif v != w:
                return float("inf")
    return worst


#: the cost metrics of a record
COSTS = ("cost_J", "return_")


class _Perturbed:
    """A controller's actions, each entry times (1 + 1e-7 z), z standard normal, rounded to float32:
    the Python path perturbed by the size of the actor's float32 rounding."""

    def __init__(self, act: object, seed: int = 0) -> None:
        import numpy as np

        self._act, self._np, self._rng = act, np, np.random.default_rng(seed)

    def __call__(self, obs: object, env: object) -> object:
        np = self._np
        a = np.asarray(self._act(obs, env), dtype=np.float32)
        return (a * (1.0 + 1e-7 * self._rng.standard_normal(a.shape)).astype(np.float32)).astype(np.float64)


def measure(env: str, *, episodes: int, repeats: int, train_steps: int, root: Path) -> list[tuple]:
    """Rows (env, filtered, CPU s one by one, side by side and compiled, their median ratios to one by
    one, steps, the compiled records' largest relative difference in J and in any metric, and the
    same for the one-by-one path with its actions perturbed by float32 rounding) for one system."""
    from sacclf_core.config import RunConfig
    from sacclf_core.evaluation import policy_controller, rollout_episodes, rollout_lockstep
    from sacclf_core.training import Runner
    from sacclf_core.training.build import build_env, observes_constraint
    from sacclf_core.training.fast_eval import compiled_rollout
    from sacclf_core.training.selection import SELECT_SEED

    runner = Runner(RunConfig.for_env(env).with_overrides(
        [f"total_steps={train_steps}", "final_eval=false", "learn.select_every=0", "eval_interval=0"]), root / env)
    runner.run()
    act = policy_controller(runner.model)
    rows = []
    for use_filter in (True, False):
        def make_env(use_filter: bool = use_filter):
            return build_env(runner.system, runner.clf, runner.config.env, runner.filter.params,
                             use_filter=use_filter, constraint_obs=observes_constraint(runner.config),
                             mismatch=runner.filter.mismatch if use_filter else None)
        compiled_rollout(act, make_env, episodes=1, seed=SELECT_SEED)  # load the kernel from numba's cache
        alone, together, kernel, r_together, r_kernel, worst, worst_J = [], [], [], [], [], 0.0, 0.0
        for _ in range(repeats):
            c0 = time.process_time()
            a = rollout_episodes(act, make_env(), episodes=episodes, seed=SELECT_SEED)
            c1 = time.process_time()
            b = rollout_lockstep(act, make_env, episodes=episodes, seed=SELECT_SEED)
            c2 = time.process_time()
            c = compiled_rollout(act, make_env, episodes=episodes, seed=SELECT_SEED)
            c3 = time.process_time()
            if _numbers(a) != _numbers(b):
                raise AssertionError(f"{env}: side-by-side records differ from one-by-one ones")
            if c is None:
                raise AssertionError(f"{env}: the kernel did not run the default run's evaluation")
            worst, worst_J = max(worst, _largest_difference(c, a)), max(worst_J, _largest_difference(c, a, COSTS))
            alone.append(c1 - c0)
            together.append(c2 - c1)
            kernel.append(c3 - c2)
            r_together.append((c2 - c1) / (c1 - c0))
            r_kernel.append((c3 - c2) / (c1 - c0))
        noisy = rollout_episodes(_Perturbed(act), make_env(), episodes=episodes, seed=SELECT_SEED)
        rows.append((env, use_filter, statistics.median(alone), statistics.median(together), statistics.median(kernel),
                     statistics.median(r_together), statistics.median(r_kernel), a[-1].step, worst_J, worst,
                     _largest_difference(noisy, a, COSTS), _largest_difference(noisy, a)))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=20, help="episodes per evaluation (the selection's: 20)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--train-steps", type=int, default=2000, help="steps of the short run whose actor is timed")
    ap.add_argument("--quick", action="store_true", help="smoke run: 3 episodes, 1 repeat, 300 training steps")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    if args.quick:
        args.episodes, args.repeats, args.train_steps = 3, 1, 300
    import torch

    from sacclf_core.config import SacConfig

    t_start = time.perf_counter()
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    rows = []
    with tempfile.TemporaryDirectory(prefix="sacclf-eval-bench-") as tmp:
        for env in ("nct", "satellite"):
            rows += measure(env, episodes=args.episodes, repeats=args.repeats, train_steps=args.train_steps,
                            root=Path(tmp))
    lines = [
        "# Evaluating a policy: one after the other, side by side, and in one compiled call",
        "",
        "Written by `benchmarks/eval_bench.py`; every number below was measured in this one run.",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {SacConfig().torch_threads} torch thread(s), "
        f"Python {platform.python_version()}, torch {torch.__version__}; load average at the start {load}. "
        f"Each system: a default SAC-CLF run trained {args.train_steps} steps, then {args.episodes} evaluation "
        f"episodes from the selection's start states (the filter's learned model starting from the run's), "
        f"timed {args.repeats} times each way, interleaved, with the process's CPU clock (medians). Every "
        "repeat checked that one by one and side by side give the same records.",
        "",
        "| env | through | env steps | one by one, CPU s | side by side, CPU s | compiled, CPU s | side by side "
        "/ one by one | compiled / one by one |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for env, use_filter, alone, together, kernel, r_together, r_kernel, steps, *_ in rows:
        lines.append(f"| {env} | {'filter' if use_filter else 'monitor'} | {steps} | {alone:.2f} | {together:.2f} "
                     f"| {kernel:.3f} | {r_together:.2f}x | {r_kernel:.3f}x |")
    lines += [
        "",
        "How far the compiled records are from the one-by-one ones: the largest relative difference of a "
        "record's J (`cost_J`, `return_`) and of any metric (the rates, smoothness, total variation, slack, "
        "final V; timing aside), over the episodes and repeats; beside it the same for the one-by-one path "
        "itself with every action perturbed by 1e-7 relative (float32 rounding, the size of the difference "
        "between the kernel's and torch's actor), once. Where the two pairs of columns are alike, the "
        "compiled path is as close to the Python path as the actor's rounding lets any two paths be: a "
        "policy that chatters near the target turns a rounding difference into another sequence of "
        "commands, which moves the total variation and smoothness far more than the cost.",
        "",
        "| env | through | compiled: J | compiled: any metric | Python, actions perturbed: J | Python, actions "
        "perturbed: any metric |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for env, use_filter, *_, worst_J, worst, noisy_J, noisy in rows:
        lines.append(f"| {env} | {'filter' if use_filter else 'monitor'} | {worst_J:.1e} | {worst:.1e} | "
                     f"{noisy_J:.1e} | {noisy:.1e} |")
    lines += ["", f"Wall time {time.perf_counter() - t_start:.0f} s.", ""]
    publish(args.out, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
