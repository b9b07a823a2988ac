"""A resumed run is the same run: stop anywhere, resume, and get what the uninterrupted run gets.

Each case trains one run straight to N steps, and the same configuration again stopped at step k
and resumed to N; then ``episodes.csv`` (apart from the solve-time column), ``steps.jsonl``, the
final policy's parameters (bit for bit, with the optimiser and entropy-coefficient state) and
``summary.json``'s evaluation (apart from solve times) must be identical. On both systems, with
and without the filter; k at an episode boundary (inside SB3's uniform warm-up) and in the middle
of an episode (after gradient updates began); a stop inside a ``train_freq`` rollout; a finished
run extended by a resume; and real ``sacclf train`` processes stopped by SIGTERM at an arbitrary
step and killed by SIGKILL (resumed from their last periodic checkpoint).

The controls show what the comparison catches: a resume from a checkpoint whose torch, numpy or
plant random state or whose pending step is replaced is *not* the same run, and neither is a
resume from a format-1 checkpoint (which loads, with a warning).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
import pickle
import signal
import subprocess
import sys
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from _support import TINY, wait_until

from sacclf_core.cli import main as cli_main
from sacclf_core.config import RunConfig
from sacclf_core.training import Runner
from sacclf_core.training.checkpoint import RESUME_STATE, CheckpointError, verify_checkpoint
from sacclf_core.training.record import latest_checkpoint

N = 200
#: Short episodes (50 steps) so that N holds four; updates start after step 60; periodic
#: checkpoints every 30 steps (what SIGKILL falls back to); the final evaluation on.
SETS = [*TINY, "env.horizon=50", "sac.learning_starts=60", "checkpoint_interval=30", "save_replay_buffer=true",
        "trace_decimate=1", "final_eval=true", "eval_episodes=1"]
SYSTEMS = [("nct", True), ("nct", False), ("satellite", True), ("satellite", False)]
IDS = [f"{env}-{'filter' if f else 'nofilter'}" for env, f in SYSTEMS]
#: Timing entries, the only ones allowed to differ.
TIMING = {"solve_time_mean", "wall_time", "steps_per_s"}


def config(env: str, use_filter: bool, *extra: str, total: int = N) -> RunConfig:
    return RunConfig.for_env(env).with_overrides(
        [*SETS, *extra, f"total_steps={total}", f"use_filter={json.dumps(use_filter)}"])


class Straight:
    """Runs trained straight to the end, one per configuration, shared by the tests of this module."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.runs: dict[tuple[Any, ...], tuple[Path, list[dict[str, Any]]]] = {}

    def __call__(self, env: str, use_filter: bool, *extra: str) -> Path:
        return self.run(env, use_filter, *extra)[0]

    def run(self, env: str, use_filter: bool, *extra: str) -> tuple[Path, list[dict[str, Any]]]:
        key = (env, use_filter, *extra)
        if key not in self.runs:
            out = self.root / "_".join(str(k) for k in key).replace("=", "-")
            runner = Runner(config(env, use_filter, *extra), out)
            assert runner.run().state == "finished"
            _, recs = runner.telemetry.read_steps(0)
            self.runs[key] = (out, [r.to_dict() for r in recs])
        return self.runs[key]


@pytest.fixture(scope="module")
def straight(tmp_path_factory: pytest.TempPathFactory) -> Straight:
    return Straight(tmp_path_factory.mktemp("straight"))


# --------------------------------------------------------------------------- what "the same run" means
def episodes(run: Path) -> list[dict[str, str]]:
    with open(run / "episodes.csv", newline="") as f:
        return [{k: v for k, v in row.items() if k not in TIMING} for row in csv.DictReader(f)]


def steps(run: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (run / "steps.jsonl").read_text().splitlines()]


def final_tensors(run: Path) -> dict[str, Any]:
    """Everything torch-saved in the final checkpoint's model.zip: the policy (actor, critics,
    target critics), the actor/critic/entropy optimisers and the entropy coefficient."""
    ckpt = latest_checkpoint(run)
    assert ckpt is not None
    out = {}
    with zipfile.ZipFile(ckpt / "model.zip") as z:
        for name in z.namelist():
            if name.endswith(".pth"):
                out[name] = torch.load(io.BytesIO(z.read(name)), map_location="cpu", weights_only=False)
    assert {"policy.pth", "actor.optimizer.pth", "critic.optimizer.pth"} <= set(out)
    return out


def _same_tensors(a: Any, b: Any, where: str) -> None:
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), f"{where} differs"
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{where}: keys differ"
        for k in a:
            _same_tensors(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), f"{where}: lengths differ"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same_tensors(x, y, f"{where}[{i}]")
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def summary(run: Path) -> dict[str, Any]:
    d = json.loads((run / "summary.json").read_text())
    d["evaluation"] = {c: {k: v for k, v in m.items() if k not in TIMING} for c, m in d["evaluation"].items()}
    d["checkpoint"] = Path(d["checkpoint"]).name
    return {k: v for k, v in d.items() if k not in TIMING and k != "out_dir"}


def assert_same_run(a: Path, b: Path) -> None:
    """``b`` is the run ``a`` is: records, final parameters and final evaluation."""
    sa, sb = steps(a), steps(b)
    first = next((x["step"] for x, y in zip(sa, sb, strict=False) if x != y), None)
    assert first is None and len(sa) == len(sb), f"steps.jsonl differs from step {first} on ({len(sa)} vs {len(sb)})"
    assert episodes(a) == episodes(b)
    ta, tb = final_tensors(a), final_tensors(b)
    _same_tensors(ta, tb, "model.zip")
    sum_a, sum_b = summary(a), summary(b)
    assert sum_a["evaluation"] and sum_a == sum_b


def differs(a: Path, b: Path) -> bool:
    try:
        assert_same_run(a, b)
    except AssertionError:
        return True
    return False


# --------------------------------------------------------------------------- stopping a run
def stop_at(cfg: RunConfig, out: Path, k: int) -> Runner:
    """Train ``cfg`` in ``out`` and stop it at step ``k`` (as ``runner.stop()`` from a signal would)."""
    from stable_baselines3.common.callbacks import BaseCallback

    from sacclf_core.training import runner as runner_module

    runner = Runner(cfg, out)

    class StopAt(BaseCallback):  # first in the run loop, so the step is recorded, then the run stops
        def _on_step(self) -> bool:
            if runner.model.num_timesteps == k:
                runner.stop()
            return True

    build = runner_module.run_loop

    def run_loop(r: Runner) -> Any:
        loop = build(r)
        loop.callbacks.insert(0, StopAt())
        return loop

    runner_module.run_loop = run_loop
    try:
        result = runner.run()
    finally:
        runner_module.run_loop = build
    assert result.stopped and result.steps == k
    return runner


def resume(out: Path) -> Runner:
    runner = Runner(None, out, resume=True)
    result = runner.run()
    assert result.state == "finished" and not result.stopped and result.steps == N
    return runner


def episode_ends(run: Path) -> list[int]:
    return [int(row["step"]) for row in episodes(run)]


@pytest.mark.parametrize(("env", "use_filter"), SYSTEMS, ids=IDS)
def test_stop_at_an_episode_boundary_and_resume_is_the_same_run(
        env: str, use_filter: bool, straight: Straight, tmp_path: Path) -> None:
    ref = straight(env, use_filter)
    k = episode_ends(ref)[0]  # the first episode's end, inside the warm-up (learning_starts=60)
    assert k <= 60
    stop_at(config(env, use_filter), tmp_path / "run", k)
    assert verify_checkpoint(latest_checkpoint(tmp_path / "run"))["step"] == k
    resume(tmp_path / "run")
    assert_same_run(ref, tmp_path / "run")


@pytest.mark.parametrize(("env", "use_filter"), SYSTEMS, ids=IDS)
def test_stop_mid_episode_and_resume_is_the_same_run(
        env: str, use_filter: bool, straight: Straight, tmp_path: Path) -> None:
    ref, tel = straight.run(env, use_filter)
    ends = episode_ends(ref)
    k = next(e for e in ends if e > 60) + 23  # gradient updates have begun; mid-episode
    assert k not in ends and k < N
    stop_at(config(env, use_filter), tmp_path / "run", k)
    runner = resume(tmp_path / "run")
    assert_same_run(ref, tmp_path / "run")
    # the telemetry of the episode in progress came back too (what a reloaded dashboard draws)
    start = max(e for e in ends if e < k)
    _, recs = runner.telemetry.read_steps(0)
    resumed = [r.to_dict() for r in recs]
    assert [r for r in resumed if start < r["step"] <= N] == [r for r in tel if start < r["step"] <= N]


@pytest.mark.parametrize(("env", "use_filter"), [("satellite", True), ("nct", False)],
                         ids=["satellite-filter", "nct-nofilter"])
def test_stop_mid_episode_and_resume_is_the_same_run_with_the_fused_update(
        env: str, use_filter: bool, straight: Straight, tmp_path: Path) -> None:
    """``sac.fast_update``: the fused update keeps no state of its own, so a resumed run is still the
    run (the satellite with the filter-aware critics and kept projections; plain SAC)."""
    extra = ("sac.fast_update=true",)
    ref = straight(env, use_filter, *extra)
    k = next(e for e in episode_ends(ref) if e > 60) + 23
    stop_at(config(env, use_filter, *extra), tmp_path / "run", k)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["sac"]["fast_update"] is True
    resume(tmp_path / "run")
    assert_same_run(ref, tmp_path / "run")
    assert differs(straight(env, use_filter, "sac.fast_update=false"), ref)  # SB3's update rounds otherwise


def test_stop_inside_a_train_freq_rollout_and_resume_is_the_same_run(straight: Straight, tmp_path: Path) -> None:
    extra = ("sac.train_freq=4", "sac.gradient_steps=2")
    ref = straight("nct", True, *extra)
    k = 131  # one step into a 4-step rollout: the update falls on step 132 in both runs
    stop_at(config("nct", True, *extra), tmp_path / "run", k)
    resume(tmp_path / "run")
    assert_same_run(ref, tmp_path / "run")


def test_a_finished_run_extended_by_resume_is_the_longer_run(straight: Straight, tmp_path: Path) -> None:
    """The report's case: train to 100 (a final checkpoint), then `sacclf train --resume RUN --steps 200`."""
    run = tmp_path / "run"
    assert Runner(config("nct", True, total=100), run).run().steps == 100
    assert cli_main(["train", "--resume", str(run), "--steps", str(N), "--quiet"]) == 0
    assert_same_run(straight("nct", True), run)


def test_a_resume_with_nothing_left_to_train_keeps_the_run_exact(straight: Straight, tmp_path: Path) -> None:
    """`--resume --steps k` on a run stopped at k finishes step k and rewrites its checkpoint; that
    checkpoint must still be the run's."""
    ref, run = straight("nct", True), tmp_path / "run"
    k = next(e for e in episode_ends(ref) if e > 60) + 23
    stop_at(config("nct", True), run, k)
    assert cli_main(["train", "--resume", str(run), "--steps", str(k), "--quiet"]) == 0
    assert cli_main(["train", "--resume", str(run), "--steps", str(N), "--quiet"]) == 0
    assert_same_run(ref, run)


def test_a_checkpoint_saved_before_the_first_step_resumes_to_the_same_run(straight: Straight, tmp_path: Path) -> None:
    """The dashboard checkpoints a run it replaces, which may not have started yet."""
    ref, run = straight("satellite", False), tmp_path / "run"
    runner = Runner(config("satellite", False), run)
    assert verify_checkpoint(runner.save_checkpoint())["step"] == 0
    runner.record.close()
    runner.model.logger.close()
    resume(run)
    assert_same_run(ref, run)


# --------------------------------------------------------------------------- real processes, real signals
def _train_cmd(env: str, use_filter: bool, out: Path) -> list[str]:
    return [sys.executable, "-m", "sacclf_core.cli", "train", "--env", env, "--steps", str(N), "--out", str(out),
            "--quiet", *(() if use_filter else ("--no-filter",)), *[a for s in SETS for a in ("--set", s)]]


def _checkpoint_steps(run: Path) -> list[int]:
    path = run / "events.jsonl"
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            e = json.loads(line)
        except json.JSONDecodeError:  # the line being written
            continue
        if e["event"] == "checkpoint":
            out.append(int(e["step"]))
    return out


def _run_until_checkpoint(env: str, use_filter: bool, run: Path, at_least: int) -> subprocess.Popen[str]:
    proc = subprocess.Popen(_train_cmd(env, use_filter, run), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"})
    ok = wait_until(lambda: proc.poll() is not None or any(s >= at_least for s in _checkpoint_steps(run)),
                    180, period=0.02)
    if not ok or proc.poll() is not None:
        _, err = proc.communicate(timeout=30) if proc.poll() is not None else ("", "")
        proc.kill()
        pytest.fail(f"the training process ended or stalled before step {at_least}: {err[-2000:]}")
    return proc


@pytest.mark.parametrize(("env", "use_filter"), [SYSTEMS[0], SYSTEMS[3]], ids=[IDS[0], IDS[3]])
def test_sigterm_at_an_arbitrary_step_then_resume_is_the_same_run(
        env: str, use_filter: bool, straight: Straight, tmp_path: Path) -> None:
    ref, run = straight(env, use_filter), tmp_path / "run"
    proc = _run_until_checkpoint(env, use_filter, run, 60)
    try:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert json.loads((run / "config.json").read_text()) == json.loads((ref / "config.json").read_text())
    k = verify_checkpoint(latest_checkpoint(run))["step"]
    assert 60 <= k < N, f"SIGTERM stopped the run at step {k}"
    assert cli_main(["train", "--resume", str(run), "--quiet"]) == 0
    assert_same_run(ref, run)


@pytest.mark.parametrize(("env", "use_filter"), [SYSTEMS[1], SYSTEMS[2]], ids=[IDS[1], IDS[2]])
def test_sigkill_then_resume_from_the_last_checkpoint_is_the_same_run(
        env: str, use_filter: bool, straight: Straight, tmp_path: Path) -> None:
    ref, run = straight(env, use_filter), tmp_path / "run"
    proc = _run_until_checkpoint(env, use_filter, run, 60)
    try:
        wait_until(lambda: proc.poll() is not None, 0.1)  # a few steps past the checkpoint
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL, "the process ended before it was killed"
    k = verify_checkpoint(latest_checkpoint(run))["step"]
    assert k % 30 == 0 and 60 <= k < N  # a periodic checkpoint: the kill left no checkpoint of its own
    assert cli_main(["train", "--resume", str(run), "--quiet"]) == 0
    resumed = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()
               if '"resume_run"' in x]
    assert resumed[-1]["step"] == k and resumed[-1]["exact"] is True
    assert_same_run(ref, run)


# --------------------------------------------------------------------------- what the comparison catches
def _edit_resume_state(ckpt: Path, edit: Callable[[dict[str, Any]], None]) -> None:
    path = ckpt / RESUME_STATE
    state = pickle.loads(path.read_bytes())
    edit(state)
    path.write_bytes(pickle.dumps(state))


def _other_torch(s: dict[str, Any]) -> None:
    gen = torch.Generator().manual_seed(12345)
    s["rng"]["torch"] = bytes(gen.get_state().numpy().tobytes())


def _other_plant(s: dict[str, Any]) -> None:
    s["rng"]["env"] = np.random.default_rng(12345).bit_generator.state


CONTROLS: dict[str, Callable[[dict[str, Any]], None]] = {
    "torch generator": _other_torch,
    "numpy generator": lambda s: s["rng"].__setitem__("numpy", np.random.RandomState(12345).get_state()),
    "plant generator": _other_plant,
    "pending step dropped": lambda s: s.__setitem__("pending", None),
}


@pytest.mark.parametrize("control", list(CONTROLS))
def test_a_resume_missing_one_piece_of_state_is_not_the_same_run(
        control: str, straight: Straight, tmp_path: Path) -> None:
    ref = straight("nct", True)
    k = next(e for e in episode_ends(ref) if e > 60) + 23
    stop_at(config("nct", True), tmp_path / "run", k)
    _edit_resume_state(latest_checkpoint(tmp_path / "run"), CONTROLS[control])
    resume(tmp_path / "run")
    assert differs(ref, tmp_path / "run"), f"replacing the {control} changed nothing: the test cannot see it"


def test_a_run_whose_learned_model_acts_resumes_to_the_same_run(straight: Straight, tmp_path: Path) -> None:
    """The learned mismatch model is in the checkpoint (filter.json): on the satellite with model bias,
    where the correction and its margin act from the first tens of steps on, a run stopped mid-episode
    and resumed is the run trained straight; resumed without the model's state, it is not."""
    extra = ("env.bias=both",)
    ref = straight("satellite", True, *extra)
    assert sum(s["model"] == "learned" for s in steps(ref)) > 0.8 * N
    k = next(e for e in episode_ends(ref) if e > 60) + 23
    stop_at(config("satellite", True, *extra), tmp_path / "run", k)
    resume(tmp_path / "run")
    assert_same_run(ref, tmp_path / "run")
    stop_at(config("satellite", True, *extra), tmp_path / "control", k)
    path = latest_checkpoint(tmp_path / "control") / "filter.json"
    state = json.loads(path.read_text())
    del state["mismatch"]  # the model starts again from no data
    path.write_text(json.dumps(state))
    resume(tmp_path / "control")
    assert differs(ref, tmp_path / "control")


def _to_format_1(ckpt: Path) -> None:
    """What a checkpoint of the previous layout holds: no resume_state.pkl, no format in runner.json."""
    (ckpt / RESUME_STATE).unlink()
    state = json.loads((ckpt / "runner.json").read_text())
    del state["format"]
    (ckpt / "runner.json").write_text(json.dumps(state))


def test_a_format_1_checkpoint_still_loads_with_a_warning_and_continues_approximately(
        straight: Straight, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    ref, run = straight("nct", True), tmp_path / "run"
    k = next(e for e in episode_ends(ref) if e > 60) + 23
    stop_at(config("nct", True), run, k)
    _to_format_1(latest_checkpoint(run))
    assert verify_checkpoint(latest_checkpoint(run))["step"] == k
    with caplog.at_level(logging.WARNING, logger="sacclf_core.training.runner"):
        resume(run)
    assert any("format 1" in r.getMessage() and "approximate" in r.getMessage() for r in caplog.records)
    event = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines() if '"resume_run"' in x][-1]
    assert event["exact"] is False and "format 1" in event["approximate"]
    assert [r["step"] for r in steps(run)] == list(range(1, N + 1))  # it went on from step k + 1 to N
    assert differs(ref, run)


def test_a_newer_or_inconsistent_checkpoint_format_is_refused_naming_the_file(tmp_path: Path) -> None:
    run = tmp_path / "run"
    stop_at(config("nct", False), run, 35)
    ckpt = latest_checkpoint(run)
    runner_json = json.loads((ckpt / "runner.json").read_text())
    (ckpt / "runner.json").write_text(json.dumps({**runner_json, "format": 3}))
    with pytest.raises(CheckpointError, match=r"runner.json has format 3, newer than this version of sacclf reads"):
        Runner(None, run, resume=True)
    (ckpt / "runner.json").write_text(json.dumps(runner_json))
    (ckpt / RESUME_STATE).unlink()
    with pytest.raises(CheckpointError, match=r"resume_state.pkl missing \(runner.json says format 2"):
        Runner(None, run, resume=True)
