"""Invalid configuration is refused by name, range and value; the CLI exits 2 without a traceback;
a running run does not change.

Every leaf key of ``RunConfig`` is driven with bad values through ``--set`` and through a config
file; the dashboard's controls are driven with bad values by a websocket client of viser's
protocol while real training runs.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from _support import free_port

from sacclf_core.cli import main as cli_main
from sacclf_core.config import RunConfig
from sacclf_core.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
CANDIDATES = ["nan", "inf", "-1e300", "1e300", "-1", "0", '"abc"', "[1, 2]", "{}", "true", "null"]
RANGE = re.compile(r"must (be|have|look)|unknown|allowed")


def _leaves(d: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out = []
    for k, v in d.items():
        out += _leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else [(prefix + k, v)]
    return out


LEAVES = _leaves(RunConfig.for_env("nct").to_dict())


def _refused(key: str, text: str) -> str | None:
    try:
        RunConfig.for_env("nct").with_overrides([f"{key}={text}"])
    except ConfigError as e:
        return str(e)
    return None


def _shown(text: str) -> list[str]:
    """Ways a value given as ``text`` may appear in a message."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = text  # how --set reads a word that is not JSON
    shown = [text, repr(value), str(value)]
    if isinstance(value, float):
        shown.append(f"{value:g}")
    if isinstance(value, list):
        shown.append(repr(tuple(value)))  # the config holds sequences as tuples
    return shown


@pytest.mark.parametrize(("key", "default"), LEAVES, ids=[k for k, _ in LEAVES])
def test_every_key_refuses_bad_values_naming_key_range_and_value(key: str, default: Any) -> None:
    refused = {text: msg for text in CANDIDATES if (msg := _refused(key, text)) is not None}
    assert refused, f"{key} accepted every one of {CANDIDATES}"
    if isinstance(default, (int, float)) and not isinstance(default, bool):
        assert {"nan", "inf", '"abc"'} <= set(refused), f"{key} (a number) accepted nan, inf or a string"
    if isinstance(default, str):
        assert '"abc"' in refused or key == "sac.ent_coef", f"{key} accepted an unknown name"
    for text, msg in refused.items():
        assert msg.startswith(f"{key}={text}: "), msg  # the override is named as given
        detail = msg[len(key) + len(text) + 3:]
        assert key.rsplit(".", 1)[-1] in detail, msg
        assert RANGE.search(detail), f"no allowed range in: {msg}"
        assert any(s in detail for s in _shown(text)), f"value {text} not shown in: {msg}"


def test_the_train_cli_exits_2_without_traceback_and_creates_nothing(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    checked = 0
    for key, _ in LEAVES:
        for text in CANDIDATES:
            if _refused(key, text) is None:
                continue
            code = cli_main(["train", "--env", "nct", "--steps", "10", "--out", str(out), "--set", f"{key}={text}"])
            err = capsys.readouterr().err
            assert code == 2 and err.startswith(f"sacclf train: error: {key}={text}: "), err
            assert "Traceback" not in err and err.count("\n") == 1
            checked += 1
    assert checked > 3 * len(LEAVES) and not out.exists()


@pytest.mark.parametrize(("content", "message"), [
    ('{"filter": {"eta0": -1}}', r"eta0 must be in \(0, 100\], got -1"),
    ('{"filter": {"eta0": "fast"}}', r"eta0 must be a real number in \(0, 100\], got 'fast'"),
    ('{"filter": {"backend": "osqp"}}', r"backend must be one of .*'exact'.*got 'osqp'"),
    ('{"env": {"name": "nct", "bias": "wind"}}', r"env.bias must be one of 'none', .* for nct, got 'wind'"),
    ('{"sac": {"device": "gpu0"}}', r"sac.device must be .*, got 'gpu0'"),
    ('{"sac": {"net_arch": [64, -3]}}', r"net_arch"),
    ('{"total_steps": 0}', r"total_steps must be an integer in \[1, .*\], got 0"),
    ('{"filtre": {}}', r"unknown key\(s\) filtre; allowed: .*filter"),
    ('{"filter": {"eta": 0.1}}', r"unknown key\(s\) filter.eta; allowed: filter.eta0"),
    ('{"filter": 3}', r"filter. must be a mapping, got int"),
    ('[1, 2]', r"RunConfig must be a mapping, got list"),
    ('{"filter": {"eta0": 0.1', r"is not valid JSON"),
])
def test_a_bad_config_file_is_refused_by_the_cli(content: str, message: str, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "config.json"
    path.write_text(content)
    assert cli_main(["train", "--config", str(path), "--steps", "10", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    assert "Traceback" not in err and not (tmp_path / "run").exists()


def test_the_real_processes_exit_2_with_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"filter": {"beta": -2}}')
    for cmd, text in [
        ([sys.executable, "-m", "sacclf_core.cli", "train", "--env", "nct", "--out", str(tmp_path / "r"), "--set",
          "filter.eta0=nan"], "filter.eta0=nan: eta0 must be a real number in (0, 100], got 'nan' of type str"),
        ([sys.executable, "-m", "app", "--config", str(bad), "--runs-dir", str(tmp_path / "runs")],
         "beta must be in [0, 1000], got -2"),
        ([sys.executable, "-m", "app", "--port", "70000", "--no-start"], "--port: must be an integer in [1, 65535]"),
        ([sys.executable, "-m", "app", "--host", "8.8.8.8", "--no-start", "--runs-dir", str(tmp_path / "runs")],
         "--host must be an address of this machine"),
        ([sys.executable, "-m", "app", "--steps", "0", "--no-start", "--runs-dir", str(tmp_path / "runs")],
         "total_steps must be an integer in [1, 1e+10], got 0"),
    ]:
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, (cmd, proc.stderr)
        assert text in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert not (tmp_path / "runs").exists() and not (tmp_path / "r").exists()


# --------------------------------------------------------------------------- the dashboard's controls
def test_bad_gui_values_are_refused_and_the_running_run_does_not_change(tmp_path: Path) -> None:
    from _wsclient import WsClient

    from app.access import AccessPolicy
    from app.gate import OperatorGate
    from app.server import Dashboard, make_server
    from app.worker import ThreadWorker, wait_for

    port = free_port()
    cfg = RunConfig.for_env("nct").with_overrides(
        ["total_steps=1000000", "final_eval=false", "checkpoint_interval=0", "save_replay_buffer=false",
         "sac.learning_starts=40", "sac.batch_size=32", "sac.net_arch=8,8"])
    server, worker = make_server("127.0.0.1", port), ThreadWorker()
    dash = Dashboard(server, worker, cfg, tmp_path / "runs", snap_back_s=0.1)
    OperatorGate(dash, AccessPolicy(host="127.0.0.1", passcode=None))
    dash.start()
    tab = WsClient(f"ws://127.0.0.1:{server.get_port()}").connect()
    try:
        assert wait_for(lambda: worker.status() is not None and worker.status().step >= 20, 60)
        assert tab.wait_for(lambda: tab.find("eta0") is not None and tab.find("environment") is not None, 30)
        run_dir = worker.status().out_dir
        eta0 = tab.find("eta0")
        for value, shown in [(math.nan, "got nan"), (-1.0, "got -1.0"), (1e9, "got 1000000000.0"),
                             (math.inf, "got inf"), (5.0, "on this slider, got 5")]:
            with tab._lock:
                tab.notifications.clear()
            tab.set_value(eta0, value)
            assert wait_for(lambda s=shown: s in dash.controls.param_message.content, 20), \
                (value, dash.controls.param_message.content)
            assert tab.wait_for(lambda s=shown: tab.notified(s), 20), (value, tab.notifications[-3:])
            message = dash.controls.param_message.content
            assert "eta0" in message and shown in message and ("(0, 100]" in message or "[0, 2]" in message)
            assert tab.wait_for(lambda: tab.value(eta0) == 0.1, 5), "the slider did not snap back"
            assert worker.filter_params().eta0 == 0.1
        env = tab.find("environment")
        tab.set_value(env, "mars")  # not an option of the dropdown: only a hand-made client sends it
        assert tab.wait_for(lambda: tab.value(env) == "nct", 10)
        assert "env must be one of 'satellite', 'nct', got 'mars'" in dash.controls.param_message.content
        step = worker.status().step
        assert wait_for(lambda: worker.status().step > step + 10, 60), "training stopped"
        assert worker.status().out_dir == run_dir and worker.status().state == "running"
        assert dash.settings == {"env": "nct", "clf": "lqr", "bias": False} and dash.changes == []
    finally:
        tab.close()
        dash.shutdown()
        server.stop()
        worker.close()
