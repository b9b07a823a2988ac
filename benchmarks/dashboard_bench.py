"""Training speed under the dashboard with one browser connected vs headless, side by side.

Modes, interleaved round by round so that the machine's background load hits all alike:

``headless``
    the training runner alone in this process (what ``sacclf train`` runs);
``thread``
    the dashboard server in this process, training in a thread of it (``--worker thread``),
    one headless chromium connected and receiving every update;
``process``
    the same with training in a child process (``--worker process``).

Each measurement starts a fresh satellite run, waits until gradient updates are running
(``learning_starts`` steps plus a settling time), then counts environment steps over a fixed
wall-clock window. The browser runs at ``SCHED_IDLE``: a viewer's browser normally runs on another
machine, and on a shared machine it must not take the CPU the training needs (WebGL is
software-rendered here). The page counts how often the satellite pose and the V(e) chart
changed, to show the browser really received updates at the full rate.

Writes ``benchmarks/results/dashboard.md``. Run as ``sacclf bench dashboard`` or
``python benchmarks/dashboard_bench.py [--window 30] [--rounds 2]``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]

# Counts, in the page, how often the satellite's pose and the first chart's data change.
PAGE_PROBE = """
() => {
  window.__benchProbe = {pose: 0, plot: 0, lastPose: null, lastLen: null, t0: performance.now()};
  setInterval(() => {
    const p = window.__benchProbe;
    const pose = window.__viserMutable && window.__viserMutable.nodePoseData['/satellite'];
    const key = pose ? pose.wxyz.join(',') : null;
    if (key !== null && key !== p.lastPose) { p.pose += 1; p.lastPose = key; }
    const ups = (window.__viserTestpoints || {}).uplots || {};
    const first = Object.values(ups)[0];
    const sig = first ? first.chart.data[0].length + ':' + first.chart.data[1][first.chart.data[1].length - 1] : null;
    if (sig !== null && sig !== p.lastLen) { p.plot += 1; p.lastLen = sig; }
  }, 10);
}
"""


@dataclasses.dataclass
class Measurement:
    mode: str
    round: int
    steps: int
    seconds: float
    pose_hz: float = float("nan")
    plot_hz: float = float("nan")
    scene_hz: float = float("nan")
    load: float = float("nan")

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.seconds


def bench_config(learning_starts: int):  # -> RunConfig
    from sacclf_core.config import RunConfig

    cfg = RunConfig.for_env("satellite", total_steps=10_000_000, final_eval=False, checkpoint_interval=0,
                            save_replay_buffer=False)
    return cfg.with_overrides([f"sac.learning_starts={learning_starts}"])


def _measure(get_step, warmup_steps: int, settle: float, window: float) -> tuple[int, float]:
    """Wait for ``warmup_steps`` and ``settle`` s, then count steps over ``window`` s."""
    deadline = time.monotonic() + 600.0
    while get_step() < warmup_steps:
        if time.monotonic() > deadline:
            raise RuntimeError("training did not reach the warm-up step count within 600 s")
        time.sleep(0.1)
    time.sleep(settle)
    s0, t0 = get_step(), time.monotonic()
    time.sleep(window)
    s1, t1 = get_step(), time.monotonic()
    return s1 - s0, t1 - t0


def _load() -> float:
    """1-minute load average (other jobs on the machine)."""
    return os.getloadavg()[0]


def run_headless(cfg, out: Path, warmup: int, settle: float, window: float, rnd: int) -> Measurement:
    from sacclf_core.training import Runner

    runner = Runner(cfg, out)
    runner.start()
    try:
        steps, secs = _measure(lambda: runner.status().step, warmup, settle, window)
    finally:
        runner.stop()
        runner.join(120.0)
    return Measurement("headless", rnd, steps, secs, load=_load())


@contextlib.contextmanager
def browser(url: str) -> Iterator[object]:
    """A headless chromium (SCHED_IDLE) showing ``url``; yields the page."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        env = dict(os.environ)
        b = p.chromium.launch(executable_path=_idle_chromium(), args=CHROMIUM_ARGS, env=env)
        try:
            page = b.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url)
            page.wait_for_function("() => Object.keys((window.__viserTestpoints||{}).uplots||{}).length >= 5",
                                   timeout=120_000)
            page.evaluate(PAGE_PROBE)
            yield page
        finally:
            b.close()


def _idle_chromium() -> str:
    """A wrapper script that runs chromium under SCHED_IDLE (Playwright wants one executable).

    ``nice`` alone is not enough when running as root: chromium raises its display threads to
    nice -8 itself. SCHED_IDLE is inherited by every chromium process and thread.
    """
    path = Path(tempfile.gettempdir()) / "sacclf-bench-chromium-idle.sh"
    path.write_text(f'#!/bin/sh\nexec chrt --idle 0 {CHROMIUM} "$@"\n')
    path.chmod(0o755)
    return str(path)


def run_dashboard(kind: str, cfg, out: Path, warmup: int, settle: float, window: float, rnd: int) -> Measurement:

    from app.server import Dashboard, make_server
    from app.worker import make_worker

    worker = make_worker(kind)
    server = make_server("127.0.0.1", _free_port())
    dash = Dashboard(server, worker, cfg, out)
    try:
        dash.start()
        url = f"http://127.0.0.1:{server.get_port()}"
        with browser(url) as page:
            status = lambda: worker.status()  # noqa: E731
            deadline = time.monotonic() + 600.0
            while (status() is None or status().step < warmup) and time.monotonic() < deadline:
                time.sleep(0.1)
            time.sleep(settle)
            probe0 = page.evaluate("() => ({...window.__benchProbe, now: performance.now()})")
            u0 = dash.scene_updates
            s0, t0 = status().step, time.monotonic()
            time.sleep(window)
            s1, t1 = status().step, time.monotonic()
            u1 = dash.scene_updates
            probe1 = page.evaluate("() => ({...window.__benchProbe, now: performance.now()})")
        secs_page = (probe1["now"] - probe0["now"]) / 1000.0
        return Measurement(kind, rnd, s1 - s0, t1 - t0, pose_hz=(probe1["pose"] - probe0["pose"]) / secs_page,
                           plot_hz=(probe1["plot"] - probe0["plot"]) / secs_page, scene_hz=(u1 - u0) / (t1 - t0),
                           load=_load())
    finally:
        dash.shutdown()
        server.stop()
        worker.close()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_report(results: list[Measurement], path: Path, args: argparse.Namespace) -> str:
    """Markdown table: every measurement, then the per-round ratios' median per mode."""
    head = {m.round: m.steps_per_s for m in results if m.mode == "headless"}
    lines = [
        "# Dashboard benchmark: training speed with one browser connected vs headless",
        "",
        f"Command: `python benchmarks/dashboard_bench.py --window {args.window:g} --rounds {args.rounds}` "
        "(also `sacclf bench dashboard`).",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPU(s), Python {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}. The machine was shared with other jobs "
        "(load column: 1-minute load average at the end of each window).",
        "",
        f"Satellite SAC-CLF run, default SAC network, learning_starts = {args.learning_starts}; each "
        f"measurement starts a fresh run and counts env steps over {args.window:g} s of wall time once "
        "gradient updates run. Modes are interleaved round by round; a mode's ratio is taken against "
        "the headless run of the same round. The browser is headless chromium (1280x800, software "
        "WebGL) scheduled SCHED_IDLE, standing in for a viewer's browser on another machine; "
        "'in page' columns count the changes the page itself saw.",
        "",
        "| round | mode | steps/s | ratio to headless (same round) | scene pushes/s (server) | "
        "pose changes/s (in page) | V(e) chart updates/s (in page) | load |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m in results:
        ratio = m.steps_per_s / head[m.round] if m.round in head else float("nan")
        lines.append(f"| {m.round} | {m.mode} | {m.steps_per_s:.1f} | {ratio:.3f} | {_f(m.scene_hz)} | "
                     f"{_f(m.pose_hz)} | {_f(m.plot_hz)} | {m.load:.1f} |")
    lines += ["", "| mode | mean steps/s | median ratio to headless | min ratio | max ratio |", "|---|---|---|---|---|"]
    for mode in dict.fromkeys(m.mode for m in results):
        ms = [m for m in results if m.mode == mode]
        ratios = [m.steps_per_s / head[m.round] for m in ms if m.round in head]
        lines.append(f"| {mode} | {statistics.mean(m.steps_per_s for m in ms):.1f} | "
                     f"{statistics.median(ratios):.3f} | {min(ratios):.3f} | {max(ratios):.3f} |")
    text = "\n".join(lines) + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return text


def _f(v: float) -> str:
    return "–" if v != v else f"{v:.1f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--window", type=float, default=12.0, help="measurement window per mode, s")
    p.add_argument("--settle", type=float, default=3.0, help="seconds after warm-up before measuring")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--learning-starts", type=int, default=200)
    p.add_argument("--modes", default="headless,thread,process")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "dashboard.md")
    args = p.parse_args(argv)
    import logging

    logging.basicConfig(level=logging.WARNING)
    cfg = bench_config(args.learning_starts)
    warmup = args.learning_starts + 50
    modes = [m.strip() for m in args.modes.split(",")]
    results: list[Measurement] = []
    with tempfile.TemporaryDirectory(prefix="sacclf-dashbench-") as tmp:
        for rnd in range(1, args.rounds + 1):
            for mode in modes:
                out = Path(tmp) / f"{mode}-{rnd}"
                if mode == "headless":
                    m = run_headless(cfg, out, warmup, args.settle, args.window, rnd)
                else:
                    m = run_dashboard(mode, cfg, out, warmup, args.settle, args.window, rnd)
                results.append(m)
                print(f"{m.mode:8s} round {rnd}: {m.steps_per_s:7.1f} steps/s  scene {_f(m.scene_hz)}/s  "
                      f"page pose {_f(m.pose_hz)}/s  page chart {_f(m.plot_hz)}/s  load {m.load:.1f}", flush=True)
    print(write_report(results, args.out, args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
