"""``sacclf-dashboard --host 0.0.0.0`` without a passcode: a one-time operator passcode, Jupyter-style.

The real command runs in a subprocess (real training, NCT, tiny networks); two websocket clients
(what a browser tab does on the wire, ``tests/_wsclient.py``) connect. The passcode printed at
start-up unlocks the first; the second, which never entered it, stays read-only: its slider
move is undone and its Kick is refused. ``--read-only`` still gives today's public screen.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from _support import TINY, free_port, read_dashboard_url, wait_until
from _wsclient import WsClient

from sacclf_core.config import RunConfig

EXE = Path(sys.executable).parent / "sacclf-dashboard"
if not EXE.exists():
    pytest.fail(f"{EXE}: the sacclf-dashboard console script is not installed (pip install -e .)", pytrace=False)


def _start(tmp_path: Path, *extra: str) -> tuple[subprocess.Popen[str], list[str], str]:
    config = RunConfig.for_env("nct").with_overrides(
        ["total_steps=1000000", "final_eval=false", "checkpoint_interval=0", "save_replay_buffer=false", *TINY])
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(config.to_dict()))
    proc = subprocess.Popen([str(EXE), "--host", "0.0.0.0", "--port", str(free_port()), "--config", str(path),
                             "--runs-dir", str(tmp_path / "runs"), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={k: v for k, v in os.environ.items() if k != "SACCLF_PASSCODE"}
                            | {"PYTHONUNBUFFERED": "1"})
    lines: list[str] = []
    url = read_dashboard_url(proc, lines, 120)
    return proc, lines, url.replace("http://", "ws://")


def _stop(proc: subprocess.Popen[str]) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out


def _tab(url: str) -> WsClient:
    """A connected client once the shared controls and its own panel (Load a run) have arrived."""
    c = WsClient(url).connect()
    assert c.wait_for(lambda: all(c.find(x) is not None for x in ("eta0", "Kick", "Resume this run")), 60)
    return c


def test_beyond_loopback_the_printed_passcode_unlocks_one_tab_and_others_stay_read_only(tmp_path: Path) -> None:
    proc, lines, url = _start(tmp_path)
    try:
        text = "".join(lines)
        found = re.search(r"operator passcode \(generated for this start only\): (\S+)", text)
        assert found, text
        code = found.group(1)
        assert len(code) >= 12 and "controls passcode" in text
        assert wait_until(lambda: any((tmp_path / "runs").glob("dashboard-nct-*/events.jsonl")), 120)
        operator, viewer = _tab(url), _tab(url)
        try:
            assert viewer.markdown_containing("Viewing only until unlocked")
            eta0 = operator.find("eta0")
            # the operator unlocks with the printed passcode and changes eta0: every tab sees it
            assert operator.wait_for(lambda: operator.find("Unlock") is not None, 20)
            operator.set_value(operator.find("passcode"), code)
            operator.click(operator.find("Unlock"))
            assert operator.wait_for(lambda: operator.markdown_containing("unlocked: this tab may change"), 20)
            operator.set_value(eta0, 0.33)
            assert viewer.wait_for(lambda: viewer.value(eta0) == 0.33, 20)
            assert operator.wait_for(lambda: operator.markdown_containing("eta0 = 0.33 sent to the running filter"), 20)
            # the viewer never entered it: its move is undone and its Kick refused
            viewer.set_value(eta0, 0.9)
            assert viewer.wait_for(lambda: viewer.notified("Controls locked"), 20)
            assert viewer.wait_for(lambda: viewer.value(eta0) == 0.33, 20)
            viewer.notifications.clear()
            viewer.click(viewer.find("Kick"))
            assert viewer.wait_for(lambda: viewer.notified("Controls locked"), 20)
            operator.click(operator.find("Kick"))
            assert operator.wait_for(lambda: operator.markdown_containing("kick of 1.5 state units sent"), 20)
        finally:
            operator.close()
            viewer.close()
        run = next((tmp_path / "runs").glob("dashboard-nct-*"))

        def events(kind: str) -> list[dict]:
            """The run's events of ``kind`` so far (the training thread records a change when it applies it)."""
            return [e for x in (run / "events.jsonl").read_text().splitlines() if (e := json.loads(x))["event"] == kind]
        assert wait_until(lambda: len(events("kick")) == 1 and len(events("set_filter_params")) >= 1, 20), \
            "the operator's kick and eta0 change reach the run"
        assert len(events("kick")) == 1, "exactly the operator's kick reaches the run"
        assert [e["changed"] for e in events("set_filter_params")] == [{"eta0": [0.1, 0.33]}]
    finally:
        out = _stop(proc)
    assert proc.returncode == 0, "".join(lines) + out
    assert ("".join(lines) + out).count(code) == 1, "the passcode is printed once, and nowhere else"


def test_read_only_flag_keeps_the_public_screen(tmp_path: Path) -> None:
    proc, lines, url = _start(tmp_path, "--read-only", "--no-start")
    try:
        tab = _tab(url)
        try:
            assert tab.markdown_containing("Read-only dashboard")
            assert tab.find("passcode") is None
            assert tab.prop(tab.find("Kick"), "disabled") is True
        finally:
            tab.close()
    finally:
        out = _stop(proc)
    text = "".join(lines) + out
    assert "controls read-only (--read-only)" in text and "operator passcode" not in text
