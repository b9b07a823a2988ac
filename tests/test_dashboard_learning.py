"""The dashboard's learning-curve pieces without a browser: ticks, run-file tails, markers, kicks, the ghost."""

from __future__ import annotations

import itertools
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from _support import TINY

from app.learning import Ghost, RunFiles, curve_metric, marker_of_event, nice_axis, reference_costs
from sacclf_core.config import RunConfig
from sacclf_core.errors import ConfigError


@pytest.mark.parametrize("values", [[1e-4, 3e-4], [0.0, 0.29], [0.1, 0.12], [1.2, 7.0], [-0.4, 0.5], [5e-6], [0.0],
                                    [12_000.0, 250_000.0]])
def test_y_ticks_cover_the_data_with_at_least_three_distinct_labels(values: list[float]) -> None:
    (lo, hi), pos, labels = nice_axis(values, ticks=4)
    assert lo <= min(values) and hi >= max(values) and lo <= 0.0
    assert len(pos) >= 3 and len(set(labels)) == len(labels) == len(pos)
    assert pos[0] == lo and pos[-1] == hi and all(b > a for a, b in itertools.pairwise(pos))
    assert nice_axis(values, unit="1/s")[2][-1].endswith(" 1/s")


def test_run_files_read_only_complete_appended_lines(tmp_path: Path) -> None:
    (tmp_path / "evaluations.jsonl").write_text('{"step": 100, "cost_J": 2.0, "return_": -3.0}\n{"step": 2')
    (tmp_path / "events.jsonl").write_text(
        json.dumps({"event": "set_filter_params", "step": 50, "changed": {"eta0": [0.1, 0.42]}}) + "\n"
        + json.dumps({"event": "pause", "step": 60}) + "\n")
    files = RunFiles(tmp_path, "satellite")
    assert files.poll()
    assert files.eval_steps == [100.0] and files.eval_values == [2.0]
    assert [(m.step, m.kind, m.label) for m in files.markers] == [(50, "param", "eta0 0.42")]
    assert not files.poll()
    with open(tmp_path / "evaluations.jsonl", "a") as f:  # the rest of the half-written line
        f.write('00, "cost_J": 1.5, "return_": -2.5}\n')
    with open(tmp_path / "events.jsonl", "a") as f:
        f.write(json.dumps({"event": "kick", "step": 70, "size": 0.5, "episode": 0, "t": 3.5, "delta": [0.5, 0, 0]})
                + "\n")
    assert files.poll()
    assert files.eval_steps == [100.0, 200.0] and files.markers[-1].label == "kick 0.5" and len(files.kicks) == 1
    nct = RunFiles(tmp_path, "nct")  # NCT draws the total cost -return_
    nct.poll()
    assert nct.eval_values == [3.0, 2.5]
    assert marker_of_event({"event": "set_filter_params", "step": 1, "changed": {}}) is None
    assert math.isnan(curve_metric("satellite", {"cost_J": None}))


def test_kick_is_validated_queued_and_logged_between_two_steps(tmp_path: Path) -> None:
    from sacclf_core.training import Runner

    cfg = RunConfig.for_env("satellite").with_overrides(
        [*TINY, "total_steps=100000", "final_eval=false", "checkpoint_interval=0", "save_replay_buffer=false",
         "env.horizon=200"])
    runner = Runner(cfg, tmp_path / "run")
    with pytest.raises(ConfigError, match="running or paused"):
        runner.kick(0.5)  # not started: nothing queued
    runner.start()
    try:
        deadline = time.monotonic() + 60
        while runner.status().step < 30 and time.monotonic() < deadline:
            time.sleep(0.02)
        for bad in (0.0, -1.0, 2.5, math.nan):
            with pytest.raises(ConfigError, match=r"kick size \[rad/s\] must be in \(0, 2\]"):
                runner.kick(bad)
        request = runner.kick(1.0, seed=3)
        assert np.linalg.norm(request["delta"]) == pytest.approx(1.0)
        events = tmp_path / "run" / "events.jsonl"
        deadline = time.monotonic() + 30
        while '"kick"' not in events.read_text() and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        runner.stop()
        assert runner.join(60)
    kicks = [json.loads(x) for x in events.read_text().splitlines() if '"kick"' in x]
    assert len(kicks) == 1
    k = kicks[0]
    assert np.allclose(np.subtract(k["x_after"][4:], k["x_before"][4:]), request["delta"])
    assert k["x_after"][:4] == k["x_before"][:4]  # an angular-velocity impulse: the attitude is unchanged
    assert k["V_after"] > k["V_before"]


def test_references_and_ghost_on_nct() -> None:
    cfg = RunConfig.for_env("nct", eval_episodes=3)
    refs = reference_costs(cfg)
    assert refs["J_star"] > 0 and refs["lqr"] >= 0.95 * refs["J_star"]  # J* is the optimum of that cost
    assert refs["filter_alone"] > 0
    ghost = Ghost(cfg)
    ghost.fly(0, 0.05, np.array([1.5, -1.0]))
    assert len(ghost.t) == cfg.env.horizon  # from t = dt to the end of the episode
    assert np.linalg.norm(ghost.at(9.0)) < 0.1 * np.linalg.norm(ghost.at(0.05))  # LQR brings it home
    before = ghost.at(5.0).copy()
    ghost.kick(5.0, np.array([1.0, 0.0]))
    assert ghost.at(5.0)[0] == pytest.approx(before[0] + 1.0)
