"""Run directories the dashboard names carry no colon (a user's system by import path
``pkg.mod:Class``), stay readable and unique, and a run directory named before, with a colon,
still resumes and is still found as the previous run of its system."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from _support import TINY, free_port

from app.server import Dashboard, make_server
from app.worker import make_worker
from sacclf_core.config import RunConfig
from sacclf_core.training import Runner
from sacclf_core.training.record import run_name

PLANT = "_support:Pendulum"  # tests/_support.py's Pendulum by import path


@pytest.mark.parametrize(("env", "name"), [("nct", "nct"), ("satellite", "satellite"),
                                           ("examples.pvtol:PVTOL", "examples.pvtol.PVTOL"),
                                           ("pkg.mod:Outer.Inner", "pkg.mod.Outer.Inner"),
                                           ("my plant:X*", "my-plant.X"), (":::", "system")])
def test_run_names_are_readable_and_safe(env: str, name: str) -> None:
    assert run_name(env) == name
    assert not set(run_name(env)) & set(':*?"<>|\\/ ')


def test_the_dashboard_names_user_runs_without_a_colon_and_finds_old_ones(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    config = RunConfig.for_env(PLANT).with_overrides(
        [*TINY, "total_steps=60", "env.horizon=30", "final_eval=false", "checkpoint_interval=0",
         "save_replay_buffer=false", "eval_interval=30", "eval_episodes=1"])
    server = make_server("127.0.0.1", free_port())
    dash = Dashboard(server, make_worker("thread"), config, runs)
    try:
        first, second = dash._new_run_dir(), dash._new_run_dir()
        assert first != second
        for path in (first, second):
            assert ":" not in path.name and path.name.startswith("dashboard-_support.Pendulum-")

        # a run directory of the old naming, with the import path's colon: it resumes ...
        old = runs / f"dashboard-{PLANT}-20260101-120000-1"
        Runner(config.with_overrides(["total_steps=40"]), old).run()
        resumed = Runner.from_checkpoint(old, config=config).run()
        assert resumed.state == "finished" and resumed.steps == 60
        assert json.loads((old / "checkpoints" / "latest.json").read_text())["step"] == 60
        # ... and the dashboard takes it as the previous run of the same system
        dash._choose_overlay()
        assert dash._overlay is not None and dash._overlay.run_dir == old
        assert dash.learning.overlay_label == old.name and dash.learning.overlay_steps
    finally:
        dash.shutdown()
        server.stop()
        dash.worker.close()
