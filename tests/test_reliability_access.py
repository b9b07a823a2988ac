"""Who may change a run: the operator lock and the runs-directory check, on a real server.

The dashboard runs in this process (viser server on a free loopback port, the thread worker,
real SAC-CLF training on NCT with tiny networks). Browser tabs are websocket clients speaking
viser's protocol (``tests/_wsclient.py``), so each is a separate viser client with its own id, as a
browser tab is. A policy built for ``host="0.0.0.0"`` makes the server behave as it does beyond
loopback while it listens on 127.0.0.1 only.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
from _support import TINY, free_port
from _wsclient import WsClient

from app.access import AccessDeniedError, AccessPolicy, check_passcode, is_loopback
from app.checks import PathRefusedError, resolve_run_path
from app.gate import OperatorGate
from app.server import Dashboard, make_server
from app.worker import ThreadWorker, wait_for
from sacclf_core.config import RunConfig
from sacclf_core.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
CODE = "operator-Passcode-42"


def tiny_config(steps: int = 1_000_000) -> RunConfig:
    return RunConfig.for_env("nct").with_overrides(
        [f"total_steps={steps}", "final_eval=false", "checkpoint_interval=0", "save_replay_buffer=false", *TINY])


def _step(worker: ThreadWorker) -> int:
    st = worker.status()
    return -1 if st is None else int(st.step)


# --------------------------------------------------------------------------- policy, no server
@pytest.mark.parametrize(("host", "loop"), [("127.0.0.1", True), ("localhost", True), ("::1", True),
                                             ("127.0.0.2", True), ("0.0.0.0", False), ("::", False),
                                             ("", False), ("192.168.1.10", False), ("example.org", False)])
def test_loopback_is_decided_from_the_listening_address(host: str, loop: bool) -> None:
    assert is_loopback(host) is loop
    assert AccessPolicy(host=host, passcode=None).mode == ("open" if loop else "read-only")


def test_passcode_rules_name_the_length_never_the_value() -> None:
    with pytest.raises(ConfigError, match=r"--passcode must be 4-256 characters long, got 3 characters") as e:
        check_passcode("abc")
    assert "abc" not in str(e.value)
    with pytest.raises(ConfigError, match="control characters") as e:
        check_passcode("abcd\nefg", "SACCLF_PASSCODE")
    assert "abcd" not in str(e.value)
    assert check_passcode(None) is None


def test_unlock_is_per_client_and_wrong_attempts_lock_out() -> None:
    now = [0.0]
    policy = AccessPolicy(host="0.0.0.0", passcode=CODE, max_failures=3, lockout_s=30.0, clock=lambda: now[0])
    assert policy.mode == "passcode" and policy.may_control(None)  # the server itself
    assert not policy.may_control(1) and not policy.may_control(2)
    for wrong in ("", CODE[:-1], CODE + "x"):
        assert not policy.unlock(1, wrong)
    with pytest.raises(AccessDeniedError, match="try again in 30 s"):
        policy.unlock(1, CODE)  # even the right code waits out the lockout
    assert policy.unlock(2, CODE) and policy.may_control(2) and not policy.may_control(1)
    now[0] = 31.0
    assert policy.unlock(1, CODE) and policy.may_control(1)
    policy.lock(1)
    assert not policy.may_control(1)
    policy.forget(2)
    assert not policy.may_control(2)
    with pytest.raises(AccessDeniedError, match="no operator passcode"):
        AccessPolicy(host="0.0.0.0", passcode=None).unlock(1, CODE)


def test_reconnecting_does_not_buy_more_attempts() -> None:
    from app.access import GLOBAL_FAILURES

    now = [0.0]
    policy = AccessPolicy(host="0.0.0.0", passcode=CODE, max_failures=5, lockout_s=60.0, clock=lambda: now[0])
    for client in range(GLOBAL_FAILURES):  # one wrong attempt from each of many fresh connections
        assert not policy.unlock(client, f"guess-{client}")
    with pytest.raises(AccessDeniedError, match="try again in 60 s"):
        policy.unlock(999, CODE)
    now[0] = 61.0
    assert policy.unlock(999, CODE)


def test_dashboard_cli_refuses_a_bad_passcode_with_status_2(tmp_path: Path) -> None:
    env = dict(os.environ, SACCLF_PASSCODE="xy")
    proc = subprocess.run([sys.executable, "-m", "app", "--no-start", "--runs-dir", str(tmp_path)], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "SACCLF_PASSCODE must be 4-256 characters long, got 2 characters" in proc.stderr
    assert "Traceback" not in proc.stderr and "xy" not in proc.stderr.replace("sacclf", "")


# --------------------------------------------------------------------------- runs-directory paths
def _fake_run(path: Path, step: int = 100) -> Path:
    ckpt = path / "checkpoints" / f"step_{step:010d}"
    ckpt.mkdir(parents=True)
    (path / "config.json").write_text("{}")
    (ckpt / "model.zip").write_bytes(b"")
    (path / "checkpoints" / "latest.json").write_text(json.dumps({"dir": ckpt.name, "step": step}))
    return path


def test_run_paths_must_resolve_inside_the_runs_directory(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    good = _fake_run(runs / "a")
    outside = _fake_run(tmp_path / "elsewhere")
    (runs / "link-out").symlink_to(outside)
    (runs / "link-in").symlink_to(good)
    (outside / "checkpoints" / "step_0000000050").mkdir()

    assert resolve_run_path(runs, "a") == good.resolve()
    assert resolve_run_path(runs, str(good)) == good.resolve()
    assert resolve_run_path(runs, "link-in") == good.resolve()
    assert resolve_run_path(runs, "a/checkpoints/step_0000000100") == good.resolve()
    for bad, why in [("../elsewhere", "resolves to"), (str(outside), "resolves to"), ("link-out", "resolves to"),
                     ("a/../../elsewhere", "resolves to"), ("", "got ''"), (".", "resolves to"),
                     ("missing", "does not exist"), ("a/checkpoints", "holds no config.json"),
                     ("/etc", "resolves to"), ("a\x00b", "inside the runs directory")]:
        with pytest.raises(PathRefusedError, match=why) as e:
            resolve_run_path(runs, bad)
        assert "inside the runs directory" in str(e.value) or "does not exist" in str(e.value)
    (good / "checkpoints" / "step_0000000050").mkdir()
    with pytest.raises(PathRefusedError, match="not the run's latest"):
        resolve_run_path(runs, "a/checkpoints/step_0000000050")


# --------------------------------------------------------------------------- a real server
@pytest.fixture
def served(tmp_path: Path, request: pytest.FixtureRequest):
    """(dashboard, gate, url) with real training; the policy comes from the test's parameter."""
    policy: AccessPolicy = request.param
    server = make_server("127.0.0.1", free_port())
    worker = ThreadWorker()
    dash = Dashboard(server, worker, tiny_config(), tmp_path / "runs", update_hz=10.0)
    gate = OperatorGate(dash, policy)
    dash.start()
    try:
        assert wait_for(lambda: _step(worker) >= 20, 90), "training did not start"
        yield dash, gate, f"ws://127.0.0.1:{server.get_port()}"
    finally:
        dash.shutdown()
        server.stop()
        worker.close()


def _tab(url: str) -> WsClient:
    c = WsClient(url, keep_messages=True).connect()
    assert c.wait_for(lambda: c.find("eta0") is not None and c.find("Pause") is not None, 30)
    return c


def _client_id(dash: Dashboard, before: set[int]) -> int:
    assert wait_for(lambda: len(set(dash.server.get_clients()) - before) == 1, 10)
    return next(iter(set(dash.server.get_clients()) - before))


@pytest.mark.parametrize("served", [AccessPolicy(host="0.0.0.0", passcode=CODE)], indirect=True)
def test_viewers_watch_and_only_the_unlocked_tab_changes_the_run(served, caplog: pytest.LogCaptureFixture) -> None:
    dash, gate, url = served
    worker = dash.worker
    caplog.set_level(logging.INFO)
    before = set(dash.server.get_clients())
    viewer = _tab(url)
    viewer_id = _client_id(dash, before)
    before = set(dash.server.get_clients())
    operator = _tab(url)
    operator_id = _client_id(dash, before)
    try:
        assert viewer.wait_for(lambda: viewer.markdown_containing("Viewing only until unlocked"), 10)
        eta0 = viewer.find("eta0")
        # a viewer's slider move is undone on every tab and changes nothing in the run
        viewer.set_value(eta0, 0.7)
        assert viewer.wait_for(lambda: viewer.notified("Controls locked"), 10)
        assert operator.wait_for(lambda: operator.value(eta0) == 0.1, 5)
        assert viewer.wait_for(lambda: viewer.value(eta0) == 0.1, 5)
        assert worker.filter_params().eta0 == 0.1 and dash.params.eta0 == 0.1 and dash.changes == []
        # nor do its buttons or dropdowns
        viewer.click(viewer.find("Pause"))
        env = viewer.find("environment")
        viewer.set_value(env, "satellite")
        assert viewer.wait_for(lambda: viewer.value(env) == "nct", 5)
        assert wait_for(lambda: gate.refused >= 3, 5)
        assert worker.status().state == "running" and dash.settings["env"] == "nct"

        # the operator unlocks its own tab: a wrong code first, then the right one
        code_box, unlock = operator.find("passcode"), operator.find("Unlock")
        assert code_box is not None and viewer.find("passcode") is not None  # each tab has its own box
        operator.set_value(code_box, "not-the-code")
        operator.click(unlock)
        assert operator.wait_for(lambda: operator.markdown_containing("wrong passcode"), 10)
        operator.set_value(code_box, CODE)
        operator.click(unlock)
        assert operator.wait_for(lambda: operator.markdown_containing("unlocked: this tab may change"), 10)
        assert operator.wait_for(lambda: operator.value(code_box) == "", 5), "the passcode box was not cleared"
        assert gate.policy.may_control(operator_id) and not gate.policy.may_control(viewer_id)

        operator.set_value(eta0, 0.37)
        assert wait_for(lambda: worker.filter_params().eta0 == 0.37, 10)
        assert viewer.wait_for(lambda: viewer.value(eta0) == 0.37, 5)  # viewers see the change
        assert dash.changes[-1][1:5] == ("eta0", 0.1, 0.37, f"tab {operator_id}")
        viewer.set_value(eta0, 1.5)  # still locked after another tab unlocked
        assert viewer.wait_for(lambda: viewer.value(eta0) == 0.37, 5)
        assert worker.filter_params().eta0 == 0.37
        operator.click(operator.find("Pause"))
        assert wait_for(lambda: worker.status().state == "paused", 10)
    finally:
        viewer.close()
        operator.close()
    # the passcode went to no tab and into no log record
    other = [str(m) for m in viewer.messages]
    mine = [str(m) for m in operator.messages]
    assert not any(CODE in m for m in other + mine), "the passcode was sent to a client"
    assert CODE not in caplog.text


@pytest.mark.parametrize("served", [AccessPolicy(host="0.0.0.0", passcode=None)], indirect=True)
def test_without_a_passcode_beyond_loopback_the_dashboard_is_read_only(served) -> None:
    dash, gate, url = served
    tab = _tab(url)
    try:
        assert tab.wait_for(lambda: tab.markdown_containing("Read-only dashboard"), 10)
        eta0 = tab.find("eta0")
        assert tab.prop(eta0, "disabled") is True
        assert tab.wait_for(lambda: tab.prop(tab.find("Pause"), "disabled") is True, 5)
        assert tab.find("passcode") is None  # nothing to unlock with
        tab.set_value(eta0, 0.9)  # a client that ignores "disabled"
        assert tab.wait_for(lambda: tab.value(eta0) == 0.1, 5)
        tab.click(tab.find("Pause"))
        assert wait_for(lambda: gate.refused >= 2, 5)
        assert dash.worker.filter_params().eta0 == 0.1 and dash.worker.status().state == "running"
    finally:
        tab.close()


@pytest.mark.parametrize("served", [AccessPolicy(host="127.0.0.1", passcode=None)], indirect=True)
def test_loading_a_run_from_the_gui_accepts_only_runs_inside_the_runs_directory(served, tmp_path: Path) -> None:
    from sacclf_core.training import Runner

    dash, gate, url = served
    outside = tmp_path / "outside"
    Runner(tiny_config(steps=60), outside).run()  # a real run with a checkpoint, outside runs/
    inside = dash.runs_dir / "kept"
    stopped = Runner(tiny_config().with_overrides(["filter.eta0=0.25"]), inside)
    stopped.start()
    assert wait_for(lambda: stopped.status().step >= 50, 60)
    stopped.stop()
    assert stopped.join(60)
    saved = stopped.summary.steps
    (dash.runs_dir / "sneaky").symlink_to(outside)
    tab = _tab(url)
    try:
        assert tab.wait_for(lambda: tab.find("Resume this run") is not None, 10)  # each tab has its own box
        box, button = tab.find("run directory"), tab.find("Resume this run")
        first = dash.worker.status().out_dir
        for bad in ("../outside", str(outside), "sneaky"):
            tab.set_value(box, bad)
            tab.click(button)
            assert tab.wait_for(lambda: tab.notified("Run not loaded"), 10)
            tab.notifications.clear()
            assert dash.worker.status().out_dir == first and dash.worker.status().state == "running"
        assert "inside the runs directory" in gate.load_message.content
        tab.set_value(box, "kept")
        tab.click(button)
        assert wait_for(lambda: dash.worker.status().out_dir == inside.resolve(), 60)
        assert wait_for(lambda: _step(dash.worker) > saved + 10, 60), "the resumed run did not continue"
        assert dash.params.eta0 == 0.25 and dash.worker.filter_params().eta0 == 0.25
        assert tab.wait_for(lambda: tab.value(tab.find("eta0")) == 0.25, 5)
        events = [json.loads(x)["event"] for x in (inside / "events.jsonl").read_text().splitlines()]
        assert "resume_run" in events
    finally:
        tab.close()
