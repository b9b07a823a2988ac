"""Run the tasks of one or more studies: once per configuration, in parallel, resumable.

A task whose ``summaries/<key>.json`` exists is finished and skipped; one whose ``runs/<key>/``
exists without a summary was interrupted and runs again from the start (a run is deterministic for
its seed). Tasks go to a run backend (:mod:`sacclf_core.studies.backends`); a lost worker costs the
run it was running, retried as one of ``retries``; a stopped driver stops its workers and raises
:class:`RunsStopped`. The layout and the failure rules:
docs/design-notes.md#sacclf_core.studies.executor.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import shutil
import signal
import threading
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from sacclf_core.errors import ConfigError
from sacclf_core.studies.backends import ClusterLostError, LocalBackend, RunBackend
from sacclf_core.studies.tasks import (
    SUMMARY_VERSION,
    Outcome,
    Task,
    first_line,
    load_summary,
    report_outcome,
    run_task,
    summary_path,
    unique_tasks,
    write_summary,
)

log = logging.getLogger(__name__)

#: Retries of a failed run allowed by :func:`run_all` (so at most ``MAX_RETRIES + 1`` attempts).
MAX_RETRIES = 10


class RunsStopped(KeyboardInterrupt):
    """The driver was stopped (SIGTERM, or Ctrl-C) while runs were in flight.

    A :class:`KeyboardInterrupt`, so that no ``except Exception`` on the way takes it for a
    failed run. ``outcomes`` holds the outcomes of the runs that ended before the stop (and of
    the skipped ones, when raised by :func:`execute`); ``signal_name`` is ``"SIGTERM"`` or
    ``"SIGINT"``.
    """

    def __init__(self, message: str, signal_name: str, outcomes: list[Outcome] | None = None) -> None:
        super().__init__(message)
        self.signal_name = signal_name
        self.outcomes = list(outcomes or [])

    @property
    def exit_status(self) -> int:
        """The shell's status of a process ended by this signal: 128 + its number."""
        return 128 + int(getattr(signal, self.signal_name, signal.SIGINT))


@contextlib.contextmanager
def _sigterm_raises() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`RunsStopped` in the main thread (elsewhere: no change).

    A second SIGTERM while the workers are being stopped ends the process at once (the default).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum: int, frame: object) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        raise RunsStopped("stopped by SIGTERM", "SIGTERM")

    old = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old if old is not None else signal.SIG_DFL)


def execute(
    tasks: Iterable[Task],
    out_dir: Path,
    *,
    workers: int = 1,
    progress: Callable[[int, int, Task, Outcome], None] | None = None,
    backend: RunBackend | None = None,
    retries: int = 0,
) -> list[Outcome]:
    """Run every task that has no summary yet in ``out_dir``.

    Args:
        tasks: the tasks (duplicates by key are run once).
        out_dir: the study output directory.
        workers: worker processes; 1 runs the tasks in this process.
        progress: called as ``progress(done, total, task, outcome)`` after each task.
        backend: where the tasks run; default a ``LocalBackend(workers)`` (see
            :mod:`sacclf_core.studies.backends`).
        retries: extra attempts of a failed task before it is reported as failed.

    Returns:
        One outcome per unique task, in completion order (finished ones first as ``skipped``).

    Raises:
        RunsStopped: SIGTERM or Ctrl-C; its ``outcomes`` are those of this invocation so far.
        ClusterLostError: the Ray cluster went away; its ``outcomes`` likewise.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    todo: list[Task] = []
    outcomes: list[Outcome] = []
    restarted: set[str] = set()
    for t in unique_tasks(tasks):
        if load_summary(out_dir, t.key) is not None:
            outcomes.append(Outcome(t.key, "skipped"))
        else:
            stale = out_dir / "runs" / t.key
            if stale.exists():
                log.info("run %s (%s) was interrupted; starting it again", t.key, t.name)
                shutil.rmtree(stale)
                restarted.add(t.key)
            todo.append(t)
    total = len(todo)
    backend = backend or LocalBackend(workers)
    log.info("%d task(s) to run, %d already finished, on the %s backend", total, len(outcomes), backend.name)
    todo.sort(key=lambda t: t.order)  # stable: equal orders keep the caller's order
    try:
        ran = run_all(backend, todo, out_dir, retries=retries, progress=progress)
    except (RunsStopped, ClusterLostError) as e:
        e.outcomes = outcomes + [_mark(o, restarted) for o in e.outcomes]
        raise
    return outcomes + [_mark(o, restarted) for o in ran]


def _mark(o: Outcome, restarted: set[str]) -> Outcome:
    return dataclasses.replace(o, restarted=True) if o.key in restarted else o


def run_all(
    backend: RunBackend,
    todo: list[Task],
    out_dir: Path,
    *,
    retries: int = 0,
    progress: Callable[[int, int, Task, Outcome], None] | None = None,
) -> list[Outcome]:
    """Run ``todo`` on ``backend``, retrying each failed task up to ``retries`` times.

    A task that still fails is reported (logged, and ``"failed"`` in the result with its last
    error, ``attempts`` and the errors it was ``retried`` for); the other tasks go on. A run
    whose worker died after the run had written its summary is done, not retried.

    Args:
        backend: where to run (started and stopped here).
        todo: tasks without a summary.
        out_dir: the output directory.
        retries: extra attempts of a failed task, in [0, :data:`MAX_RETRIES`].
        progress: called as ``progress(done, total, task, outcome)`` once per task, after its
            last attempt.

    Returns:
        One outcome per task, in completion order.

    Raises:
        RunsStopped: SIGTERM (in the main thread) or Ctrl-C; the workers are stopped first.
        ClusterLostError: the backend lost its cluster; the message says what to run to resume.
    """
    if not isinstance(retries, int) or isinstance(retries, bool) or not 0 <= retries <= MAX_RETRIES:
        raise ConfigError(f"retries must be an integer in [0, {MAX_RETRIES}], got {retries!r}")
    attempts = {t.key: 1 for t in todo}
    errors: dict[str, list[str]] = {}
    outcomes: list[Outcome] = []
    total = len(todo)
    try:
        with _sigterm_raises(), backend:
            for t in todo:
                backend.submit(t, out_dir)
            while backend.pending:
                task, o = backend.next_completed()
                n = attempts[task.key]
                if o.status == "failed" and load_summary(out_dir, task.key) is not None:
                    log.warning("task %s (%s): its worker failed after the run had finished (%s); the summary "
                                "it wrote stands", task.key, task.name, first_line(o.error))
                    o = Outcome(task.key, "done", o.wall_time)
                if o.status == "failed" and n <= retries:
                    log.warning("task %s (%s) failed on attempt %d of %d, retrying: %s", task.key, task.name, n,
                                retries + 1, first_line(o.error))
                    errors.setdefault(task.key, []).append(first_line(o.error))
                    attempts[task.key] = n + 1
                    stale = out_dir / "runs" / task.key
                    if stale.exists():
                        shutil.rmtree(stale)
                    backend.submit(task, out_dir)
                    continue
                o = dataclasses.replace(o, attempts=n, retried=tuple(errors.get(task.key, ())))
                outcomes.append(o)
                if o.status == "failed" and n > 1:
                    log.error("task %s (%s): %d attempts failed; giving up on it", task.key, task.name, n)
                report_outcome(o, task, len(outcomes), total, progress)
    except KeyboardInterrupt as e:
        name = e.signal_name if isinstance(e, RunsStopped) else "SIGINT"
        raise RunsStopped(f"stopped by {name}: {_left(outcomes, total, out_dir)}", name, outcomes) from e
    except ClusterLostError as e:
        raise ClusterLostError(f"{e}; {_left(outcomes, total, out_dir)}", outcomes) from e
    return outcomes


def _left(outcomes: list[Outcome], total: int, out_dir: Path) -> str:
    done = sum(o.status == "done" for o in outcomes)
    return (f"{done} of {total} run(s) finished in this invocation (summaries in {out_dir / 'summaries'}); the "
            f"{total - len(outcomes)} unfinished one(s) start again from step 0 when the same command is run "
            "again (finished runs are skipped)")


__all__ = [
    "MAX_RETRIES",
    "SUMMARY_VERSION",
    "Outcome",
    "RunsStopped",
    "Task",
    "execute",
    "load_summary",
    "run_all",
    "run_task",
    "summary_path",
    "unique_tasks",
    "write_summary",
]
