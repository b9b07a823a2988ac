"""The PVTOL example (examples/pvtol.py): hover as its trim input, its linearisation at hover equal to
python-control's of the same model, its thrust limits kept by every controller, and a short training
run from the command line in physical units with no failure."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from _support import TINY, free_port, read_dashboard_url, wait_until

from examples.pvtol import ARM, CONE, DAMPING, F2_MAX, GRAVITY, INERTIA, MASS, PVTOL
from sacclf_core import design_clf
from sacclf_core.cli import main
from sacclf_core.systems import check_system

HOVER = np.array([0.0, MASS * GRAVITY])
ROOT = Path(__file__).resolve().parent.parent


def _update(t: float, x: np.ndarray, u: np.ndarray, params: dict) -> np.ndarray:
    """The PVTOL's vector field as python-control's example writes it (without its input clipping,
    which is inactive at hover), for python-control's own linearisation."""
    theta = x[2]
    F1, F2 = u
    return np.array([x[3], x[4], x[5],
                     (F1 * math.cos(theta) - F2 * math.sin(theta) - DAMPING * x[3]) / MASS,
                     (F1 * math.sin(theta) + F2 * math.cos(theta) - MASS * GRAVITY - DAMPING * x[4]) / MASS,
                     ARM * F1 / INERTIA])


def test_the_clf_is_designed_at_hover_and_its_linearisation_is_python_controls() -> None:
    """check_system accepts the trim and the cone and says so; design_clf's (A, B) at (x_d, u_eq)
    equal python-control's ``linearize`` of a NonlinearIOSystem of the same model at the hover point,
    and the hand-derived Jacobian (the gravity coupling -g in A[3, 2] is there only about hover)."""
    import control

    plant = PVTOL()
    assert plant.equilibrium_input().tolist() == HOVER.tolist()
    assert plant.action_low.tolist() == [-CONE * F2_MAX, 0.0] and plant.action_high.tolist() == [CONE * F2_MAX, F2_MAX]
    report = check_system(plant)
    assert report.u_eq == (0.0, MASS * GRAVITY) and report.rows == 2
    assert any("polytope solver" in n for n in report.notes)
    clf = design_clf(plant)
    io = control.NonlinearIOSystem(_update, None, inputs=2, states=6, outputs=6, name="pvtol")
    lin = control.linearize(io, np.zeros(6), HOVER)
    assert np.allclose(clf.A, lin.A, atol=1e-5) and np.allclose(clf.B, lin.B, atol=1e-8)
    A = np.zeros((6, 6))
    A[0, 3] = A[1, 4] = A[2, 5] = 1.0
    A[3, 2], A[3, 3], A[4, 4] = -GRAVITY, -DAMPING / MASS, -DAMPING / MASS
    B = np.zeros((6, 2))
    B[3, 0], B[4, 1], B[5, 0] = 1.0 / MASS, 1.0 / MASS, ARM / INERTIA
    assert np.allclose(clf.A, A, atol=1e-7) and np.allclose(clf.B, B, atol=1e-12)
    assert clf.riccati_residual() < 1e-6
    # the deviation from hover is what LQR feeds back: at hover it commands hover
    from sacclf_core.baselines import LQRController

    assert np.array_equal(LQRController(plant, clf)(np.zeros(6)), HOVER)


def test_a_short_training_run_from_the_command_line_keeps_the_thrust_limits(tmp_path: Path,
                                                                             capsys: pytest.CaptureFixture) -> None:
    """``sacclf train --env examples.pvtol:PVTOL``: the run finishes with no fallback and no CLF
    violation, every applied command is a physical thrust inside the box and the cone, and the
    final evaluation has the baselines on the same starts."""
    out = tmp_path / "pvtol"
    sets = [a for s in [*TINY, "env.horizon=100", "eval_episodes=2", "learn.select_every=0", "trace_decimate=1",
                        "checkpoint_interval=0"] for a in ("--set", s)]
    assert main(["train", "--env", "examples.pvtol:PVTOL", "--steps", "300", "--out", str(out), "--quiet",
                 *sets]) == 0
    capsys.readouterr()
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    end = [e for e in events if e["event"] == "end"]
    assert end and end[0]["state"] == "finished" and end[0]["fallbacks"] == {}
    assert not [e for e in events if e["event"] in ("filter_fallback", "error")]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["violation_rate"] == 0.0 and summary["steps"] == 300
    assert {"policy_filtered", "lqr", "clf_qp"} <= set(summary["evaluation"])
    plant = PVTOL()
    steps = [json.loads(line) for line in (out / "steps.jsonl").read_text().splitlines()]
    assert len(steps) >= 299
    U = np.array([s["u"] for s in steps])
    assert all(plant.input_limits(np.array(s["x"])).admits(np.array(s["u"])) for s in steps)
    # physical thrusts: F2 carries the weight near hover (no shifted units in the record)
    assert 0.5 * MASS * GRAVITY < float(np.median(U[:, 1])) < 1.5 * MASS * GRAVITY


def test_the_dashboard_serves_the_pvtol_and_trains_it(tmp_path: Path) -> None:
    """``python -m app --env examples.pvtol:PVTOL``: the page is served, the run trains through its
    first episode with no fallback, and Ctrl-C stops it with a checkpoint and status 0."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    runs = tmp_path / "runs"
    proc = subprocess.Popen([sys.executable, "-m", "app", "--env", "examples.pvtol:PVTOL", "--port", str(free_port()),
                             "--runs-dir", str(runs), "--steps", "2000"], cwd=tmp_path, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    lines: list[str] = []
    try:
        url = read_dashboard_url(proc, lines, timeout=240)
        with urllib.request.urlopen(url, timeout=30) as page:
            assert page.status == 200 and b"<html" in page.read(2000).lower()

        def episodes() -> int:
            csvs = list(runs.glob("*/episodes.csv"))
            return len(csvs[0].read_text().splitlines()) - 1 if csvs else 0

        assert wait_until(lambda: episodes() >= 1, timeout=300, period=1.0), "".join(lines)
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=180)
    assert proc.returncode == 0, "".join(lines) + out
    (run,) = runs.iterdir()
    assert json.loads((run / "config.json").read_text())["env"]["name"] == "examples.pvtol:PVTOL"
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    assert [e for e in events if e["event"] == "checkpoint"]
    assert not [e for e in events if e["event"] in ("filter_fallback", "error")]



def test_check_on_python_controls_weights_says_which_share_is_outside_and_what_to_change(
        capsys: pytest.CaptureFixture) -> None:
    """``sacclf check`` on the PVTOL with python-control's LQR weights (PVTOLControlWeights): most
    of its start states lie beyond a state where no admissible thrust meets the condition, against
    one in a hundred with the example's own weights; it says so, exits 1, and names what to change."""
    budget = ["--starts", "100", "--samples", "200", "--max-cells", "50"]
    found = {}
    for name in ("PVTOL", "PVTOLControlWeights"):
        status = main(["check", "--env", f"examples.pvtol:{name}", *budget, "--json"])
        out, err = capsys.readouterr()
        found[name] = (status, json.loads(out), err)
    status, bad, err = found["PVTOLControlWeights"]
    assert status == 1 and "of the start states lie outside the certified region" in err
    assert bad["share_inside"] < 1.0 and bad["share_beyond"] >= 0.5
    assert bad["c_infeasible"] < bad["worst_start"]["V"]
    assert bad["share_beyond"] > 10 * found["PVTOL"][1]["share_beyond"]
    advice = " ".join(bad["advice"])
    assert "lqr_Q, lqr_R" in advice and "widen the actuator box" in advice
    status = main(["check", "--env", "examples.pvtol:PVTOLControlWeights", *budget])  # the same, as text
    out, _ = capsys.readouterr()
    assert status == 1 and f"start states beyond   {bad['share_beyond']:.1%}" in out and "to change" in out
