"""Sweep wall time on each run backend with 1 and 2 workers, and the overhead of Ray vs the local pool.

The same small sweep (``filter.beta=0,1`` x ``--seeds`` seeds on NCT, quick-profile runs of
``--steps`` steps) runs through :func:`sacclf_core.studies.sweep.run_sweep`, the code path of
``sacclf sweep``, four ways: the local backend with 1 worker (runs in this process) and 2 worker
processes, and Ray with 1 and 2 tasks in flight on a local Ray instance with 2 CPUs. Every
measurement starts from an empty output directory, so nothing is skipped. Each Ray measurement
starts its own Ray instance (as ``sacclf sweep --backend ray`` does without ``--address``) and the
table gives its start-up time separately from the sweep's wall time; the sweep's time includes
the start of the worker processes on both backends (spawned pool processes; Ray workers of a new
job). The order of the four rotates over ``--repeats`` rounds so a slow spell on the shared
machine hits all of them; medians are reported, and the ratios are of medians measured side by
side in this one invocation. The per-run summaries of every measurement are compared: apart from
wall times and load average they must be identical.

Usage::

    python benchmarks/sweep_bench.py               # ~8 min on 2 busy cores
    python benchmarks/sweep_bench.py --quick       # smoke run
    sacclf bench sweep
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "sweep.md"
CASES = (("local", 1), ("local", 2), ("ray", 1), ("ray", 2))
VOLATILE = ("wall_time_s", "steps_per_s", "task_wall_time_s", "loadavg")


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _cpu() -> float:
    """CPU seconds of this process and of its finished descendants (pool workers, Ray's processes)."""
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def one_sweep(backend: str, workers: int, *, steps: int, seeds: int, root: Path, tag: str) -> dict[str, Any]:
    """Run the sweep once on ``backend``; return its wall times and the summaries it wrote."""
    from sacclf_core.studies.backends import LocalBackend, RayBackend
    from sacclf_core.studies.sweep import SweepSpec, parse_grid, run_sweep

    spec = SweepSpec(grid=(parse_grid("filter.beta=0,1"),), seeds=seeds, fixed=(f"total_steps={steps}",))
    out = root / tag
    startup = 0.0
    ray = None
    cpu0 = _cpu()
    if backend == "ray":
        import ray

        t0 = time.perf_counter()
        ray.init(address="local", num_cpus=2, include_dashboard=False, _temp_dir=str(root / f"ray-{tag}"),
                 log_to_driver=False, logging_level=logging.WARNING)
        startup = time.perf_counter() - t0
        be: Any = RayBackend(workers=workers)
    else:
        be = LocalBackend(workers)
    load0 = _load()
    t0 = time.perf_counter()
    try:
        res = run_sweep(spec, out, backend=be, retries=0)
    finally:
        wall = time.perf_counter() - t0
        if ray is not None:
            ray.shutdown()
    cpu = _cpu() - cpu0
    if res.failed or res.missing:
        raise RuntimeError(f"{tag}: {len(res.failed)} run(s) failed: {[o.error[:200] for _, o in res.failed]}")
    sums = {p.stem: {k: v for k, v in json.loads(p.read_text()).items() if k not in VOLATILE}
            for p in (out / "summaries").glob("*.json")}
    run_walls = [json.loads(p.read_text())["task_wall_time_s"] for p in (out / "summaries").glob("*.json")]
    records = sum(f.stat().st_size for f in (out / "runs").rglob("*") if f.is_file())
    return {"wall": wall, "startup": startup, "runs": len(sums), "run_wall_mean": statistics.mean(run_walls),
            "summaries": sums, "record_bytes": records, "load": (load0, _load()), "cpu": cpu}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=300, help="training steps per run (default 300)")
    ap.add_argument("--seeds", type=int, default=2, help="seeds per point; 2 points (default 2: 4 runs)")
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
    logging.basicConfig(level=logging.WARNING)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    results: dict[tuple[str, int], list[dict[str, Any]]] = {c: [] for c in CASES}
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="sweep-bench-") as tmp:
        for r in range(args.repeats):
            order = CASES[r % len(CASES):] + CASES[:r % len(CASES)]
            for backend, workers in order:
                tag = f"{backend}{workers}-r{r}"
                m = one_sweep(backend, workers, steps=args.steps, seeds=args.seeds, root=Path(tmp), tag=tag)
                results[(backend, workers)].append(m)
                print(f"round {r + 1}: {backend:<5} workers={workers}: sweep {m['wall']:6.1f} s"
                      + (f" (+ Ray start-up {m['startup']:.1f} s)" if backend == "ray" else "")
                      + (f", CPU {m['cpu']:.1f} s" if backend == "local" else "")
                      + f", load {m['load'][0]}->{m['load'][1]}", flush=True)
    reference = results[CASES[0]][0]["summaries"]
    identical = all(m["summaries"] == reference for ms in results.values() for m in ms)
    med = {c: statistics.median(m["wall"] for m in ms) for c, ms in results.items()}
    med_start = {c: statistics.median(m["startup"] for m in ms) for c, ms in results.items()}
    cpu = {c: statistics.median(m["cpu"] for m in ms) for c, ms in results.items()}
    n_runs = results[CASES[0]][0]["runs"]
    lines = [
        "# Sweep wall time: local process pool vs Ray, 1 and 2 workers",
        "",
        f"Produced by `python benchmarks/sweep_bench.py` (or `sacclf bench sweep`) on "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {platform.platform()}, Python "
        f"{platform.python_version()}, Ray {ray.__version__}, {os.cpu_count()} cores shared with other jobs "
        f"(1-minute load average {min(m['load'][0] for ms in results.values() for m in ms):.1f}-"
        f"{max(m['load'][1] for ms in results.values() for m in ms):.1f} during the runs).",
        "",
        f"The sweep: `sacclf sweep --grid filter.beta=0,1 --seeds {args.seeds} --set total_steps={args.steps}` "
        f"({n_runs} training runs on NCT, quick profile: 16x16 nets, 100-step episodes). Medians of "
        f"{args.repeats} round(s), order rotated. Ray: a local instance with 2 CPUs started for each "
        "measurement; its start-up is listed apart from the sweep, whose time includes starting the "
        "worker processes on both backends.",
        "",
        "| backend | workers | sweep wall s | per run s (mean, in the worker) | speed-up vs 1 worker "
        "| vs local pool, same workers | Ray start-up s | vs local pool incl. start-up | CPU s "
        "| CPU s / wall s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for backend, workers in CASES:
        c = (backend, workers)
        per_run = statistics.median(m["run_wall_mean"] for m in results[c])
        speed = med[(backend, 1)] / med[c]
        vs = med[c] / med[("local", workers)]
        vs_total = (med[c] + med_start[c]) / med[("local", workers)]
        lines.append(f"| {backend} | {workers} | {med[c]:.1f} | {per_run:.1f} | {speed:.2f}x | "
                     + ("–" if backend == "local" else f"{vs:.2f}x") + " | "
                     + ("–" if backend == "local" else f"{med_start[c]:.1f}") + " | "
                     + ("–" if backend == "local" else f"{vs_total:.2f}x") + " | "
                     + (f"{cpu[c]:.1f} | {cpu[c] / med[c]:.2f} |" if backend == "local" else "– | – |"))
    over1 = med[("ray", 1)] - med[("local", 1)]
    over2 = med[("ray", 2)] - med[("local", 2)]
    rec = statistics.mean(m["record_bytes"] for m in results[("ray", 2)]) / n_runs / 1e3
    lines += [
        "",
        f"Ray overhead on this sweep: {over1:+.1f} s with 1 worker and {over2:+.1f} s with 2 "
        f"({over1 / n_runs:+.2f} s and {over2 / n_runs:+.2f} s a run), plus {med_start[('ray', 2)]:.1f} s to "
        "start a local Ray instance (none when joining a running cluster with --address). Each Ray run "
        f"sends its run record ({rec:.0f} kB a run here) back to the driver as a gzipped tar.",
        "",
        "CPU s (local backend only): CPU time of this process and its pool workers, start-up "
        "(spawn, imports of sacclf and torch) included; Ray's workers are children of its own daemons "
        "and cannot be counted from here. CPU s / wall s is the share of the cores the sweep got: "
        "a second worker speeds a sweep up only while that share can grow, which it cannot when "
        "other sessions keep the machine's cores busy (Linux shares CPU time between sessions).",
        "",
        f"Per-run summaries of all {sum(len(v) for v in results.values())} sweeps identical apart from wall "
        f"times and load average: {'yes' if identical else 'NO'}.",
        "",
        f"Total benchmark time {time.perf_counter() - t_start:.0f} s.",
        "",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
