"""Load and soak of the dashboard: many tabs, connect/disconnect cycles, fast slider changes, hours.

The dashboard runs in this process exactly as ``sacclf-dashboard`` runs it (viser server on
127.0.0.1 only, the default process worker, real SAC-CLF training on NCT with small networks);
tabs are websocket clients speaking viser's protocol (``tests/_wsclient.py``), each a real viser
client that receives and decodes every frame. Every phase is bounded in count and time and stops
by itself.

Phases (``--phase``, default all but ``soak``):

``tabs``
    ``--clients`` tabs (default 5) connected at once for ``--tabs-s`` seconds: frames per
    second each tab receives, the page's HTTP answer time, training steps per second.
``cycles``
    ``--cycles`` (default 50) connect / wait for the GUI / disconnect cycles: time per cycle,
    clients left registered afterwards, resident memory before and after.
``sliders``
    one tab moves eta0 ``--rate`` times a second (default 100) for ``--slider-s`` seconds
    (default 10): every change the server accepted, in the order sent; the run's
    ``events.jsonl`` shows the values the filter took, which must be that sequence with the
    ones superseded before the next environment step left out (the runner applies the latest
    change before each step), ending with the last value sent.
``soak``
    one tab for ``--soak-s`` seconds (default 600) with an eta0 change every 5 s: resident
    memory of the server process and of the training process sampled every 10 s, the longest
    gap between two frames, training steps.

Writes ``benchmarks/results/load.md`` (``--out``). Examples::

    python benchmarks/load_dashboard.py                      # tabs, cycles, sliders (~2 min)
    python benchmarks/load_dashboard.py --phase soak         # 10 minutes
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # the websocket client of viser's protocol, tests/_wsclient.py

PHASES = ("tabs", "cycles", "sliders", "soak")
TINY = ["sac.learning_starts=100", "sac.batch_size=64", "sac.net_arch=32,32", "sac.buffer_size=20000",
        "final_eval=false", "checkpoint_interval=0", "save_replay_buffer=false", "total_steps=100000000"]


def rss_mb(pid: int) -> float:
    """Resident set size of a process, MB (from /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Served:
    """A dashboard served from this process."""

    dash: Any
    server: Any
    worker: Any
    url: str
    http: str
    run_dir_root: Path
    notes: list[str] = field(default_factory=list)

    def step(self) -> int:
        st = self.worker.status()
        return -1 if st is None else int(st.step)

    def training_pid(self) -> int | None:
        return getattr(self.worker, "pid", None)

    def rss(self) -> tuple[float, float]:
        pid = self.training_pid()
        return rss_mb(os.getpid()), (rss_mb(pid) if pid else float("nan"))

    def http_ms(self) -> float:
        t0 = time.perf_counter()
        with urllib.request.urlopen(self.http, timeout=10) as r:
            r.read()
        return (time.perf_counter() - t0) * 1e3

    def close(self) -> None:
        self.dash.shutdown()
        self.server.stop()
        self.worker.close()


def serve(runs_dir: Path, worker_kind: str | None = None, extra: list[str] | None = None) -> Served:
    """Start a dashboard on 127.0.0.1 with real training and wait for its first steps."""
    from app.access import AccessPolicy
    from app.gate import OperatorGate
    from app.server import Dashboard, make_server
    from app.worker import DEFAULT_WORKER, make_worker, wait_for
    from sacclf_core.config import RunConfig

    config = RunConfig.for_env("nct").with_overrides([*TINY, *(extra or [])])
    port = free_port()
    server = make_server("127.0.0.1", port)
    worker = make_worker(worker_kind or DEFAULT_WORKER)
    dash = Dashboard(server, worker, config, runs_dir)
    OperatorGate(dash, AccessPolicy(host="127.0.0.1", passcode=None))
    dash.start()
    port = server.get_port()
    s = Served(dash, server, worker, f"ws://127.0.0.1:{port}", f"http://127.0.0.1:{port}/", runs_dir)
    if not wait_for(lambda: s.step() >= 200, 180):
        s.close()
        raise RuntimeError("training did not reach step 200 within 180 s")
    return s


def tab(s: Served, timeout: float = 30.0) -> Any:
    from _wsclient import WsClient

    c = WsClient(s.url).connect()
    if not c.wait_for(lambda: c.find("eta0") is not None, timeout):
        c.close()
        raise RuntimeError("a tab did not receive the GUI within 30 s")
    return c


def steps_per_s(s: Served, seconds: float) -> float:
    a, t0 = s.step(), time.monotonic()
    time.sleep(seconds)
    return (s.step() - a) / (time.monotonic() - t0)


# --------------------------------------------------------------------------------------- phases
def phase_tabs(s: Served, clients: int = 5, seconds: float = 20.0) -> dict[str, Any]:
    """Several tabs at once."""
    alone = steps_per_s(s, min(5.0, seconds / 2))
    tabs = [tab(s) for _ in range(clients)]
    try:
        f0 = [t.frames for t in tabs]
        step0, t0 = s.step(), time.monotonic()
        http = []
        while time.monotonic() - t0 < seconds:
            http.append(s.http_ms())
            time.sleep(1.0)
        dt = time.monotonic() - t0
        fps = [(t.frames - a) / dt for t, a in zip(tabs, f0, strict=True)]
        rate = (s.step() - step0) / dt
        registered = len(s.server.get_clients())
    finally:
        for t in tabs:
            t.close()
    return {"clients": clients, "seconds": seconds, "frames_per_s_min": min(fps), "frames_per_s_max": max(fps),
            "http_ms_median": statistics.median(http), "http_ms_max": max(http), "steps_per_s": rate,
            "steps_per_s_no_tab": alone, "registered": registered, "errors": [str(t.error) for t in tabs if t.error]}


def phase_cycles(s: Served, cycles: int = 50) -> dict[str, Any]:
    """Connect, wait for the GUI, disconnect, ``cycles`` times."""
    from app.worker import wait_for

    # Tabs of an earlier phase may still be leaving: start from a client count that holds still.
    base = _steady_client_count(s)
    rss0 = s.rss()
    step0 = s.step()
    times = []
    for _ in range(cycles):
        t0 = time.perf_counter()
        c = tab(s)
        c.close()
        times.append(time.perf_counter() - t0)
    settled = wait_for(lambda: len(s.server.get_clients()) == base, 10)
    wait_for(lambda: s.step() > step0, 10)  # training goes on (its counter reaches the server in batches)
    return {"cycles": cycles, "cycle_s_median": statistics.median(times), "cycle_s_max": max(times),
            "clients_left": len(s.server.get_clients()) - base, "settled": settled, "rss_before": rss0,
            "rss_after": s.rss(), "steps": s.step() - step0, "http_ms": s.http_ms()}


def _steady_client_count(s: Served, quiet: float = 0.5, timeout: float = 10.0) -> int:
    """The number of connected clients once it has not changed for ``quiet`` s (or at ``timeout``)."""
    end = time.monotonic() + timeout
    count, since = len(s.server.get_clients()), time.monotonic()
    while time.monotonic() < end and time.monotonic() - since < quiet:
        time.sleep(0.02)
        now = len(s.server.get_clients())
        if now != count:
            count, since = now, time.monotonic()
    return count


def _is_subsequence(sub: list[float], seq: list[float]) -> bool:
    it = iter(seq)
    return all(any(x == y for y in it) for x in sub)


def phase_sliders(s: Served, rate: float = 100.0, seconds: float = 10.0) -> dict[str, Any]:
    """One tab moves eta0 ``rate`` times a second for ``seconds``; check order and application."""
    from app.worker import wait_for

    c = tab(s)
    try:
        uuid = c.find("eta0")
        start_changes = len(s.dash.changes)
        applied_before = len(_events_values(s))
        step0 = s.step()
        n = int(rate * seconds)
        sent: list[float] = []
        t0 = time.monotonic()
        for i in range(n):
            value = round(0.05 + 0.01 * (i % 150), 2)  # never repeats back to back, all valid
            c.set_value(uuid, value)
            sent.append(value)
            delay = t0 + (i + 1) / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        send_s = time.monotonic() - t0
        last = sent[-1]
        applied_ok = wait_for(lambda: s.worker.filter_params().eta0 == last, 30)
        wait_for(lambda: len(s.dash.changes) - start_changes >= n, 30)
        accepted = [new for (_, name, _, new, _) in s.dash.changes[start_changes:] if name == "eta0"]
        steps = s.step() - step0
        http = s.http_ms()
    finally:
        c.close()
    wait_for(lambda: _events_values(s)[-1:] == [last], 10)
    applied = _events_values(s)[applied_before:]
    return {"rate": rate, "seconds": seconds, "sent": n, "send_s": send_s, "accepted": len(accepted),
            "accepted_in_order": accepted == sent, "applied_to_filter": len(applied),
            "applied_is_ordered_subsequence": _is_subsequence(applied, sent), "final_applied": applied_ok,
            "steps_during": steps, "http_ms_after": http}


def _run_dir(s: Served) -> Path:
    return Path(s.worker.status().out_dir)


def _events_values(s: Served) -> list[float]:
    """The eta0 values the run's filter took, in order (its events.jsonl)."""
    path = _run_dir(s) / "events.jsonl"
    out = []
    for line in path.read_text().splitlines():
        try:
            ev = json.loads(line)
        except json.JSONDecodeError:
            continue
        if ev.get("event") == "set_filter_params" and "eta0" in ev.get("changed", {}):
            out.append(float(ev["changed"]["eta0"][1]))
    return out


def phase_soak(s: Served, seconds: float = 600.0, sample_s: float = 10.0, change_s: float = 5.0,
               log: Any = None) -> dict[str, Any]:
    """One tab for ``seconds``; memory sampled every ``sample_s``; an eta0 change every ``change_s``."""
    c = tab(s)
    samples: list[tuple[float, float, float, int, int]] = []
    max_gap = 0.0
    changes = 0
    try:
        uuid = c.find("eta0")
        t0 = time.monotonic()
        next_sample = next_change = t0
        last_frames, last_frame_t = c.frames, t0
        while (now := time.monotonic()) - t0 < seconds:
            if c.frames != last_frames:
                last_frames, last_frame_t = c.frames, now
            max_gap = max(max_gap, now - last_frame_t)
            if now >= next_change:
                changes += 1
                c.set_value(uuid, round(0.05 + 0.05 * (changes % 20), 2))
                next_change += change_s
            if now >= next_sample:
                srv, trn = s.rss()
                samples.append((now - t0, srv, trn, s.step(), c.frames))
                if log is not None:
                    log(f"soak t={now - t0:5.0f}s server {srv:7.1f} MB training {trn:7.1f} MB "
                        f"step {s.step()} frames {c.frames}")
                next_sample += sample_s
            time.sleep(0.05)
        error = c.error
    finally:
        c.close()
    warm = [x for x in samples if x[0] >= min(60.0, seconds / 5)]
    first, last = warm[0], warm[-1]
    span_min = max((last[0] - first[0]) / 60.0, 1e-9)
    return {"seconds": seconds, "samples": samples, "changes": changes, "max_frame_gap_s": max_gap,
            "server_growth_mb": last[1] - first[1], "training_growth_mb": last[2] - first[2],
            "server_slope_mb_per_min": (last[1] - first[1]) / span_min,
            "training_slope_mb_per_min": (last[2] - first[2]) / span_min,
            "warm_from_s": first[0], "steps": last[3] - samples[0][3], "error": None if error is None else str(error),
            "final_eta0_ok": s.worker.filter_params().eta0 == round(0.05 + 0.05 * (changes % 20), 2)}


# --------------------------------------------------------------------------------------- report
def report(results: dict[str, dict[str, Any]], args: argparse.Namespace, served_notes: list[str]) -> str:
    lines = ["# Dashboard load and soak", "",
             f"`python benchmarks/load_dashboard.py {' '.join(sys.argv[1:])}` on {platform.node()} "
             f"({os.cpu_count()} CPUs, shared with other work), {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.",
             "Server on 127.0.0.1, process worker, real SAC-CLF training on NCT (32x32 networks); tabs are "
             "websocket clients of viser's protocol that decode every frame (`tests/_wsclient.py`). "
             "Resident memory from /proc (server process, which also runs the clients; training process).", ""]
    lines += served_notes
    if "tabs" in results:
        r = results["tabs"]
        lines += ["## Several tabs at once", "",
                  "| tabs | s | frames/s per tab (min-max) | HTTP / (median, max) | steps/s with tabs | steps/s, none |"
                  "",
                  "|---|---|---|---|---|---|",
                  f"| {r['clients']} | {r['seconds']:.0f} | {r['frames_per_s_min']:.1f}-{r['frames_per_s_max']:.1f} | "
                  f"{r['http_ms_median']:.0f} ms, {r['http_ms_max']:.0f} ms | {r['steps_per_s']:.0f} | "
                  f"{r['steps_per_s_no_tab']:.0f} |", "",
                  f"Registered clients during the phase: {r['registered']}; "
                  f"client errors: {r['errors'] or 'none'}.", ""]
    if "cycles" in results:
        r = results["cycles"]
        lines += ["## Connect / disconnect cycles", "",
                  "| cycles | s per cycle (median, max) | clients left | RSS server before → after | "
                  "RSS training before → after | steps meanwhile |", "|---|---|---|---|---|---|",
                  f"| {r['cycles']} | {r['cycle_s_median']:.2f}, {r['cycle_s_max']:.2f} | {r['clients_left']} | "
                  f"{r['rss_before'][0]:.1f} → {r['rss_after'][0]:.1f} MB | {r['rss_before'][1]:.1f} → "
                  f"{r['rss_after'][1]:.1f} MB | {r['steps']} |", ""]
    if "sliders" in results:
        r = results["sliders"]
        lines += ["## Slider changes", "",
                  "| rate | s | sent (send time) | accepted, in order | reached the filter (ordered subsequence) | "
                  "last value applied | steps meanwhile |", "|---|---|---|---|---|---|---|",
                  f"| {r['rate']:.0f}/s | {r['seconds']:.0f} | {r['sent']} ({r['send_s']:.1f} s) | {r['accepted']}, "
                  f"{'yes' if r['accepted_in_order'] else 'NO'} | {r['applied_to_filter']} "
                  f"({'yes' if r['applied_is_ordered_subsequence'] else 'NO'}) | "
                  f"{'yes' if r['final_applied'] else 'NO'} | {r['steps_during']} |", "",
                  "Changes that arrive between two environment steps are all accepted and listed; the filter "
                  "takes the latest before the next step, so fewer values reach it than were sent.", ""]
    if "soak" in results:
        r = results["soak"]
        lines += ["## Soak", "",
                  f"{r['seconds'] / 60:.0f} min, one tab, {r['changes']} eta0 changes; longest gap between frames "
                  f"{r['max_frame_gap_s']:.2f} s; {r['steps']} training steps; client error: {r['error'] or 'none'}; "
                  f"last change applied: {'yes' if r['final_eta0_ok'] else 'NO'}.", "",
                  f"Resident memory growth from t = {r['warm_from_s']:.0f} s to the end: server "
                  f"{r['server_growth_mb']:+.1f} MB ({r['server_slope_mb_per_min']:+.2f} MB/min), training "
                  f"{r['training_growth_mb']:+.1f} MB ({r['training_slope_mb_per_min']:+.2f} MB/min).", "",
                  "| t [s] | server RSS [MB] | training RSS [MB] | step | frames |", "|---|---|---|---|---|"]
        keep = r["samples"][:: max(1, len(r["samples"]) // 12)] + r["samples"][-1:]
        lines += [f"| {t:.0f} | {a:.1f} | {b:.1f} | {st} | {f} |" for t, a, b, st, f in keep]
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--phase", action="append", choices=PHASES, help="phase(s) to run (default tabs, cycles, sliders)")
    p.add_argument("--clients", type=int, default=5)
    p.add_argument("--tabs-s", type=float, default=20.0)
    p.add_argument("--cycles", type=int, default=50)
    p.add_argument("--rate", type=float, default=100.0)
    p.add_argument("--slider-s", type=float, default=10.0)
    p.add_argument("--soak-s", type=float, default=600.0)
    p.add_argument("--warm-steps", type=int, default=0,
                   help="before the soak, wait (at most 30 min) until training passes this step, so that the "
                        "bounded buffers (telemetry ring of 20,000 steps, replay buffer) are full")
    p.add_argument("--worker", choices=("process", "thread"), default=None)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "load.md")
    args = p.parse_args(argv)
    for name, value, low, high in [("--clients", args.clients, 1, 50), ("--cycles", args.cycles, 1, 1000),
                                   ("--rate", args.rate, 1, 1000), ("--slider-s", args.slider_s, 1, 600),
                                   ("--soak-s", args.soak_s, 10, 6 * 3600), ("--tabs-s", args.tabs_s, 2, 600)]:
        if not low <= value <= high:
            p.error(f"{name} must be in [{low}, {high}], got {value}")
    phases = args.phase or ["tabs", "cycles", "sliders"]
    results: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="sacclf-load-") as tmp:
        s = serve(Path(tmp) / "runs", args.worker)
        try:
            for ph in phases:
                print(f"phase {ph} ...", flush=True)
                if ph == "tabs":
                    results[ph] = phase_tabs(s, args.clients, args.tabs_s)
                elif ph == "cycles":
                    results[ph] = phase_cycles(s, args.cycles)
                elif ph == "sliders":
                    results[ph] = phase_sliders(s, args.rate, args.slider_s)
                else:
                    if args.warm_steps:
                        from app.worker import wait_for

                        t0 = time.monotonic()
                        wait_for(lambda: s.step() >= args.warm_steps, 1800.0, period=1.0)
                        s.notes.append(f"The soak started at training step {s.step():,} after a warm-up of "
                                       f"{time.monotonic() - t0:.0f} s (`--warm-steps {args.warm_steps}`).")
                    results[ph] = phase_soak(s, args.soak_s, log=lambda m: print(m, flush=True))
                print(json.dumps({k: v for k, v in results[ph].items() if k != "samples"}, default=str), flush=True)
        finally:
            s.close()
    out = args.out
    text = report(results, args, s.notes)
    if out.exists() and args.phase:  # keep the other phases' sections of an earlier run
        old = out.read_text()
        kept = [sec for sec in old.split("\n## ")[1:] if not any(sec.startswith(t) for t in _titles(phases))]
        text = text.rstrip() + "\n" + "".join("\n## " + sec for sec in kept)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text.rstrip() + "\n")
    print(f"wrote {out}")
    return 0


def _titles(phases: list[str]) -> list[str]:
    names = {"tabs": "Several tabs", "cycles": "Connect / disconnect", "sliders": "Slider changes", "soak": "Soak"}
    return [names[p] for p in phases]


if __name__ == "__main__":
    sys.exit(main())
