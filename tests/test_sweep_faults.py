"""Sweeps and studies that lose a worker, a Ray node, their driver or their cluster.

Each test breaks a real run while it is in flight (its worker has the run record's files open)
and checks what is left: exactly one summary per planned run, each with its complete run record;
the lost runs retried (or restarted by the next invocation) and counted in ``sweep.json`` or the
study's ``manifest.json``; nothing written twice or half; and the failures the retries cannot
cover reported, never dropped.

A worker is pinned in flight with SIGSTOP before it is killed, so that a tiny run cannot finish
between the moment the test sees it running and the kill.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import pytest
from _support import free_port, wait_until

from sacclf_core.studies.backends import LocalBackend, RayBackend
from sacclf_core.studies.executor import load_summary
from sacclf_core.studies.spec import build_study
from sacclf_core.studies.sweep import SweepSpec, parse_grid, run_sweep

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads open files from /proc")

#: Runs of a few dozen steps on 8x8 networks (updates start after 40 steps, so they really run).
FAULT_RUN = ("total_steps=60", "sac.learning_starts=40", "sac.batch_size=32", "sac.net_arch=[8,8]",
             "sac.buffer_size=5000")
#: 2 points x 2 seeds: 4 runs, 2 at a time.
SPEC = SweepSpec(grid=(parse_grid("filter.beta=0,1"),), seeds=2, fixed=FAULT_RUN)
SACCLF = [sys.executable, "-m", "sacclf_core.cli"]


# ----------------------------------------------------------------------------- helpers
def open_runs(pid: int, root: Path) -> set[str]:
    """Keys of the runs under ``root`` (``.../runs/<key>/...``) that process ``pid`` has files open in."""
    keys = set()
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return keys
    for fd in fds:
        try:
            target = Path(os.readlink(f"/proc/{pid}/fd/{fd}"))
        except OSError:
            continue
        if root in target.parents and "runs" in target.parts:
            parts = target.parts
            keys.add(parts[parts.index("runs") + 1])
    return keys


def pin_a_running_run(pids: Callable[[], Iterable[int]], roots: Iterable[Path],
                      timeout: float = 480) -> tuple[int, str, Path]:
    """Wait until one of ``pids()`` trains a run under one of ``roots``, stop it (SIGSTOP) and
    return (pid, run key, that root).

    A process stopped as its run ends is let go again and the search goes on.
    """
    roots = list(roots)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for pid in pids():
            for root in roots:
                if not open_runs(pid, root):
                    continue
                try:
                    os.kill(pid, signal.SIGSTOP)
                except ProcessLookupError:  # it ended in between
                    continue
                held = open_runs(pid, root)
                if held:
                    return pid, sorted(held)[0], root
                os.kill(pid, signal.SIGCONT)
        time.sleep(0.02)
    raise AssertionError(f"no run started under {roots} within {timeout} s")


class Killer(threading.Thread):
    """Runs ``kill(pid, root)`` once ``pin_a_running_run(pids, roots)`` has a run pinned; ``pinned``
    is then ``(pid, key, root)``, and ``error`` whatever went wrong in the thread."""

    def __init__(self, pids: Callable[[], Iterable[int]], roots: Iterable[Path],
                 kill: Callable[[int, Path], None]) -> None:
        super().__init__(daemon=True)
        self.pids, self.roots, self.kill = pids, list(roots), kill
        self.pinned: tuple[int, str, Path] | None = None
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self.pinned = pin_a_running_run(self.pids, self.roots)
            self.kill(self.pinned[0], self.pinned[2])
        except BaseException as e:
            self.error = e

    def lost(self) -> str:
        """The key of the run that was killed (after the sweep)."""
        self.join(timeout=10)
        assert self.pinned is not None and self.error is None, f"nothing was killed: {self.error!r}"
        return self.pinned[1]


def sigkill(pid: int, root: Path | None = None) -> None:
    os.kill(pid, signal.SIGKILL)
    os.kill(pid, signal.SIGCONT)


def pool_workers() -> list[int]:
    return [p.pid for p in multiprocessing.active_children()]


def ray_pids() -> list[int]:
    """Every process but this one (the Ray workers are children of the nodes' raylets)."""
    return [int(p) for p in os.listdir("/proc") if p.isdigit() and int(p) != os.getpid()]


def check_outputs(out: Path, keys: Iterable[str], steps: int) -> dict[str, dict[str, Any]]:
    """Exactly one whole summary per key, each with the run record it summarises; return them."""
    keys = sorted(keys)
    files = sorted(p.name for p in (out / "summaries").iterdir()) if (out / "summaries").exists() else []
    assert files == sorted(f"{k}.json" for k in keys), files  # none missing, none extra, no temporary file left
    sums = {}
    for k in keys:
        s = load_summary(out, k)
        assert s is not None, f"summary {k} unreadable"
        assert s["counts"]["steps"] == steps == s["config"]["total_steps"]
        run = out / "runs" / k
        for name in ("config.json", "episodes.csv", "steps.jsonl"):
            assert (run / name).is_file(), f"run {k}: summary without {name}"
        with open(run / "episodes.csv") as f:
            assert sum(1 for _ in f) - 1 == len(s["train"]["step"]), f"run {k}: record and summary disagree"
        sums[k] = s
    return sums


def last_invocation(out: Path) -> dict[str, Any]:
    return json.loads((out / "sweep" / "sweep.json").read_text())["invocations"][-1]


def planned(out: Path) -> list[str]:
    return [k for p in json.loads((out / "sweep" / "sweep.json").read_text())["points"] for k in p["keys"]]


# ----------------------------------------------------------------------------- local pool
def test_a_killed_pool_worker_costs_its_run_only_and_the_run_is_retried(tmp_path: Path) -> None:
    """SIGKILL one of two pool workers mid-run: that run is run again, the other one goes on."""
    killer = Killer(pool_workers, [tmp_path], sigkill)
    killer.start()
    res = run_sweep(SPEC, tmp_path, backend=LocalBackend(2), retries=1)
    lost = killer.lost()
    assert not res.failed and res.missing == 0
    inv = last_invocation(tmp_path)
    assert (inv["planned"], inv["done"], inv["retries"]) == (4, 4, 1)
    # the killed worker's run, and only it: the run on the other worker was not disturbed
    ((retried),) = inv["retried"]
    assert retried["key"] == lost and retried["attempts"] == 2 and retried["status"] == "done"
    assert retried["errors"][0].startswith("worker lost: its process died")
    check_outputs(tmp_path, planned(tmp_path), steps=60)


def test_a_run_lost_more_often_than_retries_allow_is_reported(tmp_path: Path) -> None:
    """With --retries 0 the killed worker's run is failed and reported, and the others finish."""
    spec = SweepSpec(grid=(parse_grid("filter.beta=0,1"),), seeds=1, fixed=FAULT_RUN)
    killer = Killer(pool_workers, [tmp_path], sigkill)
    killer.start()
    res = run_sweep(spec, tmp_path, backend=LocalBackend(2), retries=0)
    pinned = [killer.lost()]
    ((task, o),) = res.failed
    assert [task.key] == pinned and o.error.startswith("worker lost") and res.missing == 1
    inv = last_invocation(tmp_path)
    assert (inv["planned"], inv["done"], inv["retries"]) == (2, 1, 0)
    assert [f["key"] for f in inv["failed"]] == pinned and inv["failed"][0]["attempts"] == 1
    check_outputs(tmp_path, [k for k in planned(tmp_path) if k not in pinned], steps=60)  # not the lost one


# ----------------------------------------------------------------------------- Ray cluster
@pytest.fixture
def ray_cluster(tmp_path: Path) -> Any:
    """A head without CPUs and two 1-CPU worker nodes on this machine, each with its own TMPDIR
    (where its Ray workers train), and this process connected as the driver."""
    import ray
    from ray.cluster_utils import Cluster

    if ray.is_initialized():
        ray.shutdown()
    scratch = [tmp_path / "node1", tmp_path / "node2"]
    for d in scratch:
        d.mkdir()
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
    try:
        nodes = [cluster.add_node(num_cpus=1, env_vars={"TMPDIR": str(d)}) for d in scratch]
        cluster.wait_for_nodes()
        ray.init(address=cluster.address, logging_level=logging.WARNING, log_to_driver=False)
        yield cluster, nodes, scratch
    finally:
        ray.shutdown()
        cluster.shutdown()


def test_a_ray_node_killed_mid_run_costs_its_run_which_runs_on_the_other_one(ray_cluster: Any,
                                                                            tmp_path: Path) -> None:
    """Kill the node (raylet and all) under a run in flight: that run is retried on the other node."""
    cluster, nodes, scratch = ray_cluster

    def kill_node(pid: int, root: Path) -> None:  # pid: a Ray worker training in root, pinned
        cluster.remove_node(nodes[scratch.index(root)], allow_graceful=False)  # its raylet and the rest
        sigkill(pid)  # and the pinned worker, which a stopped process cannot end itself

    killer = Killer(ray_pids, scratch, kill_node)
    killer.start()
    out = tmp_path / "out"
    res = run_sweep(SPEC, out, backend=RayBackend(workers=2), retries=1)
    lost = killer.lost()
    assert not res.failed and res.missing == 0
    inv = last_invocation(out)
    assert (inv["planned"], inv["done"], inv["retries"], inv["nodes"]) == (4, 4, 1, 3)
    ((retried),) = inv["retried"]
    assert retried["key"] == lost and retried["attempts"] == 2 and retried["status"] == "done"
    assert retried["errors"][0].startswith("worker lost:")
    check_outputs(out, planned(out), steps=60)


# ----------------------------------------------------------------------------- a stopped study
def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(c) for c in f.read().split()]
    except OSError:
        return []


def test_a_study_stopped_by_sigterm_says_so_and_the_same_command_resumes(tmp_path: Path) -> None:
    out = tmp_path / "study"
    cmd = [*SACCLF, "study", "clf-design", "--env", "nct", "--seeds", "1", "--workers", "2", "--out", str(out)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        workers: list[int] = []
        pid, key, _ = pin_a_running_run(lambda: _children(proc.pid), [out])  # a run in flight, held there
        workers = _children(proc.pid)
        for w in workers:
            if w != pid:
                os.kill(w, signal.SIGSTOP)
        proc.send_signal(signal.SIGTERM)
        for w in workers:
            os.kill(w, signal.SIGCONT)
        _, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, stderr
    assert "stopped by SIGTERM" in stderr and "start again from step 0 when the same command is run again" in stderr
    assert wait_until(lambda: not any(os.path.exists(f"/proc/{w}") and open_runs(w, out) for w in workers), 30)
    man = json.loads((out / "manifest.json").read_text())
    assert "SIGTERM" in man["invocations"][-1]["stopped"]
    kept = sorted(p.stem for p in (out / "summaries").glob("*.json"))
    unfinished = [p.name for p in (out / "runs").iterdir() if load_summary(out, p.name) is None]
    assert key in unfinished
    check_outputs(out, kept, steps=300)
    # again: the unfinished runs start from step 0, the finished ones are skipped
    again = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=480)
    assert again.returncode == 0, again.stderr
    inv = json.loads((out / "manifest.json").read_text())["invocations"][-1]
    n_runs = len(build_study("clf-design", 1, ("nct",)).runs)  # 2 CLFs x 2 configurations
    assert (inv["restarted"], inv["done"], inv["skipped"], inv["stopped"]) == (len(unfinished), n_runs - len(kept),
                                                                               len(kept), "")
    keys = [p.stem for p in (out / "summaries").glob("*.json")]
    check_outputs(out, keys, steps=300)
    assert len(keys) == n_runs == 4


# ----------------------------------------------------------------------------- a lost cluster
@pytest.mark.slow
def test_a_driver_that_loses_the_ray_head_says_so_and_the_same_command_resumes(tmp_path: Path) -> None:
    """Kill the head of a 2-node cluster mid-sweep: the driver stops (before Ray's own 60 s timeout
    ends it without a word) naming the head and how to resume; with a new head at the same
    address the same command runs only what was not finished. Slow (two clusters, ~2 min)."""
    from ray.cluster_utils import Cluster

    out = tmp_path / "out"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    head_args = {"num_cpus": 1, "gcs_server_port": free_port(), "include_dashboard": False}
    cluster = Cluster(initialize_head=True, connect=False, head_node_args=head_args)
    address = cluster.address  # HOST:PORT of the head; the second head listens there too
    cmd = [*SACCLF, "sweep", "--grid", "filter.beta=0,1", "--seeds", "2", *(f"--set={s}" for s in FAULT_RUN),
           "--backend", "ray", "--address", address, "--workers", "2", "--out", str(out)]
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            if not wait_until(lambda: any((out / "summaries").glob("*.json")) or proc.poll() is not None, 480):
                proc.kill()
            assert proc.poll() is None, f"no run finished:\n{proc.communicate()[1][-3000:]}"
            cluster.remove_node(cluster.head_node, allow_graceful=False)
            t0 = time.monotonic()
            _, stderr = proc.communicate(timeout=120)
            stopped_after = time.monotonic() - t0
        finally:
            proc.kill()
    finally:
        cluster.shutdown()
    assert proc.returncode == 2, stderr
    assert f"lost the Ray cluster: its head at {address} has not answered" in stderr, stderr
    assert "run(s) finished in this invocation" in stderr and "when the same command is run again" in stderr
    assert stopped_after < 50, f"the driver took {stopped_after:.0f} s to notice"  # Ray's own limit is 60 s
    inv = last_invocation(out)
    assert inv["stopped"].startswith("lost the Ray cluster")
    kept = sorted(p.stem for p in (out / "summaries").glob("*.json"))
    assert 1 <= len(kept) < 4 and inv["done"] == len(kept)
    check_outputs(out, kept, steps=60)
    cluster = Cluster(initialize_head=True, connect=False, head_node_args={**head_args, "num_cpus": 2})
    try:
        again = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=480)
    finally:
        cluster.shutdown()
    assert again.returncode == 0, again.stderr
    assert f"{len(kept)} finished run(s) skipped" in again.stdout
    inv = last_invocation(out)
    assert (inv["skipped"], inv["done"], inv["stopped"]) == (len(kept), 4 - len(kept), "")
    check_outputs(out, planned(out), steps=60)
