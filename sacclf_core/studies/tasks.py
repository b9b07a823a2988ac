"""The unit of work of a study: a :class:`Task`, its :class:`Outcome`, its summary file, and
:func:`run_task`, which a run backend executes in a worker process.

Shared by :mod:`sacclf_core.studies.backends` (where tasks run) and
:mod:`sacclf_core.studies.executor` (which tasks run), so that neither imports the other's
internals.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

SUMMARY_VERSION = 1


@dataclass(frozen=True)
class Task:
    """One unit of work: a training run or a baseline evaluation.

    Attributes:
        key: the dedup key (hash of everything that determines the result).
        kind: ``"train"`` or ``"baseline"``.
        config: the resolved RunConfig as a dictionary.
        controller: for baselines, ``"lqr"`` or ``"clf-qp"``.
        eval_episodes: episodes of the final evaluation (fixed start states of the system).
        name: a readable name for logs.
        order: tasks run in increasing ``order`` (see ``sacclf_core.studies.TIERS``), so that an
            interrupted run of several studies has the most important ones with whole seeds.
    """

    key: str
    kind: str
    config: dict[str, Any]
    controller: str | None = None
    eval_episodes: int = 5
    name: str = ""
    order: tuple[float, ...] = ()


@dataclass(frozen=True)
class Outcome:
    """What happened to a task in this invocation.

    Attributes:
        key: the task's key.
        status: ``"done"``, ``"skipped"`` (its summary was there) or ``"failed"``.
        wall_time: seconds of its last attempt.
        error: the last attempt's error (``"failed"`` only).
        attempts: runs of the task in this invocation (retries + 1).
        retried: the first line of the error of each attempt that failed and was run again.
        restarted: an earlier invocation left the run unfinished (a run directory without a
            summary) and this one started it again from step 0.
    """

    key: str
    status: str
    wall_time: float = 0.0
    error: str = ""
    attempts: int = 1
    retried: tuple[str, ...] = ()
    restarted: bool = False


def first_line(text: str) -> str:
    """The first line of an error message (``""`` for none)."""
    return (text.splitlines() or [""])[0]


def summary_path(out_dir: Path, key: str) -> Path:
    return out_dir / "summaries" / f"{key}.json"


def load_summary(out_dir: Path, key: str) -> dict[str, Any] | None:
    """The summary of a finished task, or ``None`` when it is missing or unreadable."""
    path = summary_path(out_dir, key)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError:
        log.warning("ignoring unreadable summary %s (the run will be repeated)", path)
        return None
    return data if data.get("version") == SUMMARY_VERSION and data.get("key") == key else None


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file of this process and a rename, so that a
    reader never sees it half-written (and two processes never share the temporary file)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_summary(out_dir: Path, key: str, data: dict[str, Any]) -> Path:
    """Write a summary with :func:`write_text_atomic`, so it is never half-written."""
    path = summary_path(out_dir, key)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(data, indent=1, allow_nan=False, default=_jsonable))
    return path


def _jsonable(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def unique_tasks(tasks: Iterable[Task]) -> list[Task]:
    """Tasks with duplicate keys removed; of duplicates, the one with the smallest ``order`` is kept."""
    seen: dict[str, Task] = {}
    for t in tasks:
        if t.key not in seen or t.order < seen[t.key].order:
            seen[t.key] = t
    return list(seen.values())


#: how often a pool worker checks that the driver that started it is still alive (s)
ORPHAN_POLL_S = 1.0


def exit_with_parent(parent: int | None = None, poll_s: float = ORPHAN_POLL_S) -> None:
    """End this process soon after its parent dies (a daemon thread polls the parent's pid).

    ``parent`` is the pid the driver passed to its workers (default: the current parent), so that
    a driver that dies while the worker is still starting is noticed too.

    A pool worker otherwise outlives a driver stopped by SIGTERM or SIGKILL and goes on writing
    into its run directory, which the next invocation of the same sweep wipes and restarts: two
    processes then write one run. Exit status 1; the run is restarted from step 0 by the next
    invocation, as any interrupted run is.
    """
    import threading

    parent = os.getppid() if parent is None else int(parent)

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


_worker_ready = False


def init_worker(driver: int | None = None) -> None:
    """Per-process setup: one thread for torch and BLAS, quiet logs, exit when the driver (pid
    ``driver``, default the parent) dies. Only the first call in a process does anything (a Ray
    worker calls it before each task it runs)."""
    global _worker_ready
    if _worker_ready:
        return
    _worker_ready = True
    exit_with_parent(driver)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # baselines need no torch
        pass
    logging.basicConfig(level=logging.WARNING)


_preloaded = False


def preload_worker() -> None:
    """Import what a training run needs (torch and its optimisers, stable-baselines3,
    scipy.linalg, the run code) and load the compiled filter step, so that a worker pays for
    them as it starts, beside the other workers, rather than inside its first run. Nothing is
    drawn from any random generator; a failure is logged and left for the run itself to report.
    Only the first call in a process does anything."""
    global _preloaded
    if _preloaded:
        return
    _preloaded = True
    try:
        import scipy.linalg  # noqa: F401  (the CLF design's Riccati equation)
        import torch

        from sacclf_core import CLFQPFilter, design_clf, evaluation, make_system  # noqa: F401
        from sacclf_core.studies import runs  # noqa: F401
        from sacclf_core.training import Runner  # noqa: F401

        torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # its first construction imports torch._dynamo
        nct = make_system("nct")
        CLFQPFilter(nct, design_clf(nct))  # loads the compiled filter step from numba's cache (any system's)
    except Exception as e:  # the run that needs the module fails with the real error
        log.warning("preloading the training modules failed: %s: %s", type(e).__name__, e)


def _exit_now() -> None:
    """The last step of a pool worker: flush the output and leave without the interpreter's teardown
    (about 1.5 s with torch loaded), since the worker has sent its last result and holds no file open."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(AttributeError, OSError, ValueError):
            stream.flush()
    os._exit(0)


def init_pool_worker(driver: int | None = None, preload: bool = True) -> None:
    """The initializer of a local pool worker: :func:`init_worker`, then :func:`preload_worker`
    (if ``preload``: training runs; baselines need no torch), and an exit without the
    interpreter's teardown once the pool lets the worker go.

    The exit is registered last, so it runs first of the exit handlers; a pool worker's
    multiprocessing queues have no feeder thread to flush (it only reads tasks and writes results
    through a pipe, at once), so nothing is lost.
    """
    init_worker(driver)
    if preload:
        preload_worker()
    atexit.register(_exit_now)


def run_task(task: Task, out_dir: str) -> Outcome:
    """Execute one task and write its summary (runs in a worker process).

    Failures are caught and returned, so one bad run does not stop a study.
    """
    from sacclf_core.studies import runs

    out = Path(out_dir)
    t0 = time.perf_counter()
    try:
        if task.kind == "train":
            summary = runs.train_and_summarize(task, out / "runs" / task.key)
        elif task.kind == "baseline":
            summary = runs.baseline_summary(task)
        else:
            raise ValueError(f"task kind must be 'train' or 'baseline', got {task.kind!r}")
    except Exception as e:
        return Outcome(task.key, "failed", time.perf_counter() - t0, f"{type(e).__name__}: {e}\n"
                       + traceback.format_exc(limit=8))
    wall = time.perf_counter() - t0
    summary.update(version=SUMMARY_VERSION, key=task.key, kind=task.kind, name=task.name,
                   task_wall_time_s=wall)
    write_summary(out, task.key, summary)
    return Outcome(task.key, "done", wall)


def init_worker_env_only() -> None:
    """Per-process setup when the environment (not the pool) is configured: one torch thread."""
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def report_outcome(o: Outcome, t: Task, done: int, total: int, progress: Callable[..., None] | None) -> None:
    """Log a finished task and pass it to ``progress``."""
    if o.status == "failed":
        log.error("task %s (%s) failed: %s", t.key, t.name, o.error)
    else:
        log.info("[%d/%d] %s (%s) finished in %.1f s", done, total, t.name, t.key, o.wall_time)
    if progress is not None:
        progress(done, total, t, o)


__all__ = [
    "SUMMARY_VERSION",
    "Outcome",
    "Task",
    "first_line",
    "init_pool_worker",
    "init_worker",
    "init_worker_env_only",
    "load_summary",
    "preload_worker",
    "report_outcome",
    "run_task",
    "summary_path",
    "unique_tasks",
    "write_summary",
    "write_text_atomic",
]
