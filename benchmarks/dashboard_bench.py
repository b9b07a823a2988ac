"""Training speed with the dashboard serving one connected browser vs headless, side by side.

For each worker kind (``thread``: training in a thread of the server process; ``process``:
training in a child process) one satellite SAC-CLF run is started under the dashboard and, once
gradient updates run, the benchmark alternates short windows of two states on that same run:

``headless``
    no browser connected, the dashboard's update loop suspended and (``process``) the child's
    telemetry forwarding off: the runner trains alone, exactly as ``sacclf train`` does (an idle
    web server thread is all that is left); with the ``thread`` worker the periodic evaluations
    are off too (the runner's ``eval_interval`` set to 0 for the window), so the ratio includes
    their cost; the ``process`` worker's child cannot be reached, it evaluates in both states;
``browser``
    one headless chromium showing the dashboard, the update loop at its full rate (scene every
    tick at 25 Hz, charts every third tick, status every fifth), the learning curve's
    evaluations every ``DEFAULT_EVAL_EVERY`` steps and the LQR ghost on.

Pairs are taken in alternating order (headless first, then browser first), and the ratio of each
pair is reported; the machine's background load changes slowly compared with a window, so the
paired ratio is much less noisy than separate runs. Env steps are counted from the runner's own
status at the start and end of each window.

CPUs: a viewer's browser runs on the viewer's machine, not beside the training. On a machine
with two or more CPUs the benchmark pins itself (the dashboard server, and the training thread or
process) to the first CPU and the browser (Playwright's driver and chromium) to the second, in
both states alike (``--no-pin`` turns this off). Everything else running on the machine still
shares both CPUs.

The browser: WebGL is software-rendered here and its cost belongs to the viewer's machine, so
the benchmark page hides the 3-D canvas (the page still receives and applies every scene and
chart message; the page itself counts the satellite-pose and chart changes it saw), and chromium
runs at normal priority (``--browser-priority normal``, the default: it competes with training
for this machine's cores, so the ratio is conservative; a viewer's browser normally runs on
another machine) or under SCHED_IDLE (``idle``: only usable when the machine has idle time; on
a busy shared machine chromium then cannot even load the page).

Writes ``benchmarks/results/dashboard.md``. Run as ``sacclf bench dashboard`` or
``python benchmarks/dashboard_bench.py [--pairs 6] [--window 8]``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import platform
import socket
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
# The 3-D view is the only canvas not inside a uPlot chart (.u-wrap).
HIDE_3D = ":not(.u-wrap) > canvas { display: none !important; }"
# Counts, in the page, how often the satellite's pose and the V(e) chart's data change.
PAGE_PROBE = """
() => {
  window.__benchProbe = {pose: 0, plot: 0, lastPose: null, lastSig: null};
  setInterval(() => {
    const p = window.__benchProbe;
    const pose = window.__viserMutable && window.__viserMutable.nodePoseData['/satellite'];
    const key = pose ? pose.wxyz.join(',') : null;
    if (key !== null && key !== p.lastPose) { p.pose += 1; p.lastPose = key; }
    const ups = (window.__viserTestpoints || {}).uplots || {};
    for (const {chart} of Object.values(ups)) {
      if (chart.root.querySelector('.u-title').textContent.startsWith('CLF value')) {
        const x = chart.data[0], y = chart.data[1];
        const sig = x.length + ':' + y[y.length - 1];
        if (sig !== p.lastSig) { p.plot += 1; p.lastSig = sig; }
      }
    }
  }, 5);
}
"""
PROBE_READ = "() => ({pose: window.__benchProbe.pose, plot: window.__benchProbe.plot, now: performance.now()})"


class _Stopper:
    def __init__(self, p: Any) -> None:
        self.p = p

    def close(self) -> None:
        self.p.stop()


@dataclasses.dataclass
class Window:
    kind: str
    pair: int
    state: str
    steps: int
    seconds: float
    scene_hz: float = float("nan")
    pose_hz: float = float("nan")
    plot_hz: float = float("nan")
    load: float = float("nan")
    cpu_train: float = float("nan")
    cpu_server: float = float("nan")
    cpu_browser: float = float("nan")
    evals: int = 0

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.seconds


def bench_config(learning_starts: int) -> Any:
    from app.server import DEFAULT_EVAL_EVERY
    from sacclf_core.config import RunConfig

    cfg = RunConfig.for_env("satellite", total_steps=10_000_000, final_eval=False, checkpoint_interval=0,
                            save_replay_buffer=False, eval_interval=DEFAULT_EVAL_EVERY)
    return cfg.with_overrides([f"sac.learning_starts={learning_starts}"])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _chromium_executable(priority: str) -> str:
    """Chromium, or a wrapper running it under SCHED_IDLE (``nice`` is not enough as root:
    chromium raises its display threads to nice -8 itself; SCHED_IDLE is inherited by all of them)."""
    if priority == "normal":
        return CHROMIUM
    path = Path(tempfile.gettempdir()) / "sacclf-bench-chromium-idle.sh"
    path.write_text(f'#!/bin/sh\nexec chrt --idle 0 {CHROMIUM} "$@"\n')
    path.chmod(0o755)
    return str(path)


def pin_cpus(args: argparse.Namespace) -> tuple[set[int], set[int]] | None:
    """Pin this (still single-threaded) process to the first CPU and keep the second for the browser.

    Every thread and child process started afterwards (viser, torch, the training process)
    inherits the first CPU; the Playwright driver and chromium are started with the second.
    """
    cpus = sorted(os.sched_getaffinity(0))
    if args.no_pin or len(cpus) < 2:
        return None
    server, viewer = {cpus[0]}, {cpus[1]}
    os.sched_setaffinity(0, server)
    return server, viewer


@contextlib.contextmanager
def chromium(priority: str, pins: tuple[set[int], set[int]] | None) -> Iterator[Any]:
    """Playwright's driver; yields a function that launches a fresh chromium (one per browser window)."""
    from playwright.sync_api import sync_playwright

    if pins is not None:
        os.sched_setaffinity(0, pins[1])  # the driver and chromium inherit the viewer's CPU
    try:
        p = sync_playwright().start()
    finally:
        if pins is not None:
            os.sched_setaffinity(0, pins[0])
    with contextlib.closing(_Stopper(p)):
        yield lambda: p.chromium.launch(executable_path=_chromium_executable(priority), args=CHROMIUM_ARGS)


_TICK = os.sysconf("SC_CLK_TCK")


def _cpu_of(stat_path: str) -> float:
    """utime + stime in s from a /proc stat file (0 if the process or thread is gone)."""
    try:
        fields = Path(stat_path).read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return 0.0
    return (int(fields[11]) + int(fields[12])) / _TICK


def _descendants(root: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [root]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def cpu_sample(train_thread: int | None, train_pid: int | None) -> dict[str, float]:
    """CPU seconds so far of: training (thread or child process), the rest of this process, the browser
    (chromium and the Playwright driver: every other descendant of this process)."""
    me = os.getpid()
    total = _cpu_of(f"/proc/{me}/stat")
    train = 0.0
    if train_thread is not None:
        train = _cpu_of(f"/proc/{me}/task/{train_thread}/stat")
    if train_pid is not None:
        train = _cpu_of(f"/proc/{train_pid}/stat")
    browser = sum(_cpu_of(f"/proc/{pid}/stat") for pid in _descendants(me)
                  if pid != train_pid and "resource_tracker" not in _cmdline(pid))
    return {"train": train, "server": total - (train if train_thread is not None else 0.0), "browser": browser}


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
    except (FileNotFoundError, ProcessLookupError):
        return ""


def _count(get_step: Callable[[], int], window: float, cpu: Callable[[], dict[str, float]]
           ) -> tuple[int, float, dict[str, float]]:
    c0, s0, t0 = cpu(), get_step(), time.monotonic()
    time.sleep(window)
    s1, t1, c1 = get_step(), time.monotonic(), cpu()
    return s1 - s0, t1 - t0, {k: (c1[k] - c0[k]) / (t1 - t0) for k in c0}


def bench_kind(kind: str, cfg: Any, runs_dir: Path, args: argparse.Namespace,
               pins: tuple[set[int], set[int]] | None) -> list[Window]:
    """Alternate headless and browser windows on one run trained by a ``kind`` worker."""
    from app.server import Dashboard, make_server
    from app.worker import ProcessWorker, make_worker

    worker = make_worker(kind)
    server = make_server("127.0.0.1", _free_port())
    dash = Dashboard(server, worker, cfg, runs_dir, ghost=True)
    url = f"http://127.0.0.1:{server.get_port()}"

    def step() -> int:
        status = worker.fetch_status() if isinstance(worker, ProcessWorker) else worker.status()
        return int(status.step)

    tab: dict[str, Any] = {}

    def evaluations(on: bool) -> None:
        """Periodic evaluations on or off (thread worker: the runner reads its config every step)."""
        runner = getattr(worker, "runner", None)
        if runner is not None:
            runner.config = runner.config.replace(eval_interval=cfg.eval_interval if on else 0)

    def go_headless(launch: Any) -> None:
        if "browser" in tab:
            tab.pop("page")
            tab.pop("browser").close()
        evaluations(False)
        dash.suspend_updates(True)
        if isinstance(worker, ProcessWorker):
            worker.set_forwarding(False)
        wait_for(lambda: not server.get_clients(), 30.0)

    def go_browser(launch: Any) -> None:
        if isinstance(worker, ProcessWorker):
            worker.set_forwarding(True)
        evaluations(True)
        dash.suspend_updates(False)
        if "browser" in tab:
            tab.pop("page")
            tab.pop("browser").close()
        tab["browser"] = launch()
        page = tab["page"] = tab["browser"].new_page(viewport={"width": 1600, "height": 1000})
        page.set_default_timeout(300_000)
        page.goto(url, wait_until="commit")
        page.wait_for_function("() => document.readyState == 'complete' && "
                               "Object.keys((window.__viserTestpoints||{}).uplots||{}).length == 6")
        page.add_style_tag(content=HIDE_3D)
        page.evaluate(PAGE_PROBE)

    from app.worker import wait_for

    def cpu() -> dict[str, float]:
        if isinstance(worker, ProcessWorker):
            return cpu_sample(None, worker.pid)
        return cpu_sample(worker.training_thread_id, None)

    out: list[Window] = []
    try:
        dash.start()
        with chromium(args.browser_priority, pins) as launch:
            if not wait_for(lambda: step() >= args.learning_starts + 50, 600.0):
                raise RuntimeError("training did not reach the warm-up step count within 600 s")
            for pair in range(1, args.pairs + 1):
                order = ("headless", "browser") if pair % 2 else ("browser", "headless")
                for state in order:
                    (go_headless if state == "headless" else go_browser)(launch)
                    time.sleep(args.settle)
                    if state == "browser":
                        page = tab["page"]
                        probe0, u0 = page.evaluate(PROBE_READ), dash.scene_updates
                    e0 = _evals(dash)
                    steps, secs, cores = _count(step, args.window, cpu)
                    w = Window(kind, pair, state, steps, secs, load=os.getloadavg()[0], cpu_train=cores["train"],
                               cpu_server=cores["server"], cpu_browser=cores["browser"], evals=_evals(dash) - e0)
                    if state == "browser":
                        probe1 = page.evaluate(PROBE_READ)
                        page_s = (probe1["now"] - probe0["now"]) / 1000.0
                        w.scene_hz = (dash.scene_updates - u0) / secs
                        w.pose_hz = (probe1["pose"] - probe0["pose"]) / page_s
                        w.plot_hz = (probe1["plot"] - probe0["plot"]) / page_s
                    out.append(w)
                    print(f"{kind:7s} pair {pair} {state:8s}: {w.steps_per_s:6.1f} steps/s  scene {_f(w.scene_hz)}/s  "
                          f"page pose {_f(w.pose_hz)}/s  page chart {_f(w.plot_hz)}/s  load {w.load:.1f}  cores: "
                          f"train {w.cpu_train:.2f} server {w.cpu_server:.2f} browser {w.cpu_browser:.2f}", flush=True)
            if "browser" in tab:
                tab.pop("browser").close()
    finally:
        dash.shutdown()
        server.stop()
        worker.close()
    return out


def _evals(dash: Any) -> int:
    """Evaluations written to the current run's evaluations.jsonl so far."""
    files = dash._files
    if files is None:
        return 0
    try:
        return sum(1 for _ in open(files.run_dir / "evaluations.jsonl"))
    except OSError:
        return 0


def _ratios(windows: list[Window], kind: str) -> list[float]:
    out = []
    for pair in sorted({w.pair for w in windows if w.kind == kind}):
        by = {w.state: w for w in windows if w.kind == kind and w.pair == pair}
        if {"headless", "browser"} <= set(by):
            out.append(by["browser"].steps_per_s / by["headless"].steps_per_s)
    return out


def write_report(windows: list[Window], path: Path, args: argparse.Namespace) -> str:
    lines = [
        "# Dashboard benchmark: training speed with one browser connected vs headless",
        "",
        f"Command: `python benchmarks/dashboard_bench.py --pairs {args.pairs} --window {args.window:g} "
        f"--browser-priority {args.browser_priority}` (also `sacclf bench dashboard`).",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPU(s), Python {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, niceness {os.nice(0)} (both states alike). "
        "The machine was shared with other jobs (load: 1-minute load average at the end of each window).",
        "",
        f"One satellite SAC-CLF run per worker kind (default SAC network, learning_starts = "
        f"{args.learning_starts}); windows of {args.window:g} s alternate on that run between "
        "*headless* (no browser, dashboard updates suspended, no telemetry forwarding: the runner "
        "alone) and *browser* (one chromium showing the dashboard at the full update rate). "
        "Chromium runs "
        + ("under SCHED_IDLE" if args.browser_priority == "idle" else "at normal priority")
        + " with the software-rendered 3-D canvas hidden; the page still applies every message, and "
        "'in page' columns count the satellite-pose and V(e)-chart changes the page itself saw. "
        + ("The dashboard server and the training are pinned to one CPU, the browser to the other "
           "(the viewer's machine); other jobs on the machine share both." if not args.no_pin and
           (os.cpu_count() or 1) >= 2 else "No CPU pinning."),
        "",
        "CPU columns are cores used during the window (CPU seconds per wall second, from /proc): the "
        "training thread or process, the server (the rest of the dashboard process), and the browser "
        "(chromium plus the Playwright driver).",
        "",
        "In the browser windows the dashboard also evaluates the deterministic policy for the learning "
        f"curve every {args.eval_interval:,} steps ({args.eval_episodes} episodes through the filter, in the "
        "training thread, so their CPU counts against training) and flies the LQR ghost; 'evals' counts the "
        "evaluations that fell in the window. Headless windows of the thread worker run without evaluations; "
        "the process worker's child evaluates in both states.",
        "",
        "| worker | pair | state | steps/s | scene pushes/s (server) | pose changes/s (in page) "
        "| V(e) chart updates/s (in page) | evals | load | CPU train | CPU server | CPU browser |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for w in windows:
        lines.append(f"| {w.kind} | {w.pair} | {w.state} | {w.steps_per_s:.1f} | {_f(w.scene_hz)} | "
                     f"{_f(w.pose_hz)} | {_f(w.plot_hz)} | {w.evals} | {w.load:.1f} | {w.cpu_train:.2f} "
                     f"| {w.cpu_server:.2f} | {w.cpu_browser:.2f} |")
    lines += ["", "| worker | pairs | median ratio browser / headless | min | max | mean steps/s headless "
              "| mean steps/s browser | mean CPU server, headless → browser | mean CPU browser | "
              "train steps per CPU-s, headless → browser | ratio per CPU-s |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for kind in dict.fromkeys(w.kind for w in windows):
        r = _ratios(windows, kind)
        if not r:
            continue

        def mean(attr: str, state: str, kind: str = kind) -> float:
            return statistics.mean(getattr(w, attr) for w in windows if w.kind == kind and w.state == state)

        def per_cpu(state: str, kind: str = kind) -> float:
            ws = [w for w in windows if w.kind == kind and w.state == state]
            return sum(w.steps for w in ws) / sum(w.cpu_train * w.seconds for w in ws)

        lines.append(f"| {kind} | {len(r)} | **{statistics.median(r):.3f}** | {min(r):.3f} | {max(r):.3f} | "
                     f"{mean('steps_per_s', 'headless'):.1f} | {mean('steps_per_s', 'browser'):.1f} | "
                     f"{mean('cpu_server', 'headless'):.2f} → {mean('cpu_server', 'browser'):.2f} | "
                     f"{mean('cpu_browser', 'browser'):.2f} | {per_cpu('headless'):.1f} → {per_cpu('browser'):.1f} | "
                     f"**{per_cpu('browser') / per_cpu('headless'):.3f}** |")
    text = "\n".join(lines) + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return text


def _f(v: float) -> str:
    return "–" if v != v else f"{v:.1f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    p.add_argument("--pairs", type=int, default=6, help="headless/browser window pairs per worker kind")
    p.add_argument("--window", type=float, default=8.0, help="length of one window, s")
    p.add_argument("--settle", type=float, default=2.0, help="seconds after switching state before counting")
    p.add_argument("--learning-starts", type=int, default=200)
    p.add_argument("--kinds", default="thread,process", help="worker kinds to measure, comma separated")
    p.add_argument("--browser-priority", choices=("idle", "normal"), default="normal",
                   help="normal: chromium competes for the CPU like any process (conservative); idle: SCHED_IDLE, "
                        "only usable on an otherwise idle machine")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "dashboard.md")
    p.add_argument("--no-pin", action="store_true", help="do not pin server/training and browser to separate CPUs")
    args = p.parse_args(argv)
    pins = pin_cpus(args)  # first, before any thread exists
    import logging

    logging.basicConfig(level=logging.WARNING)
    cfg = bench_config(args.learning_starts)
    args.eval_interval, args.eval_episodes = cfg.eval_interval, cfg.eval_episodes
    windows: list[Window] = []
    with tempfile.TemporaryDirectory(prefix="sacclf-dashbench-") as tmp:
        for kind in (k.strip() for k in args.kinds.split(",")):
            windows += bench_kind(kind, cfg, Path(tmp) / kind, args, pins)
    print(write_report(windows, args.out, args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
