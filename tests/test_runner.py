"""The runner: run directories, live filter parameters, pause/resume/stop, checkpoint-kill-resume, CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from _support import TINY

from sacclf_core.cli import main as cli_main
from sacclf_core.config import RunConfig
from sacclf_core.errors import ConfigError
from sacclf_core.training import Runner
from sacclf_core.training.record import latest_checkpoint
from sacclf_core.training.sacclf import SACCLF


def tiny_config(steps: int, *extra: str) -> RunConfig:
    return RunConfig.for_env("nct").with_overrides(
        [f"total_steps={steps}", "final_eval=false", "checkpoint_interval=0", "trace_decimate=1", *TINY, *extra])


def _events(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]


def _steps(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "steps.jsonl").read_text().splitlines()]


def _wait(cond, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out waiting")
        time.sleep(0.01)


def test_existing_run_dir_is_refused_unless_overwrite_or_resume(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "something").write_text("x")
    with pytest.raises(ConfigError, match="already exists; pass overwrite"):
        Runner(tiny_config(10), run)
    with pytest.raises(ConfigError, match="holds no complete checkpoint"):
        Runner(None, run, resume=True)
    with pytest.raises(ConfigError, match=r"refusing to overwrite .*not a run directory"):
        Runner(tiny_config(10), run, overwrite=True)
    (run / "config.json").write_text("{}")
    runner = Runner(tiny_config(10), run, overwrite=True)
    assert (run / "something").exists(), "building a runner writes nothing"
    runner.save_checkpoint()  # the first write prepares the run directory
    assert not (run / "something").exists() and (run / "config.json").is_file()


def test_building_a_runner_writes_nothing_and_its_loop_is_composed_of_callbacks(tmp_path: Path) -> None:
    from sacclf_core.training import callbacks

    run = tmp_path / "run"
    runner = Runner(tiny_config(20), run)
    assert not run.exists() and runner.record is None and runner.status().state == "created"
    loop = callbacks.run_loop(runner)
    assert [type(c).__name__ for c in loop.callbacks] == [
        "ResumeRestore", "StepRecorder", "LiveControls", "PeriodicEvaluation", "PolicySelectionEvaluation",
        "Checkpoints", "PauseAndStop"]
    summary = runner.run()
    assert summary.steps == 20 and (run / "config.json").is_file() and (run / "summary.json").is_file()
    resumed = Runner.from_checkpoint(run, config=tiny_config(30))
    assert resumed.config.total_steps == 30 and resumed.record is None
    assert resumed.run().steps == 30


def test_live_filter_params_take_effect_on_the_next_step_and_are_logged(tmp_path: Path) -> None:
    run = tmp_path / "run"
    runner = Runner(tiny_config(400), run)
    assert runner.status().state == "created"
    runner.start()
    _wait(lambda: runner.status().step >= 60)
    runner.set_filter_params(eta0=0.7)                     # while running
    _wait(lambda: runner.status().step >= 150)
    runner.pause()
    _wait(lambda: any(e["event"] == "pause" for e in _events(run)))
    held = runner.status()
    time.sleep(0.3)
    assert runner.status().step == held.step and runner.status().state == "paused"   # really held
    with pytest.raises(ConfigError, match=r"eta0 must be in \(0, 100\], got -1"):
        runner.set_filter_params(eta0=-1.0)
    with pytest.raises(ConfigError, match=r"unknown filter parameter.*etaa0.*allowed: eta0"):
        runner.set_filter_params(etaa0=0.2)
    assert runner.status().params.eta0 == 0.7             # old values kept
    new = runner.set_filter_params(eta0=0.2, beta=0.5)    # while paused
    assert (new.eta0, new.beta) == (0.2, 0.5)
    runner.resume()
    assert runner.join(60)
    assert runner.status().state == "finished" and runner.status().step == 400

    changes = [e for e in _events(run) if e["event"] == "set_filter_params"]
    assert [c["changed"] for c in changes] == [{"eta0": [0.1, 0.7]}, {"eta0": [0.7, 0.2], "beta": [0.0, 0.5]}]
    s1, s2 = changes[0]["step"], changes[1]["step"]
    assert 60 <= s1 < 150 and s2 == held.step
    assert changes[0]["old"]["eta0"] == 0.1 and changes[0]["new"]["eta0"] == 0.7
    eta = {r["step"]: r["eta"] for r in _steps(run)}   # omega_eta = 0: eta == eta0 on every step
    assert eta[s1] == pytest.approx(0.1) and eta[s1 + 1] == pytest.approx(0.7)
    assert eta[s2] == pytest.approx(0.7) and eta[s2 + 1] == pytest.approx(0.2)
    kinds = [e["event"] for e in _events(run)]
    assert kinds.index("pause") < kinds.index("resume") and kinds[-1] == "end"


@pytest.mark.parametrize("evaluation", ["selection", "curve"])
def test_a_change_sent_during_an_evaluation_reaches_the_training_filter_before_it_ends(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, evaluation: str) -> None:
    """An evaluation on the Python path (a user's plant) holds the training thread for seconds (the
    selection's 20 episodes); a change sent meanwhile takes effect between its steps, while the
    evaluation keeps the parameters it started with. (One the kernel runs whole takes milliseconds
    and applies a change at its end.)"""
    from sacclf_core import evaluation as rollouts

    every = ["learn.select_every=100", "learn.select_episodes=3"] if evaluation == "selection" else \
        ["learn.select_every=0", "eval_interval=100", "eval_episodes=3"]
    run = tmp_path / "run"
    runner = Runner(tiny_config(150, "sac.learning_starts=50", *every), run)
    entered, sent = threading.Event(), threading.Event()
    evals: list[dict] = []  # per evaluation: its environments, and per lockstep step the two filters' eta0
    real_rows, real_lockstep = rollouts.PolicyController.rows, rollouts.rollout_lockstep

    def rows(self, obs):  # the first policy call of the first evaluation waits until the change is sent
        if not entered.is_set():
            entered.set()
            assert sent.wait(30)
        ev = evals[-1]
        ev["eta0"].append((runner.filter.params.eta0, ev["envs"][0].get_wrapper_attr("filter").params.eta0))
        return real_rows(self, obs)

    def lockstep(controller, make_env, **kw):
        evals.append({"envs": [], "eta0": []})

        def tracked():
            evals[-1]["envs"].append(make_env())
            return evals[-1]["envs"][-1]
        return real_lockstep(controller, tracked, **kw)

    monkeypatch.setattr(rollouts.PolicyController, "rows", rows)
    monkeypatch.setattr("sacclf_core.training.evaluate.rollout_lockstep", lockstep)
    monkeypatch.setattr("sacclf_core.training.evaluate.compiled_rollout", lambda *a, **k: None)  # the Python path
    runner.start()
    assert entered.wait(60), "the run did not reach its evaluation"
    step = runner.status().step
    runner.set_filter_params(eta0=0.45)          # the training thread is inside the evaluation
    assert runner.filter.params.eta0 == 0.1      # queued, not yet applied
    sent.set()
    assert runner.join(60) and runner.status().state == "finished"

    # the evaluation's first step saw the old value; from its second on, the training filter has the
    # new one, while the evaluation's own filter keeps the value it started with to its last step
    first = evals[0]["eta0"]
    assert first[0] == (0.1, 0.1) and set(first[1:]) == {(0.45, 0.1)}, first[:4]
    assert all(set(ev["eta0"]) == {(0.45, 0.45)} for ev in evals[1:])  # later evaluations start with it
    change = next(e for e in _events(run) if e["event"] == "set_filter_params")
    assert change["step"] == step == 100 and change["changed"] == {"eta0": [0.1, 0.45]}
    eta = {r["step"]: r["eta"] for r in _steps(run)}
    assert eta[100] == pytest.approx(0.1) and eta[101] == pytest.approx(0.45)



def test_stop_ends_at_the_next_step_with_a_checkpoint(tmp_path: Path) -> None:
    run = tmp_path / "run"
    runner = Runner(tiny_config(100_000), run)
    runner.start()
    _wait(lambda: runner.status().step >= 80)
    runner.stop()
    assert runner.join(60)
    st, summary = runner.status(), runner.summary
    assert st.state == "finished" and summary is not None and summary.stopped
    ckpt = latest_checkpoint(run)
    assert ckpt is not None and json.loads((ckpt / "runner.json").read_text())["step"] == st.step
    assert 80 <= st.step < 100_000
    assert json.loads((run / "summary.json").read_text())["stopped"] is True


def test_checkpoint_kill_and_resume_continue_counter_k_eta_and_model(tmp_path: Path) -> None:
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "sacclf_core.cli", "train", "--env", "nct", "--steps", "100000", "--out", str(run),
           "--quiet", "--set", "env.bias=both", "--set", "filter.omega_eta=2", "--set", "checkpoint_interval=100",
           "--set", "trace_decimate=1", "--set", "final_eval=false", *[a for t in TINY for a in ("--set", t)]]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        _wait(lambda: (latest_checkpoint(run) is not None
                       and json.loads((run / "checkpoints" / "latest.json").read_text())["step"] >= 300)
              or proc.poll() is not None, timeout=120)
        assert proc.poll() is None, proc.stderr.read().decode()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    ckpt = latest_checkpoint(run)
    state = json.loads((ckpt / "runner.json").read_text())
    k_eta = json.loads((ckpt / "filter.json").read_text())["k_eta"]
    step = state["step"]
    assert step >= 300 and step % 100 == 0
    assert k_eta != 0.0                          # the biased plant moved the adaptation
    saved = SACCLF.load(ckpt / "model.zip", device="cpu")

    runner = Runner.from_checkpoint(run)         # what `sacclf train --resume RUN_DIR` builds
    size = (16, runner.env.observation_space.shape[0])
    obs = np.random.default_rng(0).uniform(-1, 1, size=size).astype(np.float32)
    np.testing.assert_array_equal(runner.model.predict(obs, deterministic=True)[0],
                                  saved.predict(obs, deterministic=True)[0])
    assert runner.model.num_timesteps == step and runner.status().step == step
    assert runner.record is None                 # building it opened and wrote nothing

    assert cli_main(["train", "--resume", str(run), "--steps", str(step + 60), "--quiet"]) == 0
    trace = _steps(run)
    steps = [r["step"] for r in trace]
    assert steps == sorted(set(steps))           # no duplicates from the killed segment
    after = [r for r in trace if r["step"] > step]
    assert after[0]["step"] == step + 1 and after[-1]["step"] == step + 60
    assert after[0]["k_eta"] == pytest.approx(k_eta, abs=1e-12)   # k_eta continued
    ev = [e for e in _events(run) if e["event"] == "resume_run"]
    assert ev[-1]["step"] == step
    assert json.loads((run / "summary.json").read_text())["steps"] == step + 60
    assert (run / "tb" / "part1").is_dir()


def test_cli_reports_bad_options_without_traceback(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["train", "--env", "nct", "--steps", "10", "--out", str(tmp_path / "a"),
                     "--set", "filter.eta0=7000"]) == 2
    err = capsys.readouterr().err
    assert "filter.eta0=7000: eta0 must be in (0, 100], got 7000" in err and "Traceback" not in err
    assert cli_main(["train", "--env", "nct", "--steps", "10", "--out", str(tmp_path / "b"),
                     "--set", "sac.nope=1"]) == 2
    assert "unknown config key 'sac.nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli_main(["train", "--env", "nct", "--steps", "zero", "--out", str(tmp_path / "c")])
    assert e.value.code == 2
    assert cli_main(["evaluate", str(tmp_path / "missing")]) == 2
    assert "not a run directory" in capsys.readouterr().err
