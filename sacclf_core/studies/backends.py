"""Where the runs of a study or a sweep execute: a local process pool (the default) or Ray.

A backend takes :class:`~sacclf_core.studies.tasks.Task` objects with :meth:`RunBackend.submit`
and hands back one :class:`~sacclf_core.studies.tasks.Outcome` per submission from
:meth:`RunBackend.next_completed`, in completion order. What to run (finished runs are skipped),
bounded retries of failed runs and progress reports are the same for every backend and live in
:func:`~sacclf_core.studies.executor.run_all`.

Both backends run the same function, :func:`~sacclf_core.studies.tasks.run_task`, in a fresh
worker process limited to one torch/BLAS thread, so a configuration and seed give the same
per-run summary on either (only the measured wall times differ).

``LocalBackend(workers)``
    ``workers`` spawned processes on this machine, each the one worker of its own
    :class:`concurrent.futures.ProcessPoolExecutor`, so that a worker that dies (killed, out of
    memory) costs only the run it was running; ``workers=1`` runs the tasks in this process.
``RayBackend(address, workers)``
    Ray core tasks (``@ray.remote``, one CPU each) on a local Ray instance or a running cluster.
    The worker runs the task in a temporary directory of its own node and returns the summary and
    the gzipped run record; the driver writes both under the output directory. So a cluster needs
    no shared file system, only the same ``sacclf`` installed on every node. ``workers`` bounds
    the tasks in flight (default: the cluster's CPUs). A node that dies costs the runs in flight
    on it: they come back ``"failed"`` (``worker lost: ...``) and are retried elsewhere. A lost
    head (the cluster itself) raises :class:`ClusterLostError` within :data:`HEAD_LOST_S` seconds,
    before Ray's own 60-second timeout ends the driver without a word about the sweep.

Ray core tasks rather than Ray Tune (README, "Sweeps"): the runs are independent and known in
advance, and the studies already have their resume files, tables and figures. Ray is imported
only inside :class:`RayBackend`.

Example:
    >>> from pathlib import Path
    >>> from sacclf_core.studies.backends import LocalBackend
    >>> from sacclf_core.studies.executor import execute
    >>> execute(tasks, Path("out"), backend=LocalBackend(2), retries=1)  # doctest: +SKIP
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import importlib.util
import io
import json
import logging
import multiprocessing
import os
import shutil
import socket
import tarfile
import tempfile
import time
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

from sacclf_core.errors import ConfigError, SacClfError
from sacclf_core.studies.tasks import (
    Outcome,
    Task,
    init_worker,
    init_worker_env_only,
    run_task,
    summary_path,
    write_summary,
)

log = logging.getLogger(__name__)

BACKEND_NAMES = ("local", "ray")
#: How often the Ray backend checks, while it waits, that the cluster's head still answers (s).
HEAD_POLL_S = 2.0
#: How long the head may stop answering before the cluster counts as lost (s).
HEAD_LOST_S = 6.0
RAY_INSTALL_HINT = "the Ray backend needs Ray, an optional extra: pip install '.[ray]' (or: pip install 'ray>=2.9')"


class BackendError(SacClfError):
    """A backend could not start (Ray missing, cluster unreachable)."""


class ClusterLostError(BackendError):
    """The cluster went away while runs were in flight (its head stopped answering).

    ``outcomes`` holds the outcomes of the runs that ended before (filled in by
    :func:`~sacclf_core.studies.executor.run_all`).
    """

    def __init__(self, message: str, outcomes: list[Outcome] | None = None) -> None:
        super().__init__(message)
        self.outcomes = list(outcomes or [])


class RunBackend(ABC):
    """Runs tasks somewhere and reports their outcomes as they complete.

    Use it as a context manager: entering starts the workers, leaving stops them (pending tasks
    are cancelled).
    """

    name: str = ""

    @abstractmethod
    def start(self) -> None:
        """Start the workers (idempotent)."""

    @abstractmethod
    def close(self) -> None:
        """Stop the workers; tasks not finished are cancelled."""

    @abstractmethod
    def submit(self, task: Task, out_dir: Path) -> None:
        """Queue ``task``; its summary and run record go under ``out_dir``."""

    @abstractmethod
    def next_completed(self) -> tuple[Task, Outcome]:
        """Block until a submitted task completes and return it with its outcome.

        A failure of the worker itself (a crash, a lost node) is returned as a ``"failed"``
        outcome, never raised.

        Raises:
            RuntimeError: nothing is pending.
        """

    @property
    @abstractmethod
    def pending(self) -> int:
        """Tasks submitted and not yet returned by :meth:`next_completed`."""

    @property
    @abstractmethod
    def workers(self) -> int:
        """How many tasks run at once."""

    def describe(self) -> dict[str, Any]:
        """Backend name and worker count, for manifests."""
        return {"backend": self.name, "workers": self.workers}

    def __enter__(self) -> RunBackend:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check_workers(workers: int, name: str = "workers") -> int:
    if not isinstance(workers, int) or isinstance(workers, bool) or not 1 <= workers <= 1024:
        raise ConfigError(f"{name} must be an integer in [1, 1024], got {workers!r}")
    return workers


# ----------------------------------------------------------------------------- local pool
class LocalBackend(RunBackend):
    """``workers`` spawned processes on this machine; ``workers=1`` runs tasks in this process.

    Each worker is the single process of its own pool (a slot), and a slot runs one task at a
    time; tasks wait in this process until a slot is free. A worker that dies (killed, out of
    memory) breaks only its own pool: its task comes back ``"failed"`` (``worker lost: ...``),
    the dead process is reaped, and the slot gets a new process for its next task; the tasks on
    the other slots go on. :meth:`close` with tasks still running (a stopped driver) terminates
    the workers instead of waiting for their runs.
    """

    name = "local"

    def __init__(self, workers: int = 1) -> None:
        self._workers = _check_workers(workers)
        self._slots: list[cf.ProcessPoolExecutor | None] = [None] * self._workers
        self._running: dict[cf.Future[Outcome], tuple[int, Task]] = {}
        self._queue: collections.deque[tuple[Task, Path]] = collections.deque()

    @property
    def workers(self) -> int:
        return self._workers

    @property
    def pending(self) -> int:
        return len(self._running) + len(self._queue)

    def start(self) -> None:
        if self._workers == 1:
            init_worker_env_only()

    def _pool(self, slot: int) -> cf.ProcessPoolExecutor:
        pool = self._slots[slot]
        if pool is None:
            pool = self._slots[slot] = cf.ProcessPoolExecutor(
                max_workers=1, mp_context=multiprocessing.get_context("spawn"), initializer=init_worker,
                initargs=(os.getpid(),))
        return pool

    def _drop(self, slot: int, *, terminate: bool = False) -> None:
        """Shut slot ``slot``'s pool down and wait for its process (terminated first if asked)."""
        pool, self._slots[slot] = self._slots[slot], None
        if pool is None:
            return
        if terminate:
            stop = getattr(pool, "terminate_workers", None)  # Python >= 3.14
            if stop is not None:
                stop()
            else:
                for proc in list((getattr(pool, "_processes", None) or {}).values()):
                    proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)

    def close(self) -> None:
        self._queue.clear()
        busy = {slot for slot, _ in self._running.values()}
        self._running.clear()
        for slot in range(self._workers):
            self._drop(slot, terminate=slot in busy)

    def submit(self, task: Task, out_dir: Path) -> None:
        self.start()
        self._queue.append((task, out_dir))

    def _fill(self) -> None:
        busy = {slot for slot, _ in self._running.values()}
        for slot in (s for s in range(self._workers) if s not in busy):
            if not self._queue:
                return
            task, out_dir = self._queue.popleft()
            try:
                fut = self._pool(slot).submit(run_task, task, str(out_dir))
            except cf.process.BrokenProcessPool:  # its process died while idle
                self._drop(slot)
                fut = self._pool(slot).submit(run_task, task, str(out_dir))
            self._running[fut] = (slot, task)

    def next_completed(self) -> tuple[Task, Outcome]:
        if self._workers == 1 and self._queue:
            task, out_dir = self._queue.popleft()
            return task, run_task(task, str(out_dir))
        self._fill()
        if not self._running:
            raise RuntimeError("next_completed() with no task pending")
        done, _ = cf.wait(self._running, return_when=cf.FIRST_COMPLETED)
        fut = next(iter(done))
        slot, task = self._running.pop(fut)
        try:
            outcome = fut.result()
        except cf.process.BrokenProcessPool as e:  # the worker process died
            self._drop(slot)
            log.warning("the worker process of task %s (%s) died; its slot gets a new process", task.key, task.name)
            outcome = Outcome(task.key, "failed", 0.0, f"worker lost: its process died ({e})")
        except Exception as e:  # the task could not be sent or its result not received
            outcome = Outcome(task.key, "failed", 0.0, f"worker failed: {type(e).__name__}: {e}")
        self._fill()
        return task, outcome


# ----------------------------------------------------------------------------- Ray
def _pack_dir(path: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        tar.add(path, arcname=".")
    return buf.getvalue()


def _unpack_dir(blob: bytes, path: Path) -> None:
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(blob), mode="r:gz") as tar:
        if hasattr(tarfile, "data_filter"):  # Python >= 3.11.4
            tar.extractall(path, filter="data")
        else:
            tar.extractall(path)  # our own archive, written by ray_worker_task


def ray_worker_task(task: Task) -> tuple[Outcome, dict[str, Any] | None, bytes | None]:
    """What a Ray worker runs: :func:`run_task` in a scratch directory of its node.

    Returns:
        The outcome, the summary (``None`` if the run failed) and the run record directory as
        gzipped tar bytes (``None`` for baselines, which have none).
    """
    init_worker()
    with tempfile.TemporaryDirectory(prefix="sacclf-ray-") as tmp:
        outcome = run_task(task, tmp)
        if outcome.status != "done":
            return outcome, None, None
        summary = json.loads(summary_path(Path(tmp), task.key).read_text())
        run_dir = Path(tmp) / "runs" / task.key
        return outcome, summary, _pack_dir(run_dir) if run_dir.is_dir() else None


def _check_address(address: str | None) -> str | None:
    """``None``, ``"auto"``, ``ray://...`` or ``HOST:PORT``.

    Raises:
        ConfigError: anything else.
    """
    if address is None or address == "auto" or (isinstance(address, str) and address.startswith("ray://")):
        return address
    host, sep, port = address.rpartition(":") if isinstance(address, str) else ("", "", "")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"address must be 'auto' or HOST:PORT with a port in [1, 65535], got {address!r}")
    return address


def _probe(address: str) -> None:
    """Fail fast when nothing listens at ``HOST:PORT`` (Ray itself retries for minutes).

    Raises:
        BackendError: the connection is refused or times out.
    """
    if address.startswith("ray://"):
        return  # a Ray Client address: Ray checks it
    host, _, port = address.rpartition(":")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5.0).close()
    except OSError as e:
        raise BackendError(f"no Ray cluster answers at address {address!r} ({e}); start its head there with "
                           f"`ray start --head --port={port}`, or use --address auto on the head itself") from e


class RayBackend(RunBackend):
    """Ray core tasks on a local Ray instance or an existing cluster.

    Args:
        address: ``None`` uses a Ray already initialised in this process, else starts a new local
            instance with ``workers`` CPUs (default all cores; no dashboard), even when a cluster
            runs on this machine; ``"auto"`` joins the cluster started on this machine by
            ``ray start --head`` (or named by ``RAY_ADDRESS``); ``"HOST:PORT"`` joins the cluster
            whose head listens there (port 6379 unless ``ray start --port`` said otherwise).
        workers: tasks in flight at once; default the cluster's CPUs.

    Raises:
        ConfigError: an address of another form.
        BackendError: (on :meth:`start`) Ray is not installed, or the cluster cannot be reached.
    """

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None) -> None:
        self.address = _check_address(address)
        self._workers = None if workers is None else _check_workers(workers)
        self._ray: Any = None
        self._remote: Any = None
        self._owned = False
        self._cluster: dict[str, Any] = {}  # CPUs and live nodes, as seen when the backend started
        self._queue: collections.deque[tuple[Task, Path]] = collections.deque()
        self._inflight: dict[Any, tuple[Task, Path, float]] = {}
        self._head = ""  # HOST:PORT of the cluster's GCS, probed while waiting
        self._lost = False

    @property
    def workers(self) -> int:
        if self._workers is None:
            raise RuntimeError("the Ray backend's worker count is known once it has started")
        return self._workers

    @property
    def pending(self) -> int:
        return len(self._queue) + len(self._inflight)

    def start(self) -> None:
        if self._ray is not None:
            return
        try:
            import ray
        except ImportError as e:
            raise BackendError(RAY_INSTALL_HINT) from e
        if not ray.is_initialized():
            if self.address is not None and self.address != "auto":
                _probe(self.address)
            try:
                if self.address is None:  # "local": a new instance even if `ray start` left one running
                    ray.init(address="local", num_cpus=self._workers or os.cpu_count() or 1,
                             include_dashboard=False, logging_level=logging.WARNING)
                else:
                    ray.init(address=self.address, logging_level=logging.WARNING)
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise BackendError(f"could not connect to the Ray cluster at address {self.address!r}: {e}") from e
            self._owned = True
        self._ray = ray
        if self._workers is None:
            self._workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._remote = ray.remote(num_cpus=1, max_retries=0)(ray_worker_task)
        self._cluster = {"cluster_cpus": ray.cluster_resources().get("CPU"),
                         "nodes": sum(1 for n in ray.nodes() if n.get("Alive"))}
        self._head = str(ray.get_runtime_context().gcs_address or "")
        log.info("Ray backend: %d task(s) in flight on %s", self._workers, self._cluster)

    def close(self) -> None:
        if self._ray is None:
            return
        if not self._lost:  # with the head gone a cancel would wait for it
            for ref in self._inflight:
                self._ray.cancel(ref, force=True)
        self._inflight.clear()
        self._queue.clear()
        if self._owned or self._lost:  # disconnect now: Ray would otherwise end the process later
            self._ray.shutdown()
        self._ray = self._remote = None
        self._owned = False

    def describe(self) -> dict[str, Any]:
        """Name, tasks in flight, address, and the cluster's CPUs and nodes when it started."""
        return {"backend": self.name, "workers": self._workers, "address": self.address, **self._cluster}

    def submit(self, task: Task, out_dir: Path) -> None:
        self.start()
        self._queue.append((task, out_dir))
        self._fill()

    def _fill(self) -> None:
        while self._queue and len(self._inflight) < self.workers:
            task, out_dir = self._queue.popleft()
            self._inflight[self._remote.remote(task)] = (task, out_dir, time.perf_counter())

    def next_completed(self) -> tuple[Task, Outcome]:
        if not self._inflight:
            raise RuntimeError("next_completed() with no task pending")
        ready: list[Any] = []
        while not ready:
            ready, _ = self._ray.wait(list(self._inflight), num_returns=1, timeout=HEAD_POLL_S)
            if not ready:
                self._check_head()
        ref = ready[0]
        task, out_dir, t0 = self._inflight.pop(ref)
        try:
            outcome, summary, record = self._ray.get(ref)
        except Exception as e:  # worker crashed, node lost, task could not be unpickled
            self._check_head()  # a run lost with the head is the cluster's loss, not the run's
            what = "lost" if _is_lost(e) else "failed"
            outcome = Outcome(task.key, "failed", time.perf_counter() - t0,
                              f"worker {what}: {type(e).__name__}: {e}")
            summary = record = None
        if outcome.status == "done" and summary is not None:
            if record is not None:
                _unpack_dir(record, out_dir / "runs" / task.key)
            write_summary(out_dir, task.key, summary)  # last: a summary marks the run finished
        self._fill()
        return task, outcome

    def _check_head(self) -> None:
        """Return if the cluster's head answers within :data:`HEAD_LOST_S` s.

        Raises:
            ClusterLostError: it does not (the message names the address and how to resume).
        """
        if not self._head:
            return
        host, _, port = self._head.rpartition(":")
        deadline = time.monotonic() + HEAD_LOST_S
        while True:
            try:
                socket.create_connection((host.strip("[]"), int(port)), timeout=min(2.0, HEAD_LOST_S)).close()
                return
            except OSError as e:
                if time.monotonic() >= deadline:
                    self._lost = True
                    raise ClusterLostError(
                        f"lost the Ray cluster: its head at {self._head} has not answered for {HEAD_LOST_S:g} s "
                        f"({e}); {len(self._inflight) + len(self._queue)} run(s) queued or in flight there are "
                        f"abandoned; start the head again (`ray start --head --port={port}` on {host})") from e
                time.sleep(0.5)


def _is_lost(e: BaseException) -> bool:
    """Whether a Ray error means the worker, its node or the result was lost (not the run's own error)."""
    import ray.exceptions as rex

    lost = tuple(getattr(rex, n) for n in ("NodeDiedError", "WorkerCrashedError", "ObjectLostError",
                                           "LocalRayletDiedError", "RaySystemError") if hasattr(rex, n))
    return isinstance(e, lost)


# ----------------------------------------------------------------------------- selection
def make_backend(name: str, *, workers: int | None = None, address: str | None = None) -> RunBackend:
    """The backend called ``name`` (``"local"`` or ``"ray"``).

    Args:
        name: ``"local"`` (process pool) or ``"ray"``.
        workers: local: processes (default 1); Ray: tasks in flight (default the cluster's CPUs).
        address: Ray only (see :class:`RayBackend`).

    Raises:
        ConfigError: unknown name, bad workers, or an address given to the local backend.
        BackendError: ``"ray"`` without Ray installed (the message says how to install it).
    """
    if name not in BACKEND_NAMES:
        raise ConfigError(f"backend must be one of {', '.join(map(repr, BACKEND_NAMES))}, got {name!r}")
    if name == "local":
        if address is not None:
            raise ConfigError(f"address is for the Ray backend only (--backend ray), got {address!r} with local")
        return LocalBackend(1 if workers is None else workers)
    if importlib.util.find_spec("ray") is None:
        raise BackendError(RAY_INSTALL_HINT)
    return RayBackend(address=address, workers=workers)


__all__ = ["BACKEND_NAMES", "RAY_INSTALL_HINT", "BackendError", "ClusterLostError", "LocalBackend", "RayBackend",
           "RunBackend", "make_backend", "ray_worker_task"]
