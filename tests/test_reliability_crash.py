"""Crashes and stops: signals checkpoint and exit 0, resume loses at most one checkpoint interval,
a damaged checkpoint is refused whole, an existing run directory is never overwritten unasked.

All runs are real SAC-CLF training on NCT with tiny networks, through the real CLI
(``python -m sacclf_core.cli train``) where a signal or an exit status is what is checked.
(The dashboard's own crash report, restart and SIGINT/SIGTERM exit are in test_app_worker.py.)
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from _support import wait_until

from sacclf_core.cli import main as cli_main
from sacclf_core.config import RunConfig
from sacclf_core.training import Runner
from sacclf_core.training.checkpoint import CheckpointError, verify_checkpoint
from sacclf_core.training.record import latest_checkpoint

TINY = ["sac.learning_starts=40", "sac.batch_size=32", "sac.net_arch=8,8", "sac.buffer_size=5000",
        "final_eval=false", "trace_decimate=1"]


def _train_cmd(out: Path, *sets: str, steps: int = 1_000_000) -> list[str]:
    return [sys.executable, "-m", "sacclf_core.cli", "train", "--env", "nct", "--steps", str(steps), "--out", str(out),
            "--quiet", *[a for s in (*TINY, *sets) for a in ("--set", s)]]


def _trace_steps(run: Path) -> list[int]:
    out = []
    for line in (run / "steps.jsonl").read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError, KeyError):  # a line cut short by SIGKILL
            out.append(json.loads(line)["step"])
    return out


def _start(cmd: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"})


def _wait_for_steps(proc: subprocess.Popen[str], run: Path, n: int) -> None:
    ok = wait_until(
        lambda: proc.poll() is not None or ((run / "steps.jsonl").is_file() and len(_trace_steps(run)) >= n), 180)
    assert ok and proc.poll() is None, proc.communicate()[1] if proc.poll() is not None else "too slow"


@pytest.mark.parametrize("sig", [signal.SIGTERM, pytest.param(signal.SIGINT, marks=pytest.mark.slow)])
def test_sacclf_train_stops_on_a_signal_with_a_checkpoint_and_exit_0(sig: int, tmp_path: Path) -> None:
    run = tmp_path / "run"
    proc = _start(_train_cmd(run, "checkpoint_interval=0", "save_replay_buffer=true"))
    try:
        _wait_for_steps(proc, run, 60)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and f"{signal.Signals(sig).name}: stopping" in err
    ckpt = latest_checkpoint(run)
    state = verify_checkpoint(ckpt)
    assert f"stopped at step {state['step']}; checkpoint {ckpt}" in out
    assert _trace_steps(run)[-1] == state["step"]  # nothing was lost: the checkpoint is the last step
    assert (ckpt / "replay_buffer.pkl").is_file()
    events = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]
    assert [e["event"] for e in events][-3:] == ["checkpoint", "stop", "end"]
    if sig == signal.SIGTERM:  # resume continues right after the checkpoint
        assert cli_main(["train", "--resume", str(run), "--steps", str(state["step"] + 30), "--quiet"]) == 0
        steps = _trace_steps(run)
        assert steps == sorted(set(steps)) and steps[-1] == state["step"] + 30


@pytest.mark.slow
def test_resume_after_sigkill_loses_at_most_one_checkpoint_interval(tmp_path: Path) -> None:
    run, interval = tmp_path / "run", 50
    proc = _start(_train_cmd(run, f"checkpoint_interval={interval}", "save_replay_buffer=false"))
    try:
        _wait_for_steps(proc, run, 3 * interval + 7)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    seen = _trace_steps(run)[-1]
    ckpt_step = verify_checkpoint(latest_checkpoint(run))["step"]
    assert seen - interval < ckpt_step <= seen
    runner = Runner.from_checkpoint(run)
    assert runner.status().step == ckpt_step
    assert runner.record is None  # building the runner wrote nothing


# --------------------------------------------------------------------------- damaged checkpoints
@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real run stopped at step ~60 with a checkpoint (model, replay buffer, runner and filter state)."""
    run = tmp_path_factory.mktemp("ckpt") / "run"
    cfg = RunConfig.for_env("nct").with_overrides([*TINY, "total_steps=1000000", "checkpoint_interval=30",
                                                   "save_replay_buffer=true"])
    runner = Runner(cfg, run)
    runner.start()
    assert wait_until(lambda: runner.status().step >= 65, 120)
    runner.stop()
    assert runner.join(60)
    return run


def _digest(run: Path) -> dict[str, str]:
    return {str(p.relative_to(run)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(run.rglob("*")) if p.is_file()}


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _flip_in_member(path: Path) -> None:
    """Change bytes inside the compressed data of model.zip's policy.pth (its CRC no longer matches)."""
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("policy.pth")
    data = bytearray(path.read_bytes())
    local = info.header_offset  # the local header's own name and extra lengths give the data offset
    start = local + 30 + int.from_bytes(data[local + 26:local + 28], "little") \
        + int.from_bytes(data[local + 28:local + 30], "little")
    middle = start + info.compress_size // 2
    for i in range(middle, middle + 8):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


DAMAGE = {
    "model.zip truncated": ("model.zip", _truncate, r"model.zip (not a readable zip archive|lacks .*truncated)"),
    "model.zip corrupted": ("model.zip", _flip_in_member, r"model.zip member 'policy.pth' fails its CRC check"),
    "model.zip missing": ("model.zip", Path.unlink, "no complete checkpoint"),
    "runner.json truncated": ("runner.json", _truncate, "runner.json not valid JSON"),
    "filter.json wrong": ("filter.json", lambda p: p.write_text('{"k_eta": "high", "u_prev": [0.0]}'),
                          "filter.json k_eta must be a number, got 'high'"),
    "replay buffer truncated": ("replay_buffer.pkl", _truncate, "replay_buffer.pkl not a complete pickle"),
    "resume state truncated": ("resume_state.pkl", _truncate, "resume_state.pkl not a complete pickle"),
}


@pytest.mark.parametrize("case", list(DAMAGE))
def test_a_damaged_checkpoint_is_refused_with_a_clear_error_and_the_run_dir_untouched(
        case: str, finished_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    name, damage, message = DAMAGE[case]
    damage(latest_checkpoint(run) / name)
    before = _digest(run)
    with pytest.raises(CheckpointError if "missing" not in case else Exception, match=message) as e:
        Runner(None, run, resume=True)
    if "missing" not in case:
        assert "the run also has step_" in str(e.value)  # the older checkpoints it could use instead
    assert _digest(run) == before, "a refused resume changed the run directory"
    assert cli_main(["train", "--resume", str(run), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "sacclf train: error:" in err and "Traceback" not in err
    assert _digest(run) == before


def test_an_intact_checkpoint_passes_the_check(finished_run: Path) -> None:
    state = verify_checkpoint(latest_checkpoint(finished_run))
    assert state["step"] >= 65


def test_an_existing_run_directory_is_never_overwritten_without_the_flag(
        finished_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    before = _digest(run)
    assert cli_main(["train", "--env", "nct", "--steps", "50", "--out", str(run), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "already exists; pass overwrite (--overwrite)" in err and "Traceback" not in err
    assert _digest(run) == before
