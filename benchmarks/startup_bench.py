"""Start-up: from ``sacclf train`` to the run's first training step, and from the dashboard's Start button.

Every run writes a ``first_step`` event in its ``events.jsonl`` after its first environment step
(:mod:`sacclf_core.training.startup`): its time, the seconds since the process started, and the
phases before it. This benchmark starts ``sacclf train --env <system>`` (defaults, a short run) in
a fresh process ``--repeats`` times per system, after one untimed run each, and reads the event;
the total is from just before the process is spawned to the event's time (both wall clocks). The
certificate's columns: what it held back the first step (in the ``start`` event when training
waited for it, else 0) and what it took beside training (its ``certificate`` event). Then, in a
fresh process, a dashboard (a real viser server, the thread worker, ``--no-start``) is sent the
Start button's command (``Dashboard.on_command("start")``) twice, the run stopped between: the
process's first Start, and a later one. Medians over the repeats.

Usage::

    python benchmarks/startup_bench.py                    # ~3 min on 2 idle cores
    python benchmarks/startup_bench.py --before ../old    # and an earlier checkout's code, alternating
    python benchmarks/startup_bench.py --quick            # smoke run
    sacclf bench startup
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import publish

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "startup.md"
#: the short run each measurement trains (it ends soon after its first step)
STEPS = 200


def _events(run: Path) -> list[dict]:
    path = run / "events.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines()] if path.is_file() else []


def _event(events: list[dict], kind: str) -> dict | None:
    return next((e for e in events if e["event"] == kind), None)


def _certificate_times(events: list[dict]) -> tuple[float, float]:
    """(seconds the certificate held back the first step, seconds it took beside training)."""
    start = _event(events, "start") or {}
    before = (start.get("certificate") or {}).get("time_s")
    beside = ((_event(events, "certificate") or {}).get("certificate") or {}).get("time_s")
    return float(before or 0.0), float(beside or 0.0)


def _environ(tree: Path) -> dict[str, str]:
    """This process's environment with ``tree`` first on the module path (its sacclf_core and app)."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")])}


def train_once(env: str, run: Path, tree: Path = ROOT) -> dict[str, float]:
    """One ``sacclf train --env env`` of the code in ``tree`` in a fresh process: the seconds to its
    first step and its phases."""
    cmd = [sys.executable, "-m", "sacclf_core.cli", "train", "--env", env, "--steps", str(STEPS), "--out", str(run),
           "--quiet", "--set", "final_eval=false"]
    environ = _environ(tree)
    t0 = time.time()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=environ, cwd=run.parent)
    t_exit = time.time() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
    events = _events(run)
    first = _event(events, "first_step")
    if first is None:
        raise RuntimeError(f"{run} has no first_step event: the run records no start-up")
    total = first["time"] - t0
    phases = first["phases"]
    before, beside = _certificate_times(events)
    imports, build = phases["imports"], phases["build"]
    return {"total": total, "imports": imports, "build": build, "certificate": before,
            "rest": total - imports - build - before, "beside": beside, "exit": t_exit, "cpu": first["cpu_s"]}


def dashboard_child(out: Path, runs: Path, starts: int) -> None:
    """In this process: a dashboard sent the Start command ``starts`` times; writes the rows to ``out``."""
    from app.__main__ import load_config
    from app.server import Dashboard, make_server
    from app.worker import make_worker, wait_for

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    worker = make_worker()
    server = make_server("127.0.0.1", port)
    dash = Dashboard(server, worker, load_config(None, None, None), runs)
    rows = []
    try:
        dash.start(start_training=False)
        for _ in range(starts):
            t0 = time.time()
            dash.on_command("start", None)  # the Start button's handler (no operator gate: allowed)
            run = Path(worker.status().out_dir)
            if not wait_for(lambda run=run: _event(_events(run), "first_step") is not None, 300, period=0.01):
                raise RuntimeError(f"{run}: no first step within 300 s")
            events = _events(run)
            first = _event(events, "first_step")
            worker.stop()
            before, beside = _certificate_times(_events(run))
            total, build = first["time"] - t0, first["phases"]["build"]
            imports = total - first["since_runner"]  # the worker's factory: imports torch and SB3 on a first Start
            rows.append({"total": total, "imports": imports, "build": build, "certificate": before,
                         "rest": total - imports - build - before, "beside": beside})
    finally:
        dash.shutdown()
        server.stop()
        worker.close()
    out.write_text(json.dumps(rows))


def dashboard_once(root: Path, starts: int, tree: Path = ROOT) -> list[dict[str, float]]:
    """:func:`dashboard_child` in a fresh process, on the code in ``tree``."""
    root.mkdir(parents=True)
    out, runs = root / "dashboard.json", root / "dashboard-runs"
    proc = subprocess.run([sys.executable, __file__, "--dashboard-child", str(out), "--runs", str(runs),
                           "--starts", str(starts)], capture_output=True, text=True, env=_environ(tree), cwd=root)
    if proc.returncode != 0:
        raise RuntimeError(f"the dashboard measurement failed:\n{proc.stderr[-2000:]}")
    return json.loads(out.read_text())


def _median(rows: list[dict[str, float]], key: str) -> float:
    return statistics.median(r[key] for r in rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5, help="fresh processes per system (and dashboards)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 1 repeat")
    ap.add_argument("--before", type=Path, metavar="TREE",
                    help="also measure the code in TREE (a checkout of an earlier commit with the first_step event), "
                         "alternating with this one")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--dashboard-child", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--runs", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--starts", type=int, default=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.dashboard_child is not None:
        dashboard_child(args.dashboard_child, args.runs, args.starts)
        return 0
    if args.quick:
        args.repeats = 1
    trees = {"before": args.before.resolve(), "after": ROOT} if args.before else {"this checkout": ROOT}
    t_start = time.perf_counter()
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    train: dict[tuple[str, str], list[dict[str, float]]] = {(t, e): [] for t in trees for e in ("satellite", "nct")}
    dash: dict[str, list[list[dict[str, float]]]] = {t: [] for t in trees}
    with tempfile.TemporaryDirectory(prefix="sacclf-startup-bench-") as tmp:
        root = Path(tmp)
        for t, env in train:  # untimed: numba's cache, the bytecode and the files read, as a second run finds them
            train_once(env, root / f"{t}-{env}-warm-up", trees[t])
        for i in range(args.repeats):  # trees and systems interleaved, so that a change of load hits all
            for t, env in train:
                train[t, env].append(train_once(env, root / f"{t}-{env}-{i}", trees[t]))
            for t in trees:
                dash[t].append(dashboard_once(root / f"{t}-dash-{i}", 2, trees[t]))
    load_end = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    publish(args.out, report(train, dash, args, load, load_end, time.perf_counter() - t_start))
    return 0


def report(train: dict[tuple[str, str], list[dict[str, float]]], dash: dict[str, list[list[dict[str, float]]]],
           args: argparse.Namespace, load: str, load_end: str, wall: float) -> list[str]:
    """The results file's lines."""
    import torch

    lines = [
        "# Start-up: from `sacclf train` and from the dashboard's Start to the first training step",
        "",
        "Written by `benchmarks/startup_bench.py`; every number below was measured in this one run.",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}, torch {torch.__version__}; load average {load} at the start, {load_end} at "
        f"the end. Medians of {args.repeats} fresh process(es) each, wall clock, seconds.",
        "",
        f"`sacclf train --env <system> --steps {STEPS} --set final_eval=false` (the defaults otherwise), from "
        "just before the process is spawned to the run's `first_step` event:",
        "",
        "| code | system | to the first step | (fastest-slowest) | CPU s by then | interpreter and imports | "
        "building the run | certificate, before the first step | the rest | certificate, beside training | "
        "process exit |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for (t, env), rows in train.items():
        spread = f"{min(r['total'] for r in rows):.2f}-{max(r['total'] for r in rows):.2f}"
        lines.append(f"| {t} | {env} | **{_median(rows, 'total'):.2f}** | {spread} | {_median(rows, 'cpu'):.2f} | "
                     f"{_median(rows, 'imports'):.2f} | "
                     f"{_median(rows, 'build'):.2f} | {_median(rows, 'certificate'):.2f} | {_median(rows, 'rest'):.2f} "
                     f"| {_median(rows, 'beside'):.2f} | {_median(rows, 'exit'):.2f} |")
    lines += [
        "",
        "The dashboard (`sacclf-dashboard --no-start`, the default satellite run, the thread worker), from the "
        "Start command to the run's first step:",
        "",
        "| code | Start | to the first step | imports | building the run | certificate, before the first step "
        "| the rest | certificate, beside training |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for (t, runs), (k, name) in itertools.product(dash.items(), enumerate(("the first of the process", "a later one"))):
        rows = [d[k] for d in runs if len(d) > k]
        lines.append(f"| {t} | {name} | **{_median(rows, 'total'):.2f}** | {_median(rows, 'imports'):.2f} | "
                     f"{_median(rows, 'build'):.2f} | "
                     f"{_median(rows, 'certificate'):.2f} | {_median(rows, 'rest'):.2f} | "
                     f"{_median(rows, 'beside'):.2f} |")
    lines += [
        "",
        "CPU s by then: the process's CPU time at its first step, all threads (the event's `cpu_s`), which "
        "depends less on what else the machine runs than the wall clock. Interpreter and imports: the process's "
        "start to the runner's construction (the `first_step` event's "
        "`phases.imports`). Building the run: the system, the CLF design, the filter and its numba kernels (from "
        "numba's cache), the SAC model (`phases.build`). The rest: spawning the process, the run directory and "
        "records, SB3's set-up and the first step itself. Process exit: the whole short run, for scale. On the "
        "dashboard, imports: from the Start command to the runner's construction (the worker's runner factory "
        "imports the training code, torch and SB3, on the process's first Start).",
        "",
        f"Wall time {wall:.0f} s. Command: `python benchmarks/startup_bench.py"
        f"{' --before ' + str(args.before) if args.before else ''}` (`sacclf bench startup`)"
        + (f"; before: the code in `{args.before}`, after: this checkout, alternating." if args.before else "."),
        "",
    ]
    return lines


if __name__ == "__main__":
    sys.exit(main())
