"""The local backend: a process pool on this machine, one pool per worker slot."""

from __future__ import annotations

import collections
import concurrent.futures as cf
import logging
import multiprocessing
import os
from pathlib import Path

from sacclf_core.studies.backend_base import RunBackend, check_workers
from sacclf_core.studies.tasks import (
    Outcome,
    Task,
    init_pool_worker,
    init_worker_env_only,
    preload_worker,
    run_task,
)

log = logging.getLogger(__name__)


class LocalBackend(RunBackend):
    """``workers`` spawned processes on this machine; ``workers=1`` runs tasks in this process.

    Each worker is the single process of its own pool (a slot), started when the slot gets its
    first task and kept for every later one, so a worker's start-up (the interpreter, the imports of
    torch and the training code: :func:`~sacclf_core.studies.tasks.init_pool_worker`) is paid once,
    by all workers at the same time. A slot runs one task at a time; tasks wait in this process
    until a slot is free. A worker that dies (killed, out of memory) breaks only its own pool: its
    task comes back ``"failed"`` (``worker lost: ...``), the dead process is reaped, and the slot
    gets a new process for its next task; the tasks on the other slots go on.

    :meth:`close` after the last task lets the idle workers go without waiting for them (each
    leaves at once, skipping the interpreter's teardown, while this process draws its tables);
    with tasks still running (a stopped driver) it terminates those workers and waits until they
    are gone, so that none writes into a run directory afterwards.
    """

    name = "local"

    def __init__(self, workers: int = 1) -> None:
        self._workers = check_workers(workers)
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

    def _pool(self, slot: int, task: Task) -> cf.ProcessPoolExecutor:
        """Slot ``slot``'s pool, started for ``task`` if it has none (a training task's worker preloads
        torch and the training code)."""
        pool = self._slots[slot]
        if pool is None:
            pool = self._slots[slot] = cf.ProcessPoolExecutor(
                max_workers=1, mp_context=multiprocessing.get_context("spawn"), initializer=init_pool_worker,
                initargs=(os.getpid(), task.kind == "train"))
        return pool

    def _terminate(self, slot: int) -> None:
        """Terminate slot ``slot``'s process (SIGTERM), without waiting for it."""
        pool = self._slots[slot]
        if pool is None:
            return
        stop = getattr(pool, "terminate_workers", None)  # Python >= 3.14
        if stop is not None:
            stop()
        else:
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                proc.terminate()

    def _drop(self, slot: int, *, wait: bool = True) -> None:
        """Shut slot ``slot``'s pool down, waiting for its process to end if ``wait``."""
        pool, self._slots[slot] = self._slots[slot], None
        if pool is not None:
            pool.shutdown(wait=wait, cancel_futures=True)

    def close(self) -> None:
        self._queue.clear()
        busy = {slot for slot, _ in self._running.values()}
        self._running.clear()
        for slot in busy:  # a stopped driver: these workers are stopped, all at once ...
            self._terminate(slot)
        for slot in range(self._workers):  # ... and gone when close() returns; idle ones are let go
            self._drop(slot, wait=slot in busy)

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
                fut = self._pool(slot, task).submit(run_task, task, str(out_dir))
            except cf.process.BrokenProcessPool:  # its process died while idle
                self._drop(slot)
                fut = self._pool(slot, task).submit(run_task, task, str(out_dir))
            self._running[fut] = (slot, task)

    def next_completed(self) -> tuple[Task, Outcome]:
        if self._workers == 1 and self._queue:
            task, out_dir = self._queue.popleft()
            if task.kind == "train":  # as a pool worker does as it starts (once), so the first run is timed alike
                preload_worker()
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


__all__ = ["LocalBackend"]
