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

import json
import logging
import os
import shutil
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sacclf_core.studies.backends import RunBackend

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
    """What happened to a task in this invocation."""

    key: str
    status: str  # "done" | "skipped" | "failed"
    wall_time: float = 0.0
    error: str = ""
    attempts: int = 1  # runs of the task in this invocation (retries + 1 when it failed every time)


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


def write_summary(out_dir: Path, key: str, data: dict[str, Any]) -> Path:
    """Write a summary through a temporary file and a rename, so it is never half-written."""
    path = summary_path(out_dir, key)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1, allow_nan=False, default=_jsonable))
    os.replace(tmp, path)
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


def _init_worker() -> None:
    """Per-process setup: one thread for torch and BLAS, quiet logs."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # baselines need no torch
        pass
    logging.basicConfig(level=logging.WARNING)


def run_task(task: Task, out_dir: str) -> Outcome:
    """Execute one task and write its summary (runs in a worker process).

    Failures are caught and returned, so one bad run does not stop a study.
    """
    from sacclf_core.studies import summarize

    out = Path(out_dir)
    t0 = time.perf_counter()
    try:
        if task.kind == "train":
            summary = summarize.train_and_summarize(task, out / "runs" / task.key)
        elif task.kind == "baseline":
            summary = summarize.baseline_summary(task)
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
    from sacclf_core.studies.backends import LocalBackend, run_all

    outcomes += run_all(backend or LocalBackend(workers), todo, out_dir, retries=retries, progress=progress)
    return outcomes


def _init_worker_env_only() -> None:
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def _report(o: Outcome, t: Task, done: int, total: int, progress: Callable[..., None] | None) -> None:
    if o.status == "failed":
        log.error("task %s (%s) failed: %s", t.key, t.name, o.error)
    else:
        log.info("[%d/%d] %s (%s) finished in %.1f s", done, total, t.name, t.key, o.wall_time)
    if progress is not None:
        progress(done, total, t, o)
