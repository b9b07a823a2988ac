"""Sweeps and run backends: points, validation, retries, resume, and the same summaries on Ray as locally."""

from __future__ import annotations

import csv
import json
import logging
import socket
import sys
from pathlib import Path
from typing import Any

import pytest

from sacclf_core.cli import main
from sacclf_core.errors import ConfigError, SacClfError
from sacclf_core.studies.backends import LocalBackend, RayBackend, make_backend
from sacclf_core.studies.executor import load_summary
from sacclf_core.studies.sweep import SweepSpec, build_sweep, parse_grid, parse_range, point_label, run_sweep

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: Tiny runs: the quick profile's 16x16 nets and 100-step episodes, 200 training steps (100 of them
#: after learning starts, so gradient updates really run).
TINY = ("total_steps=200",)
#: What the machine measured (wall times, its load average): the only summary fields allowed to differ
#: between two runs of one configuration.
TIMING_FIELDS = ("wall_time_s", "steps_per_s", "task_wall_time_s", "loadavg")


def _deterministic(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in summary.items() if k not in TIMING_FIELDS}


def _summaries(out: Path) -> dict[str, dict[str, Any]]:
    return {p.stem: json.loads(p.read_text()) for p in sorted((out / "summaries").glob("*.json"))}


# ----------------------------------------------------------------------------- points and validation
def test_grid_points_are_the_cartesian_product_with_readable_labels() -> None:
    spec = SweepSpec(grid=(parse_grid("filter.eta0=0.03,0.1,0.3"), parse_grid("filter.beta=0,1")), seeds=3)
    points = spec.points()
    assert len(points) == 6
    assert points[0] == {"filter.eta0": 0.03, "filter.beta": 0}
    assert point_label(points[-1]) == "filter.eta0=0.3, filter.beta=1"
    study, _ = build_sweep(spec)
    assert len(study.runs) == 18 and sorted({r.seed for r in study.runs}) == [0, 1, 2]
    assert parse_grid("sac.net_arch=[16,16],[32,32]").values == ([16, 16], [32, 32])


def test_random_points_are_seeded_in_range_and_combine_with_the_grid() -> None:
    ranges = (parse_range("filter.eta0=0.01:1:log"), parse_range("sac.batch_size=32:64:int"))
    spec = SweepSpec(ranges=ranges, samples=20, grid=(parse_grid("filter.beta=0,1"),))
    a, b = spec.points(), spec.points()
    assert a == b  # the same command draws the same points, so a stopped sweep resumes
    assert len(a) == 40
    assert all(0.01 <= p["filter.eta0"] <= 1 and 32 <= p["sac.batch_size"] <= 64 for p in a)
    assert all(isinstance(p["sac.batch_size"], int) for p in a)
    assert {p["filter.beta"] for p in a} == {0, 1}
    other = SweepSpec(ranges=ranges, samples=20, sample_seed=1).points()
    assert [p["filter.eta0"] for p in other] != [p["filter.eta0"] for p in a[::2]]


def test_bad_sweeps_are_refused_with_the_parameter_range_and_value() -> None:
    with pytest.raises(ConfigError, match=r"eta0 must be in .*got -1"):
        build_sweep(SweepSpec(grid=(parse_grid("filter.eta0=-1,0.1"),)))
    with pytest.raises(ConfigError, match=r"unknown config key 'filtr.eta0'"):
        build_sweep(SweepSpec(grid=(parse_grid("filtr.eta0=0.1"),)))
    with pytest.raises(ConfigError, match=r"log scale needs low > 0, got low=0\.0"):
        parse_range("filter.eta0=0:1:log")
    with pytest.raises(ConfigError, match=r"low must be below high, got low=1\.0, high=0\.1"):
        parse_range("filter.eta0=1:0.1")
    with pytest.raises(ConfigError, match=r"scale must be one of .*got 'exp'"):
        parse_range("filter.eta0=0.1:1:exp")
    with pytest.raises(ConfigError, match=r"must not be one of seed.*got 'seed'"):
        parse_grid("seed=1,2")
    with pytest.raises(ConfigError, match=r"needs at least one range"):
        SweepSpec(samples=3)
    with pytest.raises(ConfigError, match=r"swept once.*filter.beta"):
        SweepSpec(grid=(parse_grid("filter.beta=0,1"),), ranges=(parse_range("filter.beta=0:1"),), samples=2)
    with pytest.raises(ConfigError, match=r"backend must be one of 'local', 'ray', got 'dask'"):
        make_backend("dask")
    with pytest.raises(ConfigError, match=r"address is for the Ray backend only"):
        make_backend("local", address="auto")
    with pytest.raises(ConfigError, match=r"workers must be an integer in \[1, 1024\], got 0"):
        LocalBackend(0)


def test_ray_backend_without_ray_says_how_to_install(monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(SacClfError, match=r"pip install '\.\[ray\]'"):
        make_backend("ray")
    with pytest.raises(SacClfError, match=r"pip install '\.\[ray\]'"):
        RayBackend().start()
    assert main(["sweep", "--backend", "ray", "--out", str(tmp_path), "--set", "total_steps=200"]) == 2
    assert "pip install '.[ray]'" in capsys.readouterr().err
    assert main(["study", "clf-design", "--backend", "ray", "--address", "auto", "--out", str(tmp_path)]) == 2
    assert "pip install '.[ray]'" in capsys.readouterr().err
    assert not (tmp_path / "summaries").exists()


def test_ray_address_is_checked_before_ray_waits_on_it(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    import ray  # noqa: F401  (the Ray backend is tested, so Ray must be installed)
    with pytest.raises(ConfigError, match=r"address must be 'auto' or HOST:PORT .*got 'headnode'"):
        make_backend("ray", address="headnode")
    with socket.socket() as s:  # a port on this machine that nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    args = ["sweep", "--backend", "ray", "--address", f"127.0.0.1:{port}", "--set", "total_steps=200",
            "--out", str(tmp_path)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"no Ray cluster answers at address '127.0.0.1:{port}'" in err and f"--port={port}" in err


# ----------------------------------------------------------------------------- local runs
SPEC = SweepSpec(grid=(parse_grid("filter.beta=0,1"),), seeds=1, fixed=TINY)


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The small sweep (2 points x 1 seed) on a local pool of 2 processes."""
    out = tmp_path_factory.mktemp("local")
    res = run_sweep(SPEC, out, backend=LocalBackend(2))
    assert not res.failed and res.missing == 0
    return out


def test_local_sweep_writes_records_summaries_table_and_figures(local_sweep: Path) -> None:
    out = local_sweep
    man = json.loads((out / "sweep" / "sweep.json").read_text())
    assert [p["label"] for p in man["points"]] == ["filter.beta=0", "filter.beta=1"]
    for p in man["points"]:
        (key,) = p["keys"]
        s = load_summary(out, key)
        assert s["config"]["filter"]["beta"] == p["values"]["filter.beta"]
        assert s["config"]["total_steps"] == 200 and s["counts"]["steps"] == 200
        assert (out / "runs" / key / "episodes.csv").is_file()
    with open(out / "sweep" / "sweep_table.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["variant"] for r in rows] == ["filter.beta=0", "filter.beta=1"]
    assert all(float(r["J_mean"]) > 0 and r["seeds"] == "1" for r in rows)
    assert "| nct | filter.beta=1 | 1 |" in (out / "sweep" / "sweep_table.md").read_text()
    for name in ("sweep_curves.png", "sweep_params.png"):
        assert (out / "sweep" / name).read_bytes()[:8] == PNG_MAGIC
    assert man["invocations"][-1]["backend"] == "local" and man["invocations"][-1]["done"] == 2


def test_failed_run_is_retried_reported_and_the_rest_resumes(local_sweep: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    """A run that fails on its worker (a torch device this CPU build lacks) is tried 1 + retries times."""
    import torch

    if torch.backends.mps.is_available():
        pytest.skip("this machine has an MPS device, so the run would not fail")
    args = ["sweep", "--grid", "sac.device=cpu,mps", "--set", "total_steps=200", "--retries", "2",
            "--out", str(tmp_path)]
    assert main(args) == 1
    captured = capsys.readouterr()
    assert "nct/sac.device=mps/seed0" in captured.out and "FAILED after 3 attempts" in captured.out
    assert "failed after 3 attempt(s): RuntimeError" in captured.err and "mps" in captured.err
    man = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    (fail,) = man["invocations"][-1]["failed"]
    assert fail["attempts"] == 3 and fail["name"] == "nct/sac.device=mps/seed0"
    ok_key, bad_key = (p["keys"][0] for p in man["points"])
    assert load_summary(tmp_path, bad_key) is None
    with open(tmp_path / "sweep" / "sweep_table.csv") as f:
        assert [r["variant"] for r in csv.DictReader(f)] == ["sac.device=cpu"]  # the rest went on
    # sac.device=cpu is the default, so this is the local pool's beta=0 run: same key, and run in
    # this process (one worker) it gives the same summary as in a pool worker, but for its label
    here, pool = _deterministic(load_summary(tmp_path, ok_key)), _deterministic(load_summary(local_sweep, ok_key))
    assert (here.pop("name"), pool.pop("name")) == ("nct/sac.device=cpu/seed0", "nct/filter.beta=0/seed0")
    assert here == pool
    # started again: the finished run is skipped, only the failed one runs (and fails) again
    assert main([*args[:-4], "--retries", "0", "--out", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert "[1/1] nct/sac.device=mps/seed0" in out and "1 finished run(s) skipped" in out


# ----------------------------------------------------------------------------- Ray
@pytest.fixture(scope="module")
def ray_local(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """A local Ray instance with 2 CPUs, no dashboard, its session files in a temporary directory."""
    import ray

    if ray.is_initialized():
        ray.shutdown()
    ray.init(address="local", num_cpus=2, include_dashboard=False, _temp_dir=str(tmp_path_factory.mktemp("ray")),
             logging_level=logging.WARNING, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def test_ray_sweep_gives_the_local_summaries(ray_local: Any, local_sweep: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    backend = RayBackend(workers=2)
    calls: list[tuple[str, str]] = []
    res = run_sweep(SPEC, tmp_path, backend=backend,
                    progress=lambda done, total, task, o: calls.append((task.name, o.status)))
    assert sorted(calls) == [("nct/filter.beta=0/seed0", "done"), ("nct/filter.beta=1/seed0", "done")]
    assert not res.failed and res.missing == 0
    assert ray_local.is_initialized()  # a Ray the caller started is left running for the caller
    local, remote = _summaries(local_sweep), _summaries(tmp_path)
    assert sorted(remote) == sorted(local) and len(local) == 2
    for key in local:
        assert _deterministic(remote[key]) == _deterministic(local[key])
        # the run record came back from the worker's scratch directory
        assert (tmp_path / "runs" / key / "config.json").read_text() == \
            (local_sweep / "runs" / key / "config.json").read_text()
        assert (tmp_path / "runs" / key / "steps.jsonl").stat().st_size > 0
    assert (tmp_path / "sweep" / "sweep_table.csv").read_text() != ""
    with open(tmp_path / "sweep" / "sweep_table.csv") as f, open(local_sweep / "sweep" / "sweep_table.csv") as g:
        drop = ("wall_s",)
        assert [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)] == \
            [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(g)]
    man = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert man["invocations"][-1]["backend"] == "ray" and man["invocations"][-1]["cluster_cpus"] == 2
    # started again from the command line on this Ray: nothing left to run
    capsys.readouterr()
    assert main(["sweep", "--grid", "filter.beta=0,1", "--set", "total_steps=200", "--backend", "ray",
                 "--workers", "2", "--out", str(tmp_path)]) == 0
    assert "2 finished run(s) skipped" in capsys.readouterr().out


def test_a_pool_worker_exits_when_its_driver_is_killed(tmp_path: Path) -> None:
    """A sweep driver killed by a signal must not leave workers writing into run directories."""
    import os
    import signal
    import subprocess
    import sys
    import time

    pids = tmp_path / "workers.txt"
    driver = tmp_path / "driver.py"
    driver.write_text(
        "import concurrent.futures as cf, multiprocessing, os, sys, time\n"
        "from sacclf_core.studies.tasks import init_worker\n"
        "if __name__ == '__main__':\n"
        "    ex = cf.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context('spawn'), initializer=init_worker,\n"
        "                                initargs=(os.getpid(),))\n"
        "    ex.submit(time.sleep, 120)\n"
        "    while not ex._processes:\n"
        "        time.sleep(0.05)\n"
        "    open(sys.argv[1], 'w').write(' '.join(map(str, ex._processes)))\n"
        "    time.sleep(120)\n")
    proc = subprocess.Popen([sys.executable, str(driver), str(pids)])
    try:
        deadline = time.monotonic() + 180  # a loaded machine starts spawned interpreters slowly
        while not (pids.exists() and pids.read_text()) and time.monotonic() < deadline:
            time.sleep(0.1)
        worker = int(pids.read_text().split()[0])
        time.sleep(1.0)  # the worker may still be starting: it is given the driver's pid
        os.kill(worker, 0)  # alive
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 90  # start-up (imports), then one poll of ORPHAN_POLL_S
        while time.monotonic() < deadline:
            try:
                os.kill(worker, 0)
            except ProcessLookupError:
                return
            time.sleep(0.2)
        os.kill(worker, signal.SIGKILL)
        raise AssertionError(f"pool worker {worker} outlived its killed driver by 90 s")
    finally:
        proc.kill()


def _worker_state() -> dict[str, Any]:
    """What a pool worker has set up before its first task (run in the worker)."""
    import os

    import torch

    return {"pid": os.getpid(), "torch_threads": torch.get_num_threads(), "omp": os.environ.get("OMP_NUM_THREADS"),
            "preloaded": all(m in sys.modules for m in ("scipy.linalg", "torch._dynamo", "sacclf_core.studies.runs",
                                                        "sacclf_core.training.runner"))}


def test_pool_workers_start_preloaded_with_one_torch_thread_and_are_let_go_at_close() -> None:
    """A worker imports the training code as it starts (not in its first run) and uses one torch
    thread; close() after the last task does not wait for the workers' exit, which follows at once."""
    import os
    import time

    from _support import wait_until

    from sacclf_core.studies.tasks import Task

    backend = LocalBackend(2)
    with backend:
        futures = [backend._pool(slot, Task("k", "train", {})).submit(_worker_state) for slot in range(2)]
        states = [f.result(timeout=300) for f in futures]
        t0 = time.monotonic()
    closed_in = time.monotonic() - t0
    pids = [s.pop("pid") for s in states]
    assert len(set(pids)) == 2 and os.getpid() not in pids
    assert states == [{"torch_threads": 1, "omp": "1", "preloaded": True}] * 2
    assert closed_in < 1.0, f"close() took {closed_in:.1f} s"

    def gone(pid: int) -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        return False

    assert wait_until(lambda: all(map(gone, pids)), 30), "the workers did not leave after close()"
