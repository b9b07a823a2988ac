"""Run the tasks of one or more studies: once per configuration, in parallel, resumable.

Layout of a study output directory::

    runs/<key>/          the full run record of a training run (see sacclf_core.training.record)
    summaries/<key>.json the compact per-run summary, written atomically as the run ends

A task whose summary exists is finished and is skipped; a task whose run directory exists
without a summary was interrupted and is run again from the start (a run is deterministic for
its seed, so the result is the same as if it had not been stopped).

Tasks go to a run backend (:mod:`sacclf_core.studies.backends`): by default a
:class:`concurrent.futures.ProcessPoolExecutor` with the ``spawn`` start method, or Ray; each
worker limits torch (and the BLAS libraries) to one thread, so ``workers`` is the number of
cores the study uses.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path

from sacclf_core.studies.backends import LocalBackend, RunBackend, run_all
from sacclf_core.studies.tasks import (
    SUMMARY_VERSION,
    Outcome,
    Task,
    load_summary,
    run_task,
    summary_path,
    unique_tasks,
    write_summary,
)

log = logging.getLogger(__name__)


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
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    todo: list[Task] = []
    outcomes: list[Outcome] = []
    for t in unique_tasks(tasks):
        if load_summary(out_dir, t.key) is not None:
            outcomes.append(Outcome(t.key, "skipped"))
        else:
            stale = out_dir / "runs" / t.key
            if stale.exists():
                log.info("run %s (%s) was interrupted; starting it again", t.key, t.name)
                shutil.rmtree(stale)
            todo.append(t)
    total = len(todo)
    log.info("%d task(s) to run, %d already finished, %d worker(s)", total, len(outcomes), workers)
    todo.sort(key=lambda t: t.order)  # stable: equal orders keep the caller's order
    outcomes += run_all(backend or LocalBackend(workers), todo, out_dir, retries=retries, progress=progress)
    return outcomes


__all__ = [
    "SUMMARY_VERSION",
    "Outcome",
    "Task",
    "execute",
    "load_summary",
    "run_task",
    "summary_path",
    "unique_tasks",
    "write_summary",
]
