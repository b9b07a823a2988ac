"""A run's start: the certificate computed beside training, as it was before it (``certificate.json``
and a ``certificate`` event), and the ``first_step`` event (the time to the first step, by phase)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _support import TINY

from sacclf_core.certify import certify, start_states
from sacclf_core.config import RunConfig
from sacclf_core.training import Runner, startup
from sacclf_core.training.record import START_CERTIFICATE
from sacclf_core.training.startup import PHASES

#: what differs between two computations of one certificate: the clocks
TIMES = ("time_s", "cpu_s", "estimate_time_s", "eta_time_s")

ROOT = Path(__file__).resolve().parent.parent


def tiny_config(steps: int, *extra: str) -> RunConfig:
    return RunConfig.for_env("nct").with_overrides(
        [f"total_steps={steps}", "final_eval=false", "checkpoint_interval=0", *TINY, *extra])


def _events(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]


def _untimed(cert: dict) -> dict:
    return {k: v for k, v in cert.items() if k not in TIMES}


def test_the_certificate_computed_beside_training_is_the_one_computed_alone(tmp_path: Path) -> None:
    run = tmp_path / "run"
    runner = Runner(tiny_config(60), run)
    runner.start()
    runner.set_filter_params(eta0=0.7)  # during the certificate: reaches training, not the start's certificate
    assert runner.join(120)
    system, clf, flt = runner.system, runner.clf, runner.filter
    v_max = max(clf.V(system.error(x)) for x in start_states(system, int(START_CERTIFICATE["starts"])))
    alone = certify(system, clf, flt.params.replace(eta0=0.1), dt=flt.dt, c_limit=v_max, **START_CERTIFICATE)
    kept = json.loads((run / "certificate.json").read_text())
    assert kept["eta0"] == 0.1 and flt.params.eta0 == 0.7
    assert _untimed(kept) == _untimed(json.loads(json.dumps(alone.to_dict())))
    events = _events(run)
    (entry,) = [e for e in events if e["event"] == "certificate"]
    assert entry["step"] == 0  # the start's certificate
    assert entry["certificate"] == {k: kept[k] for k in ("condition", "eta0", "c_star", "c_limit", "share_inside",
                                                           "stopped_by", "time_s")}


def test_a_run_that_ends_first_waits_for_its_certificate(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def slow(runner: object) -> dict:  # done only after the run's first step (and likely after its last)
        deadline = time.monotonic() + 120.0
        while '"first_step"' not in (run / "events.jsonl").read_text() and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.5)
        return real(runner)

    real = startup.record_certificate
    monkeypatch.setattr(startup, "record_certificate", slow)
    run = tmp_path / "run"
    Runner(tiny_config(5), run).run()
    kinds = [e["event"] for e in _events(run)]
    assert kinds.index("first_step") < kinds.index("certificate") < kinds.index("end") == len(kinds) - 1
    assert (run / "certificate.json").is_file()


def test_plain_sac_has_no_certificate(tmp_path: Path) -> None:
    run = tmp_path / "run"
    Runner(tiny_config(5, "use_filter=false"), run).run()
    assert "certificate" not in [e["event"] for e in _events(run)]
    assert not (run / "certificate.json").exists()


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


def test_torch_dynamo_is_imported_by_the_first_gradient_step_not_by_building_the_run(tmp_path: Path) -> None:
    code = f"""
import json, sys, torch
from sacclf_core.config import RunConfig
from sacclf_core.training import Runner
from sacclf_core.training.sacclf import _DYNAMO_DISABLE, dynamo_imported_later

fn = torch.optim.Optimizer.add_param_group.__wrapped__
with dynamo_imported_later():
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])
out = {{"adam": "torch._dynamo" in sys.modules, "left": hasattr(fn, _DYNAMO_DISABLE)}}
cfg = RunConfig.for_env("nct").with_overrides({[f"total_steps={50}", "final_eval=false", *TINY]!r})
runner = Runner(cfg, {str(tmp_path / "run")!r})
out["built"] = "torch._dynamo" in sys.modules
runner.run()
out["trained"] = "torch._dynamo" in sys.modules and runner.model._n_updates > 0
print(json.dumps(out))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {"adam": False, "left": False, "built": False,
                                                                "trained": True}
