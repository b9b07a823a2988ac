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

The base class is in :mod:`~sacclf_core.studies.backend_base`, the backends in
:mod:`~sacclf_core.studies.local_pool` and :mod:`~sacclf_core.studies.ray_backend`; this module
names them all and picks one (:func:`make_backend`).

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

import importlib.util

from sacclf_core.errors import ConfigError
from sacclf_core.studies.backend_base import BackendError, ClusterLostError, RunBackend
from sacclf_core.studies.local_pool import LocalBackend
from sacclf_core.studies.ray_backend import HEAD_LOST_S, HEAD_POLL_S, RAY_INSTALL_HINT, RayBackend, ray_worker_task

BACKEND_NAMES = ("local", "ray")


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


__all__ = ["BACKEND_NAMES", "HEAD_LOST_S", "HEAD_POLL_S", "RAY_INSTALL_HINT", "BackendError", "ClusterLostError",
           "LocalBackend", "RayBackend", "RunBackend", "make_backend", "ray_worker_task"]
