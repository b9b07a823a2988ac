"""What every run backend is: :class:`RunBackend`, and the errors a backend raises.

The backends themselves are in :mod:`sacclf_core.studies.local_pool` and
:mod:`sacclf_core.studies.ray_backend`; :mod:`sacclf_core.studies.backends` describes both and
picks one by name.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

from sacclf_core.errors import ConfigError, SacClfError
from sacclf_core.studies.tasks import Outcome, Task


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


def check_workers(workers: int, name: str = "workers") -> int:
    if not isinstance(workers, int) or isinstance(workers, bool) or not 1 <= workers <= 1024:
        raise ConfigError(f"{name} must be an integer in [1, 1024], got {workers!r}")
    return workers


__all__ = ["BackendError", "ClusterLostError", "RunBackend", "check_workers"]
