"""The dashboard's training worker and controller without a browser: commands, live parameters,
crash reporting and restart, clean shutdown on SIGINT/SIGTERM with a checkpoint.

All runs are real SAC-CLF training on NCT with tiny networks (gradient updates start after 40
steps); a crash is a real exception raised inside the real training loop.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from _support import TINY, free_port, read_dashboard_url

from app.server import Dashboard, make_server
from app.worker import ProcessWorker, ThreadWorker, Worker, WorkerError, default_runner_factory, wait_for
from sacclf_core.config import RunConfig
from sacclf_core.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
CRASH_AT = 120


def tiny_config(env: str = "nct", steps: int = 1_000_000) -> RunConfig:
    return RunConfig.for_env(env).with_overrides(
        [f"total_steps={steps}", "final_eval=false", "checkpoint_interval=0", "save_replay_buffer=false", *TINY])


def crashing_runner_factory(config: Any, out_dir: Path, *, resume: bool = False, overwrite: bool = False) -> Any:
    """The real runner whose filter raises inside training after ``CRASH_AT`` steps (fault injection)."""
    runner = default_runner_factory(config, out_dir, resume=resume, overwrite=overwrite)
    real = runner.filter.filter
    calls = {"n": 0}

    def filter_then_fail(x: Any, u_rl: Any) -> Any:
        calls["n"] += 1
        if calls["n"] > CRASH_AT:
            raise RuntimeError(f"injected fault in the filter at call {calls['n']}")
        return real(x, u_rl)

    runner.filter.filter = filter_then_fail
    return runner


def _step(worker: Worker) -> int:
    status = worker.status()
    return -1 if status is None else int(status.step)


def _make(kind: str, factory: Any = default_runner_factory) -> Worker:
    return ThreadWorker(factory) if kind == "thread" else ProcessWorker(factory)


@pytest.mark.parametrize("kind", ["thread", "process"])
def test_worker_commands_pause_resume_params_checkpoint_stop(kind: str, tmp_path: Path) -> None:
    worker = _make(kind)
    try:
        worker.start_run(tiny_config(), tmp_path / "run")
        assert wait_for(lambda: _step(worker) >= 80, 90), "training did not reach step 80"
        with pytest.raises(WorkerError, match="still going"):
            worker.start_run(tiny_config(), tmp_path / "other")

        worker.pause()
        assert wait_for(lambda: worker.status().state == "paused", 10)
        time.sleep(0.3)
        held = _step(worker)
        time.sleep(0.7)
        assert _step(worker) == held, "steps went on while paused"

        # a change made while paused reaches the filter before the next step
        new = worker.set_filter_params(eta0=0.37, beta=0.5)
        assert (new.eta0, new.beta) == (0.37, 0.5)
        with pytest.raises(ConfigError, match=r"eta0 must be in \(0, 100\], got -1"):
            worker.set_filter_params(eta0=-1.0)
        assert worker.status().params.eta0 == 0.37  # the refused value changed nothing
        worker.resume()
        assert wait_for(lambda: _step(worker) > held + 20, 60), "no steps after resume"
        assert worker.filter_params().eta0 == 0.37

        # the telemetry carries what the filter used: eta = eta0 (1 + k_eta) with the new eta0
        recs = worker.read().steps
        later = [r for r in recs if r.step > held + 1]
        assert later and all(abs(r.eta / (1 + r.k_eta) - 0.37) < 1e-9 for r in later)

        ckpt = worker.save_checkpoint()
        assert (ckpt / "model.zip").is_file() and (ckpt / "filter.json").is_file()
        final = worker.stop()
        assert final is not None and (final / "runner.json").is_file()
        saved = json.loads((final / "runner.json").read_text())["step"]
        assert saved == worker.status().step > held
        assert worker.status().state == "finished"
        events = [json.loads(x)["event"] for x in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
        assert {"pause", "resume", "set_filter_params", "checkpoint", "stop"} <= set(events)
    finally:
        worker.close()


@pytest.mark.parametrize("kind", ["thread", pytest.param("process", marks=pytest.mark.slow)])
def test_training_exception_is_reported_and_a_new_run_starts(kind: str, tmp_path: Path) -> None:
    worker = _make(kind, crashing_runner_factory)
    try:
        worker.start_run(tiny_config(), tmp_path / "crash")
        assert wait_for(lambda: worker.status() is not None and worker.status().state == "failed", 90)
        status = worker.status()
        assert "RuntimeError: injected fault in the filter" in status.error
        assert status.step == CRASH_AT
        # the same worker (and for "process", the same child process) takes a new run
        worker.start_run(tiny_config(), tmp_path / "again")
        assert wait_for(lambda: worker.status().state == "running" and _step(worker) >= 10, 60)
        assert "again" in str(worker.status().out_dir)
    finally:
        worker.close()


def test_dashboard_shows_a_crash_and_restarts_from_the_start_button(tmp_path: Path) -> None:
    server = make_server("127.0.0.1", free_port())
    worker = ThreadWorker(crashing_runner_factory)
    dash = Dashboard(server, worker, tiny_config(), tmp_path / "runs", update_hz=25.0)
    try:
        dash.start()
        assert wait_for(lambda: dash.controls.error_banner.visible, 90), "the error never reached the GUI"
        assert "injected fault in the filter" in dash.controls.error_banner.content
        assert not dash.controls.buttons["start"].disabled
        first = worker.status().out_dir
        dash.on_command("start", None)
        assert wait_for(lambda: worker.status().state == "running" and worker.status().out_dir != first, 30)
        assert wait_for(lambda: not dash.controls.error_banner.visible, 10)
    finally:
        dash.shutdown()
        server.stop()
        worker.close()


def test_dashboard_validates_sliders_on_the_server_and_every_tab_shares_them(tmp_path: Path) -> None:
    server = make_server("127.0.0.1", free_port())
    worker = ThreadWorker()
    dash = Dashboard(server, worker, tiny_config(), tmp_path / "runs", snap_back_s=0.2)
    try:
        dash.start()
        assert wait_for(lambda: _step(worker) >= 50, 60)
        slider = dash.controls.sliders["eta0"]
        slider.value = 0.0  # what a browser sends when the slider is dragged to its left end
        assert "eta0 = 0 refused: eta0 must be in (0, 100], got 0" in dash.controls.param_message.content
        assert wait_for(lambda: slider.value == 0.1, 5), "the refused value did not snap back"
        assert worker.filter_params().eta0 == 0.1

        slider.value = 0.55
        assert wait_for(lambda: worker.filter_params().eta0 == 0.55, 2.0)
        assert dash.params.eta0 == 0.55 and dash.changes[-1][1:4] == ("eta0", 0.1, 0.55)
        # the slider is one server-side widget: a second tab gets the same handle and value
        assert server.gui._gui_input_handle_from_uuid[slider._impl.uuid].value == 0.55
        dash.controls.sliders["beta"].value = 50.0  # valid for the filter, outside the slider
        assert "beta must be in [0, 10] on this slider, got 50" in dash.controls.param_message.content
        assert worker.filter_params().beta == 0.0
    finally:
        dash.shutdown()
        server.stop()
        worker.close()


@pytest.mark.slow
def test_process_worker_reports_a_dead_training_process_and_starts_a_new_one(tmp_path: Path) -> None:
    worker = ProcessWorker()
    try:
        worker.start_run(tiny_config(), tmp_path / "a")
        assert wait_for(lambda: _step(worker) >= 20, 90)
        os.kill(worker.pid, signal.SIGKILL)
        assert wait_for(lambda: worker.status().state == "failed", 30)
        assert "exited with code -9" in worker.status().error
        worker.start_run(tiny_config(), tmp_path / "b")
        assert wait_for(lambda: _step(worker) >= 10 and worker.status().state == "running", 90)
    finally:
        worker.close()


def _start_dashboard(args: list[str], cwd: Path) -> tuple[subprocess.Popen[str], str, list[str]]:
    """Start ``python -m app`` and return it with the URL it printed."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "app", *args], cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    try:
        return proc, read_dashboard_url(proc, lines, 90), lines
    except AssertionError:
        proc.kill()
        raise


# SIGTERM with the default (thread) worker is tested on the Dockerfile's command in test_dockerfile.py.
# SIGINT goes to the whole process group, as Ctrl-C in a terminal does: the training process must
# leave the stop to the server.
@pytest.mark.parametrize(("sig", "kind"), [(signal.SIGINT, "process"), pytest.param(signal.SIGTERM, "process",
                                                                                   marks=pytest.mark.slow)])
def test_signal_checkpoints_the_run_and_exits_zero(sig: int, kind: str, tmp_path: Path) -> None:
    config = tmp_path / "config.json"
    config.write_text(json.dumps(tiny_config().to_dict()))
    proc, url, lines = _start_dashboard(
        ["--port", str(free_port()), "--config", str(config), "--runs-dir", str(tmp_path / "runs"), "--worker", kind],
        tmp_path)
    try:
        assert url.startswith("http://127.0.0.1:")
        assert wait_for(lambda: any((tmp_path / "runs").glob("*/steps.jsonl")), 90)
        run = next((tmp_path / "runs").iterdir())
        assert wait_for(lambda: len((run / "steps.jsonl").read_text().splitlines()) >= 5, 90)
        if sig == signal.SIGINT:
            os.killpg(proc.pid, sig)  # the process group, like Ctrl-C
        else:
            proc.send_signal(sig)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = "".join(lines) + out
    assert proc.returncode == 0, text
    assert "checkpoint written to" in text
    latest = json.loads((run / "checkpoints" / "latest.json").read_text())
    assert latest["step"] > 0 and (run / "checkpoints" / latest["dir"] / "model.zip").is_file()
    assert "Traceback" not in text
