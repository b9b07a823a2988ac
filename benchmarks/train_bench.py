"""Training speed: env steps per second of SAC-CLF versus plain SAC, side by side in one run.

For each environment (nominal NCT and satellite) the benchmark trains its variants with the
same network, seed and SAC settings through the project's runner
(:class:`sacclf_core.training.Runner`, the code path ``sacclf train`` uses, run record and
telemetry included): plain SAC, SAC-CLF with the default (sampled-data) CLF condition,
SAC-CLF with the paper's continuous condition, and, on the systems whose default has the
filter-aware update (several inputs), SAC-CLF without it, to show what that update costs; plus a
second plain SAC run identical to the first, whose ratio to it shows how precise the measurement
is (an A/A control).

The runs are interleaved in one process: each runs in its own thread, paused, and the
benchmark lets one of them train for ``--chunk`` steps at a time, in rotating order, timing the
chunk with that thread's own CPU clock. Each round of chunks thus sees the same machine, so that
the slow and fast spells of a shared machine (measured swings of 20-30 % between whole runs a
minute apart) cancel in the per-round ratios. Chunks that start before the gradient updates
(``learning_starts``) are left out. It reports pooled steps per CPU second of each variant and
the ratios to plain SAC (median of the per-round ratios, and pooled).

A second table times the environment alone (random actions, no learning): each filter wrapper
against the monitoring wrapper plain SAC runs with, to show what the filter itself costs per
step (best of ``--env-repeats`` repeats, the three wrappers alternated).

A third table times one gradient step alone: SB3's ``SAC.train`` against the fused update of
``sac.fast_update`` (:mod:`sacclf_core.training.fast_update`), on the same model with a filled
replay buffer, in alternating blocks timed by the thread's CPU clock, for plain SAC and SAC-CLF
(with its filter-aware critics where they are the default). The machine's load average is written
with it.

Usage::

    python benchmarks/train_bench.py                 # ~10 min on 2 idle cores
    python benchmarks/train_bench.py --quick         # smoke run
    python benchmarks/train_bench.py --update-only   # the gradient-step table alone, printed (~2 min)
    sacclf bench train
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import publish

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "train.md"
AWARE_OFF = "SAC-CLF sampled - filter-aware update"
FUSED = "SAC-CLF sampled, fused update"


#: variant name -> (use_filter, filter.condition, more overrides)
VARIANTS: dict[str, tuple[bool, str | None, tuple[str, ...]]] = {
    "SAC": (False, None, ()),
    "SAC-CLF sampled": (True, "sampled", ()),
    "SAC-CLF continuous": (True, "continuous", ()),
    # what the filter-aware update costs, where it is on by default (several inputs)
    AWARE_OFF: (True, "sampled", ("learn.filter_aware=false",)),
    FUSED: (True, "sampled", ("sac.fast_update=true",)),  # the default with the fused gradient step
    "SAC again": (False, None, ()),  # a second plain SAC run: the measurement's own spread (A/A control)
}
#: the update table times SB3's and the fused gradient step on these variants' models
UPDATE_VARIANTS = ("SAC", "SAC-CLF sampled")
#: the env-only table times the wrappers, once each
WRAPPERS = ("SAC", "SAC-CLF sampled", "SAC-CLF continuous")
#: a paused runner is held when its step counter stays put this long (its hold loop polls every 50 ms)
HELD_AFTER_S = 0.08


def _overrides(variant: str) -> list[str]:
    use_filter, condition, more = VARIANTS[variant]
    return ([f"use_filter={str(use_filter).lower()}"] + ([f"filter.condition={condition}"] if condition else [])
            + list(more))


def variants_for(env: str) -> list[str]:
    """The variants timed on ``env``: all but the filter-aware update switched off where it is off
    by default (one input), whose row would be the default's."""
    from sacclf_core.config import RunConfig

    aware = RunConfig.for_env(env).learn.filter_aware
    return [v for v in VARIANTS if v != AWARE_OFF or aware]


def _wait_held(runner: Any) -> int:
    """Wait until a paused runner's training thread sits in its hold loop; returns its step."""
    step, since = runner.status().step, time.perf_counter()
    while time.perf_counter() - since < HELD_AFTER_S:
        time.sleep(0.005)
        st = runner.status()
        if st.state in ("finished", "failed"):
            return st.step
        if st.step != step:
            step, since = st.step, time.perf_counter()
    return step


def interleaved_speeds(env: str, *, steps: int, learning_starts: int, chunk: int, seed: int, root: Path,
                       variants: dict[str, list[str]] | None = None) -> dict[str, list[tuple[int, float, float]]]:
    """Train the variants in interleaved chunks; per variant, (steps, CPU s, wall s) of each round.

    ``variants``: name -> overrides on the defaults (default: :func:`variants_for` ``env``)."""
    from sacclf_core.config import RunConfig
    from sacclf_core.training import Runner

    variants = variants if variants is not None else {v: _overrides(v) for v in variants_for(env)}
    names = list(variants)
    runners, clocks = {}, {}
    for v in names:
        cfg = RunConfig.for_env(env).with_overrides([
            # a margin the loop never reaches: a run that ended would take its thread's CPU clock with it
            f"total_steps={steps + 10 * chunk}", f"sac.learning_starts={learning_starts}", f"seed={seed}",
            # evaluations (periodic, policy selection) are not training steps: off on both sides
            "final_eval=false", "checkpoint_interval=0", "eval_interval=0", "learn.select_every=0", *variants[v],
        ])
        runners[v] = Runner(cfg, root / f"{env}-{re.sub(r'[^0-9A-Za-z=]+', '-', v)}")
        thread = runners[v].start()
        runners[v].pause()
        clocks[v] = time.pthread_getcpuclockid(thread.ident)
    for v in names:
        _wait_held(runners[v])
    rounds: dict[str, list[tuple[int, float, float]]] = {v: [] for v in names}
    r = 0
    while all(runners[v].status().step + chunk <= steps for v in names):
        for v in names[r % len(names):] + names[:r % len(names)]:
            runner = runners[v]
            s0, c0, t0 = runner.status().step, time.clock_gettime(clocks[v]), time.perf_counter()
            runner.resume()
            while runner.status().step < s0 + chunk and runner.status().state == "running":
                time.sleep(0.02)
            runner.pause()
            s1 = _wait_held(runner)
            st = runner.status()
            if st.state != "paused":
                raise RuntimeError(f"the {v} run on {env} stopped being trainable ({st.state}): {st.error}")
            c1, t1 = time.clock_gettime(clocks[v]), time.perf_counter()
            if s0 >= learning_starts:
                rounds[v].append((s1 - s0, c1 - c0, t1 - t0))
        r += 1
    for runner in runners.values():
        runner.stop()
        runner.join(60)
    return rounds


def update_times(env: str, variant: str, *, fill: int, rounds: int, block: int, seed: int,
                 root: Path) -> dict[str, list[tuple[float, float]]]:
    """Per gradient step, (thread CPU s, wall s) of each block of ``block`` single-step ``train``
    calls, for SB3's update and the fused one, alternated on one model (its buffer filled by a
    ``fill``-step run through the runner, no update taken before); ``rounds`` blocks of each."""
    from sacclf_core.config import RunConfig
    from sacclf_core.training import Runner

    cfg = RunConfig.for_env(env).with_overrides([
        f"total_steps={fill}", f"sac.learning_starts={fill + 1}", f"seed={seed}", "final_eval=false",
        "checkpoint_interval=0", "eval_interval=0", "learn.select_every=0", *_overrides(variant)])
    runner = Runner(cfg, root / f"update-{env}-{re.sub(r'[^0-9A-Za-z=]+', '-', variant)}")
    runner.run()
    model, batch = runner.model, cfg.sac.batch_size
    out: dict[str, list[tuple[float, float]]] = {"sb3": [], "fused": []}
    for fast in (False, True):  # warm both paths (the fused one builds itself on first use)
        model.fast_update = fast
        model.train(2, batch)
    for r in range(rounds):
        for name in (("sb3", "fused") if r % 2 == 0 else ("fused", "sb3")):
            model.fast_update = name == "fused"
            c0, t0 = time.thread_time(), time.perf_counter()
            for _ in range(block):
                model.train(1, batch)
            out[name].append(((time.thread_time() - c0) / block, (time.perf_counter() - t0) / block))
    return out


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
    ap.add_argument("--steps", type=int, default=6100, help="training steps per variant (default 6100)")
    ap.add_argument("--learning-starts", type=int, default=100, help="warm-up steps before updates (default 100)")
    ap.add_argument("--chunk", type=int, default=50, help="steps a variant trains before the next one (default 50)")
    ap.add_argument("--env-steps", type=int, default=2000, help="steps of the env-only timing (default 2000)")
    ap.add_argument("--env-repeats", type=int, default=3, help="repeats of the env-only timing, best kept (default 3)")
    ap.add_argument("--update-rounds", type=int, default=20,
                    help="blocks of gradient steps per update variant in the update table (default 20)")
    ap.add_argument("--update-block", type=int, default=25, help="gradient steps per block (default 25)")
    ap.add_argument("--update-fill", type=int, default=1000,
                    help="transitions collected before the update table's steps (default 1000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: 600 steps, 1 env-only repeat, 2 update blocks of 5 steps")
    ap.add_argument("--update-only", action="store_true",
                    help="only the gradient-step table, printed (written only to an --out given)")
    ap.add_argument("--out", type=Path, default=None, help=f"the results file (default {DEFAULT_OUT})")
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.learning_starts, args.env_steps, args.env_repeats = 600, 100, 1000, 1
        args.update_rounds, args.update_block, args.update_fill = 2, 5, 300
    for name in ("update_rounds", "update_block", "update_fill"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if not hasattr(time, "pthread_getcpuclockid"):
        print("error: this benchmark times each training thread with time.pthread_getcpuclockid (Linux, BSD)",
              file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.WARNING)

    import torch

    from sacclf_core.config import SacConfig

    t_start = time.perf_counter()
    load_start = os.getloadavg()
    update_rows: list[dict[str, Any]] = []
    train_rows: list[dict[str, Any]] = []
    env_rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="sacclf-train-bench-") as tmp:
        for env in ("nct", "satellite"):
            for v in UPDATE_VARIANTS if args.update_only else ():
                update_rows.append(_update_row(env, v, args, Path(tmp)))
            if args.update_only:
                continue
            rounds = interleaved_speeds(env, steps=args.steps, learning_starts=args.learning_starts,
                                        chunk=args.chunk, seed=args.seed, root=Path(tmp))
            names = list(rounds)
            n = min(len(rounds[v]) for v in names)
            cpu = {v: sum(s for s, _, _ in rounds[v][:n]) / sum(c for _, c, _ in rounds[v][:n]) for v in names}
            wall = {v: sum(s for s, _, _ in rounds[v][:n]) / sum(w for _, _, w in rounds[v][:n]) for v in names}
            per_round = {v: [(rounds[v][i][0] / rounds[v][i][1]) / (rounds["SAC"][i][0] / rounds["SAC"][i][1])
                             for i in range(n)] for v in names}
            train_rows.append({"env": env, "rounds": n, "cpu": cpu, "wall": wall, "per_round": per_round,
                               "names": names})
            print(f"{env}: {n} rounds, " + ", ".join(f"{v} {cpu[v]:.1f} steps/CPU-s" for v in names),
                  file=sys.stderr)
            e: dict[str, list[float]] = {v: [] for v in WRAPPERS}
            for r in range(args.env_repeats):
                for v in WRAPPERS[r % len(WRAPPERS):] + WRAPPERS[:r % len(WRAPPERS)]:
                    e[v].append(env_speed(env, v, steps=args.env_steps, seed=args.seed))
            env_rows.append({"env": env, "speed": {v: max(e[v]) for v in WRAPPERS}})
            for v in UPDATE_VARIANTS:
                update_rows.append(_update_row(env, v, args, Path(tmp)))
    elapsed = time.perf_counter() - t_start
    if args.update_only:
        lines = ["# One gradient step: SB3's update against the fused update", "",
                 "Written by `python benchmarks/train_bench.py --update-only --out "
                 "benchmarks/results/train_update.md`; every number below was measured in this one run.", "",
                 f"Machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread(s), "
                 f"Python {platform.python_version()}, torch {torch.__version__}. Wall time {elapsed:.0f} s.", "",
                 *_update_table(update_rows, args, load_start, os.getloadavg())]
        if args.out is None:
            print("\n".join(lines))
        else:
            publish(args.out, lines)
        return 0
    sac = SacConfig()
    lines = [
        "# Training speed: SAC-CLF vs plain SAC",
        "",
        "Written by `benchmarks/train_bench.py` (`sacclf bench train`); every number below was measured in "
        "this one run.",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread(s), "
        f"Python {platform.python_version()}, torch {torch.__version__}. Wall time {elapsed:.0f} s.",
        f"Each variant: {args.steps} env steps through `Runner` (run record and telemetry on), "
        f"learning_starts={args.learning_starts}, net {list(sac.net_arch)}, batch {sac.batch_size}, "
        f"seed {args.seed}. A system's runs are interleaved in one process in chunks of {args.chunk} steps, "
        "rotating order; chunks that start in the warm-up are left out. \"SAC again\" is a second plain SAC "
        "run, identical to the first: its ratio is the measurement's own spread. "
        f"\"{AWARE_OFF}\" is the default without the filter-aware update (projection in the actor loss and "
        "critic target, the condition in the observation), timed where that update is on by default. "
        f"\"{FUSED}\" is the default with `sac.fast_update=true` (the last table times its gradient step alone).",
        "",
        "Speed is env steps per CPU second of the run's training thread (its own CPU clock): on a machine "
        "shared with other jobs the wall-clock rate mostly measures the neighbours, the CPU rate measures the "
        "work. Ratios to plain SAC: the median over rounds of the per-round ratio (each round's chunks ran "
        "within a few seconds of each other), and the pooled ratio of the speeds; the spread is the "
        "middle half of the per-round ratios.",
        "",
        "| env | rounds | variant | steps/CPU-s | / plain SAC, median of rounds | pooled | middle half of rounds "
        "| wall steps/s |",
        "| --- | ---: | --- | ---: | ---: | ---: | --- | ---: |",
    ]
    for row in train_rows:
        sp, w, pr = row["cpu"], row["wall"], row["per_round"]
        for v in row["names"]:
            q1, _, q3 = statistics.quantiles(pr[v], n=4) if len(pr[v]) >= 2 else (pr[v][0],) * 3
            label = f"{v} (default)" if v == "SAC-CLF sampled" else v
            lines.append(f"| {row['env']} | {row['rounds']} | {label} | {sp[v]:.1f} | {statistics.median(pr[v]):.3f} | "
                         f"{sp[v] / sp['SAC']:.3f} | {q1:.3f}-{q3:.3f} | {w[v]:.1f} |")
    lines += [
        "",
        f"Environment alone ({args.env_steps} random-action steps, no learning, per CPU second, best of "
        f"{args.env_repeats}): each filter wrapper against the monitoring wrapper plain SAC trains with (it "
        "computes V and the CLF condition but changes nothing).",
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
    lines += ["", *_update_table(update_rows, args, load_start, os.getloadavg())]
    publish(args.out or DEFAULT_OUT, lines)
    return 0


def _update_row(env: str, variant: str, args: argparse.Namespace, root: Path) -> dict[str, Any]:
    """One row of the gradient-step table: :func:`update_times` and the load average after it."""
    t = update_times(env, variant, fill=args.update_fill, rounds=args.update_rounds, block=args.update_block,
                     seed=args.seed, root=root)
    print(f"{env} {variant}: SB3 {1e3 * statistics.median(c for c, _ in t['sb3']):.2f} ms, fused "
          f"{1e3 * statistics.median(c for c, _ in t['fused']):.2f} ms per step (CPU)", file=sys.stderr)
    return {"env": env, "variant": variant, "times": t, "load": os.getloadavg()}


def _update_table(update_rows: list[dict[str, Any]], args: argparse.Namespace, load_start: tuple[float, ...],
                  load_end: tuple[float, ...]) -> list[str]:
    """The gradient-step table's section of the report."""
    from sacclf_core.config import SacConfig

    sac = SacConfig()
    lines = [
        "## One gradient step: SB3's update vs the fused update",
        "",
        f"Time per gradient step of `SAC.train` (SB3's) and of the fused update (`sac.fast_update=true`, "
        f"`sacclf_core/training/fast_update.py`) on one model per row, its replay buffer filled by "
        f"{args.update_fill} steps through `Runner`, batch {sac.batch_size}, net {list(sac.net_arch)}: "
        f"{args.update_rounds} blocks of {args.update_block} single-step `train` calls each, the two "
        "alternated (order swapped every round), timed by the thread's CPU clock (and the wall clock). "
        "The ratio is fused / SB3: the median of the per-block-pair ratios, the middle half of them, "
        "and the ratio of the medians. The two agree to float rounding (`tests/test_fast_update.py`).",
        "",
        f"Load average (1, 5, 15 min) at the start of the benchmark: {', '.join(f'{x:.1f}' for x in load_start)}; "
        f"at its end: {', '.join(f'{x:.1f}' for x in load_end)} (2 cores; above 2, other jobs took CPU "
        "time and cache, which slows both sides; the CPU clock does not count the time the thread waited).",
        "",
        "| env | variant | SB3 ms/step (CPU) | fused ms/step (CPU) | fused / SB3, median of pairs | "
        "middle half | ratio of medians | wall SB3 / fused ms | load (1 min) |",
        "| --- | --- | ---: | ---: | ---: | --- | ---: | --- | ---: |",
    ]
    for row in update_rows:
        t = row["times"]
        cs, cf = [c for c, _ in t["sb3"]], [c for c, _ in t["fused"]]
        pairs = [f / b for f, b in zip(cf, cs, strict=True)]
        q1, _, q3 = statistics.quantiles(pairs, n=4) if len(pairs) >= 2 else (pairs[0],) * 3
        ws, wf = statistics.median(w for _, w in t["sb3"]), statistics.median(w for _, w in t["fused"])
        lines.append(f"| {row['env']} | {row['variant']} | {1e3 * statistics.median(cs):.2f} | "
                     f"{1e3 * statistics.median(cf):.2f} | {statistics.median(pairs):.3f} | {q1:.3f}-{q3:.3f} | "
                     f"{statistics.median(cf) / statistics.median(cs):.3f} | {1e3 * ws:.1f} / {1e3 * wf:.1f} | "
                     f"{row['load'][0]:.1f} |")
    lines.append("")
    return lines


if __name__ == "__main__":
    sys.exit(main())
