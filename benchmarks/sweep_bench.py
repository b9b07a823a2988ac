"""Speed-up of a sweep with 2 workers over 1, on the local process pool and on Ray, beside the machine's load.

Each measurement is the ``sacclf sweep`` command a user types, run in a fresh process from an
empty output directory and timed from start to exit: imports, starting the workers (spawned pool
processes, or a local Ray instance and its workers), the runs, the table and figures. Four cases:
``--workers 1`` and ``--workers 2`` on the local backend and on Ray (without ``--address``: a
local Ray instance with as many CPUs as workers). The cases rotate over ``--repeats`` rounds so
that a slow spell hits all of them; each figure is a median, and the 1-minute load average
(``os.getloadavg``) before and after every measurement is written beside it, so a reader can tell
a quiet machine from a busy one.

Two workloads, one table row group each (``--steps``, default both):

* **2000 steps a run** (8 runs): a sweep of the size one runs for real, where the command's fixed
  cost is a small share of its time;
* **600 steps a run** (8 runs): the same grid with short runs, where that fixed cost is a large
  share; kept so that the overhead stays visible.

Where the time goes, per case: the runs themselves (``task_wall_time_s`` in the summaries,
measured inside the worker) and the rest of the command (``outside runs``: the command's wall
time less the run time per worker). The per-run summaries of every measurement of a workload are
compared: apart from wall times and load average they must be identical.

The raw figures go to ``benchmarks/results/sweep.json`` beside the Markdown report, one entry
per workload; a run with ``--steps`` naming one workload replaces that workload's entry and
keeps the others (each says when it was measured), so the workloads can be measured in
separate quiet spells.

Usage::

    python benchmarks/sweep_bench.py                        # both workloads; ~15 min on 2 idle cores
    python benchmarks/sweep_bench.py --steps 600 --repeats 2
    python benchmarks/sweep_bench.py --quick                # smoke run (not written to results/)
    sacclf bench sweep
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import publish

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "sweep.md"
CASES = (("local", 1), ("local", 2), ("ray", 1), ("ray", 2))
VOLATILE = ("wall_time_s", "steps_per_s", "task_wall_time_s", "loadavg")
#: What the goal asks of 2 workers on 2 idle cores.
GOAL = 1.7
#: A measurement during which other processes took more of the machine's CPU than this is set aside.
MAX_OTHERS = 0.05
#: Steps per run of the default workloads: a sweep of real size, and short runs that show the overhead.
WORKLOADS = (2000, 600)
WHAT = {
    2000: "a sweep of the size one runs for real: the command's fixed cost (imports, starting the workers or Ray, "
          "table and figures) is a small share of its time",
    600: "the same grid with short runs: the command's fixed cost is a large share of its time; kept so that "
         "the overhead stays visible",
}


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _busy_cpu_s() -> float | None:
    """CPU seconds the whole machine has been busy (all cores, not counting steal), from /proc/stat."""
    try:
        with open("/proc/stat") as f:
            user, nice, system, _idle, _iowait, irq, softirq = (int(v) for v in f.readline().split()[1:8])
    except (OSError, ValueError):
        return None
    return (user + nice + system + irq + softirq) / os.sysconf("SC_CLK_TCK")


def _session_cpu_s(sid: int) -> dict[int, float]:
    """CPU seconds (user + system) so far of each live process of session ``sid``, from /proc."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:  # it ended in between
            continue
        if int(fields[3]) == sid:  # fields after the name: state ppid pgrp session ...; utime, stime at 11, 12
            out[int(entry)] = (int(fields[11]) + int(fields[12])) / tick
    return out


class SessionCpu(threading.Thread):
    """Samples, every ``period`` s, the CPU time of the processes of one session (a command started
    with ``start_new_session``: its workers, and Ray's processes, stay in it) until none is left."""

    def __init__(self, sid: int, period: float = 0.25) -> None:
        super().__init__(daemon=True)
        self.sid, self.period, self.seen = sid, period, {}
        self.done = threading.Event()

    def run(self) -> None:
        while True:
            now = _session_cpu_s(self.sid)
            self.seen.update(now)
            if not now and self.done.is_set():
                return
            time.sleep(self.period)

    def total(self, timeout: float = 20.0) -> float:
        """The session's CPU seconds, once its last process has ended (or ``timeout`` s have passed)."""
        self.done.set()
        self.join(timeout)
        return sum(self.seen.values())


def sweep_command(backend: str, workers: int, *, steps: int, seeds: int, out: Path) -> list[str]:
    """The ``sacclf sweep`` command of one measurement (a grid of 2 points x ``seeds`` seeds)."""
    return [sys.executable, "-m", "sacclf_core.cli", "sweep", "--grid", "filter.beta=0,1", "--seeds", str(seeds),
            "--set", f"total_steps={steps}", "--backend", backend, "--workers", str(workers), "--retries", "0",
            "--out", str(out)]


def one_sweep(backend: str, workers: int, *, steps: int, seeds: int, out: Path) -> dict[str, Any]:
    """Run the sweep command once; its wall time, the load around it, and the summaries it wrote."""
    cmd = sweep_command(backend, workers, steps=steps, seeds=seeds, out=out)
    load0, busy0 = _load(), _busy_cpu_s()
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    sampler = SessionCpu(proc.pid)
    sampler.start()
    _, stderr = proc.communicate()
    wall = time.perf_counter() - t0
    load1 = _load()
    own = sampler.total()  # after the last of the command's processes (Ray's included) has ended
    busy1 = _busy_cpu_s()
    others = None if busy0 is None or busy1 is None else max(0.0, busy1 - busy0 - own)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited with {proc.returncode}:\n{stderr[-3000:]}")
    raw = [json.loads(p.read_text()) for p in sorted((out / "summaries").glob("*.json"))]
    runs = [s["task_wall_time_s"] for s in raw]
    return {"wall": wall, "load": (load0, load1), "cpu_s": own, "others_cpu_s": others, "runs": len(raw),
            "run_sum": sum(runs),
            "run_mean": statistics.mean(runs), "outside": wall - sum(runs) / workers,
            "summaries": {s["key"]: {k: v for k, v in s.items() if k not in VOLATILE} for s in raw}}


def _digest(summaries: dict[str, Any]) -> str:
    """A hash of a sweep's per-run summaries (their deterministic fields), to compare measurements."""
    return hashlib.sha256(json.dumps(summaries, sort_keys=True).encode()).hexdigest()[:16]


def _others_share(m: dict[str, Any]) -> float:
    """The share of the machine's CPU (cores x wall time) that other processes took during ``m``."""
    return (m.get("others_cpu_s") or 0.0) / ((os.cpu_count() or 1) * m["wall"])


def measure(steps: int, seeds: int, repeats: int, ray_version: str, previous: dict[str, Any] | None = None, *,
            backends: tuple[str, ...] = ("local", "ray"), max_others: float = MAX_OTHERS) -> dict[str, Any]:
    """The cases of ``backends`` for one workload, ``repeats`` rounds in rotated order; the entry of ``sweep.json``.

    With ``previous`` (an entry of the same workload), the new measurements are added to its own
    (the rotation goes on from where it stopped), and every measurement's summaries must match. A
    measurement during which other processes took more than ``max_others`` of the machine's CPU is
    set aside (kept in the entry's ``discarded``, and listed in the report) and made once more.
    """
    results: dict[tuple[str, int], list[dict[str, Any]]] = {
        (b, w): list((previous or {}).get("cases", {}).get(f"{b}-{w}", [])) for b, w in CASES}
    discarded = list((previous or {}).get("discarded", []))
    cases = [c for c in CASES if c[0] in backends]
    first = min(len(results[c]) for c in cases)
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="sweep-bench-") as tmp:
        for r in range(first, first + repeats):
            order = cases[r % len(cases):] + cases[:r % len(cases)]
            for backend, workers in order:
                for attempt in range(2):
                    out = Path(tmp) / f"{backend}{workers}-s{steps}-r{r}-a{attempt}"
                    m = one_sweep(backend, workers, steps=steps, seeds=seeds, out=out)
                    m["summaries"] = _digest(m["summaries"])
                    m["measured_utc"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
                    share = _others_share(m)
                    print(f"{steps} steps, round {r + 1}: {backend:<5} workers={workers}: {m['wall']:6.1f} s (runs "
                          f"{m['run_sum']:.1f} s, outside runs {m['outside']:.1f} s), load {m['load'][0]}->"
                          f"{m['load'][1]}, CPU s {m['cpu_s']:.1f} own, {_fmt_others([m])} others ({share:.0%})",
                          flush=True)
                    if share <= max_others or attempt == 1:
                        break
                    discarded.append({"case": f"{backend}-{workers}", **m})
                    print(f"  set aside: other processes took {share:.0%} of the machine; measured again", flush=True)
                results[(backend, workers)].append(m)
    measured = [m for ms in results.values() for m in ms]
    digests = {m.get("summaries") for m in measured}
    identical = len(digests) == 1 and None not in digests and (previous or {}).get("identical", True)
    stamps = sorted(m["measured_utc"] for m in measured if "measured_utc" in m)
    return {"steps": steps, "seeds": seeds, "runs": next(m["runs"] for m in measured),
            "repeats": min(len(ms) for ms in results.values()),
            "measured_utc": stamps[0] if stamps[0] == stamps[-1] else f"{stamps[0]} to {stamps[-1][-9:]}",
            "platform": platform.platform(), "python": platform.python_version(), "ray": ray_version,
            "cores": os.cpu_count(),
            "total_s": round(time.perf_counter() - t_start + (previous or {}).get("total_s", 0), 1),
            "identical": identical, "discarded": discarded, "cases": {f"{b}-{w}": results[(b, w)] for b, w in CASES}}


def _fmt_loads(ms: list[dict[str, Any]]) -> str:
    return ", ".join(f"{m['load'][0]:.1f}→{m['load'][1]:.1f}" for m in ms)


def _fmt_others(ms: list[dict[str, Any]]) -> str:
    return ", ".join("?" if m.get("others_cpu_s") is None else f"{m['others_cpu_s']:.1f}" for m in ms)


def render_workload(w: dict[str, Any]) -> list[str]:
    """The Markdown section of one workload (an entry of ``sweep.json``).

    Each figure is the median of the case's measurements during which other processes took at most
    :data:`MAX_OTHERS` of the machine's CPU (all of them, marked, if none did); the others are listed.
    """
    every = {tuple(k.split("-")): v for k, v in w["cases"].items() if v}
    cases = {c: [m for m in ms if _others_share(m) <= MAX_OTHERS] or ms for c, ms in every.items()}
    left_out = [(c, m) for c, ms in every.items() for m in ms if m not in cases[c]]
    med = {c: statistics.median(m["wall"] for m in ms) for c, ms in cases.items()}
    loads = [x for ms in cases.values() for m in ms for x in m["load"]]
    what = WHAT.get(w["steps"], "a workload of its own size")
    counts = sorted({len(ms) for ms in cases.values()})
    lines = [
        f"## {w['runs']} runs of {w['steps']} steps",
        "",
        f"{what[0].upper()}{what[1:]}. Measured {w['measured_utc']} "
        f"({w['platform']}, Python {w['python']}, Ray {w['ray']}, {w['cores']} cores); 1-minute load average "
        f"{min(loads):.1f}-{max(loads):.1f} over the measurements; each figure the median of "
        f"{'-'.join(map(str, counts))} measurement(s) of its case (rounds in rotated order of the cases, other "
        f"processes under {MAX_OTHERS:.0%} of the CPU); {w['total_s']:.0f} s of measuring in all.",
        "",
        f"Command: `sacclf sweep --grid filter.beta=0,1 --seeds {w['seeds']} --set total_steps={w['steps']} "
        "--backend B --workers W --retries 0`.",
        "",
        "| backend | workers | command wall s | speed-up vs 1 worker | runs s (sum, in the workers) | per run s "
        "| outside runs s | load before→after, each round | other processes' CPU s, each round |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for backend, workers in CASES:
        c = (backend, str(workers))
        if c not in cases or (backend, "1") not in cases:
            continue
        ms = cases[c]
        mark = "" if all(_others_share(m) <= MAX_OTHERS for m in ms) else " (none under the limit)"
        lines.append(f"| {backend} | {workers} | {med[c]:.1f}{mark} | {med[(backend, '1')] / med[c]:.2f}x | "
                     f"{statistics.median(m['run_sum'] for m in ms):.1f} | "
                     f"{statistics.median(m['run_mean'] for m in ms):.2f} | "
                     f"{statistics.median(m['outside'] for m in ms):.1f} | {_fmt_loads(ms)} | {_fmt_others(ms)} |")
    lines += [""]
    for backend in ("local", "ray"):
        if (backend, "1") not in med or (backend, "2") not in med:
            continue
        speed = med[(backend, "1")] / med[(backend, "2")]
        ms = cases[(backend, "1")] + cases[(backend, "2")]
        worst = max(x for m in ms for x in m["load"])
        lines.append(f"- **{backend}**: {speed:.2f}x with 2 workers (goal {GOAL}x on 2 idle cores: "
                     f"{'met' if speed >= GOAL else 'not met'}); load {_fmt_loads(ms)} (highest {worst:.1f}).")
    aside = [(tuple(d["case"].split("-")), d) for d in w.get("discarded", [])] + left_out
    for (backend, workers), d in sorted(aside, key=lambda cd: cd[1]["measured_utc"]):
        lines.append(f"- Not in the figures: {backend} with {workers} worker(s) at {d['measured_utc']}, "
                     f"{d['wall']:.1f} s, while other processes took {_others_share(d):.0%} of the machine's CPU "
                     f"({d['others_cpu_s']:.0f} CPU s).")
    lines += [
        "",
        f"Per-run summaries of all {sum(len(v) for v in every.values()) + len(w.get('discarded', []))} sweeps "
        f"identical apart from wall times and load average: {'yes' if w['identical'] else 'NO'}.",
        "",
    ]
    return lines


def render(workloads: dict[str, dict[str, Any]]) -> list[str]:
    """The whole Markdown report: what is measured, then one section per workload, longest runs first."""
    lines = [
        "# Sweep speed-up: 2 workers over 1, local process pool and Ray",
        "",
        "Produced by `python benchmarks/sweep_bench.py` (or `sacclf bench sweep`); the raw figures are in "
        "`sweep.json` beside this file. Each measurement is the command `sacclf sweep --grid filter.beta=0,1 "
        "--seeds 4 --set total_steps=N --backend B --workers W` (8 training runs on NCT, quick profile: 16x16 "
        "nets, 100-step episodes), in a fresh process from an empty output directory, timed from start to exit: "
        "imports, starting the workers (spawned processes, or a local Ray instance with W CPUs), the runs, table "
        "and figures. With `--workers 1` the local backend runs the tasks in the command's own process; with 2 it "
        "starts two worker processes, each kept for all its runs.",
        "",
        "*runs s* is the sum of the runs' own times, measured inside the workers (a worker's imports and its "
        "loading of the compiled filter are done before its first run, so they are not in it); *outside runs* "
        "is the command's wall time less the run time per worker (runs s / workers): the driver's imports, "
        "starting the workers and their imports, handing the runs out and back, the table and figures, and "
        "stopping Ray. It is paid once per command, so the longer the runs, the closer the speed-up comes to 2.",
        "",
        "The machine is shared, so beside the 1-minute load average (which lags by a minute, and counts our own "
        "workers) each measurement gives the CPU seconds that *other processes* used while it ran: the machine's "
        "busy CPU time over the command (`/proc/stat`) less the command's own (the processes of its session, "
        "Ray's included, sampled every 0.25 s). On 2 cores a command of T seconds has 2T CPU seconds; what the "
        "other processes took of them, the measurement lost to the rest of the machine.",
        "",
    ]
    for key in sorted(workloads, key=lambda k: -workloads[k]["steps"]):
        lines += render_workload(workloads[key])
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", default=",".join(map(str, WORKLOADS)),
                    help="training steps per run, one workload each, comma-separated (default 2000,600)")
    ap.add_argument("--seeds", type=int, default=4, help="seeds per point; 2 points (default 4: 8 runs)")
    ap.add_argument("--repeats", type=int, default=1, help="rounds per workload, order rotated (default 1)")
    ap.add_argument("--add-rounds", action="store_true",
                    help="add the rounds to those of the same workload in sweep.json (measured in another quiet spell)")
    ap.add_argument("--render-only", action="store_true", help="measure nothing; redraw the report from sweep.json")
    ap.add_argument("--backends", default="local,ray",
                    help="the backends to measure (default local,ray; with --add-rounds, one per quiet spell)")
    ap.add_argument("--max-others", type=float, default=MAX_OTHERS,
                    help="set a measurement aside and make it again when other processes took more than this share "
                         "of the machine's CPU during it (default 0.05)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 150 steps, 1 seed, 1 round, not saved")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"Markdown result (default {DEFAULT_OUT})")
    args = ap.parse_args(argv)
    steps = [int(s) for s in str(args.steps).split(",") if s.strip()]
    if args.quick:
        steps, args.seeds, args.repeats = [150], 1, 1
        args.out = Path(tempfile.gettempdir()) / "sweep-bench-quick.md"
    try:
        import ray
    except ImportError:
        print("sweep_bench: the Ray cases need Ray: pip install '.[ray]'", file=sys.stderr)
        return 2
    raw_path = args.out.with_suffix(".json")
    workloads: dict[str, dict[str, Any]] = {}
    if raw_path.is_file():
        workloads = json.loads(raw_path.read_text()).get("workloads", {})
    if args.render_only:
        steps = []
    keys = [f"{2 * args.seeds}x{n}" for n in steps]
    for key, n in zip(keys, steps, strict=True):
        previous = workloads.get(key) if args.add_rounds else None
        workloads[key] = measure(n, args.seeds, args.repeats, ray.__version__, previous,
                                 backends=tuple(args.backends.split(",")), max_others=args.max_others)
    lines = render(workloads)
    args.out.parent.mkdir(parents=True, exist_ok=True)  # the raw figures first: the report is drawn from them
    raw_path.write_text(json.dumps({"workloads": workloads}, indent=1) + "\n")
    publish(args.out, lines)
    return 0 if all(workloads[k]["identical"] for k in keys) else 1


if __name__ == "__main__":
    sys.exit(main())
