"""The Ray backend: Ray core tasks on a local Ray instance or a running cluster.

Ray is imported only inside :class:`RayBackend` (and :func:`_is_lost`), so that this module loads
without it.
"""

from __future__ import annotations

import collections
import io
import json
import logging
import os
import shutil
import socket
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any

from sacclf_core.errors import ConfigError
from sacclf_core.studies.backend_base import BackendError, ClusterLostError, RunBackend, check_workers
from sacclf_core.studies.tasks import (
    Outcome,
    Task,
    init_worker,
    preload_worker,
    run_task,
    summary_path,
    write_summary,
)

log = logging.getLogger(__name__)

#: How often the Ray backend checks, while it waits, that the cluster's head still answers (s).
HEAD_POLL_S = 2.0
#: How long the head may stop answering before the cluster counts as lost (s).
HEAD_LOST_S = 6.0
RAY_INSTALL_HINT = "the Ray backend needs Ray, an optional extra: pip install '.[ray]' (or: pip install 'ray>=2.9')"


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
    if task.kind == "train":
        preload_worker()  # once per Ray worker, so that its first run is timed like the others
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
        self._workers = None if workers is None else check_workers(workers)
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


__all__ = ["HEAD_LOST_S", "HEAD_POLL_S", "RAY_INSTALL_HINT", "RayBackend", "ray_worker_task"]
