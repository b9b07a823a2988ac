"""A run's start: the ``first_step`` event (the time to the first step, by phase) in ``events.jsonl``."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from _support import TINY

from sacclf_core.config import RunConfig
from sacclf_core.training import Runner
from sacclf_core.training.startup import PHASES

ROOT = Path(__file__).resolve().parent.parent


def tiny_config(steps: int, *extra: str) -> RunConfig:
    return RunConfig.for_env("nct").with_overrides(
        [f"total_steps={steps}", "final_eval=false", "checkpoint_interval=0", *TINY, *extra])


def _events(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]


def test_a_run_and_its_resumed_segment_each_record_their_first_step(tmp_path: Path) -> None:
    run = tmp_path / "run"
    Runner(tiny_config(60), run).run()
    Runner.from_checkpoint(run, config=tiny_config(80)).run()
    events = _events(run)
    firsts = [e for e in events if e["event"] == "first_step"]
    assert [e["step"] for e in firsts] == [1, 61]  # one per segment, after the segment's first step
    kinds = [e["event"] for e in events]
    assert kinds.index("start") < kinds.index("first_step") < kinds.index("end")
    for e in firsts:
        phases = e["phases"]
        assert list(phases) == [key for key, _, _ in PHASES]
        assert all(v is not None and v >= 0.0 for v in phases.values()), phases  # Linux: the process's start known
        # the phases add up: the process's start, the runner's construction and the first step on one clock
        assert abs(sum(phases.values()) - e["since_process_start"]) < 1e-6
        assert abs(sum(v for k, v in phases.items() if k != "imports") - e["since_runner"]) < 1e-6


def test_the_process_age_is_counted_from_the_process_start() -> None:
    code = "from sacclf_core.training.startup import process_age; print(process_age())"
    t0 = time.time()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    wall = time.time() - t0
    age = float(out.stdout.strip())
    assert 0.0 < age <= wall + 0.02  # clock ticks are 1/100 s
