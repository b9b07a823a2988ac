"""Time to quality: wall-clock seconds from a training process's start until it holds a good policy.

For each system (NCT, the satellite) and seed, three variants train one after another, each in a
fresh process: SAC-CLF with the CLI's defaults (``RunConfig.for_env``, read when the benchmark
runs), SAC-CLF with SB3's own update (``sac.fast_update=false``), and stock stable-baselines3
``SAC("MlpPolicy", gymnasium.make(id))`` with the defaults' SAC hyper-parameters (the ``sac``
section: networks, batch, warm-up, learning rate, gamma, tau, entropy target, train frequency) and
no filter. Every ``--every`` steps, and at the end, the process snapshots the policy it holds: the
one the run would return if it stopped then (SAC-CLF: the policy selection's choice so far, else
the current actor, with the filter's learned model; stock SAC: its current actor), with the time
since the process started (the kernel's start time of the process, so interpreter start-up and
imports count; the snapshots' own time is left out). After training, outside the clock, each
snapshot is evaluated on ``--episodes`` shared start states (SAC-CLF through the filter, as the run
evaluates, stock SAC without it) beside saturated LQR on the same starts; the time to quality is
that of the first snapshot with J <= 1.2 J_LQR (and J <= J_LQR). J is the state cost ``cost_J``.

A last table times the dashboard's default demo (``sacclf-dashboard``: the satellite, its
defaults, evaluations every 2,000 steps): from the Start command to the first point of the
learning curve below the LQR line, in a fresh process per seed, the dashboard served without a
browser. Results are kept per run in ``--out`` (a rerun skips those done); ``--render-only``
writes the page from them.

Usage::

    python benchmarks/time_to_quality.py                 # 5 seeds; ~1.5-2 h on 2 idle cores
    python benchmarks/time_to_quality.py --quick         # smoke run, ~2 min (results in the temp directory)
    python benchmarks/time_to_quality.py --render-only   # the page from the stored results
    sacclf bench time_to_quality
"""

from __future__ import annotations

import argparse
import copy
import datetime
import hashlib
import json
import math
import os
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _report import publish  # noqa: E402

DEFAULT_OUT = HERE / "results" / "time_to_quality"
DEFAULT_PAGE = HERE / "results" / "time_to_quality.md"
ENVS = ("nct", "satellite")
STEPS = {"nct": 6000, "satellite": 6000}
#: the quality levels, as multiples of J_LQR
LEVELS = (1.2, 1.0)
#: variant -> (label, overrides on ``RunConfig.for_env``; None: stock stable-baselines3 SAC)
VARIANTS: dict[str, tuple[str, tuple[str, ...] | None]] = {
    "sacclf": ("SAC-CLF, defaults", ()),
    "sacclf-sb3": ("SAC-CLF, SB3's update", ("sac.fast_update=false",)),
    "sb3": ("stock SB3 SAC", None),
}
#: where ``--quick`` keeps its results and page unless told
QUICK_DIR = Path(tempfile.gettempdir()) / "sacclf-time-to-quality-quick"
#: what ``--quick`` runs with: a few hundred steps, updates and a selection within them
QUICK_SET = ("sac.learning_starts=100", "learn.select_every=200", "learn.select_episodes=2")


# ------------------------------------------------------------------------------ the clock
def _process_start() -> float:
    """This process's start on the boot-time clock: the kernel's start time (``/proc/self/stat``,
    field 22, in clock ticks), else the time this module was imported."""
    try:
        fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        return int(fields[19]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return time.clock_gettime(time.CLOCK_BOOTTIME)


PROCESS_START = _process_start()


def since_start() -> float:
    """Seconds since this process started (to the kernel's 10 ms ticks)."""
    return time.clock_gettime(time.CLOCK_BOOTTIME) - PROCESS_START


class Snapshots:
    """The policy a run holds, every ``every`` steps, with its time since the process started.

    ``held()`` returns what to keep (copies). The time the snapshots take is measured and left
    out of every later time, so the clock is training's.
    """

    def __init__(self, every: int, held: Callable[[], Any]) -> None:
        self.every, self.held = int(every), held
        self.rows: list[tuple[int, float, Any]] = []
        self.excluded = 0.0

    def take(self, step: int) -> None:
        t = since_start() - self.excluded
        c0 = time.perf_counter()
        self.rows.append((int(step), t, self.held()))
        self.excluded += time.perf_counter() - c0

    def callback(self) -> Any:
        """An SB3 callback that takes a snapshot after every ``every``-th environment step."""
        from stable_baselines3.common.callbacks import BaseCallback

        snaps = self

        class TakeSnapshots(BaseCallback):
            def _on_step(self) -> bool:
                if self.num_timesteps % snaps.every == 0:
                    snaps.take(self.num_timesteps)
                return True

        return TakeSnapshots()


# ------------------------------------------------------------------------------ one training process
def run_config(spec: dict[str, Any]) -> Any:
    """The SAC-CLF run of a task: the defaults with the base ``--set`` and the variant's overrides."""
    from sacclf_core.config import RunConfig

    extra = VARIANTS[spec["variant"]][1] or ()
    return RunConfig.for_env(spec["system"]).with_overrides([
        *spec["base"], *extra, f"total_steps={spec['steps']}", f"seed={spec['seed']}", "final_eval=false"])


def lqr_J(system: Any, clf: Any, cfg: Any, episodes: int) -> float:
    """Saturated LQR's mean J on the shared start states (no filter)."""
    from sacclf_core.baselines import LQRController
    from sacclf_core.evaluation import state_feedback_controller, summarize
    from sacclf_core.training.evaluate import SHARED_EVAL_SEED, evaluate_controller

    recs = evaluate_controller(state_feedback_controller(LQRController(system, clf)), system, clf, cfg.env,
                               cfg.filter, use_filter=False, episodes=episodes, seed=SHARED_EVAL_SEED)
    return float(summarize(recs)["cost_J"])


def train_sacclf(spec: dict[str, Any], root: Path) -> dict[str, Any]:
    """Train a SAC-CLF variant through the Runner (what ``sacclf train`` runs), snapshots on; then
    evaluate every snapshot through the filter, as the run's evaluations do."""
    from sacclf_core.evaluation import summarize
    from sacclf_core.training import Runner
    from sacclf_core.training.evaluate import evaluate_policy

    cfg = run_config(spec)
    runner = Runner(cfg, root / "run")
    snaps = Snapshots(spec["every"], lambda: (runner.selection.held(runner.model.actor),
                                              runner.filter.mismatch.M.copy()))
    runner.extra_callbacks.append(snaps.callback())
    t_train = since_start()
    runner.run()
    snaps.take(cfg.total_steps)  # the run's result: finish_run gave the actor the selected weights
    t_end = since_start() - snaps.excluded

    def J(held: Any) -> float:
        weights, M = held
        runner.model.actor.load_state_dict(weights)
        runner.filter.mismatch.M[:] = M
        return float(summarize(evaluate_policy(runner.model, runner.system, runner.clf, cfg,
                                               episodes=spec["episodes"], use_filter=True, params=cfg.filter,
                                               mismatch=runner.filter.mismatch))["cost_J"])

    return {"t_train_start": t_train, "t_end": t_end, "J_LQR": lqr_J(runner.system, runner.clf, cfg, spec["episodes"]),
            "snapshots": [{"step": s, "t": t, "J": J(h)} for s, t, h in snaps.rows],
            "fast_update": cfg.sac.fast_update, "config": cfg.to_dict()}


def stock_model(cfg: Any, env: Any, seed: int) -> Any:
    """Stock stable-baselines3 SAC with the lab's SAC hyper-parameters (``cfg.sac``)."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.utils import LinearSchedule

    s, decay = cfg.sac, cfg.learn.lr_decay
    rate = LinearSchedule(s.learning_rate, s.learning_rate * (1.0 - decay), 1.0) if decay else s.learning_rate
    return SAC("MlpPolicy", env, learning_rate=rate, buffer_size=s.buffer_size, learning_starts=s.learning_starts,
               batch_size=s.batch_size, tau=s.tau, gamma=s.gamma, train_freq=s.train_freq,
               gradient_steps=s.gradient_steps, ent_coef=s.ent_coef, target_entropy=s.target_entropy,
               policy_kwargs={"net_arch": list(s.net_arch)}, device=s.device, seed=seed, verbose=0)


def train_stock(spec: dict[str, Any], root: Path) -> dict[str, Any]:
    """Train stock SB3 SAC on ``gymnasium.make(id)``; evaluate its snapshots without a filter on
    the same plant and start states."""
    import gymnasium
    import torch

    from sacclf_core.evaluation import policy_controller, summarize
    from sacclf_core.systems.user import ENV_IDS
    from sacclf_core.training.build import build_clf, build_system
    from sacclf_core.training.evaluate import SHARED_EVAL_SEED, evaluate_controller

    cfg = run_config(spec)
    torch.set_num_threads(cfg.sac.torch_threads)
    model = stock_model(cfg, gymnasium.make(ENV_IDS[spec["system"]]), spec["seed"])
    snaps = Snapshots(spec["every"], lambda: copy.deepcopy(model.actor.state_dict()))
    t_train = since_start()
    model.learn(total_timesteps=spec["steps"], callback=snaps.callback())
    snaps.take(spec["steps"])
    t_end = since_start() - snaps.excluded
    system = build_system(cfg.env)
    clf = build_clf(system, cfg.clf)
    env_cfg = cfg.env.replace(canonical_obs=False)  # what gymnasium.make's environment observes

    def J(weights: Any) -> float:
        model.actor.load_state_dict(weights)
        return float(summarize(evaluate_controller(policy_controller(model), system, clf, env_cfg, cfg.filter,
                                                   use_filter=False, episodes=spec["episodes"],
                                                   seed=SHARED_EVAL_SEED))["cost_J"])

    return {"t_train_start": t_train, "t_end": t_end, "J_LQR": lqr_J(system, clf, cfg, spec["episodes"]),
            "snapshots": [{"step": s, "t": t, "J": J(h)} for s, t, h in snaps.rows],
            "config": {"sac": cfg.to_dict()["sac"], "env_id": ENV_IDS[spec["system"]]}}


# ------------------------------------------------------------------------------ the dashboard's demo
def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def dashboard_config(spec: dict[str, Any]) -> Any:
    """The default demo's first run (``sacclf-dashboard`` with no options), with the task's seed."""
    from app.__main__ import load_config

    return load_config(None, None, None).with_overrides([*spec["base"], f"seed={spec['seed']}"])


def _below_lqr(dash: Any) -> tuple[int, float] | None:
    """The first learning-curve point the dashboard shows below its LQR line: (step, value)."""
    with dash._data_lock:
        lv = dash.learning
        refs, steps, values = lv.refs, list(lv.eval_steps), list(lv.eval_values)
    if not refs or refs.get("lqr") is None:
        return None
    return next(((int(s), float(v)) for s, v in zip(steps, values, strict=True) if v < refs["lqr"]), None)


def _watch(dash: Any, worker: Any, steps: int, grace: float = 60.0) -> tuple[tuple[int, float] | None, Any]:
    """Poll every 50 ms until the curve has a point below the LQR line, or the run has trained
    ``steps`` and its evaluation there is drawn (at most ``grace`` s later), or it has ended."""
    budget_at = None
    while True:
        time.sleep(0.05)
        below, status = _below_lqr(dash), worker.status()
        if below is not None or status is None:
            return below, status
        if status.state in ("finished", "failed"):
            return _below_lqr(dash), status
        if status.step >= steps:
            budget_at = budget_at or time.monotonic()
            with dash._data_lock:
                last = max(dash.learning.eval_steps, default=0)
            every = dash.with_evaluations(dash.config).eval_interval or steps
            if last >= steps - steps % every or time.monotonic() - budget_at > grace:
                return _below_lqr(dash), status


def dashboard_run(spec: dict[str, Any], root: Path) -> dict[str, Any]:
    """Serve the dashboard (no browser), press Start, and watch the learning curve and its LQR line
    until a point is below it or ``steps`` are trained."""
    from app.server import Dashboard, make_server
    from app.worker import DEFAULT_WORKER, make_worker

    server = make_server("127.0.0.1", _free_port())
    worker = make_worker(DEFAULT_WORKER)
    dash = Dashboard(server, worker, dashboard_config(spec), root / "runs", eval_every=spec["eval_every"])
    dash.start(start_training=False)
    t0 = time.monotonic()
    dash.on_command("start", None)  # what the Start button does
    try:
        below, status = _watch(dash, worker, spec["steps"])
        seconds = time.monotonic() - t0
        with dash._data_lock:
            refs, alone = dict(dash.learning.refs or {}), dash.below_filter_alone
    finally:
        dash.shutdown()
        server.stop()
    return {"below_lqr": None if below is None else {"step": below[0], "value": below[1], "t": seconds},
            "lqr_line": refs.get("lqr"), "filter_alone_line": refs.get("filter_alone"),
            "ref_episodes": refs.get("episodes"),
            "below_filter_alone": None if alone is None else {"step": alone[0], "t_after_run_seen": alone[1]},
            "steps_trained": None if status is None else int(status.step), "t_watched": time.monotonic() - t0,
            "config": dashboard_config(spec).to_dict()}


def child(spec: dict[str, Any]) -> None:
    """One task in this (fresh) process; its result goes to ``spec["result"]``."""
    import logging

    logging.basicConfig(level=logging.WARNING)
    t_entry, load0 = since_start(), os.getloadavg()
    started = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S")
    with tempfile.TemporaryDirectory(prefix="sacclf-ttq-") as tmp:
        if spec["kind"] == "dashboard":
            out = dashboard_run(spec, Path(tmp))
        elif VARIANTS[spec["variant"]][1] is None:
            out = train_stock(spec, Path(tmp))
        else:
            out = train_sacclf(spec, Path(tmp))
    import torch

    out.update(spec=spec, key=spec["key"], t_entry=t_entry, load_start=list(load0), load_end=list(os.getloadavg()),
               started_utc=started, torch=torch.__version__, python=platform.python_version())
    from sacclf_core.training.record import write_json_atomic

    write_json_atomic(Path(spec["result"]), out)


# ------------------------------------------------------------------------------ the plan
def task_key(spec: dict[str, Any], config: dict[str, Any]) -> str:
    """A task's key: what it runs (the resolved configuration included), so a changed default is a new task."""
    what = {k: spec.get(k) for k in ("kind", "system", "variant", "seed", "steps", "every", "episodes", "eval_every")}
    blob = json.dumps({"task": what, "config": config}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def plan(a: argparse.Namespace) -> list[dict[str, Any]]:
    """Every task, in the order they run: per seed, per system, the variants in an order rotated
    by the seed (each variant runs early and late in a round); then the dashboard's seeds."""
    tasks = []
    names = list(VARIANTS)
    for seed in range(a.seeds):
        for system in a.envs:
            for variant in names[seed % len(names):] + names[:seed % len(names)]:
                spec = {"kind": "train", "system": system, "variant": variant, "seed": seed,
                        "steps": a.steps[system], "every": a.every, "episodes": a.episodes, "base": list(a.base)}
                spec["key"] = task_key(spec, run_config(spec).to_dict())
                spec["name"] = f"{system}-{variant}-s{seed}-{spec['key']}"
                tasks.append(spec)
    for seed in range(a.dashboard_seeds):
        spec = {"kind": "dashboard", "system": "satellite", "variant": "dashboard", "seed": seed,
                "steps": a.dashboard_steps, "eval_every": a.dashboard_eval_every, "base": list(a.base)}
        spec["key"] = task_key(spec, dashboard_config(spec).to_dict())
        spec["name"] = f"dashboard-s{seed}-{spec['key']}"
        tasks.append(spec)
    return tasks


def result_path(out: Path, spec: dict[str, Any]) -> Path:
    return out / "runs" / f"{spec['name']}.json"


def load_result(out: Path, spec: dict[str, Any]) -> dict[str, Any] | None:
    try:
        data = json.loads(result_path(out, spec).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if data.get("key") == spec["key"] else None


def execute(tasks: list[dict[str, Any]], out: Path) -> tuple[int, int, int]:
    """Run the tasks without a result yet, one at a time, each in a fresh process; (ran, skipped, failed)."""
    ran = skipped = failed = 0
    for i, spec in enumerate(tasks, 1):
        if load_result(out, spec) is not None:
            skipped += 1
            continue
        path = result_path(out, spec)
        path.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child",
                               json.dumps({**spec, "result": str(path)})], capture_output=True, text=True)
        ok = proc.returncode == 0 and load_result(out, spec) is not None
        ran, failed = ran + ok, failed + (not ok)
        print(f"[{i}/{len(tasks)}] {spec['name']}: {'done' if ok else 'FAILED'} ({time.perf_counter() - t0:.0f} s)",
              flush=True)
        if not ok:
            print(proc.stderr[-3000:], file=sys.stderr, flush=True)
    return ran, skipped, failed


# ------------------------------------------------------------------------------ the page
def first_reaching(res: dict[str, Any], level: float) -> dict[str, Any] | None:
    """The first snapshot with J <= level J_LQR, or None."""
    return next((s for s in res["snapshots"] if s["J"] <= level * res["J_LQR"]), None)


def med_range(values: list[float], fmt: str) -> str:
    """'median (low-high)' with math.inf as 'never'."""
    if not values:
        return "-"

    def f(v: float) -> str:
        return "never" if math.isinf(v) else format(v, fmt)
    lo, hi, mid = min(values), max(values), statistics.median(values)
    return f(mid) if len(values) == 1 else f"{f(mid)} ({f(lo)}-{f(hi)})"


def variant_row(label: str, results: list[dict[str, Any]]) -> str:
    cells = [label, str(len(results))]
    for level in LEVELS:
        hits = [first_reaching(r, level) for r in results]
        cells += [med_range([h["t"] if h else math.inf for h in hits], ".1f"),
                  f"{sum(h is not None for h in hits)}/{len(results)}",
                  med_range([h["step"] if h else math.inf for h in hits], ",.0f")]
    cells += [med_range([r["snapshots"][-1]["J"] / r["J_LQR"] for r in results], ".3f"),
              med_range([r["t_end"] for r in results], ".0f"), med_range([r["t_train_start"] for r in results], ".1f")]
    return "| " + " | ".join(cells) + " |"


def label_of(variant: str, results: list[dict[str, Any]]) -> str:
    """The variant's name; the defaults' row says which update they ran."""
    label = VARIANTS[variant][0]
    fused = {r.get("fast_update") for r in results}
    if variant == "sacclf" and len(fused) == 1 and None not in fused:
        label += f" (`sac.fast_update={str(fused.pop()).lower()}`)"
    return label


def system_section(system: str, by_variant: dict[str, list[dict[str, Any]]]) -> list[str]:
    any_res = next(r for rs in by_variant.values() for r in rs)
    steps, episodes = any_res["spec"]["steps"], any_res["spec"]["episodes"]
    head = ["variant", "seeds"]
    for level in LEVELS:
        name = f"{level:.1f} J_LQR"
        head += [f"s to {name}, median (range)", "reached", f"steps to {name}"]
    head += ["final J / J_LQR", "s to the end of training", "s before training"]
    lines = [f"## {system}", "",
             f"J_LQR = {any_res['J_LQR']:.4g} (saturated LQR, {episodes} shared starts); budget {steps:,} steps, "
             f"a snapshot every {any_res['spec']['every']:,} steps and at the end.", "",
             "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    lines += [variant_row(label_of(v, rs), rs) for v, rs in by_variant.items() if rs]
    return [*lines, ""]


def dashboard_section(results: list[dict[str, Any]]) -> list[str]:
    spec = results[0]["spec"]
    every = spec["eval_every"] or 2000
    lines = ["## The dashboard's default demo: Start to a learning-curve point below the LQR line", "",
             f"`sacclf-dashboard` with its defaults (the satellite, the seed as given, evaluations every {every:,} "
             "steps of 5 episodes through the filter on the shared starts, the LQR line on the same 5 starts), "
             "served without a browser in a fresh process per seed. Seconds from the Start command to the moment the "
             "dashboard holds an evaluation below its LQR line (polled every 50 ms); 'below filter alone' is what the "
             f"status panel reports. Watched up to {spec['steps']:,} training steps.", "",
             "| seed | below LQR: step | s after Start | J there / LQR line | below filter alone: step "
             "| load (1 min) |",
             "| ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in results:
        b, alone = r["below_lqr"], r["below_filter_alone"]
        cells = [str(r["spec"]["seed"]), f"{b['step']:,}" if b else f"not by {r['steps_trained']:,}",
                 f"{b['t']:.1f}" if b else "-", f"{b['value']:.4g} / {r['lqr_line']:.4g}" if b else "-",
                 f"{alone['step']:,}" if alone else "-", f"{r['load_start'][0]:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    times = [r["below_lqr"]["t"] if r["below_lqr"] else math.inf for r in results]
    lines += ["", f"Start to below LQR, s, median (range) over {len(results)} seed(s): {med_range(times, '.1f')}.", ""]
    return lines


def headline(rows: dict[str, dict[str, list[dict[str, Any]]]]) -> list[str]:
    """One sentence per system: the median time to 1.2 J_LQR of each variant."""
    out = []
    for system, by_variant in rows.items():
        parts = []
        for v, rs in by_variant.items():
            if rs:
                hits = [first_reaching(r, LEVELS[0]) for r in rs]
                t = statistics.median([h["t"] if h else math.inf for h in hits])
                parts.append(f"{VARIANTS[v][0]} {'never' if math.isinf(t) else f'{t:.0f} s'}")
        if parts:
            out.append(f"- {system}: to 1.2 J_LQR from the process's start, median of the seeds: {'; '.join(parts)}.")
    return out


def per_run_table(rows: dict[str, dict[str, list[dict[str, Any]]]]) -> list[str]:
    lines = ["## Every run", "",
             "| system | variant | seed | s to 1.2 J_LQR (step) | s to 1.0 J_LQR (step) | final J / J_LQR "
             "| s to the end | load at its start (1 min) |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for system, by_variant in rows.items():
        for v, rs in by_variant.items():
            for r in rs:
                hits = [first_reaching(r, level) for level in LEVELS]
                cells = [system, VARIANTS[v][0], str(r["spec"]["seed"]),
                         *[f"{h['t']:.1f} ({h['step']:,})" if h else "never" for h in hits],
                         f"{r['snapshots'][-1]['J'] / r['J_LQR']:.3f}", f"{r['t_end']:.0f}",
                         f"{r['load_start'][0]:.1f}"]
                lines.append("| " + " | ".join(cells) + " |")
    return [*lines, ""]


def invocation_line(e: dict[str, Any]) -> str:
    def load(i: int) -> str:
        return ", ".join(f"{x:.1f}" for x in e["load"][i])
    return (f"- {e['start']} to {e['end']} UTC: {e['ran']} run{'s' * (e['ran'] != 1)} ({e['skipped']} already done, "
            f"{e['failed']} failed) "
            f"in {e['wall_s'] / 60:.0f} min; load average (1, 5, 15 min) {load(0)} at the start and {load(1)} at the "
            f"end; {e['machine']}")


def render(tasks: list[dict[str, Any]], out: Path, page: Path, argv: list[str]) -> None:
    rows: dict[str, dict[str, list[dict[str, Any]]]] = {}
    dash = []
    for spec in tasks:
        res = load_result(out, spec)
        if res is None:
            continue
        if spec["kind"] == "dashboard":
            dash.append(res)
        else:
            rows.setdefault(spec["system"], {v: [] for v in VARIANTS})[spec["variant"]].append(res)
    log_path = out / "invocations.jsonl"
    log = [json.loads(line) for line in log_path.read_text().splitlines()] if log_path.exists() else []
    cmd = shlex.join(a for a in argv if a != "--render-only")
    where = out.relative_to(HERE.parent) if out.is_relative_to(HERE.parent) else out
    lines = ["# Time to quality: SAC-CLF against stock stable-baselines3 SAC", "",
             f"`python benchmarks/time_to_quality.py{' ' + cmd if cmd else ''}` (`sacclf bench time_to_quality` runs "
             f"the same script). Results per run: `{where}/runs/`; redraw with `--render-only`.", "",
             __doc__.split("\n\n")[1].replace("\n", " ").replace("``", "`"), ""]
    if log:
        lines += ["Invocations that trained:", "", *map(invocation_line, log), ""]
    if not rows and not dash:
        lines += ["No run has been stored yet: the command above writes this page.", ""]
    if rows:
        lines += ["Headline:", "", *headline(rows), ""]
        fused = {s: next(r for rs in bv.values() for r in rs if r["spec"]["variant"] == "sacclf").get("fast_update")
                 for s, bv in rows.items() if bv["sacclf"]}
        if any(f is False for f in fused.values()):
            lines += ["The defaults train with SB3's update (`sac.fast_update=false`) here, so the two SAC-CLF rows "
                      "are the same configuration run twice: their difference is the measurement's own spread.", ""]
        for system, by_variant in rows.items():
            lines += system_section(system, by_variant)
    if dash:
        lines += dashboard_section(dash)
    if rows:
        lines += per_run_table(rows)
    publish(page, lines)


# ------------------------------------------------------------------------------ command line
def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--envs", default=",".join(ENVS), help="comma list of the systems")
    p.add_argument("--steps", action="append", default=[], metavar="ENV=N", help="step budget of a system (6,000)")
    p.add_argument("--every", type=int, default=250, help="steps between two snapshots of the policy held")
    p.add_argument("--episodes", type=int, default=20, help="shared start states each snapshot is evaluated on")
    p.add_argument("--set", action="append", default=[], dest="base", metavar="KEY=V",
                   help="an assignment on the defaults of every run (SAC-CLF, the dashboard; stock SAC takes its "
                        "sac section)")
    p.add_argument("--dashboard-seeds", type=int, default=3, help="seeds of the dashboard's demo (0: leave it out)")
    p.add_argument("--dashboard-steps", type=int, default=10_000, help="training steps the demo is watched for at most")
    p.add_argument("--dashboard-eval-every", type=int, default=None,
                   help="the dashboard's --eval-every (default: its own, 2,000)")
    p.add_argument("--out", type=Path, default=None,
                   help=f"where each run's result is kept (default {DEFAULT_OUT.relative_to(HERE.parent)}; "
                        f"with --quick {QUICK_DIR})")
    p.add_argument("--results", type=Path, default=None,
                   help=f"the page to write (default {DEFAULT_PAGE.relative_to(HERE.parent)}; with --quick in --out)")
    p.add_argument("--quick", action="store_true", help="a smoke run: 1 seed, 400 steps, tiny evaluations")
    p.add_argument("--render-only", action="store_true")
    p.add_argument("--child", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    steps = dict(STEPS)
    if a.quick:
        a.seeds, a.every, a.episodes, a.dashboard_seeds = 1, 100, 2, min(a.dashboard_seeds, 1)
        a.dashboard_steps, a.dashboard_eval_every = 400, 100
        a.base = [*QUICK_SET, *a.base]
        steps = dict.fromkeys(ENVS, 400)
        a.out = a.out or QUICK_DIR  # a smoke run leaves the committed results alone
        a.results = a.results or a.out / "time_to_quality.md"
    a.out, a.results = a.out or DEFAULT_OUT, a.results or DEFAULT_PAGE
    for item in a.steps:
        env, _, n = item.partition("=")
        steps[env] = int(n)
    a.steps, a.envs = steps, tuple(e for e in a.envs.split(",") if e)
    if unknown := [e for e in a.envs if e not in ENVS]:
        p.error(f"unknown system(s) {unknown}; known: {list(ENVS)}")
    return a


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    a = parse(argv)
    if a.child:
        child(json.loads(a.child))
        return 0
    tasks = plan(a)
    failed = 0
    if not a.render_only:
        if not a.quick:  # the numba kernels into their cache first, so that no timed process compiles them
            subprocess.run([sys.executable, "-m", "sacclf_core.precompile"], check=True, capture_output=True)
        t0, load0 = time.perf_counter(), os.getloadavg()
        start = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M")
        ran, skipped, failed = execute(tasks, a.out)
        if ran or failed:
            import torch

            entry = {"start": start, "end": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M"),
                     "wall_s": time.perf_counter() - t0, "ran": ran, "skipped": skipped, "failed": failed,
                     "load": [list(load0), list(os.getloadavg())],
                     "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
                                f"torch {torch.__version__}"}
            a.out.mkdir(parents=True, exist_ok=True)
            with (a.out / "invocations.jsonl").open("a") as f:
                f.write(json.dumps(entry) + "\n")
    render(tasks, a.out, a.results, argv)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
