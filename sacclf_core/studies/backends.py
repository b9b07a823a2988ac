"""Where the runs of a study or a sweep execute: a local process pool (the default) or Ray.

A backend takes :class:`~sacclf_core.studies.tasks.Task` objects (:meth:`RunBackend.submit`) and
hands back one :class:`~sacclf_core.studies.tasks.Outcome` each (:meth:`RunBackend.next_completed`),
in completion order; both run :func:`~sacclf_core.studies.tasks.run_task` in a worker limited to
one thread, so a configuration and seed give the same summary on either. :func:`make_backend`
picks ``LocalBackend`` (:mod:`~sacclf_core.studies.local_pool`) or ``RayBackend``
(:mod:`~sacclf_core.studies.ray_backend`). What a lost worker, node or head costs, and why Ray
core tasks rather than Ray Tune: docs/design-notes.md#sacclf_core.studies.backends.

Example:
    >>> from sacclf_core.studies.backends import LocalBackend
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
