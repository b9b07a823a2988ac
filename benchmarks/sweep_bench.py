"""Speed-up of a sweep with 2 workers over 1, on the local process pool and on Ray, beside the machine's load.

Each measurement is the ``sacclf sweep`` command a user types, run in a fresh process from an
empty output directory and timed from start to exit: imports, starting the workers (spawned pool
processes, or a local Ray instance and its workers), the runs, the table and figures. Four cases:
``--workers 1`` and ``--workers 2`` on the local backend and on Ray (without ``--address``: a
local Ray instance with as many CPUs as workers). The cases rotate over ``--repeats`` rounds so
that a slow spell hits all of them; each figure is a median, and the 1-minute load average
(``os.getloadavg``) before and after every measurement is written beside it, so a reader can tell
a quiet machine from a busy one.

Where the time goes, per case: the runs themselves (``task_wall_time_s`` in the summaries,
measured inside the worker) and the rest of the command (``outside runs``: the command's wall
time less the run time per worker). The per-run summaries of every measurement are compared:
apart from wall times and load average they must be identical.

Usage::

    python benchmarks/sweep_bench.py               # 8 runs of 600 steps; ~10 min on 2 idle cores
    python benchmarks/sweep_bench.py --quick       # smoke run
    sacclf bench sweep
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

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "sweep.md"
CASES = (("local", 1), ("local", 2), ("ray", 1), ("ray", 2))
VOLATILE = ("wall_time_s", "steps_per_s", "task_wall_time_s", "loadavg")
#: What the goal asks of 2 workers on 2 idle cores.
GOAL = 1.7


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def sweep_command(backend: str, workers: int, *, steps: int, seeds: int, out: Path) -> list[str]:
    """The ``sacclf sweep`` command of one measurement (a grid of 2 points x ``seeds`` seeds)."""
    return [sys.executable, "-m", "sacclf_core.cli", "sweep", "--grid", "filter.beta=0,1", "--seeds", str(seeds),
            "--set", f"total_steps={steps}", "--backend", backend, "--workers", str(workers), "--retries", "0",
            "--out", str(out)]


def one_sweep(backend: str, workers: int, *, steps: int, seeds: int, out: Path) -> dict[str, Any]:
    """Run the sweep command once; its wall time, the load around it, and the summaries it wrote."""
    cmd = sweep_command(backend, workers, steps=steps, seeds=seeds, out=out)
    load0 = _load()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    load1 = _load()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited with {proc.returncode}:\n{proc.stderr[-3000:]}")
    raw = [json.loads(p.read_text()) for p in sorted((out / "summaries").glob("*.json"))]
    runs = [s["task_wall_time_s"] for s in raw]
    return {"wall": wall, "load": (load0, load1), "runs": len(raw), "run_sum": sum(runs),
            "run_mean": statistics.mean(runs), "outside": wall - sum(runs) / workers,
            "summaries": {s["key"]: {k: v for k, v in s.items() if k not in VOLATILE} for s in raw}}


def _fmt_loads(ms: list[dict[str, Any]]) -> str:
    return ", ".join(f"{m['load'][0]:.1f}→{m['load'][1]:.1f}" for m in ms)


def render(results: dict[tuple[str, int], list[dict[str, Any]]], args: argparse.Namespace, total_s: float,
           ray_version: str) -> tuple[list[str], bool]:
    """The Markdown report and whether every measurement wrote the same summaries."""
    reference = results[CASES[0]][0]["summaries"]
    identical = all(m["summaries"] == reference for ms in results.values() for m in ms)
    med = {c: statistics.median(m["wall"] for m in ms) for c, ms in results.items()}
    n_runs = results[CASES[0]][0]["runs"]
    loads = [x for ms in results.values() for m in ms for x in m["load"]]
    lines = [
        "# Sweep speed-up: 2 workers over 1, local process pool and Ray",
        "",
        f"Produced by `python benchmarks/sweep_bench.py` (or `sacclf bench sweep`) on "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {platform.platform()}, Python "
        f"{platform.python_version()}, Ray {ray_version}, {os.cpu_count()} cores; 1-minute load average "
        f"{min(loads):.1f}-{max(loads):.1f} over the measurements.",
        "",
        f"Each measurement is the command `sacclf sweep --grid filter.beta=0,1 --seeds {args.seeds} "
        f"--set total_steps={args.steps} --backend B --workers W` ({n_runs} training runs on NCT, quick "
        "profile: 16x16 nets, 100-step episodes), in a fresh process from an empty output directory, "
        "timed from start to exit: imports, starting the workers (spawned processes, or a local Ray "
        "instance with W CPUs), the runs, table and figures. "
        f"Medians of {args.repeats} round(s), the order of the cases rotated.",
        "",
        "| backend | workers | command wall s | speed-up vs 1 worker | runs s (sum, in the workers) | per run s "
        "| outside runs s | load before→after, each round |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for backend, workers in CASES:
        c, ms = (backend, workers), results[(backend, workers)]
        lines.append(f"| {backend} | {workers} | {med[c]:.1f} | {med[(backend, 1)] / med[c]:.2f}x | "
                     f"{statistics.median(m['run_sum'] for m in ms):.1f} | "
                     f"{statistics.median(m['run_mean'] for m in ms):.2f} | "
                     f"{statistics.median(m['outside'] for m in ms):.1f} | {_fmt_loads(ms)} |")
    lines += [""]
    for backend in ("local", "ray"):
        speed = med[(backend, 1)] / med[(backend, 2)]
        ms = results[(backend, 1)] + results[(backend, 2)]
        worst = max(x for m in ms for x in m["load"])
        lines.append(f"- **{backend}**: {speed:.2f}x with 2 workers (goal {GOAL}x on 2 idle cores: "
                     f"{'met' if speed >= GOAL else 'not met'}); load {_fmt_loads(ms)} (highest {worst:.1f}).")
    lines += [
        "",
        "*outside runs* is the command's wall time less the run time per worker (runs s / workers): "
        "imports of the driver, starting the workers and their imports, handing the runs out and "
        "back, the table and figures. It is paid once per command, so the speed-up of a longer sweep "
        "is closer to 2.",
        "",
        f"Per-run summaries of all {sum(len(v) for v in results.values())} sweeps identical apart from wall "
        f"times and load average: {'yes' if identical else 'NO'}.",
        "",
        f"Total benchmark time {total_s:.0f} s.",
        "",
    ]
    return lines, identical


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=600, help="training steps per run (default 600)")
    ap.add_argument("--seeds", type=int, default=4, help="seeds per point; 2 points (default 4: 8 runs)")
    ap.add_argument("--repeats", type=int, default=2, help="rounds, order rotated (default 2)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 150 steps, 1 seed, 1 round")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"Markdown result (default {DEFAULT_OUT})")
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.seeds, args.repeats = 150, 1, 1
    try:
        import ray
    except ImportError:
        print("sweep_bench: the Ray cases need Ray: pip install '.[ray]'", file=sys.stderr)
        return 2
    results: dict[tuple[str, int], list[dict[str, Any]]] = {c: [] for c in CASES}
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="sweep-bench-") as tmp:
        for r in range(args.repeats):
            order = CASES[r % len(CASES):] + CASES[:r % len(CASES)]
            for backend, workers in order:
                out = Path(tmp) / f"{backend}{workers}-r{r}"
                m = one_sweep(backend, workers, steps=args.steps, seeds=args.seeds, out=out)
                results[(backend, workers)].append(m)
                print(f"round {r + 1}: {backend:<5} workers={workers}: {m['wall']:6.1f} s (runs {m['run_sum']:.1f} s, "
                      f"outside runs {m['outside']:.1f} s), load {m['load'][0]}->{m['load'][1]}", flush=True)
    lines, identical = render(results, args, time.perf_counter() - t_start, ray.__version__)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
