"""A run's start: its certificate, computed beside training, and the time to its first step.

:class:`Startup` belongs to a :class:`~sacclf_core.training.runner.Runner`. It computes the
run-start certificate (:func:`~sacclf_core.training.record.record_certificate`) on a thread of its
own while training begins, and records it as a ``certificate`` event when done; the run's ``end``
event waits for it. It also times the run's start and writes a ``first_step`` event in
``events.jsonl`` after the first environment step: seconds since the process started and since
the runner was built, split into phases (``benchmarks/startup_bench.py`` reads it).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from types import SimpleNamespace
from typing import Any

from sacclf_core.training.record import RunRecord, record_certificate

log = logging.getLogger(__name__)

#: the phases of a ``first_step`` event, in order: (key, from mark, to mark); ``"process"`` is the
#: process's start (unknown outside Linux), the others are :meth:`Startup.mark`'s
PHASES = (
    ("imports", "process", "runner"),    # interpreter, imports, configuration: the process before the runner
    ("build", "runner", "built"),        # system, CLF, filter and its kernels, the SAC model
    ("until_start", "built", "start"),   # between building the runner and starting it
    ("open", "start", "training"),       # run directory, records, the start event
    ("learn", "training", "first_step"),  # SB3's set-up and the first step: reset, action, filter, plant
)


def process_age() -> float | None:
    """Seconds since this process started, to 1/100 s (``/proc/self/stat`` against the boot-time
    clock); None where that cannot be read (outside Linux)."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        started = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22 of proc(5): starttime, in ticks
        return max(time.clock_gettime(time.CLOCK_BOOTTIME) - started, 0.0)
    except (OSError, ValueError, IndexError, AttributeError):
        return None


class Startup:
    """The start of one run: when its phases began (:meth:`mark`, wall clock) and its certificate.

    Made as the runner's construction begins (the ``runner`` mark); the process's start is worked
    out then (:func:`process_age`).
    """

    def __init__(self) -> None:
        now = time.time()
        age = process_age()
        self.marks: dict[str, float] = {"runner": now}
        if age is not None:
            self.marks["process"] = now - age
        self._first_step_done = False
        self._thread: threading.Thread | None = None
        self._entry: dict[str, Any] = {}

    def mark(self, name: str) -> None:
        """Note that phase ``name`` (``built``, ``start``, ``training``) begins now; a repeated mark
        (a runner started again) keeps the first."""
        self.marks.setdefault(name, time.time())

    def first_step(self, record: RunRecord, step: int) -> dict[str, Any] | None:
        """Write the ``first_step`` event (once per run, the first call): its ``since_process_start``
        and ``since_runner`` in s, ``phases`` (:data:`PHASES`, s; None where a mark is missing) and
        ``cpu_s``, the process's CPU time so far (all its threads). Returns the event, None on later
        calls."""
        if self._first_step_done:
            return None
        self._first_step_done = True
        self.mark("first_step")
        m = self.marks
        phases = {key: (m[b] - m[a] if a in m and b in m else None) for key, a, b in PHASES}
        start = m.get("process")
        return record.event("first_step", step, since_process_start=None if start is None else m["first_step"] - start,
                            since_runner=m["first_step"] - m["runner"], phases=phases, cpu_s=time.process_time())

    # ------------------------------------------------------------------ the certificate
    def certify(self, runner: Any, step: int) -> None:
        """Compute the run-start certificate of ``runner`` on a daemon thread and record it, when
        done, as a ``certificate`` event of step ``step`` (the start's). Its inputs are the runner's
        at this call: the filter parameters are read now, so a change made while it runs does not
        reach it. Plain SAC runs have none (no thread, no event)."""
        if not runner.config.use_filter:
            return
        flt = SimpleNamespace(params=runner.filter.params, dt=runner.filter.dt)  # FilterParams are frozen
        view = SimpleNamespace(config=runner.config, system=runner.system, clf=runner.clf, out_dir=runner.out_dir,
                               filter=flt)  # what record_certificate reads of a runner, as of now
        record = runner.record

        def work() -> None:
            try:
                self._entry = record_certificate(view)
            except Exception as e:  # never raised: logged, and recorded as the entry's error
                log.warning("the certified region was not computed: %s: %s", type(e).__name__, e)
                self._entry = {"certificate": {"error": f"{type(e).__name__}: {e}"}}
            record.event("certificate", step, **self._entry)

        self._thread = threading.Thread(target=work, name="sacclf-certificate", daemon=True)
        self._thread.start()

    def wait_certificate(self, timeout: float | None = None) -> dict[str, Any]:
        """Wait for the certificate's thread (if one was started); the ``certificate`` event's data
        (``{}`` for plain SAC, or while it is still running after ``timeout`` s)."""
        if self._thread is not None:
            self._thread.join(timeout)
        return dict(self._entry)


__all__ = ["PHASES", "Startup", "process_age"]
